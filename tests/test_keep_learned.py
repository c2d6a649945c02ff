"""Keeping what a run learned: the thesis's stopping protocol and the best-policy snapshot
(`TrainConfig.stop_at_success`, `TrainConfig.keep_best`), inside the compiled scan."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpp_jax import checkpoint as ck
from dpp_jax.chunked import train_with_checkpoints
from dpp_jax.hparams import HParams
from dpp_jax.learners import KernelExecution, kdpp
from dpp_jax.sweep import make_sweep
from dpp_jax.train import TrainConfig, make_trainer, rollout
from toy_env import LineWorld

ENV = LineWorld()
# chunk_batches=1 (one batch per chunk): the stopped and the free run are two programs, and XLA
# fuses larger chunks' sums differently in each (last-bit differences); per batch they are equal.
LEARNER = kdpp(ENV.spec, capacity=64, prior="zero", execution=KernelExecution(chunk_batches=1))
# η ≠ η_explore on purpose; seeds 0–3 succeed early on this toy and keep learning after.
HP = HParams(eta=1.0, eta_explore=2.0, gamma=0.9, sigma=0.1, tol=0.05)
CFG = TrainConfig(iterations=10, rollouts=3, steps=30)
SWEEP = make_sweep(HP, seeds=range(4))


def _run(cfg, sweep=SWEEP, steps=None):
  trainer = make_trainer(ENV, LEARNER, cfg)
  steps = steps or cfg.iterations
  fn = jax.jit(jax.vmap(lambda k, h: trainer.run(trainer.init(k, h), h, steps)))
  return fn(sweep.keys, sweep.hparams)


@pytest.fixture(scope="module")
def plain():
  return _run(CFG)


def test_stopping_protocol_holds_the_state_from_the_first_success_on(plain):
  _, free = plain
  state, held = _run(dataclasses.replace(CFG, stop_at_success=True))
  success = np.asarray(free["success"])
  assert success.any(axis=1).all(), "the toy must succeed for this test to mean anything"
  first = np.argmax(success, axis=1)
  stopped = np.asarray(held["stopped"])
  for r, k in enumerate(first):
    # Up to and including the first success the run is the free run. The two are two
    # programs (the hold adds selects), which XLA may fuse, and so round, differently on
    # another CPU: sizes exactly, floats to 1e-4 relative (~840 float32 ulps, what the fits'
    # solves make of a last-bit difference); a changed sample or fit moves them by O(1).
    np.testing.assert_array_equal(np.asarray(held["dictionary_size"])[r, : k + 1],
                                  np.asarray(free["dictionary_size"])[r, : k + 1])
    for name in ("test_reward", "bellman_error"):
      np.testing.assert_allclose(np.asarray(held[name])[r, : k + 1], np.asarray(free[name])[r, : k + 1],
                                 rtol=1e-4, atol=1e-6, err_msg=name)
    # After it, the metrics of the success iteration repeat and the flag says so.
    assert not stopped[r, : k + 1].any() and stopped[r, k + 1 :].all()
    # bit-equal by construction: the held iterations copy the success iteration's value
    np.testing.assert_array_equal(np.asarray(held["test_reward"])[r, k:], np.asarray(held["test_reward"])[r, k])
    np.testing.assert_array_equal(np.asarray(held["iteration"])[r], np.arange(CFG.iterations))
  # Success at the last iteration is then success at some iteration (the thesis's statistic).
  np.testing.assert_array_equal(np.asarray(held["success"])[:, -1], success.any(axis=1))
  # The learner state is the one after the first success: the buffer stopped growing there.
  np.testing.assert_array_equal(np.asarray(state.buffer.size), (first + 1) * CFG.samples_per_iteration)


def test_stopped_state_is_the_free_runs_state_at_its_first_success(plain):
  _, free = plain
  first = np.argmax(np.asarray(free["success"]), axis=1)
  k = int(first[0])
  one = make_sweep(HP, seeds=[0])
  at_success, _ = _run(CFG, one, steps=k + 1)
  held, _ = _run(dataclasses.replace(CFG, stop_at_success=True), one)
  # Two programs of different lengths: equal up to XLA's fusion-dependent last bits.
  np.testing.assert_allclose(np.asarray(held.learner_state.alpha), np.asarray(at_success.learner_state.alpha),
                             rtol=1e-3, atol=1e-4)
  np.testing.assert_array_equal(np.asarray(held.learner_state.dictionary.size),
                                np.asarray(at_success.learner_state.dictionary.size))


def test_best_snapshot_is_the_running_best_and_its_policy_scores_it(plain):
  _, free = plain
  state, best = _run(dataclasses.replace(CFG, keep_best=True))
  for name in free:  # learning itself is unchanged
    # Two programs (the snapshot adds work XLA may fuse with the fit's): integers and flags
    # exactly, floats to 1e-4 relative as in the test above.
    got, want = np.asarray(best[name]), np.asarray(free[name])
    if np.issubdtype(want.dtype, np.floating):
      np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6, err_msg=name)
    else:
      np.testing.assert_array_equal(got, want, err_msg=name)
  reward = np.asarray(free["test_reward"])
  # bit-equal by construction: the running best and its iteration against this run's own rewards
  own = np.asarray(best["test_reward"])
  np.testing.assert_array_equal(np.asarray(best["best_test_reward"]), np.maximum.accumulate(own, axis=1))
  np.testing.assert_array_equal(np.asarray(best["best_iteration"])[:, -1], np.argmax(own, axis=1))
  # The snapshot (no Gram, no factor) replays the best test: a greedy rollout from it
  # scores the best reward again.
  assert state.best.policy.gram.shape[-2:] == (1, 1)
  for r in range(SWEEP.size):
    policy = jax.tree.map(lambda x: x[r], state.best.policy)
    hp = jax.tree.map(lambda x: x[r], SWEEP.hparams)
    traj, _ = rollout(ENV, ENV.default_params(), lambda o: LEARNER.preferences(policy, hp, o),
                      jax.random.PRNGKey(0), CFG.steps, greedy=True)
    np.testing.assert_allclose(float(traj.reward[-1]), reward[r].max(), rtol=1e-6)
  np.testing.assert_array_equal(np.asarray(best["best_success"])[:, -1], np.asarray(best["success"]).any(axis=1))


def test_both_options_resume_from_a_checkpoint_bit_exactly(tmp_path):
  cfg = dataclasses.replace(CFG, stop_at_success=True, keep_best=True)
  trainer = make_trainer(ENV, LEARNER, cfg)
  sweep = make_sweep(HP, seeds=[0, 1])
  meta = ck.run_meta(ENV, LEARNER, cfg, sweep.host_hparams, seeds=[0, 1])
  init = jax.jit(jax.vmap(trainer.init))(sweep.keys, sweep.hparams)
  straight, straight_metrics = jax.jit(jax.vmap(lambda s, h: trainer.run(s, h, 10)))(init, sweep.hparams)
  train_with_checkpoints(trainer, init, sweep.hparams, 5, 5, ck.Checkpointer(tmp_path / "ck"), meta=meta)
  fresh = ck.Checkpointer(tmp_path / "ck")
  restored = fresh.restore(ck.abstract_state(trainer, sweep.keys, sweep.hparams, batched=True), meta)
  assert restored.step == 5
  result = train_with_checkpoints(trainer, restored.state, sweep.hparams, 10, 5, fresh, meta=meta,
                                     metrics=restored.metrics, seconds=restored.seconds)
  # Exact: the library's promise on the CPU (docs/checkpoints.md, "Resume is exact": a restored
  # run continued in chunks equals one straight `trainer.run`).
  for a, b in zip(jax.tree.leaves(straight), jax.tree.leaves(result.state)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  for name, value in straight_metrics.items():
    np.testing.assert_array_equal(result.metrics[name], np.asarray(value), err_msg=name)


def test_run_refuses_to_pass_the_buffer_it_was_built_for():
  trainer = make_trainer(ENV, LEARNER, CFG)
  state = trainer.init(jax.random.PRNGKey(0), HP.as_arrays())
  with pytest.raises(ValueError, match="num_iterations=11 after 0 iterations"):
    trainer.run(state, HP.as_arrays(), 11)


def test_options_must_be_booleans():
  with pytest.raises(ValueError, match="stop_at_success must be True or False"):
    TrainConfig(stop_at_success=1)
  with pytest.raises(ValueError, match="keep_best"):
    TrainConfig(keep_best="yes")


def test_exploration_uses_eta_explore_not_eta():
  """The exploration policy is softmax(η_explore·Ψ) (eq. 5.9): sampled action frequencies
  in one state match it, and not softmax(η·Ψ)."""
  from dpp_jax.train import exploration_logits

  psi = jnp.array([0.0, 1.0, 3.0])
  logits = exploration_logits(psi, HP.as_arrays(), jnp.asarray(False))
  draws = jax.random.categorical(jax.random.PRNGKey(0), logits, shape=(20000,))
  freq = np.bincount(np.asarray(draws), minlength=3) / 20000
  want = np.exp(2.0 * np.asarray(psi)) / np.exp(2.0 * np.asarray(psi)).sum()
  np.testing.assert_allclose(freq, want, atol=0.01)
  uniform = exploration_logits(psi, HP.as_arrays(), jnp.asarray(True))
  np.testing.assert_array_equal(np.asarray(uniform), 0.0)
