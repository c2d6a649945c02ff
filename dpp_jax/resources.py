"""Memory a run needs, estimated before anything is allocated.

A run that cannot fit fails late and badly: a 10^8-slot dictionary (a 10^8 × 10^8 Gram
matrix) stalls in the allocator, and a buffer of 10^9 iterations dies with
RESOURCE_EXHAUSTED after the setup. `estimate_run_bytes` counts the arrays whose size
the static settings fix, per run:

  - the sample buffer: T·I·J rows of (s, a, r, s'), 2·d_s + 2 numbers each;
  - a learner with a capacity C (kernel dictionary, LUDPP active set, dual solver): its
    Gram matrix and its factor, 2·C² numbers;
  - one iteration's batch: I·J rows of 2·d_s + 2 numbers;

times the number of runs (a sweep's B), at the run dtype's item size. It is a lower
bound (XLA's temporaries come on top), so `check_run_fits` refuses only a run whose
estimate alone exceeds the available memory: the host's MemAvailable on the CPU, the
device's ``bytes_limit − bytes_in_use`` where `memory_stats()` reports them.
`compiled_memory_bytes` reads what XLA says a compiled program needs (its memory analysis).
"""

from __future__ import annotations

import os
from typing import NamedTuple

import numpy as np


class RunBytes(NamedTuple):
  """The parts of `estimate_run_bytes`, in bytes, and their total over all runs."""

  buffer: int
  gram: int
  batch: int
  runs: int
  total: int


def _itemsize(dtype=None) -> int:
  if dtype is None:
    import jax.numpy as jnp

    dtype = jnp.result_type(float)
  return int(np.dtype(dtype).itemsize)


def run_bytes(iterations: int, rollouts: int, steps: int, obs_size: int, *, capacity: int | None = None,
              runs: int = 1, dtype=None) -> RunBytes:
  """The parts of the estimate (module docstring) as a `RunBytes`."""
  item = _itemsize(dtype)
  row = 2 * int(obs_size) + 2
  buffer = int(iterations) * int(rollouts) * int(steps) * row * item
  gram = 0 if capacity is None else 2 * int(capacity) ** 2 * item
  batch = int(rollouts) * int(steps) * row * item
  return RunBytes(buffer=buffer, gram=gram, batch=batch, runs=int(runs), total=int(runs) * (buffer + gram + batch))


def estimate_run_bytes(iterations: int, rollouts: int, steps: int, obs_size: int, *, capacity: int | None = None,
                       runs: int = 1, dtype=None) -> int:
  """Bytes of the arrays a run's static settings fix, times `runs` (module docstring).

  Args:
    iterations, rollouts, steps: T, I, J.
    obs_size: d_s.
    capacity: C of a learner with a C × C Gram matrix (None: none).
    runs: number of runs held at once (a sweep's batch).
    dtype: float dtype of the run (default: JAX's, float32 unless x64).
  """
  return run_bytes(iterations, rollouts, steps, obs_size, capacity=capacity, runs=runs, dtype=dtype).total


def host_available_bytes() -> int | None:
  """MemAvailable from /proc/meminfo, else free pages × page size, else None."""
  try:
    with open("/proc/meminfo") as f:
      for line in f:
        if line.startswith("MemAvailable:"):
          return int(line.split()[1]) * 1024
  except (OSError, ValueError, IndexError):
    pass
  try:
    return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
  except (ValueError, OSError, AttributeError):
    return None


def available_bytes(device=None) -> tuple[int | None, str]:
  """(bytes free for a run, where) on `device` (default: the first JAX device).

  An accelerator's ``bytes_limit − bytes_in_use`` when it reports `memory_stats()`;
  the host's available memory for the CPU (or when the device reports nothing).
  """
  if device is None:
    import jax

    device = jax.devices()[0]
  if getattr(device, "platform", "cpu") != "cpu":
    try:
      stats = device.memory_stats() or {}
    except Exception:  # backends without memory_stats raise various errors
      stats = {}
    if "bytes_limit" in stats:
      return int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0)), f"{device.device_kind} memory"
  return host_available_bytes(), "host memory (MemAvailable)"


def _gib(n: int) -> str:
  return f"{n / 2**30:.3g} GiB"


def check_run_fits(iterations: int, rollouts: int, steps: int, obs_size: int, *, capacity: int | None = None,
                   runs: int = 1, dtype=None, available: int | None = None, where: str | None = None) -> RunBytes:
  """Raises ValueError when the estimate exceeds the available memory; returns the parts.

  `available` (bytes) and `where` default to `available_bytes()`; with nothing known the
  check passes.
  """
  parts = run_bytes(iterations, rollouts, steps, obs_size, capacity=capacity, runs=runs, dtype=dtype)
  if available is None:
    available, found = available_bytes()
    where = where or found
  if available is None or parts.total <= available:
    return parts
  gram = f" + Gram and factor 2·C² = 2·{capacity}² ({_gib(parts.gram)})" if capacity is not None else ""
  raise ValueError(
    f"the run needs at least {_gib(parts.total)} ({parts.total} bytes): buffer T·I·J·(2·obs+2) = "
    f"{iterations}·{rollouts}·{steps}·{2 * int(obs_size) + 2} numbers ({_gib(parts.buffer)}){gram} "
    f"+ batch ({_gib(parts.batch)}), × {runs} run(s); only {_gib(available)} of {where or 'memory'} is available: "
    "lower --iterations/--rollouts/--steps, --capacity or the number of runs")


def compiled_memory_bytes(compiled) -> dict:
  """XLA's memory analysis of a compiled program (bytes): argument, output, temp,
  generated_code and their peak estimate (argument + output + temp); {} where the
  backend gives none."""
  try:
    mem = compiled.memory_analysis()
  except Exception:  # not every backend implements it
    return {}
  if mem is None:
    return {}
  out = {k: int(getattr(mem, f"{k}_size_in_bytes", 0)) for k in ("argument", "output", "temp", "generated_code")}
  out["peak_estimate"] = out["argument"] + out["output"] + out["temp"]
  return out
