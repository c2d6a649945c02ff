"""Batched rollout helpers shared by the MJX env tests (finger, bottle cap)."""

import jax
import jax.numpy as jnp


def batched_rollouts(env):
  """Jitted (params, states [B], actions [B, T]) → (states, rewards, obs), each [B, T, ...].

  One jitted function per env, so a test can count its compilations (``_cache_size``).
  """

  def one(params, state, actions):
    def body(s, a):
      s2, r = env.step(params, s, a)
      return s2, (s2, r, env.observe(params, s2))

    return jax.lax.scan(body, state, actions)[1]

  return jax.jit(jax.vmap(one, in_axes=(None, 0, 0)))


def broadcast_batch(state, n: int):
  """A state pytree repeated n times along a new leading axis."""
  return jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), state)
