"""Ridge solves against float64 NumPy."""

import jax.numpy as jnp
import numpy as np
import pytest

from dpp_jax import solvers


def _numpy_ridge(phi, y, sigma, w):
  n = w.sum()
  a = (phi * w[:, None]).T @ phi + sigma**2 * n * np.eye(phi.shape[1])
  return np.linalg.solve(a, (phi * w[:, None]).T @ y)


@pytest.mark.parametrize("n,m", [(50, 8), (8, 50)])
def test_primal_and_dual_ridge_equal_numpy(x64, n, m):
  rng = np.random.default_rng(n * 100 + m)
  phi, y = rng.normal(size=(n, m)), rng.normal(size=n)
  w = (rng.uniform(size=n) > 0.2).astype(float)
  ref = _numpy_ridge(phi, y, 0.3, w)
  primal = solvers.ridge_primal(jnp.asarray(phi), jnp.asarray(y), 0.3, jnp.asarray(w))
  dual = solvers.ridge_dual(jnp.asarray(phi), jnp.asarray(y), 0.3, jnp.asarray(w))
  np.testing.assert_allclose(primal, ref, rtol=1e-9, atol=1e-10)
  np.testing.assert_allclose(dual, ref, rtol=1e-8, atol=1e-9)


def test_masked_ridge_pins_unused_features_to_zero(x64):
  rng = np.random.default_rng(0)
  phi, y = rng.normal(size=(30, 6)), rng.normal(size=30)
  mask = np.array([True, True, False, True, False, True])
  phi_masked = phi * mask  # unused features contribute nothing to the Gram matrix
  g = phi_masked.T @ phi_masked
  b = phi_masked.T @ y
  for reg in (0.0, 2.0):
    theta = np.asarray(solvers.masked_ridge_solve(jnp.asarray(g), jnp.asarray(b), reg, jnp.asarray(mask)))
    assert np.all(theta[~mask] == 0.0)
    sub = phi[:, mask]
    ref = np.linalg.solve(sub.T @ sub + reg * np.eye(mask.sum()), sub.T @ y)
    np.testing.assert_allclose(theta[mask], ref, rtol=1e-9)


@pytest.mark.parametrize("symmetric", [True, False])
def test_masked_solve_penalty_and_lu_equal_numpy(x64, symmetric):
  rng = np.random.default_rng(3)
  m = 7
  mask = np.array([True, False, True, True, True, False, True])
  phi = rng.normal(size=(40, m)) * mask
  a = phi.T @ phi
  if not symmetric:
    a = a - 0.9 * (phi.T @ (rng.normal(size=(40, m)) * mask))
  l = rng.normal(size=(m, m)) * mask[:, None] * mask[None, :]
  penalty = l @ l.T + np.diag(mask.astype(float))
  b = rng.normal(size=m)
  sol = solvers.masked_solve(jnp.asarray(a), jnp.asarray(b), jnp.asarray(mask), 0.7,
                             penalty=jnp.asarray(penalty), symmetric=symmetric)
  sub = np.ix_(mask, mask)
  ref = np.linalg.solve(a[sub] + 0.7 * penalty[sub], b[mask])
  np.testing.assert_allclose(np.asarray(sol.x)[mask], ref, rtol=1e-9)
  assert np.all(np.asarray(sol.x)[~mask] == 0.0) and float(sol.jitter) == 0.0


def test_masked_solve_jitter_rescues_a_rank_deficient_float32_gram():
  # A Gram of 3 samples in 6 features with λ = 0 is singular: the float32 Cholesky is
  # NaN. The jitter rule retries with level·mean(diag)·I; the result must be the float64
  # solve of that jittered system, and the level must be the first that worked.
  rng = np.random.default_rng(0)
  phi = rng.normal(size=(3, 6))
  g, b = phi.T @ phi, phi.T @ rng.normal(size=3)
  exact = solvers.masked_solve(jnp.asarray(g, jnp.float32), jnp.asarray(b, jnp.float32), jitter_levels=(0.0,))
  assert not np.all(np.isfinite(np.asarray(exact.x)))
  sol = solvers.masked_solve(jnp.asarray(g, jnp.float32), jnp.asarray(b, jnp.float32))
  assert np.float32(sol.jitter) in np.float32(solvers.JITTER_LEVELS[1:]) and np.all(np.isfinite(np.asarray(sol.x)))
  # At a level where float32 is accurate, x is the float64 solve of the jittered system.
  sol = solvers.masked_solve(jnp.asarray(g, jnp.float32), jnp.asarray(b, jnp.float32), jitter_levels=(0.0, 1e-2))
  assert float(sol.jitter) == np.float32(1e-2)
  ref = np.linalg.solve(g + 1e-2 * np.mean(np.diag(g)) * np.eye(6), b)
  np.testing.assert_allclose(np.asarray(sol.x), ref, rtol=1e-4, atol=1e-5)


