"""Dynamic hyperparameters and their validation.

Hyperparameters that do not change array shapes (η, η_explore, γ, σ, TOL, kernel
bandwidths, β) live in one `HParams` pytree of arrays. `make_train` closes over static
configuration only, so `jax.vmap(train)(keys, hparams)` sweeps any of these without
recompiling or editing anything. Every learner reads the fields it uses and ignores
the rest (Table 5.1: the algorithms differ in the KL term and the update type, not in
their inputs).

What is checked (the same rules on the host and in a compiled program):

  - each value is finite and in its field's range (`_RANGES`: η > 0, 0 < γ < 1, ...);
  - AFTER the cast to the dtype the run computes in (`run_dtype()`: float32 unless x64
    is on): a value valid in float64 may overflow to ∞ (η_explore = 1e39), round onto
    a boundary (γ = 0.999999999 is 1.0 in float32, η = 1e-50 is 0) or be subnormal
    (|v| < finfo.tiny, 1.2e-38 in float32; XLA flushes subnormals to 0), and is refused;
  - the squares the learners form, σ² (the ridge σ²·N·I) and ρ² (kernels divide by ρ_d²),
    must be finite and, when nonzero, normal: σ ≤ √max, ρ ≥ √tiny (1.8e19 and 1.1e-19 in
    float32). Other products (η·Ψ, η_explore·Ψ) depend on the reward scale and are not
    bounded here; a run whose numbers overflow raises the ``nan`` metric.

`validate_hparams` checks concrete values (Python scalars or arrays of any shape, e.g. a
sweep's batch) before anything is traced and raises a one-line ValueError naming the
field and its allowed range. Under a JAX transformation the values are tracers, which it
skips; for those, `hparams_violations(hparams)` computes the same checks inside the
program as an int32 bitmask (bit i set: field ``HParams._fields[i]`` is invalid), meant
to be returned as the metric ``invalid_hparams``; `raise_if_invalid(metrics_or_mask)` (the
checked mode of a jitted run, exported as ``dpp_jax.raise_if_invalid``) turns a nonzero
mask, fetched to the host, into the same ValueError::

  mask = jax.jit(hparams_violations)(HParams(eta=-1.0).as_arrays())
  raise_if_invalid(mask)  # ValueError: invalid hyperparameter(s) eta ...: allowed eta > 0

`check_hparams_shapes(hparams, spec, batch_shape)` checks the leaves' shapes against an
environment (bandwidths scalar or one per state / action dimension, every other field
scalar per run). Shapes are static, so it works on tracers too: the training loop calls it
on entry, inside `jax.jit` and per run inside `jax.vmap`, before anything compiles.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike



class HParams(NamedTuple):
  """Dynamic hyperparameters (each a scalar, or batched along leading axes for sweeps).

  The defaults are a neutral starting point for a new environment, not a recipe for any
  task: the settings that learn a task are its environment's (`env.recipe()`,
  `dpp_jax.from_recipe`), and `env.recipe("thesis")` has the values the thesis states.

  Attributes:
    eta: η > 0, inverse temperature of the KL term (eqs. 3.2, 3.14–3.17).
    eta_explore: η_explore ≥ 0, inverse temperature of soft-max exploration
      (eqs. 3.26, 5.9); 0 explores uniformly.
    gamma: discount γ ∈ (0, 1).
    sigma: ridge regulariser σ ≥ 0; the fit uses σ²·N·I (Alg. 4 line 13) or σ²·I
      (eqs. 5.1–5.3), as the learner's configuration says (`KernelConfig.regularizer`).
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


# Fields whose square the learners form (σ²·N·I in the ridge; 1/ρ_d² in the kernels).
_SQUARED = {"sigma": "sigma**2", "state_bandwidth": "state_bandwidth**2 (the kernels divide by it)",
            "action_bandwidth": "action_bandwidth**2 (the kernels divide by it)"}


def run_dtype(dtype=None) -> np.dtype:
  """The float dtype a run computes in: `dtype`, else JAX's default (float32 unless x64)."""
  return np.dtype(dtype if dtype is not None else jnp.result_type(float))


def _is_traced(value: Any) -> bool:
  return isinstance(value, jax.core.Tracer)


def _limits(dtype) -> tuple[float, float, float, float]:
  """(tiny, max, √tiny, √max) of a float dtype, as Python floats."""
  info = np.finfo(dtype)
  tiny, big = float(info.tiny), float(info.max)
  return tiny, big, math.sqrt(tiny), math.sqrt(big)


def _valid(name: str, v, xp, dtype):
  """Elementwise: `v` (already in `dtype`) is finite, in range, normal if nonzero, and
  its square (for σ and the bandwidths) is finite and normal. `xp` is np or jnp."""
  tiny, _, sqrt_tiny, sqrt_big = _limits(dtype)
  predicate, _ = _RANGES[name]
  mag = xp.abs(v)
  ok = xp.isfinite(v) & predicate(v) & ((v == 0) | (mag >= tiny))
  if name in _SQUARED:
    ok = ok & (mag <= sqrt_big) & ((v == 0) | (mag >= sqrt_tiny))
  return ok


