"""Dynamic time warping for phase estimation (thesis eq. A.5, ref. [111]).

Conventions:
  - The step pattern is dtw-python's default ``symmetric2``:
    C[i, j] = min(C[i−1, j−1] + 2d_ij, C[i−1, j] + d_ij, C[i, j−1] + d_ij), C[0, 0] = d_00,
    with d the Euclidean distance between samples; every path from (0, 0) to (i, j) then
    weighs i + j + 1, so costs normalised by n + j + 1 compare paths of different lengths.
    The query must be matched entirely; the open end (`open_end_dtw`) lets it end at any
    reference frame, t* = argmin_j C[n−1, j]/(n + j + 1) (dtw-python's ``open_end=True``).
    Unnormalised symmetric costs would favour the shortest prefix (each extra reference
    frame adds cost): a fully observed movement that ends at rest got t* ≈ 0.9 T.
    `dtw_distance` is the closed-end, unnormalised C[n−1, m−1].
  - One query q [Tq, d] (zero padded, its first ``length`` rows real) against one reference
    r [T, d]. Callers vmap over queries; ``length`` may be traced, so queries of different
    lengths share one compiled program.
  - Memory is O(T) per query: a `lax.scan` over query rows computes each row of costs on the
    fly and never forms the [Tq, T] matrix (1000 queries × 500 × 500 would be 1 GB).
  - Within a row the recurrence C[j] = min(α_j, C[j−1] + d_j), α_j = min(C[i−1, j−1] + 2d_j,
    C[i−1, j] + d_j), is a composition of maps c ↦ min(α, c + β) (β = d_j),
    closed under composition: (α₂, β₂)∘(α₁, β₁) = (min(α₂, α₁ + β₂), β₁ + β₂). A
    `lax.associative_scan` over j evaluates it in O(log T) depth, with sums of costs only
    (no cancellation, unlike a cumsum/cummin formulation).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _compose(first, second):
  """(α₂, β₂)∘(α₁, β₁) for maps c ↦ min(α, c + β), applied first then second."""
  a1, b1 = first
  a2, b2 = second
  return jnp.minimum(a2, a1 + b2), b1 + b2


def _row(prev: jax.Array, cost: jax.Array) -> jax.Array:
  """Row i ≥ 1 of C from row i−1 ``prev`` [T] and local costs ``cost`` [T] (module notes)."""
  inf = jnp.full((1,), jnp.inf, prev.dtype)
  diag = jnp.concatenate([inf, prev[:-1]])
  alpha, _ = jax.lax.associative_scan(_compose, (jnp.minimum(diag + 2.0 * cost, prev + cost), cost))
  return alpha  # C[i, -1] = +inf, so C[i, j] = α_{0..j}


def last_row(query: jax.Array, reference: jax.Array, length: jax.Array) -> jax.Array:
  """C[length−1, :] of the accumulated costs of query [Tq, d] (first ``length`` rows) vs reference [T, d] → [T]."""
  def local(q):
    return jnp.sqrt(jnp.sum((reference - q[None]) ** 2, axis=-1))

  first = jnp.cumsum(local(query[0]))

  def step(prev, inputs):
    i, q = inputs
    row = _row(prev, local(q))
    return jnp.where(i < length, row, prev), None

  idx = jnp.arange(1, query.shape[0])
  row, _ = jax.lax.scan(step, first, (idx, query[1:]))
  return row


def open_end_dtw(query: jax.Array, reference: jax.Array, length: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Open-end DTW: (t*, normalised distance) with t* the reference frame (0-based int32) where the query ends."""
  row = last_row(query, reference, length)
  norm = row / (length + 1 + jnp.arange(row.shape[0])).astype(row.dtype)
  t_star = jnp.argmin(norm).astype(jnp.int32)
  return t_star, norm[t_star]


def dtw_distance(a: jax.Array, b: jax.Array) -> jax.Array:
  """Closed-end symmetric1 DTW distance between whole sequences a [Ta, d] and b [Tb, d]."""
  return last_row(a, b, jnp.asarray(a.shape[0]))[-1]
