"""The host loop (dpp_jax/host.py): rollouts in Python, act and fit jitted.

References: `dpp_jax.train` (the compiled loop) on the same task — a NumPy port of the
toy line world (exactly the same actions, buffer and metrics) and MuJoCo's C engine
against the analytic JAX reacher (float32 rounding; the analytic reacher equals the MJX
one and MuJoCo C within 1e-5, tests/test_reacher.py). Gymnasium's CartPole-v1 shows the
adapter, early termination and learning; Pendulum-v1 the Box action table.
"""

import dataclasses
import functools

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpp_jax import host as H
from dpp_jax.buffer import Transitions
from dpp_jax.hparams import HParams
from dpp_jax.host import GymnasiumHostEnv, HostLoopError, make_host_trainer
from dpp_jax.learners import kdpp
from dpp_jax.learners.base import Learner
from dpp_jax.train import TrainConfig, collect_rollouts, make_loop, make_trainer
from dpp_jax.train import test_score as train_test_score
from envs_mjx import Reacher
from envs_mjx.host_reacher import MujocoReacherHostEnv
from toy_env import LineWorld

CFG = TrainConfig(iterations=6, rollouts=3, steps=30)
HP = HParams(eta=1.0, eta_explore=1.0, gamma=0.9, sigma=0.1, tol=0.05)


class HostLineWorld:
  """tests/toy_env.LineWorld in NumPy float32, with switchable failures."""

  def __init__(self):
    self.spec = LineWorld().spec
    self.fail_at = None  # (iteration-independent) global step count at which step raises
    self.error = RuntimeError("sensor timeout")
    self.steps = 0
    self.stops = 0

  def reset(self):
    self.x = np.float32(-0.8)
    return np.array([self.x])

  def step(self, action):
    self.steps += 1
    if self.fail_at is not None and self.steps == self.fail_at:
      raise self.error
    self.x = np.float32(np.clip(self.x + np.float32(LineWorld.moves[action]), -1.0, 1.0))
    return np.array([self.x]), float(np.float32(-10.0) * (self.x - np.float32(0.5)) ** 2)

  def stop(self):
    self.stops += 1


def _counting(learner: Learner, counts: dict) -> Learner:
  """The learner with trace counters on preferences (act) and fit."""

  def counted(name, fn):
    @functools.wraps(fn)
    def wrapper(*args):
      counts[name] = counts.get(name, 0) + 1  # runs only while tracing
      return fn(*args)

    return wrapper

  return learner._replace(preferences=counted("preferences", learner.preferences), fit=counted("fit", learner.fit))


@pytest.fixture(scope="module")
def line():
  """One host trainer on the line world, shared (compiled once) by the tests below."""
  env, counts = HostLineWorld(), {}
  learner = kdpp(env.spec, capacity=64, prior="zero")
  return env, make_host_trainer(env, _counting(learner, counts), CFG), learner, counts


def test_host_loop_equals_the_compiled_loop(line):
  env, host, learner, counts = line
  key = jax.random.PRNGKey(0)
  seen = []
  assert host.warmup(host.init(key, HP), HP) > 0  # compiles act and fit up front
  state, metrics = host.train(key, HP, callback=lambda k, s, m: seen.append((k, int(s.iteration), m["test_reward"])))
  ref_state, ref = jax.jit(make_trainer(LineWorld(), learner, CFG).train)(key, HP.as_arrays())

  assert set(metrics) == set(ref)  # the same metrics keys as dpp_jax.train
  for name in ref:
    assert metrics[name].shape == (CFG.iterations,), name
    got, want = np.asarray(metrics[name], np.float64), np.asarray(ref[name], np.float64)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5, err_msg=name)
  for got, want in zip(jax.tree.leaves(state), jax.tree.leaves(ref_state)):
    # Two programs (per-step host calls against one scan): to float32 rounding, which at the
    # tests' LLVM -O1 reaches 2e-5 of a fitted weight; the actions taken must be identical.
    np.testing.assert_allclose(np.asarray(got, np.float64), np.asarray(want, np.float64), rtol=1e-4, atol=1e-5)
  np.testing.assert_array_equal(state.buffer.data.action, ref_state.buffer.data.action)
  assert metrics["success"][-1]  # and it learned the task
  assert [(k, i) for k, i, _ in seen] == [(k, k + 1) for k in range(CFG.iterations)]

  # New hyperparameter values and Python floats vs arrays hit the same programs.
  host.run_iteration(host.init(key, HP._replace(eta=0.3, tol=0.2)), HP._replace(eta=0.3, tol=0.2))
  assert counts == {"preferences": 1, "fit": 1}


