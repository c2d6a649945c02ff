"""dpp_jax.checkpoint.policy: a learned policy saved and restored (one run, a sweep's run), and
scripts.studies.evaluation's greedy rollouts of it, on the pure-JAX line world (no MuJoCo)."""

import dataclasses

import jax
import numpy as np
import pytest

from dpp_jax.checkpoint import CheckpointMismatchError, learner_from_meta, restore_policy, runs_in_meta, save_policy
from scripts.studies.evaluation import greedy_trajectory, record_episode
from dpp_jax.hparams import HParams
from dpp_jax.learners import kdpp
from dpp_jax.sweep import make_sweep, select_run
from dpp_jax.train import TrainConfig, make_trainer
from toy_env import LineWorld

ENV = LineWorld()
CFG = TrainConfig(iterations=2, rollouts=1, steps=5)
LEARNER = kdpp(ENV.spec, capacity=16)
SWEEP = make_sweep(HParams(eta=1.0, sigma=0.3), seeds=[0, 1])


def env_from_meta(meta):
  return ENV, ENV.default_params()


@pytest.fixture(scope="module")
def trained():
  """(states [2, ...], metrics [2, T]) of two short KDPP runs."""
  with jax.numpy_dtype_promotion("strict"), jax.numpy_rank_promotion("raise"):
    states, metrics = jax.jit(jax.vmap(make_trainer(ENV, LEARNER, CFG).train))(SWEEP.keys, SWEEP.hparams)
  return states, {k: np.asarray(v) for k, v in jax.device_get(metrics).items()}


def assert_same_tree(a, b):
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_one_run_round_trips_with_its_metrics_and_meta(trained, tmp_path):
  states, metrics = trained
  state = select_run(states, 1)
  path = str(tmp_path / "policy")
  step = save_policy(path, ENV, LEARNER, CFG, state, {k: v[1] for k, v in metrics.items()},
                     select_run(SWEEP.host_hparams, 1), seed=1, note="x")
  assert step == CFG.iterations
  policy = restore_policy(path, env_from_meta)
  assert (policy.step, policy.run, policy.runs) == (CFG.iterations, 0, None)
  assert policy.meta["extra"] == dict(seed=1, note="x") and runs_in_meta(policy.meta) is None
  assert_same_tree(policy.learner_state, state.learner_state)
  np.testing.assert_array_equal(policy.metrics["test_reward"], metrics["test_reward"][1])
  np.testing.assert_allclose(policy.hparams.eta, 1.0)
  np.testing.assert_allclose(policy.hparams.sigma, 0.3)
  assert policy.learner.config == LEARNER.config
  # The greedy rollout of the restored policy is the trained state's.
  params = ENV.default_params()
  ours = greedy_trajectory(ENV, params, policy.learner, policy.learner_state, policy.hparams, 6)
  theirs = greedy_trajectory(ENV, params, LEARNER, state.learner_state, select_run(SWEEP.hparams, 1), 6)
  assert ours["obs"].shape == (7, 1) and ours["action"].shape == (6,)
  for k in ours:  # bit-equal by construction: one program on the restored (bit-equal) state
    np.testing.assert_array_equal(ours[k], theirs[k])
  episode = record_episode(ENV, params, 6, 0, policy.learner, policy.learner_state, policy.hparams)
  np.testing.assert_array_equal(episode.actions, ours["action"])
  assert np.asarray(episode.states.x).shape == (7,)


def test_a_sweep_checkpoint_restores_each_run(trained, tmp_path):
  states, metrics = trained
  path = str(tmp_path / "sweep")
  save_policy(path, ENV, LEARNER, CFG, states, metrics, SWEEP.host_hparams)
  for run in (0, 1):
    policy = restore_policy(path, env_from_meta, run=run)
    assert (policy.run, policy.runs) == (run, 2)
    assert_same_tree(policy.learner_state, select_run(states, run).learner_state)
    np.testing.assert_array_equal(policy.metrics["test_reward"], metrics["test_reward"][run])
  with pytest.raises(ValueError, match="run 2 is out of range: the checkpoint holds 2 runs"):
    restore_policy(path, env_from_meta, run=2)


def test_save_refuses_a_used_directory_unless_told_to_replace_it(trained, tmp_path):
  states, metrics = trained
  state, m = select_run(states, 0), {k: v[0] for k, v in metrics.items()}
  path = str(tmp_path / "p")
  save_policy(path, ENV, LEARNER, CFG, state, m, select_run(SWEEP.host_hparams, 0))
  with pytest.raises(ValueError, match="already holds a checkpoint"):
    save_policy(path, ENV, LEARNER, CFG, state, m, select_run(SWEEP.host_hparams, 0))
  save_policy(path, ENV, LEARNER, CFG, state, m, select_run(SWEEP.host_hparams, 0), replace=True, seed=0)
  assert restore_policy(path, env_from_meta).meta["extra"] == dict(seed=0)


def test_restore_checks_the_rebuilt_meta_and_the_directory(trained, tmp_path):
  states, metrics = trained
  path = str(tmp_path / "p")
  save_policy(path, ENV, LEARNER, CFG, select_run(states, 0), {k: v[0] for k, v in metrics.items()},
              select_run(SWEEP.host_hparams, 0))
  with pytest.raises(FileNotFoundError, match="no checkpoint directory"):
    restore_policy(str(tmp_path / "missing"), env_from_meta)

  other = LineWorld()
  other.spec = dataclasses.replace(other.spec, horizon=31)  # another horizon: the saved meta no longer matches
  with pytest.raises(CheckpointMismatchError):
    restore_policy(path, lambda meta: (other, other.default_params()))
  meta = restore_policy(path, env_from_meta).meta
  assert learner_from_meta(ENV.spec, meta).config == LEARNER.config
