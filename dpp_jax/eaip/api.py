"""Validated, batched entry points: fit DMPs and (Ea)IPs, estimate phases, predict.

Every function here checks its inputs as concrete NumPy values (finite, shapes, lengths,
DMP constants) and raises a ValueError naming the argument before anything is traced; the
jitted kernels behind them (`dpp_jax.eaip.dmp`, `.dtw`, `.ip`) stay pure. Arrays come back
as JAX arrays in float32 unless float64 inputs are given with x64 enabled.
"""

from __future__ import annotations

import functools
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from dpp_jax.eaip import dmp, dtw, ip
from dpp_jax.eaip.dmp import DMPConfig
from dpp_jax.eaip.ip import ParamGaussian, Prediction

MIN_OBSERVED = 3  # samples; fewer leave A.11's accelerations undefined


class IPModel(NamedTuple):
  """A fitted (Ea)IP: the prior over θ = [θ_1..θ_N, e] (A.7–A.8) and the DTW reference [T, N].

  ``n_env`` = 0 for a plain IP. ``thetas`` [S, P] are the demonstrations' parameter vectors.
  """

  prior: ParamGaussian
  reference: jax.Array
  thetas: jax.Array


def _float_array(name: str, value, ndim: int | None = None) -> np.ndarray:
  arr = np.asarray(value)
  if not np.issubdtype(arr.dtype, np.number) or np.iscomplexobj(arr):
    raise ValueError(f"{name} must be a real numeric array, got dtype {arr.dtype}")
  if ndim is not None and arr.ndim != ndim:
    raise ValueError(f"{name} must have {ndim} dimensions, got shape {arr.shape}")
  if arr.size == 0:
    raise ValueError(f"{name} is empty (shape {arr.shape})")
  if not np.all(np.isfinite(arr)):
    bad = np.argwhere(~np.isfinite(arr))[0]
    raise ValueError(f"{name} has a NaN or infinite entry at index {tuple(int(i) for i in bad)}")
  return arr


def _as_jax(arr: np.ndarray) -> jax.Array:
  return jnp.asarray(arr, dtype=jnp.float64 if arr.dtype == np.float64 and jax.config.jax_enable_x64 else jnp.float32)


def _positive(name: str, value) -> float:
  v = float(value)
  if not (np.isfinite(v) and v > 0):
    raise ValueError(f"{name} must be a finite positive number, got {value!r}")
  return v


def _demos(name: str, demos) -> np.ndarray:
  if isinstance(demos, (list, tuple)):
    lengths = {np.shape(d)[0] if np.ndim(d) else 0 for d in demos}
    if len(lengths) > 1:
      raise ValueError(f"{name}: every trajectory must have the same length (time-scale them first, A.6), got lengths {sorted(lengths)}")
  arr = _float_array(name, demos)
  if arr.ndim == 2:
    arr = arr[..., None]
  if arr.ndim != 3:
    raise ValueError(f"{name} must be [S, T, N] (or [S, T] for one DoF), got shape {arr.shape}")
  if arr.shape[1] < MIN_OBSERVED:
    raise ValueError(f"{name}: trajectories need at least {MIN_OBSERVED} samples, got {arr.shape[1]}")
  return arr


# ---------------------------------------------------------------- DMPs (A.1–A.4)

@functools.partial(jax.jit, static_argnames="config")
def _fit_dmps(demos: jax.Array, config: DMPConfig) -> jax.Array:
  return jax.vmap(jax.vmap(dmp.fit_weights, in_axes=(1, None)), in_axes=(0, None))(demos, config)


def fit_dmp(demo, config: DMPConfig = DMPConfig()) -> jax.Array:
  """DMP parameters θ_d = [w, g] of every DoF of one demonstration [T, N] (or [T]) → [N, M+1] (A.3–A.4)."""
  dmp.validate_config(config)
  arr = _float_array("demo", demo)
  squeeze = arr.ndim == 1
  arr = _demos("demo", arr[None])
  out = _fit_dmps(_as_jax(arr), config)[0]
  return out[0] if squeeze else out


@functools.partial(jax.jit, static_argnames=("n_steps", "config"))
def _rollouts(thetas, y0, n_steps, config):
  n_dofs = y0.shape[-1]
  return jax.vmap(ip.trajectory, in_axes=(0, 0, None, None, None))(thetas, y0, n_steps, n_dofs, config)


