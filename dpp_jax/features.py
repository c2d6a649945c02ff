"""Product-grid Gaussian RBF features over state–action space (thesis eqs. 3.18, 4.4, 4.5).

Conventions:
  - A state–action point is x = [s, a_enc]: s = obs / ``obs_scale`` ([d_s], the scaled
    observation, as for the kernels) and a_enc = ``action_table[a]`` ([d_a]) of the discrete
    action a. Both come from the `EnvSpec`; an `RBFGrid` copies them, so the features of a
    sample are a function of (obs, action index) alone.
  - The RBF of eq. (4.4) (eq. 3.18 with ξ for ρ), with one width per grid axis,

      φ_m(x) = exp(−Σ_axes ‖x_axis − c_{axis, m_axis}‖² / ξ_axis²)
             = Π_axes exp(−‖x_axis − c_{axis, m_axis}‖² / ξ_axis²),

    no normalising constant and no factor 2 (the thesis writes ‖x − c‖²/ξ²), so φ_m(c_m) = 1.
    The thesis's widths are ξ = 0.5 on each state dimension and ξ = 0.2 on the actions
    (§4.2.1–4.2.2), on coordinates it does not spell out; here they are the coordinates
    above: radians for the reacher (obs_scale 1) and its increments in units of 0.0875 rad
    (action_table rows in {−1, 0, 1}), which makes neighbouring actions' features nearly
    orthogonal (e^{−1/0.04} ≈ 1e-11) as in the thesis's counts of one RBF per action value.
  - The grid is a product of axes: one 1-D axis per state dimension (centres
    ``state_centers[d]``, width ``state_widths[d]``), then the action axes. With
    ``action_mode="per_dim"`` there is one action axis per action-table column, centred at
    that column's distinct values (the thesis's 9×9×3×3 grid for two joints, 3^n for the
    reacher's 3^n actions); with ``"per_action"`` one axis whose centres are the table's
    distinct rows (the thesis's 9^n·(4n+1) count of §5.2.2). The flat index m of a centre is
    the C-order (row-major) index over the axes, state axes first; M = Π_axes G_axis.
  - Functions take ONE observation [d_s] and one action index (int32 scalar) and callers
    vmap, except the sample-space Gram functions, which take [N, d_s] / [N] batches and
    return [N, K] matrices.
  - Separability: φ(s, a) = φ_s(s) ⊗ φ_a(a) and each factor is an outer product of 1-D axis
    vectors, so
      * φ(x)ᵀφ(y) = Π_axes Σ_j φ_axis,j(x) φ_axis,j(y) (`sample_gram`): the exact feature
        inner product for any grid size in O(Σ_axes G_axis) per pair, never forming φ;
        the dual (Woodbury) learners of `dpp_jax.learners.linear` rest on it;
      * Ψ(s, ·) = Φ(s, ·)θ for all actions is a sequence of axis contractions of θ
        reshaped to the grid (`contract`), O(M) per state instead of O(A·M·d);
      * the P nearest centres of a point (eq. 4.5, `nearest_centers`) follow from the
        nearest few centres of each axis (an exact best-first merge), never from distances
        to all M centres.
  - Action-axis values depend on the action index only: they are static NumPy tables
    ([A, G_axis]) built once per grid and cast to the input dtype.
  - Flat indices are int32: functions that return or take them require M < 2^31 (the
    thesis's largest LUDPP grid is 3^12 = 531441). `contract` needs θ ∈ R^M in memory;
    the Gram functions have no limit on M at all (9^10·41 centres is fine).
  - The Gram of a batch is a `lax.scan` over the state axes of one [N, G]·[G, K] matmul
    each, on the stacked axis features [d_s, N, G_max] (`state_axis_feature_stack`, zero
    padded to the largest axis): a small program and no [d_s, N, K] tensor. A fixed sample
    set can cache its stack and call `axis_gram_product` directly.

Numerics: axis inner products are matmuls at ``Precision.HIGHEST`` (Gram matrices feed
ridge and LSTD solves; see `dpp_jax.solvers`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Literal, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from dpp_jax.env import EnvSpec
from dpp_jax.hparams import check_positive_int

HIGHEST = jax.lax.Precision.HIGHEST
ActionMode = Literal["per_dim", "per_action"]
Metric = Literal["feature", "euclidean"]
_MAX_FLAT = 2**31 - 1
_MAX_DENSE_ACTION = 2**26  # entries of the static [A, M_a] action feature table


def _floats(values) -> tuple[float, ...]:
  return tuple(float(v) for v in np.asarray(values, dtype=np.float64).ravel())


@dataclasses.dataclass(frozen=True)
class RBFGrid:
  """A static product grid of Gaussian RBFs over x = [obs / obs_scale, action_table[a]].

  Hashable by value (tuples only), so it can sit in a learner's frozen config.

  Attributes:
    obs_scale: [d_s] the observation scale (from the spec).
    action_table: [A][d_a] the action encoding (from the spec).
    state_centers: [d_s] tuples of G_d centres in scaled units, one per state dimension.
    state_widths: [d_s] widths ξ_d > 0.
    action_columns: per action axis, the action-table columns it reads.
    action_centers: per action axis, its G centres, each a point over its columns.
    action_widths: per action axis, its width ξ > 0.
  """

  obs_scale: tuple[float, ...]
  action_table: tuple[tuple[float, ...], ...]
  state_centers: tuple[tuple[float, ...], ...]
  state_widths: tuple[float, ...]
  action_columns: tuple[tuple[int, ...], ...]
  action_centers: tuple[tuple[tuple[float, ...], ...], ...]
  action_widths: tuple[float, ...]

  def __post_init__(self):
    d_s = len(self.obs_scale)
    if len(self.state_centers) != d_s or len(self.state_widths) != d_s:
      raise ValueError(f"state_centers and state_widths need one entry per state dimension ({d_s})")
    if any(len(c) < 1 for c in self.state_centers):
      raise ValueError("every state axis needs at least one centre")
    for name, widths in (("state_widths", self.state_widths), ("action_widths", self.action_widths)):
      if not all(w > 0 and math.isfinite(w) for w in widths):
        raise ValueError(f"{name} must be finite and > 0, got {widths}")
    n_axes = len(self.action_columns)
    if len(self.action_centers) != n_axes or len(self.action_widths) != n_axes:
      raise ValueError("action_columns, action_centers and action_widths need one entry per action axis")
    d_a = len(self.action_table[0])
    for cols, centers in zip(self.action_columns, self.action_centers):
      if not cols or any(not 0 <= c < d_a for c in cols):
        raise ValueError(f"action axis columns must lie in [0, {d_a}), got {cols}")
      if len(centers) < 1 or any(len(c) != len(cols) for c in centers):
        raise ValueError(f"action axis centres must be points over columns {cols}")

  # Shapes -------------------------------------------------------------------------------

  @property
  def obs_size(self) -> int:
    return len(self.obs_scale)

  @property
  def num_actions(self) -> int:
    return len(self.action_table)

  @property
  def state_shape(self) -> tuple[int, ...]:
    return tuple(len(c) for c in self.state_centers)

  @property
  def action_shape(self) -> tuple[int, ...]:
    return tuple(len(c) for c in self.action_centers)

  @property
  def shape(self) -> tuple[int, ...]:
    """Centres per axis, state axes first; the grid is C-ordered over these."""
    return self.state_shape + self.action_shape

  @property
  def size(self) -> int:
    """M, the number of RBFs (a Python int; may exceed 2^31)."""
    return math.prod(self.shape)

  @property
  def num_state_features(self) -> int:
    return math.prod(self.state_shape)

  @property
  def num_action_features(self) -> int:
    return math.prod(self.action_shape)

  @property
  def strides(self) -> tuple[int, ...]:
    """C-order strides of the flat index over `shape`."""
    out, acc = [], 1
    for g in reversed(self.shape):
      out.append(acc)
      acc *= g
    return tuple(reversed(out))

  def check_flat_indexable(self) -> None:
    if self.size > _MAX_FLAT:
      raise ValueError(f"grid size M={self.size} is out of range for int32 flat indices: allowed M < 2^31")

  def check_spec(self, spec: EnvSpec) -> None:
    """Raises ValueError if the grid was built for another observation scale or action table."""
    same = (np.array_equal(np.asarray(self.obs_scale), spec.obs_scale)
            and np.array_equal(np.asarray(self.action_table), spec.action_table))
    if not same:
      raise ValueError(f"grid does not match spec {spec.name!r}: build it with rbf_grid(spec, ...)")


def _action_axes(table: np.ndarray, action_mode: str):
  """(columns, centres) of the grid's action axes: one per table column at its distinct
  values (``"per_dim"``), or one axis with a centre per distinct row (``"per_action"``)."""
  if action_mode == "per_dim":
    columns = tuple((j,) for j in range(table.shape[1]))
    return columns, tuple(tuple((float(v),) for v in np.unique(table[:, j])) for j in range(table.shape[1]))
  if action_mode == "per_action":
    return (tuple(range(table.shape[1])),), (tuple(_floats(row) for row in np.unique(table, axis=0)),)
  raise ValueError(f"action_mode must be 'per_dim' or 'per_action', got {action_mode!r}")


def rbf_grid(
    spec: EnvSpec,
    *,
    low: ArrayLike | None = None,
    high: ArrayLike | None = None,
    per_state_dim: int | Sequence[int] = 9,
    state_width: ArrayLike = 0.5,
    action_width: float = 0.2,
    action_mode: ActionMode = "per_dim",
) -> RBFGrid:
  """An evenly spaced RBF grid for an environment (thesis §3.3, §4.2.1–4.2.2, §5.2.2).

  Args:
    spec: the environment spec (observation scale, action table).
    low, high: [d_s] or scalar bounds of the state grid IN OBSERVATION UNITS (e.g. ±π/2
      for the reacher's joints, θ ∈ [−π, π], θ̇ ∈ [−3π, 3π] for the pendulum); the centres
      are `np.linspace(low, high, G)` divided by ``obs_scale``. Default: the spec's
      ``obs_low`` / ``obs_high``.
    per_state_dim: G centres per state dimension (int or [d_s]); thesis: 9 (reacher),
      20 (pendulum, §4.2.1), 11 (§3.3).
    state_width: ξ on each state dimension, in scaled units (thesis 0.5; scalar or [d_s]).
    action_width: ξ on each action axis (thesis 0.2).
    action_mode: ``"per_dim"``: one axis per action-table column, centres at its distinct
      values; ``"per_action"``: one axis with a centre at each distinct table row.

  Returns:
    The `RBFGrid`.
  """
  d_s = spec.obs_size
  if low is None or high is None:
    if spec.obs_low is None:
      raise ValueError(f"env {spec.name!r} declares no obs_low/obs_high: pass low= and high= to rbf_grid")
    low = spec.obs_low if low is None else low
    high = spec.obs_high if high is None else high
  counts = np.asarray(per_state_dim)
  if counts.ndim > 1 or (counts.ndim == 1 and counts.shape[0] != d_s):
    raise ValueError(f"per_state_dim must be an int or one int per state dimension ({d_s}), got {per_state_dim!r}")
  counts = np.broadcast_to(counts, (d_s,))
  for g in counts:
    check_positive_int("per_state_dim", g)  # no int(g) first: 9.5 or True must not pass as 9 or 1
  lo = np.broadcast_to(np.asarray(low, np.float64), (d_s,))
  hi = np.broadcast_to(np.asarray(high, np.float64), (d_s,))
  if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi >= lo)):
    raise ValueError(f"low and high must be finite with high >= low, got low={lo}, high={hi}")
  widths = np.broadcast_to(np.asarray(state_width, np.float64), (d_s,))
  state_centers = tuple(
    _floats(np.linspace(lo[d], hi[d], int(counts[d])) / spec.obs_scale[d]) for d in range(d_s))
  table = spec.action_table
  columns, centers = _action_axes(table, action_mode)
  return RBFGrid(
    obs_scale=_floats(spec.obs_scale),
    action_table=tuple(_floats(row) for row in table),
    state_centers=state_centers,
    state_widths=_floats(widths),
    action_columns=columns,
    action_centers=centers,
    action_widths=tuple(float(action_width) for _ in columns),
  )


def default_grid(spec: EnvSpec, per_state_dim: int | Sequence[int] = 9, **kwargs) -> RBFGrid:
  """`rbf_grid` over the spec's observation bounds, thesis widths. Action axes: one per
  action-table column when the table is a product set (the reacher's 3^n joint moves,
  the pendulum's torques), else one centre per action (the 4n+1 single-joint set of
  §5.2.2, whose 9^n·(4n+1) RBF count the thesis quotes)."""
  table = spec.action_table
  product = int(np.prod([np.unique(table[:, j]).size for j in range(table.shape[1])]))
  kwargs.setdefault("action_mode", "per_dim" if product == table.shape[0] else "per_action")
  return rbf_grid(spec, per_state_dim=per_state_dim, **kwargs)


# Static NumPy tables of the action axes -------------------------------------------------


@functools.lru_cache(maxsize=64)
def _action_tables(grid: RBFGrid) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]]:
  """Per action axis: squared distances ‖a_enc − c‖² and RBF values, each [A, G_axis]."""
  table = np.asarray(grid.action_table, np.float64)
  dists, values = [], []
  for cols, centers, width in zip(grid.action_columns, grid.action_centers, grid.action_widths):
    c = np.asarray(centers, np.float64)  # [G, k]
    sq = ((table[:, None, list(cols)] - c[None, :, :]) ** 2).sum(-1)
    dists.append(sq)
    values.append(np.exp(-sq / width**2))
  return tuple(dists), tuple(values)


@functools.lru_cache(maxsize=64)
def _dense_action_table(grid: RBFGrid) -> np.ndarray:
  """[A, M_a] the action factor φ_a(a) of every action (outer product over action axes)."""
  if grid.num_actions * grid.num_action_features > _MAX_DENSE_ACTION:
    raise ValueError(
      f"the action factor table would hold A·M_a = {grid.num_actions * grid.num_action_features} "
      f"entries: allowed <= {_MAX_DENSE_ACTION}")
  _, values = _action_tables(grid)
  out = np.ones((grid.num_actions, 1))
  for v in values:
    out = (out[:, :, None] * v[:, None, :]).reshape(grid.num_actions, -1)
  return out


def action_axis_features(grid: RBFGrid, dtype) -> tuple[jax.Array, ...]:
  """Per action axis, [A, G_axis] RBF values of every action."""
  return tuple(jnp.asarray(v, dtype) for v in _action_tables(grid)[1])


# One point --------------------------------------------------------------------------------


def _scaled(grid: RBFGrid, obs: jax.Array) -> jax.Array:
  return obs / jnp.asarray(grid.obs_scale, obs.dtype)


def state_axis_sqdist(grid: RBFGrid, obs: ArrayLike) -> tuple[jax.Array, ...]:
  """Per state axis d, [G_d] squared distances (s_d − c_{d,j})² of one observation."""
  obs = jnp.asarray(obs)
  s = _scaled(grid, obs)
  return tuple((s[d] - jnp.asarray(c, obs.dtype)) ** 2 for d, c in enumerate(grid.state_centers))


def state_axis_features(grid: RBFGrid, obs: ArrayLike) -> tuple[jax.Array, ...]:
  """Per state axis d, [G_d] values exp(−(s_d − c_{d,j})²/ξ_d²) of one observation [d_s]."""
  sq = state_axis_sqdist(grid, obs)
  return tuple(jnp.exp(-q / w**2) for q, w in zip(sq, grid.state_widths))


def _outer_flat(vectors: Sequence[jax.Array]) -> jax.Array:
  out = vectors[0]
  for v in vectors[1:]:
    out = (out[:, None] * v[None, :]).reshape(-1)
  return out


def state_features(grid: RBFGrid, obs: ArrayLike) -> jax.Array:
  """[M_s] the state factor φ_s(s) (outer product of the state axes, C order)."""
  return _outer_flat(state_axis_features(grid, obs))


def dense_features_all_actions(grid: RBFGrid, obs: ArrayLike) -> jax.Array:
  """[A, M] φ(s, a) for every action, dense (small grids only: A·M values)."""
  phi_s = state_features(grid, obs)
  phi_a = jnp.asarray(_dense_action_table(grid), phi_s.dtype)
  return (phi_s[None, :, None] * phi_a[:, None, :]).reshape(grid.num_actions, -1)


def dense_features(grid: RBFGrid, obs: ArrayLike, action: ArrayLike) -> jax.Array:
  """[M] φ(s, a) of one state–action pair (eq. 4.4), dense (small grids only)."""
  phi_s = state_features(grid, obs)
  phi_a = jnp.asarray(_dense_action_table(grid), phi_s.dtype)[action]
  return (phi_s[:, None] * phi_a[None, :]).reshape(-1)


def unravel(grid: RBFGrid, flat: ArrayLike) -> tuple[jax.Array, ...]:
  """Per axis, the centre index of flat index ``flat`` (any shape, int32)."""
  grid.check_flat_indexable()
  flat = jnp.asarray(flat, jnp.int32)
  return tuple((flat // stride) % g for stride, g in zip(grid.strides, grid.shape))


def features_at(grid: RBFGrid, obs: ArrayLike, action: ArrayLike, indices: ArrayLike) -> jax.Array:
  """[P] φ_m(s, a) of one state–action pair at the flat centre indices ``indices`` [P]."""
  phi = state_features_at(grid, obs, indices)
  axis_index = unravel(grid, indices)
  for j, table in enumerate(action_axis_features(grid, phi.dtype)):
    phi = phi * table[action, axis_index[grid.obs_size + j]]
  return phi


def state_features_at(grid: RBFGrid, obs: ArrayLike, indices: ArrayLike) -> jax.Array:
  """[P] the state factor φ_s,m(s) of one observation at the flat centre indices [P]."""
  axis_index = unravel(grid, indices)
  values = state_axis_features(grid, obs)
  phi_s = values[0][axis_index[0]]
  for d in range(1, grid.obs_size):
    phi_s = phi_s * values[d][axis_index[d]]
  return phi_s


def action_features_at(grid: RBFGrid, indices: ArrayLike, dtype) -> jax.Array:
  """[A, P] the action factor φ_a,m(a) of every action at the flat centre indices [P]."""
  axis_index = unravel(grid, indices)
  phi = jnp.ones((grid.num_actions,) + jnp.shape(indices), dtype)
  for j, table in enumerate(action_axis_features(grid, dtype)):
    phi = phi * table[:, axis_index[grid.obs_size + j]]
  return phi


def features_at_all_actions(grid: RBFGrid, obs: ArrayLike, indices: ArrayLike) -> jax.Array:
  """[A, P] φ_m(s, a) of one state for every action, at the flat centre indices [P].

  φ_m(s, a) = φ_s,m(s)·φ_a,m(a): the state factor is gathered once per index, the action
  factor from the static axis tables. Cost O(P·(d_s + A·n_action_axes)).
  """
  phi_s = state_features_at(grid, obs, indices)
  return action_features_at(grid, indices, phi_s.dtype) * phi_s[None, :]


def contract(grid: RBFGrid, theta: ArrayLike, obs: ArrayLike) -> jax.Array:
  """[A] Ψ(s, a) = φ(s, a)ᵀθ for every action, by axis contractions (no dense features).

  θ ([M]) is reshaped to the grid and each state axis is contracted with its 1-D feature
  vector in turn (O(M) in all); the remaining [M_a] action block is multiplied by the
  static [A, M_a] action factor table.
  """
  theta = jnp.asarray(theta)
  t = theta.reshape(grid.shape)
  for v in state_axis_features(grid, obs):
    t = jnp.tensordot(v.astype(theta.dtype), t, axes=(0, 0), precision=HIGHEST)
  phi_a = jnp.asarray(_dense_action_table(grid), theta.dtype)
  return jnp.matmul(phi_a, t.reshape(-1), precision=HIGHEST)


def _action_sqdist(grid: RBFGrid, action: ArrayLike, dtype) -> tuple[jax.Array, ...]:
  return tuple(jnp.asarray(d, dtype)[action] for d in _action_tables(grid)[0])


def nearest_centers(
    grid: RBFGrid,
    obs: ArrayLike,
    action: ArrayLike,
    num: int,
    *,
    metric: Metric = "feature",
) -> tuple[jax.Array, jax.Array]:
  """The ``num`` grid centres nearest to one state–action point: NNS of eq. (4.5).

  The distance is a sum over the grid's axes, D(x, c_m) = Σ_axes w_axis·‖x_axis −
  c_{axis, m_axis}‖², with w = 1/ξ² (``metric="feature"``: nearest = largest φ_m(x),
  since φ_m(x) = exp(−D)) or w = 1 (``"euclidean"``: the thesis's "closer Euclidean
  distance" in x). The P smallest sums over the product grid are found exactly from the
  axes: a centre among the P nearest has, on every axis, one of that axis's P nearest
  centres, and its partial sum over the first axes is among the P smallest partial sums
  (any better partial sum gives a better full sum with the same remaining indices). So
  the axes are merged one at a time, keeping the P best of (P × min(G, P)) partial
  sums: O(n_axes · P · min(G, P)) work, never M. Ties are broken by `lax.top_k`'s order.

  Args:
    obs: [d_s] observation; action: int32 scalar action index.
    num: P_NNS ≥ 1 (static), at most M.

  Returns:
    (indices [num] int32 flat centre indices, nearest first; distances [num] D(x, c)).
  """
  check_positive_int("num", num, maximum=grid.size)
  grid.check_flat_indexable()
  obs = jnp.asarray(obs)
  dtype = obs.dtype
  if metric == "feature":
    weights = grid.state_widths + grid.action_widths
    weights = tuple(1.0 / w**2 for w in weights)
  elif metric == "euclidean":
    weights = (1.0,) * len(grid.shape)
  else:
    raise ValueError(f"metric must be 'feature' or 'euclidean', got {metric!r}")
  axis_sq = state_axis_sqdist(grid, obs) + _action_sqdist(grid, action, dtype)
  cost = jnp.zeros((1,), dtype)
  flat = jnp.zeros((1,), jnp.int32)
  for sq, w, stride in zip(axis_sq, weights, grid.strides):
    k = min(sq.shape[0], num)
    neg, idx = jax.lax.top_k(-w * sq, k)  # this axis's k nearest centres
    cand = (cost[:, None] - neg[None, :]).reshape(-1)
    cand_flat = (flat[:, None] + idx[None, :].astype(jnp.int32) * jnp.int32(stride)).reshape(-1)
    keep = min(num, cand.shape[0])
    neg_best, pos = jax.lax.top_k(-cand, keep)
    cost, flat = -neg_best, cand_flat[pos]
  return flat, cost


# Sample space: Gram matrices without features --------------------------------------------


@functools.lru_cache(maxsize=64)
def _padded_state_centers(grid: RBFGrid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Centres [d_s, G_max] (padded), mask [d_s, G_max] and 1/ξ² [d_s] of the state axes."""
  g_max = max(grid.state_shape)
  centers = np.zeros((grid.obs_size, g_max))
  mask = np.zeros((grid.obs_size, g_max))
  for d, c in enumerate(grid.state_centers):
    centers[d, :len(c)] = c
    mask[d, :len(c)] = 1.0
  return centers, mask, 1.0 / np.asarray(grid.state_widths) ** 2


def state_axis_feature_stack(grid: RBFGrid, obs: ArrayLike) -> jax.Array:
  """[d_s, N, G_max] state-axis feature values of a batch [N, d_s] (0 on padding).

  Cache it for a fixed sample set: `axis_gram_product` of two stacks is `state_gram`.
  """
  obs = jnp.asarray(obs)
  centers, mask, inv_w2 = (jnp.asarray(x, obs.dtype) for x in _padded_state_centers(grid))
  s = (obs / jnp.asarray(grid.obs_scale, obs.dtype)[None, :]).T  # [d_s, N]
  sq = (s[:, :, None] - centers[:, None, :]) ** 2
  return jnp.exp(-sq * inv_w2[:, None, None]) * mask[:, None, :]


def axis_gram_product(fx: jax.Array, fy: jax.Array) -> jax.Array:
  """Π_axes fx[axis] @ fy[axis]ᵀ for stacked [n_axes, N, G] and [n_axes, K, G], as a scan
  over the axes (one [N, K] carry: no [n_axes, N, K] tensor, a small program)."""

  def body(acc, xy):
    return acc * jnp.matmul(xy[0], xy[1].T, precision=HIGHEST), None

  ones = jnp.ones((fx.shape[1], fy.shape[1]), fx.dtype)
  return jax.lax.scan(body, ones, (fx, fy))[0]


def state_gram(grid: RBFGrid, obs_x: ArrayLike, obs_y: ArrayLike) -> jax.Array:
  """[N, K] φ_s(s_n)ᵀφ_s(s'_k) = Π_d Σ_j φ_dj(s_n)φ_dj(s'_k), exact for any grid size."""
  return axis_gram_product(state_axis_feature_stack(grid, obs_x), state_axis_feature_stack(grid, obs_y))


@functools.lru_cache(maxsize=64)
def _padded_action_tables(grid: RBFGrid) -> np.ndarray:
  """[n_action_axes, A, G_max] action-axis feature values (0 on padding)."""
  _, values = _action_tables(grid)
  g_max = max(v.shape[1] for v in values)
  return np.stack([np.pad(v, ((0, 0), (0, g_max - v.shape[1]))) for v in values])


def action_gram(grid: RBFGrid, act_x: ArrayLike, act_y: ArrayLike, dtype) -> jax.Array:
  """[N, K] φ_a(a_n)ᵀφ_a(a'_k) = Π_axes Σ_j φ_j(a_n)φ_j(a'_k), for action indices [N], [K]."""
  tables = jnp.asarray(_padded_action_tables(grid), dtype)
  act_x = jnp.asarray(act_x, jnp.int32)
  act_y = jnp.asarray(act_y, jnp.int32)
  return axis_gram_product(tables[:, act_x], tables[:, act_y])


def action_gram_all(grid: RBFGrid, act_y: ArrayLike, dtype) -> jax.Array:
  """[A, K] φ_a(a)ᵀφ_a(a'_k) for every action a (rows) and sample action a'_k."""
  return action_gram(grid, jnp.arange(grid.num_actions, dtype=jnp.int32), act_y, dtype)


def sample_gram(grid: RBFGrid, obs_x, act_x, obs_y, act_y) -> jax.Array:
  """[N, K] the exact feature inner products φ(x_n)ᵀφ(y_k) between two sample sets.

  φ(x)ᵀφ(y) = Π_axes Σ_j φ_axis,j(x)φ_axis,j(y) (separability of the product grid),
  O(N·K·Σ_axes G_axis) for any number M of RBFs (531441, or 9^10·41).

  Args:
    obs_x: [N, d_s], act_x: [N] int; obs_y: [K, d_s], act_y: [K] int.
  """
  k_s = state_gram(grid, obs_x, obs_y)
  return k_s * action_gram(grid, act_x, act_y, k_s.dtype)
