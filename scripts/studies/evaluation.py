"""What a learned policy does: greedy tests and rollouts, values on states, replays of a run.

  train_with_test        `train` whose test is a greedy rollout of its own length and params
  greedy_trajectory      one greedy rollout: obs [J+1], action [J], reward [J]
  record_episode         a rollout (greedy or uniformly random) keeping every env state
  random_rollouts        a batch of rollouts of uniformly random actions (throughput benchmarks)
  state_values           V(s) = L_ηΨ(s, ·) of learned preferences at given states
  value_and_policy_maps  a value (M_ηΨ or max_a Q) and the greedy action on a 2-D state grid
  make_replay_fits       a kernel run's T fits replayed on its final sample buffer
  make_policy_rollouts   greedy rollouts of each iteration's kernel policy Ψ_k

Everything here is jittable JAX on the `dpp_jax.env.Env` protocol (no MuJoCo).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dpp_jax import operators
from dpp_jax.buffer import Buffer, Transitions
from dpp_jax.hparams import HParams, check_positive_int
from dpp_jax.train import TrainConfig, make_trainer, rollout, test_score


def train_with_test(env, learner, cfg: TrainConfig, test_steps: int, env_params=None, test_params=None):
  """`train(key, hparams)` of `dpp_jax.train` whose ``test_reward``/``success`` come from a
  greedy test of ``test_steps`` steps under ``test_params`` (default: the env's default
  params, a deterministic start), whatever the exploration rollout length J or the
  exploration params ``env_params``.

  The trainer's own J-step test stays in the metrics as ``test_reward_j``.
  """
  check_positive_int("test_steps", test_steps)
  trainer = make_trainer(env, learner, cfg, env_params)
  test_params = env.default_params() if test_params is None else test_params
  spec = env.spec

  def test(learner_state, hparams):
    prefs = lambda obs: learner.preferences(learner_state, hparams, obs)  # noqa: E731
    traj, _ = rollout(env, test_params, prefs, jax.random.PRNGKey(0), test_steps, greedy=True)
    return test_score(traj.reward, spec.test_metric)

  def iteration(hparams, state, _):
    state, m = trainer.run(state, hparams, 1)
    m = {k: v[0] for k, v in m.items()}
    reward = test(state.learner_state, hparams)
    m["test_reward_j"] = m["test_reward"]
    m["test_reward"] = reward
    m["success"] = reward > spec.success_threshold
    m["nan"] = m["nan"] | ~jnp.isfinite(reward)
    return state, m

  def train(key, hparams):
    return jax.lax.scan(lambda s, x: iteration(hparams, s, x), trainer.init(key, hparams), None,
                        length=cfg.iterations)

  return train


def greedy_trajectory(env, params, learner, learner_state, hparams, steps: int, key=None) -> dict:
  """One jitted greedy rollout of `steps` steps from ``env.reset(params, key)``.

  Args:
    key: the rollout's key (default ``jax.random.key(0)``).

  Returns:
    dict of NumPy arrays: obs [J+1, d_s] (the start state first), action [J], reward [J].
  """
  key = jax.random.key(0) if key is None else key
  logits = lambda obs: learner.preferences(learner_state, hparams, obs)  # noqa: E731
  traj, _ = jax.jit(lambda k: rollout(env, params, logits, k, steps, greedy=True))(key)
  obs = np.concatenate([np.asarray(traj.obs[:1]), np.asarray(traj.next_obs)])
  return dict(obs=obs, action=np.asarray(traj.action), reward=np.asarray(traj.reward))


class Episode(NamedTuple):
  """One rollout, on the host.

  Attributes:
    states: the env state pytree with a leading [J + 1] axis (t = 0 the start state).
    actions: [J] int. rewards: [J].
  """

  states: Any
  actions: np.ndarray
  rewards: np.ndarray


def _action_fn(learner, num_actions: int):
  """action_fn(args, obs, key) -> int action; args = (learner_state, hparams) or ()."""
  if learner is None:
    return lambda args, obs, key: jax.random.randint(key, (), 0, num_actions, jnp.int32)

  def greedy(args, obs, key):
    del key
    learner_state, hparams = args
    return operators.greedy_action(learner.preferences(learner_state, hparams, obs)).astype(jnp.int32)

  return greedy


def record_episode(env, params, steps: int, seed: int = 0, learner=None, learner_state=None,
                   hparams=None) -> Episode:
  """Rolls a policy out for `steps` env steps from `env.reset` (jitted), keeping every state.

  The policy is greedy in `learner`'s preferences at (`learner_state`, `hparams`), or
  uniformly random actions when `learner` is None. The key ``PRNGKey(seed)`` splits
  into the reset's key and one key per step.
  """
  action_fn = _action_fn(learner, env.spec.num_actions)
  args = () if learner is None else (learner_state, hparams)

  @jax.jit
  def run(args, key):
    key_reset, key_steps = jax.random.split(key)
    state0 = env.reset(params, key_reset)

    def body(state, key):
      action = action_fn(args, env.observe(params, state), key)
      new, reward = env.step(params, state, action)
      return new, (new, action, reward)

    _, (states, actions, rewards) = jax.lax.scan(body, state0, jax.random.split(key_steps, steps))
    states = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), state0, states)
    return states, actions, rewards

  states, actions, rewards = jax.device_get(run(args, jax.random.PRNGKey(seed)))
  return Episode(jax.tree.map(np.asarray, states), np.asarray(actions), np.asarray(rewards))


def random_rollouts(env, steps: int, state_axis: int | None = None):
  """Jitted (params, state, keys [B]) → (obs, rewards) [B, steps] of uniformly random actions.

  A batch of B rollouts, one per key, from one start state, or (``state_axis=0``) from a
  batch of start states [B].
  """

  def one(params, state, key):
    actions = jax.random.randint(key, (steps,), 0, env.spec.num_actions, jnp.int32)

    def body(s, a):
      s2, r = env.step(params, s, a)
      return s2, (env.observe(params, s2), r)

    return jax.lax.scan(body, state, actions)[1]

  return jax.jit(jax.vmap(one, in_axes=(None, state_axis, 0)))


def state_values(learner, learner_state, hparams: HParams, obs) -> np.ndarray:
  """[N] V(s) = L_ηΨ(s, ·) (eq. 3.14) of the learned preferences at states obs [N, d_s]."""

  def one(o):
    return operators.scaled_log_sum_exp(learner.preferences(learner_state, hparams, o), hparams.eta)

  return np.asarray(jax.jit(jax.vmap(one))(jnp.asarray(obs)))


def value_and_policy_maps(learner, state, hparams, family: str, points: int, x_range: tuple[float, float],
                          y_range: tuple[float, float]):
  """A value and the greedy action on a points × points grid of 2-D states (x, y).

  The value is M_ηΨ (eq. 3.15) for the DPP family (``family="dpp"``), max_a Q for the
  greedy ones (LSPI). For the pendulum, x = θ ∈ [−π, π] and y = θ̇.

  Returns:
    (x [P], y [P], value [P_y, P_x], action [P_y, P_x]).
  """
  x = np.linspace(*x_range, points)
  y = np.linspace(*y_range, points)
  obs = jnp.asarray(np.stack(np.meshgrid(x, y), -1).reshape(-1, 2), jnp.result_type(float))

  def one(o):
    psi = learner.preferences(state, hparams, o)
    v = operators.boltzmann_softmax(psi, hparams.eta) if family == "dpp" else jnp.max(psi)
    return v, operators.greedy_action(psi)

  v, a = jax.jit(jax.vmap(one))(obs)
  return x, y, np.asarray(v).reshape(points, points), np.asarray(a).reshape(points, points)


def make_replay_fits(learner, config: TrainConfig):
  """`replay(buffer, hparams)`: the T fits of one kernel run, replayed on its final sample buffer.

  Iteration k of `dpp_jax.train` fits on the buffer's first (k+1)·I·J rows with rows
  [k·I·J, (k+1)·I·J) as the new batch; the later rows are masked by `Buffer.size` (and the
  quarantined ones by `Buffer.valid`, kept from the run), so the
  replay repeats the run's fits without the simulation (up to the float rounding of the
  vmapped program). Each iteration's Ψ_k is kept as (α_k, b_k, action weights W_k) on the
  final dictionary, which holds iteration k's as its prefix (the ALD dictionary only
  appends, §5.1.3).

  Returns:
    replay(buffer, hparams) -> (final learner state, dict alpha [T, C], offset [T],
    action_weights [T, C, A], dictionary_size [T]).
  """
  per = config.samples_per_iteration

  def replay(buf: Buffer, hp: HParams):
    def body(state, k):
      rows = jax.tree.map(lambda x: jax.lax.dynamic_slice_in_dim(x, k * per, per, 0), buf.data)
      prefix = Buffer(data=buf.data, size=(k + 1) * jnp.int32(per), valid=buf.valid)
      state, metrics = learner.fit(state, prefix, Transitions(*rows), hp)
      return state, dict(alpha=state.alpha, offset=state.offset, action_weights=state.action_weights,
                         dictionary_size=metrics["dictionary_size"])

    state0 = learner.init(jax.random.PRNGKey(0), hp)
    return jax.lax.scan(body, state0, jnp.arange(config.iterations, dtype=jnp.int32))

  return replay


def make_policy_rollouts(env, env_params, learner, steps: int):
  """`rollouts(base_state, hparams, alpha, offset, weights)`: greedy rollouts of the
  kernel policies Ψ_k = base dictionary with (α_k, b_k, W_k), one per k (vmapped).

  Args (of the returned function):
    base_state: a KernelState whose dictionary holds every Ψ_k's entries as a prefix.
    alpha, offset, weights: [K, C], [K], [K, C, A].

  Returns (of the returned function):
    obs [K, J+1, d_s], action [K, J], reward [K, J].
  """

  def one(state, hparams, a, b, w):
    state = state._replace(alpha=a, offset=b, action_weights=w)
    logits = lambda obs: learner.preferences(state, hparams, obs)  # noqa: E731
    traj, _ = rollout(env, env_params, logits, jax.random.PRNGKey(0), steps, greedy=True)
    return jnp.concatenate([traj.obs[:1], traj.next_obs], axis=0), traj.action, traj.reward

  return jax.vmap(one, in_axes=(None, None, 0, 0, 0))
