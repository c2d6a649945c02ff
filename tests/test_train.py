"""The training loop: one program per static config, vmappable, NaN-safe, learns."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpp_jax.hparams import HParams
from dpp_jax.learners import kdpp
from dpp_jax.sweep import make_sweep, run_sweep
from dpp_jax.train import TrainConfig, make_train, make_trainer
from toy_env import LineWorld

CFG = TrainConfig(iterations=8, rollouts=3, steps=30)
HP = HParams(eta=1.0, eta_explore=1.0, gamma=0.9, sigma=0.1, tol=0.05)


def _train(env=None, capacity=64, cfg=CFG, **kw):
  env = env or LineWorld()
  return make_train(env, kdpp(env.spec, capacity=capacity, **kw), cfg)


def test_new_eta_or_tol_value_does_not_retrace():
  import chex

  chex.clear_trace_counter()
  train = _train()

  def run(key, hp):
    return train(key, hp)

  jitted = jax.jit(chex.assert_max_traces(run, n=1))  # a second trace raises
  key = jax.random.PRNGKey(0)
  out = []
  for eta, tol in [(1.0, 0.05), (0.1, 0.05), (0.1, 0.2), (3.0, 0.01)]:
    _, m = jitted(key, HP._replace(eta=eta, tol=tol).as_arrays())
    out.append(np.asarray(m["dictionary_size"])[-1])
  assert len(set(out)) > 1  # the values did reach the program


def test_vmapped_sweep_equals_separate_runs():
  train = _train()
  sweep = make_sweep(HP, seeds=[0, 1], grid={"eta": [0.3, 3.0], "tol": [0.02, 0.2]})
  _, batched = run_sweep(train, sweep)
  single = jax.jit(train)
  for r in range(sweep.size):
    hp = jax.tree.map(lambda x: x[r], sweep.hparams)
    _, m = single(sweep.keys[r], hp)
    np.testing.assert_array_equal(np.asarray(batched["dictionary_size"])[r], np.asarray(m["dictionary_size"]))
    np.testing.assert_allclose(np.asarray(batched["test_reward"])[r], np.asarray(m["test_reward"]), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(batched["bellman_error"])[r], np.asarray(m["bellman_error"]), rtol=1e-3, atol=1e-3)
  sizes = np.asarray(batched["dictionary_size"])[:, -1]
  assert len(set(sizes.tolist())) > 1  # different TOL, different sizes, one capacity


def test_chunked_run_equals_one_train_call():
  env = LineWorld()
  trainer = make_trainer(env, kdpp(env.spec, capacity=64), CFG)
  hp = HP.as_arrays()
  key = jax.random.PRNGKey(3)
  _, whole = jax.jit(trainer.train)(key, hp)
  run = jax.jit(trainer.run, static_argnums=2)
  state = trainer.init(key, hp)
  state, first = run(state, hp, 3)
  state, second = run(state, hp, 5)
  # Two programs: `jax.jit(trainer.train)` compiles `init` into the run and may round some
  # floats' last bits otherwise (docs/checkpoints.md; chunked `run` calls against one `run`
  # are the exact case, tests/test_checkpoint.py). Integers and flags exactly, floats to 1e-4
  # relative (~840 float32 ulps, what the fits' solves make of a last-bit difference).
  for name in whole:
    got, want = np.concatenate([first[name], second[name]]), np.asarray(whole[name])
    if np.issubdtype(want.dtype, np.floating):
      np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6, err_msg=name)
    else:
      np.testing.assert_array_equal(got, want, err_msg=name)


def test_kdpp_learns_the_line_world():
  """Threshold: every seed's greedy test rollout ends at the goal by iteration 8."""
  sweep = make_sweep(HP, seeds=range(4))
  _, m = run_sweep(_train(prior="zero"), sweep)
  success = np.asarray(m["success"])
  assert success[:, -1].all(), np.asarray(m["test_reward"])
  assert not np.asarray(m["nan"]).any()


class NaNLineWorld(LineWorld):
  """Returns a NaN reward once the point passes x > 0 (a sensor glitch, say)."""

  def step(self, params, state, action):
    state, r = super().step(params, state, action)
    return state, jnp.where(state.x > 0.0, jnp.nan, r)


