"""Ridge solves against float64 NumPy."""

import jax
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
  # Exact: the solver's promise (dpp_jax/solvers.py: a level-0 solve that succeeds is the
  # unjittered solve, op for op).
  np.testing.assert_array_equal(np.asarray(sol.x), np.asarray(plain))


def _prefix_systems(sizes, c=40, seed=0):
  """Gram matrices whose used features are the first `size` of c (zero rows/columns beyond)."""
  rng = np.random.default_rng(seed)
  mats, rhs = [], []
  for size in sizes:
    x = rng.normal(size=(60, c))
    x[:, size:] = 0
    mats.append(x.T @ x + 0.3 * np.triu(x.T @ x, 1) * (seed % 2))  # seed odd: non-symmetric (LSTD-Q-like)
    rhs.append(rng.normal(size=c))
  return jnp.asarray(np.stack(mats)), jnp.asarray(np.stack(rhs))


@pytest.mark.parametrize("symmetric,with_penalty", [(True, False), (True, True), (False, False)])
def test_prefix_solve_equals_the_masked_solve(x64, symmetric, with_penalty):
  """The leading-block solve is the masked solve of the whole system, for an empty, a
  partial, a block-aligned and a full prefix, one by one and under vmap."""
  sizes = [0, 3, 8, 9, 17, 40]
  mats, rhs = _prefix_systems(sizes, seed=0 if symmetric else 1)
  pen = jnp.asarray(np.eye(40) + 0.1) if with_penalty else None
  ref = np.stack([solvers.masked_solve(mats[i], rhs[i], jnp.arange(40) < s, 0.2, penalty=pen, symmetric=symmetric).x
                  for i, s in enumerate(sizes)])

  def prefix(m, b, s):
    return solvers.prefix_masked_solve(m, b, s, 0.2, block=8, penalty=pen, symmetric=symmetric)

  one = np.stack([prefix(mats[i], rhs[i], s).x for i, s in enumerate(sizes)])
  np.testing.assert_allclose(one, ref, rtol=1e-12, atol=1e-12)
  batched = jax.jit(jax.vmap(prefix))(mats, rhs, jnp.asarray(sizes))
  np.testing.assert_allclose(batched.x, ref, rtol=1e-12, atol=1e-12)
  assert np.all(np.asarray(batched.x)[0] == 0) and np.all(np.asarray(batched.x)[1, 3:] == 0)


def test_prefix_solve_under_nested_vmap_and_scan(x64):
  """Two vmap levels (runs × a swept regulariser) inside a scan: each run equals its own solve."""
  sizes = [2, 9, 30]
  mats, rhs = _prefix_systems(sizes)
  regs = jnp.asarray([0.1, 0.5])

  def per_run(m, b, s, r):
    def body(carry, _):
      return carry, solvers.prefix_masked_solve(m, b, s, r, block=8).x
    return jax.lax.scan(body, 0, None, length=2)[1][-1]

  out = jax.jit(jax.vmap(jax.vmap(per_run, in_axes=(0, 0, 0, None)), in_axes=(None, None, None, 0)))(
    mats, rhs, jnp.asarray(sizes), regs)
  for j, r in enumerate(regs):
    for i, s in enumerate(sizes):
      ref = solvers.masked_solve(mats[i], rhs[i], jnp.arange(40) < s, r).x
      np.testing.assert_allclose(out[j, i], ref, rtol=1e-12, atol=1e-12)


def test_prefix_solve_under_vmap_factors_one_block_not_every_branch():
  """Under vmap the size switch stays a conditional on the batch's largest prefix (a
  batched index would become a select that runs every branch)."""
  mats, rhs = _prefix_systems([3, 12])
  mats, rhs = mats.astype(jnp.float32), rhs.astype(jnp.float32)
  fn = jax.vmap(lambda m, b, s: solvers.prefix_masked_solve(m, b, s, 0.2, block=8))
  hlo = jax.jit(fn).lower(mats, rhs, jnp.asarray([3, 12])).as_text()
  assert "case" in hlo or "conditional" in hlo  # stablehlo.case: one branch executes
  # The batch's largest prefix (12 → the 20-slot block) decides: a 3-entry run solved
  # beside a 12-entry one gets the masked solve of its own system all the same.
  out = jax.jit(fn)(mats, rhs, jnp.asarray([3, 12]))
  ref = solvers.masked_solve(mats[0], rhs[0], jnp.arange(40) < 3, 0.2).x
  np.testing.assert_allclose(out.x[0], ref, rtol=1e-5, atol=1e-6)


def test_prefix_solve_keeps_the_jitter_rule():
  """A float32 system that is singular at jitter 0 is retried as the masked solve retries
  it: the same level, and a solution of the same jittered system (the two differ by the
  float32 rounding of a condition number near 1e6, so it is their backward errors that
  are both small)."""
  rng = np.random.default_rng(5)
  x = rng.normal(size=(4, 40)).astype(np.float32)
  x[:, 20:] = 0  # rank 4 in 20 used features: indefinite in float32 without jitter
  a, b = jnp.asarray(x.T @ x), jnp.asarray(rng.normal(size=40).astype(np.float32))
  ref = solvers.masked_solve(a, b, jnp.arange(40) < 20, 0.0)
  out = solvers.prefix_masked_solve(a, b, 20, 0.0, block=8)
  assert float(ref.jitter) > 0 and float(out.jitter) == float(ref.jitter)
  used = np.arange(40) < 20
  a64 = np.asarray(a, np.float64)[:20, :20]
  jittered = a64 + float(ref.jitter) * np.trace(a64) / 20 * np.eye(20)
  for x in (ref.x, out.x):
    x = np.asarray(x, np.float64)
    assert np.all(x[~used] == 0)
    residual = np.linalg.norm(jittered @ x[used] - np.asarray(b)[used])
    assert residual < 1e-4 * np.linalg.norm(jittered, 2) * np.linalg.norm(x[used])


@pytest.mark.parametrize("capacity,block,sizes", [
  (1024, 128, (256, 512, 1024)), (4096, 128, (1024, 2048, 4096)), (256, 128, (128, 256)), (128, 128, (128,)),
  (5000, 0, (5000,)), (40, 8, (10, 20, 40)), (44, 8, (11, 22, 44))])
def test_prefix_sizes(capacity, block, sizes):
  assert solvers.prefix_sizes(capacity, block) == sizes
