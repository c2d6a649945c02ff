"""Local Update DPP and Local Update LSPI on an RBF grid (thesis chapter 4, Algorithm 5).

Ψ(s, a) = φ(s, a)ᵀθ on a product grid of Gaussian RBFs (`dpp_jax.features`, eq. 4.4), as
in SADPP, but each iteration refits only the weights of the *active* RBFs:

  1. NNS (eq. 4.5, Alg. 5 line 4; `select_active`): the P_NNS grid centres nearest to
     each new sample x* = [s*, a*] of the iteration (`features.nearest_centers`, found
     from the grid's axes, never from all M centres) make the active set i_active;
  2. targets over all reused samples (lines 5–11; `targets`, `residual_targets`): OΨ_k
     for LUDPP (eq. 3.17), the greedy next actions π_k for LULSPI; see ``targets`` below
     for which Ψ_k;
  3. θ_{k+1}(i_active) = A⁻¹B (lines 12–14; `primal_solve` or `dual_solve`, then `update`)
     with φ' the active features: the ridge of Alg. 4 (A = Σ φ'φ'ᵀ + σ²N I, B = Σ y φ')
     for LUDPP, LSTD-Q (A = Σ φ'(φ' − γφ'_π)ᵀ + σ²N I, B = Σ r̃ φ') for LULSPI (§4.2: "we
     combine NNS with LSPI"). Every other weight keeps its value.

`local_learner` binds these module-level functions (`init`, `preferences`, `fit` and its
stages above, `fit_residual`, `bellman_error`) to a static `LocalSpec` with
`functools.partial`, as `dpp_jax.learners.kernel` does.

Conventions:
  - The active set has a static capacity (``LUDPPConfig.capacity``): slots [0, size) hold
    distinct flat centre indices in discovery order (sample by sample, nearest first) and
    ``mask`` marks them, as `dpp_jax.dictionary.KernelDictionary` does. Candidates beyond
    the capacity are dropped and ``full`` is set (sticky); nothing is overwritten.
  - ``active_set="iteration"`` (the default, the thesis's reading): i_active holds only
    the NNS of the iteration's new samples (eq. 4.5 takes D^k; Fig. 4.7 draws the active
    centres of each iteration from its samples; §4.3 explains LULSPI's failure by "the
    active RBFs updated in the current iteration contributed less to the samples in the
    next iteration"). Weights outside it keep their values and still count in Ψ (for
    exploration, the test rollout and the next iteration). ``"cumulative"``: the active
    set is the union over all iterations so far (a growing dictionary of RBFs): with
    θ_0 = 0 all non-zero weights are then active and each fit is SADPP (LSPI) restricted
    to the RBFs near any sample so far.
  - ``targets`` (matters with ``"iteration"`` only). Write Ψ_k = Ψ'_k + Ψ''_k, the active
    part Ψ'_k = θ_k(i_active)ᵀφ' and the rest. ``"active"``, line 7 literally: the targets
    are built from Ψ'_k alone (y = OΨ'_k; π_k greedy for Ψ'_k; r̃ = r). Where the active
    set does not hold an RBF of every action at a state (P_NNS small against the number
    of actions), M_ηΨ'_k there sees 0 for the missing actions, so the targets are wrong at
    every such state, and this reading learns little where P_NNS is small (the LineWorld
    comparison: docs/reference/performance.md, "Numbers behind other library choices").
    ``"residual"`` (default): the active block is fitted, with Ψ''_k fixed, to the target
    of the whole Ψ_k — a block coordinate step of the same least-squares problem:
    y = OΨ_k − Ψ''_k(s, a) (LUDPP);
    π_k greedy for Ψ_k and r̃ = r − Q''_k(s, a) + γQ''_k(s', π_k(s')) (LULSPI, the LSTD-Q
    fixed point with the inactive part fixed). With ``"cumulative"`` Ψ''_k = 0 and both
    are the same.
  - θ_0 = 0; the full θ ∈ R^M is stored (M < 2^31; the thesis's largest grid, 3^12 =
    531441, is 2 MiB in float32). Ψ(s, ·) of a new state costs O(M) by axis contractions
    (`features.contract`) with ``"iteration"``, O(capacity·(d_s + A)) from the active set
    with ``"cumulative"``.
  - The regulariser is σ²·N·I on the active block, N the number of reused samples (Alg. 5
    line 12); unused slots get a unit diagonal and weight 0.
  - Two exact forms of the active solve (``LUDPPConfig.solver``), as in
    `dpp_jax.learners.linear`:
      ``"primal"``: A [cap, cap] accumulated over the buffer and solved, Cholesky for LUDPP,
        LU for LULSPI (A is not symmetric); O(N·cap² + cap³) time, O(cap²) memory.
      ``"dual"``: the same θ(i_active) from an N×N system over the buffer rows (N its
        capacity), with Φ' [N, cap] the active features and W = diag(w):
          ridge (eq. 5.2, Woodbury):  θ' = Φ'ᵀW (W K W + λI)⁻¹ W y,      K = Φ'Φ'ᵀ;
          LSTD-Q (push-through):      θ' = Φ'ᵀW ((K − γK'_π) W + λI)⁻¹ r̃,  K'_π = Φ'_πΦ'ᵀ,
        K accumulated over column blocks of the active set (`active_sample_gram`), so
        Φ' is never held whole: O(N²·cap + N³) time, O(N² + N·block) memory. This is the
        form for the thesis's finger (§4.3.3: P_NNS = 500, ~10⁵ active RBFs against
        N ≤ 5000 samples), where the primal block is 3 × 39 GB.
    Both agree to round-off for σ > 0 (tests/test_ludpp.py, float64).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp

from dpp_jax import features
from dpp_jax.buffer import Buffer, Transitions, filled_mask, newest_rows
from dpp_jax.env import EnvSpec
from dpp_jax.features import Metric, RBFGrid
from dpp_jax.hparams import HParams, check_positive_int
from dpp_jax.learners.base import Learner
from dpp_jax.learners.linear import (
  Rule,
  accumulate_system,
  at_action,
  chunk_rows,
  map_rows,
  mean_bellman_error,
  regularizer,
  rms,
  rule_targets,
  valid_weights,
)
from dpp_jax.solvers import HIGHEST, masked_solve

ActiveMode = Literal["iteration", "cumulative"]
Targets = Literal["active", "residual"]
Solver = Literal["primal", "dual"]
_SENTINEL = 2**31 - 1  # larger than any flat index (M < 2^31)


@dataclasses.dataclass(frozen=True)
class LUDPPConfig:
  """Static configuration of LUDPP / LULSPI.

  Attributes:
    grid: the `RBFGrid` (required; `features.rbf_grid(spec, low=..., high=...)`).
    num_nearest: P_NNS ≥ 1, nearest centres per new sample (thesis: 1–1000).
    capacity: static capacity of the active set (with ``"iteration"`` at most
      samples-per-iteration × P_NNS are needed).
    active_set: ``"iteration"`` (thesis) or ``"cumulative"``; see the module docstring.
    metric: NNS distance, ``"feature"`` (Σ‖Δ‖²/ξ², i.e. largest φ) or ``"euclidean"``.
    targets: ``"residual"`` (default) or ``"active"`` (line 7 literally); see the module
      docstring.
    solver: ``"primal"`` (cap × cap system) or ``"dual"`` (N × N over the buffer rows);
      see the module docstring. Dual pays when the active capacity exceeds the buffer's.
    block: active slots per column block of the dual Gram (memory O(N·block)).
  """

  grid: RBFGrid | None = None
  num_nearest: int = 10
  capacity: int = 4096
  active_set: ActiveMode = "iteration"
  metric: Metric = "feature"
  targets: Targets = "residual"
  solver: Solver = "primal"
  block: int = 2048

  def __post_init__(self):
    if not isinstance(self.grid, RBFGrid):
      raise ValueError("grid must be an RBFGrid: build one with dpp_jax.features.rbf_grid(spec, low=..., high=...)")
    self.grid.check_flat_indexable()
    check_positive_int("num_nearest", self.num_nearest, maximum=self.grid.size)
    check_positive_int("capacity", self.capacity)
    if self.active_set not in ("iteration", "cumulative"):
      raise ValueError(f"active_set must be 'iteration' or 'cumulative', got {self.active_set!r}")
    if self.targets not in ("active", "residual"):
      raise ValueError(f"targets must be 'active' or 'residual', got {self.targets!r}")
    if self.metric not in ("feature", "euclidean"):
      raise ValueError(f"metric must be 'feature' or 'euclidean', got {self.metric!r}")
    if self.solver not in ("primal", "dual"):
      raise ValueError(f"solver must be 'primal' or 'dual', got {self.solver!r}")
    check_positive_int("block", self.block)


class ActiveSet(NamedTuple):
  """A fixed-capacity set of distinct flat RBF indices.

  Attributes:
    index: [cap] int32 flat centre indices; slots ≥ size hold 0 (ignored).
    mask: [cap] bool, ``arange(cap) < size``.
    size: int32 [] number of used slots.
    full: bool [] set (and kept) once a candidate was refused for lack of room.
  """

  index: jax.Array
  mask: jax.Array
  size: jax.Array
  full: jax.Array


class LUDPPState(NamedTuple):
  """Learner state of LUDPP / LULSPI.

  Attributes:
    theta: [M] weights of every RBF of the grid.
    active: the active set of the last fit (i_active of Alg. 5).
  """

  theta: jax.Array
  active: ActiveSet


def active_set_init(capacity: int) -> ActiveSet:
  return ActiveSet(
    index=jnp.zeros((capacity,), jnp.int32),
    mask=jnp.zeros((capacity,), bool),
    size=jnp.zeros((), jnp.int32),
    full=jnp.zeros((), bool),
  )


def active_set_insert(active: ActiveSet, candidates: jax.Array, valid=None) -> tuple[ActiveSet, jax.Array]:
  """Adds the candidates [K] (flat indices) not yet in the set, in order, while room lasts.

  Duplicates among the candidates and members already in the set are skipped, and so are
  the candidates where `valid` [K] is False (default: none; a quarantined sample's
  centres, `dpp_jax.buffer`). Fixed shapes throughout: a sort for membership
  (O((cap + K) log)), a cumsum for the slots.

  Returns:
    (the grown set, int32 [] number added).
  """
  capacity = active.index.shape[0]
  candidates = candidates.astype(jnp.int32)
  if valid is not None:  # invalid ones sort last, as the sentinel no real index equals
    candidates = jnp.where(valid, candidates, _SENTINEL)
  members = jnp.sort(jnp.where(active.mask, active.index, _SENTINEL))
  pos = jnp.minimum(jnp.searchsorted(members, candidates), capacity - 1)
  known = members[pos] == candidates
  order = jnp.argsort(candidates, stable=True)
  ranked = candidates[order]
  first_ranked = jnp.concatenate([jnp.ones((1,), bool), ranked[1:] != ranked[:-1]])
  first = jnp.zeros(candidates.shape, bool).at[order].set(first_ranked)
  new = first & ~known
  if valid is not None:
    new = new & valid
  slot = active.size + jnp.cumsum(new, dtype=jnp.int32) - 1
  accept = new & (slot < capacity)
  index = active.index.at[jnp.where(accept, slot, capacity)].set(candidates, mode="drop")
  num_added = jnp.sum(accept, dtype=jnp.int32)
  size = active.size + num_added
  grown = ActiveSet(
    index=index,
    mask=jnp.arange(capacity, dtype=jnp.int32) < size,
    size=size,
    full=active.full | jnp.any(new & ~accept),
  )
  return grown, num_added


def _active_blocks(active: ActiveSet, block: int) -> tuple[jax.Array, jax.Array]:
  """The slots as [num_blocks, block] index and mask arrays (the tail padded as unused)."""
  capacity = active.index.shape[0]
  block = min(block, capacity)
  num_blocks = -(-capacity // block)
  pad = num_blocks * block - capacity
  return (jnp.pad(active.index, (0, pad)).reshape(num_blocks, block),
          jnp.pad(active.mask, (0, pad)).reshape(num_blocks, block))


def _block_features(grid: RBFGrid, obs, action, index, mask, dtype):
  """[N, block] φ_c(s_n, a_n) of the centres `index`; unused slots give 0."""
  phi = jax.vmap(lambda o, a: features.features_at(grid, o, a, index))(obs, action)
  return phi * mask.astype(dtype)[None, :]


def active_sample_gram(grid: RBFGrid, active: ActiveSet, block: int, rows, cols=None) -> jax.Array:
  """K[n, m] = Σ_{c ∈ i_active} φ_c(x_n) φ_c(x'_m), [N_rows, N_cols], over column blocks.

  Args:
    rows, cols: (obs [N, d_s], action [N]) pairs; ``cols=None`` means cols = rows (the
      block's features are then computed once).
  Only the blocks that hold used slots run (a dynamic trip count).
  """
  index_blocks, mask_blocks = _active_blocks(active, block)
  width = index_blocks.shape[1]
  dtype = rows[0].dtype
  num_cols = rows[0].shape[0] if cols is None else cols[0].shape[0]

  def body(i, gram):
    phi_rows = _block_features(grid, *rows, index_blocks[i], mask_blocks[i], dtype)
    phi_cols = phi_rows if cols is None else _block_features(grid, *cols, index_blocks[i], mask_blocks[i], dtype)
    return gram + jnp.matmul(phi_rows, phi_cols.T, precision=HIGHEST)

  num_blocks = (active.size + width - 1) // width
  return jax.lax.fori_loop(0, num_blocks, body, jnp.zeros((rows[0].shape[0], num_cols), dtype))


def active_weights_from_dual(grid: RBFGrid, active: ActiveSet, block: int, rows, coef) -> jax.Array:
  """θ' = Φ'ᵀ coef, [cap], Φ' the active features of `rows` (computed block by block)."""
  index_blocks, mask_blocks = _active_blocks(active, block)
  num_blocks, width = index_blocks.shape
  capacity = active.index.shape[0]

  def body(i, theta):
    phi = _block_features(grid, *rows, index_blocks[i], mask_blocks[i], coef.dtype)
    return theta.at[i].set(jnp.matmul(coef, phi, precision=HIGHEST))  # vᵀΦ, not Φᵀv (kernel.chunk_sums)

  theta = jax.lax.fori_loop(0, (active.size + width - 1) // width, body, jnp.zeros((num_blocks, width), coef.dtype))
  return theta.reshape(-1)[:capacity]


# Static spec ------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class LocalSpec:
  """Everything static the functions below need: the rule and the configuration.

  Attributes:
    rule: ``"sadpp"`` (LUDPP) or ``"lspi"`` (LULSPI).
    config: the `LUDPPConfig`.
  """

  rule: Rule
  config: LUDPPConfig

  @property
  def grid(self) -> RBFGrid:
    return self.config.grid

  @property
  def name(self) -> str:
    return "ludpp" if self.rule == "sadpp" else "lulspi"

  @property
  def cumulative(self) -> bool:
    return self.config.active_set == "cumulative"

  @property
  def residual(self) -> bool:
    """The block-coordinate targets (``targets="residual"``; identical to "active" when cumulative)."""
    return self.config.targets == "residual" and not self.cumulative


def local_spec(rule: Rule, spec: EnvSpec, config: LUDPPConfig) -> LocalSpec:
  """The `LocalSpec` of a rule, an environment spec and a configuration (checks the rule
  and that the grid was built for `spec`)."""
  if rule not in ("sadpp", "lspi"):
    raise ValueError(f"rule must be 'sadpp' (LUDPP) or 'lspi' (LULSPI), got {rule!r}")
  config.grid.check_spec(spec)
  return LocalSpec(rule=rule, config=config)


# Ψ from the active set or from every weight -----------------------------------------------


def active_preferences(ls: LocalSpec, theta_active, active: ActiveSet, obs, batch_size=None):
  """[N, A] Ψ'(s_n, ·) = θ'ᵀφ'(s_n, ·) = Σ_{c active} θ_c φ_c(s_n, ·) (Alg. 5 lines 7–8):
  [B, cap] state factors times the [cap, A] action factors, in row blocks of ``batch_size``
  (memory O(B·cap))."""
  phi_a = features.action_features_at(ls.grid, active.index, theta_active.dtype)  # [A, cap]
  weighted = phi_a * jnp.where(active.mask, theta_active, 0.0)[None, :]

  def one(o):
    return jnp.matmul(weighted, features.state_features_at(ls.grid, o, active.index), precision=HIGHEST)

  return map_rows(one, obs, batch_size)


def all_preferences(ls: LocalSpec, state: LUDPPState, obs, batch_size=None):
  """[N, A] Ψ(s_n, ·) = θᵀφ(s_n, ·) with every weight (eq. 4.4): axis contractions of the
  whole θ, or the active-set gather when cumulative (every non-zero weight is active)."""
  if ls.cumulative:
    return active_preferences(ls, state.theta[state.active.index], state.active, obs, batch_size)
  return map_rows(lambda o: features.contract(ls.grid, state.theta, o), obs, batch_size)


# The stages of one fit ----------------------------------------------------------------------


def select_active(ls: LocalSpec, state: LUDPPState, batch: Transitions, valid=None) -> tuple[ActiveSet, jax.Array]:
  """Step 1, NNS (eq. 4.5, Alg. 5 line 4): i_active from the P_NNS grid centres nearest to
  each new sample, added to an empty set ("iteration") or to the last one ("cumulative");
  the ``full`` flag is sticky either way. Samples where `valid` [B] is False (quarantined)
  add no centre.

  Returns:
    (the active set, int32 [] number of slots added).
  """
  nearest = jax.vmap(lambda o, a: features.nearest_centers(ls.grid, o, a, ls.config.num_nearest,
                                                           metric=ls.config.metric)[0])
  near = nearest(batch.obs, batch.action)  # [B, P_NNS]
  if valid is not None:
    valid = jnp.broadcast_to(valid[:, None], near.shape).reshape(-1)
  start = state.active if ls.cumulative else active_set_init(ls.config.capacity)._replace(full=state.active.full)
  return active_set_insert(start, near.reshape(-1), valid)


def targets(ls: LocalSpec, state: LUDPPState, active: ActiveSet, data: Transitions, chunk: int, hp: HParams):
  """Step 2 (Alg. 5 lines 5–11): per reused sample, the quantity of `linear.rule_targets`
  (LUDPP: the regression target y_n, eq. 3.17; LULSPI: π_k(s'_n)) and the reward r̃_n of
  the LSTD-Q right-hand side. ``targets="active"`` (line 7 literally): from Ψ'_k = θ'_kᵀφ'
  alone, r̃ = r; ``"residual"``: `residual_targets`.

  Returns:
    (quantity [N], r̃ [N]).
  """
  theta_k = jnp.where(active.mask, state.theta[active.index], 0.0)  # θ'_k of eq. 4.5
  psi_tm1 = active_preferences(ls, theta_k, active, data.obs, chunk)  # Ψ'_k: the active part
  psi_t = active_preferences(ls, theta_k, active, data.next_obs, chunk)
  if ls.residual:
    return residual_targets(ls, state, psi_tm1, psi_t, data, chunk, hp)
  return rule_targets(ls.rule, psi_tm1, data.action, data.reward, psi_t, hp), data.reward


def residual_targets(ls: LocalSpec, state: LUDPPState, psi_tm1, psi_t, data: Transitions, chunk: int, hp: HParams):
  """The block-coordinate targets (module docstring, ``targets="residual"``): with
  Ψ_k = Ψ'_k + Ψ''_k and the inactive part Ψ''_k fixed, the active block is fitted to what
  Ψ''_k leaves of the target of the whole Ψ_k:
    LUDPP:  y = OΨ_k(s, a) − Ψ''_k(s, a)  (eq. 3.17 with every weight), r̃ = r;
    LULSPI: π_k greedy for Ψ_k, r̃ = r − Q''_k(s, a) + γQ''_k(s', π_k(s')).

  Args:
    psi_tm1, psi_t: [N, A] Ψ'_k at s_n and s'_n.

  Returns:
    (quantity [N], r̃ [N]) as `targets`.
  """
  full_tm1, full_t = all_preferences(ls, state, data.obs, chunk), all_preferences(ls, state, data.next_obs, chunk)
  other_tm1 = at_action(full_tm1 - psi_tm1, data.action)
  quantity = rule_targets(ls.rule, full_tm1, data.action, data.reward, full_t, hp)
  if ls.rule == "sadpp":
    return quantity - other_tm1, data.reward
  other_t = at_action(full_t - psi_t, quantity)
  return quantity, data.reward - other_tm1 + hp.gamma * other_t


def primal_solve(ls: LocalSpec, active: ActiveSet, buffer: Buffer, chunk: int, quantity, reward, w, reg,
                 hp: HParams):
  """Step 3, primal (Alg. 5 lines 12–14): A [cap, cap] and B accumulated over the buffer
  (`linear.accumulate_system`) with φ' the active features, and θ'_{k+1} = A⁻¹B by
  `solvers.masked_solve` (unused slots pinned to 0):
    LUDPP:  A = Σ φ'φ'ᵀ + σ²N I, B = Σ y φ' (the ridge of eq. 3.23, Cholesky);
    LULSPI: A = Σ φ'(φ' − γφ'_π)ᵀ + σ²N I, B = Σ r̃ φ' (LSTD-Q, LU).
  """
  phi_fn = jax.vmap(lambda o, a: features.features_at(ls.grid, o, a, active.index))
  used = active.mask.astype(w.dtype)
  capacity = ls.config.capacity
  if ls.rule == "sadpp":
    a, b = accumulate_system(phi_fn, capacity, buffer, chunk, quantity * w)
    return masked_solve(a, b, used, reg, symmetric=True).x
  a, b = accumulate_system(phi_fn, capacity, buffer, chunk, reward, quantity, hp.gamma)
  return masked_solve(a, b, used, reg, symmetric=False).x


def dual_solve(ls: LocalSpec, active: ActiveSet, data: Transitions, w, quantity, reward, reg, hp: HParams):
  """Step 3, dual (module docstring): the same θ'_{k+1} from the N × N system over the
  buffer rows, K = Φ'Φ'ᵀ accumulated over column blocks (`active_sample_gram`):
    LUDPP:  θ' = Φ'ᵀW (WKW + λI)⁻¹Wy (eq. 5.2, Woodbury);
    LULSPI: θ' = Φ'ᵀW ((K − γK'_π)W + λI)⁻¹r̃ (push-through), K'_π = Φ'_πΦ'ᵀ.
  """
  block, rows = ls.config.block, (data.obs, data.action)
  gram = active_sample_gram(ls.grid, active, block, rows)
  if ls.rule == "sadpp":
    coef = masked_solve(gram, quantity, w, reg, symmetric=True).x
  else:
    gram_next = active_sample_gram(ls.grid, active, block, (data.next_obs, quantity), rows)
    coef = masked_solve(gram - hp.gamma * gram_next, reward, w, reg, symmetric=False).x
  return active_weights_from_dual(ls.grid, active, block, rows, coef * w)


def update(ls: LocalSpec, state: LUDPPState, active: ActiveSet, theta_active):
  """Step 3's write-back (Alg. 5 line 14): θ_{k+1}(i_active) = θ'_{k+1}, every other weight
  kept bit for bit; the NaN guard keeps θ_k whole when θ' is not finite.

  Returns:
    (the new state, bool [] finite).
  """
  finite = jnp.all(jnp.isfinite(theta_active))
  slots = jnp.where(active.mask & finite, active.index, ls.grid.size)  # out of range: dropped
  theta = state.theta.at[slots].set(theta_active, mode="drop")
  return LUDPPState(theta=theta, active=active), finite


def fit_residual(ls: LocalSpec, active: ActiveSet, theta_active, data: Transitions, chunk: int, quantity, reward, w,
                 hp: HParams, filled=None):
  """RMS over the reused samples of Ψ'_{k+1}(s_n, a_n) − t_n, t_n the target the active block
  was fitted to: y (LUDPP), r̃ + γQ'_{k+1}(s', π_k(s')) (LULSPI, the LSTD-Q fixed point).
  `filled`: the filled rows' weights (`linear.rms`)."""
  fitted = at_action(active_preferences(ls, theta_active, active, data.obs, chunk), data.action)
  if ls.rule == "sadpp":
    target = quantity
  else:
    q_next = at_action(active_preferences(ls, theta_active, active, data.next_obs, chunk), quantity)
    target = reward + hp.gamma * q_next
  return rms(jnp.where(w > 0, fitted - target, 0.0), w, filled)


def bellman_error(ls: LocalSpec, new_state: LUDPPState, state: LUDPPState, batch: Transitions, hp: HParams,
                  valid=None):
  """Eq. 5.10 over the iteration's new samples with the full Ψ: mean |V_{k+1}(s) − (r + γV_k(s'))|,
  over the rows where `valid` is True (default: all)."""
  return mean_bellman_error(ls.rule, all_preferences(ls, new_state, batch.obs), batch.reward,
                            all_preferences(ls, state, batch.next_obs), hp, valid)


# The learner's functions -------------------------------------------------------------------


def init(ls: LocalSpec, key, hparams: HParams) -> LUDPPState:
  """θ_0 = 0, no active RBF (Alg. 5 line 1)."""
  del key, hparams
  theta = jnp.zeros((ls.grid.size,), jnp.result_type(float))
  return LUDPPState(theta=theta, active=active_set_init(ls.config.capacity))


def preferences(ls: LocalSpec, state: LUDPPState, hparams: HParams, obs):
  """[A] Ψ(s, ·) (LUDPP) or Q(s, ·) (LULSPI) of one observation, with every weight."""
  del hparams
  return all_preferences(ls, state, obs[None])[0]


def fit(ls: LocalSpec, state: LUDPPState, buffer: Buffer, batch: Transitions, hparams: HParams):
  """One iteration of Alg. 5: NNS (`select_active`), targets (`targets`), the active solve
  (`primal_solve` or `dual_solve`), the write-back (`update`), the metrics. Quarantined
  samples (`dpp_jax.buffer`) weigh 0 in the solve, add no active centre and are left out
  of the Bellman error."""
  data = buffer.data
  w = valid_weights(buffer, data.reward.dtype)
  reg = regularizer(w, hparams)
  batch, batch_valid = newest_rows(buffer, batch.action.shape[0])
  active, num_added = select_active(ls, state, batch, batch_valid)
  chunk = chunk_rows(buffer, batch.action.shape[0])
  quantity, reward = targets(ls, state, active, data, chunk, hparams)
  if ls.config.solver == "dual":
    theta_active = dual_solve(ls, active, data, w, quantity, reward, reg, hparams)
  else:
    theta_active = primal_solve(ls, active, buffer, chunk, quantity, reward, w, reg, hparams)
  new_state, finite = update(ls, state, active, theta_active)
  residual = fit_residual(ls, active, theta_active, data, chunk, quantity, reward, w, hparams,
                          filled_mask(buffer).astype(w.dtype))
  metrics = {
    "active_count": active.size,
    "active_fraction": active.size.astype(w.dtype) / ls.grid.size,
    "active_added": num_added,
    "active_full": active.full,
    "bellman_error": bellman_error(ls, new_state, state, batch, hparams, batch_valid),
    "fit_residual": residual,
    "nan": ~finite,
  }
  return new_state, metrics


def local_learner(rule: Rule, spec: EnvSpec, config: LUDPPConfig | None = None, **overrides) -> Learner:
  """Builds LUDPP (``rule="sadpp"``) or LULSPI (``rule="lspi"``): binds the functions above
  to a static `LocalSpec`; see the module docstring.

  Fit metrics (same keys every iteration): ``active_count`` (size of i_active),
  ``active_fraction`` (of all M grid RBFs), ``active_added`` (new slots this iteration),
  ``active_full``, ``bellman_error`` (eq. 5.10 over the new batch with the full Ψ),
  ``fit_residual`` (RMS over the reused samples of Ψ'_{k+1}(s, a) − target, as in
  `dpp_jax.learners.linear`) and ``nan`` (non-finite weights: θ_k is kept).
  """
  if rule not in ("sadpp", "lspi"):
    raise ValueError(f"rule must be 'sadpp' (LUDPP) or 'lspi' (LULSPI), got {rule!r}")
  if config is None:
    config = LUDPPConfig(**overrides)
  elif overrides:
    config = dataclasses.replace(config, **overrides)
  ls = local_spec(rule, spec, config)
  fields = ("eta", "gamma", "sigma") if rule == "sadpp" else ("gamma", "sigma")
  return Learner(name=ls.name, init=functools.partial(init, ls), preferences=functools.partial(preferences, ls),
                 fit=functools.partial(fit, ls), config=config, hparam_fields=fields)


def ludpp(spec: EnvSpec, config: LUDPPConfig | None = None, **overrides) -> Learner:
  """LUDPP using RBFs (thesis Algorithm 5): `local_learner("sadpp", ...)`."""
  return local_learner("sadpp", spec, config, **overrides)


def lulspi(spec: EnvSpec, config: LUDPPConfig | None = None, **overrides) -> Learner:
  """LULSPI (thesis §4.2): LSTD-Q refit of the active RBFs only: `local_learner("lspi", ...)`."""
  return local_learner("lspi", spec, config, **overrides)
