"""Deep DPP: action preferences Ψ(s, ·) as a neural network trained with optax.

The thesis's approximate DPP (SADPP, Alg. 4; KDPP, Alg. 6) refits Ψ every iteration to
the sampled DPP operator of the previous iterate over all reused samples,

    y_n = OΨ_k(s_n, a_n) = Ψ_k(s_n, a_n) + r_n + γ M_ηΨ_k(s'_n) − M_ηΨ_k(s_n)   (eq. 3.17),

by least squares (eq. 3.23). Here the regressor is a small MLP with one output per action
(Ψ(s, ·) = f_θ(s / obs_scale) ∈ R^A, so the M_η and L_η of all actions are one forward
pass) and the least-squares solve is replaced by a fixed number of minibatch steps of an
optax optimiser on the same squared error, warm-started from θ_k:

    θ_{k+1} ≈ argmin_θ (1/N) Σ_n ℓ(f_θ(s_n)[a_n], y_n),   y from a frozen copy of θ_k.

`deep_fqi` is the "no KL term" cell of Table 5.1 for networks: fitted Q-iteration with the
greedy target y_n = r_n + γ max_a Q_k(s'_n, a), otherwise the same code.

One iteration (`fit`), given the sample-reuse buffer (N = `buffer.size` filled rows, of
which the quarantined ones, non-finite samples stored as zeros by `dpp_jax.buffer`, are
left out of everything below) and the iteration's new batch:
  1. targets y [N] of the frozen previous iterate (`targets`, over the filled rows only);
  2. target statistics (μ, σ) and, with ``target_norm="iteration"``, the output layer
     rescaled so that the network's output in the new units is still Ψ_k (`rescale_output`);
  3. `DeepConfig.steps` optimiser steps (`sgd_step`, a `lax.scan`) on minibatches drawn
     uniformly from the valid rows, each step scaled by −`hparams.learning_rate`;
     a step that makes any parameter non-finite is dropped (last good parameters and
     optimiser state kept) and raises the ``nan`` flag;
  4. metrics (same keys every iteration): the Bellman error of eq. 5.10, the target
     statistics, the action gaps and the fit's residual (the numerics diagnostic).

Numerics. DPP's action gaps grow like k·(gaps of Q*) (the Ψ_k − kQ* view of §3.2: the
policy sharpens because the preferences separate), so the raw regression targets grow in
spread from iteration to iteration, and a network with fixed-scale initialisation and a
fixed learning rate regresses on ever larger numbers. The options, all inside DPP's
framework (they change how the regression is solved, never the target OΨ_k):
  - `target_norm`: ``"iteration"`` (default) regresses z = (y − μ)/σ with μ, σ the mean
    and standard deviation of this iteration's targets over the buffer, and reads
    Ψ = μ + σ·f_θ; the output layer is rescaled when (μ, σ) change ("preserve outputs",
    PopArt, van Hasselt et al. 2016), so the warm start is Ψ_k exactly and the step size
    means the same thing at every iteration. ``"none"`` regresses y itself.
  - `loss`: ``"mse"`` (default; the thesis's least squares) or ``"huber"`` (quadratic
    within `huber_delta` of the target, in the regression's units, linear beyond: large
    residuals of a growing target stop dominating the gradient, at the price of fitting
    a median-like rather than the mean target).
  - `target_clip`: > 0 clips z to ±target_clip (outliers of the normalised target; 0 = off).
The metrics ``target_std``, ``action_gap`` and ``action_gap_max`` show the growth per
iteration; ``fit_rmse`` (raw units) against ``target_std`` shows whether the regression
keeps up. docs/results/deep_dpp.md has the measured comparison that chose the defaults.

No flax: the network is one small MLP (a list of (W, b) pairs and a loop of
`x @ W + b`), which does not justify a dependency; plain pytrees also checkpoint and vmap
with nothing more than the library already does. The state, the optimiser state included,
is a NamedTuple of arrays, saved and resumed by `dpp_jax.checkpoint` like every learner's.

Bad settings raise ValueError naming the argument when the learner is built (before any
compilation): a non-positive step count or batch size, a hidden width < 1, a network whose
output size is not the number of actions; a non-positive `learning_rate` is refused by
`validate_hparams` (range in `dpp_jax.hparams`) before the training loop is traced.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from dpp_jax import operators
from dpp_jax.buffer import Buffer, Transitions, buffer_valid_mask, filled_mask, masked_mean, newest_rows, valid_mean
from dpp_jax.env import EnvSpec
from dpp_jax.hparams import HParams, check_positive_int
from dpp_jax.learners.base import Learner, target_range_for

Target = Literal["dpp", "greedy"]
TARGETS = ("dpp", "greedy")
TARGET_NORMS = ("iteration", "none")
LOSSES = ("mse", "huber")


# ----------------------------------------------------------------------------- network


def mlp_init(key, sizes):
  """Parameters of an MLP with layer sizes (d_in, h_1, …, h_L, A): a list of (W, b).

  Hidden layers: He-normal weights (ReLU), zero biases. The output layer is zero, so
  Ψ_0 ≡ 0 as in Alg. 6 line 1 (KDPP starts from α = 0) and the first policy is uniform.

  Args:
    key: PRNG key.
    sizes: layer widths, input first, output last (at least two entries).

  Returns:
    [(W [sizes[i], sizes[i+1]], b [sizes[i+1]]) for each layer].
  """
  dtype = jnp.result_type(float)
  keys = jax.random.split(key, max(len(sizes) - 1, 1))
  params = []
  for i, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:])):
    if i == len(sizes) - 2:
      w = jnp.zeros((fan_in, fan_out), dtype)
    else:
      w = jax.random.normal(keys[i], (fan_in, fan_out), dtype) * jnp.sqrt(jnp.asarray(2.0 / fan_in, dtype))
    params.append((w, jnp.zeros((fan_out,), dtype)))
  return params


def mlp_apply(params, x):
  """f_θ(x): [d_in] -> [A], ReLU between layers, linear output (vmap for batches)."""
  for w, b in params[:-1]:
    x = jax.nn.relu(x @ w + b)
  w, b = params[-1]
  return x @ w + b


class Network(NamedTuple):
  """A network as two pure functions: `init(key) -> params`, `apply(params, x [d_s]) -> [A]`.

  Custom networks must end in a dense layer stored as ``params[-1] = (W [h, A], b [A])``
  (the form `mlp_init` returns), which `rescale_output` adjusts.
  """

  init: Callable[[Any], Any]
  apply: Callable[[Any, jax.Array], jax.Array]


# ----------------------------------------------------------------------------- config, state


@dataclasses.dataclass(frozen=True)
class DeepConfig:
  """Static configuration of a deep learner (shapes and loop lengths; saved with checkpoints).

  Attributes:
    hidden: hidden layer widths of the MLP ((): a linear map of the scaled observation).
    target: ``"dpp"`` (OΨ_k, eq. 3.17: Deep DPP) or ``"greedy"`` (r + γ max_a Q_k: FQI).
    steps: optimiser steps per `fit` (per DPP iteration).
    batch_size: rows per minibatch, drawn uniformly with replacement from the filled
      rows; if ≥ the buffer's capacity, every step is the full-batch gradient over the
      filled rows instead (exact gradient descent on the iteration's loss).
    target_norm: ``"iteration"`` or ``"none"`` (module docstring, Numerics).
    loss: ``"mse"`` or ``"huber"``.
    huber_delta: the Huber loss's δ, in the regression's units (σ's with "iteration").
    target_clip: > 0 clips the (normalised) target to ±target_clip; 0 leaves it alone.
    optimizer: a label of the optimiser direction (``"adam"`` for the default
      `optax.scale_by_adam()`), compared on resume; the transformation itself is bound
      into the learner's functions (it is not JSON).
    network: ``"mlp"`` or ``"custom"`` (a `Network` passed to the factory).
  """

  hidden: tuple[int, ...] = (64, 64)
  target: Target = "dpp"
  steps: int = 1000
  batch_size: int = 256
  target_norm: Literal["iteration", "none"] = "iteration"
  loss: Literal["mse", "huber"] = "mse"
  huber_delta: float = 1.0
  target_clip: float = 0.0
  optimizer: str = "adam"
  network: str = "mlp"

  def __post_init__(self):
    object.__setattr__(self, "hidden", tuple(self.hidden))
    for i, width in enumerate(self.hidden):
      check_positive_int(f"hidden[{i}]", width)
    if self.target not in TARGETS:
      raise ValueError(f"target must be 'dpp' or 'greedy', got {self.target!r}")
    check_positive_int("steps", self.steps)
    check_positive_int("batch_size", self.batch_size)
    if self.target_norm not in TARGET_NORMS:
      raise ValueError(f"target_norm must be 'iteration' or 'none', got {self.target_norm!r}")
    if self.loss not in LOSSES:
      raise ValueError(f"loss must be 'mse' or 'huber', got {self.loss!r}")
    if not (np.isfinite(self.huber_delta) and self.huber_delta > 0):
      raise ValueError(f"huber_delta={self.huber_delta} is out of range: allowed > 0")
    if not (np.isfinite(self.target_clip) and self.target_clip >= 0):
      raise ValueError(f"target_clip={self.target_clip} is out of range: allowed >= 0 (0 = off)")


class DeepState(NamedTuple):
  """Learner state of Deep DPP / deep FQI: Ψ(s, ·) = target_mean + target_scale·f_θ(s).

  Attributes:
    params: θ, the network's parameters (list of (W, b) for the MLP).
    opt_state: the optimiser's state (e.g. Adam's moments and count).
    target_mean: [] μ of the targets the network regresses (0 with target_norm="none").
    target_scale: [] σ of those targets (1 with target_norm="none").
    steps: int32 [] optimiser steps taken (accepted or dropped), all fits together.
    key: PRNG key of the minibatch draws (folded with `steps` at each fit).
  """

  params: Any
  opt_state: Any
  target_mean: jax.Array
  target_scale: jax.Array
  steps: jax.Array
  key: jax.Array


# ----------------------------------------------------------------------------- pure functions


def _dtype():
  return jnp.result_type(float)


def scaled_obs(obs, spec: EnvSpec):
  """[N, d_s] observations in network units, obs / spec.obs_scale."""
  scale = jnp.asarray(np.asarray(spec.obs_scale), obs.dtype)
  return jax.vmap(lambda o: o / scale)(obs)  # per row: no implicit rank promotion


def all_preferences(params, mean, scale, obs, *, spec: EnvSpec, net: Network):
  """[N, A] Ψ(s_n, ·) = μ + σ·f_θ(s_n / obs_scale) for [N, d_s] observations."""
  return mean + scale * jax.vmap(net.apply, in_axes=(None, 0))(params, scaled_obs(obs, spec))


def _optimizer_init(optimizer, params):
  with jax.numpy_dtype_promotion("standard"):  # optax code (see `sgd_step`)
    return optimizer.init(params)


def init(key, hparams: HParams, *, config: DeepConfig, spec: EnvSpec, net: Network, optimizer) -> DeepState:
  """θ_0 from `net.init` (Ψ_0 = 0 for the MLP), the optimiser's initial state, μ = 0, σ = 1."""
  del hparams, spec
  key_params, key_batches = jax.random.split(key)
  params = net.init(key_params)
  return DeepState(
    params=params,
    opt_state=_optimizer_init(optimizer, params),
    target_mean=jnp.zeros((), _dtype()),
    target_scale=jnp.ones((), _dtype()),
    steps=jnp.zeros((), jnp.int32),
    key=key_batches,
  )


def preferences(state: DeepState, hparams: HParams, obs, *, config: DeepConfig, spec: EnvSpec, net: Network):
  """[A] Ψ(s, ·) (Deep DPP) or Q(s, ·) (deep FQI) of one observation [d_s]."""
  del hparams, config
  return all_preferences(state.params, state.target_mean, state.target_scale, obs[None], spec=spec, net=net)[0]


def state_value(f_all, eta, target: Target):
  """[N] V(s_n) from [N, A] preferences: L_ηΨ (eq. 3.11) for "dpp", max_a Q for "greedy"."""
  if target == "dpp":
    return jax.vmap(operators.scaled_log_sum_exp, in_axes=(0, None))(f_all, eta)
  return jnp.max(f_all, axis=1)


def targets(f_tm1, action, reward, f_t, hparams: HParams, target: Target):
  """[N] one-step regression targets of the previous iterate.

  Args:
    f_tm1: [N, A] Ψ_k(s_n, ·) (or Q_k) at the sampled states.
    action: [N] int actions a_n.
    reward: [N] rewards r_n.
    f_t: [N, A] Ψ_k(s'_n, ·) (or Q_k) at the next states.
    target: ``"dpp"``: OΨ_k(s_n, a_n) (eq. 3.17, Alg. 4 line 12); ``"greedy"``:
      r_n + γ max_a Q_k(s'_n, a) (fitted Q-iteration).
  """
  if target == "dpp":
    return jax.vmap(operators.dpp_target, in_axes=(0, 0, 0, None, 0, None))(
      f_tm1, action, reward, hparams.gamma, f_t, hparams.eta)
  return reward + hparams.gamma * jnp.max(f_t, axis=1)


def rescale_output(params, old_mean, old_scale, new_mean, new_scale):
  """The output layer changed so that μ' + σ'·f_θ' = μ + σ·f_θ everywhere (PopArt's
  "preserve outputs"): W' = W·σ/σ', b' = (σ·b + μ − μ')/σ'. Exact: f is linear in it."""
  w, b = params[-1]
  ratio = old_scale / new_scale
  return list(params[:-1]) + [(w * ratio, (old_scale * b + old_mean - new_mean) / new_scale)]


def loss(params, x, action, z, weight, filled=None, *, config: DeepConfig, net: Network):
  """The regression loss of one minibatch, Σ_n w_n ℓ(f_θ(x_n)[a_n], z_n) / Σ_n w_n
  (`filled`: for a full batch, the weights of the filled rows, quarantined ones included;
  it only sets how the quotient is rounded, `buffer.valid_mean`).

  Args:
    params: θ.
    x: [B, d_s] scaled observations.
    action: [B] int actions.
    z: [B] targets in the regression's units (normalised with target_norm="iteration").
    weight: [B] row weights (1 for drawn rows; the filled-row mask for full batches).

  Returns:
    Scalar loss: ½(f − z)² ("mse") or the Huber loss with δ = `config.huber_delta`.
  """
  f = jax.vmap(net.apply, in_axes=(None, 0))(params, x)  # [B, A]
  pred = jnp.take_along_axis(f, action[:, None], axis=1)[:, 0]
  if config.loss == "huber":
    per_row = optax.huber_loss(pred, z, delta=config.huber_delta)
  else:
    per_row = 0.5 * (pred - z) ** 2
  if filled is None:
    return jnp.sum(weight * per_row) / jnp.maximum(jnp.sum(weight), 1.0)
  return valid_mean(jnp.sum(weight * per_row), jnp.sum(weight), jnp.sum(filled))


def _all_finite(tree):
  leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.inexact)]
  return functools.reduce(jnp.logical_and, leaves, jnp.asarray(True))