def test_exception_mid_rollout_discards_the_iteration_and_resumes_exactly(line):
  env, host, _, _ = line
  key = jax.random.PRNGKey(1)
  full_state, full = host.train(key, HP)
  per_iteration = CFG.rollouts * CFG.steps + CFG.steps  # exploration + test steps
  saved = []
  env.steps, env.stops = 0, 0
  env.fail_at = 2 * per_iteration + 1 * CFG.steps + 8  # iteration 2, rollout 1, step 7
  with pytest.raises(HostLoopError, match="iteration 2, explore rollout 1 step 7") as info:
    host.train(key, HP, callback=lambda k, s, m: saved.append(s))
  error = info.value
  assert isinstance(error.__cause__, RuntimeError) and "sensor timeout" in str(error)
  assert (error.iteration, error.phase, error.rollout, error.step) == (2, "explore", 1, 7)
  assert int(error.state.iteration) == 2 and int(error.state.buffer.size) == 2 * CFG.samples_per_iteration
  assert len(saved) == 2 and env.stops == 1  # two iterations handed to the callback; one safety stop
  for got, want in zip(jax.tree.leaves(error.state), jax.tree.leaves(saved[-1])):
    np.testing.assert_array_equal(got, want)

  env.fail_at = None
  state, rest = host.run(error.state, HP)
  assert rest["iteration"].tolist() == list(range(2, CFG.iterations))
  # bit-equal by construction: the same host-side programs on the same state
  np.testing.assert_array_equal(rest["test_reward"], full["test_reward"][2:])
  np.testing.assert_array_equal(state.buffer.data.obs, full_state.buffer.data.obs)

  env.steps, env.fail_at, env.error = 0, CFG.rollouts * CFG.steps + 3, KeyboardInterrupt()
  with pytest.raises(KeyboardInterrupt) as info:  # Ctrl-C keeps its type, gains the context
    host.train(key, HP)
  assert any("iteration 0, test step 2" in note for note in info.value.__notes__)
  assert env.stops == 2
  env.fail_at, env.error = None, RuntimeError("sensor timeout")

  with pytest.raises(ValueError, match="config.iterations=6"):
    host.run_iteration(full_state, HP)  # a full buffer is not silently overwritten
  with pytest.raises(TypeError, match="raw uint32"):
    host.init(jax.random.key(0), HP)


