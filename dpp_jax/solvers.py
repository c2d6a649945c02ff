"""Regularised least-squares solves used by the learners.

Conventions: Φ is [N, M] (samples × features), y is [N], w is an optional [N] sample
weight (0 on buffer rows that hold no sample). The regulariser follows Alg. 4 line 13:
A = Σ_n w_n φ_n φ_nᵀ + σ²·N·I with N the number of (weighted) samples, which is the
empirical loss of eq. 3.22 multiplied by N.

Precision: Gram matrices and their solves run at `Precision.HIGHEST`. On GPUs the
default float32 matmul is TF32 (10-bit mantissa), whose ~1e-3 relative error in ΦᵀΦ is
amplified by the condition number of A; kernel evaluations elsewhere may tolerate it,
the normal equations do not.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl

HIGHEST = jax.lax.Precision.HIGHEST


def gram(phi: jax.Array, weights: jax.Array | None = None) -> jax.Array:
  """Σ_n w_n φ_n φ_nᵀ, [M, M]."""
  weighted = phi if weights is None else phi * weights[:, None]
  return jnp.matmul(weighted.T, phi, precision=HIGHEST)


def spd_solve(a: jax.Array, b: jax.Array) -> jax.Array:
  """Solves A x = b for symmetric positive definite A by Cholesky."""
  factor = jnp.linalg.cholesky(a)
  return jsl.cho_solve((factor, True), b)


# Relative diagonal jitter tried, in order, when a solve comes out non-finite: each level
# times the mean diagonal of the used block. Level 0 is the exact system, so a solve that
# succeeds is bit-for-bit the unjittered one. float32 Cholesky of a Gram matrix whose
# condition number exceeds ~1/eps (1.2e-7) is not positive definite in rounding; 1e-6 of
# the mean diagonal bounds the condition number near 1e6 (docs/algorithms.md, "Solves").
JITTER_LEVELS = (0.0, 1e-6, 1e-5, 1e-4, 1e-3)


class Solution(NamedTuple):
  """A masked solve's result. Failure is data (lineax's convention): a vmapped sweep
  records which runs needed jitter instead of dying.

  Attributes:
    x: [M] the solution (0 off the mask; non-finite if every jitter level failed).
    jitter: [] the relative jitter level used (0 for the exact system).
  """

  x: jax.Array
  jitter: jax.Array


def _masked_system(matrix, rhs, mask, reg, penalty):
  """A_used + reg·P_used with a unit diagonal on unused features, and b_used."""
  m = matrix.shape[0]
  used = jnp.ones((m,), matrix.dtype) if mask is None else mask.astype(matrix.dtype)
  outer = used[:, None] * used[None, :]
  eye = jnp.eye(m, dtype=matrix.dtype)
  p = eye if penalty is None else penalty
  a = (matrix + reg * p) * outer + jnp.diag(1 - used)
  return a, rhs * used, used


def pivot_ratio(pivots, used):
  """min / max of the used features' pivots (|·|), 1 when none is used: a lower bound on
  1/cond of the factored matrix (for a Cholesky factor pass diag(L)², for LU |diag(U)|)."""
  p = jnp.abs(pivots)
  largest = jnp.max(jnp.where(used > 0, p, 0.0))
  smallest = jnp.min(jnp.where(used > 0, p, jnp.inf))
  return jnp.where(largest > 0, smallest / jnp.maximum(largest, jnp.finfo(p.dtype).tiny), 1.0)


def masked_solve(matrix, rhs, mask=None, reg=0.0, *, penalty=None, symmetric: bool = True,
                 jitter_levels=JITTER_LEVELS, min_pivot_ratio: float = 0.0) -> Solution:
  """x = (A + reg·P)⁻¹ b restricted to the `mask`ed features, x = 0 on the others.

  The one masked solve of the library: the ridge regressions (eq. 3.23, Alg. 4 lines
  13–15, their kernel forms eqs. 5.3–5.7) call it with a symmetric A = ΦᵀΦ; LSTD-Q and
  its kernel and local forms with the non-symmetric A = Φᵀ(Φ − γΦ'_π).

  Unused features have zero rows and columns in A; a unit diagonal there keeps the system
  non-singular and gives x = 0 exactly on them, whatever `reg` is (σ = 0 included). When
  the solve comes out non-finite (an indefinite float32 Cholesky factor, a singular LU),
  it is retried with ``level · mean(diag A_used) · I`` added, for the levels of
  `jitter_levels` in turn (`JITTER_LEVELS`); the level used is returned.

  Args:
    matrix: [M, M] A (zero rows/columns off the mask).
    rhs: [M] b.
    mask: optional [M] bool of used features.
    reg: scalar regulariser λ (σ²·N for Alg. 4).
    penalty: optional [M, M] P (default I; K_DD for the subset-of-regressors ridge).
    symmetric: Cholesky (A + λP symmetric positive definite) or LU with pivoting.
    jitter_levels: static tuple of relative jitter levels, the first tried first.
    min_pivot_ratio: static; > 0 also retries a finite solve whose factor's `pivot_ratio`
      is below it (a numerically singular system that the factorisation happened to get
      through: float32 Cholesky does on the GPU where the CPU's fails, docs/results.md).
      0 (default): finiteness alone decides, the solve is the plain `spd_solve` /
      `jnp.linalg.solve`.

  Returns:
    `Solution(x [M], jitter [])`.
  """
  a, b, used = _masked_system(matrix, rhs, mask, reg, penalty)
  scale = jnp.sum(jnp.diagonal(a) * used) / jnp.maximum(jnp.sum(used), 1.0)
  levels = jnp.asarray(jitter_levels, a.dtype)

  def attempt(level):
    """(x, accepted) of the system jittered at `level`."""
    aj = a + (level * scale) * jnp.diag(used)
    if min_pivot_ratio <= 0:
      x = spd_solve(aj, b) if symmetric else jnp.linalg.solve(aj, b)
      return x, jnp.all(jnp.isfinite(x))
    if symmetric:
      factor = jnp.linalg.cholesky(aj)
      x, pivots = jsl.cho_solve((factor, True), b), jnp.diagonal(factor) ** 2
    else:
      lu, piv = jsl.lu_factor(aj)
      x, pivots = jsl.lu_solve((lu, piv), b), jnp.diagonal(lu)
    return x, jnp.all(jnp.isfinite(x)) & (pivot_ratio(pivots, used) >= min_pivot_ratio)

  def retry(carry):
    k, _, _ = carry
    return (k + 1, *attempt(levels[k + 1]))

  def failed(carry):
    k, _, accepted = carry
    return (k + 1 < levels.shape[0]) & ~accepted

  k, x, _ = jax.lax.while_loop(failed, retry, (jnp.zeros((), jnp.int32), *attempt(levels[0])))
  return Solution(x=x, jitter=levels[k])


def masked_ridge_solve(gram_matrix, rhs, reg, mask=None):
  """θ = (G + reg·I)⁻¹ b with features outside `mask` pinned to 0: `masked_solve`'s x."""
  return masked_solve(gram_matrix, rhs, mask, reg).x


def ridge_primal(phi, y, sigma, weights=None):
  """Alg. 3/4 lines 11–13 (eq. 3.23): θ = (ΦᵀWΦ + σ²N I)^{-1} ΦᵀW y. Cost O(NM² + M³)."""
  w = jnp.ones_like(y) if weights is None else weights
  n = jnp.sum(w)
  b = jnp.matmul(phi.T, w * y, precision=HIGHEST)
  return masked_ridge_solve(gram(phi, w), b, sigma**2 * n)


def ridge_dual(phi, y, sigma, weights=None):
  """Woodbury form (eq. 5.2): θ = ΦᵀW^{1/2}(W^{1/2}ΦΦᵀW^{1/2} + σ²N I)^{-1}W^{1/2} y.

  Equal to `ridge_primal` for σ > 0; costs O(N²M + N³), so it wins when N < M.
  """
  w = jnp.ones_like(y) if weights is None else weights
  n = jnp.sum(w)
  root_w = jnp.sqrt(w)
  phi_w = phi * root_w[:, None]
  k = jnp.matmul(phi_w, phi_w.T, precision=HIGHEST)
  dual = spd_solve(k + sigma**2 * n * jnp.eye(k.shape[0], dtype=k.dtype), root_w * y)
  return jnp.matmul(dual, phi_w, precision=HIGHEST)  # vᵀΦ, not Φᵀv: see `accumulate_chunk`
