"""The masked kernel dictionary and ALD insertion (eq. 5.8) against float64 NumPy references.

Insertion compiles once per (capacity, M, dtype): the tests share one jitted `insert` and a
few shapes so that the file stays fast.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpp_jax import dictionary as kd
from dpp_jax import kernels

DIM = 4
RHO = np.array([1.0, 1.2, 1.1, 1.3])
TOL = 0.05
M = 120  # candidates per call
CAPACITY = 96
insert = jax.jit(kd.dictionary_insert)


def np_kernel(x, y, rho):
  """Direct float64 k(x_n, y_m) = exp(−Σ_d (x_nd − y_md)²/ρ_d²) (eq. 3.18)."""
  x = np.asarray(x, np.float64)
  y = np.asarray(y, np.float64)
  rho = np.broadcast_to(np.asarray(rho, np.float64), (x.shape[1],))
  diff = (x[:, None, :] - y[None, :, :]) / rho
  return np.exp(-np.sum(diff * diff, axis=-1))


def np_delta(points, x, rho):
  """Eq. (5.8) directly: k(x, x) − k_Dᵀ K_DD⁻¹ k_D with np.linalg.solve (1 if D is empty)."""
  if len(points) == 0:
    return np.ones(len(x))
  k_dx = np_kernel(points, x, rho)
  return 1.0 - np.sum(k_dx * np.linalg.solve(np_kernel(points, points, rho), k_dx), axis=0)


def np_sequential_ald(candidates, valid, tol, rho, capacity):
  """Straightforward sequential ALD in float64, δ recomputed from scratch per candidate.

  Returns the selected points [N', d] and whether a candidate was refused for lack of room.
  """
  points = []
  full = False
  for x, ok in zip(np.asarray(candidates, np.float64), valid):
    if not ok:
      continue
    if not points:
      points.append(x)
    elif np_delta(np.array(points), x[None], rho)[0] > tol:
      if len(points) < capacity:
        points.append(x)
      else:
        full = True
  return np.array(points).reshape(-1, candidates.shape[1]), full


def _candidates(seed=0, m=M, dim=DIM, dtype=np.float64):
  return np.random.default_rng(seed).uniform(-1, 1, (m, dim)).astype(dtype)


def _all_valid():
  return np.ones(M, bool)


def _check_against_reference(d, ref_points, capacity, atol):
  size = int(d.size)
  assert size == len(ref_points)
  np.testing.assert_array_equal(d.mask, np.arange(capacity) < size)
  np.testing.assert_array_equal(d.points[:size], ref_points)  # bit-equal by construction: copies of the candidates
  chol = np.asarray(d.chol, np.float64)
  ref_chol = np.linalg.cholesky(np_kernel(ref_points, ref_points, RHO))
  np.testing.assert_allclose(chol[:size, :size], ref_chol, atol=atol)
  np.testing.assert_array_equal(chol[size:, size:], np.eye(capacity - size))
  np.testing.assert_array_equal(chol[:size, size:], 0)
  np.testing.assert_array_equal(chol[size:, :size], 0)


def test_init_shapes_and_capacity_error():
  d = kd.dictionary_init(5, 3)
  assert d.points.shape == (5, 3) and d.points.dtype == jnp.float32
  assert d.mask.shape == (5,) and d.mask.dtype == jnp.bool_ and not d.mask.any()
  assert d.size.shape == () and d.size.dtype == jnp.int32 and int(d.size) == 0
  np.testing.assert_array_equal(d.chol, np.eye(5))
  assert not bool(d.full)
  for bad in (0, -3):
    with pytest.raises(ValueError, match="capacity"):
      kd.dictionary_init(bad, 3)
  # Raised while tracing, before anything is compiled.
  with pytest.raises(ValueError, match="capacity"):
    jax.jit(kd.dictionary_init, static_argnums=(0, 1)).lower(0, 3)


def test_ald_scores_equal_direct_formula_float64(x64):
  x = _candidates()
  ref_points, _ = np_sequential_ald(x, _all_valid(), TOL, RHO, CAPACITY)
  d, _ = insert(kd.dictionary_init(CAPACITY, DIM, jnp.float64), x, _all_valid(), TOL, RHO)
  probe = _candidates(seed=1)
  delta = jax.jit(kd.ald_scores)(d, probe, RHO)
  assert delta.shape == (M,) and delta.dtype == jnp.float64
  np.testing.assert_allclose(delta, np_delta(ref_points, probe, RHO), atol=1e-10)
  empty = kd.dictionary_init(CAPACITY, DIM, jnp.float64)
  np.testing.assert_array_equal(jax.jit(kd.ald_scores)(empty, probe, RHO), np.ones(M))


def test_ald_scores_float32():
  x = _candidates(dtype=np.float32)
  d, _ = insert(kd.dictionary_init(CAPACITY, DIM), x, _all_valid(), TOL, RHO)
  probe = _candidates(seed=1, dtype=np.float32)
  delta = jax.jit(kd.ald_scores)(d, probe, RHO)
  assert delta.dtype == jnp.float32
  np.testing.assert_allclose(delta, np_delta(d.points[:int(d.size)], probe, RHO), atol=2e-5)


def test_insert_matches_sequential_numpy_ald_float64(x64):
  x = _candidates()
  valid = np.random.default_rng(3).uniform(size=M) > 0.2
  ref_points, ref_full = np_sequential_ald(x, valid, TOL, RHO, CAPACITY)
  assert 20 < len(ref_points) < CAPACITY and not ref_full
  d, n = insert(kd.dictionary_init(CAPACITY, DIM, jnp.float64), x, valid, TOL, RHO)
  assert n.dtype == jnp.int32 and int(n) == len(ref_points) and not bool(d.full)
  _check_against_reference(d, ref_points, CAPACITY, atol=1e-10)
  # Two calls on consecutive chunks give the same dictionary (processing is sequential).
  first = np.arange(M) < 50
  d2, n1 = insert(kd.dictionary_init(CAPACITY, DIM, jnp.float64), x, valid & first, TOL, RHO)
  d2, n2 = insert(d2, x, valid & ~first, TOL, RHO)
  assert int(n1) + int(n2) == len(ref_points)
  _check_against_reference(d2, ref_points, CAPACITY, atol=1e-10)


def test_insert_matches_sequential_numpy_ald_float32():
  x = _candidates(seed=4, dtype=np.float32)
  ref_points, _ = np_sequential_ald(x, _all_valid(), TOL, RHO, CAPACITY)
  d, _ = insert(kd.dictionary_init(CAPACITY, DIM), x, _all_valid(), TOL, RHO)
  assert d.points.dtype == jnp.float32
  _check_against_reference(d, ref_points.astype(np.float32), CAPACITY, atol=2e-5)


def test_empty_dictionary_takes_first_valid_candidate_whatever_tol():
  # Thesis §5.1.4 (an empty D takes the sample); Fig. 5.6: with TOL = 1 a single RBF.
  x = _candidates(dtype=np.float32)
  valid = np.arange(M) >= 3
  d, n = insert(kd.dictionary_init(CAPACITY, DIM), x, valid, 1.0, RHO)
  assert int(n) == 1 and int(d.size) == 1
  np.testing.assert_array_equal(d.points[0], x[3])
  d, n = insert(d, x, _all_valid(), 1.0, RHO)
  assert int(n) == 0 and int(d.size) == 1


def test_repeated_points_are_not_added_again():
  x = np.repeat(_candidates(seed=5, m=M // 4, dtype=np.float32), 4, axis=0)
  ref_points, _ = np_sequential_ald(x, _all_valid(), 1e-3, RHO, CAPACITY)
  d, n = insert(kd.dictionary_init(CAPACITY, DIM), x, _all_valid(), 1e-3, RHO)
  assert int(n) == len(ref_points) <= M // 4
  np.testing.assert_array_equal(d.points[:int(n)], ref_points)


def test_full_dictionary_stops_and_overwrites_nothing(x64):
  x = _candidates()
  capacity = 5
  ref_points, ref_full = np_sequential_ald(x, _all_valid(), TOL, RHO, capacity)
  assert ref_full
  d, n = insert(kd.dictionary_init(capacity, DIM, jnp.float64), x, _all_valid(), TOL, RHO)
  assert int(n) == capacity and bool(d.full)
  _check_against_reference(d, ref_points, capacity, atol=1e-10)
  # More candidates change nothing, and `full` stays set.
  d2, n2 = insert(d, _candidates(seed=9), _all_valid(), TOL, RHO)
  assert int(n2) == 0 and bool(d2.full)
  for a, b in zip(d, d2):
    np.testing.assert_array_equal(a, b)
  # A partly filled dictionary keeps its earlier points and factor when it overflows.
  first = np.arange(M) < 4
  part, _ = insert(kd.dictionary_init(capacity, DIM, jnp.float64), x, first, TOL, RHO)
  k = int(part.size)
  assert 0 < k < capacity and not bool(part.full)
  grown, _ = insert(part, x, ~first, TOL, RHO)
  assert int(grown.size) == capacity and bool(grown.full)
  np.testing.assert_array_equal(grown.points[:k], part.points[:k])
  np.testing.assert_array_equal(grown.chol[:k, :k], part.chol[:k, :k])
  _check_against_reference(grown, ref_points, capacity, atol=1e-10)
  # Reaching the capacity with no candidate refused is not "full".
  exact = np.zeros(M, bool)
  exact[:int(np.flatnonzero(np.all(x == ref_points[-1], axis=1))[0]) + 1] = True
  refs_exact, full_exact = np_sequential_ald(x, exact, TOL, RHO, capacity)
  assert len(refs_exact) == capacity and not full_exact
  d3, _ = insert(kd.dictionary_init(capacity, DIM, jnp.float64), x, exact, TOL, RHO)
  assert int(d3.size) == capacity and not bool(d3.full)


def test_vmap_over_tol_gives_different_sizes_equal_to_separate_runs():
  x = _candidates(seed=6, dtype=np.float32)
  d0 = kd.dictionary_init(CAPACITY, DIM)
  tols = jnp.asarray([0.02, 0.3], jnp.float32)
  batch, n = jax.jit(jax.vmap(kd.dictionary_insert, (None, None, None, 0, None)))(
      d0, x, _all_valid(), tols, RHO)
  assert batch.points.shape == (2, CAPACITY, DIM)
  assert CAPACITY > int(batch.size[0]) > int(batch.size[1]) > 1
  for i in range(2):
    single, n_single = insert(d0, x, _all_valid(), tols[i], RHO)
    assert int(n[i]) == int(n_single) == int(single.size)
    np.testing.assert_array_equal(batch.points[i], single.points)
    np.testing.assert_array_equal(batch.mask[i], single.mask)
    np.testing.assert_allclose(batch.chol[i], single.chol, atol=1e-6)
    assert bool(batch.full[i]) == bool(single.full)
  # Nested vmaps (candidate sets × TOL) flatten into one batched loop with the same result.
  xs = np.stack([x, _candidates(seed=12, dtype=np.float32)])
  over_tol = jax.vmap(kd.dictionary_insert, (None, None, None, 0, None))
  nested, n2 = jax.jit(jax.vmap(over_tol, (None, 0, None, None, None)))(
      d0, xs, _all_valid(), tols, RHO)
  assert nested.chol.shape == (2, 2, CAPACITY, CAPACITY)
  for j in range(2):
    for i in range(2):
      single, n_single = insert(d0, xs[j], _all_valid(), tols[i], RHO)
      assert int(n2[j, i]) == int(n_single)
      np.testing.assert_array_equal(nested.points[j, i], single.points)
      np.testing.assert_allclose(nested.chol[j, i], single.chol, atol=1e-6)


def test_new_tol_or_bandwidth_does_not_retrace():
  traces = []

  def counted(d, x, valid, tol, rho):
    traces.append(None)
    return kd.dictionary_insert(d, x, valid, tol, rho)

  jitted = jax.jit(counted)
  x = _candidates(dtype=np.float32)
  d0 = kd.dictionary_init(CAPACITY, DIM)
  sizes = set()
  for tol, rho in ((0.05, RHO), (0.3, RHO), (0.05, 0.9 * RHO)):
    d, _ = jitted(d0, x, _all_valid(), jnp.float32(tol), jnp.asarray(rho, jnp.float32))
    sizes.add(int(d.size))
  assert len(traces) == 1 and len(sizes) > 1


def test_masked_slots_never_change_any_prediction():
  """Unused slots are ignored: garbage (even inf/NaN) in their points or weights is harmless."""
  rng = np.random.default_rng(7)
  d_s, d_a = 3, 1
  table = np.linspace(-1, 1, 5, dtype=np.float32)[:, None]
  states = rng.uniform(-1, 1, (M, d_s)).astype(np.float32)
  x = np.concatenate([states, table[rng.integers(0, 5, M)]], axis=1)
  d, _ = insert(kd.dictionary_init(CAPACITY, DIM), x, _all_valid(), TOL, RHO)
  size = int(d.size)
  assert 0 < size < CAPACITY
  junk = rng.normal(scale=100.0, size=d.points.shape).astype(np.float32)
  junk[-1] = np.inf
  junk[-2] = np.nan
  dirty = d._replace(points=jnp.where(d.mask[:, None], d.points, junk))
  weights = rng.normal(size=CAPACITY).astype(np.float32)
  clean_w = np.where(d.mask, weights, 0).astype(np.float32)
  dirty_w = np.where(d.mask, weights, np.nan).astype(np.float32)
  probe = _candidates(seed=8, dtype=np.float32)

  def same(fn):
    fn = jax.jit(fn)
    for u, v in zip(jax.tree.leaves(fn(d, clean_w)), jax.tree.leaves(fn(dirty, dirty_w))):
      np.testing.assert_array_equal(u, v)

  same(lambda q, w: kd.dictionary_features(q, probe[0], RHO))
  same(lambda q, w: kd.dictionary_features_batch(q, probe, RHO))
  same(lambda q, w: kd.dictionary_state_action_features(q, probe[:, :d_s], probe[:, d_s:], RHO))
  same(lambda q, w: kd.dictionary_preferences(q, w, states[0], table, RHO))
  same(lambda q, w: kd.dictionary_preferences_batch(q, w, states, table, RHO))
  same(lambda q, w: kd.ald_scores(q, probe, RHO))
  same(lambda q, w: kd.solve_kdd(q, jnp.where(q.mask, 1.0, w)))
  same(lambda q, w: kd.dictionary_gram(q, RHO))
  same(lambda q, w: kd.dictionary_insert(q, probe, _all_valid(), 0.01, RHO)[0].chol)
  grown_clean, n_clean = insert(d, probe, _all_valid(), 0.01, RHO)
  grown_dirty, n_dirty = insert(dirty, probe, _all_valid(), 0.01, RHO)
  assert int(n_clean) == int(n_dirty) > 0
  size2 = int(grown_clean.size)
  np.testing.assert_array_equal(grown_clean.points[:size2], grown_dirty.points[:size2])
  np.testing.assert_array_equal(grown_clean.chol, grown_dirty.chol)
  feats = np.asarray(jax.jit(kd.dictionary_features_batch)(dirty, probe, RHO))
  assert np.all(feats[:, size:] == 0)


def test_helpers_match_numpy_float64(x64):
  rng = np.random.default_rng(8)
  x = _candidates(seed=10)
  d, _ = insert(kd.dictionary_init(CAPACITY, DIM, jnp.float64), x, _all_valid(), TOL, RHO)
  size = int(d.size)
  pts = np.asarray(d.points[:size])
  k_dd = np_kernel(pts, pts, RHO)
  gram = np.asarray(jax.jit(kd.dictionary_gram)(d, RHO))
  np.testing.assert_allclose(gram[:size, :size], k_dd, atol=1e-12)
  np.testing.assert_array_equal(gram[size:, size:], np.eye(CAPACITY - size))
  np.testing.assert_array_equal(gram[:size, size:], 0)
  np.testing.assert_allclose(d.chol @ d.chol.T, gram, atol=1e-12)
  b = rng.normal(size=(CAPACITY, 2))
  got = np.asarray(jax.jit(kd.solve_kdd)(d, b))
  np.testing.assert_allclose(got[:size], np.linalg.solve(k_dd, b[:size]), rtol=1e-7, atol=1e-8)
  np.testing.assert_array_equal(got[size:], 0)
  np.testing.assert_allclose(jax.jit(kd.solve_kdd)(d, b[:, 0]), got[:, 0], rtol=1e-12)
  # Features, and preferences through the state×action factorisation (d_s = 3, d_a = 1).
  probe = _candidates(seed=11, m=9)
  feats = np.asarray(jax.jit(kd.dictionary_features_batch)(d, probe, RHO))
  np.testing.assert_allclose(feats[:, :size], np_kernel(probe, pts, RHO), rtol=1e-12)
  np.testing.assert_array_equal(feats[:, size:], 0)
  one = jax.jit(kd.dictionary_features)(d, probe[4], RHO)
  np.testing.assert_allclose(one, feats[4], rtol=1e-12)
  sa_feats = jax.jit(kd.dictionary_state_action_features)(d, probe[:, :3], probe[:, 3:], RHO)
  np.testing.assert_allclose(sa_feats, feats, rtol=1e-12)
  table = np.linspace(-1, 1, 5)[:, None]
  w = np.where(np.arange(CAPACITY) < size, rng.normal(size=CAPACITY), 0)
  want = np.stack([
      np_kernel(np.concatenate([probe[:, :3], np.full((9, 1), a)], axis=1), pts, RHO) @ w[:size]
      for a in table[:, 0]
  ], axis=1)
  prefs = jax.jit(kd.dictionary_preferences_batch)(d, w, probe[:, :3], table, RHO)
  np.testing.assert_allclose(prefs, want, rtol=1e-11, atol=1e-12)
  prefs_one = jax.jit(kd.dictionary_preferences)(d, w, probe[0, :3], table, RHO)
  np.testing.assert_allclose(prefs_one, want[0], rtol=1e-11, atol=1e-12)
  np.testing.assert_allclose(jax.jit(kd.dictionary_center)(d), pts.mean(axis=0), rtol=1e-12)
  with pytest.raises(ValueError, match="dim"):
    kd.dictionary_preferences_batch(d, w, probe[:, :2], table, RHO)
  assert kernels.masked_mean(d.points, d.mask).shape == (DIM,)