def test_mujoco_host_reacher_steps_like_the_jax_reacher():
  rng = np.random.default_rng(0)
  cases = [("relative", "kinematics", "single_joint"), ("absolute", "forward", "single_joint"),
           ("relative", "kinematics", "all_joints")]
  for angles, pipeline, action_set in cases:
    options = {} if action_set == "single_joint" else {"actions": action_set}  # §5.2.1 / §4.2.2
    jax_env = Reacher(dof=3, angles=angles, kinematics="analytic", **options)
    host = MujocoReacherHostEnv(dof=3, angles=angles, pipeline=pipeline, actions=action_set)
    num_actions = host.spec.num_actions
    assert num_actions == jax_env.spec.num_actions == (13 if action_set == "single_joint" else 27)
    np.testing.assert_array_equal(host.spec.action_table, jax_env.spec.action_table)
    # 25 moves of +5° on joint 0 alone drive it into its limit π/2; then random moves.
    push = 3 if action_set == "single_joint" else 2 * 9 + 1 * 3 + 1
    actions = np.concatenate([np.full(25, push), rng.integers(0, num_actions, 300)]).astype(np.int32)
    params = jax_env.default_params()

    @jax.jit
    def trajectory(actions):
      def step(state, a):
        state, r = jax_env.step(params, state, a)
        return state, (jax_env.observe(params, state), r)

      return jax.lax.scan(step, jax_env.reset(params, jax.random.PRNGKey(0)), actions)[1]

    obs, rewards = trajectory(jnp.asarray(actions))
    np.testing.assert_array_equal(host.reset(), np.zeros(3))
    got = [host.step(int(a)) for a in actions]
    np.testing.assert_allclose(np.stack([o for o, _ in got]), obs, atol=1e-5, err_msg=str((angles, action_set)))
    np.testing.assert_allclose([r for _, r in got], rewards, rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(got[24][0][0], np.pi / 2)  # clipped at the limit
    with pytest.raises(ValueError, match=rf"action must be in \[0, {num_actions - 1}\]"):
      host.step(num_actions)


def test_host_loop_on_mujoco_c_learns_like_the_jax_reacher():
  """Same seed: iteration 0 (uniform actions) gives the same transitions to float32
  rounding; then the same actions as long as no soft-max draw sits on a rounding edge,
  and the same learning curve."""
  cfg = TrainConfig(iterations=10, rollouts=4, steps=50)
  jax_env = Reacher(dof=2, angles="absolute", kinematics="analytic")
  learner = kdpp(jax_env.spec, capacity=256)
  hp = HParams()  # the neutral start
  key = jax.random.PRNGKey(0)
  ref_state, ref = jax.jit(make_trainer(jax_env, learner, cfg).train)(key, hp.as_arrays())
  host = make_host_trainer(MujocoReacherHostEnv(dof=2, angles="absolute"), learner, cfg)
  state, metrics = host.train(key, hp)

  first = slice(0, cfg.samples_per_iteration)
  got, want = state.buffer.data, ref_state.buffer.data
  np.testing.assert_array_equal(got.action[first], want.action[first])
  np.testing.assert_allclose(got.obs[first], want.obs[first], atol=1e-5)
  np.testing.assert_allclose(got.next_obs[first], want.next_obs[first], atol=1e-5)
  np.testing.assert_allclose(got.reward[first], want.reward[first], rtol=1e-5, atol=1e-3)

  # Once one soft-max draw sits on a rounding edge the two runs' samples part; where that
  # happens moves with the fit's float32 rounding (0.92–0.96 of the actions equal across
  # code versions), and the learning curves below must agree all the same.
  assert np.mean(np.asarray(got.action) == np.asarray(want.action)) > 0.9
  r_host, r_jax = np.asarray(metrics["test_reward"]), np.asarray(ref["test_reward"])
  np.testing.assert_allclose(r_host[:3], r_jax[:3], rtol=1e-4)
  assert np.mean(np.abs(r_host - r_jax)) < 0.05 * np.mean(np.abs(r_jax))
  assert r_host[0] < -90 and r_host[-1] > -20 and r_jax[-1] > -20  # both learn: −100 → above −20


def test_gymnasium_cartpole_learns_and_episodes_restart():
  """KDPP balances CartPole-v1 for the whole J = 100-step test rollout within 8
  iterations; exploration rollouts restart the episode on a fall and keep going."""
  cfg = TrainConfig(iterations=8, rollouts=5, steps=100)
  env = GymnasiumHostEnv(
    gym.make("CartPole-v1"), action_table=[[-1.0], [1.0]], terminal_reward=-10.0, seed=0,
    success_threshold=cfg.steps - 1,
  )
  assert env.spec.num_actions == 2 and env.spec.obs_size == 4 and env.spec.test_metric == "sum"
  np.testing.assert_allclose(env.spec.obs_scale, [4.8, 1.0, 0.41887903, 1.0], rtol=1e-6)
  learner = kdpp(env.spec, capacity=512, prior="mean")
  hp = HParams(eta=0.1, eta_explore=1.0, gamma=0.95, sigma=0.001, tol=0.2, state_bandwidth=1.0)
  state, metrics = make_host_trainer(env, learner, cfg).train(jax.random.PRNGKey(0), hp)
  env.close()

  rewards = metrics["test_reward"]
  assert rewards[0] < cfg.steps - 1 and metrics["success"][-3:].all(), rewards  # 100 steps balanced
  assert not metrics["nan"].any()

  data = jax.device_get(state.buffer.data)
  rows = np.arange(cfg.buffer_capacity - 1)
  rows = rows[(rows + 1) % cfg.steps != 0]  # pairs of consecutive rows in one rollout
  fell = data.reward[rows] == -10.0
  assert fell.sum() > 10  # early terminations happened...
  np.testing.assert_array_equal(data.next_obs[rows[~fell]], data.obs[rows[~fell] + 1])  # continuing
  assert np.all(np.abs(data.obs[rows[fell] + 1]) <= 0.05)  # ...and the episode was reset
  assert np.all(np.abs(data.next_obs[rows[fell], 2]) > 0.2)  # the pole had fallen (> 12°)


def test_gymnasium_box_actions_come_from_the_table():
  sent = []

  class Recorder(gym.Wrapper):
    def step(self, action):
      sent.append(np.array(action))
      return super().step(action)

  table = [[-2.0], [0.0], [2.0]]
  env = GymnasiumHostEnv(Recorder(gym.make("Pendulum-v1")), action_table=table, seed=3)
  assert env.spec.num_actions == 3 and env.spec.horizon == 200 and env.spec.success_threshold == np.inf
  np.testing.assert_allclose(env.spec.obs_scale, [1.0, 1.0, 8.0])
  first = env.reset()
  obs, reward, done = env.step(2)
  assert obs.shape == (3,) and reward < 0 and not done
  env.step(0)
  np.testing.assert_array_equal(np.concatenate(sent), [2.0, -2.0])
  env.reset()
  env2 = GymnasiumHostEnv(gym.make("Pendulum-v1"), action_table=table, seed=3)
  np.testing.assert_array_equal(env2.reset(), first)  # the seed fixes the first reset
  with pytest.raises(ValueError, match="action_table is required"):
    GymnasiumHostEnv(gym.make("Pendulum-v1"))
  with pytest.raises(ValueError, match="outside the action space"):
    GymnasiumHostEnv(gym.make("Pendulum-v1"), action_table=[[3.0]])
  with pytest.raises(ValueError, match=r"\[2, d_a\]"):
    GymnasiumHostEnv(gym.make("CartPole-v1"), action_table=[[0.0], [1.0], [2.0]])


def test_exception_mid_rollout_leaves_the_last_checkpoint_intact(line, tmp_path):
  """A HostEnv that raises in iteration 2 (a robot fault, say): the checkpoints written by
  the per-iteration callback stay readable, the newest is iteration 2, and it holds
  exactly the learner state the loop hands back with the error."""
  from dpp_jax import checkpoint as ck

  env, host, learner, _ = line
  meta = ck.run_meta(env.spec, learner, CFG, HP)
  checkpointer = ck.Checkpointer(str(tmp_path / "ck"), max_to_keep=2)
  history = []

  def save(iteration, state, metrics):
    history.append(jax.device_get(metrics))
    stacked = {k: np.stack([np.asarray(h[k]) for h in history]) for k in history[0]}
    checkpointer.save(iteration + 1, state, stacked, meta)

  env.steps, env.fail_at = 0, 2 * (CFG.rollouts * CFG.steps + CFG.steps) + 5  # iteration 2, rollout 0
  env.error = RuntimeError("valve controller lost")
  with pytest.raises(HostLoopError) as info:
    host.train(jax.random.PRNGKey(3), HP, callback=save)
  env.fail_at, env.error = None, RuntimeError("sensor timeout")
  assert "valve controller lost" in str(info.value)
  assert checkpointer.all_steps() == [1, 2]
  restored = checkpointer.restore(info.value.state, meta)
  assert restored.step == 2 and list(restored.metrics["iteration"]) == [0, 1]
  for got, want in zip(jax.tree.leaves(restored.state), jax.tree.leaves(info.value.state)):
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
  checkpointer.close()


# The stage functions of the host loop (dpp_jax.host's module functions over a HostLoop).


class EpisodicLineWorld(HostLineWorld):
  """The line world as an episodic task: ``done`` every `episode` steps after a reset;
  counts resets and records the rewards it hands out."""

  def __init__(self, episode):
    super().__init__()
    self.episode, self.resets, self.rewards = episode, 0, []

  def reset(self):
    self.resets, self.t = self.resets + 1, 0
    return super().reset()

  def step(self, action):
    obs, reward = super().step(action)
    self.t += 1
    self.rewards.append(reward)
    return obs, reward, self.t == self.episode


@pytest.fixture(scope="module")
def episodic():
  """A HostLoop on the episodic line world (episodes of 4 steps, rollouts of 10)."""
  env = EpisodicLineWorld(episode=4)
  learner = kdpp(env.spec, capacity=64, prior="zero")
  return H.make_host_loop(env, learner, TrainConfig(iterations=3, rollouts=2, steps=10)), learner


def test_iteration_keys_are_the_compiled_loops_exploration_keys():
  """The step keys draw exactly the actions `dpp_jax.train.collect_rollouts` draws from
  the same run key (uniform in iteration 0), and the next run key is train.py's."""
  cfg = TrainConfig(iterations=2, rollouts=3, steps=7)
  env = LineWorld()
  learner = kdpp(env.spec, capacity=16)
  key = jax.random.PRNGKey(11)
  next_key, step_keys = H.iteration_keys(key, cfg.rollouts, cfg.steps)
  assert step_keys.shape == (cfg.rollouts, cfg.steps, 2)
  key_next, key_collect, _ = jax.random.split(key, 3)  # dpp_jax.train.learn's split
  np.testing.assert_array_equal(next_key, key_next)
  loop = make_loop(env, learner, cfg)
  learner_state = learner.init(jax.random.PRNGKey(0), HP.as_arrays())
  batch = jax.jit(lambda k: collect_rollouts(loop, learner_state, HP.as_arrays(), k, 0))(key_collect)
  uniform = jax.vmap(lambda k: jax.random.categorical(k, jnp.zeros(env.spec.num_actions)))
  np.testing.assert_array_equal(uniform(step_keys.reshape(-1, 2)), batch.action)


def test_host_act_picks_actions_as_the_compiled_loop(line):
  """greedy: argmax Ψ whatever the key and `uniform`; else a draw from
  softmax(η_explore·Ψ), or from zero logits when `uniform`."""
  env, host, learner, _ = line
  hp = HP.as_arrays()._replace(eta_explore=jnp.asarray(3.0, jnp.float32))
  state, _ = host.run(host.init(jax.random.PRNGKey(4), HP), HP, 2)  # a Ψ that is not flat
  seen = set()
  for x in np.linspace(-1.0, 1.0, 5, dtype=np.float32):
    obs = np.array([x])
    psi = learner.preferences(state.learner_state, hp, obs)
    for i in range(6):
      k = jax.random.PRNGKey(i)
      for uniform in (False, True):
        assert int(host.act(state.learner_state, hp, obs, k, uniform, True)) == int(jnp.argmax(psi))
      drawn = int(host.act(state.learner_state, hp, obs, k, False, False))
      assert drawn == int(jax.random.categorical(k, 3.0 * psi))
      assert int(host.act(state.learner_state, hp, obs, k, True, False)) == int(jax.random.categorical(k, 0 * psi))
      seen.add(drawn)
  assert len(seen) > 1  # the draws are not all the greedy action


def test_host_fit_appends_the_batch_and_advances_the_state(line):
  env, host, _, _ = line
  n = CFG.samples_per_iteration
  rng = np.random.default_rng(0)
  obs = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
  batch = Transitions(obs, rng.integers(0, 3, n).astype(np.int32), rng.normal(size=n).astype(np.float32),
                      np.clip(obs + 0.1, -1, 1))
  state = host.init(jax.random.PRNGKey(0), HP)
  next_key = jax.random.PRNGKey(99)
  new, metrics = host.fit(state, HP.as_arrays(), batch, next_key)
  assert int(new.iteration) == 1 and int(new.buffer.size) == n
  np.testing.assert_array_equal(new.key, next_key)
  for got, want in zip(new.buffer.data, batch):
    np.testing.assert_array_equal(np.asarray(got)[:n], want)
  assert not np.asarray(new.buffer.data.obs)[n:].any()  # the rest of the buffer is untouched
  np.testing.assert_allclose(metrics["explore_reward"], batch.reward.mean(), rtol=1e-6)
  assert not bool(metrics["invalid_hparams"])
  _, bad = host.fit(state, HP.as_arrays()._replace(gamma=jnp.asarray(1.5, jnp.float32)), batch, next_key)
  assert bool(bad["invalid_hparams"])  # γ > 1 is flagged, as in the compiled loop


def test_explore_restarts_episodes_and_keeps_every_sample(episodic):
  """done every 4 steps: the batch still has I·J rows; the row after an episode's end
  starts from env.reset(), every other row continues from the previous next_obs."""
  loop, _ = episodic
  env, cfg = loop.env, loop.config
  state = H.host_init(loop, jax.random.PRNGKey(0), HP)
  _, step_keys = H.iteration_keys(state.key, cfg.rollouts, cfg.steps)
  env.resets, where = 0, {}
  batch = H.explore(loop, state.learner_state, HP.as_arrays(), np.asarray(step_keys), True, where)
  assert batch.obs.shape == (cfg.samples_per_iteration, 1) and batch.action.dtype == np.int32
  assert where == {"rollout": cfg.rollouts - 1, "step": cfg.steps - 1}
  assert env.resets == cfg.rollouts * 3  # each rollout: its start and after steps 4 and 8 (not after 10)
  start = np.float32(-0.8)
  for i in range(cfg.rollouts):
    rows = slice(i * cfg.steps, (i + 1) * cfg.steps)
    obs, next_obs = batch.obs[rows, 0], batch.next_obs[rows, 0]
    for j in range(cfg.steps):
      want = start if j % 4 == 0 else next_obs[j - 1]
      assert obs[j] == want, (i, j)
  np.testing.assert_array_equal(batch.reward, np.asarray(env.rewards[-cfg.samples_per_iteration:], np.float32))


def test_greedy_test_rollout_stops_at_done_and_scores_by_the_metric(episodic):
  loop, _ = episodic
  env = loop.env
  state = H.host_init(loop, jax.random.PRNGKey(0), HP)
  for metric in ("last", "sum"):
    spec_loop = loop._replace(spec=dataclasses.replace(loop.spec, test_metric=metric))
    env.rewards, where = [], {}
    score = H.greedy_test_rollout(spec_loop, state.learner_state, HP.as_arrays(), where)
    assert len(env.rewards) == env.episode and where == {"rollout": None, "step": env.episode - 1}
    rewards = np.asarray(env.rewards, np.float32)
    assert score.dtype == np.float32
    assert score == (rewards[-1] if metric == "last" else rewards.sum(dtype=np.float32))


def test_host_test_score_is_train_test_score_in_numpy():
  """The host loop scores with `train.test_score` and NumPy as its array module: float32 in,
  float32 out, NumPy's own sum (the host's order of addition), the jnp score to rounding."""
  rewards = np.asarray([np.float32(0.1) * k for k in range(1, 40)], np.float32)
  for metric in ("last", "sum"):
    got = train_test_score(rewards, metric, xp=np)
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, train_test_score(jnp.asarray(rewards), metric), rtol=1e-6)
  # bit-equal by construction: the same NumPy reduction on the same array
  assert train_test_score(rewards, "sum", xp=np) == np.sum(rewards)
  assert train_test_score(np.asarray([-3.0], np.float32), "last", xp=np) == -3.0


