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
       OΨ_k depends on the previous iterate only, so its projected equation is the regression.
       With ``ridge_centre="previous"`` the ridge term is λ(α − α_k)ᵀP(α − α_k): λPα_k is
       added to either right-hand side;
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
  - Choices the thesis leaves open for KDPP (ridge form, prior, Gram update, bandwidths)
    are options here and are discussed in docs/reference/algorithms.md.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dpp_jax import kernels, operators
from dpp_jax.batching import uniform_cond
from dpp_jax.buffer import Buffer, Transitions, buffer_valid_mask, masked_mean, newest_rows, valid_mean
from dpp_jax.dictionary import KernelDictionary, dictionary_center, dictionary_init, dictionary_insert
from dpp_jax.env import EnvSpec
from dpp_jax.hparams import HParams, check_positive_int
from dpp_jax.learners.base import CapacityPlan, Learner, target_range_for
from dpp_jax.solvers import HIGHEST, Solution, prefix_masked_solve

Target = Literal["dpp", "greedy"]
Update = Literal["one_shot", "iterative"]
TARGETS = ("dpp", "greedy")
CPU_COLUMN_BLOCK = 128  # KernelConfig.column_block=None on the CPU backend (docs/reference/performance.md)
CPU_CHUNK_BATCHES = 2  # KernelConfig.chunk_batches=None on the CPU backend (docs/reference/performance.md)
SUCCESSOR_GATHER = 8  # successor_rows: at most 1/8 of a chunk's next states are computed by a gather
CROSS_PRECISIONS = {"highest": jax.lax.Precision.HIGHEST, "high": jax.lax.Precision.HIGH,
                    "default": jax.lax.Precision.DEFAULT}  # KernelConfig.cross_precision
BUCKET_GROWTH = 4  # capacity buckets b, 4b, 16b, …: each is one more copy of the iteration to compile
UPDATES = ("one_shot", "iterative")


