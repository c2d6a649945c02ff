"""Control flow that stays control flow under `jax.vmap`.

`jax.lax.cond` with a batched predicate becomes a `select` that runs both branches for
every run of the batch, and a `while_loop` with one becomes a masked loop. Where one
branch is a shortcut valid only when a condition holds and the other is always valid, the
batch can instead ask whether the condition holds for *every* run (`every_run`) and branch
once (`uniform_cond`): the cost of a vmapped sweep then follows its slowest run, as the
capacity buckets (`train.bucketed_run`) and `solvers.prefix_masked_solve` do.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


@jax.custom_batching.custom_vmap
def every_run(x):
  """bool []: `x`, and under `jax.vmap` whether `x` holds for every run of the batch, as
  one unbatched value (so a `while_loop` or `cond` on it stays one loop or one branch)."""
  return x


@every_run.def_vmap
def _every_run_vmap(axis_size, in_batched, x):
  del axis_size
  return every_run(jnp.all(x, axis=0) if in_batched[0] else x), False  # nested vmaps reduce level by level


def uniform_cond(pred, shortcut, general, *operands):
  """``shortcut(*operands)`` if `pred`, else ``general(*operands)``, where `general` is always
  right and `shortcut` gives the same value (up to float rounding) whenever `pred` holds.

  Unbatched it is `jax.lax.cond`. Under `jax.vmap` the shortcut is taken for the whole
  batch when every run's `pred` holds (`every_run`) and `general` otherwise; a plain `cond`
  on a batched predicate would run both for every run.
  """
  return jax.lax.cond(every_run(pred), shortcut, general, *operands)
