"""Dynamic hyperparameters and their validation.

Hyperparameters that do not change array shapes (η, η_explore, γ, σ, TOL, kernel
bandwidths, β) live in one `HParams` pytree of arrays. `make_train` closes over static
configuration only, so `jax.vmap(train)(keys, hparams)` sweeps any of these without
recompiling or editing anything. Every learner reads the fields it uses and ignores
the rest (Table 5.1: the algorithms differ in the KL term and the update type, not in
their inputs).

Validation runs on concrete values (Python scalars or arrays of any shape, e.g. a
sweep's batch) before anything is traced; under a JAX transformation the values are
tracers and cannot be checked, so `make_train`'s `train` validates what it can and the
sweep helpers and the CLI validate the whole grid up front.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import numpy as np

ArrayLike = Any


class HParams(NamedTuple):
  """Dynamic hyperparameters (each a scalar, or batched along leading axes for sweeps).

  The defaults are the library's working KDPP settings for the reacher (`presets.
  default_preset`; docs/results.md); `presets.thesis_preset` has the thesis's §5.2.1
  values (σ = 0.1, TOL = 0.025, η = η_explore = 0.01).

  Attributes:
    eta: η > 0, inverse temperature of the KL term (eqs. 3.2, 3.14–3.17).
    eta_explore: η_explore ≥ 0, inverse temperature of soft-max exploration
      (eqs. 3.26, 5.9); 0 explores uniformly.
    gamma: discount γ ∈ (0, 1).
    sigma: ridge regulariser σ ≥ 0; the fit uses σ²·N·I (Alg. 4 line 13).
    tol: ALD threshold TOL > 0 for the kernel dictionary (eq. 5.8).
    state_bandwidth: Gaussian kernel bandwidth ρ > 0 on the scaled state (scalar or
      [d_s]).
    action_bandwidth: bandwidth ρ > 0 on the action encoding (scalar or [d_a]).
    beta: learning rate β ∈ (0, 1] of the iterative (LSPE-type) updates.
    learning_rate: step size > 0 of the gradient-trained learners (`learners.deep`):
      each optimiser update is scaled by −learning_rate, so it sweeps like η.
  """

  eta: ArrayLike = 0.01
  eta_explore: ArrayLike = 0.03
  gamma: ArrayLike = 0.95
  sigma: ArrayLike = 0.001
  tol: ArrayLike = 0.2
  state_bandwidth: ArrayLike = 0.7
  action_bandwidth: ArrayLike = 1.0
  beta: ArrayLike = 1.0
  learning_rate: ArrayLike = 1e-3

  def as_arrays(self, dtype=None) -> "HParams":
    """The same hyperparameters as jnp arrays (float32 unless x64 is on)."""
    import jax.numpy as jnp

    dtype = dtype or jnp.result_type(float)
    return HParams(*(jnp.asarray(v, dtype=dtype) for v in self))


# name -> (predicate, allowed range as text)
_RANGES: dict[str, tuple[Any, str]] = {
  "eta": (lambda v: v > 0, "eta > 0"),
  "eta_explore": (lambda v: v >= 0, "eta_explore >= 0"),
  "gamma": (lambda v: (v > 0) & (v < 1), "0 < gamma < 1"),
  "sigma": (lambda v: v >= 0, "sigma >= 0"),
  "tol": (lambda v: v > 0, "tol > 0"),
  "state_bandwidth": (lambda v: v > 0, "state_bandwidth > 0"),
  "action_bandwidth": (lambda v: v > 0, "action_bandwidth > 0"),
  "beta": (lambda v: (v > 0) & (v <= 1), "0 < beta <= 1"),
  "learning_rate": (lambda v: v > 0, "learning_rate > 0"),
}


def _is_traced(value: Any) -> bool:
  return isinstance(value, jax.core.Tracer)


def validate_hparams(hparams: HParams) -> HParams:
  """Raises ValueError naming the first out-of-range or non-finite hyperparameter.

  Tracers (values inside jit/vmap) are skipped: validate before transforming.
  """
  if not isinstance(hparams, HParams):
    raise TypeError(f"hparams must be dpp_jax.HParams, got {type(hparams).__name__}")
  for name, value in zip(HParams._fields, hparams):
    if _is_traced(value):
      continue
    arr = np.asarray(value, dtype=np.float64)
    if arr.size == 0:
      raise ValueError(f"{name} is empty")
    if not np.all(np.isfinite(arr)):
      raise ValueError(f"{name} must be finite, got {value!r}")
    predicate, allowed = _RANGES[name]
    bad = ~predicate(arr)
    if np.any(bad):
      first = arr[bad].flat[0]
      raise ValueError(f"{name}={first:g} is out of range: allowed {allowed}")
  return hparams


def check_positive_int(name: str, value: Any, minimum: int = 1, maximum: int | None = None):
  """Validates a static integer setting (capacities, counts, DOF)."""
  if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
    raise ValueError(f"{name} must be an integer, got {value!r}")
  if value < minimum or (maximum is not None and value > maximum):
    hi = "" if maximum is None else f" and <= {maximum}"
    raise ValueError(f"{name}={value} is out of range: allowed >= {minimum}{hi}")
  return int(value)


def check_finite_float(name: str, value: Any) -> float:
  if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
    raise ValueError(f"{name} must be a number, got {value!r}")
  if not math.isfinite(float(value)):
    raise ValueError(f"{name} must be finite, got {value!r}")
  return float(value)
