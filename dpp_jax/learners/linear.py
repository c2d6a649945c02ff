"""Linear function approximation on an RBF grid: SADPP, LSPI and LSPE (thesis Table 5.1).

The three learners share one representation, Ψ(s, a) = φ(s, a)ᵀθ on a product grid of
Gaussian RBFs (`dpp_jax.features`, eqs. 3.18, 4.4), and one kind of solve; they differ in
the update rule (Table 5.1: update type and KL term):

  SADPP (Alg. 4, lines 4–15): targets y_n = OΨ_k(s_n, a_n) over all reused samples
    (eq. 3.17), one-shot ridge θ_{k+1} = (ΦᵀΦ + σ²N I)⁻¹Φᵀy (lines 13–15; eq. 3.23).
  LSPI (Lagoudakis & Parr 2003, LSTD-Q): π_k = greedy(Q_k); one-shot
    θ_{k+1} = (Φᵀ(Φ − γΦ'_π) + σ²N I)⁻¹Φᵀr, with Φ'_π[n] = φ(s'_n, π_k(s'_n)).
  LSPE (Nedić & Bertsekas 2003; §5.2.1, "iterative"): θ_{k+1} = θ_k + β A⁻¹B with
    A = ΦᵀΦ + σ²N I and B = Φᵀ(r + γ max_a Q_k(s', a) − Q_k(s, a)) − σ²N θ_k (the negative
    gradient of the ridge loss at θ_k, so θ_{k+1} = θ_k + β(θ* − θ_k), θ* the ridge fit).

One iteration (`fit`): Ψ_k at the reused samples (`all_preferences`), the rule's
per-sample targets (`rule_targets`), the least-squares solution θ* (`solve`: `ridge_weights`
or `lstd_weights`, both through `solvers.masked_solve`), the update type (`update`), the NaN
guard (`guard`) and the metrics (`fit_residual`, `bellman_error`). `linear_learner` binds
these module-level functions to a static `LinearSpec` with `functools.partial`, as
`dpp_jax.learners.kernel` does.

Conventions:
  - The regulariser is σ²·N·I with N the number of valid samples in the buffer (Alg. 4
    line 13; eq. 3.23 writes σ²I for the mean loss of eq. 3.22 — the same solution up to
    the scale of σ), for all three rules, as in `dpp_jax.solvers`.
  - θ_0 = 0 (Alg. 3/4 line 1 leaves the initial weights open; §3.3 used random ones).
    The dual forms need it: every θ_k then lies in the span of the sampled features.
  - Buffer rows beyond ``buffer.size``, and quarantined rows (a non-finite sample, stored
    as zeros: `dpp_jax.buffer`), carry weight w_n = 0 and never enter a result; N counts
    the others. The new batch's quarantined rows are left out of the Bellman error.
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
import functools
import math
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp

from dpp_jax import features, operators
from dpp_jax.buffer import Buffer, Transitions, buffer_valid_mask, filled_mask, masked_mean, newest_rows, valid_mean
from dpp_jax.env import EnvSpec
from dpp_jax.features import RBFGrid
from dpp_jax.hparams import HParams, check_positive_int
from dpp_jax.learners.base import Learner, target_range_for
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
    return r_t + gamma * jnp.max(psi_t, axis=1) - at_action(psi_tm1, a_tm1)
  if rule == "lspi":
    return jax.vmap(operators.greedy_action)(psi_t).astype(jnp.int32)
  raise ValueError(f"rule must be one of {RULES}, got {rule!r}")


def at_action(psi, action):
  """[N] Ψ(s_n, a_n) from [N, A] Ψ(s_n, ·) and [N] int actions."""
  return jnp.take_along_axis(psi, action[:, None], axis=1)[:, 0]


def regularizer(w, hparams: HParams):
  """λ = σ²·N, N = Σ_n w_n the number of reused samples (Alg. 4 line 13, Alg. 5 line 12;
  the 1/N-normalised loss of eq. 3.22 multiplied by N)."""
  return hparams.sigma**2 * jnp.sum(w)


def state_values(rule: Rule, psi, eta):
  """[N] V(s_n): L_ηΨ (eq. 3.11) for SADPP, max_a Q for LSPI/LSPE."""
  if rule == "sadpp":
    return jax.vmap(operators.scaled_log_sum_exp, in_axes=(0, None))(psi, eta)
  return jnp.max(psi, axis=1)


def mean_bellman_error(rule: Rule, psi_new_tm1, r_t, psi_old_t, hparams: HParams, valid=None):
  """Mean over a batch of |V_{k+1}(s) − (r + γV_k(s'))| (eq. 5.10), over the rows where
  `valid` [B] is True (default: all; NaN if none is)."""
  v_new = state_values(rule, psi_new_tm1, hparams.eta)
  v_old = state_values(rule, psi_old_t, hparams.eta)
  errors = jax.vmap(operators.bellman_error, in_axes=(0, 0, None, 0))(v_new, r_t, hparams.gamma, v_old)
  return jnp.mean(errors) if valid is None else masked_mean(errors, valid)


def valid_weights(buffer: Buffer, dtype) -> jax.Array:
  """[capacity] w_n = 1 on rows that hold samples and are not quarantined
  (`buffer.buffer_valid_mask`), else 0."""
  return buffer_valid_mask(buffer).astype(dtype)


def map_rows(fn, rows, batch_size=None):
  """vmap of ``fn`` over the leading axis, in blocks of ``batch_size`` rows when given
  (bounded memory for big buffers; `lax.map`)."""
  if batch_size is None:
    return jax.vmap(fn)(rows)
  return jax.lax.map(fn, rows, batch_size=batch_size)


def rms(x, w, filled=None):
  """sqrt(Σ w x² / Σ w); `filled` (the weights of the filled rows, quarantined ones
  included) only sets how the quotient is rounded (`buffer.valid_mean`)."""
  if filled is None:
    return jnp.sqrt(jnp.sum(w * x**2) / jnp.maximum(jnp.sum(w), 1.0))
  return jnp.sqrt(valid_mean(jnp.sum(w * x**2), jnp.sum(w), jnp.sum(filled)))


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


# Static spec ------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class LinearSpec:
  """Everything static the functions below need: the update rule and the configuration
  (the grid, which solver form, the dual's sample capacity).

  Attributes:
    rule: ``"sadpp"``, ``"lspi"`` or ``"lspe"``.
    config: the `LinearConfig`.
  """

  rule: Rule
  config: LinearConfig

  @property
  def grid(self) -> RBFGrid:
    return self.config.grid

  @property
  def dual(self) -> bool:
    """The dual (Woodbury / push-through) form: α over the samples instead of θ."""
    return self.config.solver == "dual"


def linear_spec(rule: Rule, spec: EnvSpec, config: LinearConfig) -> LinearSpec:
  """The `LinearSpec` of an update rule, an environment spec and a configuration (checks
  the rule and that the grid was built for `spec`)."""
  if rule not in RULES:
    raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
  config.grid.check_spec(spec)
  return LinearSpec(rule=rule, config=config)


def _dtype():
  return jnp.result_type(float)


# The two representations: Ψ = φᵀθ (primal) or Σ_n α_n φᵀφ(x_n) (dual) ---------------------


def chunk_rows(buffer: Buffer, batch_size: int) -> int:
  """Rows per accumulation step: divides the buffer capacity (no clamped slices)."""
  return math.gcd(buffer.capacity, batch_size)


def accumulate_system(phi_fn, num_features: int, buffer: Buffer, chunk: int, target, next_action=None, gamma=None):
  """A = Σ_n w_n φ_n ψ_nᵀ and b = Σ_n w_n t_n φ_n over the buffer, in chunks of rows
  (Alg. 4 lines 13–14, Alg. 5 lines 12–13; the LSTD-Q matrix with ψ_n ≠ φ_n).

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
            b_acc + jnp.matmul(t * w, phi, precision=HIGHEST))  # vᵀΦ, not Φᵀv (kernel.chunk_sums)

  num_chunks = (buffer.size + chunk - 1) // chunk
  zero = (jnp.zeros((num_features, num_features), target.dtype), jnp.zeros((num_features,), target.dtype))
  return jax.lax.fori_loop(0, num_chunks, body, zero)


def dense_rows(grid: RBFGrid):
  """(obs [B, d_s], action [B]) -> [B, M] dense φ(s_n, a_n) (eq. 4.4), for `accumulate_system`."""
  return jax.vmap(functools.partial(features.dense_features, grid))


def init_state(ls: LinearSpec) -> PrimalState | DualState:
  """θ_0 = 0 (module docstring): a zero θ, or an empty sample store with α = 0."""
  if not ls.dual:
    return PrimalState(theta=jnp.zeros((ls.grid.size,), _dtype()))
  grid, capacity, dtype = ls.grid, ls.config.capacity, _dtype()
  return DualState(
    obs=jnp.zeros((capacity, grid.obs_size), dtype),
    action=jnp.zeros((capacity,), jnp.int32),
    weight=jnp.zeros((capacity,), dtype),
    alpha=jnp.zeros((capacity,), dtype),
    action_weights=jnp.zeros((capacity, grid.num_actions), dtype),
    axis_features=features.state_axis_feature_stack(grid, jnp.zeros((capacity, grid.obs_size), dtype)),
  )


def all_preferences(ls: LinearSpec, state, obs, batch_size=None):
  """[N, A] Ψ_k(s_n, ·) (Alg. 4 lines 6–7): φ(s_n, ·)ᵀθ by axis contractions (primal), or
  Σ_m α_m φ(s_n, ·)ᵀφ(x_m) = K_s(s_n, S) @ (α·k_a) with the separable Gram (dual, eq. 5.2's
  φ(x)ᵀΦᵀ(·)). ``batch_size`` bounds the primal's memory; the dual needs the [N, C] Gram
  whole for its solve anyway."""
  if not ls.dual:
    return map_rows(lambda o: features.contract(ls.grid, state.theta, o), obs, batch_size)
  k_s = features.axis_gram_product(features.state_axis_feature_stack(ls.grid, obs), state.axis_features)
  return jnp.matmul(k_s, state.action_weights, precision=HIGHEST)


def padded(ls: LinearSpec, buffer: Buffer):
  """The dual form's rows: the buffer's samples padded to the static capacity C, and their
  weights w_n (0 on empty and padded rows)."""
  extra = ls.config.capacity - buffer.capacity
  if extra < 0:
    raise ValueError(f"capacity={ls.config.capacity} is out of range: allowed >= the buffer capacity {buffer.capacity}")
  pad = lambda x: jnp.pad(x, [(0, extra)] + [(0, 0)] * (x.ndim - 1))  # noqa: E731
  w = valid_weights(buffer, buffer.data.reward.dtype)
  return jax.tree.map(pad, buffer.data), pad(w)


def ridge_weights(ls: LinearSpec, buffer: Buffer, chunk: int, y, reg):
  """The ridge fit to targets y (`y` [capacity], 0 on invalid rows), eq. 3.23 and Alg. 4
  lines 13–15: θ = (ΦᵀWΦ + λI)⁻¹ΦᵀWy (primal), or its Woodbury form (eq. 5.2)
  α = (WKW + λI)⁻¹Wy, K = ΦΦᵀ (dual). One `solvers.masked_solve` (Cholesky).

  Returns:
    θ [M] (primal) or α [C] (dual, aligned with the padded buffer rows).
  """
  if not ls.dual:
    a, b = accumulate_system(dense_rows(ls.grid), ls.grid.size, buffer, chunk, y)
    return masked_solve(a, b, None, reg).x
  data, w = padded(ls, buffer)
  k = features.sample_gram(ls.grid, data.obs, data.action, data.obs, data.action)
  y = jnp.pad(y, (0, ls.config.capacity - buffer.capacity))
  return masked_solve(k, y, w, reg, symmetric=True).x


def lstd_weights(ls: LinearSpec, buffer: Buffer, chunk: int, next_action, gamma, reg):
  """LSTD-Q of the policy π (`next_action` [capacity] = π(s'_n); Lagoudakis & Parr 2003):
  θ = (ΦᵀW(Φ − γΦ'_π) + λI)⁻¹ΦᵀWr (primal), or by the push-through identity
  α = ((K − γK'_π)W + λI)⁻¹r (dual, module docstring). One `solvers.masked_solve` (LU).

  Returns:
    θ [M] (primal) or α [C] (dual).
  """
  if not ls.dual:
    a, b = accumulate_system(dense_rows(ls.grid), ls.grid.size, buffer, chunk, buffer.data.reward, next_action, gamma)
    return masked_solve(a, b, None, reg, symmetric=False).x
  data, w = padded(ls, buffer)
  next_action = jnp.pad(next_action, (0, ls.config.capacity - buffer.capacity))
  k = features.sample_gram(ls.grid, data.obs, data.action, data.obs, data.action)
  k_next = features.sample_gram(ls.grid, data.next_obs, next_action, data.obs, data.action)
  return masked_solve(k - gamma * k_next, data.reward, w, reg, symmetric=False).x


def weights(ls: LinearSpec, state):
  """θ (primal) or α (dual): what `solve` and `update` act on."""
  return state.alpha if ls.dual else state.theta


def with_weights(ls: LinearSpec, state, buffer: Buffer, new_weights):
  """The state holding `new_weights`: θ (primal); α on the buffer's samples, which the dual
  state stores with their cached action weights α_n·φ_a(a_n)ᵀφ_a(·) and axis features."""
  if not ls.dual:
    return PrimalState(new_weights)
  data, w = padded(ls, buffer)
  alpha = new_weights * w
  k_a = features.action_gram_all(ls.grid, data.action, alpha.dtype)  # [A, C]
  stack = features.state_axis_feature_stack(ls.grid, data.obs)
  return DualState(data.obs, data.action, w, alpha, alpha[:, None] * k_a.T, stack)


# The stages of one fit ----------------------------------------------------------------------


def solve(ls: LinearSpec, state, buffer: Buffer, chunk: int, psi_tm1, quantity, w, reg, hp: HParams):
  """θ* = A⁻¹B of the iteration (Table 5.1 and §5.2.1: the least-squares solution), from
  `rule_targets`' per-sample `quantity`:
    SADPP: the ridge fit to y = OΨ_k (eq. 3.23, Alg. 4 lines 13–15);
    LSPE:  the ridge fit to y = r + γ max_a Q_k(s', a) (the TD error plus Q_k(s, a));
    LSPI:  the LSTD-Q fixed point of π_k = greedy(Q_k) (`quantity` holds π_k(s'_n)).
  """
  if ls.rule == "sadpp":
    return ridge_weights(ls, buffer, chunk, quantity * w, reg)
  if ls.rule == "lspe":
    q_sa = at_action(psi_tm1, buffer.data.action)
    return ridge_weights(ls, buffer, chunk, (quantity + q_sa) * w, reg)
  return lstd_weights(ls, buffer, chunk, quantity, hp.gamma, reg)


def update(ls: LinearSpec, state, solution, hp: HParams):
  """The update type of Table 5.1. One-shot (SADPP, LSPI): θ_{k+1} = θ*. Iterative (LSPE,
  §5.2.1): θ_{k+1} = θ_k + β·A⁻¹B with A = ΦᵀΦ + λI and B = Φᵀ(y − Φθ_k) − λθ_k (the
  negative gradient of the ridge loss at θ_k), i.e. θ_k + β(θ* − θ_k) — the kernel KLSPE's
  update (`learners.kernel.update`, "iterative"). In the dual form θ_k = ΦᵀWα_k, so the same
  line acts on α (module docstring)."""
  if ls.rule != "lspe":
    return solution
  old = weights(ls, state)
  return old + hp.beta * (solution - old)


def guard(ls: LinearSpec, state, buffer: Buffer, new_weights):
  """NaN guard: the state with `new_weights` if every weight is finite, else `state`.

  Returns:
    (the new state, bool [] finite).
  """
  finite = jnp.all(jnp.isfinite(new_weights))
  candidate = with_weights(ls, state, buffer, jnp.where(finite, new_weights, 0.0))
  return jax.tree.map(lambda new, old: jnp.where(finite, new, old), candidate, state), finite


def fit_residual(ls: LinearSpec, new_state, buffer: Buffer, chunk: int, psi_t, quantity, w, hp: HParams):
  """RMS over the reused samples of Ψ_{k+1}(s_n, a_n) − t_n, t_n the target of the fit:
  OΨ_k (SADPP), r + γ max_a Q_k(s', a) (LSPE), r + γQ_{k+1}(s', π_k(s')) (LSPI: the TD
  error of the LSTD-Q fixed point)."""
  data = buffer.data
  fitted = at_action(all_preferences(ls, new_state, data.obs, chunk), data.action)
  if ls.rule == "sadpp":
    target = quantity
  elif ls.rule == "lspe":
    target = data.reward + hp.gamma * jnp.max(psi_t, axis=1)
  else:
    q_next = at_action(all_preferences(ls, new_state, data.next_obs, chunk), quantity)
    target = data.reward + hp.gamma * q_next
  return rms(jnp.where(w > 0, fitted - target, 0.0), w, filled_mask(buffer).astype(w.dtype))


def bellman_error(ls: LinearSpec, new_state, state, batch: Transitions, hp: HParams, valid=None):
  """Eq. 5.10 over the iteration's new samples: mean |V_{k+1}(s) − (r + γV_k(s'))|, V = L_ηΨ
  (eq. 3.11) for SADPP, max_a Q for LSPI/LSPE; over the rows where `valid` is True
  (default: all; the batch's values must be finite, as `buffer.newest_rows` makes them)."""
  return mean_bellman_error(ls.rule, all_preferences(ls, new_state, batch.obs), batch.reward,
                            all_preferences(ls, state, batch.next_obs), hp, valid)


# The learner's functions -------------------------------------------------------------------


def init(ls: LinearSpec, key, hparams: HParams):
  """θ_0 = 0 (see the module docstring)."""
  del key, hparams
  return init_state(ls)


def preferences(ls: LinearSpec, state, hparams: HParams, obs):
  """[A] Ψ(s, ·) (SADPP) or Q(s, ·) (LSPI, LSPE) of one observation."""
  del hparams
  return all_preferences(ls, state, obs[None])[0]


def fit(ls: LinearSpec, state, buffer: Buffer, batch: Transitions, hparams: HParams):
  """One iteration k: Ψ_k at the reused samples, the rule's targets (`rule_targets`), the
  solve θ* (`solve`), the update (`update`), the NaN guard (`guard`), the metrics.
  Quarantined samples weigh 0 (`valid_weights`) and are left out of the Bellman error."""
  data = buffer.data
  batch, batch_valid = newest_rows(buffer, batch.action.shape[0])
  w = valid_weights(buffer, data.reward.dtype)
  reg = regularizer(w, hparams)
  if ls.dual and buffer.capacity > ls.config.capacity:
    raise ValueError(f"capacity={ls.config.capacity} is out of range: allowed >= the buffer capacity {buffer.capacity}")
  chunk = chunk_rows(buffer, batch.action.shape[0])
  psi_tm1 = all_preferences(ls, state, data.obs, chunk)  # [C, A] Ψ_k at the reused samples
  psi_t = all_preferences(ls, state, data.next_obs, chunk)
  quantity = rule_targets(ls.rule, psi_tm1, data.action, data.reward, psi_t, hparams)
  new_weights = update(ls, state, solve(ls, state, buffer, chunk, psi_tm1, quantity, w, reg, hparams), hparams)
  new_state, finite = guard(ls, state, buffer, new_weights)
  metrics = {
    "bellman_error": bellman_error(ls, new_state, state, batch, hparams, batch_valid),
    "fit_residual": fit_residual(ls, new_state, buffer, chunk, psi_t, quantity, w, hparams),
    "nan": ~finite,
  }
  if ls.rule == "sadpp":  # the DPP targets' range (`Learner.target_range`)
    metrics["target_min"] = jnp.min(jnp.where(w > 0, quantity, jnp.inf))
    metrics["target_max"] = jnp.max(jnp.where(w > 0, quantity, -jnp.inf))
  return new_state, metrics


def _make_config(config, overrides) -> LinearConfig:
  if config is None:
    return LinearConfig(**overrides)
  return dataclasses.replace(config, **overrides) if overrides else config


def linear_learner(rule: Rule, spec: EnvSpec, config: LinearConfig | None = None, **overrides) -> Learner:
  """Builds SADPP, LSPI or LSPE on an RBF grid: binds the functions above to a static
  `LinearSpec` (see the module docstring).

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
  and ``nan`` (non-finite weights: the previous weights are kept); SADPP adds
  ``target_min`` and ``target_max`` of OΨ_k over the reused samples (`Learner.target_range`).
  """
  if rule not in RULES:
    raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
  config = _make_config(config, overrides)
  ls = linear_spec(rule, spec, config)
  fields = {"sadpp": ("eta", "gamma", "sigma"), "lspi": ("gamma", "sigma"), "lspe": ("gamma", "sigma", "beta")}[rule]
  target_range = target_range_for("dpp", spec.num_actions) if rule == "sadpp" else None
  return Learner(name=rule, init=functools.partial(init, ls), preferences=functools.partial(preferences, ls),
                 fit=functools.partial(fit, ls), config=config, hparam_fields=fields, target_range=target_range)


def sadpp(spec: EnvSpec, config: LinearConfig | None = None, **overrides) -> Learner:
  """SADPP with sample reuse (thesis Algorithm 4) on an RBF grid: `linear_learner("sadpp", ...)`."""
  return linear_learner("sadpp", spec, config, **overrides)


def lspi(spec: EnvSpec, config: LinearConfig | None = None, **overrides) -> Learner:
  """LSPI (LSTD-Q with the greedy policy; Lagoudakis & Parr 2003): `linear_learner("lspi", ...)`."""
  return linear_learner("lspi", spec, config, **overrides)


def lspe(spec: EnvSpec, config: LinearConfig | None = None, **overrides) -> Learner:
  """LSPE, θ ← θ + β A⁻¹B (thesis §5.2.1; Nedić & Bertsekas 2003): `linear_learner("lspe", ...)`."""
  return linear_learner("lspe", spec, config, **overrides)
