"""Non-finite samples are quarantined (dpp_jax/buffer.py): one bad env step no longer ends
a run's learning.

A NaN (or ±inf) in a sample's observation, reward or next observation is stored as zeros
with `Buffer.valid` False, left out of every fit by every learner family and counted in
the loops' ``quarantined`` metric; the ``nan`` flag is not raised by it. The runs below
inject one bad value at one step of one iteration (tests/toy_env.py: `nan_collect`,
`HostNaNLineWorld`) and check, per family (kernel, linear, local-update, deep), that
  - ``quarantined`` is 1 in that iteration and 0 in every other, ``nan`` never rises;
  - the later fits are accepted (the weights move after the bad iteration and stay finite);
  - the bad value never enters a computation: a NaN reward and an +inf next observation
    in the same row give the same run (the row is dropped whole either way; the same
    samples bit for bit, the floats computed from them to rounding: two programs);
  - a kernel dictionary never holds a non-finite point.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpp_jax import checkpoint as ck
from dpp_jax.buffer import (Buffer, Transitions, batch_valid_mask, buffer_add, buffer_init, buffer_replace,
                            buffer_valid_mask, masked_mean, newest_rows)
from dpp_jax.chunked import train_with_checkpoints
from scripts.studies.evaluation import make_replay_fits
from dpp_jax.features import rbf_grid
from dpp_jax.hparams import HParams
from dpp_jax.host import make_host_trainer
from dpp_jax.learners import KernelExecution, deep_dpp, kdpp, klspi, ludpp, lspi, sadpp
from dpp_jax.train import TrainConfig, make_trainer
from dpp_jax.train_sampled import SampledConfig, make_sampled_train
from toy_env import HostNaNLineWorld, LineState, LineWorld, nan_collect

ENV = LineWorld()
SPEC = ENV.spec
CFG = TrainConfig(iterations=6, rollouts=3, steps=20)
N = CFG.samples_per_iteration
HP = HParams(eta=1.0, eta_explore=1.0, gamma=0.9, sigma=0.1, tol=0.05, learning_rate=1e-2)
BAD_ITERATION, BAD_ROW = 2, 5
GRID = rbf_grid(SPEC, low=-1, high=1, per_state_dim=11)
LEARNERS = {
  "kdpp": lambda: kdpp(SPEC, capacity=64),
  "klspi": lambda: klspi(SPEC, capacity=64),
  "sadpp": lambda: sadpp(SPEC, grid=GRID),
  "lspi_dual": lambda: lspi(SPEC, grid=GRID, solver="dual", capacity=CFG.buffer_capacity),
  "ludpp": lambda: ludpp(SPEC, grid=GRID, num_nearest=2, capacity=64),
  "deep_dpp": lambda: deep_dpp(SPEC, hidden=(16,), steps=30, batch_size=16),
}


def _weights(learner_state):
  return [np.asarray(x) for x in jax.tree.leaves(learner_state) if jnp.issubdtype(x.dtype, jnp.inexact)]


def _two_halves(learner, collect):
  """Iterations 0–2 (the bad sample in iteration 2) and 3–5 as two calls of one program."""
  trainer = make_trainer(ENV, learner, CFG, collect=collect)
  run = jax.jit(trainer.run, static_argnums=2)
  hp = HP.as_arrays()
  first, m1 = run(trainer.init(jax.random.PRNGKey(0), hp), hp, 3)
  last, m2 = run(first, hp, 3)
  return first, last, {k: np.concatenate([np.asarray(m1[k]), np.asarray(m2[k])]) for k in m1}


# ----------------------------------------------------------------------------- the buffer


def test_buffer_add_quarantines_nonfinite_rows_as_zeros():
  obs = jnp.arange(8.0).reshape(4, 2)
  batch = Transitions(obs.at[1, 0].set(jnp.nan), jnp.arange(4, dtype=jnp.int32),
                      jnp.asarray([1.0, 2.0, jnp.inf, 4.0]), (obs + 1).at[3, 1].set(-jnp.inf))
  buffer = buffer_add(buffer_add(buffer_init(12, 2), batch), batch)
  want = np.asarray([True, False, False, False] * 2 + [False] * 4)
  np.testing.assert_array_equal(buffer.valid, want)
  np.testing.assert_array_equal(buffer_valid_mask(buffer), want)
  assert int(buffer.size) == 8  # the rows keep their places
  for x in (buffer.data.obs, buffer.data.reward, buffer.data.next_obs):
    assert np.isfinite(np.asarray(x)).all()
    assert not np.asarray(x)[1:4].any() and not np.asarray(x)[5:8].any()  # zeros, not a product
  np.testing.assert_array_equal(buffer.data.obs[0], obs[0])
  np.testing.assert_array_equal(buffer.data.action[:4], batch.action)  # actions are kept
  rows, valid = newest_rows(buffer, 4)
  np.testing.assert_array_equal(valid, want[4:8])
  np.testing.assert_array_equal(rows.reward, buffer.data.reward[4:8])
  np.testing.assert_array_equal(batch_valid_mask(buffer, batch), want[4:8])
  alone = buffer_replace(batch)  # Algorithm 3 without reuse
  np.testing.assert_array_equal(alone.valid, want[:4])
  assert np.isfinite(np.asarray(alone.data.reward)).all()
  # A buffer built by hand without `valid` counts every filled row.
  np.testing.assert_array_equal(buffer_valid_mask(Buffer(buffer.data, jnp.int32(3))), np.arange(12) < 3)


def test_masked_mean_is_jnp_mean_when_nothing_is_masked():
  rng = np.random.default_rng(0)
  mean, masked = jax.jit(jnp.mean), jax.jit(masked_mean)
  for n in (7, 60, 300, 4096):
    x = jnp.asarray(rng.normal(size=n) * 10, jnp.float32)
    # Exact: masked_mean's documented promise (dpp_jax/buffer.py): the select is the identity
    # and the factor N / #mask is exactly 1, so it is jnp.mean's reduction of the same values.
    assert mean(x) == masked(x, jnp.ones(n, bool))
  x = jnp.asarray([1.0, jnp.nan, 3.0])
  assert float(masked(x, jnp.asarray([True, False, True]))) == 2.0
  assert np.isnan(float(masked(x, jnp.zeros(3, bool))))  # no valid entry: NaN, not 0


# ----------------------------------------------------------------------------- one per family


@pytest.mark.parametrize("name", list(LEARNERS))
def test_a_nan_sample_is_quarantined_and_learning_goes_on(name):
  learner = LEARNERS[name]()
  first, last, m = _two_halves(learner, nan_collect(BAD_ITERATION, BAD_ROW, "reward"))
  want = np.zeros(CFG.iterations, np.int32)
  want[BAD_ITERATION] = 1
  np.testing.assert_array_equal(m["quarantined"], want)
  assert not m["nan"].any(), m["nan"]  # a quarantined sample alone raises no flag
  assert np.isfinite(m["bellman_error"]).all() and np.isfinite(m["explore_reward"]).all()
  for w in _weights(last.learner_state):
    assert np.isfinite(w).all()
  # The fits after the bad iteration were accepted: the weights moved.
  assert any(not np.array_equal(a, b) for a, b in zip(_weights(first.learner_state), _weights(last.learner_state)))
  bad = BAD_ITERATION * N + BAD_ROW
  valid = np.asarray(last.buffer.valid)
  assert not valid[bad] and valid[: CFG.buffer_capacity].sum() == CFG.buffer_capacity - 1
  assert np.asarray(last.buffer.data.reward)[bad] == 0.0 and np.isfinite(np.asarray(last.buffer.data.reward)).all()
  if name in ("kdpp", "klspi"):
    dictionary = last.learner_state.dictionary
    assert np.isfinite(np.asarray(dictionary.points)).all() and np.isfinite(np.asarray(dictionary.chol)).all()

  # The bad value never enters a computation: +inf in the row's next_obs instead of a NaN
  # reward quarantines the same row, and the whole run is the same. The two hooks make two
  # programs, which XLA may fuse, and so round, differently on another CPU: integers, flags
  # and the stored samples exactly, other floats to 1e-4 relative (~840 float32 ulps, what
  # the fits' solves make of a last-bit difference). A bad value that entered would leave a
  # NaN or inf (`last` is finite, checked above), and a changed sample or fit moves O(1).
  def same(a, b, err_msg=""):
    a, b = np.asarray(a), np.asarray(b)
    if np.issubdtype(a.dtype, np.floating):
      np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6, err_msg=err_msg)
    else:
      np.testing.assert_array_equal(a, b, err_msg=err_msg)

  _, other, m_other = _two_halves(learner, nan_collect(BAD_ITERATION, BAD_ROW, "next_obs", float("inf")))
  for a, b in zip(jax.tree.leaves(last), jax.tree.leaves(other)):
    same(a, b)
  # bit-equal by construction: the samples (the same actions; a line-world step is one
  # rounded addition, its reward products of it; the bad row zeroed)
  for field in ("obs", "reward", "next_obs"):
    np.testing.assert_array_equal(getattr(last.buffer.data, field), getattr(other.buffer.data, field), err_msg=field)
  for k in m:
    same(m[k], m_other[k], err_msg=k)


def test_a_nan_candidate_never_enters_the_dictionary_and_the_replay_repeats_the_run():
  """NaN observations in iteration 0, where the empty dictionary takes its first points:
  the dictionary holds finite points only; the fits replayed on the final buffer
  (`make_replay_fits`, which keeps `Buffer.valid`) give the run's weights."""
  learner = kdpp(SPEC, capacity=64)
  trainer = make_trainer(ENV, learner, CFG, collect=nan_collect(0, 0, "obs"))
  hp = HP.as_arrays()
  state, m = jax.jit(trainer.train)(jax.random.PRNGKey(0), hp)
  assert m["quarantined"].tolist() == [1, 0, 0, 0, 0, 0] and not np.asarray(m["nan"]).any()
  points = np.asarray(state.learner_state.dictionary.points)
  assert np.isfinite(points).all() and int(m["dictionary_size"][0]) > 0
  final, replayed = jax.jit(make_replay_fits(learner, CFG))(state.buffer, hp)
  # Two programs: XLA fuses the chunked sums over the samples differently in each, and the
  # solve amplifies the last bits (3e-4 relative seen with two batches per chunk).
  np.testing.assert_allclose(replayed["alpha"][-1], state.learner_state.alpha, rtol=1e-3, atol=1e-4)
  np.testing.assert_array_equal(final.dictionary.points, state.learner_state.dictionary.points)