@dataclasses.dataclass(frozen=True)
class KernelConfig:
  """Static configuration of a kernel learner (anything that changes shapes or the program).

  Attributes:
    capacity: dictionary capacity C (static; the mask holds the actual size).
    ridge: the regulariser's matrix P in A + σ²N·P. ``"feature"``: P = I, the thesis's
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
    gram: how ΦᵀΦ over all reused samples is formed. ``"full"``: recomputed every
      iteration, O(N·C²). ``"incremental"``: kept in the state and updated, exactly: a
      kernel value between two fixed points never changes, so only the new samples (all
      columns) and the new dictionary entries (all old samples) add terms, O(B·C² +
      N·C·n_new). Assumes the bandwidths stay fixed during a run (they are a run's
      hyperparameters); `tests/test_kdpp.py` checks the two agree. LSTD-Q's cross term
      ΦᵀΦ'_π depends on the greedy policy at s', which changes every iteration, so it is
      recomputed every iteration (O(N·C²)) whatever `gram` says.
    gram_window: new dictionary columns are gathered in windows of this static width; the
      first window is summed inside `accumulate` at no extra read of the samples, the rest
      with one more pass over them per window. 32 (64 before session 16): late in a run
      an iteration adds a few entries and the window's width is its cost (fit 237 → 201
      ms at 5 DOF, iteration 50), early at 40 DOF it adds hundreds and each window is a
      pass (±7 % against 64 there; 16 was 11 % slower); docs/reference/performance.md.
    column_block: the kernel rows and the sample sums over them (Ψ at the reused
      samples, the Gram's new rows and columns, LSTD-Q's cross term) are computed in
      blocks of this many dictionary slots, and only over the blocks that hold entries
      (a dynamic trip count; under `jax.vmap`, the batch's largest), so their cost
      follows the dictionary's size in steps of a block rather than its capacity — the
      in-program half of what `buckets` does across programs, at no compile cost. The
      width used is the largest divisor of C not above it (`column_block`); 0, or a C
      without a divisor of at least a quarter of it, computes all C slots at once (the
      unused ones are zero either way). None (default): 128 on the CPU, 0 on a GPU or
      TPU, as measured (docs/reference/performance.md: a fit at n = 5 2.3× faster on this project's
      CPU; 100 runs on one H100 1.2× slower at n = 5 and 1.9× at n = 40 with the blocks,
      where one wide product beats a loop of narrow ones). Not in the thesis: a cost
      choice, exact up to float rounding (tests/test_kdpp.py).
    chunk_batches: the sums over the reused samples (`accumulate`, and the Gram's new
      columns) run in chunks of this many iterations' batches (`sample_chunk`; 0 or 1:
      one batch per chunk), the buffer padded with zero-weight rows to a multiple.
      Fewer, larger chunks give XLA larger products and fewer loop steps; each chunk's
      [rows, C] features are temporaries, which under `vmap` on a GPU multiply by the
      batch of runs, and a chunk past the filled rows computes on padding. None
      (default): 2 on the CPU (chunks of 1000 rows at 5 and 10 DOF: fits 10–20 % faster
      than one batch and than 2000 rows, whose [rows, C] chunk no longer stays in cache;
      docs/reference/performance.md), 1 on a GPU or TPU. Exact up to float rounding (the order of
      the sums).
    successor_rows: a rollout's steps are stored in order, so the next state s'_n of a
      sample is the state s_{n+1} of the next row for all but a rollout's last step.
      True: the kernel rows and preferences at s'_n are those of the next row where its
      state equals s'_n bit for bit (`next_state_rows`), and only the others are computed,
      gathered (at most 1/`SUCCESSOR_GATHER` of a chunk's rows; all of them otherwise,
      for the whole batch under `vmap`, `batching.uniform_cond`); samples in any other
      order are computed as they are. Nearly halves the sums' kernel evaluations (the
      5-DOF fit at iteration 50: 123 → 90 ms on this project's CPU; 100 runs at 10 DOF on
      one H100: 0.55 → 0.41 s for 10 iterations; docs/reference/performance.md). True by default;
      False computes every next state's row. Exact up to float rounding (a row of a
      product may round differently from the same row in another).
    cross_precision: the precision of LSTD-Q's cross term ΦᵀΦ'_π (KLSPI), the one
      O(N·C²) product recomputed every iteration: ``"highest"`` (default; float32, or
      float64 under x64), ``"high"`` (on a GPU three bf16 passes, bf16×3) or
      ``"default"`` (one TF32 pass on a GPU). On the CPU all three are float32. The other
      products stay at the highest precision: the Gram enters every solve, whose systems
      are nearly singular (docs/results/chapter5.md: float32 rounding alone made KDPP diverge on
      the GPU). Measured on one H100 at n = 40, C = 4096 (docs/reference/performance.md): "high" and
      "default" make the product 2.5× faster, and its error of 4e-5 moves the LSTD-Q
      solution's Q by 94 % of its range, so "highest" stays the default.
    regularizer: the scale λ of the ridge term. ``"sigma2_n"``: λ = σ²·N, Alg. 4 line 13
      and the 1/N-normalised loss of eq. 3.22. ``"sigma2"``: λ = σ², as eqs. 3.23 and
      5.1–5.3 print it ([K + σ²I]⁻¹). The thesis writes both; with σ = 0.1 and N = 25 000
      reused samples they differ by a factor N (λ = 250 against 0.01), which is the
      difference between a fit shrunk to the prior and a near-interpolation
      (docs/results/chapter5.md, the reading study).
    ridge_centre: what the ridge term pulls α towards. ``"zero"``: λ·αᵀPα, as eqs.
      3.23 and 5.1–5.3 print it: every refit shrinks the whole accumulated Ψ_k (whose
      action gaps grow ~k-fold) towards the prior where the samples do not pin it down.
      ``"previous"``: λ·(α − α_k)ᵀP(α − α_k), a proximal ridge: the solve becomes
      (A + λP)α = B + λPα_k, and for "dpp" it is the ridge fit of the increment
      OΨ_k − Ψ_k added to Ψ_k, so each iteration's fit error is an error of that
      iteration's increment — the ε_k of approximate DPP's error propagation (§3.2),
      which DPP averages — rather than of the whole Ψ_{k+1}. Not in the thesis (a
      library option; docs/results/chapter5.md measures it).
    buckets: the smallest capacity bucket (0: none). The training loop (`train.loop_run`)
      runs the iterations at capacity c = buckets·4^k (`capacity_ladder`) while every
      run's dictionary fits in c (under `jax.vmap`, the batch's largest); an iteration
      that would add an entry beyond c is repeated at the next bucket (the same key, so
      the same samples), so an iteration costs what the dictionary's size needs — kernel
      rows, Gram, factor and solve on c slots, the rollouts' Ψ too — not what its
      capacity would. The state goes in and comes out at [C, …] shapes and a sweep stays
      one program. Exact up to float rounding: the unused slots are exactly zero (the
      identity in the factor), so the iteration at c is the one at C on the used block
      (`resize_state`). Each bucket is one more copy of the iteration in the compiled
      program, so the default (1024) buckets only the n ≥ 20 presets' C = 4096 (ladder
      1024, 4096): at C = 1024 a 256 bucket saves ~0.08 s per iteration and run at 2 DOF
      (docs/reference/performance.md) and costs a second copy to compile (33 → 147 s for the README's
      main job), which pays only for long or wide sweeps (``buckets=256``). `fit` itself
      always works at the capacity it was built for.
    min_pivot_ratio: the solve's acceptance test beyond finiteness
      (`solvers.masked_solve`): a factorisation whose smallest / largest pivot is below
      it is retried at the next jitter level. 0 (default) accepts any finite solve. On
      the GPU a float32 Cholesky of the 4096-slot KDPP system gets through at jitter 0
      where the CPU's fails and moves to 1e-5–1e-4; the runs whose targets then diverged
      took jitter 0 far more often. Measured as an intervention (C = 2048, 25 runs): a floor
      of 1e-6 leaves 24 of 25 runs diverging and 1e-5 leaves 8, where float64 leaves none
      (docs/results/chapter5.md, "What makes the full dictionaries diverge"). A library option, not
      in the thesis.
  """

  capacity: int = 1024
  ridge: Literal["feature", "sor"] = "feature"
  gram: Literal["incremental", "full"] = "incremental"
  gram_window: int = 32
  column_block: int | None = None
  chunk_batches: int | None = None
  successor_rows: bool = True
  cross_precision: Literal["highest", "high", "default"] = "highest"
  prior: Literal["zero", "mean", "min"] = "mean"
  regularizer: Literal["sigma2_n", "sigma2"] = "sigma2_n"
  ridge_centre: Literal["zero", "previous"] = "zero"
  buckets: int = 1024
  min_pivot_ratio: float = 0.0

  def __post_init__(self):
    check_positive_int("capacity", self.capacity)
    if isinstance(self.min_pivot_ratio, bool) or not isinstance(self.min_pivot_ratio, (int, float)) or not (
        0.0 <= self.min_pivot_ratio < 1.0):
      raise ValueError(f"min_pivot_ratio must be a number in [0, 1) (0: finiteness alone accepts a solve), "
                       f"got {self.min_pivot_ratio!r}")
    if isinstance(self.buckets, bool) or not isinstance(self.buckets, (int, np.integer)) or self.buckets < 0:
      raise ValueError(f"buckets must be an integer >= 0 (0: no capacity buckets), got {self.buckets!r}")
    if self.prior not in ("zero", "mean", "min"):
      raise ValueError(f"prior must be 'zero', 'mean' or 'min', got {self.prior!r}")
    if self.gram not in ("incremental", "full"):
      raise ValueError(f"gram must be 'incremental' or 'full', got {self.gram!r}")
    check_positive_int("gram_window", self.gram_window)
    if self.column_block is not None:
      check_positive_int("column_block", self.column_block, minimum=0)
    if self.chunk_batches is not None:
      check_positive_int("chunk_batches", self.chunk_batches, minimum=0)
    if not isinstance(self.successor_rows, bool):
      raise ValueError(f"successor_rows must be True or False, got {self.successor_rows!r}")
    if self.cross_precision not in CROSS_PRECISIONS:
      raise ValueError(f"cross_precision must be 'highest', 'high' or 'default', got {self.cross_precision!r}")
    if self.ridge not in ("feature", "sor"):
      raise ValueError(f"ridge must be 'feature' or 'sor', got {self.ridge!r}")
    if self.regularizer not in ("sigma2_n", "sigma2"):
      raise ValueError(f"regularizer must be 'sigma2_n' or 'sigma2', got {self.regularizer!r}")
    if self.ridge_centre not in ("zero", "previous"):
      raise ValueError(f"ridge_centre must be 'zero' or 'previous', got {self.ridge_centre!r}")


