"""Memory a run needs, estimated before anything is allocated.

A run that cannot fit fails late and badly: a 10^8-slot dictionary (a 10^8 × 10^8 Gram
matrix) stalls in the allocator, a buffer of 10^9 iterations dies with
RESOURCE_EXHAUSTED after the setup, and so does an RBF grid of 10^5 centres per dimension.

`learner_run_bytes(spec, learner, config)` is the estimate of the library: `make_trainer`
calls it (through `check_learner_run_fits`) before the first compile, `run_sweep` again for
the sweep's B runs, and `dpp-train` for its runs. Per run it counts

  - the sample buffer: T·I·J rows of (s, a, r, s'), 2·d_s + 2 numbers each;
  - one iteration's batch: I·J rows of 2·d_s + 2 numbers;
  - the learner's state, exactly: `jax.eval_shape(learner.init)` (no allocation), which
    holds a kernel dictionary's [C, C] Gram, an RBF grid's [M] weights, the dual form's
    stored samples, a network's parameters and optimiser state;
  - the largest matrices its fit forms (`fit_bytes`, from the learner's static
    configuration): a kernel learner's C × C Gram and factor (2·C², C the dictionary's
    capacity); SADPP / LSPI / LSPE primal on an RBF grid of M features, the M × M normal
    equations and factor (2·M²) and the batch's dense features (I·J·M); their dual form,
    the C × C sample Gram and factor (2·C²); LUDPP / LULSPI, the active block's cap × cap
    system and factor (2·cap²; the dual: 2·N² over the N buffer rows, and N·block for the
    Gram's column block); a deep learner, gradients of its parameters' size and a
    minibatch's activations;

times the number of runs, at the run dtype's item size.

`estimate_run_bytes` is the older, learner-blind form, still exact for what it counts
(buffer, batch and a capacity C's 2·C²):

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


class LearnerBytes(NamedTuple):
  """A learner's part of the estimate, in bytes per run (`learner_bytes`).

  Attributes:
    state: its state (`jax.eval_shape(learner.init)`; 0 where that cannot be traced).
    fit: the largest matrices its fit forms (`fit_bytes`).
    fit_what: what `fit` counts, as a formula with the sizes (for the error message).
  """

  state: int
  fit: int
  fit_what: str


def _tree_bytes(tree) -> int:
  import jax

  return sum(int(np.prod(x.shape, dtype=object)) * np.dtype(x.dtype).itemsize for x in jax.tree.leaves(tree))


def state_bytes(learner) -> int:
  """Bytes of `learner.init`'s state, from `jax.eval_shape` (nothing is allocated or
  compiled); 0 when it cannot be traced (a shape past what JAX can describe: the fit's
  estimate, `fit_bytes`, then carries the refusal)."""
  import jax
  import jax.numpy as jnp

  from dpp_jax.hparams import HParams

  scalar = jax.ShapeDtypeStruct((), jnp.result_type(float))
  try:
    state = jax.eval_shape(learner.init, jax.ShapeDtypeStruct((2,), jnp.uint32), HParams(*[scalar] * len(HParams._fields)))
  except Exception:  # e.g. OverflowError for a grid of 10^50 features; fit_bytes still counts it
    return 0
  return _tree_bytes(state)


def fit_bytes(learner, obs_size: int, num_actions: int, *, samples_per_iteration: int, buffer_capacity: int,
              state: int = 0, dtype=None) -> tuple[int, str]:
  """(bytes, formula) of the largest matrices `learner.fit` forms (module docstring), from
  its static configuration; (0, "") for a learner this module does not know (its state
  is still counted) unless its config has an int ``capacity`` C (then 2·C²)."""
  from dpp_jax.learners.deep import DeepConfig
  from dpp_jax.learners.kernel import KernelConfig
  from dpp_jax.learners.linear import LinearConfig
  from dpp_jax.learners.ludpp import LUDPPConfig

  item, config, name = _itemsize(dtype), learner.config, learner.name
  if isinstance(config, KernelConfig):
    c = int(config.capacity)
    return 2 * c * c * item, f"{name}'s Gram and factor 2·C² = 2·{c}²"
  if isinstance(config, LinearConfig):
    if config.solver == "dual":
      c = int(config.capacity)
      return 2 * c * c * item, f"{name}'s dual Gram and factor 2·C² = 2·{c}²"
    m = int(config.grid.size)
    return (2 * m * m + int(samples_per_iteration) * m) * item, (
      f"{name}'s normal equations and factor 2·M² = 2·{m}² (M = {' × '.join(map(str, config.grid.shape))} RBFs) "
      f"+ the batch's features I·J·M")
  if isinstance(config, LUDPPConfig):
    if config.solver == "dual":
      n = int(buffer_capacity)
      return (2 * n * n + n * int(config.block)) * item, f"{name}'s dual Gram and factor 2·N² = 2·{n}² (N = T·I·J)"
    c = int(config.capacity)
    return 2 * c * c * item, f"{name}'s active system and factor 2·cap² = 2·{c}² (--active-capacity)"
  if isinstance(config, DeepConfig):
    rows = int(config.batch_size)
    activations = 2 * rows * (int(obs_size) + sum(int(h) for h in config.hidden) + int(num_actions)) * item
    return state + activations, f"{name}'s gradients and optimiser temporaries (the state's size) + activations"
  capacity = getattr(config, "capacity", None)
  if isinstance(capacity, int) and not isinstance(capacity, bool):
    return 2 * capacity * capacity * item, f"{name}'s Gram and factor 2·C² = 2·{capacity}²"
  return 0, ""


def learner_bytes(learner, obs_size: int, num_actions: int, *, samples_per_iteration: int, buffer_capacity: int,
                  dtype=None) -> LearnerBytes:
  """The learner's part of the estimate per run: its state and its fit's largest matrices."""
  state = state_bytes(learner)
  fit, what = fit_bytes(learner, obs_size, num_actions, samples_per_iteration=samples_per_iteration,
                        buffer_capacity=buffer_capacity, state=state, dtype=dtype)
  return LearnerBytes(state=state, fit=fit, fit_what=what)


class LearnerRunBytes(NamedTuple):
  """The parts of `learner_run_bytes`, in bytes per run, and their total over all runs."""

  buffer: int
  batch: int
  learner_state: int
  fit: int
  fit_what: str
  runs: int
  total: int


def learner_run_bytes(spec, learner, config, *, runs: int = 1, buffer_capacity: int | None = None,
                      dtype=None) -> LearnerRunBytes:
  """Bytes of the arrays a run of `learner` on `spec` with `config` (a `TrainConfig`)
  holds, times `runs` (module docstring).

  Args:
    spec: the environment's `EnvSpec` (obs_size, the action table).
    learner: the `Learner`.
    config: the `TrainConfig` (T, I, J).
    runs: runs held at once (a sweep's B).
    buffer_capacity: rows of the sample buffer (default T·I·J).
    dtype: the run's float dtype (default JAX's).
  """
  item, obs_size = _itemsize(dtype), int(spec.obs_size)
  row = 2 * obs_size + 2
  per_iteration = int(config.rollouts) * int(config.steps)
  capacity = int(config.iterations) * per_iteration if buffer_capacity is None else int(buffer_capacity)
  part = learner_bytes(learner, obs_size, int(np.shape(spec.action_table)[0]), samples_per_iteration=per_iteration,
                       buffer_capacity=capacity, dtype=dtype)
  buffer, batch = capacity * row * item, per_iteration * row * item
  total = int(runs) * (buffer + batch + part.state + part.fit)
  return LearnerRunBytes(buffer=buffer, batch=batch, learner_state=part.state, fit=part.fit, fit_what=part.fit_what,
                         runs=int(runs), total=total)


def check_learner_run_fits(spec, learner, config, *, runs: int = 1, buffer_capacity: int | None = None, dtype=None,
                           available: int | None = None, where: str | None = None,
                           hint: str = "lower T, I, J, the learner's sizes or the number of runs, or pass "
                                       "make_trainer(..., check_memory=False) to skip this check") -> LearnerRunBytes:
  """Raises ValueError (one line: the parts, their sizes, what is available, `hint`) when
  `learner_run_bytes` exceeds the available memory; returns the parts.

  `available` (bytes) and `where` default to `available_bytes()`; with nothing known the
  check passes. The estimate is a lower bound, so only a run that cannot fit is refused.
  """
  parts = learner_run_bytes(spec, learner, config, runs=runs, buffer_capacity=buffer_capacity, dtype=dtype)
  if available is None:
    available, found = available_bytes()
    where = where or found
  if available is None or parts.total <= available:
    return parts
  fit = f" + {parts.fit_what} ({_gib(parts.fit)})" if parts.fit else ""
  T, I, J = int(config.iterations), int(config.rollouts), int(config.steps)
  raise ValueError(
    f"the run needs at least {_gib(parts.total)} ({parts.total} bytes): buffer T·I·J·(2·obs+2) = "
    f"{T}·{I}·{J}·{2 * int(spec.obs_size) + 2} numbers ({_gib(parts.buffer)}) + {learner.name}'s state "
    f"({_gib(parts.learner_state)}){fit} + batch ({_gib(parts.batch)}), × {parts.runs} run(s); only "
    f"{_gib(available)} of {where or 'memory'} is available: {hint}")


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