def _first(arr: np.ndarray, bad: np.ndarray) -> str:
  """The first flagged value, printed exactly (``0.999999999``, not ``1``)."""
  return repr(float(arr[bad].flat[0]))


def _field_problem(name: str, value: Any, dtype: np.dtype) -> str | None:
  """A one-line description of what is wrong with one field's (concrete) values, or None."""
  try:
    arr = np.asarray(value, dtype=np.float64)
  except (TypeError, ValueError):
    return f"{name} must be a number or an array of numbers, got {value!r}"
  if arr.size == 0:
    return f"{name} is empty"
  if not np.all(np.isfinite(arr)):
    return f"{name} must be finite, got {value!r}"
  predicate, allowed = _RANGES[name]
  bad = ~predicate(arr)
  if np.any(bad):
    return f"{name}={_first(arr, bad)} is out of range: allowed {allowed}"
  tiny, big, sqrt_tiny, sqrt_big = _limits(dtype)
  with np.errstate(over="ignore", under="ignore"):
    cast = arr.astype(dtype)
  kind = np.dtype(dtype).name
  or_zero = " or 0" if bool(predicate(np.float64(0.0))) else ""
  bad = ~np.isfinite(cast)
  if np.any(bad):
    return (f"{name}={_first(arr, bad)} overflows to inf in {kind} (the run's dtype): "
            f"allowed {allowed} and {name} <= {big:g}")
  bad = ~predicate(cast)
  if np.any(bad):
    return (f"{name}={_first(arr, bad)} rounds to {_first(cast, bad)} in {kind} (the run's dtype): "
            f"allowed {allowed} after rounding to {kind}")
  bad = (cast != 0) & (np.abs(cast) < tiny)
  if np.any(bad):
    return (f"{name}={_first(arr, bad)} is subnormal in {kind} (XLA flushes it to 0): "
            f"allowed {allowed} and {name} >= {tiny:g}{or_zero}")
  if name in _SQUARED:
    square = _SQUARED[name]
    bad = np.abs(cast) > sqrt_big
    if np.any(bad):
      return f"{name}={_first(arr, bad)}: {square} overflows {kind}: allowed {allowed} and {name} <= {sqrt_big:g}"
    bad = (np.abs(cast) < sqrt_tiny) & (cast != 0)
    if np.any(bad):
      return (f"{name}={_first(arr, bad)}: {square} underflows {kind}: allowed {allowed} and "
              f"{name} >= {sqrt_tiny:g}{or_zero}")
  return None


def validate_hparams(hparams: HParams, dtype=None) -> HParams:
  """Raises ValueError naming the first invalid hyperparameter (module docstring).

  Each value is checked in float64 and again after the cast to `dtype` (default:
  `run_dtype()`, the dtype the run computes in). Tracers (values inside jit/vmap) are
  skipped: validate before transforming, or use `hparams_violations` in the program.
  """
  if not isinstance(hparams, HParams):
    raise TypeError(f"hparams must be dpp_jax.HParams, got {type(hparams).__name__}")
  dtype = run_dtype(dtype)
  for name, value in zip(HParams._fields, hparams):
    if _is_traced(value):
      continue
    problem = _field_problem(name, value, dtype)
    if problem is not None:
      raise ValueError(problem)
  return hparams


def hparams_violations(hparams: HParams, batch_ndim: int = 0) -> jax.Array:
  """The checks of `validate_hparams` as a jittable int32 bitmask (tracers welcome).

  Bit i is set when any element of field ``HParams._fields[i]`` is invalid (non-finite,
  out of range, subnormal, or with an overflowing/underflowing square; module
  docstring). Values are checked in their own float dtype (Python scalars in
  `run_dtype()`), which inside a run is the dtype it computes in.

  Args:
    hparams: HParams of arrays or tracers.
    batch_ndim: leading axes kept in the result (0: one mask for everything; 1 on a
      sweep's [B]-leading hparams: a [B] mask, one per run). Under `jax.vmap` each run
      gets its own mask with the default 0.

  Returns:
    int32 array of shape ``batch_shape``; 0 when every value is valid.
  """
  if not isinstance(hparams, HParams):
    raise TypeError(f"hparams must be dpp_jax.HParams, got {type(hparams).__name__}")
  mask = None
  for bit, (name, value) in enumerate(zip(HParams._fields, hparams)):
    v = jnp.asarray(value)
    if not jnp.issubdtype(v.dtype, jnp.floating):
      v = v.astype(jnp.result_type(float))
    ok = _valid(name, v, jnp, v.dtype)
    ok = ok.reshape(ok.shape[:batch_ndim] + (-1,)).all(axis=-1) if ok.ndim > batch_ndim else ok
    term = jnp.where(ok, jnp.int32(0), jnp.int32(1 << bit))
    mask = term if mask is None else mask | term
  return mask