def _far_batch(bad_field):
  """12 samples with s in [−1, −0.6] and one bad row (index 4) whose zeroed copy, s = 0,
  would lie far from all of them: a learner that took it as a candidate would show it."""
  rng = np.random.default_rng(1)
  obs = rng.uniform(-1.0, -0.6, (12, 1)).astype(np.float32)
  batch = Transitions(jnp.asarray(obs), jnp.asarray(rng.integers(0, 3, 12), jnp.int32),
                      jnp.asarray(rng.normal(size=12), jnp.float32), jnp.asarray(obs + 0.1))
  bad = getattr(batch, bad_field)
  bad = bad.at[4].set(jnp.nan) if bad.ndim == 1 else bad.at[4, 0].set(jnp.nan)
  return batch._replace(**{bad_field: bad}), jax.tree.map(lambda x: jnp.concatenate([x[:4], x[5:]]), batch)


@pytest.mark.parametrize("bad_field", ["obs", "reward"])
def test_quarantined_rows_are_no_dictionary_or_active_set_candidates(bad_field):
  """Kernel dictionary growth (ALD) and LUDPP's active set (NNS) from a batch with one
  quarantined row equal those from the batch without that row."""
  poisoned, clean = _far_batch(bad_field)
  hp = HP.as_arrays()
  kernel = kdpp(SPEC, capacity=32, execution=KernelExecution(gram="full"))
  # Jitted: one compile per learner for both batches (eagerly, each op of the fit compiles
  # on its own, ~80 s of the suite).
  fit = jax.jit(lambda b: kernel.fit(kernel.init(None, hp), buffer_add(buffer_init(12, 1), b), b, hp)[0])
  got, want = fit(poisoned), fit(clean)
  assert int(got.dictionary.size) == int(want.dictionary.size) > 0
  np.testing.assert_array_equal(got.dictionary.points, want.dictionary.points)
  assert np.asarray(got.dictionary.points)[: int(got.dictionary.size), 0].max() < -0.5 / 0.2  # nothing near s = 0
  local = ludpp(SPEC, grid=GRID, num_nearest=2, capacity=32)
  fit = jax.jit(lambda b: local.fit(local.init(None, hp), buffer_add(buffer_init(12, 1), b), b, hp))
  (got, m), (want, _) = fit(poisoned), fit(clean)
  assert int(got.active.size) == int(want.active.size) > 0 and not bool(m["nan"])
  np.testing.assert_array_equal(got.active.index, want.active.index)


