"""Control flow that stays control flow under `jax.vmap`.

`jax.lax.cond` with a batched predicate becomes a `select` that runs both branches for
every run of the batch. Where one branch is a shortcut that is valid only when a condition
holds and the other is always valid, the batch can instead take the shortcut when it holds
for every run (`uniform_cond`): the cost of a vmapped sweep then follows its slowest run,
as `solvers.prefix_masked_solve` does for its factor sizes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import custom_batching


def uniform_cond(pred, shortcut, general, *operands):
  """``shortcut(*operands)`` if `pred`, else ``general(*operands)``, where `general` is always
  right and `shortcut` gives the same value (up to float rounding) whenever `pred` holds.

  Unbatched it is `jax.lax.cond`. Under `jax.vmap` with a batched `pred` the shortcut is
  taken for the whole batch when every run's `pred` holds and `general` otherwise (a plain
  `cond` would run both for every run); nested vmaps reduce over every batch axis.

  Args:
    pred: a boolean scalar.
    shortcut, general: functions of the operands returning the same pytree structure.
    *operands: pytrees of arrays; every value the branches read that may be batched
      (traced) must be passed here, not closed over.
  """

  @custom_batching.custom_vmap
  def run(pred, operands):
    return jax.lax.cond(pred, shortcut, general, *operands)

  @run.def_vmap
  def batched(axis_size, in_batched, pred, operands):
    pred_batched, operands_batched = in_batched
    if pred_batched:
      pred = jnp.all(pred)
    operands = jax.tree.map(lambda x, b: x if b else jnp.broadcast_to(x, (axis_size, *jnp.shape(x))), operands,
                            operands_batched)
    # uniform_cond again, not lax.cond: under an outer vmap its rule reduces that axis too.
    out = uniform_cond(pred, jax.vmap(shortcut), jax.vmap(general), *operands)
    return out, jax.tree.map(lambda _: True, out)

  return run(pred, operands)