def sgd_step(carry, key, data, *, lr, config: DeepConfig, net: Network, optimizer):
  """One optimiser step on a minibatch; a step to non-finite parameters is dropped.

  Args:
    carry: (params, opt_state, any_dropped).
    key: PRNG key of this step's draw.
    data: (x [R, d_s], action [R], z [R], valid [R] float mask, filled [R] float mask of
      the filled rows, rows [R] int32, count []) over the buffer: ``rows[:count]`` are the
      indices of the valid rows (filled and not quarantined), in order, so a minibatch
      draws among them only (with every filled row valid, ``rows[u] = u``: the draws of a
      plain uniform index).
    lr: the learning rate (traced: `hparams.learning_rate`).

  Returns:
    (new carry, the minibatch loss before the step).
  """
  params, opt_state, dropped = carry
  x, action, z, valid, filled, valid_rows, count = data
  rows = valid.shape[0]
  if config.batch_size >= rows:  # full batch: the exact gradient over the valid rows
    batch = (x, action, z, valid, filled)
  else:
    idx = valid_rows[jax.random.randint(key, (config.batch_size,), 0, jnp.maximum(count, 1))]
    batch = (x[idx], action[idx], z[idx], valid[idx])
  value, grads = jax.value_and_grad(loss)(params, *batch, config=config, net=net)
  # optax mixes Python floats with int32 step counts (Adam's bias correction, β**count),
  # which strict dtype promotion (the tests' policy) refuses: optax code runs standard.
  with jax.numpy_dtype_promotion("standard"):
    updates, new_opt_state = optimizer.update(grads, opt_state, params)
  updates = jax.tree.map(lambda u: -lr * u, updates)
  new_params = optax.apply_updates(params, updates)
  ok = _all_finite(new_params) & _all_finite(new_opt_state)
  keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(ok, a, b), new, old)  # noqa: E731
  return (keep(new_params, params), keep(new_opt_state, opt_state), dropped | ~ok), value


