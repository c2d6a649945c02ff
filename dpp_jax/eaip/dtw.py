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
  - Memory is O(Tq + T) per query: a `lax.scan` over the Tq + T − 1 anti-diagonals
    (i + j = k) keeps the two previous diagonals, computes each diagonal's local costs on
    the fly and never forms the [Tq, T] matrix (1000 queries × 500 × 500 would be 1 GB).
    Every cell of a diagonal depends only on the two before it, so each step is one
    elementwise update over Tq cells, cheaper than a scan over rows with an associative
    scan along each row (docs/results/appendix_a.md, "Speed").
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp


def _diagonal(carry, k, query, reference, length):
  """Anti-diagonal k of C (cells (i, k − i)) from diagonals k−1, k−2; records row length−1's cell."""
  d1, d2, last = carry
  tq, t = query.shape[0], reference.shape[0]
  i = jnp.arange(tq)
  j = k - i
  inf = jnp.full((1,), jnp.inf, query.dtype)
  cost = jnp.sqrt(jnp.sum((query - reference[jnp.clip(j, 0, t - 1)]) ** 2, axis=-1))
  up = jnp.concatenate([inf, d1[:-1]])  # C[i−1, j]
  diag = jnp.concatenate([inf, d2[:-1]])  # C[i−1, j−1]
  c = jnp.minimum(jnp.minimum(up, d1) + cost, diag + 2.0 * cost)  # d1[i] = C[i, j−1]
  c = jnp.where((k == 0) & (i == 0), cost, c)  # C[0, 0] = d_00
  c = jnp.where((j >= 0) & (j < t) & (i < length), c, jnp.full_like(c, jnp.inf))
  last = jnp.where(jnp.arange(t) == k - (length - 1), c[length - 1], last)
  return (c, d1, last), None


def last_row(query: jax.Array, reference: jax.Array, length: jax.Array) -> jax.Array:
  """C[length−1, :] of the accumulated costs of query [Tq, d] (first ``length`` rows) vs reference [T, d] → [T]."""
  tq, t = query.shape[0], reference.shape[0]
  init = (jnp.full((tq,), jnp.inf, query.dtype), jnp.full((tq,), jnp.inf, query.dtype),
          jnp.full((t,), jnp.inf, query.dtype))
  step = functools.partial(_diagonal, query=query, reference=reference, length=length)
  (_, _, last), _ = jax.lax.scan(step, init, jnp.arange(tq + t - 1))
  return last


def open_end_dtw(query: jax.Array, reference: jax.Array, length: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Open-end DTW: (t*, normalised distance) with t* the reference frame (0-based int32) where the query ends."""
  row = last_row(query, reference, length)
  norm = row / (length + 1 + jnp.arange(row.shape[0])).astype(row.dtype)
  t_star = jnp.argmin(norm).astype(jnp.int32)
  return t_star, norm[t_star]


def dtw_distance(a: jax.Array, b: jax.Array) -> jax.Array:
  """Closed-end symmetric1 DTW distance between whole sequences a [Ta, d] and b [Tb, d]."""
  return last_row(a, b, jnp.asarray(a.shape[0]))[-1]
