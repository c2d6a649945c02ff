"""`batching.uniform_cond`: control flow that stays control flow under vmap."""

import jax
import jax.numpy as jnp
import numpy as np

from dpp_jax.batching import uniform_cond

# Branches told apart by their values (in use they agree wherever the shortcut is taken).
# Small integer-valued floats: x ± y is exact, so the tests below compare bit for bit.
SHORTCUT = lambda x, y: {"out": x + y}  # noqa: E731
GENERAL = lambda x, y: {"out": x - y}  # noqa: E731


def test_unbatched_is_cond():
  x, y = jnp.arange(3.0), jnp.ones(3)
  np.testing.assert_array_equal(uniform_cond(True, SHORTCUT, GENERAL, x, y)["out"], x + y)
  np.testing.assert_array_equal(uniform_cond(False, SHORTCUT, GENERAL, x, y)["out"], x - y)
  np.testing.assert_array_equal(jax.jit(lambda p: uniform_cond(p, SHORTCUT, GENERAL, x, y))(False)["out"], x - y)


def test_vmap_takes_the_shortcut_only_if_every_run_may():
  x, y = jnp.arange(6.0).reshape(2, 3), jnp.ones(3)
  f = jax.jit(jax.vmap(lambda p, x: uniform_cond(p, SHORTCUT, GENERAL, x, y)))
  np.testing.assert_array_equal(f(jnp.array([True, True]), x)["out"], x + 1)
  np.testing.assert_array_equal(f(jnp.array([True, False]), x)["out"], x - 1)  # one run may not: general for all
  np.testing.assert_array_equal(f(jnp.array([False, False]), x)["out"], x - 1)
  # an unbatched predicate with batched operands, and two nested vmaps (every axis reduced)
  g = jax.vmap(lambda x: uniform_cond(True, SHORTCUT, GENERAL, x, y))
  np.testing.assert_array_equal(g(x)["out"], x + 1)
  nested = jax.jit(jax.vmap(jax.vmap(lambda p, x: uniform_cond(p, SHORTCUT, GENERAL, x, y))))
  xs = jnp.arange(12.0).reshape(2, 2, 3)
  np.testing.assert_array_equal(nested(jnp.ones((2, 2), bool), xs)["out"], xs + 1)
  np.testing.assert_array_equal(nested(jnp.array([[True, True], [True, False]]), xs)["out"], xs - 1)


def test_vmapped_program_keeps_a_conditional():
  """A plain cond with a batched predicate lowers to a select over both branches."""
  x = jnp.ones((4, 3))
  hlo = jax.jit(jax.vmap(lambda p, x: uniform_cond(p, SHORTCUT, GENERAL, x, x))).lower(jnp.ones(4, bool), x).as_text()
  assert "stablehlo.case" in hlo or "stablehlo.if" in hlo
