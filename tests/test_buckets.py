"""Capacity buckets (KernelExecution.buckets, train.bucketed_run): a run whose iterations
move up a ladder of capacities as its dictionary grows equals the run at full capacity,
alone and under vmap, and the smaller buckets really run on the smaller state."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpp_jax.hparams import HParams
from dpp_jax.learners import kdpp, klspe, klspi
from dpp_jax.learners.kernel_exec import KernelExecution, capacity_ladder, resize_state
from dpp_jax.sweep import make_sweep
from dpp_jax.batching import every_run
from dpp_jax.train import TrainConfig, make_train, make_trainer
from toy_env import LineWorld

FACTORIES = {"kdpp": kdpp, "klspi": klspi, "klspe": klspe}
HP = HParams(eta=1.0, eta_explore=1.0, gamma=0.9, sigma=0.1, tol=0.05, state_bandwidth=0.5, beta=0.5)
CONFIG = TrainConfig(iterations=6, rollouts=1, steps=6)  # 6 candidates per iteration


def test_capacity_ladder():
  assert capacity_ladder(4096, 256) == (256, 1024, 4096)
  assert capacity_ladder(1000, 256) == (256, 1000)
  assert capacity_ladder(256, 256) == (256,)
  assert capacity_ladder(4096, 0) == (4096,)
  assert kdpp(LineWorld().spec, capacity=1024).capacity is None  # the default 1024: one bucket, no plan
  assert kdpp(LineWorld().spec, capacity=4096).capacity.ladder == (1024, 4096)


@pytest.mark.parametrize("buckets", [-1, 1.5, True, "256"])
def test_bad_buckets_are_refused(buckets):
  with pytest.raises(ValueError, match="buckets must be an integer >= 0"):
    KernelExecution(buckets=buckets)


def test_resize_is_exact_both_ways():
  env = LineWorld()
  learner = kdpp(env.spec, capacity=32, execution=KernelExecution(buckets=0))
  train = jax.jit(make_train(env, learner, TrainConfig(iterations=2, rollouts=2, steps=8)))
  state = train(jax.random.PRNGKey(0), HP.as_arrays())[0].learner_state
  size = int(state.dictionary.size)
  assert 0 < size < 30
  small = resize_state(state, size + 2)
  assert small.gram.shape == (size + 2, size + 2)
  # bit-equal by construction: a slice and a pad
  jax.tree.map(np.testing.assert_array_equal, resize_state(small, 32), state)


def test_every_run_is_one_unbatched_value():
  x = jnp.array([[1.0, 2.0], [3.0, -1.0]])
  assert bool(every_run(jnp.bool_(True)))
  np.testing.assert_array_equal(jax.vmap(lambda v: every_run(v > 0))(x[0]), [True, True])
  np.testing.assert_array_equal(jax.vmap(jax.vmap(lambda v: every_run(v > 0)))(x), [[False] * 2] * 2)
  # A while loop on it stays one loop: no reduction of a batched predicate in its cond.
  loop = lambda v: jax.lax.while_loop(lambda c: every_run(c[0] < 3), lambda c: (c[0] + 1, c[1] * v), (0, v))[1]
  jaxpr = jax.make_jaxpr(jax.vmap(loop))(x[0])
  assert "reduce_or" not in str(jaxpr), jaxpr
  np.testing.assert_allclose(jax.vmap(loop)(x[0]), x[0] ** 4)


def _run(env, algo, buckets, seeds, gram="incremental", **overrides):
  learner = FACTORIES[algo](env.spec, capacity=32, execution=KernelExecution(buckets=buckets, gram=gram), **overrides)
  sweep = make_sweep(HP, seeds, {"tol": [0.02, 0.3]})  # two TOLs: unequal dictionary sizes in one batch
  final, metrics = jax.jit(jax.vmap(make_train(env, learner, CONFIG)))(sweep.keys, sweep.hparams)
  return final.learner_state, metrics


@pytest.mark.parametrize("algo,overrides", [("kdpp", {}), ("klspi", {}),
                                            ("klspe", {"prior": "min", "ridge": "sor", "gram": "full"})])
def test_bucketed_runs_equal_full_capacity(x64, algo, overrides):
  """A vmapped sweep (2 seeds × 2 TOL) on the ladder 2, 8, 32 against capacity 32 without
  buckets: the same dictionaries, weights and metrics (float64: rounding stays ~1e-12)."""
  env = LineWorld()
  full, m_full = _run(env, algo, 0, [0, 1], **overrides)
  bucketed, m_bucketed = _run(env, algo, 2, [0, 1], **overrides)
  sizes = np.asarray(m_full["dictionary_size"])
  # Iteration 0 overflows bucket 2 and is repeated; 8 and 32 hold the rest.
  assert sizes[:, 0].max() > 2 and sizes.max() > 8, sizes
  np.testing.assert_array_equal(m_bucketed["dictionary_size"], sizes)
  np.testing.assert_array_equal(bucketed.dictionary.points, full.dictionary.points)  # copies of the samples
  np.testing.assert_array_equal(bucketed.dictionary.chol.shape, full.dictionary.chol.shape)
  np.testing.assert_allclose(bucketed.dictionary.chol, full.dictionary.chol, atol=1e-12)
  np.testing.assert_allclose(bucketed.alpha, full.alpha, rtol=1e-8, atol=1e-8 * np.abs(full.alpha).max())
  np.testing.assert_allclose(bucketed.gram, full.gram, rtol=1e-10, atol=1e-10)
  assert sorted(m_bucketed) == sorted(m_full)
  for key in ("test_reward", "bellman_error", "target_std", "explore_reward"):
    np.testing.assert_allclose(m_bucketed[key], m_full[key], rtol=1e-7, atol=1e-9, err_msg=key)


def test_chunks_and_a_resumed_large_state(x64):
  """`run` in chunks (as the checkpoints call it) equals one `train`, and a state whose
  dictionary no longer fits the small buckets skips them."""
  env = LineWorld()
  learner = kdpp(env.spec, capacity=32, execution=KernelExecution(buckets=2))
  trainer = make_trainer(env, learner, CONFIG)
  hp = HP.as_arrays()
  whole, m_whole = jax.jit(trainer.train)(jax.random.PRNGKey(3), hp)
  run = jax.jit(trainer.run, static_argnums=2)
  state = jax.jit(trainer.init)(jax.random.PRNGKey(3), hp)
  state, m1 = run(state, hp, 4)
  assert int(state.learner_state.dictionary.size) >= 8  # the second chunk cannot use bucket 8
  state, m2 = run(state, hp, 2)
  # Two different programs (4 + 2 iterations with a bucket switch, against 6 in one scan):
  # integers exact, floats to float64 rounding. At LLVM -O2 they are bit-identical; at the
  # tests' -O1 a Gram entry differs in its last bit. A wrong bucket would differ by far more.
  def same(x, y, err_msg=""):
    x, y = np.asarray(x), np.asarray(y)
    if np.issubdtype(x.dtype, np.floating):
      np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-14, err_msg=err_msg)
    else:
      np.testing.assert_array_equal(x, y, err_msg=err_msg)

  jax.tree.map(same, state, whole)
  for key in m_whole:
    same(np.concatenate([m1[key], m2[key]]), m_whole[key], err_msg=key)


def test_small_buckets_never_read_the_unused_slots():
  """A NaN in a slot beyond the first buckets: the iterations there never see it (at full
  capacity the masked solve multiplies it by 0 and the fit goes non-finite)."""
  env = LineWorld()
  sweep = make_sweep(HP, [0, 1])
  flags = {}
  for buckets in (0, 16):
    learner = kdpp(env.spec, capacity=64, execution=KernelExecution(buckets=buckets))
    trainer = make_trainer(env, learner, TrainConfig(iterations=2, rollouts=1, steps=4))
    state = jax.vmap(trainer.init)(sweep.keys, sweep.hparams)
    ls = state.learner_state
    state = state._replace(learner_state=ls._replace(gram=ls.gram.at[:, 63, 63].set(jnp.nan)))
    _, metrics = jax.jit(jax.vmap(trainer.run, in_axes=(0, 0, None)), static_argnums=2)(state, sweep.hparams, 2)
    flags[buckets] = np.asarray(metrics["nan"])
  assert flags[0].all() and not flags[16].any(), flags


def test_checkpoints_do_not_compare_buckets():
  """Buckets change how a fit is computed, not its state: a run resumes under another value
  (the capacity, which changes the state, is still compared)."""
  from dpp_jax import checkpoint as ck
  env = LineWorld()
  config = TrainConfig(iterations=2, rollouts=1, steps=4)

  def meta(buckets=1024, **kw):
    return ck.run_meta(env, kdpp(env.spec, execution=KernelExecution(buckets=buckets), **kw), config, HP, seeds=[0])

  assert ck.meta_differences(meta(capacity=64, buckets=0), meta(capacity=64, buckets=8)) == []
  assert ck.meta_differences(meta(capacity=64), meta(capacity=32)) == ["learner_config.capacity: saved 64, now 32"]
