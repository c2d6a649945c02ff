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
