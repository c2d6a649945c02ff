"""Gaussian (RBF) kernels with per-dimension bandwidths and their state×action factorisation.

Conventions:
  - The kernel is the RBF of eq. (3.18) with one bandwidth per input dimension,

      k(x, y) = exp(−Σ_d (x_d − y_d)² / ρ_d²),        so k(x, x) = 1,

    and ``bandwidth`` (ρ) is a scalar or a [d] vector; it may be traced (vmapped sweeps).
    It is cast to the inputs' dtype, so a Python or float64 bandwidth works with float32
    inputs under strict dtype promotion.
  - Kernel-based learners (thesis §5.1) evaluate k on state–action points x = [s, a_enc]
    with s the scaled observation ([d_s]) and a_enc the action's row of
    ``EnvSpec.action_table`` ([d_a]). The Gaussian splits exactly over the two blocks,

      k([s, a], [s', a']) = k_s(s, s') · k_a(a, a'),

    so Ψ(s, ·) for every discrete action is one matrix product (`factorized_preferences`)
    and never an [A, C, d] tensor.
  - Functions on one point take [d]; matrix versions take [N, d] and [M, d] and return
    [N, M]. Callers vmap the one-point functions.
  - ``mask`` ([C] bool, optional) marks the used slots of a fixed-capacity dictionary
    (`dpp_jax.dictionary`): masked slots are *ignored*, i.e. their kernel values and weights
    are replaced by 0 with `jnp.where`, so garbage (even inf/NaN) in unused rows or weights
    never reaches a result. Without a mask, every row counts.

Numerics (a decision, see docs/reference/design_notes.md, "Performance ideas"):
  - Kernel matrices use ‖x‖² + ‖y‖² − 2 x·y on the inputs scaled by 1/ρ, so no [N, M, d]
    tensor is formed. The cross term is a matmul at ``Precision.HIGHEST``: at TF32 (the GPU
    default for float32) x·y carries a relative error of ~1e-3, which the cancellation
    ‖x‖² + ‖y‖² − 2 x·y turns into an absolute error of ~1e-3·‖x/ρ‖² in the exponent, growing
    with the data's distance from the origin; the ALD test (eq. 5.8) and the Cholesky factor
    of the ill-conditioned K_DD do not survive an error of that size, and full precision
    keeps it near float32's own (an emulated comparison: docs/reference/performance.md,
    "Numbers behind other library choices"). The squared distance is clamped at ≥ 0
    (rounding can make it slightly negative), so k ≤ 1.
  - The cancellation still costs ~eps·(‖x/ρ‖² + ‖y/ρ‖²) in the exponent even at full
    precision, so data far from the origin loses ALD accuracy (the same section). ``center``
    (a [d] point, optional) is subtracted from both inputs first; distances are translation
    invariant, so any point near the data only shrinks that error. `gaussian_kernel_matrix`
    does not center by default (a center computed from the rows would couple them: one NaN
    row would reach every entry). The dictionary-facing functions here and in
    `dpp_jax.dictionary` center on the (masked) centroid of the dictionary's points: it
    depends on the dictionary only, so query rows stay independent and unused slots never
    enter.
  - The products with the weights in `factorized_preferences*` also run at HIGHEST by
    default (keyword ``precision``): TF32 there costs ~5e-4 relative error per term of Ψ,
    which the soft-max (eq. 5.9) and M_η (eq. 3.15) multiply by η.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

HIGHEST = jax.lax.Precision.HIGHEST


def bandwidth_vector(bandwidth: ArrayLike, dim: int, dtype) -> jax.Array:
  """ρ as a [dim] vector of ``dtype`` (a scalar is broadcast)."""
  rho = jnp.asarray(bandwidth, dtype=dtype)
  if rho.ndim > 1 or (rho.ndim == 1 and rho.shape[0] != dim):
    raise ValueError(f"bandwidth must be a scalar or [{dim}], got shape {rho.shape}")
  return jnp.broadcast_to(rho, (dim,))


def gaussian_kernel(x: ArrayLike, y: ArrayLike, bandwidth: ArrayLike) -> jax.Array:
  """Gaussian kernel of one pair, k(x, y) = exp(−Σ_d (x_d − y_d)²/ρ_d²) (eq. 3.18).

  The direct formula (no cancellation): use it for single pairs and as a reference.

  Args:
    x: [d] point.
    y: [d] point.
    bandwidth: ρ, scalar or [d].

  Returns:
    [] kernel value in (0, 1]; exactly 1 when x == y.
  """
  x = jnp.asarray(x)
  y = jnp.asarray(y)
  rho = bandwidth_vector(bandwidth, x.shape[-1], x.dtype)
  diff = (x - y) / rho
  return jnp.exp(-jnp.sum(diff * diff))


def scaled_sq_distances(
    x: ArrayLike,
    y: ArrayLike,
    bandwidth: ArrayLike,
    *,
    center: ArrayLike | None = None,
) -> jax.Array:
  """Squared scaled distances Σ_d (x_nd − y_md)²/ρ_d² by one matmul, clamped at ≥ 0.

  Computed as ‖x̃‖² + ‖ỹ‖² − 2 x̃·ỹ with x̃ = (x − center)/ρ, the cross term at
  ``Precision.HIGHEST`` (see the module docstring).

  Args:
    x: [N, d] points.
    y: [M, d] points.
    bandwidth: ρ, scalar or [d].
    center: optional [d] point subtracted from both inputs (reduces cancellation).

  Returns:
    [N, M] squared distances ≥ 0.
  """
  x = jnp.asarray(x)
  y = jnp.asarray(y)
  dim = x.shape[-1]
  rho = bandwidth_vector(bandwidth, dim, x.dtype)
  if center is not None:
    c = jnp.asarray(center, dtype=x.dtype)
    x = x - c[None, :]
    y = y - c[None, :]
  xs = x / rho[None, :]
  ys = y / rho[None, :]
  x_sq = jnp.sum(xs * xs, axis=-1)
  y_sq = jnp.sum(ys * ys, axis=-1)
  cross = jnp.matmul(xs, ys.T, precision=HIGHEST)
  sq = x_sq[:, None] + y_sq[None, :] - 2 * cross
  return jnp.maximum(sq, 0)


def gaussian_kernel_matrix(
    x: ArrayLike,
    y: ArrayLike,
    bandwidth: ArrayLike,
    *,
    center: ArrayLike | None = None,
) -> jax.Array:
  """Kernel matrix K[n, m] = k(x_n, y_m) of eq. (3.18), without an [N, M, d] tensor.

  Args:
    x: [N, d] points.
    y: [M, d] points.
    bandwidth: ρ, scalar or [d].
    center: optional [d] point subtracted from both inputs (reduces cancellation; see the
      module docstring).

  Returns:
    [N, M] kernel values in [0, 1].
  """
  return jnp.exp(-scaled_sq_distances(x, y, bandwidth, center=center))


def joint_bandwidth(
    state_bandwidth: ArrayLike,
    action_bandwidth: ArrayLike,
    state_dim: int,
    action_dim: int,
    dtype=jnp.float32,
) -> jax.Array:
  """The [d_s + d_a] bandwidth of x = [s, a_enc] from the per-block bandwidths.

  Args:
    state_bandwidth: ρ_s, scalar or [d_s].
    action_bandwidth: ρ_a, scalar or [d_a].
    state_dim: d_s.
    action_dim: d_a.
    dtype: dtype of the result.

  Returns:
    [d_s + d_a] bandwidth vector [ρ_s, ρ_a].
  """
  return jnp.concatenate([
      bandwidth_vector(state_bandwidth, state_dim, dtype),
      bandwidth_vector(action_bandwidth, action_dim, dtype),
  ])


def masked_mean(points: ArrayLike, mask: ArrayLike | None = None) -> jax.Array:
  """Centroid of the rows of ``points`` selected by ``mask`` (0 if none is).

  Args:
    points: [C, d].
    mask: optional [C] bool; None selects every row.

  Returns:
    [d] mean of the selected rows.
  """
  points = jnp.asarray(points)
  if mask is None:
    return jnp.mean(points, axis=0)
  mask = jnp.asarray(mask, dtype=bool)
  total = jnp.sum(jnp.where(mask[:, None], points, 0), axis=0)
  count = jnp.maximum(jnp.sum(mask.astype(points.dtype)), 1)
  return total / count


def _masked(values: jax.Array, mask: ArrayLike | None, axis: int) -> jax.Array:
  """Zero the masked-out slots of ``values`` along ``axis`` (0 or 1 of a matrix, or a vector)."""
  if mask is None:
    return values
  mask = jnp.asarray(mask, dtype=bool)
  if values.ndim == 1:
    return jnp.where(mask, values, 0)
  m = mask[:, None] if axis == 0 else mask[None, :]
  return jnp.where(m, values, 0)


def state_kernel_rows(
    states: ArrayLike,
    dict_states: ArrayLike,
    state_bandwidth: ArrayLike,
    *,
    mask: ArrayLike | None = None,
    center: ArrayLike | None = None,
) -> jax.Array:
  """K_s[n, c] = k_s(s_n, s̃_c): the state half of the factorised kernel (eq. 3.18).

  Args:
    states: [N, d_s] query states.
    dict_states: [C, d_s] dictionary states.
    state_bandwidth: ρ_s, scalar or [d_s].
    mask: optional [C] bool; masked-out slots give 0.
    center: the point subtracted before the distances (default: the masked centroid of
      `dict_states`).

  Returns:
    [N, C] kernel values.
  """
  if center is None:
    center = masked_mean(dict_states, mask)
  return _masked(gaussian_kernel_matrix(states, dict_states, state_bandwidth, center=center), mask, axis=1)


def action_kernel_table(
    dict_actions: ArrayLike,
    action_table: ArrayLike,
    action_bandwidth: ArrayLike,
    *,
    mask: ArrayLike | None = None,
) -> jax.Array:
  """K_a[c, a] = k_a(ã_c, table_a): the action half of the factorised kernel, for every
  dictionary entry and every discrete action. Action encodings are O(1), so no centring.

  Args:
    dict_actions: [C, d_a] dictionary action encodings.
    action_table: [A, d_a] encoding of every action.
    action_bandwidth: ρ_a, scalar or [d_a].
    mask: optional [C] bool; masked-out slots give 0.

  Returns:
    [C, A] kernel values.
  """
  return _masked(gaussian_kernel_matrix(dict_actions, action_table, action_bandwidth), mask, axis=0)


def preferences_from_rows(state_rows: jax.Array, action_weights: jax.Array, offset=0.0, *,
                          precision=HIGHEST) -> jax.Array:
  """Ψ̂[n, a] = b + Σ_c K_s[n, c]·α_c·K_a[c, a] (eq. 5.3 factorised) as one matmul.

  Args:
    state_rows: [N, C] K_s (`state_kernel_rows`).
    action_weights: [C, A] α_c·K_a[c, a], cached by the kernel learners once per iteration.
    offset: the prior b added to every value.
    precision: matmul precision.

  Returns:
    [N, A] preferences. Cost O(N·C·A), never an [N, A, C] tensor.
  """
  return jnp.matmul(state_rows, action_weights, precision=precision) + offset


def factorized_features_batch(
    dict_states: ArrayLike,
    dict_actions: ArrayLike,
    states: ArrayLike,
    actions: ArrayLike,
    state_bandwidth: ArrayLike,
    action_bandwidth: ArrayLike,
    *,
    mask: ArrayLike | None = None,
) -> jax.Array:
  """Feature matrix Φ[n, c] = k([s_n, a_n], x̃_c) = k_s(s_n, s̃_c)·k_a(a_n, ã_c).

  The rows k(x_n) of eq. (5.3) against a dictionary of C points x̃_c = [s̃_c, ã_c], via the
  state×action factorisation (two [N, C] kernel matrices and a product).

  Args:
    dict_states: [C, d_s] dictionary states s̃_c.
    dict_actions: [C, d_a] dictionary action encodings ã_c.
    states: [N, d_s] query states.
    actions: [N, d_a] query action encodings (rows of the action table).
    state_bandwidth: ρ_s, scalar or [d_s].
    action_bandwidth: ρ_a, scalar or [d_a].
    mask: optional [C] bool; masked-out slots give feature 0.

  Returns:
    [N, C] features.
  """
  k_s = state_kernel_rows(states, dict_states, state_bandwidth, mask=mask)
  k_a = _masked(gaussian_kernel_matrix(actions, dict_actions, action_bandwidth), mask, axis=1)
  return k_s * k_a


def factorized_features(
    dict_states: ArrayLike,
    dict_actions: ArrayLike,
    state: ArrayLike,
    action: ArrayLike,
    state_bandwidth: ArrayLike,
    action_bandwidth: ArrayLike,
    *,
    mask: ArrayLike | None = None,
) -> jax.Array:
  """k(x) of eq. (5.3) for one x = [s, a]: [C] features k_s(s, s̃_c)·k_a(a, ã_c).

  Args:
    dict_states: [C, d_s].
    dict_actions: [C, d_a].
    state: [d_s].
    action: [d_a] action encoding.
    state_bandwidth: ρ_s, scalar or [d_s].
    action_bandwidth: ρ_a, scalar or [d_a].
    mask: optional [C] bool; masked-out slots give 0.

  Returns:
    [C] features.
  """
  state = jnp.asarray(state)
  action = jnp.asarray(action)
  return factorized_features_batch(
      dict_states, dict_actions, state[None, :], action[None, :], state_bandwidth,
      action_bandwidth, mask=mask)[0]


def factorized_preferences_batch(
    dict_states: ArrayLike,
    dict_actions: ArrayLike,
    weights: ArrayLike,
    states: ArrayLike,
    action_table: ArrayLike,
    state_bandwidth: ArrayLike,
    action_bandwidth: ArrayLike,
    *,
    mask: ArrayLike | None = None,
    precision=HIGHEST,
) -> jax.Array:
  """Ψ̂(s_n, a) = k([s_n, a])ᵀ α (eq. 5.3) for N states and every action, as two matmuls.

    Ψ̂[n, a] = Σ_c α_c k_s(s_n, s̃_c) k_a(ã_c, table_a)
            = (k_s(S, D_s) @ (α ⊙ k_a(D_a, table)))[n, a]

  with k_s(S, D_s) [N, C] and k_a(D_a, table) [C, A]: cost O(NC(d_s + A) + CA·d_a), never
  an [N, A, C] or [A, C, d] tensor.

  Args:
    dict_states: [C, d_s] dictionary states.
    dict_actions: [C, d_a] dictionary action encodings.
    weights: [C] dual weights α.
    states: [N, d_s] query states.
    action_table: [A, d_a] encoding of every discrete action.
    state_bandwidth: ρ_s, scalar or [d_s].
    action_bandwidth: ρ_a, scalar or [d_a].
    mask: optional [C] bool; masked-out slots are ignored (their weight, state and action
      rows never reach the result, even if inf/NaN).
    precision: matmul precision of the product with the weights (default HIGHEST).

  Returns:
    [N, A] action preferences.
  """
  w = _masked(jnp.asarray(weights), mask, axis=0)
  k_s = state_kernel_rows(states, dict_states, state_bandwidth, mask=mask)
  k_a = action_kernel_table(dict_actions, action_table, action_bandwidth, mask=mask)
  return preferences_from_rows(k_s, w[:, None] * k_a, precision=precision)


def factorized_preferences(
    dict_states: ArrayLike,
    dict_actions: ArrayLike,
    weights: ArrayLike,
    state: ArrayLike,
    action_table: ArrayLike,
    state_bandwidth: ArrayLike,
    action_bandwidth: ArrayLike,
    *,
    mask: ArrayLike | None = None,
    precision=HIGHEST,
) -> jax.Array:
  """Ψ̂(s, ·) of eq. (5.3) for one state and every action: (k_s(s, D_s) ⊙ α) @ k_a(D_a, table).

  Args:
    dict_states: [C, d_s] dictionary states.
    dict_actions: [C, d_a] dictionary action encodings.
    weights: [C] dual weights α.
    state: [d_s] query state.
    action_table: [A, d_a] encoding of every discrete action.
    state_bandwidth: ρ_s, scalar or [d_s].
    action_bandwidth: ρ_a, scalar or [d_a].
    mask: optional [C] bool; masked-out slots are ignored.
    precision: matmul precision of the product with the weights (default HIGHEST).

  Returns:
    [A] action preferences.
  """
  state = jnp.asarray(state)
  return factorized_preferences_batch(
      dict_states, dict_actions, weights, state[None, :], action_table, state_bandwidth,
      action_bandwidth, mask=mask, precision=precision)[0]
