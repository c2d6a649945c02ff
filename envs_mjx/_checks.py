"""Host-side helpers shared by the envs: dtypes, concreteness and the checks of constants
that several models share (time steps, pressures, non-negative constants)."""

from __future__ import annotations

import math

import jax
import numpy as np


def default_float() -> np.dtype:
  """jax's default float (float32 unless x64 is enabled)."""
  return jax.dtypes.canonicalize_dtype(np.float64)


def is_concrete(tree) -> bool:
  """True when no leaf is a tracer (values can be checked on the host)."""
  return not any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(tree))


def check_time(name: str, value, timestep: float) -> int:
  """The number of `timestep`s in `value` seconds; ValueError unless a whole number ≥ 1."""
  if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
    raise ValueError(f"{name} must be a float (s), got {value!r}")
  value = float(value)
  if not math.isfinite(value) or value <= 0:
    raise ValueError(f"{name} must be finite and > 0 s, got {value}")
  n = round(value / timestep)
  if n < 1 or abs(n * timestep - value) > 1e-9 * max(1.0, value):
    raise ValueError(f"{name} = {value} s must be a whole number of timesteps ({timestep} s)")
  return n


def check_init_pressure(pam_params, init_pressure, count: int) -> None:
  """init_pressure must be [count] within the muscles' [min_pressure, max_pressure]."""
  p_min = np.asarray(pam_params.min_pressure, np.float64)
  p_max = np.asarray(pam_params.max_pressure, np.float64)
  p0 = np.asarray(init_pressure, np.float64)
  if p0.shape[-1:] != (count,) or not np.all((p0 >= p_min) & (p0 <= p_max)):
    raise ValueError(f"init_pressure must be [{count}] within [min_pressure, max_pressure] = "
                     f"[{p_min.min()}, {p_max.max()}] Pa, got {p0}")


def check_signs(params, positive=(), nonnegative=()) -> None:
  """Each named field of `params` finite and > 0 (`positive`) or ≥ 0 (`nonnegative`)."""
  for names, strict in ((positive, True), (nonnegative, False)):
    for name in names:
      v = np.asarray(getattr(params, name), np.float64)
      if not np.all(np.isfinite(v) & ((v > 0) if strict else (v >= 0))):
        raise ValueError(f"{name} must be finite and {'>' if strict else '>='} 0, got {v}")
