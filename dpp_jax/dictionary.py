"""Fixed-capacity masked kernel dictionary with the ALD test (thesis §5.1.3–5.1.4, eq. 5.8).

Conventions:
  - A dictionary D = [x̃_1, …, x̃_N'] of state–action points x = [scaled state, action
    encoding] ([d]) lives in a `KernelDictionary` of static capacity C. The used slots are
    always the prefix [0, size): ``mask == arange(C) < size``. Unused rows of ``points`` are
    0 after `dictionary_init`, but nothing relies on that: every function here ignores the
    masked-out slots with `jnp.where` (features 0, weights ignored), so unused rows may hold
    anything. Dual weights α of a learner are [C] and by the same rule their masked-out
    entries are ignored; learners keep them at 0 (thesis §5.1.4: a new slot starts with
    α = 0).
  - ``chol`` is the lower Cholesky factor L of K_DD on the used block (L Lᵀ = K_DD,
    [K_DD]_ij = k(x̃_i, x̃_j)), and the identity on the unused rows and columns, so the whole
    [C, C] matrix is always an invertible lower-triangular factor and batched triangular
    solves never need a dynamic shape.
  - The ALD score of a candidate x (eq. 5.8) is δ = k(x, x) − k_D(x)ᵀ K_DD⁻¹ k_D(x)
    = 1 − ‖L⁻¹ k_D(x)‖² (the Gaussian kernel has k(x, x) = 1). An empty dictionary gives
    δ = 1. δ is clamped at ≥ 0.
  - Insertion (Algorithm 6, lines 7–15) processes the candidates in order: the first valid
    candidate is added if the dictionary is empty; afterwards a candidate is added iff its δ
    against the dictionary *as grown so far* exceeds TOL. Appending x at slot p appends the
    row [L⁻¹ k_D(x), √δ] to L. When size == C, nothing is overwritten: the first candidate
    that would have been added sets ``full`` (sticky), and the caller should warn.
  - ``tol`` and ``bandwidth`` (scalar or [d], see `dpp_jax.kernels`) may be traced: a vmap
    over TOL under one capacity gives different sizes per run, held apart by the mask.
    ``tol`` < 0 acts as 0. In floating point a point already in the span has δ ~ eps, not
    0, so keep TOL well above the δ error (float32: about 1e-5, see Numerics; the thesis uses
    0.025–1).

How `dictionary_insert` avoids M sequential triangular solves (docs/reference/design_notes.md,
"Performance ideas"): one batched solve Z = L⁻¹ K(D, X) [C, M] gives every candidate's projection and
δ_j = 1 − ‖Z[:, j]‖² against the current dictionary. δ only shrinks as D grows, so a
candidate whose δ is already ≤ TOL is rejected without further work. Accepting candidate m
at slot p makes row p of L equal to [Z[:p, m], √δ_m] and updates every candidate's
projection with one GEMV,

    Z[p, j] = (k(x_m, x_j) − Z[:, m]·Z[:, j]) / √δ_m,        δ_j ← max(δ_j − Z[p, j]², 0),

which is exactly the forward substitution of the grown factor. The loop therefore jumps
from one accepted candidate to the next (the first later valid j with δ_j > TOL): it runs
(number added) iterations of O(C·M) work, not M iterations of an O(C²) solve. It is a
`lax.while_loop` rather than a `lax.scan` over the M candidates because the skipped
candidates need no step at all. The factor's new rows are gathered from Z once at the end.
Memory is O(C·M) for Z; insert very large candidate sets in chunks (the result is the
same, since processing is sequential).

Under `jax.vmap` (sweeps over TOL, bandwidths, seeds) a plain while loop would `select`
its whole carry, Z included, after every step; a `custom_vmap` rule instead flattens any
(nested) vmap into one loop over B insertions whose step writes only the rows it changes,
and runs until the last of them is done: a step costs the rows it changes, not a copy of
the whole carry.

Numerics: no jitter. The new diagonal √δ is > √TOL, so the factor stays as well
conditioned as TOL makes it. Kernel matrices here are centered on the dictionary's
centroid (`dictionary_center`, see `dpp_jax.kernels`); the row k(x_m, X) of an accepted
point uses the direct formula. So in float32 the incremental factor is as accurate as a
Cholesky factor recomputed from scratch, and ALD selects the points a float64 selection
would while TOL stays well above the rounding error of δ; a TOL near that error lets
rounding decide admissions (the comparison against float64 NumPy: docs/reference/performance.md,
"Numbers behind other library choices").
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.scipy.linalg import solve_triangular
from jax.typing import ArrayLike

from dpp_jax import kernels


class KernelDictionary(NamedTuple):
  """State of a fixed-capacity kernel dictionary (see the module docstring).

  Attributes:
    points: [C, d] dictionary points x̃_c = [scaled state, action encoding]; rows of
      unused slots are ignored (0 after init).
    mask: [C] bool, ``arange(C) < size``.
    size: int32 [] number of used slots N'.
    chol: [C, C] lower Cholesky factor of K_DD on the used block; identity on unused rows
      and columns.
    full: bool [] set (and kept) once a candidate with δ > TOL was refused because
      size == C.
  """

  points: jax.Array
  mask: jax.Array
  size: jax.Array
  chol: jax.Array
  full: jax.Array


def dictionary_init(capacity: int, dim: int, dtype=jnp.float32) -> KernelDictionary:
  """An empty dictionary of static capacity C (Algorithm 6, line 1: D_kernel = ∅).

  Args:
    capacity: C ≥ 1, static.
    dim: d, the length of a point x = [s, a_enc], static.
    dtype: float dtype of ``points`` and ``chol``.

  Returns:
    `KernelDictionary` with size 0, no used slot and chol = I.

  Raises:
    ValueError: if ``capacity`` < 1 or ``dim`` < 1 (checked before any tracing).
  """
  if int(capacity) != capacity or capacity < 1:
    raise ValueError(f"capacity must be an integer >= 1, got {capacity!r}")
  if int(dim) != dim or dim < 1:
    raise ValueError(f"dim must be an integer >= 1, got {dim!r}")
  capacity = int(capacity)
  dim = int(dim)
  return KernelDictionary(
      points=jnp.zeros((capacity, dim), dtype),
      mask=jnp.zeros((capacity,), bool),
      size=jnp.zeros((), jnp.int32),
      chol=jnp.eye(capacity, dtype=dtype),
      full=jnp.zeros((), bool),
  )


def capacity_of(dictionary: KernelDictionary) -> int:
  """The static capacity C."""
  return dictionary.points.shape[0]


def dictionary_center(dictionary: KernelDictionary) -> jax.Array:
  """[d] centroid of the used points (0 when empty): the ``center`` of every kernel matrix
  here, which keeps the ‖x‖² + ‖y‖² − 2x·y cancellation at the scale of the data's spread
  (see `dpp_jax.kernels`)."""
  return kernels.masked_mean(dictionary.points, dictionary.mask)


def _projections(dictionary: KernelDictionary, candidates: jax.Array,
                 bandwidth: ArrayLike) -> jax.Array:
  """Z = L⁻¹ k_D(X) [C, M]: zero on unused rows (their kernel values are masked out)."""
  k_dx = kernels.gaussian_kernel_matrix(dictionary.points, candidates, bandwidth,
                                       center=dictionary_center(dictionary))
  k_dx = jnp.where(dictionary.mask[:, None], k_dx, 0)
  return solve_triangular(dictionary.chol, k_dx, lower=True)


def _delta_from_projections(z: jax.Array) -> jax.Array:
  """δ = 1 − ‖z‖² per column, clamped at ≥ 0 (eq. 5.8 with k(x, x) = 1)."""
  return jnp.maximum(1 - jnp.sum(z * z, axis=0), 0)


def ald_scores(dictionary: KernelDictionary, candidates: ArrayLike,
               bandwidth: ArrayLike) -> jax.Array:
  """ALD scores δ = k(x, x) − k_D(x)ᵀ K_DD⁻¹ k_D(x) (eq. 5.8) against the current dictionary.

  One batched triangular solve with the stored factor: δ = 1 − ‖L⁻¹ k_D(x)‖².

  Args:
    dictionary: the current `KernelDictionary`.
    candidates: [M, d] points x.
    bandwidth: ρ, scalar or [d].

  Returns:
    [M] scores in [0, 1]; all 1 for an empty dictionary.
  """
  candidates = jnp.asarray(candidates, dtype=dictionary.points.dtype)
  return _delta_from_projections(_projections(dictionary, candidates, bandwidth))


class _InsertCarry(NamedTuple):
  """Carry of the insertion loop, batched over a leading axis B of independent insertions.

  Each step appends candidate ``next_index[b]`` of every insertion b that is still active
  (``has_next & size < C``); finished ones are left untouched by guarded row updates.
  """

  z: jax.Array  # [B, C, M] projections L⁻¹ k_D(x_j) against the grown dictionary
  delta: jax.Array  # [B, M] ALD scores against the grown dictionary
  size: jax.Array  # int32 [B] slots used so far
  source: jax.Array  # int32 [B, C] candidate stored at each slot added in this call
  next_index: jax.Array  # int32 [B] the next candidate to add (meaningful if has_next)
  has_next: jax.Array  # bool [B] some later candidate still has δ > TOL


def _next_candidate(delta: jax.Array, eligible: jax.Array, threshold: jax.Array,
                    after: jax.Array) -> tuple[jax.Array, jax.Array]:
  """First index j > ``after`` with ``eligible[j]`` and δ_j > threshold, and whether any is.

  Args: delta [M], eligible [M] bool, threshold [], after int32 []. Returns (int32 [], bool []).
  """
  index = jnp.arange(delta.shape[0], dtype=jnp.int32)
  live = eligible & (index > after) & (delta > threshold)
  return jnp.argmax(live).astype(jnp.int32), jnp.any(live)


def _insert_active(carry: _InsertCarry) -> jax.Array:
  """Whether an insertion still has a candidate to add and room for it ([B] or [])."""
  return carry.has_next & (carry.size < carry.z.shape[-2])


def _insert_cond(carry: _InsertCarry) -> jax.Array:
  return jnp.any(_insert_active(carry))


def _insert_step_one(carry: _InsertCarry, candidates: jax.Array, threshold: jax.Array,
                     bandwidth: jax.Array, valid: jax.Array) -> _InsertCarry:
  """One accepted point for a single insertion (B = 1, squeezed): dynamic slices only.

  Args: carry (see `_InsertCarry`, without the B axis), candidates [M, d], threshold [],
  bandwidth [d], valid [M].
  """
  m, p = carry.next_index, carry.size
  z_m = carry.z[:, m]  # [C] = L⁻¹ k_D(x_m), zero from row p on
  sqrt_delta = jnp.sqrt(carry.delta[m])
  diff = (candidates - candidates[m][None, :]) / bandwidth[None, :]
  k_m = jnp.exp(-jnp.sum(diff * diff, axis=-1))  # [M] k(x_m, x_j), direct formula
  row = (k_m - jnp.matmul(z_m, carry.z, precision=kernels.HIGHEST)) / sqrt_delta
  row = row.at[m].set(sqrt_delta)  # new row p of Z
  z = carry.z.at[p].set(row)
  delta = jnp.maximum(carry.delta - row * row, 0).at[m].set(0)
  source = carry.source.at[p].set(m)
  next_index, has_next = _next_candidate(delta, valid, threshold, m)
  return _InsertCarry(z, delta, p + 1, source, next_index, has_next)


def _insert_step(carry: _InsertCarry, candidates: jax.Array, threshold: jax.Array,
                 bandwidth: jax.Array, valid: jax.Array) -> _InsertCarry:
  """One accepted point for each of B insertions; finished ones are left as they are.

  The same update as `_insert_step_one` with gathers/scatters over the B axis, guarded by
  ``active`` on the written row only.

  Args: carry (see `_InsertCarry`), candidates [B, M, d], threshold [B], bandwidth [B, d],
  valid [B, M].
  """
  capacity = carry.z.shape[1]
  active = _insert_active(carry)  # [B]
  b = jnp.arange(carry.z.shape[0], dtype=jnp.int32)
  m = carry.next_index
  p = jnp.minimum(carry.size, capacity - 1)
  z_m = carry.z[b, :, m]  # [B, C]
  sqrt_delta = jnp.sqrt(carry.delta[b, m])  # [B]
  diff = (candidates - candidates[b, m][:, None, :]) / bandwidth[:, None, :]
  k_m = jnp.exp(-jnp.sum(diff * diff, axis=-1))  # [B, M]
  proj = jnp.einsum("bc,bcm->bm", z_m, carry.z, precision=kernels.HIGHEST)
  row = ((k_m - proj) / sqrt_delta[:, None]).at[b, m].set(sqrt_delta)
  row = jnp.where(active[:, None], row, carry.z[b, p])
  z = carry.z.at[b, p].set(row)
  delta = jnp.maximum(carry.delta - row * row, 0).at[b, m].set(0)
  delta = jnp.where(active[:, None], delta, carry.delta)
  source = carry.source.at[b, p].set(jnp.where(active, m, carry.source[b, p]))
  next_index, has_next = jax.vmap(_next_candidate)(delta, valid, threshold, m)
  return _InsertCarry(
      z=z,
      delta=delta,
      size=carry.size + active.astype(jnp.int32),
      source=source,
      next_index=jnp.where(active, next_index, carry.next_index),
      has_next=jnp.where(active, has_next, carry.has_next),
  )


@jax.custom_batching.custom_vmap
def _insert_loop(carry: _InsertCarry, candidates: jax.Array, valid: jax.Array,
                 threshold: jax.Array, bandwidth: jax.Array) -> _InsertCarry:
  """The sequential part of `dictionary_insert` for B insertions at once (leading axis B).

  A `lax.while_loop` batched by `vmap` would `select` its whole carry (Z, [B, C, M]) after
  every step, several passes over Z per accepted point; instead the rule below flattens any
  vmap into this loop's own B axis, whose body updates only the rows it writes.
  """
  if carry.z.shape[0] == 1:  # one insertion: squeeze B, use dynamic slices (faster on CPU)
    squeeze = lambda x: x[0]
    step = functools.partial(_insert_step_one, candidates=candidates[0],
                             threshold=threshold[0], bandwidth=bandwidth[0], valid=valid[0])
    final = jax.lax.while_loop(_insert_active, step, jax.tree.map(squeeze, carry))
    return jax.tree.map(lambda x: x[None], final)
  step = functools.partial(_insert_step, candidates=candidates, threshold=threshold,
                           bandwidth=bandwidth, valid=valid)
  return jax.lax.while_loop(_insert_cond, step, carry)


@_insert_loop.def_vmap
def _insert_loop_vmap(axis_size, in_batched, carry, candidates, valid, threshold, bandwidth):
  args = (carry, candidates, valid, threshold, bandwidth)

  def flatten(x, batched):
    x = x if batched else jnp.broadcast_to(x, (axis_size,) + x.shape)
    return x.reshape((axis_size * x.shape[1],) + x.shape[2:])

  flat = jax.tree.map(flatten, args, tuple(in_batched))
  out = _insert_loop(*flat)
  out = jax.tree.map(lambda x: x.reshape((axis_size, -1) + x.shape[1:]), out)
  return out, jax.tree.map(lambda _: True, out)


def dictionary_insert(
    dictionary: KernelDictionary,
    candidates: ArrayLike,
    valid: ArrayLike,
    tol: ArrayLike,
    bandwidth: ArrayLike,
) -> tuple[KernelDictionary, jax.Array]:
  """Online sparsification by ALD (eq. 5.8; Algorithm 6, lines 7–15), in candidate order.

  Candidate j (if ``valid[j]``) is added iff the dictionary is empty or its score δ_j
  against the dictionary grown by the candidates added before it exceeds ``tol``; adding
  appends x_j at slot ``size`` and the row [L⁻¹ k_D(x_j), √δ_j] to the factor. See the
  module docstring for the incremental algorithm (one batched solve, then one GEMV per
  added point). When ``size`` reaches C, nothing is overwritten and ``full`` becomes True
  if a later candidate would still have been added.

  Args:
    dictionary: the current `KernelDictionary` of capacity C.
    candidates: [M, d] points x in processing order.
    valid: [M] bool; invalid candidates (padding) are skipped.
    tol: TOL, scalar, may be traced.
    bandwidth: ρ, scalar or [d], may be traced.

  Returns:
    (dictionary, num_added): the grown dictionary and int32 [] number of points added.
  """
  dtype = dictionary.points.dtype
  capacity, dim = dictionary.points.shape
  candidates = jnp.asarray(candidates, dtype=dtype)
  valid = jnp.asarray(valid, dtype=bool)
  threshold = jnp.maximum(jnp.asarray(tol, dtype=dtype), 0)
  rho = kernels.bandwidth_vector(bandwidth, dim, dtype)
  if candidates.shape[0] == 0:
    return dictionary, jnp.zeros((), jnp.int32)

  z = _projections(dictionary, candidates, rho)
  delta = _delta_from_projections(z)
  # Thesis §5.1.4: the first valid candidate enters an empty dictionary unconditionally.
  first_threshold = jnp.where(dictionary.size == 0, -1, threshold)
  next_index, has_next = _next_candidate(delta, valid, first_threshold, jnp.int32(-1))
  init = _InsertCarry(
      z=z,
      delta=delta,
      size=dictionary.size,
      source=jnp.zeros((capacity,), jnp.int32),
      next_index=next_index,
      has_next=has_next,
  )
  one = lambda x: x[None]  # the loop runs B = 1 insertion here; vmap enlarges B
  final = jax.tree.map(lambda x: x[0], _insert_loop(
      jax.tree.map(one, init), one(candidates), one(valid), one(threshold), one(rho)))
  return _grown(dictionary, final, candidates), final.size - dictionary.size


def _grown(dictionary: KernelDictionary, final: "_InsertCarry", candidates) -> KernelDictionary:
  """The dictionary after the insertion loop: the added points in slots [size, final.size)
  and their factor rows; every other slot unchanged."""
  capacity = dictionary.points.shape[0]
  slots = jnp.arange(capacity, dtype=jnp.int32)
  new = (slots >= dictionary.size) & (slots < final.size)
  source = jnp.where(new, final.source, 0)
  # Row p of the grown factor is Z[:p+1, source[p]]: rows < p of Z were final before slot p
  # was filled, row p holds √δ at that column; entries right of the diagonal are dropped.
  new_rows = jnp.where(slots[None, :] <= slots[:, None], final.z[:, source].T, 0)
  chol = jnp.where(new[:, None], new_rows, dictionary.chol)
  points = jnp.where(new[:, None], candidates[source], dictionary.points)
  return KernelDictionary(
      points=points,
      mask=slots < final.size,
      size=final.size,
      chol=chol,
      full=dictionary.full | (final.has_next & (final.size >= capacity)),
  )


def dictionary_features_batch(dictionary: KernelDictionary, x: ArrayLike,
                              bandwidth: ArrayLike) -> jax.Array:
  """Feature rows k_D(x_n) = [k(x_n, x̃_c)]_c of eq. (5.3), 0 at unused slots.

  Args:
    dictionary: a `KernelDictionary` of capacity C.
    x: [N, d] points.
    bandwidth: ρ, scalar or [d].

  Returns:
    [N, C] features.
  """
  x = jnp.asarray(x, dtype=dictionary.points.dtype)
  k = kernels.gaussian_kernel_matrix(x, dictionary.points, bandwidth,
                                    center=dictionary_center(dictionary))
  return jnp.where(dictionary.mask[None, :], k, 0)


def dictionary_features(dictionary: KernelDictionary, x: ArrayLike,
                        bandwidth: ArrayLike) -> jax.Array:
  """k_D(x) = [k(x, x̃_c)]_c of eq. (5.3) for one point, 0 at unused slots.

  Args:
    dictionary: a `KernelDictionary` of capacity C.
    x: [d] point.
    bandwidth: ρ, scalar or [d].

  Returns:
    [C] features.
  """
  x = jnp.asarray(x, dtype=dictionary.points.dtype)
  return dictionary_features_batch(dictionary, x[None, :], bandwidth)[0]


def dictionary_gram(dictionary: KernelDictionary, bandwidth: ArrayLike) -> jax.Array:
  """K_DD on the used block and the identity elsewhere (so chol @ chol.T ≈ this).

  Args:
    dictionary: a `KernelDictionary` of capacity C.
    bandwidth: ρ, scalar or [d].

  Returns:
    [C, C] matrix.
  """
  points = dictionary.points
  k = kernels.gaussian_kernel_matrix(points, points, bandwidth,
                                    center=dictionary_center(dictionary))
  eye = jnp.eye(points.shape[0], dtype=bool)
  used = dictionary.mask[:, None] & dictionary.mask[None, :]
  return jnp.where(eye, jnp.ones((), k.dtype), jnp.where(used, k, 0))


def solve_kdd(dictionary: KernelDictionary, b: ArrayLike) -> jax.Array:
  """K_DD⁻¹ b on the used block by two triangular solves with the stored factor.

  E.g. the coefficients of eq. (5.5), α = K_DD⁻¹ k_D(x). Entries of b at unused slots are
  ignored and the result is 0 there.

  Args:
    dictionary: a `KernelDictionary` of capacity C.
    b: [C] or [C, k] right-hand side.

  Returns:
    Same shape as ``b``.
  """
  b = jnp.asarray(b, dtype=dictionary.chol.dtype)
  vector = b.ndim == 1
  mask = dictionary.mask[:, None]
  b2 = jnp.where(mask, b[:, None] if vector else b, 0)
  y = solve_triangular(dictionary.chol, b2, lower=True)
  out = solve_triangular(dictionary.chol, y, lower=True, trans="T")
  out = jnp.where(mask, out, 0)
  return out[:, 0] if vector else out


def dictionary_preferences_batch(
    dictionary: KernelDictionary,
    weights: ArrayLike,
    states: ArrayLike,
    action_table: ArrayLike,
    bandwidth: ArrayLike,
    *,
    precision=kernels.HIGHEST,
) -> jax.Array:
  """Ψ̂(s_n, a) = k_D([s_n, a])ᵀ α (eq. 5.3) for N states and every action.

  Splits the points into [s̃ (d_s), ã (d_a)] with d_s = states.shape[-1] and uses the
  factorisation of `kernels.factorized_preferences_batch` (two matmuls). Unused slots are
  ignored, whatever their weights.

  Args:
    dictionary: a `KernelDictionary` with d = d_s + d_a.
    weights: [C] dual weights α.
    states: [N, d_s] scaled states.
    action_table: [A, d_a] action encodings.
    bandwidth: ρ of x = [s, a], scalar or [d].
    precision: matmul precision of the product with the weights.

  Returns:
    [N, A] preferences.
  """
  dtype = dictionary.points.dtype
  states = jnp.asarray(states, dtype=dtype)
  action_table = jnp.asarray(action_table, dtype=dtype)
  d_s = states.shape[-1]
  d_a = action_table.shape[-1]
  dim = dictionary.points.shape[1]
  if d_s + d_a != dim:
    raise ValueError(f"state dim {d_s} + action dim {d_a} != dictionary dim {dim}")
  rho = kernels.bandwidth_vector(bandwidth, dim, dtype)
  return kernels.factorized_preferences_batch(
      dictionary.points[:, :d_s], dictionary.points[:, d_s:], weights, states,
      action_table, rho[:d_s], rho[d_s:], mask=dictionary.mask, precision=precision)


def dictionary_preferences(
    dictionary: KernelDictionary,
    weights: ArrayLike,
    state: ArrayLike,
    action_table: ArrayLike,
    bandwidth: ArrayLike,
    *,
    precision=kernels.HIGHEST,
) -> jax.Array:
  """Ψ̂(s, ·) = k_D([s, ·])ᵀ α (eq. 5.3) for one state: [A] (see the batch version)."""
  state = jnp.asarray(state, dtype=dictionary.points.dtype)
  return dictionary_preferences_batch(
      dictionary, weights, state[None, :], action_table, bandwidth, precision=precision)[0]


def dictionary_state_action_features(
    dictionary: KernelDictionary,
    states: ArrayLike,
    actions: ArrayLike,
    bandwidth: ArrayLike,
) -> jax.Array:
  """Φ[n, c] = k([s_n, a_n], x̃_c) by the state×action factorisation, 0 at unused slots.

  Equal to `dictionary_features_batch` on the concatenated points (eq. 3.18 factorises),
  without building [N, d] concatenations.

  Args:
    dictionary: a `KernelDictionary` with d = d_s + d_a.
    states: [N, d_s] scaled states.
    actions: [N, d_a] action encodings.
    bandwidth: ρ of x = [s, a], scalar or [d].

  Returns:
    [N, C] features.
  """
  dtype = dictionary.points.dtype
  states = jnp.asarray(states, dtype=dtype)
  actions = jnp.asarray(actions, dtype=dtype)
  d_s = states.shape[-1]
  dim = dictionary.points.shape[1]
  if d_s + actions.shape[-1] != dim:
    raise ValueError(f"state dim {d_s} + action dim {actions.shape[-1]} != dictionary dim {dim}")
  rho = kernels.bandwidth_vector(bandwidth, dim, dtype)
  return kernels.factorized_features_batch(
      dictionary.points[:, :d_s], dictionary.points[:, d_s:], states, actions, rho[:d_s],
      rho[d_s:], mask=dictionary.mask)
