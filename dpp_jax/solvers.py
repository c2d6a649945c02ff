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

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
from jax import custom_batching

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
# the mean diagonal bounds the condition number near 1e6 (docs/reference/algorithms.md, "Solves").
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


def masked_solve(matrix, rhs, mask=None, reg=0.0, *, penalty=None, symmetric: bool = True,
                 jitter_levels=JITTER_LEVELS) -> Solution:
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

  Returns:
    `Solution(x [M], jitter [])`.
  """
  a, b, used = _masked_system(matrix, rhs, mask, reg, penalty)
  return _jittered(functools.partial(_factor_solve, symmetric), a, b, used, jitter_levels)


def _factor_solve(symmetric, a, b, used, shift):
  """(x, accepted) of (a + shift·diag(used)) x = b: `masked_solve`'s one attempt, accepted
  when finite (Cholesky for a symmetric system, LU with pivoting otherwise)."""
  aj = a + shift * jnp.diag(used)
  x = spd_solve(aj, b) if symmetric else jnp.linalg.solve(aj, b)
  return x, jnp.all(jnp.isfinite(x))


def _jittered(factor_solve, a, b, used, jitter_levels) -> Solution:
  """`factor_solve(a, b, used, shift)` at shift = level · mean(diag A_used) for the levels
  in turn, until one is accepted (or the last)."""
  scale = jnp.sum(jnp.diagonal(a) * used) / jnp.maximum(jnp.sum(used), 1.0)
  levels = jnp.asarray(jitter_levels, a.dtype)

  def attempt(level):
    return factor_solve(a, b, used, level * scale)

  def retry(carry):
    k, _, _ = carry
    return (k + 1, *attempt(levels[k + 1]))

  def failed(carry):
    k, _, accepted = carry
    return (k + 1 < levels.shape[0]) & ~accepted

  k, x, _ = jax.lax.while_loop(failed, retry, (jnp.zeros((), jnp.int32), *attempt(levels[0])))
  return Solution(x=x, jitter=levels[k])


# The prefix solve: a masked system whose used features are the first `size` of C (the
# kernel dictionary's slots) is block diagonal, [A_mm 0; 0 I], for every m ≥ size. Its
# solution is `masked_solve` of the leading m × m block, zero-padded, at (m/C)³ of the cost.
# m is static (a `jax.lax.switch` over `prefix_sizes`); under `vmap` a batched switch index
# would run every branch, so the custom batching rule below takes the batch's largest index
# instead (as a `while_loop` under `vmap` runs to the batch's longest trip count).

PREFIX_LEVELS = 3  # prefix solves factor C/4, C/2 or C slots


def prefix_sizes(capacity: int, block: int, levels: int = PREFIX_LEVELS) -> tuple[int, ...]:
  """The static leading sizes a prefix solve chooses among: C/2^k for k < `levels`, none
  below `block` (``block >= C``: C alone). Each size is one more solve to compile, so they
  are few and far apart, and halving keeps the factorisation within 8× of the used
  block's: a 320-entry dictionary at C = 1024 factors 512 slots, 1/8 of the full
  factorisation's cost."""
  if block <= 0 or block >= capacity:
    return (capacity,)
  return tuple(sorted({capacity >> k for k in range(levels) if capacity >> k >= block}))


def prefix_index(sizes: tuple[int, ...], size):
  """The index of the smallest of `sizes` holding `size` slots (0 for an empty prefix)."""
  return jnp.searchsorted(jnp.asarray(sizes, jnp.int32), jnp.asarray(size, jnp.int32), side="left").clip(
    0, len(sizes) - 1)


@functools.lru_cache(maxsize=None)
def _prefix_factor_solve(sizes, symmetric):
  """One attempt of the prefix solve: a `switch` over `sizes` of `_factor_solve` on the
  leading block, batched by the rule below (one per static configuration)."""

  def leading(m, a, b, used, shift):
    """`_factor_solve` of the leading m × m block over any leading batch dims, x zero-padded."""
    one = functools.partial(_factor_solve, symmetric)
    sub = lambda a, b, used, shift: one(a[:m, :m], b[:m], used[:m], shift)  # noqa: E731
    for _ in range(b.ndim - 1):
      sub = jax.vmap(sub)
    x, accepted = sub(a, b, used, shift)
    return jnp.pad(x, [(0, 0)] * (b.ndim - 1) + [(0, b.shape[-1] - m)]), accepted

  @custom_batching.custom_vmap
  def factor_solve(index, a, b, used, shift):
    return jax.lax.switch(index, [functools.partial(leading, m) for m in sizes], a, b, used, shift)

  @factor_solve.def_vmap
  def batched(axis_size, in_batched, index, *operands):
    index_batched, *operands_batched = in_batched
    if index_batched:
      index = jnp.max(index)
    operands = [x if batched else jnp.broadcast_to(x, (axis_size, *x.shape))
                for x, batched in zip(operands, operands_batched)]
    return factor_solve(index, *operands), (True, True)

  return factor_solve


def prefix_masked_solve(matrix, rhs, size, reg=0.0, *, block: int, penalty=None, symmetric: bool = True,
                        jitter_levels=JITTER_LEVELS) -> Solution:
  """`masked_solve` with the mask ``arange(C) < size`` (a prefix), at the cost of the
  smallest leading block of `prefix_sizes(C, block)` that holds it.

  The result is `masked_solve`'s: the same system, factored without its identity tail
  (equal to float rounding; the jitter's scale is the used block's mean diagonal either
  way). Under `vmap` every run factors the batch's largest block. `block` is static;
  ``block >= C`` is the plain `masked_solve`.
  """
  c = rhs.shape[-1]
  mask = jnp.arange(c, dtype=jnp.int32) < jnp.asarray(size).astype(jnp.int32)
  sizes = prefix_sizes(c, block)
  if len(sizes) == 1:
    return masked_solve(matrix, rhs, mask, reg, penalty=penalty, symmetric=symmetric, jitter_levels=jitter_levels)
  a, b, used = _masked_system(matrix, rhs, mask, reg, penalty)
  factor_solve = _prefix_factor_solve(sizes, symmetric)
  index = prefix_index(sizes, size)
  return _jittered(lambda a, b, used, shift: factor_solve(index, a, b, used, shift), a, b, used, jitter_levels)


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
  return jnp.matmul(dual, phi_w, precision=HIGHEST)  # vᵀΦ, not Φᵀv: see `kernel.chunk_sums`