def rollout(theta, y0, n_steps: int, config: DMPConfig = DMPConfig()) -> jax.Array:
  """Integrate A.1 from rest at y0 and phase 1.

  theta [N, M+1] or flat θ [N(M+1)(+E)] (env entries ignored), y0 [N] → [n_steps, N];
  a leading batch axis on both gives [B, n_steps, N].
  """
  dmp.validate_config(config)
  if int(n_steps) != n_steps or n_steps < 1:
    raise ValueError(f"n_steps must be a positive integer, got {n_steps!r}")
  y0a = _float_array("y0", y0)
  th = _float_array("theta", theta)
  batched = y0a.ndim == 2
  y0b = y0a if batched else y0a[None]
  thb = th.reshape(y0b.shape[0], -1) if (batched or th.ndim == 2) else th[None]
  if thb.shape[0] != y0b.shape[0] or thb.shape[1] < y0b.shape[1] * (config.n_basis + 1):
    raise ValueError(f"theta of shape {th.shape} does not hold n_basis+1={config.n_basis + 1} parameters "
                     f"for each of the {y0b.shape[-1]} DoFs of y0 {y0a.shape}")
  out = _rollouts(_as_jax(thb), _as_jax(y0b), int(n_steps), config)
  return out if batched else out[0]


# ---------------------------------------------------------------- (Ea)IPs (A.6–A.8)

def fit(demos, config: DMPConfig = DMPConfig(), env=None) -> IPModel:
  """Fit an IP (``env`` None) or an EaIP (``env`` [S, E] or [S]) to demos [S, T, N] (A.6–A.8)."""
  dmp.validate_config(config)
  arr = _demos("demos", demos)
  s = arr.shape[0]
  if s < 2:
    raise ValueError(f"demos: need at least 2 demonstrations for a covariance (A.8), got {s}")
  env_arr = np.zeros((s, 0), arr.dtype)
  if env is not None:
    env_arr = _float_array("env", env)
    env_arr = env_arr[:, None] if env_arr.ndim == 1 else env_arr
    if env_arr.ndim != 2 or env_arr.shape[0] != s:
      raise ValueError(f"env must be [S, E] with S={s} (one row per demonstration), got shape {np.shape(env)}")
  thetas = _fit_dmps(_as_jax(arr), config).reshape(s, -1)
  thetas = jnp.concatenate([thetas, _as_jax(env_arr).astype(thetas.dtype)], axis=1)
  return IPModel(ip.fit_gaussian(thetas), jnp.mean(_as_jax(arr), axis=0), thetas)


def n_env(model: IPModel, config: DMPConfig) -> int:
  """E, the number of environmental parameters of ``model`` (0 for an IP)."""
  return model.prior.mean.shape[0] - model.reference.shape[1] * (config.n_basis + 1)


# ---------------------------------------------------------------- phase (A.5) and prediction (A.9–A.14)

def _queries(queries, lengths, n_cols: int, max_len: int | None):
  """Validate padded queries [B, Tq, d] (or a list of [T_b, d] arrays) and their lengths [B]."""
  if isinstance(queries, (list, tuple)) and lengths is None:
    qs = [_float_array(f"queries[{b}]", q) for b, q in enumerate(queries)]
    qs = [q[:, None] if q.ndim == 1 else q for q in qs]
    if not qs:
      raise ValueError("queries is empty")
    lens = np.array([q.shape[0] for q in qs])
    pad = np.zeros((len(qs), lens.max(), qs[0].shape[1]), np.result_type(*qs))
    for b, q in enumerate(qs):
      if q.shape[1] != qs[0].shape[1]:
        raise ValueError(f"queries[{b}] has {q.shape[1]} columns, queries[0] has {qs[0].shape[1]}")
      pad[b, : q.shape[0]] = q
    arr = pad
  else:
    arr = _float_array("queries", queries)
    if arr.ndim == 2:
      arr = arr[None]
    if arr.ndim != 3:
      raise ValueError(f"queries must be [B, Tq, d], got shape {arr.shape}")
    lens = np.full(arr.shape[0], arr.shape[1]) if lengths is None else np.asarray(lengths)
    if lens.shape != (arr.shape[0],) or not np.issubdtype(lens.dtype, np.integer):
      raise ValueError(f"lengths must be [B]={arr.shape[0]} integers, got {np.asarray(lengths)!r}")
  if arr.shape[2] != n_cols:
    raise ValueError(f"queries have {arr.shape[2]} columns, expected {n_cols} (one per observed DoF)")
  if np.any(lens < MIN_OBSERVED) or np.any(lens > arr.shape[1]):
    raise ValueError(f"lengths must lie in [{MIN_OBSERVED}, {arr.shape[1]}] (the padded query length), got "
                     f"min {lens.min()}, max {lens.max()}")
  if max_len is not None and lens.max() > max_len:
    raise ValueError(f"queries: an observation of {lens.max()} samples is longer than the reference ({max_len})")
  return arr, lens.astype(np.int32)


