"""Tests that pin what the training loop (dpp_jax/train.py) means, through the loop itself.

A stub learner with fixed, known preferences Ψ = [0, 1, 3] in every state (its `fit`
records nothing and changes nothing) isolates the loop from learning:
  - exploration after iteration 0 samples softmax(η_explore·Ψ) (eq. 5.9), not softmax(η·Ψ);
  - iteration 0 explores uniformly (§5.1.4), and only when `random_first_iteration`;
  - the greedy test follows argmax Ψ and scores the last step's reward (§5.2.1) or the sum;
  - the reuse buffer holds every iteration's batch in order: rows [k·I·J, (k+1)·I·J) are
    iteration k's samples (eqs. 3.24–3.25).
Each could fail if one line of the loop changed (η for η_explore, the first-iteration
rule, the test's policy or metric, the buffer's offset).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpp_jax import HParams
from dpp_jax.learners.base import Learner
from dpp_jax.train import TrainConfig, make_loop, make_trainer
from toy_env import LineWorld

ENV = LineWorld()
PSI = jnp.array([0.0, 1.0, 3.0])
HP = HParams(eta=5.0, eta_explore=0.7).as_arrays()  # η ≠ η_explore on purpose
CFG = TrainConfig(iterations=3, rollouts=40, steps=30)


def _stub(psi=PSI):
  """A learner whose Ψ(s, ·) = `psi` everywhere and whose fit changes nothing."""
  return Learner(name="stub", init=lambda key, hp: jnp.zeros(()), preferences=lambda state, hp, obs: psi,
                 fit=lambda state, buffer, batch, hp: (state, {"nan": jnp.asarray(False)}), config=None)


@pytest.fixture(scope="module")
def run():
  trainer = make_trainer(ENV, _stub(), CFG)
  state, metrics = jax.jit(lambda k: trainer.run(trainer.init(k, HP), HP, CFG.iterations))(jax.random.PRNGKey(1))
  return state, metrics


def _freq(actions):
  return np.bincount(np.asarray(actions).ravel(), minlength=3) / np.size(actions)


def _rows(state, k):
  n = CFG.samples_per_iteration
  return jax.tree.map(lambda x: np.asarray(x[k * n:(k + 1) * n]), state.buffer.data)


def test_exploration_after_the_first_iteration_is_softmax_of_eta_explore(run):
  state, _ = run
  actions = np.concatenate([_rows(state, k).action for k in (1, 2)])  # 2400 samples
  want = np.exp(0.7 * np.asarray(PSI)) / np.exp(0.7 * np.asarray(PSI)).sum()
  wrong = np.exp(5.0 * np.asarray(PSI)) / np.exp(5.0 * np.asarray(PSI)).sum()
  got = _freq(actions)
  np.testing.assert_allclose(got, want, atol=0.035)  # 4σ of 2400 draws
  assert np.abs(got - wrong).max() > 0.2


def test_first_iteration_is_uniform_only_with_the_rule(run):
  state, _ = run
  np.testing.assert_allclose(_freq(_rows(state, 0).action), 1 / 3, atol=0.04)
  trainer = make_trainer(ENV, _stub(), dataclasses.replace(CFG, random_first_iteration=False, iterations=1))
  state, _ = jax.jit(lambda k: trainer.run(trainer.init(k, HP), HP, 1))(jax.random.PRNGKey(1))
  want = np.exp(0.7 * np.asarray(PSI)) / np.exp(0.7 * np.asarray(PSI)).sum()
  np.testing.assert_allclose(_freq(_rows(state, 0).action), want, atol=0.04)


def test_buffer_holds_each_iterations_batch_in_order(run):
  state, _ = run
  n = CFG.samples_per_iteration
  assert int(state.buffer.size) == 3 * n and state.buffer.capacity == 3 * n
  for k in range(3):
    rows = _rows(state, k)
    # each iteration's I rollouts start at the env's reset state and chain obs → next_obs
    obs = rows.obs.reshape(CFG.rollouts, CFG.steps)
    nxt = rows.next_obs.reshape(CFG.rollouts, CFG.steps)
    np.testing.assert_allclose(obs[:, 0], -0.8, atol=1e-6)
    np.testing.assert_array_equal(obs[:, 1:], nxt[:, :-1])
    np.testing.assert_allclose(rows.reward, -10.0 * (rows.next_obs[:, 0] - 0.5) ** 2, rtol=1e-5)
  # the three iterations drew different samples (fresh keys per iteration)
  assert not np.array_equal(_rows(state, 1).action, _rows(state, 2).action)


def test_greedy_test_follows_argmax_and_scores_the_last_reward(run):
  _, metrics = run
  # argmax Ψ = +0.1 each step: from −0.8 the point walks to the +1 wall in 18 steps and stays
  last = -10.0 * (1.0 - 0.5) ** 2
  np.testing.assert_allclose(metrics["test_reward"], last, rtol=1e-6)
  np.testing.assert_array_equal(metrics["success"], False)
  # 10 steps stop before the wall: the score is the 10th reward (x = 0.2), not the 9th
  loop = make_loop(ENV, _stub(), dataclasses.replace(CFG, steps=10))
  reward = loop.evaluate(loop, jnp.zeros(()), HP, jax.random.PRNGKey(0))
  np.testing.assert_allclose(reward, -10.0 * (0.2 - 0.5) ** 2, rtol=1e-5)
  # Ψ preferring "stay" keeps it at −0.8; preferring −0.1 walks to −1
  for psi, x_last in (([0.0, 2.0, 1.0], -0.8), ([2.0, 0.0, 1.0], -1.0)):
    loop = make_loop(ENV, _stub(jnp.asarray(psi)), CFG)
    reward = loop.evaluate(loop, jnp.zeros(()), HP, jax.random.PRNGKey(0))
    np.testing.assert_allclose(reward, -10.0 * (x_last - 0.5) ** 2, rtol=1e-6)


def test_test_metric_sum_sums_the_greedy_rewards():
  env = LineWorld()
  env.spec = dataclasses.replace(env.spec, test_metric="sum")
  loop = make_loop(env, _stub(), CFG)
  reward = loop.evaluate(loop, jnp.zeros(()), HP, jax.random.PRNGKey(0))
  x = np.minimum(-0.8 + 0.1 * np.arange(1, CFG.steps + 1), 1.0)
  np.testing.assert_allclose(reward, np.sum(-10.0 * (x - 0.5) ** 2), rtol=1e-5)