def violation_fields(mask) -> list[str]:
  """The field names whose bits are set anywhere in an `hparams_violations` mask."""
  flat = np.asarray(jax.device_get(mask)).astype(np.int64).reshape(-1)
  bits = int(np.bitwise_or.reduce(flat)) if flat.size else 0
  return [name for i, name in enumerate(HParams._fields) if bits & (1 << i)]


def raise_if_invalid(metrics, key: str = "invalid_hparams") -> None:
  """The checked mode of a compiled run: raises ValueError if its hyperparameters were invalid.

  Under `jax.jit` or `jax.vmap` the hyperparameters are tracers that `validate_hparams`
  cannot see; the training loop computes the same checks inside the program
  (`hparams_violations`) and returns them as ``metrics["invalid_hparams"]``, and the run
  goes on to its end. Call this on the metrics the program returns (a single run's [T],
  a sweep's [B, T], a chunk's, on the device or the host)::

    state, metrics = jax.jit(train)(key, hparams)
    dpp_jax.raise_if_invalid(metrics)  # ValueError: invalid hyperparameter(s) eta in run(s) [1] ...

  Args:
    metrics: a metrics dict holding the mask under `key` (with ``"iteration"`` beside it,
      the runs are told apart from the iterations: [T] is one run, [B, T] a batch), or the
      mask itself (any shape; a leading axis longer than 1 is read as runs).
    key: the mask's entry in `metrics`.

  Raises:
    KeyError: a dict without `key` (the loop does not compute the check).
    ValueError: some bit is set; one line naming the fields, their allowed ranges and
      (for a batch) the runs and the first iteration that carries the flag.
  """
  mask, iteration = metrics, None
  if isinstance(metrics, dict):
    if key not in metrics:
      raise KeyError(f"metrics have no {key!r} entry: return hparams_violations(hparams) as that metric")
    mask, iteration = metrics[key], metrics.get("iteration")
  host = np.asarray(jax.device_get(mask))
  names = violation_fields(host)
  if not names:
    return
  # The runs' axis: the leading one of a [B, T] mask (``iteration`` has the mask's shape);
  # a [T] mask of one run has none. Without ``iteration``, a leading axis > 1 counts as runs.
  run_axis = host.ndim >= 1 and host.shape[0] > 1 if iteration is None else host.ndim >= 2
  where = ""
  if run_axis:
    per_run = host.reshape(host.shape[0], -1).any(axis=1)
    where = f" in run(s) {np.flatnonzero(per_run).tolist()}"
  if iteration is not None:
    its = np.broadcast_to(np.asarray(jax.device_get(iteration)), host.shape)
    where += f" (from iteration {int(its[host != 0].min())})"
  dtype = run_dtype().name
  ranges = "; ".join(f"{n}: allowed {_RANGES[n][1]}" for n in names)
  raise ValueError(f"invalid hyperparameter(s) {', '.join(names)}{where} (found inside the compiled run, "
                   f"checked in {dtype}: finite, in range, not subnormal): {ranges}")



def check_hparams_shapes(hparams: HParams, spec, batch_shape=()) -> HParams:
  """Raises ValueError naming a field whose shape does not fit the environment `spec`.

  Per run, `state_bandwidth` is a scalar or [spec.obs_size], `action_bandwidth` a scalar
  or [d_a] (the width of `spec.action_table`), and every other field a scalar; each leaf
  has `batch_shape` (e.g. a sweep's ``(B,)``) as its leading axes. Works on arrays,
  tracers and ShapeDtypeStructs (only shapes are read).
  """
  if not isinstance(hparams, HParams):
    raise TypeError(f"hparams must be dpp_jax.HParams, got {type(hparams).__name__}")
  batch = tuple(int(b) for b in batch_shape)
  obs_size = int(spec.obs_size)
  action_dim = int(np.shape(spec.action_table)[1])
  vectors = {"state_bandwidth": (obs_size, f"observation dimension of {spec.name}"),
             "action_bandwidth": (action_dim, f"action dimension of {spec.name}, the action table's width")}
  for name, value in zip(HParams._fields, hparams):
    shape = tuple(getattr(value, "shape", None) if hasattr(value, "shape") else np.shape(value))
    if shape[:len(batch)] != batch:
      raise ValueError(f"hparams.{name} has shape {list(shape)}: its leading axes must be the batch shape {list(batch)}")
    per_run = shape[len(batch):]
    if name in vectors:
      size, what = vectors[name]
      if per_run not in ((), (size,)):
        raise ValueError(f"hparams.{name} has shape {list(per_run)} per run: allowed a scalar or [{size}] "
                         f"(one per {what})")
    elif per_run != ():
      raise ValueError(f"hparams.{name} has shape {list(per_run)} per run: allowed a scalar (sweep values with a "
                       f"grid or jax.vmap over a batch, not a vector in one run)")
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
