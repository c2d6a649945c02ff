"""Linear function approximation on an RBF grid: SADPP, LSPI and LSPE (thesis Table 5.1).

The three learners share one representation, Ψ(s, a) = φ(s, a)ᵀθ on a product grid of
Gaussian RBFs (`dpp_jax.features`, eqs. 3.18, 4.4), and one kind of solve; they differ in
the update rule (Table 5.1: update type and KL term):

  SADPP (Alg. 4, lines 4–15): targets y_n = OΨ_k(s_n, a_n) over all reused samples
    (eq. 3.17), one-shot ridge θ_{k+1} = (ΦᵀΦ + σ²N I)⁻¹Φᵀy (lines 13–15; eq. 3.23).
  LSPI (Lagoudakis & Parr 2003, LSTD-Q): π_k = greedy(Q_k); one-shot
    θ_{k+1} = (Φᵀ(Φ − γΦ'_π) + σ²N I)⁻¹Φᵀr, with Φ'_π[n] = φ(s'_n, π_k(s'_n)).
  LSPE (Nedić & Bertsekas 2003; §5.2.1, "iterative"): θ_{k+1} = θ_k + β A⁻¹B with
    A = ΦᵀΦ + σ²N I and B = Φᵀ(r + γ max_a Q_k(s', a) − Q_k(s, a)).

Conventions:
  - The regulariser is σ²·N·I with N the number of valid samples in the buffer (Alg. 4
    line 13; eq. 3.23 writes σ²I for the mean loss of eq. 3.22 — the same solution up to
    the scale of σ), for all three rules, as in `dpp_jax.solvers`.
  - θ_0 = 0 (Alg. 3/4 line 1 leaves the initial weights open; §3.3 used random ones).
    The dual forms need it: every θ_k then lies in the span of the sampled features.
  - Buffer rows beyond ``buffer.size`` carry weight w_n = 0 and never enter a result.
  - Greedy actions (LSPI's π, LSPE's max) are `operators.greedy_action` (ties → lowest index).

Two exact solver forms (``LinearConfig.solver``):
  ``"primal"``: θ ∈ R^M is stored; A [M, M] is accumulated over the buffer in chunks of dense
    features and solved (O(N·M² + M³)); Ψ(s, ·) of a new state is `features.contract` (O(M)).
    For grids up to a few thousand RBFs.
  ``"dual"``: θ = ΦᵀWα is never formed. The samples x_n and dual weights α ∈ R^C (C = the
    static sample ``capacity``) are stored, and Ψ(x) = Σ_n α_n φ(x)ᵀφ(x_n) with the exact
    separable Gram of `features.sample_gram` (O(Σ_axes G) per pair), so any grid size is
    exact (531441, 9^10·41 RBFs): O(C²·Σ G + C³) per fit, O(C·Σ G + C·A) per state.
    With λ = σ²N and W = diag(w):
      ridge (eq. 5.2, Woodbury):  (ΦᵀWΦ + λI)⁻¹ΦᵀW y = ΦᵀW (WKW + λI)⁻¹ W y,  K = ΦΦᵀ;
      LSTD-Q (push-through):      (ΦᵀWM + λI)⁻¹ΦᵀW r = ΦᵀW (MΦᵀW + λI)⁻¹ r,
        M = Φ − γΦ'_π, since ΦᵀW(MΦᵀW + λI) = (ΦᵀWM + λI)ΦᵀW and both bracketed matrices
        are invertible for λ > 0 (ΦᵀWM and MΦᵀW have the same non-zero eigenvalues).
        MΦᵀ = K − γK'_π with K'_π[n, m] = φ(s'_n, π(s'_n))ᵀφ(x_m): not symmetric, so
        the N×N system is solved by LU. Only the valid block matters (W zeroes the
        columns of invalid rows); a unit diagonal there pins α_n = 0 on invalid rows.
      LSPE: with θ_k = ΦᵀWα_k, θ_k + β·ridge(y) = ΦᵀW(α_k + β(WKW + λI)⁻¹Wy); this needs
        an append-only buffer (row n holds the same sample in every iteration, as in
        `dpp_jax.train`), since the old θ_k lives on the old samples.
    The two forms agree to round-off (tests/test_linear.py: 1e-8 in float64) when σ > 0.
  - Precision: Gram matrices, contractions and solves run at `Precision.HIGHEST`.

References: Lagoudakis & Parr (2003), "Least-squares policy iteration", JMLR 4; Nedić &
Bertsekas (2003), "Least squares policy evaluation algorithms with linear function
approximation", Discrete Event Dyn. Syst. 13; Azar, Gómez & Kappen (2012), JMLR 13.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable, Literal, NamedTuple

import jax
import jax.numpy as jnp

from dpp_jax import features, operators
from dpp_jax.buffer import Buffer, Transitions
from dpp_jax.env import EnvSpec
from dpp_jax.features import RBFGrid
from dpp_jax.hparams import HParams, check_positive_int
from dpp_jax.learners.base import Learner
from dpp_jax.solvers import HIGHEST, masked_solve

Rule = Literal["sadpp", "lspi", "lspe"]
Solver = Literal["primal", "dual"]
RULES = ("sadpp", "lspi", "lspe")


# Update rules, shared with the local-update learners (`dpp_jax.learners.ludpp`) ------------


def rule_targets(rule: Rule, psi_tm1, a_tm1, r_t, psi_t, hparams: HParams):
  """Per-sample quantities of one update rule, from Ψ_k (or Q_k) at s and s'.

  Args:
    rule: ``"sadpp"``, ``"lspi"`` or ``"lspe"``.
    psi_tm1: [N, A] Ψ_k(s_n, ·); a_tm1: [N] actions; r_t: [N] rewards;
    psi_t: [N, A] Ψ_k(s'_n, ·).

  Returns:
    [N] regression targets: OΨ_k(s_n, a_n) (SADPP, eq. 3.17); the LSPE temporal
    difference r + γ max_a Q_k(s', a) − Q_k(s, a); for LSPI the greedy next actions
    π_k(s'_n) (int32), which enter the LSTD-Q matrix instead of a target.
  """
  eta, gamma = hparams.eta, hparams.gamma
  if rule == "sadpp":
    return jax.vmap(operators.dpp_target, in_axes=(0, 0, 0, None, 0, None))(psi_tm1, a_tm1, r_t, gamma, psi_t, eta)
  if rule == "lspe":
    q_sa = jnp.take_along_axis(psi_tm1, a_tm1[:, None], axis=1)[:, 0]
    return r_t + gamma * jnp.max(psi_t, axis=1) - q_sa
  if rule == "lspi":
    return jax.vmap(operators.greedy_action)(psi_t).astype(jnp.int32)
  raise ValueError(f"rule must be one of {RULES}, got {rule!r}")


def state_values(rule: Rule, psi, eta):
  """[N] V(s_n): L_ηΨ (eq. 3.11) for SADPP, max_a Q for LSPI/LSPE."""
  if rule == "sadpp":
    return jax.vmap(operators.scaled_log_sum_exp, in_axes=(0, None))(psi, eta)
  return jnp.max(psi, axis=1)


def mean_bellman_error(rule: Rule, psi_new_tm1, r_t, psi_old_t, hparams: HParams):
  """Mean over a batch of |V_{k+1}(s) − (r + γV_k(s'))| (eq. 5.10)."""
  v_new = state_values(rule, psi_new_tm1, hparams.eta)
  v_old = state_values(rule, psi_old_t, hparams.eta)
  return jnp.mean(jax.vmap(operators.bellman_error, in_axes=(0, 0, None, 0))(v_new, r_t, hparams.gamma, v_old))


def valid_weights(buffer: Buffer, dtype) -> jax.Array:
  """[capacity] w_n = 1 on rows that hold samples, else 0 (int32 row index: x64-safe)."""
  return (jnp.arange(buffer.capacity, dtype=jnp.int32) < buffer.size).astype(dtype)


def map_rows(fn, rows, batch_size=None):
  """vmap of ``fn`` over the leading axis, in blocks of ``batch_size`` rows when given
  (bounded memory for big buffers; `lax.map`)."""
  if batch_size is None:
    return jax.vmap(fn)(rows)
  return jax.lax.map(fn, rows, batch_size=batch_size)


def rms(x, w):
  """sqrt(Σ w x² / Σ w)."""
  return jnp.sqrt(jnp.sum(w * x**2) / jnp.maximum(jnp.sum(w), 1.0))


# Configuration and state ----------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class LinearConfig:
  """Static configuration of SADPP / LSPI / LSPE on an RBF grid.

  Attributes:
    grid: the `RBFGrid` (required; `features.rbf_grid(spec, low=..., high=...)`).
    solver: ``"primal"`` (θ ∈ R^M, dense features; small grids) or ``"dual"`` (α over the
      samples, exact separable Gram; any grid size). See the module docstring.
    capacity: the dual form's static sample capacity C ≥ the buffer's capacity
      (`TrainConfig.buffer_capacity` = T·I·J); required with ``solver="dual"``, unused by
      the primal form. The dual costs O(C³) per fit whatever the buffer's fill, so pass
      the buffer's capacity itself.
  """

  grid: RBFGrid | None = None
  solver: Solver = "primal"
  capacity: int | None = None

  def __post_init__(self):
    if not isinstance(self.grid, RBFGrid):
      raise ValueError("grid must be an RBFGrid: build one with dpp_jax.features.rbf_grid(spec, low=..., high=...)")
    if self.solver not in ("primal", "dual"):
      raise ValueError(f"solver must be 'primal' or 'dual', got {self.solver!r}")
    if self.solver == "dual" and self.capacity is None:
      raise ValueError("capacity is required with solver='dual': pass the buffer capacity "
                       "(TrainConfig.buffer_capacity)")
    if self.capacity is not None:
      check_positive_int("capacity", self.capacity)


class PrimalState(NamedTuple):
  """θ [M] of Ψ = φᵀθ."""

  theta: jax.Array


class DualState(NamedTuple):
  """θ = Σ_n w_n α_n φ(x_n), stored as the samples and their dual weights.

  Attributes:
    obs: [C, d_s] observations s_n of the stored samples (raw, not scaled).
    action: [C] int32 actions a_n.
    weight: [C] w_n ∈ {0, 1}: 1 on the samples of the last fit.
    alpha: [C] dual weights α_n (0 where w_n = 0).
    action_weights: [C, A] α_n·φ_a(a_n)ᵀφ_a(a), cached so Ψ(s, ·) = K_s(s, S) @ it.
    axis_features: [d_s, C, G_max] the state-axis features of the s_n, cached
      (`features.state_axis_feature_stack`), so K_s(s, S) costs no exponential per sample.
  """

  obs: jax.Array
  action: jax.Array
  weight: jax.Array
  alpha: jax.Array
  action_weights: jax.Array
  axis_features: jax.Array


# The two representations ----------------------------------------------------------------


def _dtype():
  return jnp.result_type(float)


def chunk_rows(buffer: Buffer, batch_size: int) -> int:
  """Rows per accumulation step: divides the buffer capacity (no clamped slices)."""
  return math.gcd(buffer.capacity, batch_size)


def accumulate_system(phi_fn, num_features: int, buffer: Buffer, chunk: int, target, next_action=None, gamma=None):
  """A = Σ_n w_n φ_n ψ_nᵀ and b = Σ_n w_n t_n φ_n over the buffer, in chunks of rows.

  ψ_n = φ_n (ridge) or φ_n − γ φ(s'_n, π_n) (LSTD-Q, when ``next_action`` is given).
  Only the chunks holding valid rows run.

  Args:
    phi_fn: (obs [B, d_s], action [B]) -> [B, F] features of a chunk of rows.
    num_features: F. chunk: rows per step (divides the buffer capacity).
    target: [C] t_n.

  Returns:
    (A [F, F], b [F]).
  """
  w_all = valid_weights(buffer, target.dtype)

  def body(i, carry):
    a_acc, b_acc = carry
    take = lambda x: jax.lax.dynamic_slice_in_dim(x, i * chunk, chunk, 0)  # noqa: E731
    phi = phi_fn(take(buffer.data.obs), take(buffer.data.action))
    w, t = take(w_all), take(target)
    psi = phi
    if next_action is not None:
      psi = phi - gamma * phi_fn(take(buffer.data.next_obs), take(next_action))
    phi_w = phi * w[:, None]
    return (a_acc + jnp.matmul(phi_w.T, psi, precision=HIGHEST),
            b_acc + jnp.matmul(phi_w.T, t, precision=HIGHEST))

  num_chunks = (buffer.size + chunk - 1) // chunk
  zero = (jnp.zeros((num_features, num_features), target.dtype), jnp.zeros((num_features,), target.dtype))
  return jax.lax.fori_loop(0, num_chunks, body, zero)


class _Ops(NamedTuple):
  """What a representation offers the update rules (all pure)."""

  init: Callable  # () -> state
  prefs: Callable  # (state, obs [N, d_s], batch_size=None) -> [N, A]
  ridge: Callable  # (state, buffer, chunk, y [C], reg) -> weights
  lstd: Callable  # (state, buffer, chunk, next_action [C], gamma, reg) -> weights
  weights: Callable  # state -> weights (θ or α, aligned with the buffer rows)
  with_weights: Callable  # (state, buffer, weights) -> state


def primal_ops(grid: RBFGrid) -> _Ops:
  """θ ∈ R^M with dense features (see the module docstring)."""

  def init():
    return PrimalState(theta=jnp.zeros((grid.size,), _dtype()))

  phi_fn = jax.vmap(lambda o, a: features.dense_features(grid, o, a))

  def prefs(state, obs, batch_size=None):
    return map_rows(lambda o: features.contract(grid, state.theta, o), obs, batch_size)

  def ridge(state, buffer, chunk, y, reg):
    a, b = accumulate_system(phi_fn, grid.size, buffer, chunk, y)
    return masked_solve(a, b, None, reg).x

  def lstd(state, buffer, chunk, next_action, gamma, reg):
    a, b = accumulate_system(phi_fn, grid.size, buffer, chunk, buffer.data.reward, next_action, gamma)
    return masked_solve(a, b, None, reg, symmetric=False).x

  return _Ops(init, prefs, ridge, lstd, lambda s: s.theta, lambda s, buffer, theta: PrimalState(theta))


def dual_ops(grid: RBFGrid, capacity: int) -> _Ops:
  """α over the stored samples with the exact separable Gram (see the module docstring)."""
  d_s = grid.obs_size

  def init():
    dtype = _dtype()
    return DualState(
      obs=jnp.zeros((capacity, d_s), dtype),
      action=jnp.zeros((capacity,), jnp.int32),
      weight=jnp.zeros((capacity,), dtype),
      alpha=jnp.zeros((capacity,), dtype),
      action_weights=jnp.zeros((capacity, grid.num_actions), dtype),
      axis_features=features.state_axis_feature_stack(grid, jnp.zeros((capacity, d_s), dtype)),
    )

  def prefs(state, obs, batch_size=None):
    del batch_size  # the [N, C] Gram is needed whole by the solve anyway
    k_s = features.axis_gram_product(features.state_axis_feature_stack(grid, obs), state.axis_features)
    return jnp.matmul(k_s, state.action_weights, precision=HIGHEST)

  def padded(buffer: Buffer):
    extra = capacity - buffer.capacity
    if extra < 0:
      raise ValueError(f"capacity={capacity} is out of range: allowed >= the buffer capacity {buffer.capacity}")
    pad = lambda x: jnp.pad(x, [(0, extra)] + [(0, 0)] * (x.ndim - 1))  # noqa: E731
    w = valid_weights(buffer, buffer.data.reward.dtype)
    return jax.tree.map(pad, buffer.data), pad(w)

  def ridge(state, buffer, chunk, y, reg):
    data, w = padded(buffer)
    k = features.sample_gram(grid, data.obs, data.action, data.obs, data.action)
    y = jnp.pad(y, (0, capacity - buffer.capacity))
    return masked_solve(k, y, w, reg, symmetric=True).x

  def lstd(state, buffer, chunk, next_action, gamma, reg):
    data, w = padded(buffer)
    next_action = jnp.pad(next_action, (0, capacity - buffer.capacity))
    k = features.sample_gram(grid, data.obs, data.action, data.obs, data.action)
    k_next = features.sample_gram(grid, data.next_obs, next_action, data.obs, data.action)
    return masked_solve(k - gamma * k_next, data.reward, w, reg, symmetric=False).x

  def with_weights(state, buffer, alpha):
    data, w = padded(buffer)
    alpha = alpha * w
    k_a = features.action_gram_all(grid, data.action, alpha.dtype)  # [A, C]
    stack = features.state_axis_feature_stack(grid, data.obs)
    return DualState(data.obs, data.action, w, alpha, alpha[:, None] * k_a.T, stack)

  def weights(state):
    return state.alpha

  return _Ops(init, prefs, ridge, lstd, weights, with_weights)


# The learners -----------------------------------------------------------------------------


def _make_config(config, overrides) -> LinearConfig:
  if config is None:
    return LinearConfig(**overrides)
  return dataclasses.replace(config, **overrides) if overrides else config


def linear_learner(rule: Rule, spec: EnvSpec, config: LinearConfig | None = None, **overrides) -> Learner:
  """Builds SADPP, LSPI or LSPE on an RBF grid (see the module docstring).

  Args:
    rule: ``"sadpp"``, ``"lspi"`` or ``"lspe"``.
    spec: the environment spec; the grid must have been built for it.
    config: static configuration; keyword overrides build one
      (``sadpp(spec, grid=rbf_grid(spec, low=-1, high=1), solver="dual", capacity=1500)``).

  Returns:
    A `Learner` whose state is a `PrimalState` or a `DualState`.

  Fit metrics (same keys every iteration): ``bellman_error`` (eq. 5.10 over the new batch;
  V = L_ηΨ for SADPP, max_a Q for LSPI/LSPE), ``fit_residual`` (RMS over all reused
  samples of Ψ_{k+1}(s, a) − y: y = OΨ_k for SADPP, r + γ max_a Q_k(s', a) for LSPE, the
  TD error r + γQ_{k+1}(s', π_k(s')) − Q_{k+1}(s, a) of the LSTD-Q fixed point for LSPI)
  and ``nan`` (non-finite weights: the previous weights are kept).
  """
  if rule not in RULES:
    raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
  config = _make_config(config, overrides)
  grid = config.grid
  grid.check_spec(spec)
  ops = primal_ops(grid) if config.solver == "primal" else dual_ops(grid, config.capacity)

  def init(key, hparams: HParams):
    del key, hparams  # θ_0 = 0 (see the module docstring).
    return ops.init()

  def preferences(state, hparams: HParams, obs):
    del hparams
    return ops.prefs(state, obs[None])[0]

  def fit(state, buffer: Buffer, batch: Transitions, hparams: HParams):
    data = buffer.data
    w = valid_weights(buffer, data.reward.dtype)
    reg = hparams.sigma**2 * jnp.sum(w)
    if config.solver == "dual" and buffer.capacity > config.capacity:
      raise ValueError(f"capacity={config.capacity} is out of range: allowed >= the buffer capacity {buffer.capacity}")
    chunk = chunk_rows(buffer, batch.action.shape[0])
    psi_tm1 = ops.prefs(state, data.obs, chunk)  # [C, A] Ψ_k at the reused samples
    psi_t = ops.prefs(state, data.next_obs, chunk)
    quantity = rule_targets(rule, psi_tm1, data.action, data.reward, psi_t, hparams)
    if rule == "sadpp":
      new_weights = ops.ridge(state, buffer, chunk, quantity * w, reg)
    elif rule == "lspe":
      # θ ← θ + β·A⁻¹B with A = ΦᵀΦ + λI and B = Φᵀ(y − Φθ) − λθ (the negative gradient of
      # the ridge loss at θ): θ + β(θ* − θ), θ* the ridge fit to y = r + γ max_a Q_k(s', a).
      # The same update as the kernel KLSPE (learners.kernel, "iterative").
      q_sa = jnp.take_along_axis(psi_tm1, data.action[:, None], axis=1)[:, 0]
      theta_star = ops.ridge(state, buffer, chunk, (quantity + q_sa) * w, reg)
      old = ops.weights(state)
      new_weights = old + hparams.beta * (theta_star - old)
    else:
      new_weights = ops.lstd(state, buffer, chunk, quantity, hparams.gamma, reg)

    finite = jnp.all(jnp.isfinite(new_weights))
    candidate = ops.with_weights(state, buffer, jnp.where(finite, new_weights, 0.0))
    new_state = jax.tree.map(lambda new, old: jnp.where(finite, new, old), candidate, state)

    # Metrics.
    psi_new = ops.prefs(new_state, data.obs, chunk)
    fitted = jnp.take_along_axis(psi_new, data.action[:, None], axis=1)[:, 0]
    if rule == "sadpp":
      target = quantity
    elif rule == "lspe":
      target = data.reward + hparams.gamma * jnp.max(psi_t, axis=1)
    else:
      q_next = jnp.take_along_axis(ops.prefs(new_state, data.next_obs, chunk), quantity[:, None], axis=1)[:, 0]
      target = data.reward + hparams.gamma * q_next
    psi_new_batch = ops.prefs(new_state, batch.obs)
    psi_old_next = ops.prefs(state, batch.next_obs)
    metrics = {
      "bellman_error": mean_bellman_error(rule, psi_new_batch, batch.reward, psi_old_next, hparams),
      "fit_residual": rms(jnp.where(w > 0, fitted - target, 0.0), w),
      "nan": ~finite,
    }
    return new_state, metrics

  return Learner(name=rule, init=init, preferences=preferences, fit=fit, config=config)


def sadpp(spec: EnvSpec, config: LinearConfig | None = None, **overrides) -> Learner:
  """SADPP with sample reuse (thesis Algorithm 4) on an RBF grid: `linear_learner("sadpp", ...)`."""
  return linear_learner("sadpp", spec, config, **overrides)


def lspi(spec: EnvSpec, config: LinearConfig | None = None, **overrides) -> Learner:
  """LSPI (LSTD-Q with the greedy policy; Lagoudakis & Parr 2003): `linear_learner("lspi", ...)`."""
  return linear_learner("lspi", spec, config, **overrides)


def lspe(spec: EnvSpec, config: LinearConfig | None = None, **overrides) -> Learner:
  """LSPE, θ ← θ + β A⁻¹B (thesis §5.2.1; Nedić & Bertsekas 2003): `linear_learner("lspe", ...)`."""
  return linear_learner("lspe", spec, config, **overrides)