class KernelState(NamedTuple):
  """Learner state of a kernel learner (KDPP, KLSPI, KLSPE).

  Attributes:
    dictionary: the kernel dictionary D (capacity C, input dim d_s + d_a).
    alpha: [C] weights α (0 on unused slots).
    offset: [] constant b added to Ψ or Q (the prior).
    action_weights: [C, A] α_c·k_a(a_c, a): cached so f(s, ·) = k_s(s, D_s) @ it + b.
    gram: [C, C] Σ_n φ_n φ_nᵀ over the buffer's samples (used with ``gram="incremental"``).
    feature_sum: [C] Σ_n φ_n over the buffer's samples (likewise).
  """

  dictionary: KernelDictionary
  alpha: jax.Array
  offset: jax.Array
  action_weights: jax.Array
  gram: jax.Array
  feature_sum: jax.Array


class _Sums(NamedTuple):
  """Sums over the reused samples, accumulated chunk by chunk (placeholders [1] or [1, 1]
  where the configuration does not need a term)."""

  gram: jax.Array  # [C, C] Σ φ φᵀ (gram="full")
  cross: jax.Array  # [C, C] Σ φ φ'_πᵀ (LSTD-Q)
  phi_y: jax.Array  # [C] Σ φ y (regression)
  phi_r: jax.Array  # [C] Σ φ r (LSTD-Q)
  phi_sum: jax.Array  # [C] Σ φ (gram="full")
  y_sum: jax.Array  # [] Σ y
  y_sq: jax.Array  # [] Σ y²
  y_min: jax.Array  # [] min y
  y_max: jax.Array  # [] max y
  count: jax.Array  # [] N (valid rows)
  filled: jax.Array  # [] filled rows, quarantined ones included (`buffer.valid_mean`)
  new_cols: jax.Array  # [W, C] Σ_old φ[new] φᵀ: the Gram's first window of new columns (gram="incremental")
  new_col_sum: jax.Array  # [W] Σ_old φ[new]


def make_config(config: KernelConfig | None, overrides: dict) -> KernelConfig:
  """`config` with keyword `overrides` applied (a new default config when None)."""
  if config is None:
    return KernelConfig(**overrides)
  return dataclasses.replace(config, **overrides) if overrides else config


@dataclasses.dataclass(frozen=True)
class KernelSpec:
  """Everything static a kernel learner's functions need: the environment's sizes, its
  observation scale and action table, the configuration and the Table 5.1 cell.

  Attributes:
    obs_size: d_s.
    action_dim: d_a, the width of an action's encoding.
    obs_scale: [d_s] tuple; the kernel sees s / obs_scale.
    action_table: [A][d_a] tuple of tuples, the encoding of every action.
    config: the `KernelConfig`.
    target: ``"dpp"`` or ``"greedy"``.
    update: ``"one_shot"`` or ``"iterative"``.
  """

  obs_size: int
  action_dim: int
  obs_scale: tuple
  action_table: tuple
  config: KernelConfig
  target: Target
  update: Update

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

  @property
  def incremental(self) -> bool:
    return self.config.gram == "incremental"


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
                    action_table=tuple(map(tuple, table.tolist())), config=config, target=target, update=update)


def _dtype():
  return jnp.result_type(float)


# Kernel rows and the factorised Ψ (eqs. 5.3, 3.18) ------------------------------------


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


def all_values(state: KernelState, k_s):
  """[N, A] f(s_n, a) for every action from [N, C] k_s (one matmul with the cached α·k_a)."""
  return kernels.preferences_from_rows(k_s, state.action_weights, state.offset)


def column_block(ks: KernelSpec) -> int:
  """The static width of a block of dictionary slots (`KernelConfig.column_block`; None:
  `CPU_COLUMN_BLOCK` on the CPU backend, one block elsewhere): the largest divisor of C not
  above it, or C (one block) if that divisor is under a quarter of the setting or the
  setting is 0."""
  c, width = ks.capacity, ks.config.column_block
  if width is None:
    width = CPU_COLUMN_BLOCK if jax.default_backend() == "cpu" else 0
  if width == 0 or width >= c:
    return c
  divisor = max(d for d in range(1, width + 1) if c % d == 0)
  return divisor if 4 * divisor >= width else c


def sample_chunk(ks: KernelSpec, batch: int) -> int:
  """The static rows per step of the sums over the reused samples: g·batch for
  g = `KernelConfig.chunk_batches` (None: `CPU_CHUNK_BATCHES` on the CPU backend, 1
  elsewhere; 0 counts as 1). It depends on the batch alone, not on the buffer's length
  (the run's T), so a run continued to more iterations sums its samples in the same
  chunks as one run of that length."""
  setting = ks.config.chunk_batches
  if setting is None:
    setting = CPU_CHUNK_BATCHES if jax.default_backend() == "cpu" else 1
  return max(1, setting) * batch


