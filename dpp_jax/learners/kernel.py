"""The kernel learners of Table 5.1 (KDPP, KLSPI, KLSPE) as one core with two switches.

Table 5.1 lists the compared algorithms by "KL term" and "update type". Its three kernel
rows are the cells of a 2×2 of two static choices of `kernel_learner`:

                        update="one_shot"          update="iterative" (learning rate β)
  target="dpp"   (KL)   KDPP   (§5.1, Alg. 6)      not in the thesis (damped KDPP)
  target="greedy" (no)  KLSPI  (Xu et al. 2007)    KLSPE  (Jung & Polani 2007)

Everything else is shared: the representation, the ALD dictionary, the sample-reuse
buffer (all iterations' samples), the Gram matrix, the prior, the NaN guard and the
metrics; the exploration (soft-max of η_explore times the preferences, eq. 5.9) and
the greedy test rollout are `dpp_jax.train`'s, the same for all three.

Representation. A function of x = [s / obs_scale, action encoding] on a dictionary D of
fixed capacity C (online ALD selection, eq. 5.8): f(x) = b + Σ_c α_c k(x, x_c) with a
Gaussian kernel that factorises into state and action parts (k = k_s·k_a), so f(s, ·)
for all actions is one [C]·[C, A] product. f is the action preference Ψ for "dpp" and
the action value Q for "greedy"; `Learner.preferences` returns it either way.

One iteration k (`fit`), given the buffer of N reused samples and the iteration's new
batch. φ_n ∈ R^C are the kernel features of x_n = (s_n, a_n) on the grown dictionary, Φ
stacks them [N, C]; λ = σ²·N or σ² (`KernelConfig.regularizer`) and P = I
(``ridge="feature"``) or K_DD (``"sor"``):
  1. grow D with the new samples whose ALD score δ* exceeds TOL; new entries start with
     α = 0 (§5.1.4), so f_k is unchanged by the growth;
  2. one-step targets of the previous iterate over all reused samples:
       "dpp":    y_n = OΨ_k(s_n, a_n) = Ψ_k(s_n, a_n) + r_n + γ M_ηΨ_k(s'_n) − M_ηΨ_k(s_n)
                 (eq. 3.17, Alg. 4 line 12);
       "greedy": y_n = r_n + γ max_a Q_k(s'_n, a) = r_n + γ Q_k(s'_n, π_k(s'_n)), π_k the
                 greedy policy of Q_k (§2.2);
     the prior b = zero / mean / min of the y_n (`KernelConfig.prior`);
  3. the least-squares solution of the iteration, θ_new = A⁻¹B in the thesis's words (§5.2.1):
       regression ("dpp"; "greedy" with "iterative"), eqs. 3.23 and 5.3–5.7:
         α* = (ΦᵀΦ + λP)⁻¹ Φᵀ(y − b);
       LSTD-Q ("greedy" with "one_shot"), the fixed point of the projected Bellman
       equation of π_k, Φᵀ(b + Φα − r − γ(b + Φ'_π α)) = −λPα:
         α* = (Φᵀ(Φ − γΦ'_π) + λP)⁻¹ Φᵀ(r − (1 − γ) b),
       Φ'_π [N, C] the features of (s'_n, π_k(s'_n)). "dpp" needs no fixed-point solve:
       OΨ_k depends on the previous iterate only, so its projected equation is the regression;
  4. the update: "one_shot": α_{k+1} = α*, b_{k+1} = b. "iterative":
         α_{k+1} = α_k + β(α* − α_k),   b_{k+1} = b_k + β(b − b_k),
     which is the thesis's θ_new = θ_old + β A⁻¹B with A = ΦᵀΦ + λP and
     B = Φᵀ(y − b − Φα_k) − λPα_k (the negative gradient of the ridge loss at α_k, so A⁻¹B
     is its Newton step). With β = 1 KLSPE is fitted Q-iteration (a ridge fit to the TD
     targets); β < 1 damps it.

Quarantined samples (non-finite ones, stored as zeros and masked by `dpp_jax.buffer`) take
no part in any of this: they weigh 0 in every sum over the reused samples (N counts the
others), are never dictionary candidates, and are left out of the metrics.

The Bellman error (eq. 5.10) is reported as ``bellman_error``, the mean over the
iteration's new samples of |V_{k+1}(s) − (r + γ V_k(s'))|, with V = L_ηΨ (eq. 3.11) for
"dpp" and V = max_a Q for "greedy" (eq. 5.10 defines V as "translated from the action
preferences function/Q function": the value of the learned function); V_k is the
previous iterate, V_{k+1} the one `fit` returns.

From the thesis's text to the code, and what was a choice:
  - Table 5.1 and §5.2.1 fix the structure above (one-shot θ = A⁻¹B vs θ + βA⁻¹B, same
    dictionary rule, TOL, σ, γ and kernel for all kernel learners). KLSPI and KLSPE are
    only cited [90–92]: LSTD-Q on ALD-selected state-action kernel features (Xu et al.
    2007) and LSPE's damped projected iteration (Jung & Polani 2007; Nedić & Bertsekas
    2003) follow those papers; their pseudocode is not in the thesis.
  - Choice: the policy KLSPI and KLSPE evaluate is the greedy policy of the previous
    iterate (off-policy, as in LSPI), not the soft-max exploration policy that made the
    samples, and KLSPE is LSPE(0) (one-step targets) — the thesis gives no λ.
  - Choice: the regulariser is Alg. 4's σ²·N or eqs. 5.1–5.3's σ² (`regularizer`; the
    `thesis` preset takes σ², the reading study's choice) on the same matrix form
    (`ridge`) for all three; for LSTD-Q it is added to the non-symmetric Φᵀ(Φ − γΦ'_π), solved by LU.
  - Choice: the prior b is a statistic of the one-step targets y for all three. For
    LSTD-Q it is held fixed while α solves the fixed point, hence the (1 − γ)·b in its
    right-hand side; for "iterative" it is damped like α.
  - Choice: "dpp" with "iterative" (Ψ_{k+1} = Ψ_k + β(ridge(OΨ_k) − Ψ_k)) is allowed
    for completeness of the 2×2; no factory names it and the thesis does not test it.
  - Choices the thesis leaves open for KDPP (ridge form, prior, regulariser, bandwidths)
    are options here and are discussed in docs/reference/algorithms.md.

How the steps are computed (the kernel rows in blocks of dictionary slots, the sums over
the samples in chunks, the next states' rows taken from the next sample, the Gram kept and
updated, the solve on the used block, capacity buckets) is `KernelConfig.execution`, a
`kernel_exec.KernelExecution`: it changes the cost, never the result beyond float rounding,
and its machinery is `dpp_jax.learners.kernel_exec`.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dpp_jax import kernels, operators
from dpp_jax.buffer import Buffer, Transitions, masked_mean, newest_rows, valid_mean
from dpp_jax.dictionary import KernelDictionary, dictionary_center, dictionary_init, dictionary_insert
from dpp_jax.env import EnvSpec
from dpp_jax.hparams import HParams, check_positive_int
from dpp_jax.learners import kernel_exec as ex
from dpp_jax.learners.base import CapacityPlan, Learner, target_range_for
from dpp_jax.learners.kernel_exec import KernelExecution
from dpp_jax.solvers import HIGHEST, Solution

Target = Literal["dpp", "greedy"]
Update = Literal["one_shot", "iterative"]
TARGETS = ("dpp", "greedy")
UPDATES = ("one_shot", "iterative")


@dataclasses.dataclass(frozen=True)
class KernelConfig:
  """Static configuration of a kernel learner: what it computes (anything that changes the
  result beyond float rounding), and how (`execution`).

  Attributes:
    capacity: dictionary capacity C (static; the mask holds the actual size).
    ridge: the regulariser's matrix P in A + λP. ``"feature"``: P = I, the thesis's
      SADPP solve (Alg. 4, eq. 3.23) on the dictionary's kernel basis — a kernel least
      squares in the style of KLSPI (Xu et al. 2007). ``"sor"``: P = K_DD, the
      subset-of-regressors kernel ridge, the Nyström approximation of the full kernel
      ridge of eq. 5.3 (K ≈ K_ND K_DD⁻¹ K_DN, eq. 5.6). The same P is used in the
      regression and in LSTD-Q.
    prior: the value the learned function reverts to away from the data, b in
      f(x) = b + k(x)ᵀα, a statistic of the iteration's one-step targets y (module
      docstring). ``"zero"``: b = 0, the plain kernel ridge; with all rewards negative,
      unexplored regions then look better than anything tried (optimism), and the greedy
      policy runs off to them. ``"mean"``: b = the mean target (unexplored looks average).
      ``"min"``: b = the smallest target of the iteration (pessimism: the greedy policy
      keeps to where it has data, and the soft-max exploration widens that region step by
      step, the local-update view of §3.4).
    regularizer: the scale λ of the ridge term. ``"sigma2_n"``: λ = σ²·N, Alg. 4 line 13
      and the 1/N-normalised loss of eq. 3.22. ``"sigma2"``: λ = σ², as eqs. 3.23 and
      5.1–5.3 print it ([K + σ²I]⁻¹). The thesis writes both; with σ = 0.1 and N = 25 000
      reused samples they differ by a factor N (λ = 250 against 0.01), which is the
      difference between a fit shrunk to the prior and a near-interpolation
      (docs/results/chapter5.md, the reading study).
    execution: how the fit is computed (`kernel_exec.KernelExecution`: column blocks,
      sample chunks, successor rows, the Gram's update, capacity buckets); the same
      result up to float rounding, so checkpoints record it and do not compare it.
  """

  capacity: int = 1024
  ridge: Literal["feature", "sor"] = "feature"
  prior: Literal["zero", "mean", "min"] = "mean"
  regularizer: Literal["sigma2_n", "sigma2"] = "sigma2_n"
  execution: KernelExecution = KernelExecution()

  def __post_init__(self):
    check_positive_int("capacity", self.capacity)
    if self.ridge not in ("feature", "sor"):
      raise ValueError(f"ridge must be 'feature' or 'sor', got {self.ridge!r}")
    if self.prior not in ("zero", "mean", "min"):
      raise ValueError(f"prior must be 'zero', 'mean' or 'min', got {self.prior!r}")
    if self.regularizer not in ("sigma2_n", "sigma2"):
      raise ValueError(f"regularizer must be 'sigma2_n' or 'sigma2', got {self.regularizer!r}")
    if not isinstance(self.execution, KernelExecution):
      raise TypeError(f"execution must be a KernelExecution, got {type(self.execution).__name__}")


def make_config(config: KernelConfig | None, overrides: dict) -> KernelConfig:
  """`config` with keyword `overrides` applied (a new default config when None)."""
  moved = sorted(set(overrides) & ex.EXECUTION_FIELDS)
  if moved:
    raise TypeError(f"{', '.join(moved)}: an execution option of the kernel learners; pass "
                    f"execution=KernelExecution({moved[0]}=...)")
  if config is None:
    return KernelConfig(**overrides)
  return dataclasses.replace(config, **overrides) if overrides else config


class KernelState(NamedTuple):
  """Learner state of a kernel learner (KDPP, KLSPI, KLSPE).

  Attributes:
    dictionary: the kernel dictionary D (capacity C, input dim d_s + d_a).
    alpha: [C] weights α (0 on unused slots).
    offset: [] constant b added to Ψ or Q (the prior).
    action_weights: [C, A] α_c·k_a(a_c, a): cached so f(s, ·) = k_s(s, D_s) @ it + b.
    gram: [C, C] Σ_n φ_n φ_nᵀ over the buffer's samples (kept for the incremental Gram).
    feature_sum: [C] Σ_n φ_n over the buffer's samples (likewise).
  """

  dictionary: KernelDictionary
  alpha: jax.Array
  offset: jax.Array
  action_weights: jax.Array
  gram: jax.Array
  feature_sum: jax.Array


@dataclasses.dataclass(frozen=True)
class KernelSpec:
  """Everything static a kernel learner's functions need: the environment's sizes, its
  observation scale and action table, the configuration, the Table 5.1 cell and the
  resolved execution.

  Attributes:
    obs_size: d_s.
    action_dim: d_a, the width of an action's encoding.
    obs_scale: [d_s] tuple; the kernel sees s / obs_scale.
    action_table: [A][d_a] tuple of tuples, the encoding of every action.
    config: the `KernelConfig`.
    target: ``"dpp"`` or ``"greedy"``.
    update: ``"one_shot"`` or ``"iterative"``.
    plan: `config.execution` resolved for the default backend at this capacity.
  """

  obs_size: int
  action_dim: int
  obs_scale: tuple
  action_table: tuple
  config: KernelConfig
  target: Target
  update: Update
  plan: ex.Plan

  @property
  def capacity(self) -> int:
    return self.config.capacity

  @property
  def num_actions(self) -> int:
    return len(self.action_table)

  @property
  def lstd(self) -> bool:
    """KLSPI's cell: the fixed point of LSTD-Q instead of a regression."""
    return self.target == "greedy" and self.update == "one_shot"


def kernel_spec(spec: EnvSpec, config: KernelConfig, target: Target, update: Update) -> KernelSpec:
  """The `KernelSpec` of an environment spec, configuration and Table 5.1 cell."""
  if target not in TARGETS:
    raise ValueError(f"target must be 'dpp' or 'greedy', got {target!r}")
  if update not in UPDATES:
    raise ValueError(f"update must be 'one_shot' or 'iterative', got {update!r}")
  if not isinstance(config, KernelConfig):
    raise TypeError(f"config must be a KernelConfig, got {type(config).__name__}")
  table = np.asarray(spec.action_table, np.float64)
  return KernelSpec(obs_size=spec.obs_size, action_dim=spec.action_dim,
                    obs_scale=tuple(np.asarray(spec.obs_scale, np.float64).tolist()),
                    action_table=tuple(map(tuple, table.tolist())), config=config, target=target, update=update,
                    plan=ex.plan(config.execution, config.capacity))


_dtype = ex.float_dtype


# The representation: kernel rows and the factorised f (eqs. 5.3, 3.18) -----------------


def bandwidths(ks: KernelSpec, hp: HParams):
  """(ρ_s [d_s], ρ_a [d_a]) from the hyperparameters (scalars broadcast)."""
  rho_s = jnp.broadcast_to(jnp.asarray(hp.state_bandwidth, _dtype()), (ks.obs_size,))
  rho_a = jnp.broadcast_to(jnp.asarray(hp.action_bandwidth, _dtype()), (ks.action_dim,))
  return rho_s, rho_a


def action_table(ks: KernelSpec) -> jax.Array:
  """[A, d_a] the action encodings."""
  return jnp.asarray(np.asarray(ks.action_table), _dtype())


def scaled_states(ks: KernelSpec, obs):
  """[N, d_s] observations in kernel units, s / obs_scale."""
  return obs / jnp.asarray(np.asarray(ks.obs_scale), obs.dtype)[None, :]


def action_kernel(ks: KernelSpec, dictionary: KernelDictionary, rho_a):
  """[C, A] k_a(ã_c, a) for every dictionary entry and action (0 on unused slots)."""
  return kernels.action_kernel_table(dictionary.points[:, ks.obs_size:], action_table(ks), rho_a,
                                     mask=dictionary.mask)


def state_kernel(ks: KernelSpec, dictionary: KernelDictionary, obs, rho_s):
  """[N, C] k_s(s_n, s̃_c) for a batch of observations (0 on unused slots), centred on
  the dictionary's centroid (the float32 cancellation argument of `dpp_jax.kernels`)."""
  center = dictionary_center(dictionary)[: ks.obs_size]
  return kernels.state_kernel_rows(scaled_states(ks, obs), dictionary.points[:, : ks.obs_size], rho_s,
                                   mask=dictionary.mask, center=center)


def filled_state_kernel(ks: KernelSpec, dictionary: KernelDictionary, obs, rho_s):
  """[N, C] `state_kernel`, over the column blocks that hold entries only (the rest is 0,
  as the mask makes it; `kernel_exec.filled_columns`)."""
  center = dictionary_center(dictionary)[: ks.obs_size]
  x = scaled_states(ks, obs)

  def rows(points, mask):
    return kernels.state_kernel_rows(x, points[:, : ks.obs_size], rho_s, mask=mask, center=center)

  return ex.filled_columns(ks.plan, rows, dictionary.points, dictionary.mask, dictionary.size, obs.shape[0])


def all_values(state: KernelState, k_s):
  """[N, A] f(s_n, a) for every action from [N, C] k_s (one matmul with the cached α·k_a)."""
  return kernels.preferences_from_rows(k_s, state.action_weights, state.offset)


def filled_values(ks: KernelSpec, state: KernelState, k_s):
  """[N, A] `all_values` from [N, C] k_s, over the filled column blocks only."""
  return ex.filled_product(ks.plan, k_s, state.action_weights, state.dictionary.size) + state.offset


def rows_and_values(ks: KernelSpec, state: KernelState, rho_s, obs):
  """([N, C] k_s(s_n, D_s), [N, A] f(s_n, ·)) at a batch of observations."""
  k_s = filled_state_kernel(ks, state.dictionary, obs, rho_s)
  return k_s, filled_values(ks, state, k_s)


def features(ks: KernelSpec, dictionary: KernelDictionary, k_a, obs, action, rho_s):
  """[N, C] φ(s_n, a_n) = k_s(s_n, D_s)·k_a(a_n, D_a) (0 on unused slots)."""
  return filled_state_kernel(ks, dictionary, obs, rho_s) * k_a[:, action].T


def all_preferences(ks: KernelSpec, state: KernelState, obs, rho_s):
  """[N, A] Ψ(s_n, a) ("dpp") or Q(s_n, a) ("greedy") for every action."""
  return all_values(state, state_kernel(ks, state.dictionary, obs, rho_s))


def value(ks: KernelSpec, f_all, eta):
  """[N] V(s_n): L_ηΨ (eq. 3.11) for "dpp", max_a Q for "greedy" (eq. 5.10)."""
  if ks.target == "dpp":
    return jax.vmap(operators.scaled_log_sum_exp, in_axes=(0, None))(f_all, eta)
  return jnp.max(f_all, axis=1)


def init(ks: KernelSpec, key, hparams: HParams) -> KernelState:
  """An empty dictionary and α = 0 (Alg. 6 line 1)."""
  del key, hparams
  c = ks.capacity
  return KernelState(
    dictionary=dictionary_init(c, ks.obs_size + ks.action_dim, _dtype()),
    alpha=jnp.zeros((c,), _dtype()),
    offset=jnp.zeros((), _dtype()),
    action_weights=jnp.zeros((c, ks.num_actions), _dtype()),
    gram=jnp.zeros((c, c), _dtype()),
    feature_sum=jnp.zeros((c,), _dtype()),
  )


def preferences(ks: KernelSpec, state: KernelState, hparams: HParams, obs):
  """[A] Ψ(s, ·) or Q(s, ·) of one observation."""
  rho_s, _ = bandwidths(ks, hparams)
  return all_preferences(ks, state, obs[None], rho_s)[0]


def policy_part(state: KernelState) -> KernelState:
  """The part of a kernel learner's state that `preferences` reads: the dictionary's points
  and mask, the cached α·k_a and the prior; the [C, C] Gram and factor become [1, 1]."""
  one = jnp.zeros((1, 1), state.gram.dtype)
  return state._replace(dictionary=state.dictionary._replace(chol=one), gram=one,
                        feature_sum=jnp.zeros((1,), state.gram.dtype))


# Step 1: the dictionary -------------------------------------------------------------------


def grow(ks: KernelSpec, state: KernelState, batch: Transitions, hp: HParams, valid=None):
  """Step 1: the dictionary grown by ALD (§5.1.3, eq. 5.8) from the new samples
  x* = [s*/obs_scale, enc(a*)]. New entries start with α = 0 (§5.1.4), so f_k is unchanged.
  Only the rows where `valid` [B] is True are candidates (default: all): a quarantined
  sample (`dpp_jax.buffer`) never enters the dictionary.

  Returns:
    (the state on the grown dictionary, k_a [C, A] on it, the number of entries added).
  """
  rho_s, rho_a = bandwidths(ks, hp)
  candidates = jnp.concatenate([scaled_states(ks, batch.obs), action_table(ks)[batch.action]], axis=1)
  valid = jnp.ones(batch.action.shape, bool) if valid is None else valid
  dictionary, num_added = dictionary_insert(state.dictionary, candidates, valid, hp.tol,
                                            jnp.concatenate([rho_s, rho_a]))
  k_a = action_kernel(ks, dictionary, rho_a)
  grown = state._replace(dictionary=dictionary, action_weights=state.alpha[:, None] * k_a)
  return grown, k_a, num_added


# Step 2: the targets, and the sums over the reused samples that step 3 needs ------------


def one_step_targets(ks: KernelSpec, f_tm1, action, reward, f_t, hp: HParams):
  """[B] y_n: OΨ_k(s_n, a_n) (eq. 3.17, Alg. 4 line 12) or r_n + γ max_a Q_k(s'_n, a)."""
  if ks.target == "dpp":
    return jax.vmap(operators.dpp_target, in_axes=(0, 0, 0, None, 0, None))(f_tm1, action, reward, hp.gamma, f_t,
                                                                            hp.eta)
  return reward + hp.gamma * jnp.max(f_t, axis=1)


class Sums(NamedTuple):
  """Sums over the reused samples, accumulated chunk by chunk (placeholders [1] or [1, 1]
  where the Table 5.1 cell does not need a term); the Gram's are `kernel_exec.GramSums`."""

  cross: jax.Array  # [C, C] Σ φ φ'_πᵀ (LSTD-Q)
  phi_y: jax.Array  # [C] Σ φ y (regression)
  phi_r: jax.Array  # [C] Σ φ r (LSTD-Q)
  y_sum: jax.Array  # [] Σ y
  y_sq: jax.Array  # [] Σ y²
  y_min: jax.Array  # [] min y
  y_max: jax.Array  # [] max y
  count: jax.Array  # [] N (valid rows)
  filled: jax.Array  # [] filled rows, quarantined ones included (`buffer.valid_mean`)


def empty_sums(ks: KernelSpec) -> Sums:
  def zeros(shape, needed):
    return jnp.zeros(shape if needed else (1,) * len(shape), _dtype())

  c, scalar = ks.capacity, jnp.zeros((), _dtype())
  return Sums(cross=zeros((c, c), ks.lstd), phi_y=zeros((c,), not ks.lstd), phi_r=zeros((c,), ks.lstd),
              y_sum=scalar, y_sq=scalar, y_min=jnp.full((), jnp.inf, _dtype()), y_max=jnp.full((), -jnp.inf, _dtype()),
              count=scalar, filled=scalar)


def chunk_sums(ks: KernelSpec, grown: KernelState, k_a, rho_s, hp: HParams, rows: Transitions, valid, filled,
               sums: Sums):
  """The sums of steps 2–3 over one chunk of reused samples (`valid` [B] 0/1 weights,
  `filled` [B] those of the filled rows, quarantined ones included): the targets y of the
  previous iterate, Φᵀy (regression) or Φᵀr and ΦᵀΦ'_π (LSTD-Q), and the statistics of y.

  Returns:
    (the sums, the chunk's features φ [B, C] for the Gram's terms).
  """
  size = grown.dictionary.size
  ks_tm1 = filled_state_kernel(ks, grown.dictionary, rows.obs, rho_s)
  f_tm1 = filled_values(ks, grown, ks_tm1)  # [B, A]
  ks_t, f_t = ex.next_state_rows(ks.plan, functools.partial(rows_and_values, ks), (grown, rho_s), rows, ks_tm1, f_tm1)
  y = one_step_targets(ks, f_tm1, rows.action, rows.reward, f_t, hp)
  phi = ks_tm1 * k_a[:, rows.action].T  # [B, C] φ(x_n) = k_s(s_n, D_s)·k_a(a_n, D_a)
  # Sums over samples of a vector times φ are written vᵀΦ: XLA's CPU backend compiles Φᵀv of
  # a [B, C] Φ to a naive loop over the transpose instead of a matrix kernel.
  if ks.lstd:
    greedy = jnp.argmax(f_t, axis=1)  # π_k(s'_n), ties to the lowest index
    phi_next = ks_t * k_a[:, greedy].T
    sums = sums._replace(cross=sums.cross + ex.filled_gram(ks.plan, phi * valid[:, None], phi_next, size),
                         phi_r=sums.phi_r + jnp.matmul(rows.reward * valid, phi, precision=HIGHEST))
  else:
    sums = sums._replace(phi_y=sums.phi_y + jnp.matmul(y * valid, phi, precision=HIGHEST))
  y_valid = jnp.where(valid > 0, y, 0.0)  # statistics over valid targets only
  sums = sums._replace(y_sum=sums.y_sum + jnp.sum(y_valid), y_sq=sums.y_sq + jnp.sum(y_valid**2),
                       y_min=jnp.minimum(sums.y_min, jnp.min(jnp.where(valid > 0, y, jnp.inf))),
                       y_max=jnp.maximum(sums.y_max, jnp.max(jnp.where(valid > 0, y, -jnp.inf))),
                       count=sums.count + jnp.sum(valid), filled=sums.filled + jnp.sum(filled))
  return sums, phi


def accumulate(ks: KernelSpec, grown: KernelState, k_a, buffer: Buffer, batch: int, hp: HParams, old_size=None):
  """Steps 2–3's sums (`chunk_sums`) over all reused samples, with the Gram's
  (`kernel_exec.accumulate`: chunks of whole batches of `batch` rows; `old_size`, the
  dictionary's size before `grow`, also sums the incremental Gram's first window of new
  columns).

  Returns:
    (`Sums`, `kernel_exec.GramSums`).
  """
  rho_s, _ = bandwidths(ks, hp)
  terms = functools.partial(chunk_sums, ks, grown, k_a, rho_s, hp)
  return ex.accumulate(ks.plan, terms, empty_sums(ks), buffer, batch, grown.dictionary.size, old_size=old_size)


def gram(ks: KernelSpec, state: KernelState, grown: KernelState, k_a, buffer: Buffer, batch: Transitions,
         hp: HParams, valid=None, gram_sums: ex.GramSums | None = None):
  """(ΦᵀΦ [C, C], Φᵀ1 [C]) over all reused samples on the grown dictionary
  (`kernel_exec.gram_and_sum`: updated from the previous iteration's, or recomputed;
  `gram_sums`, `accumulate`'s, is needed for the latter)."""
  rho_s, _ = bandwidths(ks, hp)

  def phi(obs, action):
    return features(ks, grown.dictionary, k_a, obs, action, rho_s)

  return ex.gram_and_sum(ks.plan, phi, state.gram, state.feature_sum, state.dictionary.size, grown.dictionary.size,
                         buffer, batch, valid, gram_sums)


# Step 3: the least-squares solution --------------------------------------------------------


def prior(ks: KernelSpec, sums: Sums):
  """The offset b: a statistic of the one-step targets (`KernelConfig.prior`)."""
  if ks.config.prior == "zero":
    return jnp.zeros((), _dtype())
  if ks.config.prior == "mean":
    return valid_mean(sums.y_sum, sums.count, sums.filled)
  return sums.y_min


def regularizer(ks: KernelSpec, sums: Sums, hp: HParams):
  """λ: σ²·N (Alg. 4 line 13) or σ² (eqs. 5.1–5.3), `KernelConfig.regularizer`."""
  return hp.sigma**2 * (sums.count if ks.config.regularizer == "sigma2_n" else 1.0)


def solve(ks: KernelSpec, gram, phi_sum, sums: Sums, offset, dictionary: KernelDictionary, hp: HParams) -> Solution:
  """Step 3: α* of the regression or of LSTD-Q (module docstring), one masked solve with
  P = I or K_DD (`KernelConfig.ridge`) on the dictionary's used slots."""
  reg = regularizer(ks, sums, hp)
  penalty = None
  if ks.config.ridge == "sor":
    penalty = jnp.matmul(dictionary.chol, dictionary.chol.T, precision=HIGHEST)
  if ks.lstd:
    rhs = sums.phi_r - (1 - hp.gamma) * offset * phi_sum
  else:
    rhs = sums.phi_y - offset * phi_sum  # Φᵀ(y − b) = Φᵀy − b·Φᵀ1
  matrix = gram - hp.gamma * sums.cross if ks.lstd else gram
  return ex.prefix_solve(ks.plan, matrix, rhs, dictionary.size, reg, penalty=penalty, symmetric=not ks.lstd)


# Step 4: the update ---------------------------------------------------------------------


def update(ks: KernelSpec, state: KernelState, alpha, offset, hp: HParams):
  """Step 4: one-shot (α_{k+1} = α*) or iterative (α_k + β(α* − α_k), b likewise);
  `fit` applies the NaN guard to the result.

  Returns:
    (α_{k+1}, b_{k+1}).
  """
  if ks.update == "iterative":
    alpha = state.alpha + hp.beta * (alpha - state.alpha)
    offset = state.offset + hp.beta * (offset - state.offset)
  return alpha, offset


def bellman_error(ks: KernelSpec, new_state: KernelState, grown: KernelState, batch: Transitions, hp: HParams,
                  valid=None):
  """Eq. 5.10 over the iteration's new samples: mean |V_{k+1}(s) − (r + γV_k(s'))|, over
  the rows where `valid` [B] is True (default: all; NaN if none is)."""
  rho_s, _ = bandwidths(ks, hp)
  v_new = value(ks, all_preferences(ks, new_state, batch.obs, rho_s), hp.eta)
  v_old_next = value(ks, all_preferences(ks, grown, batch.next_obs, rho_s), hp.eta)
  errors = jax.vmap(operators.bellman_error, in_axes=(0, 0, None, 0))(v_new, batch.reward, hp.gamma, v_old_next)
  return jnp.mean(errors) if valid is None else masked_mean(errors, valid)


def fit(ks: KernelSpec, state: KernelState, buffer: Buffer, batch: Transitions, hparams: HParams):
  """One iteration k of the module docstring: grow, targets and sums, solve, update, metrics.

  The new batch is read as the buffer holds it (`buffer.newest_rows`). Quarantined
  samples (`dpp_jax.buffer`) are skipped everywhere: the buffer's rows weigh 0
  (`buffer_valid_mask`), and the batch's are never a dictionary candidate, add no row to
  the incremental Gram and are left out of the Bellman error."""
  batch, valid = newest_rows(buffer, batch.action.shape[0])
  grown, k_a, num_added = grow(ks, state, batch, hparams, valid)
  dictionary = grown.dictionary
  sums, gram_sums = accumulate(ks, grown, k_a, buffer, batch.action.shape[0], hparams, old_size=state.dictionary.size)
  gram_matrix, phi_sum = gram(ks, state, grown, k_a, buffer, batch, hparams, valid, gram_sums)
  offset = prior(ks, sums)
  solution = solve(ks, gram_matrix, phi_sum, sums, offset, dictionary, hparams)
  alpha, offset = update(ks, state, solution.x, offset, hparams)
  # NaN/overflow guard: keep the previous (finite) weights and raise the flag.
  finite = jnp.all(jnp.isfinite(alpha)) & jnp.isfinite(offset) & jnp.all(jnp.isfinite(gram_matrix))
  alpha = jnp.where(finite, alpha, state.alpha)
  offset = jnp.where(finite, offset, state.offset)
  new_state = KernelState(dictionary, alpha, offset, alpha[:, None] * k_a, gram_matrix, phi_sum)
  y_mean = valid_mean(sums.y_sum, sums.count, sums.filled)
  metrics = {
    "dictionary_size": dictionary.size,
    "dictionary_full": dictionary.full,
    "dictionary_added": num_added,
    "bellman_error": bellman_error(ks, new_state, grown, batch, hparams, valid),
    "target_std": jnp.sqrt(jnp.maximum(valid_mean(sums.y_sq, sums.count, sums.filled) - y_mean**2, 0.0)),
    "target_min": sums.y_min,
    "target_max": sums.y_max,
    "solve_jitter": solution.jitter,
    "nan": ~finite,
  }
  return new_state, metrics


def kernel_learner(spec: EnvSpec, config: KernelConfig, *, target: Target, update: Update, name: str) -> Learner:
  """Binds the functions above to one cell of the Table 5.1 2×2 (module docstring).

  Args:
    spec: the environment's static spec (action table, observation scale).
    config: static configuration.
    target: ``"dpp"`` (KL term: OΨ with M_η, eq. 3.17) or ``"greedy"`` (no KL term: the
      Bellman optimality target with max_a, LSTD-Q for the one-shot update).
    update: ``"one_shot"`` (θ = A⁻¹B) or ``"iterative"`` (θ ← θ + β·A⁻¹B, β = `hparams.beta`).
    name: the learner's name (``"kdpp"``, ``"klspi"``, ``"klspe"``).

  Returns:
    A `Learner` whose state is a `KernelState`; with capacity buckets
    (`KernelExecution.buckets`), its `CapacityPlan`.
  """
  ks = kernel_spec(spec, config, target, update)
  fields = ("gamma", "sigma", "tol", "state_bandwidth", "action_bandwidth")
  fields += ("eta",) if target == "dpp" else ()
  fields += ("beta",) if update == "iterative" else ()
  ladder = ex.capacity_ladder(config.capacity, config.execution.buckets)
  plan = None
  if len(ladder) > 1:
    unbucketed = functools.partial(kernel_learner, spec, target=target, update=update, name=name)
    execution = dataclasses.replace(config.execution, buckets=0)
    plan = CapacityPlan(ladder=ladder, resize=ex.resize_state, embed=ex.embed_state, size=ex.slots_used,
                        overflowed=ex.overflowed,
                        at_capacity=lambda c: unbucketed(dataclasses.replace(config, capacity=c, execution=execution)))
  return Learner(name=name, init=functools.partial(init, ks), preferences=functools.partial(preferences, ks),
                 fit=functools.partial(fit, ks), config=config, snapshot=policy_part, hparam_fields=fields,
                 capacity=plan, target_range=target_range_for(target, spec.num_actions))