def _rows_map(fn, buffer: Buffer, chunk: int, out_dtype):
  """[capacity] fn(rows) over the filled rows of the buffer, `chunk` rows at a time (rows past
  `size` stay 0). `dynamic_slice` and `dynamic_update_slice` clamp a last partial chunk the
  same way, so every filled row gets its own value."""
  num_chunks = (buffer.size + chunk - 1) // chunk

  def body(i, out):
    rows = jax.tree.map(lambda x: jax.lax.dynamic_slice_in_dim(x, i * chunk, chunk, 0), buffer.data)
    return jax.lax.dynamic_update_slice_in_dim(out, fn(rows).astype(out_dtype), i * chunk, 0)

  return jax.lax.fori_loop(0, num_chunks, body, jnp.zeros((buffer.capacity,), out_dtype))


def fit(state: DeepState, buffer: Buffer, batch: Transitions, hparams: HParams, *, config: DeepConfig, spec: EnvSpec,
        net: Network, optimizer):
  """One DPP (or FQI) iteration: Ψ_{k+1} ≈ OΨ_k over the reused samples (module docstring)."""
  dtype = _dtype()
  chunk = min(batch.action.shape[0], buffer.capacity)
  mean_k, scale_k, params_k = state.target_mean, state.target_scale, state.params  # the frozen Ψ_k
  psi_k = functools.partial(all_preferences, params_k, mean_k, scale_k, spec=spec, net=net)

  # 1. targets of the previous iterate over the filled rows.
  def rows_target(rows: Transitions):
    return targets(psi_k(rows.obs), rows.action, rows.reward, psi_k(rows.next_obs), hparams, config.target)

  y = _rows_map(rows_target, buffer, chunk, dtype)
  valid_mask = buffer_valid_mask(buffer)  # filled and not quarantined
  valid, filled = valid_mask.astype(dtype), filled_mask(buffer).astype(dtype)
  count = jnp.maximum(jnp.sum(valid), 1.0)
  y_mean = jnp.sum(valid * y) / count
  y_std = jnp.sqrt(jnp.maximum(jnp.sum(valid * (y - y_mean) ** 2) / count, 0.0))
  targets_finite = jnp.all(jnp.isfinite(y))

  # 2. regression units; the output layer follows so that the warm start is Ψ_k.
  if config.target_norm == "iteration":
    new_mean = jnp.where(targets_finite, y_mean, mean_k)
    new_scale = jnp.where(targets_finite, jnp.maximum(y_std, 1e-6 * (1.0 + jnp.abs(y_mean))), scale_k)
    params = rescale_output(params_k, mean_k, scale_k, new_mean, new_scale)
  else:
    new_mean, new_scale, params = mean_k, scale_k, params_k
  z = (y - new_mean) / new_scale
  if config.target_clip > 0:
    z = jnp.clip(z, -config.target_clip, config.target_clip)
  z = z * valid  # invalid rows are never drawn; keep them finite for the full batch

  # 3. `steps` optimiser steps on minibatches of the valid rows.
  valid_rows = jnp.nonzero(valid_mask, size=buffer.capacity, fill_value=0)[0].astype(jnp.int32)
  count_rows = jnp.sum(valid_mask, dtype=jnp.int32)
  data = (scaled_obs(buffer.data.obs, spec), buffer.data.action, z, valid, filled, valid_rows, count_rows)
  step = functools.partial(sgd_step, data=data, lr=hparams.learning_rate, config=config, net=net, optimizer=optimizer)
  keys = jax.random.split(jax.random.fold_in(state.key, state.steps), config.steps)
  (params, opt_state, dropped), losses = jax.lax.scan(step, (params, state.opt_state, jnp.asarray(False)), keys)
  new_state = DeepState(params, opt_state, new_mean, new_scale, state.steps + jnp.int32(config.steps), state.key)

  # 4. metrics: Bellman error (eq. 5.10) over the new samples, target and gap diagnostics
  # (the batch's quarantined rows left out).
  batch, batch_valid = newest_rows(buffer, batch.action.shape[0])
  psi_new = functools.partial(all_preferences, params, new_mean, new_scale, spec=spec, net=net)
  f_new = psi_new(batch.obs)  # [B, A]
  v_new = state_value(f_new, hparams.eta, config.target)
  v_old_next = state_value(psi_k(batch.next_obs), hparams.eta, config.target)
  bellman = masked_mean(jax.vmap(operators.bellman_error, in_axes=(0, 0, None, 0))(v_new, batch.reward,
                                                                                      hparams.gamma, v_old_next),
                        batch_valid)
  gap = jnp.max(f_new, axis=1) - jnp.min(f_new, axis=1)

  def rows_prediction(rows: Transitions):
    return jnp.take_along_axis(psi_new(rows.obs), rows.action[:, None], axis=1)[:, 0]

  residual = (_rows_map(rows_prediction, buffer, chunk, dtype) - y) * valid
  tail = max(config.steps // 4, 1)
  metrics = {
    "bellman_error": bellman,
    "target_mean": y_mean,
    "target_std": y_std,
    "target_min": jnp.min(jnp.where(valid_mask, y, jnp.inf)),
    "target_max": jnp.max(jnp.where(valid_mask, y, -jnp.inf)),
    "action_gap": masked_mean(gap, batch_valid),
    "action_gap_max": jnp.max(jnp.where(batch_valid, gap, -jnp.inf)),
    "fit_rmse": jnp.sqrt(jnp.sum(residual**2) / count),
    "loss": jnp.mean(losses[-tail:]),
    "grad_steps": new_state.steps,
    "nan": dropped | ~targets_finite,
  }
  return new_state, metrics


# ----------------------------------------------------------------------------- factories


def _check_network(net: Network, spec: EnvSpec, config: DeepConfig):
  """Output size and output-layer form, by shape evaluation only (nothing compiles)."""
  params = jax.eval_shape(net.init, jax.random.PRNGKey(0))
  out = jax.eval_shape(net.apply, params, jax.ShapeDtypeStruct((spec.obs_size,), _dtype()))
  if tuple(out.shape) != (spec.num_actions,):
    raise ValueError(f"network output shape {tuple(out.shape)} != ({spec.num_actions},): the network must have one "
                     f"output per action (spec.num_actions = {spec.num_actions})")
  if config.target_norm == "iteration":
    last = params[-1] if isinstance(params, (list, tuple)) and params else None
    if not (isinstance(last, (list, tuple)) and len(last) == 2 and last[1].shape == (spec.num_actions,)):
      raise ValueError("network: target_norm='iteration' rescales the output layer, so params[-1] must be "
                       "(W [h, A], b [A]); use target_norm='none' for other networks")


def deep_learner(spec: EnvSpec, config: DeepConfig, *, optimizer=None, network: Network | None = None,
                 name: str) -> Learner:
  """Binds the module's pure functions to one spec, config, network and optimiser.

  Args:
    spec: the environment's static spec (observation size and scale, action count).
    config: static configuration.
    optimizer: an `optax.GradientTransformation` giving the update direction; the step is
      −`hparams.learning_rate` times its output, so pass e.g. `optax.scale_by_adam()` (the
      default), `optax.chain(optax.clip_by_global_norm(1.0), optax.scale_by_adam())` or
      `optax.identity()` (plain gradient descent) — not one that already holds a
      learning rate.
    network: a custom `Network` (default: the MLP of `config.hidden`).
    name: the learner's name.
  """
  if not isinstance(config, DeepConfig):
    raise TypeError(f"config must be a DeepConfig, got {type(config).__name__}")
  if optimizer is None:
    optimizer = optax.scale_by_adam()
  if not isinstance(optimizer, optax.GradientTransformation):
    raise ValueError(f"optimizer must be an optax.GradientTransformation, got {type(optimizer).__name__}")
  if network is None:
    sizes = (spec.obs_size, *config.hidden, spec.num_actions)
    network = Network(functools.partial(mlp_init, sizes=sizes), mlp_apply)
  _check_network(network, spec, config)
  bound = dict(config=config, spec=spec, net=network)
  return Learner(
    name=name,
    init=functools.partial(init, optimizer=optimizer, **bound),
    preferences=functools.partial(preferences, **bound),
    fit=functools.partial(fit, optimizer=optimizer, **bound),
    config=config,
    hparam_fields=("gamma", "learning_rate") + (("eta",) if config.target == "dpp" else ()),
    target_range=target_range_for(config.target, spec.num_actions),
  )


def _build(spec, target, name, *, hidden, optimizer, network, optimizer_name, **options):
  label = optimizer_name or ("adam" if optimizer is None else "custom")
  config = DeepConfig(hidden=tuple(hidden), target=target, optimizer=label,
                      network="mlp" if network is None else "custom", **options)
  return deep_learner(spec, config, optimizer=optimizer, network=network, name=name)


def deep_dpp(spec: EnvSpec, *, hidden=(64, 64), optimizer=None, steps: int = 1000, batch_size: int = 256,
             target_norm: str = "iteration", loss: str = "mse", network: Network | None = None,
             optimizer_name: str | None = None, **options) -> Learner:
  """Deep DPP: Ψ an MLP regressed on OΨ_k (eq. 3.17) over the reused samples.

  The defaults are the ones chosen on the 5-DOF reacher's tuning seeds (docs/results/deep_dpp.md):
  1000 Adam steps of 256 rows per iteration on normalised targets, squared error.

  Args:
    spec: the environment's static spec.
    hidden: hidden layer widths.
    optimizer: update direction (default `optax.scale_by_adam()`; see `deep_learner`).
    steps: optimiser steps per iteration (`DeepConfig.steps`).
    batch_size: rows per minibatch (`DeepConfig.batch_size`).
    target_norm: ``"iteration"`` or ``"none"`` (`DeepConfig.target_norm`).
    loss: ``"mse"`` or ``"huber"`` (`DeepConfig.loss`).
    network: a custom `Network` instead of the MLP.
    optimizer_name: the label saved in checkpoints (default "adam" / "custom").
    **options: the other `DeepConfig` fields (huber_delta, target_clip).

  Returns:
    A `Learner` named ``"deep_dpp"`` whose state is a `DeepState`. It reads η, γ and
    learning_rate from the hyperparameters.
  """
  return _build(spec, "dpp", "deep_dpp", hidden=hidden, optimizer=optimizer, network=network,
                optimizer_name=optimizer_name, steps=steps, batch_size=batch_size, target_norm=target_norm,
                loss=loss, **options)


def deep_fqi(spec: EnvSpec, *, hidden=(64, 64), optimizer=None, steps: int = 1000, batch_size: int = 256,
             target_norm: str = "iteration", loss: str = "mse", network: Network | None = None,
             optimizer_name: str | None = None, **options) -> Learner:
  """Deep fitted Q-iteration: the greedy target r + γ max_a Q_k(s', a), no KL term.

  The same arguments and defaults as `deep_dpp`. It reads γ and learning_rate from the
  hyperparameters (η is unused: the target and the Bellman error use max_a Q).
  """
  return _build(spec, "greedy", "deep_fqi", hidden=hidden, optimizer=optimizer, network=network,
                optimizer_name=optimizer_name, steps=steps, batch_size=batch_size, target_norm=target_norm,
                loss=loss, **options)