def test_host_metrics_success_is_strict_and_nan_covers_the_test():
  spec = LineWorld().spec  # success_threshold −0.05
  fit = {"nan": jnp.asarray(False), "explore_reward": jnp.asarray(-1.0, jnp.float32)}
  m = H.host_metrics(fit, np.float32(-0.01), spec, 3, np.float32)
  assert m["success"] and not m["nan"] and m["iteration"] == 3 and m["iteration"].dtype == np.int32
  assert m["test_reward"].dtype == np.float32 and isinstance(m["explore_reward"], np.ndarray)
  assert not H.host_metrics(fit, np.float32(-0.05), spec, 0, np.float32)["success"]  # equal is no success
  assert H.host_metrics(fit, np.float32(np.nan), spec, 0, np.float32)["nan"]
  assert H.host_metrics(dict(fit, nan=jnp.asarray(True)), np.float32(0.0), spec, 0, np.float32)["nan"]


def test_abort_stops_safely_and_reports_where(episodic):
  loop, _ = episodic
  state = H.host_init(loop, jax.random.PRNGKey(0), HP)
  assert loop.safety_stop == loop.env.stop  # the env's stop() by default

  def broken_stop():
    raise OSError("brake stuck")

  with pytest.raises(HostLoopError) as info:
    H.abort(loop._replace(safety_stop=broken_stop), state, 4, {"phase": "fit"}, ValueError("bad"))
  message = str(info.value)
  assert message.startswith("host loop aborted at iteration 4, fit: ValueError: bad.")
  assert message.endswith("; the safety stop itself raised OSError: brake stuck")
  assert info.value.state is state and (info.value.rollout, info.value.step) == (None, None)
  assert "iteration 1, explore rollout 2 step 0:" in H.abort_message(1, {"phase": "explore", "rollout": 2, "step": 0},
                                                                      RuntimeError())
  with pytest.raises(TypeError, match="safety_stop must be callable"):
    H.make_host_loop(loop.env, loop.learner, loop.config, safety_stop=3)
  with pytest.raises(TypeError, match="env.spec must be a dpp_jax.EnvSpec"):
    H.make_host_loop(object(), loop.learner, loop.config)


def test_gymnasium_action_spaces_and_default_obs_scale():
  from gymnasium import spaces

  table, start, commands = H._gymnasium_actions(spaces.Discrete(3, start=-1), None)
  np.testing.assert_array_equal(table, np.eye(3))
  assert (start, commands) == (-1, None)  # action a sends start + a
  box = spaces.Box(-1.0, 1.0, (2, 1), np.float32)
  table, start, commands = H._gymnasium_actions(box, [[0.5, -0.5], [0.0, 1.0]])
  assert start == 0 and commands.shape == (2, 2, 1) and commands.dtype == np.float32
  np.testing.assert_array_equal(commands[0, :, 0], [0.5, -0.5])
  with pytest.raises(TypeError, match="Discrete or Box"):
    H._gymnasium_actions(spaces.MultiBinary(2), None)
  obs = spaces.Box(np.array([-2.0, -np.inf, 0.0, -1e7]), np.array([4.0, np.inf, 0.0, 1e7]), dtype=np.float64)
  np.testing.assert_array_equal(H._default_obs_scale(obs), [3.0, 1.0, 1.0, 1.0])  # only bounded dims scale