def test_deep_minibatches_draw_only_valid_rows():
  """A buffer with every other row quarantined fits like the buffer of its valid rows
  alone: the u-th draw is the u-th valid row in both (a draw of a quarantined row, weight
  0, would shrink the minibatches and change the fit)."""
  rng = np.random.default_rng(0)
  n = 40
  obs = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
  batch = Transitions(jnp.asarray(obs), jnp.asarray(rng.integers(0, 3, n), jnp.int32),
                      jnp.asarray(rng.normal(size=n), jnp.float32), jnp.asarray(np.clip(obs + 0.1, -1, 1)))
  poisoned = batch._replace(reward=batch.reward.at[1::2].set(jnp.nan))
  keep = jax.tree.map(lambda x: x[0::2], batch)
  learner = deep_dpp(SPEC, hidden=(8,), steps=40, batch_size=8)
  hp = HP.as_arrays()
  state = learner.init(jax.random.PRNGKey(0), hp)
  fit = jax.jit(learner.fit)
  a, ma = fit(state, buffer_add(buffer_init(n, 1), poisoned), poisoned, hp)
  # the valid rows alone, padded to the same capacity, handed over as one batch of n/2 rows
  b, mb = fit(state, buffer_add(buffer_init(n, 1), keep), keep, hp)
  for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params)):
    np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-6)
  assert not bool(ma["nan"]) and np.isfinite(float(ma["bellman_error"]))
  rows = jnp.nonzero(buffer_valid_mask(buffer_add(buffer_init(n, 1), poisoned)), size=n, fill_value=0)[0]
  assert np.asarray(rows)[: n // 2].tolist() == list(range(0, n, 2))


# ----------------------------------------------------------------------------- the other loops


def test_sampled_states_with_nan_are_quarantined():
  """Algorithm 3 (no reuse: the buffer is replaced every iteration): a sampler that draws a
  NaN state now and then."""
  def sampler(params, key):
    x = jax.random.uniform(key, (), minval=-1.0, maxval=1.0)
    return LineState(x=jnp.where(x > 0.97, jnp.nan, x))  # ~1.5% of the states

  train = make_sampled_train(ENV, sadpp(SPEC, grid=GRID), SampledConfig(iterations=4, samples=200, steps=20), sampler)
  state, m = jax.jit(train)(jax.random.PRNGKey(0), HP.as_arrays())
  assert (np.asarray(m["quarantined"]) > 0).all() and not np.asarray(m["nan"]).any()
  assert int(m["quarantined"][-1]) == int((~np.asarray(state.buffer.valid)).sum())
  assert np.isfinite(np.asarray(state.learner_state.theta)).all()
  assert np.isfinite(np.asarray(m["explore_reward"])).all()


def test_the_host_loop_quarantines_like_the_compiled_loop():
  learner = kdpp(SPEC, capacity=64, prior="zero")
  per_iteration = N + CFG.steps
  env = HostNaNLineWorld(nan_step=BAD_ITERATION * per_iteration + BAD_ROW + 1)
  key, hp = jax.random.PRNGKey(0), HP.as_arrays()
  state, metrics = make_host_trainer(env, learner, CFG).train(key, hp)
  ref_state, ref = jax.jit(make_trainer(ENV, learner, CFG, collect=nan_collect(BAD_ITERATION, BAD_ROW)).train)(key, hp)
  assert set(metrics) == set(ref)
  want = [0, 0, 1, 0, 0, 0]
  assert metrics["quarantined"].tolist() == want and np.asarray(ref["quarantined"]).tolist() == want
  for name in ref:
    np.testing.assert_allclose(np.asarray(metrics[name], np.float64), np.asarray(ref[name], np.float64),
                               rtol=1e-5, atol=1e-5, err_msg=name)
  np.testing.assert_array_equal(state.buffer.valid, ref_state.buffer.valid)
  assert not metrics["nan"].any()

  # A NaN observation spoils two rows: the step's next_obs and the next step's obs.
  env = HostNaNLineWorld(nan_step=BAD_ITERATION * per_iteration + BAD_ROW + 1, field="obs")
  _, metrics = make_host_trainer(env, learner, CFG).train(key, hp)
  assert metrics["quarantined"].tolist() == [0, 0, 2, 0, 0, 0] and not metrics["nan"].any()


def test_a_run_with_a_quarantined_sample_resumes_exactly(tmp_path):
  """Kill-and-resume with a quarantined row in the saved buffer: saved after 3 iterations,
  restored into fresh objects and continued, it equals the run that never stopped."""
  learner = kdpp(SPEC, capacity=64)
  trainer = make_trainer(ENV, learner, CFG, collect=nan_collect(1, BAD_ROW))
  key, hp = jax.random.PRNGKey(0), HP.as_arrays()
  meta = ck.run_meta(ENV, learner, CFG, hp)
  init = jax.jit(trainer.init)(key, hp)
  straight = train_with_checkpoints(trainer, init, hp, 6, 3)
  with ck.Checkpointer(tmp_path / "run") as c:
    train_with_checkpoints(trainer, init, hp, 3, 3, c, meta=meta)
  with ck.Checkpointer(tmp_path / "run") as c:
    restored = c.restore(ck.abstract_state(trainer, key, hp), meta)
    assert not bool(np.asarray(restored.state.buffer.valid)[N + BAD_ROW])
    resumed = train_with_checkpoints(trainer, restored.state, hp, 6, 3, c, meta=meta, metrics=restored.metrics,
                                        seconds=restored.seconds)
  for a, b in zip(jax.tree.leaves(resumed.state), jax.tree.leaves(straight.state)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  for k in straight.metrics:
    np.testing.assert_array_equal(resumed.metrics[k], straight.metrics[k], err_msg=k)
  assert resumed.metrics["quarantined"].tolist() == [0, 1, 0, 0, 0, 0]