def chunked_rows(buffer: Buffer, mask, chunk: int):
  """(the buffer's samples, `mask`) padded with zero rows of weight 0 to a multiple of
  `chunk` (a copy only when the buffer is not one already): `dynamic_slice` would clamp
  a last chunk that runs past the end and count its rows twice."""
  pad = -mask.shape[0] % chunk
  if not pad:
    return buffer.data, mask
  grow = lambda x: jnp.pad(x, [(0, pad)] + [(0, 0)] * (x.ndim - 1))  # noqa: E731
  return jax.tree.map(grow, buffer.data), grow(mask)


def filled_blocks(ks: KernelSpec, size):
  """The number of column blocks that hold the first `size` slots (a dynamic trip count)."""
  width = column_block(ks)
  return (size + width - 1) // width


def filled_state_kernel(ks: KernelSpec, dictionary: KernelDictionary, obs, rho_s):
  """[N, C] `state_kernel`, computed block by block over the filled slots only (the rest
  is 0, as the mask makes it)."""
  width = column_block(ks)
  if width == ks.capacity:
    return state_kernel(ks, dictionary, obs, rho_s)
  center = dictionary_center(dictionary)[: ks.obs_size]
  x = scaled_states(ks, obs)

  def block(j, rows):
    start = j * width
    points = jax.lax.dynamic_slice_in_dim(dictionary.points, start, width, 0)[:, : ks.obs_size]
    mask = jax.lax.dynamic_slice_in_dim(dictionary.mask, start, width, 0)
    k = kernels.state_kernel_rows(x, points, rho_s, mask=mask, center=center)
    return jax.lax.dynamic_update_slice_in_dim(rows, k, start, 1)

  zero = jnp.zeros((obs.shape[0], ks.capacity), _dtype())
  return jax.lax.fori_loop(0, filled_blocks(ks, dictionary.size), block, zero)


def filled_values(ks: KernelSpec, state: KernelState, k_s):
  """[N, A] `all_values` from [N, C] k_s, summing over the filled column blocks only."""
  width = column_block(ks)
  if width == ks.capacity:
    return all_values(state, k_s)

  def block(j, f):
    rows = jax.lax.dynamic_slice_in_dim(k_s, j * width, width, 1)
    weights = jax.lax.dynamic_slice_in_dim(state.action_weights, j * width, width, 0)
    return f + jnp.matmul(rows, weights, precision=HIGHEST)

  zero = jnp.zeros((k_s.shape[0], ks.num_actions), _dtype())
  return jax.lax.fori_loop(0, filled_blocks(ks, state.dictionary.size), block, zero) + state.offset


def filled_left_product(ks: KernelSpec, lhs, phi, size):
  """[M, C] lhs [M, N] @ phi [N, C] over the column blocks holding the first `size` slots
  (phi is 0 beyond them, and so is the product). A window of new Gram columns is written
  subᵀΦ this way, not Φᵀsub: the transposed-operand product is 2–3× slower on XLA's CPU
  backend (docs/reference/performance.md)."""
  width = column_block(ks)
  if width == ks.capacity:
    return jnp.matmul(lhs, phi, precision=HIGHEST)

  def block(j, out):
    cols = jax.lax.dynamic_slice_in_dim(phi, j * width, width, 1)
    return jax.lax.dynamic_update_slice_in_dim(out, jnp.matmul(lhs, cols, precision=HIGHEST), j * width, 1)

  return jax.lax.fori_loop(0, filled_blocks(ks, size), block, jnp.zeros((lhs.shape[0], ks.capacity), _dtype()))


def filled_gram(ks: KernelSpec, a, b, size, precision=HIGHEST):
  """[C, C] aᵀb of two [N, C] feature matrices that are 0 beyond the first `size` slots,
  over the filled blocks × filled blocks only, at `precision` (a `jax.lax.Precision`). aᵀ
  is formed once, so each block product reads contiguous rows (a transposed operand is
  slow on XLA's CPU backend)."""
  width = column_block(ks)
  if width == ks.capacity:
    return jnp.matmul(a.T, b, precision=precision)
  a_t, count = a.T, filled_blocks(ks, size)

  def row_block(i, out):
    rows = jax.lax.dynamic_slice_in_dim(a_t, i * width, width, 0)  # [w, N]

    def col_block(j, out):
      cols = jax.lax.dynamic_slice_in_dim(b, j * width, width, 1)  # [N, w]
      return jax.lax.dynamic_update_slice(out, jnp.matmul(rows, cols, precision=precision), (i * width, j * width))

    return jax.lax.fori_loop(0, count, col_block, out)

  return jax.lax.fori_loop(0, count, row_block, jnp.zeros((ks.capacity, ks.capacity), _dtype()))


def all_preferences(ks: KernelSpec, state: KernelState, obs, rho_s):
  """[N, A] Ψ(s_n, a) ("dpp") or Q(s_n, a) ("greedy") for every action."""
  return all_values(state, state_kernel(ks, state.dictionary, obs, rho_s))


def value(ks: KernelSpec, f_all, eta):
  """[N] V(s_n): L_ηΨ (eq. 3.11) for "dpp", max_a Q for "greedy" (eq. 5.10)."""
  if ks.target == "dpp":
    return jax.vmap(operators.scaled_log_sum_exp, in_axes=(0, None))(f_all, eta)
  return jnp.max(f_all, axis=1)


def one_step_targets(ks: KernelSpec, f_tm1, action, reward, f_t, hp: HParams):
  """[B] y_n: OΨ_k(s_n, a_n) (eq. 3.17, Alg. 4 line 12) or r_n + γ max_a Q_k(s'_n, a)."""
  if ks.target == "dpp":
    return jax.vmap(operators.dpp_target, in_axes=(0, 0, 0, None, 0, None))(f_tm1, action, reward, hp.gamma, f_t,
                                                                            hp.eta)
  return reward + hp.gamma * jnp.max(f_t, axis=1)


