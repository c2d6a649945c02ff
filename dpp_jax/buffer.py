"""Fixed-capacity sample-reuse buffer (thesis eqs. 3.24–3.25, Alg. 4 line 4, Alg. 6).

Every iteration appends its I·J transitions; all iterations' samples are kept and the
learners refit over all of them. The capacity T·I·J is static, so the buffer has one
shape for the whole run; `size` says how many rows are filled. Rows are written in
iteration order, so the rows of iteration k are [k·I·J, (k+1)·I·J).

Quarantine of non-finite samples. A row (s, a, r, s') whose observation, reward or next
observation holds a NaN or ±Inf (a sensor glitch, an env that blew up) is *quarantined*
when it enters the buffer (`buffer_add`, `buffer_replace`): its float values are stored as
zeros and `Buffer.valid` is False there. The row keeps its place (row k·I·J + n is still
sample n of iteration k, and `size` still counts it), but every learner leaves it out of
every fit: over the buffer through `buffer_valid_mask` (valid & row < size, the one mask
all learners use where they once used ``arange(capacity) < size``), and for the
iteration's new batch through `newest_rows` (the batch as the buffer holds it, with its
mask): no dictionary or active-set candidate, no row of an incremental Gram, no term of
the Bellman error. The loops count the excluded rows of each iteration in the
``quarantined`` metric; a quarantined sample alone does not raise the ``nan`` flag, so
one bad env step no longer ends a run's learning.

Design. Zeros as well as a mask: the learners weight rows by 0/1 inside matmuls, and
0·NaN = NaN, so a masked NaN would still poison ΦᵀΦ; with the values zeroed no NaN can
reach any product and no learner has to special-case the data. A per-row array kept in
the buffer, rather than a finiteness test at fit time: once zeroed, a row would look like
a valid sample at the origin, and the buffer is what checkpoints save, so the exclusion
survives a resume. Runs with all-finite data compute the same values as before (every mask is all
True), and `newest_rows` and `valid_mean` are written so that XLA compiles the same
arithmetic too (their docstrings say how). Measured on the CPU against the code before the
quarantine (the toy line world; all ten learners; single, chunked, host-loop, vmapped
and kept-best runs and Algorithm 3 with reuse): identical arrays, except Algorithm 3
without reuse (`buffer_replace` zeroes the batch the learner then reads directly) and one
metric (LULSPI's Bellman error in an unbatched run), which differ in the last float bits.
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp


class Transitions(NamedTuple):
  """A batch of transitions (s, a, r, s'); leading axis N.

  Attributes:
    obs: [N, d_s] observation s_t.
    action: [N] int32 action index a_t.
    reward: [N] reward r of the move (s_t, a_t) -> s_{t+1}.
    next_obs: [N, d_s] observation s_{t+1}.
  """

  obs: jax.Array
  action: jax.Array
  reward: jax.Array
  next_obs: jax.Array


class Buffer(NamedTuple):
  """The sample-reuse buffer (module docstring).

  Attributes:
    data: the `Transitions` rows, [capacity, ...]; quarantined rows hold zeros.
    size: int32 [], number of filled rows (quarantined ones included).
    valid: [capacity] bool, False on quarantined rows (and on rows not yet filled). None
      means every filled row is valid (a buffer built by hand, e.g. ``Buffer(data,
      size)``); `buffer_valid_mask` reads it either way.
  """

  data: Transitions  # [capacity, ...]
  size: jax.Array  # int32 [], number of filled rows
  valid: jax.Array | None = None  # [capacity] bool, False on quarantined rows

  @property
  def capacity(self) -> int:
    return int(self.data.action.shape[0])


def buffer_init(capacity: int, obs_size: int, dtype=None) -> Buffer:
  dtype = dtype or jnp.result_type(float)
  data = Transitions(
    obs=jnp.zeros((capacity, obs_size), dtype),
    action=jnp.zeros((capacity,), jnp.int32),
    reward=jnp.zeros((capacity,), dtype),
    next_obs=jnp.zeros((capacity, obs_size), dtype),
  )
  return Buffer(data=data, size=jnp.zeros((), jnp.int32), valid=jnp.zeros((capacity,), bool))


def finite_rows(batch: Transitions) -> jax.Array:
  """[N] bool: the rows whose obs, reward and next_obs are all finite (the action is an
  integer index and always is)."""
  def rows_finite(x):
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.inexact):
      return jnp.ones(x.shape[:1], bool)
    return jnp.all(jnp.isfinite(x).reshape(x.shape[0], -1), axis=1)

  return rows_finite(batch.obs) & rows_finite(batch.reward) & rows_finite(batch.next_obs)


def zero_invalid(batch: Transitions, valid) -> Transitions:
  """The batch with the float values of the rows where `valid` [N] is False set to 0
  (`jnp.where`, not a product: 0·NaN is NaN). Unchanged where valid."""
  def clean(x):
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.inexact):
      return x
    return jnp.where(valid.reshape(valid.shape + (1,) * (x.ndim - 1)), x, jnp.zeros((), x.dtype))

  return Transitions(obs=clean(batch.obs), action=batch.action, reward=clean(batch.reward),
                     next_obs=clean(batch.next_obs))


def quarantine(batch: Transitions) -> tuple[Transitions, jax.Array]:
  """(the batch with its non-finite rows zeroed, [N] bool valid): what the buffer stores."""
  valid = finite_rows(batch)
  return zero_invalid(batch, valid), valid


def _check_batch(buffer: Buffer, batch: Transitions) -> None:
  chex.assert_rank([batch.obs, batch.action, batch.reward, batch.next_obs], [2, 1, 1, 2])
  chex.assert_equal_shape([batch.obs, batch.next_obs])
  chex.assert_equal_shape_prefix([batch.obs, batch.action, batch.reward], 1)
  chex.assert_equal_shape_suffix([batch.obs, buffer.data.obs], 1)


def buffer_add(buffer: Buffer, batch: Transitions) -> Buffer:
  """Appends a batch at row `size`, its non-finite rows quarantined (module docstring; the
  caller sizes the buffer so it never overflows: `dynamic_update_slice` would clamp the
  offset instead of overwriting).

  The batch's shapes are checked against the buffer's when traced (chex): a batch of
  another observation size or with a non-scalar reward fails here, naming the arrays,
  instead of deep inside `dynamic_update_slice`."""
  n = batch.action.shape[0]
  _check_batch(buffer, batch)
  batch = Transitions(*(jnp.asarray(new).astype(buf.dtype) for buf, new in zip(buffer.data, batch)))
  clean, valid = quarantine(batch)
  data = jax.tree.map(lambda buf, new: jax.lax.dynamic_update_slice_in_dim(buf, new, buffer.size, 0), buffer.data,
                      clean)
  old_valid = buffer_valid_mask(buffer)
  return Buffer(data=data, size=buffer.size + jnp.int32(n),
                valid=jax.lax.dynamic_update_slice_in_dim(old_valid, valid, buffer.size, 0))


def buffer_replace(batch: Transitions) -> Buffer:
  """A buffer holding just `batch` (Algorithm 3 without reuse), quarantined as `buffer_add`."""
  clean, valid = quarantine(batch)
  return Buffer(data=clean, size=jnp.int32(batch.action.shape[0]), valid=valid)


def filled_mask(buffer: Buffer) -> jax.Array:
  """[capacity] bool, True on the filled rows (row < size), quarantined ones included."""
  return jnp.arange(buffer.capacity, dtype=jnp.int32) < buffer.size


def valid_mean(total, count, filled):
  """total / max(count, 1) for a sum `total` over `count` valid rows out of `filled`
  filled ones, written as (total·c) / max(filled, 1) with the factor
  c = 1 + (filled − count) / max(count, 1), exactly 1 when no row is quarantined.

  Why so roundabout: all-finite runs keep their results bit for bit. `filled` derives
  from `Buffer.size` alone, which a vmapped sweep does not batch, and XLA turns a division
  by such an unbatched scalar (used once) into a product with its reciprocal; a division
  by the batched `count` would round differently. The factor multiplies the sum, before that
  product, so the last operation is the one the code had (a factor after it would change
  how the compiler fuses the product into a following subtraction), and it does not
  reuse max(filled, 1), which would keep XLA from the rewrite."""
  correction = 1.0 + (filled - count) / jnp.maximum(count, 1.0)
  return total * correction / jnp.maximum(filled, 1.0)


def buffer_valid_mask(buffer: Buffer) -> jax.Array:
  """[capacity] bool, True on the rows every fit uses: filled (row < size) and not
  quarantined (`Buffer.valid`)."""
  filled = filled_mask(buffer)
  return filled if buffer.valid is None else filled & buffer.valid


def newest_rows(buffer: Buffer, n: int) -> tuple[Transitions, jax.Array]:
  """(the buffer's newest `n` rows [size − n, size) as it holds them, [n] bool their
  `buffer_valid_mask`): the iteration's new batch as the learners read it.

  `Learner.fit` receives the batch as the buffer's newest rows (the loops append it just
  before the fit; `learners.kernel`'s incremental Gram has always relied on it), so the
  learners take its values from the buffer: quarantined rows are zeros there, and the
  mask leaves them out (dictionary growth, the new rows of an incremental Gram, the
  Bellman error). Reading the stored rows rather than masking the batch also keeps the
  compiled arithmetic of an all-finite run unchanged (a `jnp.where` on the batch changes
  how XLA fuses the kernel evaluations after it, and with that their last bits)."""
  start = buffer.size - jnp.int32(n)
  rows = Transitions(*(jax.lax.dynamic_slice_in_dim(x, start, n, 0) for x in buffer.data))
  return rows, jax.lax.dynamic_slice_in_dim(buffer_valid_mask(buffer), start, n, 0)


def batch_valid_mask(buffer: Buffer, batch: Transitions) -> jax.Array:
  """[N] bool, True on the rows of the iteration's `batch` (the buffer's newest N rows,
  `newest_rows`) that the fit used: False on the quarantined ones."""
  return newest_rows(buffer, batch.action.shape[0])[1]


def masked_mean(x, mask):
  """Σ_{mask} x / #mask over [N] values (NaN when no entry is valid); the masked-out
  entries never enter the sum.

  Written as mean(where(mask, x, 0))·(N / #mask) so that it equals `jnp.mean(x)` bit for
  bit when every entry is valid (the factor is then exactly 1): XLA turns jnp.mean's
  division by the static N into a product with 1/N, which a division by the traced count
  would not reproduce in the last bit."""
  n = x.shape[0]
  count = jnp.sum(mask).astype(x.dtype)
  return jnp.mean(jnp.where(mask, x, jnp.zeros((), x.dtype))) * (jnp.asarray(n, x.dtype) / count)