@functools.partial(jax.jit, static_argnames="config")
def _phases(reference, queries, lengths, config):
  t_star, dist = jax.vmap(dtw.open_end_dtw, in_axes=(0, None, 0))(queries, reference, lengths)
  return t_star, dmp.phase(t_star, config), dist


def estimate_phase(reference, queries, lengths=None, config: DMPConfig = DMPConfig()):
  """A.5 for many queries at once: (t* [B] int32, x* [B], open-end DTW distance [B]).

  reference [T, d]; queries [B, Tq, d] zero-padded with ``lengths`` [B], or a list of [T_b, d].
  """
  dmp.validate_config(config)
  ref = _float_array("reference", reference)
  ref = ref[:, None] if ref.ndim == 1 else ref
  if ref.ndim != 2:
    raise ValueError(f"reference must be [T, d], got shape {ref.shape}")
  q, lens = _queries(queries, lengths, ref.shape[1], None)
  return _phases(_as_jax(ref), _as_jax(q), jnp.asarray(lens), config)


@functools.partial(jax.jit, static_argnames=("observed", "config"))
def _predict(prior, reference, queries, lengths, env, noise_var, env_noise_var, observed, config):
  one = functools.partial(ip.predict_one, observed=observed, config=config)
  return jax.vmap(one, in_axes=(None, None, 0, 0, 0, None, None))(
    prior, reference, queries, lengths, env, noise_var, env_noise_var)


def predict(model: IPModel, queries, lengths=None, *, observed: Sequence[int], config: DMPConfig = DMPConfig(),
            env=None, noise_var: float = 1.0, env_noise_var: float = 1e-4) -> Prediction:
  """Posteriors p(θ | Y*, e) (A.9–A.14) for a batch of partial observations, one compiled call.

  queries [B, Tq, len(observed)] (zero padded, ``lengths`` [B]) or a list of [T_b, len(observed)]:
  the observed (human) DoFs, indices ``observed`` into the model's N DoFs; env [B, E] (or [E],
  shared) for an EaIP, None for an IP. ``noise_var`` is σ² of A.10 (forcing units),
  ``env_noise_var`` the variance of e's observation. Returns a batched `Prediction`.
  """
  dmp.validate_config(config)
  n_dofs = model.reference.shape[1]
  obs = tuple(int(i) for i in observed)
  if not obs or len(set(obs)) != len(obs) or min(obs) < 0 or max(obs) >= n_dofs:
    raise ValueError(f"observed must be distinct DoF indices in [0, {n_dofs}), got {observed!r}")
  q, lens = _queries(queries, lengths, len(obs), model.reference.shape[0])
  b = q.shape[0]
  e = n_env(model, config)
  if e < 0:
    raise ValueError(f"config.n_basis={config.n_basis} does not match the model's parameter count")
  if env is None:
    if e:
      raise ValueError(f"env is required: the model is an EaIP with {e} environmental parameter(s)")
    env_arr = np.zeros((b, 0), np.float32)
  else:
    env_arr = _float_array("env", env)
    env_arr = np.broadcast_to(env_arr, (b, env_arr.shape[-1])) if env_arr.ndim == 1 else env_arr
    if env_arr.shape != (b, e):
      raise ValueError(f"env must be [B, E] = [{b}, {e}] (or [E]), got shape {np.shape(env)}")
  nv = _positive("noise_var", noise_var)
  env_nv = _positive("env_noise_var", env_noise_var)
  dtype = model.prior.mean.dtype
  return _predict(model.prior, model.reference, _as_jax(q).astype(dtype), jnp.asarray(lens),
                  _as_jax(env_arr).astype(dtype), jnp.asarray(nv, dtype), jnp.asarray(env_nv, dtype), obs, config)


def sample_posterior(posterior: ParamGaussian, key: jax.Array, n: int) -> jax.Array:
  """n draws from one (unbatched) posterior → [n, P] (exact for rank-deficient covariance)."""
  if int(n) != n or n < 1:
    raise ValueError(f"n must be a positive integer, got {n!r}")
  if posterior.mean.ndim != 1:
    raise ValueError(f"posterior must be unbatched (mean [P]), got mean shape {posterior.mean.shape}")
  return ip.sample(posterior, key, int(n))


@jax.jit
def _dtw_distances(a, b):
  return jax.vmap(dtw.dtw_distance)(a, b)


def dtw_distances(a, b) -> jax.Array:
  """Closed-end DTW distance between paired trajectories a [B, T, d] and b [B, T', d] → [B]."""
  aa, bb = _float_array("a", a, 3), _float_array("b", b, 3)
  if aa.shape[0] != bb.shape[0] or aa.shape[2] != bb.shape[2]:
    raise ValueError(f"a {aa.shape} and b {bb.shape} must pair up: same batch and sample size")
  return _dtw_distances(_as_jax(aa), _as_jax(bb))