# The learner's functions ----------------------------------------------------------------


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


def buffer_rows(data: Transitions, i, chunk: int):
  """Rows [i·chunk, (i+1)·chunk) of a buffer's samples (`Buffer.data`)."""
  return jax.tree.map(lambda x: jax.lax.dynamic_slice_in_dim(x, i * chunk, chunk, 0), data)


def _empty_sums(ks: KernelSpec) -> _Sums:
  def zeros(shape, needed):
    return jnp.zeros(shape if needed else (1,) * len(shape), _dtype())

  c, scalar, w = ks.capacity, jnp.zeros((), _dtype()), gram_window(ks)
  return _Sums(gram=zeros((c, c), not ks.incremental), cross=zeros((c, c), ks.lstd),
               phi_y=zeros((c,), not ks.lstd), phi_r=zeros((c,), ks.lstd), phi_sum=zeros((c,), not ks.incremental),
               y_sum=scalar, y_sq=scalar, y_min=jnp.full((), jnp.inf, _dtype()),
               y_max=jnp.full((), -jnp.inf, _dtype()), count=scalar, filled=scalar,
               new_cols=zeros((w, c), ks.incremental), new_col_sum=zeros((w,), ks.incremental))


def gram_window(ks: KernelSpec) -> int:
  """W: the static width of a window of new Gram columns (`KernelConfig.gram_window`)."""
  return min(ks.config.gram_window, ks.capacity)


def window_slots(ks: KernelSpec, start, end):
  """([W] slot indices start, start + 1, … clamped to the capacity, [W] 1.0 where < end)."""
  idx = start + jnp.arange(gram_window(ks), dtype=jnp.int32)
  return jnp.minimum(idx, ks.capacity - 1), (idx < end).astype(_dtype())


def window_columns(ks: KernelSpec, phi, idx, in_range, size):
  """One chunk's share of a window of new Gram columns: ([W, C] Σ_n φ_n[idx] φ_nᵀ,
  [W] Σ_n φ_n[idx]) for [B, C] φ (rows that must not count already zeroed) and the
  window's slots (`window_slots`); `size` bounds the filled column blocks."""
  sub = phi[:, idx] * in_range[None, :]  # [B, W]
  return filled_left_product(ks, sub.T, phi, size), jnp.sum(sub, axis=0)


def cross_precision(ks: KernelSpec):
  """The `jax.lax.Precision` of LSTD-Q's cross term (`KernelConfig.cross_precision`)."""
  return CROSS_PRECISIONS[ks.config.cross_precision]