def test_masked_solve_leaves_a_well_posed_system_bit_exact():
  rng = np.random.default_rng(1)
  phi = rng.normal(size=(50, 5)).astype(np.float32)
  g, b = jnp.asarray(phi.T @ phi), jnp.asarray(phi.T @ rng.normal(size=50).astype(np.float32))
  sol = solvers.masked_solve(g, b, None, 0.1)
  plain = solvers.spd_solve(g + 0.1 * jnp.eye(5), b)
  assert float(sol.jitter) == 0.0
  np.testing.assert_array_equal(np.asarray(sol.x), np.asarray(plain))


def _ill_conditioned(m=6, cond=1e9, seed=2):
  """A symmetric positive definite [m, m] with eigenvalues 1 … 1/cond, and a nonsymmetric
  one of the same singular values (float64)."""
  rng = np.random.default_rng(seed)
  q, _ = np.linalg.qr(rng.normal(size=(m, m)))
  r, _ = np.linalg.qr(rng.normal(size=(m, m)))
  s = np.geomspace(1.0, 1.0 / cond, m)
  return (q * s) @ q.T, (q * s) @ r.T, rng.normal(size=m)


def _first_accepted_level(a, used, tau, symmetric):
  """The float64 reference of the acceptance rule: the first level whose factor's pivot
  ratio (Cholesky: diag(L)², LU: |diag(U)|) is at least tau."""
  import scipy.linalg as sl

  scale = np.mean(np.diag(a)[used])
  for level in solvers.JITTER_LEVELS:
    aj = a + level * scale * np.diag(used.astype(float))
    p = np.diag(np.linalg.cholesky(aj)) ** 2 if symmetric else np.abs(np.diag(sl.lu_factor(aj)[0]))
    if p[used].min() / p[used].max() >= tau:
      return level, aj
  return solvers.JITTER_LEVELS[-1], aj


@pytest.mark.parametrize("symmetric", [True, False])
def test_min_pivot_ratio_retries_a_finite_but_numerically_singular_solve(x64, symmetric):
  # cond 1e9 in float64: every factorisation succeeds at level 0, so finiteness alone
  # accepts the exact system; a pivot-ratio floor of 1e-4 moves the solve to the first
  # jitter level whose factor passes it, the float64 reference's choice.
  spd, general, b = _ill_conditioned()
  a = spd if symmetric else general
  used = np.ones(6, bool)
  plain = solvers.masked_solve(jnp.asarray(a), jnp.asarray(b), symmetric=symmetric)
  assert float(plain.jitter) == 0.0
  np.testing.assert_allclose(np.asarray(plain.x), np.linalg.solve(a, b), rtol=1e-5)
  level, aj = _first_accepted_level(a, used, 1e-4, symmetric)
  assert level > 0
  sol = solvers.masked_solve(jnp.asarray(a), jnp.asarray(b), symmetric=symmetric, min_pivot_ratio=1e-4)
  assert float(sol.jitter) == pytest.approx(level)
  np.testing.assert_allclose(np.asarray(sol.x), np.linalg.solve(aj, b), rtol=1e-8)
  # A floor the exact system passes changes nothing.
  loose = solvers.masked_solve(jnp.asarray(a), jnp.asarray(b), symmetric=symmetric, min_pivot_ratio=1e-12)
  assert float(loose.jitter) == 0.0
  np.testing.assert_allclose(np.asarray(loose.x), np.asarray(plain.x), rtol=1e-6)


def test_pivot_ratio_reads_the_used_pivots_only():
  pivots = jnp.asarray([4.0, 1.0, 1e-8, 2.0])
  assert float(solvers.pivot_ratio(pivots, jnp.asarray([1.0, 1.0, 0.0, 1.0]))) == pytest.approx(0.25)
  assert float(solvers.pivot_ratio(pivots, jnp.ones(4))) == pytest.approx(2.5e-9)
  assert float(solvers.pivot_ratio(pivots, jnp.zeros(4))) == 1.0