def test_nan_samples_are_quarantined_and_a_nan_test_reward_is_flagged():
  """Exploration samples with a NaN reward are quarantined (dpp_jax/buffer.py): counted,
  stored as zeros, left out of the fits, no flag; the state stays finite. A greedy test
  that ends at x > 0 has a NaN test reward, which the flag still reports."""
  env = NaNLineWorld()
  train = make_train(env, kdpp(env.spec, capacity=64, prior="zero"), CFG)
  state, m = jax.jit(train)(jax.random.PRNGKey(0), HP.as_arrays())
  quarantined, nan = np.asarray(m["quarantined"]), np.asarray(m["nan"])
  assert quarantined.any()
  assert int((~np.asarray(state.buffer.valid)[: int(state.buffer.size)]).sum()) == quarantined.sum()
  assert np.all(np.isfinite(np.asarray(state.buffer.data.reward)))
  np.testing.assert_array_equal(nan, ~np.isfinite(np.asarray(m["test_reward"])))  # the test reward alone raises it
  assert np.all(np.isfinite(np.asarray(state.learner_state.alpha)))
  assert np.all(np.isfinite(np.asarray(state.learner_state.offset)))


def test_invalid_hparams_raise_before_tracing():
  train = _train()
  with pytest.raises(ValueError, match="eta > 0"):
    train(jax.random.PRNGKey(0), HP._replace(eta=0.0))
  with pytest.raises(ValueError, match="capacity"):
    kdpp(LineWorld().spec, capacity=0)
  with pytest.raises(ValueError, match="iterations"):
    TrainConfig(iterations=0)


def test_invalid_hparams_under_jit_are_flagged_in_the_metrics():
  from dpp_jax.hparams import raise_if_invalid

  train = _train(cfg=TrainConfig(iterations=2, rollouts=2, steps=10))
  _, m = jax.jit(train)(jax.random.PRNGKey(0), HP._replace(eta=-1.0, gamma=1.5).as_arrays())
  with pytest.raises(ValueError, match="eta") as err:
    raise_if_invalid(m)
  assert "gamma" in str(err.value)
  _, ok = jax.jit(train)(jax.random.PRNGKey(0), HP.as_arrays())
  raise_if_invalid(ok)  # a valid run passes


def test_diverged_flags_targets_far_outside_the_dpp_range():
  """`target_divergence`: a learning KDPP run stays inside 10× exact DPP's range
  (`operators.dpp_preference_bounds`) and is never flagged; the same run with its targets
  blown up by 10⁶ from iteration 3 on (as a fit that ran away would give) is flagged from
  there, and the NaN flag does not see it."""
  from dpp_jax import operators
  from dpp_jax.train import DIVERGENCE_FACTOR

  env = LineWorld()
  learner = kdpp(env.spec, capacity=64, prior="zero")
  _, m = jax.jit(make_train(env, learner, CFG))(jax.random.PRNGKey(0), HP.as_arrays())
  assert not np.asarray(m["diverged"]).any()
  k = np.arange(CFG.iterations)
  reward_bound = 10 * (1 + 0.5) ** 2  # |r| ≤ 10·(x' − 0.5)² on x ∈ [−1, 1]
  lower, upper = operators.dpp_preference_bounds(k + 1, reward_bound, HP.gamma, HP.eta, env.spec.num_actions)
  assert np.all(np.asarray(m["target_min"]) >= np.asarray(lower)) and np.all(np.asarray(m["target_max"]) <= upper)

  def blown_up_fit(state, buffer, batch, hparams):
    state, metrics = learner.fit(state, buffer, batch, hparams)
    scale = jnp.where(buffer.size > 3 * CFG.rollouts * CFG.steps, 1e6, 1.0)
    return state, dict(metrics, target_min=metrics["target_min"] * scale, target_max=metrics["target_max"] * scale)

  _, blown = jax.jit(make_train(env, learner._replace(fit=blown_up_fit), CFG))(jax.random.PRNGKey(0), HP.as_arrays())
  np.testing.assert_array_equal(np.asarray(blown["diverged"]), k >= 3)
  assert not np.asarray(blown["nan"]).any()
  assert DIVERGENCE_FACTOR * abs(float(np.asarray(lower)[-1])) < 1e6 * abs(float(np.asarray(m["target_min"])[-1]))
