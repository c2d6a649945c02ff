"""Fixed-capacity sample-reuse buffer (thesis eqs. 3.24–3.25, Alg. 4 line 4, Alg. 6).

Every iteration appends its I·J transitions; all iterations' samples are kept and the
learners refit over all of them. The capacity T·I·J is static, so the buffer has one
shape for the whole run; `size` says how many rows are valid. Rows are written in
iteration order, so the rows of iteration k are [k·I·J, (k+1)·I·J).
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
  data: Transitions  # [capacity, ...]
  size: jax.Array  # int32 [], number of valid rows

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
  return Buffer(data=data, size=jnp.zeros((), jnp.int32))


def buffer_add(buffer: Buffer, batch: Transitions) -> Buffer:
  """Appends a batch at row `size` (the caller sizes the buffer so it never overflows;
  `dynamic_update_slice` would clamp the offset instead of overwriting).

  The batch's shapes are checked against the buffer's when traced (chex): a batch of
  another observation size or with a non-scalar reward fails here, naming the arrays,
  instead of deep inside `dynamic_update_slice`."""
  n = batch.action.shape[0]
  chex.assert_rank([batch.obs, batch.action, batch.reward, batch.next_obs], [2, 1, 1, 2])
  chex.assert_equal_shape([batch.obs, batch.next_obs])
  chex.assert_equal_shape_prefix([batch.obs, batch.action, batch.reward], 1)
  chex.assert_equal_shape_suffix([batch.obs, buffer.data.obs], 1)
  data = jax.tree.map(
    lambda buf, new: jax.lax.dynamic_update_slice_in_dim(buf, new.astype(buf.dtype), buffer.size, 0),
    buffer.data,
    batch,
  )
  return Buffer(data=data, size=buffer.size + jnp.int32(n))


def buffer_valid_mask(buffer: Buffer) -> jax.Array:
  """[capacity] bool, True on rows that hold samples."""
  return jnp.arange(buffer.capacity) < buffer.size
