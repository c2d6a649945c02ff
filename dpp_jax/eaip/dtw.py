"""Dynamic time warping for phase estimation (thesis eq. A.5, ref. [111]).

Conventions:
  - The step pattern is the classic symmetric one (dtw-python's ``symmetric1``):
    C[i, j] = d(q_i, r_j) + min(C[i−1, j], C[i−1, j−1], C[i, j−1]), C[0, 0] = d(q_0, r_0),
    with d the Euclidean distance between samples. The query must be matched entirely; the
    open end (`open_end_dtw`) lets it end at any reference frame: t* = argmin_j C[n−1, j],
    the distance C[n−1, t*]. `dtw_distance` is the closed-end C[n−1, m−1].
  - One query q [Tq, d] (zero padded, its first ``length`` rows real) against one reference
    r [T, d]. Callers vmap over queries; ``length`` may be traced, so queries of different
    lengths share one compiled program.
  - Memory is O(T) per query: a `lax.scan` over query rows computes each row of costs on the
    fly and never forms the [Tq, T] matrix (1000 queries × 500 × 500 would be 1 GB).
  - Within a row the recurrence C[j] = d_j + min(a_j, C[j−1]), a_j = min(C[i−1, j],
    C[i−1, j−1]), is a composition of maps c ↦ min(α, c + β) (α = a_j + d_j, β = d_j),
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
  a = jnp.minimum(prev, jnp.concatenate([inf, prev[:-1]]))
  alpha, _ = jax.lax.associative_scan(_compose, (a + cost, cost))
  return alpha  # C[i, -1] = +inf, so C[i, j] = α_{0..j}


def last_row(query: jax.Array, reference: jax.Array, length: jax.Array) -> jax.Array:
  """C[length−1, :] of the accumulated costs of query [Tq, d] (first ``length`` rows) vs reference [T, d] → [T]."""
  def local(q):
    return jnp.sqrt(jnp.sum((reference - q) ** 2, axis=-1))

  first = jnp.cumsum(local(query[0]))

  def step(prev, inputs):
    i, q = inputs
    row = _row(prev, local(q))
    return jnp.where(i < length, row, prev), None

  idx = jnp.arange(1, query.shape[0])
  row, _ = jax.lax.scan(step, first, (idx, query[1:]))
  return row


def open_end_dtw(query: jax.Array, reference: jax.Array, length: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Open-end DTW: (t*, distance) with t* the reference frame (0-based int32) where the query's prefix ends."""
  row = last_row(query, reference, length)
  t_star = jnp.argmin(row).astype(jnp.int32)
  return t_star, row[t_star]


def dtw_distance(a: jax.Array, b: jax.Array) -> jax.Array:
  """Closed-end symmetric1 DTW distance between whole sequences a [Ta, d] and b [Tb, d]."""
  return last_row(a, b, jnp.asarray(a.shape[0]))[-1]