def next_state_rows(ks: KernelSpec, grown: KernelState, rows: Transitions, k_tm1, f_tm1, rho_s):
  """([B, C] k_s(s'_n, D_s), [B, A] f_k(s'_n, ·)) for a chunk of samples, given the same at
  its states s_n (`k_tm1`, `f_tm1`). With `successor_rows` the rows whose next state is
  the next row's state (equal bit for bit) are that row's, and only the others (a
  rollout's last step) are computed, by a gather of at most B / `SUCCESSOR_GATHER` rows;
  more than that, and the whole chunk is computed."""
  def computed(grown, next_obs, *_):
    k_t = filled_state_kernel(ks, grown.dictionary, next_obs, rho_s)
    return k_t, filled_values(ks, grown, k_t)

  if not ks.config.successor_rows:
    return computed(grown, rows.next_obs)
  b = rows.obs.shape[0]
  gather = max(1, b // SUCCESSOR_GATHER)
  chained = jnp.concatenate([jnp.all(rows.next_obs[:-1] == rows.obs[1:], axis=1), jnp.zeros((1,), bool)])

  def gathered(grown, next_obs, k_tm1, f_tm1, chained, rho_s):
    # The last row is never chained, so it pads the gather: repeated indices write one value.
    idx = jnp.nonzero(~chained, size=gather, fill_value=b - 1)[0]
    k_t = filled_state_kernel(ks, grown.dictionary, next_obs[idx], rho_s)
    shift = lambda x: jnp.concatenate([x[1:], jnp.zeros_like(x[:1])])  # noqa: E731
    return shift(k_tm1).at[idx].set(k_t), shift(f_tm1).at[idx].set(filled_values(ks, grown, k_t))

  return uniform_cond(jnp.sum(~chained) <= gather, gathered, computed, grown, rows.next_obs, k_tm1, f_tm1, chained,
                      rho_s)


def old_rows_window(ks: KernelSpec, phi, old, idx, in_range, size):
  """`window_columns` of the earlier iterations' rows (`old` [B] 0/1 weights), skipped
  when the window holds no new slot (most late iterations): its columns are then 0."""
  def empty(*_):
    return jnp.zeros((gram_window(ks), ks.capacity), _dtype()), jnp.zeros((gram_window(ks),), _dtype())

  def product(phi, old, idx, in_range, size):
    return window_columns(ks, phi * old[:, None], idx, in_range, size)

  return uniform_cond(jnp.all(in_range == 0), empty, product, phi, old, idx, in_range, size)


def accumulate_chunk(ks: KernelSpec, grown: KernelState, k_a, rows: Transitions, valid, rho_s, hp: HParams,
                     sums: _Sums, filled=None, window=None) -> _Sums:
  """The sums of steps 2–3 over one chunk of reused samples (`valid` [B] 0/1 weights;
  `filled` [B] those of the filled rows, quarantined ones included, default `valid`):
  the targets y of the previous iterate, Φᵀy (regression) or Φᵀr and ΦᵀΦ'_π (LSTD-Q),
  ΦᵀΦ and Φᵀ1 when the Gram is recomputed, and the statistics of y. `window` (with the
  incremental Gram): (idx [W], in_range [W], old [B] 0/1 weights of the earlier
  iterations' valid rows) adds those rows' first window of new Gram columns from the same
  φ, so `incremental_gram` need not compute the old rows' features again."""
  dictionary = grown.dictionary
  size = dictionary.size
  ks_tm1 = filled_state_kernel(ks, dictionary, rows.obs, rho_s)
  f_tm1 = filled_values(ks, grown, ks_tm1)  # [B, A]
  ks_t, f_t = next_state_rows(ks, grown, rows, ks_tm1, f_tm1, rho_s)
  y = one_step_targets(ks, f_tm1, rows.action, rows.reward, f_t, hp)
  phi = ks_tm1 * k_a[:, rows.action].T  # [B, C] φ(x_n) = k_s(s_n, D_s)·k_a(a_n, D_a)
  phi_w = phi * valid[:, None]
  # Sums over samples of a vector times φ are written vᵀΦ: XLA's CPU backend compiles Φᵀv of
  # a [B, C] Φ to a naive loop over the transpose, 10–30× slower here (docs/reference/performance.md).
  if ks.lstd:
    greedy = jnp.argmax(f_t, axis=1)  # π_k(s'_n), ties to the lowest index
    phi_next = ks_t * k_a[:, greedy].T
    sums = sums._replace(cross=sums.cross + filled_gram(ks, phi_w, phi_next, size, cross_precision(ks)),
                         phi_r=sums.phi_r + jnp.matmul(rows.reward * valid, phi, precision=HIGHEST))
  else:
    sums = sums._replace(phi_y=sums.phi_y + jnp.matmul(y * valid, phi, precision=HIGHEST))
  if not ks.incremental:
    sums = sums._replace(gram=sums.gram + filled_gram(ks, phi_w, phi, size),
                         phi_sum=sums.phi_sum + jnp.sum(phi_w, axis=0))
  elif window is not None:
    idx, in_range, old = window
    cols, col_sum = old_rows_window(ks, phi, old, idx, in_range, size)
    sums = sums._replace(new_cols=sums.new_cols + cols, new_col_sum=sums.new_col_sum + col_sum)
  y_valid = jnp.where(valid > 0, y, 0.0)  # statistics over valid targets only
  return sums._replace(y_sum=sums.y_sum + jnp.sum(y_valid), y_sq=sums.y_sq + jnp.sum(y_valid**2),
                       y_min=jnp.minimum(sums.y_min, jnp.min(jnp.where(valid > 0, y, jnp.inf))),
                       y_max=jnp.maximum(sums.y_max, jnp.max(jnp.where(valid > 0, y, -jnp.inf))),
                       count=sums.count + jnp.sum(valid),
                       filled=sums.filled + jnp.sum(valid if filled is None else filled))


def accumulate(ks: KernelSpec, grown: KernelState, k_a, buffer: Buffer, chunk: int, hp: HParams,
               old_size=None) -> _Sums:
  """`accumulate_chunk` over the buffer in chunks of `sample_chunk` rows, whole batches
  of `chunk` (only the filled chunks run: a dynamic trip count); rows weigh
  `buffer_valid_mask` (filled and not quarantined). `old_size` (the dictionary's size before `grow`; incremental Gram
  only) also sums the first window of new Gram columns over the rows before the newest
  chunk (`_Sums.new_cols`)."""
  rho_s, _ = bandwidths(ks, hp)
  mask = buffer_valid_mask(buffer).astype(_dtype())
  fused = ks.incremental and old_size is not None
  if fused:
    idx, in_range = window_slots(ks, old_size, grown.dictionary.size)

  newest, chunk = chunk, sample_chunk(ks, chunk)
  data, mask = chunked_rows(buffer, mask, chunk)

  def body(i, sums):
    valid = jax.lax.dynamic_slice_in_dim(mask, i * chunk, chunk, 0)
    index = i * chunk + jnp.arange(chunk, dtype=jnp.int32)
    filled = (index < buffer.size).astype(_dtype())
    window = (idx, in_range, valid * (index < buffer.size - newest).astype(_dtype())) if fused else None
    return accumulate_chunk(ks, grown, k_a, buffer_rows(data, i, chunk), valid, rho_s, hp, sums, filled, window)

  return jax.lax.fori_loop(0, (buffer.size + chunk - 1) // chunk, body, _empty_sums(ks))


def features(ks: KernelSpec, dictionary: KernelDictionary, k_a, obs, action, rho_s):
  """[N, C] φ(s_n, a_n) = k_s(s_n, D_s)·k_a(a_n, D_a) (0 on unused slots)."""
  return filled_state_kernel(ks, dictionary, obs, rho_s) * k_a[:, action].T


def new_columns(ks: KernelSpec, dictionary: KernelDictionary, k_a, buffer: Buffer, old_rows, old_size, new_size,
                chunk: int, rho_s, start=None):
  """Σ over the earlier iterations' samples of φ_n φ_n[new]ᵀ and φ_n[new]: the Gram's new
  columns, in windows of `gram_window` new slots (outer loop) × chunks of rows (inner loop);
  quarantined rows (`buffer_valid_mask`) weigh 0. `start` (default `old_size`): the first
  new slot to gather (the slots before it came from `accumulate`'s fused window).

  Returns:
    ([C, C] with the new columns filled, [C] Σ φ_n on the new slots).
  """
  c, width = ks.capacity, gram_window(ks)
  chunk = sample_chunk(ks, chunk)
  data, mask = chunked_rows(buffer, buffer_valid_mask(buffer), chunk)
  start = old_size if start is None else start

  def window(w, acc):
    cols, sums = acc
    idx, in_range = window_slots(ks, start + w * width, new_size)

    def rows_block(i, block_acc):
      block, block_sum = block_acc
      rows = buffer_rows(data, i, chunk)
      old = ((i * chunk + jnp.arange(chunk, dtype=jnp.int32)) < old_rows) & jax.lax.dynamic_slice_in_dim(
        mask, i * chunk, chunk, 0)
      old = old.astype(_dtype())
      phi = features(ks, dictionary, k_a, rows.obs, rows.action, rho_s) * old[:, None]
      cols, col_sum = window_columns(ks, phi, idx, in_range, new_size)
      return block + cols, block_sum + col_sum

    zero = (jnp.zeros((width, c), _dtype()), jnp.zeros((width,), _dtype()))
    block, block_sum = jax.lax.fori_loop(0, (old_rows + chunk - 1) // chunk, rows_block, zero)
    return cols.at[:, idx].add(block.T), sums.at[idx].add(block_sum)

  zero = (jnp.zeros((c, c), _dtype()), jnp.zeros((c,), _dtype()))
  return jax.lax.fori_loop(0, jnp.maximum(new_size - start + width - 1, 0) // width, window, zero)


def incremental_gram(ks: KernelSpec, state: KernelState, grown: KernelState, k_a, buffer: Buffer,
                     batch: Transitions, hp: HParams, valid=None, sums: _Sums | None = None):
  """ΦᵀΦ and Φᵀ1 over all reused samples from the previous iteration's, exactly.

  A kernel value between two fixed points never changes: old samples × old slots are
  kept, the new columns (old samples × new slots, `new_columns`) are mirrored into the new
  rows, and the new samples are added against every slot. O(B·C² + N·C·n_new). The new
  samples where `valid` [B] is False (quarantined; their values must be finite, e.g. the
  zeros the buffer stores, `buffer.newest_rows`) add nothing. `sums`: `accumulate`'s,
  with the first window of new columns (`old_size` given); then only the entries beyond
  it (more than W new in one iteration) read the old rows again.
  """
  rho_s, _ = bandwidths(ks, hp)
  dictionary = grown.dictionary
  chunk = batch.action.shape[0]
  old_size, new_size = state.dictionary.size, dictionary.size
  width = gram_window(ks)
  start = old_size if sums is None else old_size + width
  cols, col_sums = new_columns(ks, dictionary, k_a, buffer, buffer.size - chunk, old_size, new_size, chunk, rho_s,
                               start=start)
  if sums is not None:
    idx, _ = window_slots(ks, old_size, new_size)  # out-of-range slots hold zeros (`accumulate_chunk`)
    cols, col_sums = cols.at[:, idx].add(sums.new_cols.T), col_sums.at[idx].add(sums.new_col_sum)
  slots = jnp.arange(ks.capacity, dtype=jnp.int32)
  is_new = (slots >= old_size) & (slots < new_size)
  gram = state.gram + cols
  gram = jnp.where(is_new[:, None], gram.T, gram)
  phi_batch = features(ks, dictionary, k_a, batch.obs, batch.action, rho_s)
  if valid is not None:
    phi_batch = phi_batch * valid.astype(_dtype())[:, None]
  gram = gram + filled_gram(ks, phi_batch, phi_batch, new_size)
  return gram, state.feature_sum + col_sums + jnp.sum(phi_batch, axis=0)


def prior(ks: KernelSpec, sums: _Sums):
  """The offset b: a statistic of the one-step targets (`KernelConfig.prior`)."""
  if ks.config.prior == "zero":
    return jnp.zeros((), _dtype())
  if ks.config.prior == "mean":
    return valid_mean(sums.y_sum, sums.count, sums.filled)
  return sums.y_min


def regularizer(ks: KernelSpec, sums: _Sums, hp: HParams):
  """λ: σ²·N (Alg. 4 line 13) or σ² (eqs. 5.1–5.3), `KernelConfig.regularizer`."""
  return hp.sigma**2 * (sums.count if ks.config.regularizer == "sigma2_n" else 1.0)


def solve(ks: KernelSpec, gram, phi_sum, sums: _Sums, offset, dictionary: KernelDictionary, hp: HParams,
          alpha_previous=None) -> Solution:
  """Step 3: α* of the regression or of LSTD-Q (module docstring), one masked solve with
  P = I or K_DD (`KernelConfig.ridge`), the ridge centred at 0 or at the previous
  iterate's α_k (`KernelConfig.ridge_centre`; `alpha_previous`, 0 on new entries)."""
  reg = regularizer(ks, sums, hp)
  penalty = None
  if ks.config.ridge == "sor":
    penalty = jnp.matmul(dictionary.chol, dictionary.chol.T, precision=HIGHEST)
  if ks.lstd:
    rhs = sums.phi_r - (1 - hp.gamma) * offset * phi_sum
  else:
    rhs = sums.phi_y - offset * phi_sum  # Φᵀ(y − b) = Φᵀy − b·Φᵀ1
  if ks.config.ridge_centre == "previous":  # argmin ‖…‖² + λ(α − α_k)ᵀP(α − α_k): B + λPα_k
    pull = alpha_previous if penalty is None else jnp.matmul(penalty, alpha_previous, precision=HIGHEST)
    rhs = rhs + reg * pull
  matrix = gram - hp.gamma * sums.cross if ks.lstd else gram
  # The used slots are the prefix [0, size): factor only the leading blocks that hold it.
  return prefix_masked_solve(matrix, rhs, dictionary.size, reg, block=column_block(ks), penalty=penalty,
                             symmetric=not ks.lstd, min_pivot_ratio=ks.config.min_pivot_ratio)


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
  """One iteration k of the module docstring: grow, targets, solve, update, metrics.

  The new batch is read as the buffer holds it (`buffer.newest_rows`). Quarantined
  samples (`dpp_jax.buffer`) are skipped everywhere: the buffer's rows weigh 0
  (`buffer_valid_mask`), and the batch's are never a dictionary candidate, add no row to
  the incremental Gram and are left out of the Bellman error."""
  batch, valid = newest_rows(buffer, batch.action.shape[0])
  grown, k_a, num_added = grow(ks, state, batch, hparams, valid)
  dictionary = grown.dictionary
  sums = accumulate(ks, grown, k_a, buffer, batch.action.shape[0], hparams, old_size=state.dictionary.size)
  if ks.incremental:
    gram, phi_sum = incremental_gram(ks, state, grown, k_a, buffer, batch, hparams, valid, sums)
  else:
    gram, phi_sum = sums.gram, sums.phi_sum
  offset = prior(ks, sums)
  solution = solve(ks, gram, phi_sum, sums, offset, dictionary, hparams, alpha_previous=state.alpha)
  alpha, offset = update(ks, state, solution.x, offset, hparams)
  # NaN/overflow guard: keep the previous (finite) weights and raise the flag.
  finite = jnp.all(jnp.isfinite(alpha)) & jnp.isfinite(offset) & jnp.all(jnp.isfinite(gram))
  alpha = jnp.where(finite, alpha, state.alpha)
  offset = jnp.where(finite, offset, state.offset)
  new_state = KernelState(dictionary, alpha, offset, alpha[:, None] * k_a, gram, phi_sum)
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


# Capacity buckets: cost that follows the dictionary's size (KernelConfig.buckets) -------


def capacity_ladder(config: KernelConfig) -> tuple[int, ...]:
  """The capacities a run may work at: buckets·4^k below the capacity, then the capacity."""
  capacity, bucket = config.capacity, config.buckets
  sizes = []
  while 0 < bucket < capacity:
    sizes.append(bucket)
    bucket *= BUCKET_GROWTH
  return tuple(sizes) + (capacity,)


def _resize_slots(x, capacity: int, axes: int, identity: bool = False):
  """x [C, …] ([C, C] for axes=2) cut or padded to `capacity` slots; padding is 0, or
  the identity's for a factor (whose unused block is the identity already)."""
  c = x.shape[0]
  if capacity <= c:
    return x[:capacity, :capacity] if axes == 2 else x[:capacity]
  if identity:
    return jnp.eye(capacity, dtype=x.dtype).at[:c, :c].set(x)
  return jnp.zeros((capacity,) * axes + x.shape[axes:], x.dtype).at[(slice(0, c),) * axes].set(x)


def resize_state(state: KernelState, capacity: int) -> KernelState:
  """The state (or its `policy_part`) at `capacity` slots: exact while the dictionary
  fits (its used slots are the prefix; unused slots hold α = 0, zero Gram rows and
  columns and the factor's identity), so the learner at that capacity continues it.
  The [1]-shaped placeholders of a `policy_part` stay as they are."""
  c = state.alpha.shape[0]

  def slots(x, axes, identity=False):
    return _resize_slots(x, capacity, axes, identity) if x.shape[0] == c else x

  d = state.dictionary
  dictionary = d._replace(points=slots(d.points, 1), mask=slots(d.mask, 1), chol=slots(d.chol, 2, identity=True))
  return KernelState(dictionary=dictionary, alpha=slots(state.alpha, 1), offset=state.offset,
                     action_weights=slots(state.action_weights, 1), gram=slots(state.gram, 2),
                     feature_sum=slots(state.feature_sum, 1))


def embed_state(full: KernelState, part: KernelState) -> KernelState:
  """`full` with its first slots overwritten by `part`'s (a `resize_state` of it that
  may have grown within its capacity): exact while `full`'s other slots are unused, and
  written in place where `full` is not needed after (no new [C, C] buffers)."""
  c = part.alpha.shape[0]

  def put(x, y, axes):
    if x.shape == y.shape:
      return y
    return x.at[:c, :c].set(y) if axes == 2 else x.at[:c].set(y)

  d, p = full.dictionary, part.dictionary
  dictionary = p._replace(points=put(d.points, p.points, 1), mask=put(d.mask, p.mask, 1),
                          chol=put(d.chol, p.chol, 2))
  return KernelState(dictionary=dictionary, alpha=put(full.alpha, part.alpha, 1), offset=part.offset,
                     action_weights=put(full.action_weights, part.action_weights, 1),
                     gram=put(full.gram, part.gram, 2), feature_sum=put(full.feature_sum, part.feature_sum, 1))


def slots_used(state: KernelState):
  """int32 [] the dictionary's size."""
  return state.dictionary.size


def overflowed(state: KernelState, new_state: KernelState):
  """bool []: the fit refused an entry for want of a slot (`KernelDictionary.full` was set)."""
  return new_state.dictionary.full & ~state.dictionary.full


def policy_part(state: KernelState) -> KernelState:
  """The part of a kernel learner's state that `preferences` reads: the dictionary's points
  and mask, the cached α·k_a and the prior; the [C, C] Gram and factor become [1, 1]."""
  one = jnp.zeros((1, 1), state.gram.dtype)
  return state._replace(dictionary=state.dictionary._replace(chol=one), gram=one,
                        feature_sum=jnp.zeros((1,), state.gram.dtype))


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
    A `Learner` whose state is a `KernelState`.
  """
  ks = kernel_spec(spec, config, target, update)
  fields = ("gamma", "sigma", "tol", "state_bandwidth", "action_bandwidth")
  fields += ("eta",) if target == "dpp" else ()
  fields += ("beta",) if update == "iterative" else ()
  ladder = capacity_ladder(config)
  plan = None
  if len(ladder) > 1:
    unbucketed = functools.partial(kernel_learner, spec, target=target, update=update, name=name)
    plan = CapacityPlan(ladder=ladder, resize=resize_state, embed=embed_state, size=slots_used, overflowed=overflowed,
                        at_capacity=lambda c: unbucketed(dataclasses.replace(config, capacity=c, buckets=0)))
  return Learner(name=name, init=functools.partial(init, ks), preferences=functools.partial(preferences, ks),
                 fit=functools.partial(fit, ks), config=config, snapshot=policy_part, hparam_fields=fields,
                 capacity=plan, target_range=target_range_for(target, spec.num_actions))
