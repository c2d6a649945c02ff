"""Learning against a host-side environment: rollouts in Python, act and fit jitted.

`dpp_jax.train` compiles a whole run, environment included. Here the environment is any
Python object (a real robot behind ROS, MuJoCo's C engine, a Gymnasium task) and only the
learner runs under `jax.jit`:

  trainer = make_host_trainer(host_env, learner, TrainConfig(...))
  state, metrics = trainer.train(key, hparams, callback=save_checkpoint)

One iteration k, as in `dpp_jax.train` (Algorithms 4–6):
  1. I exploration rollouts of J steps, each from ``env.reset()``; at every step the
     jitted ``act`` draws a ~ softmax(η_explore·Ψ_k(s, ·)) (eqs. 3.26, 5.9), uniformly at
     k = 0 when ``config.random_first_iteration`` (§5.1.4), and the host calls
     ``env.step(a)``;
  2–3. the jitted ``fit`` appends the I·J transitions to the sample-reuse buffer and
     calls ``learner.fit`` (one compiled program for every iteration: the buffer has the
     fixed capacity T·I·J);
  4. a greedy test rollout of J steps from ``env.reset()`` gives ``test_reward`` and
     ``success``.

Structure, as `dpp_jax.train`'s `Loop` and its module functions: `make_host_loop` checks
the arguments and builds a `HostLoop` (the static pieces: env, learner, config, safety
stop, float dtype, the jitted `host_act` and `host_fit`); each stage is a function of it
(`host_init`, `warmup`, `explore` for 1, `host_fit` for 2–3, `greedy_test_rollout` for 4,
`host_metrics`, `abort`, `run_iteration`, `host_run`, `host_train`), and
`make_host_trainer` binds them to the loop as a `HostTrainer`.

Same as `dpp_jax.train`: the learners, `TrainConfig`, `TrainState` (so checkpoints of
either loop restore into the other), the buffer, the metrics keys (the learner's fit
metrics, ``test_reward``, ``success``, ``explore_reward``, ``quarantined``, ``nan``,
``iteration``), the quarantine of non-finite samples (a NaN observation or reward from
the env is stored as zeros and left out of every fit, `dpp_jax.buffer`) and
the PRNG key schedule: with a deterministic environment that matches a JAX one, the two
loops draw the same actions (tests/test_host.py: MuJoCo C against the JAX reacher).

Conventions:
  - `HostEnv`: ``spec`` (an `EnvSpec`), ``reset() -> obs`` and ``step(action) ->
    (obs, reward)`` or ``(obs, reward, done)``; ``action`` is a Python int in [0, A);
    obs is anything `np.asarray` turns into [spec.obs_size] floats. An optional
    ``stop()`` is the safety stop (below).
  - Episodes that end early (``done``): an exploration rollout records the transition
    (its next_obs is the final observation), calls ``env.reset()`` and goes on, so every
    iteration still has exactly I·J samples (fixed shapes, no recompiles). Transitions
    carry no terminal flag: the learners bootstrap through an episode's end as they do
    everywhere in the thesis's tasks (use a terminal reward to mark failure, e.g.
    `GymnasiumHostEnv(terminal_reward=...)`). The test rollout stops at its first
    ``done``: its test reward is the sum of the rewards so far (``test_metric="sum"``)
    or the last one received (``"last"``).
  - Exceptions (a sensor timeout, an emergency stop, Ctrl-C) mid-iteration: the
    iteration is discarded whole: the partial rollout and, if the failure came after
    ``fit``, the refit too. The safety stop is called first (``safety_stop`` argument,
    else ``env.stop`` if the env has one). An ``Exception`` is re-raised as a
    `HostLoopError` (``from`` the original) whose ``state`` is the `TrainState` from
    before the iteration, with the iteration, phase, rollout and step in the message;
    ``KeyboardInterrupt`` and ``SystemExit`` are re-raised as they are, with that context
    added as a note. Every finished iteration's state has been handed to the callback
    (e.g. checkpointed), so nothing saved is lost; resume with
    ``trainer.run(error.state, hparams, ...)``.
  - Keys are raw ``uint32[2]`` PRNG keys (`jax.random.PRNGKey`), as `make_sweep` makes.
"""

from __future__ import annotations

import functools
import time
from typing import Any, Callable, NamedTuple, NoReturn, Protocol, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from dpp_jax import operators
from dpp_jax.buffer import Transitions, buffer_add, newest_rows
from dpp_jax.env import EnvSpec
from dpp_jax.hparams import HParams, hparams_violations, validate_hparams
from dpp_jax.learners.base import Learner
from dpp_jax.train import (TrainConfig, TrainState, batch_metrics, exploration_logits, initial_state, target_divergence,
                           test_score)

Callback = Callable[[int, TrainState, dict], Any]


class HostEnv(Protocol):
  """A Python-side environment (see the module docstring).

  ``step`` returns ``(obs, reward)`` or ``(obs, reward, done)``. Optionally ``stop()``:
  bring the system to a safe halt (called when an iteration is aborted).
  """

  spec: EnvSpec

  def reset(self) -> Any: ...

  def step(self, action: int) -> tuple: ...


class HostLoopError(RuntimeError):
  """An iteration of the host loop failed; it was discarded.

  Attributes:
    state: the `TrainState` from before the failed iteration (resume from it).
    iteration: index k of the failed iteration.
    phase: ``"explore"``, ``"fit"`` or ``"test"``.
    rollout: exploration rollout index i (None outside ``"explore"``).
    step: step index j within the rollout (None in ``"fit"``).
  """

  def __init__(self, message: str, *, state: TrainState, iteration: int, phase: str, rollout, step):
    super().__init__(message)
    self.state = state
    self.iteration = iteration
    self.phase = phase
    self.rollout = rollout
    self.step = step


class HostTrainer(NamedTuple):
  """The host loop's pieces: `make_host_trainer` binds the module's stage functions to
  one `HostLoop` (``functools.partial``).

  Attributes:
    init: ``(key, hparams) -> TrainState``, as `make_trainer(...).init` (`host_init`).
    act: jitted ``(learner_state, hparams, obs, key, uniform, greedy) -> int32 []``
      (`host_act`).
    fit: jitted ``(state, hparams, batch, next_key) -> (state, metrics)``: buffer append,
      ``learner.fit`` and ``explore_reward`` (`host_fit`).
    warmup: ``(state, hparams) -> seconds``: compiles (and runs once, on dummy inputs,
      discarding the results) act and fit, so the first real step does not wait for XLA.
    run_iteration: ``(state, hparams, callback=None) -> (state, metrics)``, one iteration.
    run: ``(state, hparams, num_iterations=None, callback=None) -> (state, metrics)``,
      metrics stacked as NumPy [n] arrays like `Trainer.run`'s (`host_run`).
    train: ``(key, hparams, callback=None)``: `init` then T iterations (`host_train`).
    config: the `TrainConfig`.
  """

  init: Callable[..., TrainState]
  act: Callable[..., jax.Array]
  fit: Callable[..., tuple[TrainState, dict]]
  warmup: Callable[..., float]
  run_iteration: Callable[..., tuple[TrainState, dict]]
  run: Callable[..., tuple[TrainState, dict]]
  train: Callable[..., tuple[TrainState, dict]]
  config: TrainConfig


class HostLoop(NamedTuple):
  """The static pieces of one host loop, as `dpp_jax.train.Loop` is of the compiled one;
  `make_host_loop` checks the arguments and builds it.

  Attributes:
    env: the `HostEnv`.
    spec: ``env.spec`` (checked to be an `EnvSpec` when the loop was built).
    learner: the `Learner`.
    config: the static `TrainConfig` (T, I, J, random_first_iteration).
    safety_stop: called (no arguments) when an iteration is aborted, or None.
    dtype: the NumPy float dtype of observations and rewards (JAX's default float).
    act: `host_act` of the learner, jitted: one program for every step and every value
      of the hyperparameters.
    fit: `host_fit` of the learner, jitted: one program for every iteration.
  """

  env: HostEnv
  spec: EnvSpec
  learner: Learner
  config: TrainConfig
  safety_stop: Callable[[], Any] | None
  dtype: np.dtype
  act: Callable[..., jax.Array]
  fit: Callable[..., tuple[TrainState, dict]]


def _rollout_step_keys(rollout_key, num_steps: int):
  """One rollout's J step keys: `dpp_jax.train.rollout` splits its key into (reset, steps)
  and the steps key into J."""
  _, key_steps = jax.random.split(rollout_key)
  return jax.random.split(key_steps, num_steps)


def iteration_keys(key, num_rollouts: int, num_steps: int):
  """The key schedule of `dpp_jax.train`: (next run key, step keys [I, J, 2]).

  train.py splits the run key into (next, collect, test), the collect key into I rollout
  keys, and each rollout key into (reset, steps) with J step keys; host envs reset
  without a key, and the greedy test rollout needs none.
  """
  key, key_collect, _ = jax.random.split(key, 3)
  step_keys = functools.partial(_rollout_step_keys, num_steps=num_steps)
  return key, jax.vmap(step_keys)(jax.random.split(key_collect, num_rollouts))


_iteration_keys_jit = jax.jit(iteration_keys, static_argnums=(1, 2))


def _check_raw_key(key, name: str = "key"):
  """`key` as a jax.Array, or TypeError unless it is a raw uint32[2] PRNG key."""
  key = jnp.asarray(key) if not isinstance(key, jax.Array) else key
  if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) or key.shape != (2,) or key.dtype != jnp.uint32:
    raise TypeError(f"{name} must be a raw uint32[2] key (jax.random.PRNGKey), got {key.dtype}{list(key.shape)}")
  return key


def _split_step(result, obs_size: int, dtype) -> tuple[np.ndarray, float, bool]:
  """(obs [d_s], reward, done) from a HostEnv.step result."""
  if not isinstance(result, tuple) or len(result) not in (2, 3):
    raise ValueError(f"env.step must return (obs, reward) or (obs, reward, done), got {type(result).__name__}")
  done = bool(result[2]) if len(result) == 3 else False
  return _as_obs(result[0], obs_size, dtype), float(result[1]), done


def _as_obs(obs, obs_size: int, dtype) -> np.ndarray:
  """An observation as a flat [obs_size] array of `dtype`, or ValueError."""
  obs = np.asarray(obs, dtype=dtype).reshape(-1)
  if obs.shape != (obs_size,):
    raise ValueError(f"observation must have spec.obs_size={obs_size} values, got shape {obs.shape}")
  return obs


def host_act(learner: Learner, learner_state, hparams: HParams, obs, key, uniform, greedy):
  """One action, int32 []: argmax Ψ(s, ·) when `greedy`, else a draw from
  softmax(η_explore·Ψ(s, ·)) (zero logits, i.e. uniform, when `uniform`), exactly as
  `dpp_jax.train.rollout` picks it (`exploration_logits`, `operators.greedy_action`)."""
  psi = learner.preferences(learner_state, hparams, obs)
  logits = exploration_logits(psi, hparams, uniform)
  sampled = jax.random.categorical(key, logits).astype(jnp.int32)
  return jnp.where(greedy, operators.greedy_action(psi).astype(jnp.int32), sampled)


def host_fit(learner: Learner, state: TrainState, hparams: HParams, batch: Transitions, next_key):
  """Steps 2–3 (Alg. 4 lines 4–15) for one iteration's batch, as `dpp_jax.train.learn`:
  buffer append and ``learner.fit``. Returns the state with `next_key` and the iteration
  count + 1, and the learner's metrics plus ``explore_reward`` (the mean reward of the
  batch's valid rows), ``quarantined`` (its non-finite rows, left out of the fit) — both
  `dpp_jax.train.batch_metrics` —, ``diverged`` (`dpp_jax.train.target_divergence`) and ``invalid_hparams`` (the same flag as the compiled
  loop's)."""
  buffer = buffer_add(state.buffer, batch)
  learner_state, fit_metrics = learner.fit(state.learner_state, buffer, batch, hparams)
  metrics = dict(fit_metrics, diverged=target_divergence(learner, fit_metrics, buffer, hparams, state.iteration))
  metrics.update(batch_metrics(batch, *newest_rows(buffer, batch.action.shape[0])))
  metrics["invalid_hparams"] = hparams_violations(hparams)
  return TrainState(learner_state, buffer, next_key, state.iteration + 1), metrics


def make_host_loop(env: HostEnv, learner: Learner, config: TrainConfig,
                   safety_stop: Callable[[], Any] | None = None) -> HostLoop:
  """The `HostLoop` of one host environment, learner and static config (arguments as
  `make_host_trainer`'s; TypeError for a malformed one); jits act and fit."""
  if not isinstance(config, TrainConfig):
    raise TypeError(f"config must be a TrainConfig, got {type(config).__name__}")
  spec = getattr(env, "spec", None)
  if not isinstance(spec, EnvSpec):
    raise TypeError(f"env.spec must be a dpp_jax.EnvSpec, got {type(spec).__name__}")
  for method in ("reset", "step"):
    if not callable(getattr(env, method, None)):
      raise TypeError(f"env must have a callable {method}() (dpp_jax.host.HostEnv)")
  if safety_stop is None:
    safety_stop = getattr(env, "stop", None)
  if safety_stop is not None and not callable(safety_stop):
    raise TypeError("safety_stop must be callable")
  return HostLoop(env=env, spec=spec, learner=learner, config=config, safety_stop=safety_stop,
                  dtype=np.dtype(jnp.result_type(float)), act=jax.jit(functools.partial(host_act, learner)),
                  fit=jax.jit(functools.partial(host_fit, learner)))


def host_init(loop: HostLoop, key, hparams: HParams) -> TrainState:
  """As `make_trainer(...).init`: the same learner state, empty buffer and run key."""
  return initial_state(loop.learner, _check_raw_key(key), hparams, loop.config.buffer_capacity, loop.spec.obs_size)


def warmup(loop: HostLoop, state: TrainState, hparams: HParams) -> float:
  """Compiles act (sampling and greedy), fit and the key schedule before the environment
  moves, running each once on dummy inputs (results discarded); returns the seconds."""
  start = time.perf_counter()
  hparams = _as_arrays(hparams)
  obs = np.zeros((loop.spec.obs_size,), loop.dtype)
  key = np.zeros((2,), np.uint32)
  for greedy in (False, True):
    jax.block_until_ready(loop.act(state.learner_state, hparams, obs, key, False, greedy))
  n = loop.config.samples_per_iteration
  obs_rows = np.zeros((n, loop.spec.obs_size), loop.dtype)
  batch = Transitions(obs_rows, np.zeros((n,), np.int32), np.zeros((n,), loop.dtype), obs_rows)
  next_key, _ = _iteration_keys_jit(_check_raw_key(state.key, "state.key"), loop.config.rollouts, loop.config.steps)
  jax.block_until_ready(loop.fit(state, hparams, batch, next_key))
  return time.perf_counter() - start


def choose_action(loop: HostLoop, learner_state, hparams: HParams, obs, key, uniform: bool, greedy: bool) -> int:
  """`loop.act` as a Python int, checked to lie in [0, A) (ValueError otherwise)."""
  action = int(loop.act(learner_state, hparams, obs, key, uniform, greedy))
  num_actions = loop.spec.num_actions
  if not 0 <= action < num_actions:  # a NaN Ψ can make argmax/categorical misbehave
    raise ValueError(f"act returned action {action} outside [0, {num_actions})")
  return action


def explore(loop: HostLoop, learner_state, hparams: HParams, step_keys: np.ndarray, uniform: bool,
            where: dict) -> Transitions:
  """Step 1 on the host: I rollouts of J steps, each from ``env.reset()``, with the step
  keys [I, J, 2] of `iteration_keys`; rows in rollout-major order, as train.py's.

  A ``done`` step is recorded (its next_obs is the final observation) and the episode
  restarts from ``env.reset()``, so the batch always has I·J rows. `where` (the context
  `abort` reports) is updated in place with the rollout and step being run.
  """
  env, obs_size, dtype = loop.env, loop.spec.obs_size, loop.dtype
  num_rollouts, num_steps = loop.config.rollouts, loop.config.steps
  n = num_rollouts * num_steps
  obs_buf = np.zeros((n, obs_size), dtype)
  next_buf = np.zeros((n, obs_size), dtype)
  action_buf = np.zeros((n,), np.int32)
  reward_buf = np.zeros((n,), dtype)
  for i in range(num_rollouts):
    where.update(rollout=i, step=None)
    obs = _as_obs(env.reset(), obs_size, dtype)
    for j in range(num_steps):
      where["step"] = j
      action = choose_action(loop, learner_state, hparams, obs, step_keys[i, j], uniform, False)
      next_obs, reward, done = _split_step(env.step(action), obs_size, dtype)
      row = i * num_steps + j
      obs_buf[row], action_buf[row], reward_buf[row], next_buf[row] = obs, action, reward, next_obs
      obs = _as_obs(env.reset(), obs_size, dtype) if done and j + 1 < num_steps else next_obs
  return Transitions(obs_buf, action_buf, reward_buf, next_buf)


def greedy_test_rollout(loop: HostLoop, learner_state, hparams: HParams, where: dict):
  """Step 4 on the host: the greedy rollout of J steps from ``env.reset()``, stopped at
  its first ``done``; returns its `dpp_jax.train.test_score`. Updates `where` as `explore` does."""
  where.update(rollout=None, step=None)
  obs = _as_obs(loop.env.reset(), loop.spec.obs_size, loop.dtype)
  no_key = np.zeros((2,), np.uint32)  # greedy: the key is not used
  rewards = []
  for j in range(loop.config.steps):
    where["step"] = j
    action = choose_action(loop, learner_state, hparams, obs, no_key, False, True)
    obs, reward, done = _split_step(loop.env.step(action), loop.spec.obs_size, loop.dtype)
    rewards.append(reward)
    if done:
      break
  return test_score(np.asarray(rewards, loop.dtype), loop.spec.test_metric, xp=np)


def host_metrics(fit_metrics: dict, test_reward, spec: EnvSpec, iteration: int, dtype) -> dict:
  """One iteration's metrics as NumPy arrays, the keys of `dpp_jax.train.iteration_metrics`
  (plus ``invalid_hparams``): `host_fit`'s, fetched from the device, then ``test_reward``,
  ``success`` (test reward > ``spec.success_threshold``), ``nan`` (the learner's flag or a
  non-finite test reward; a quarantined sample alone does not raise it) and ``iteration``.
  Computed here in NumPy, not by `iteration_metrics`: the test rollout runs on the host
  after the jitted fit, which has already taken ``explore_reward`` and ``quarantined``
  (`HostTrainer.fit` returns them)."""
  metrics = {name: np.asarray(value) for name, value in jax.device_get(fit_metrics).items()}
  metrics["test_reward"] = np.asarray(test_reward, dtype)
  metrics["success"] = np.asarray(test_reward > spec.success_threshold)
  metrics["nan"] = np.logical_or(metrics.get("nan", False), ~np.isfinite(test_reward))
  metrics["iteration"] = np.asarray(iteration, np.int32)
  return metrics


def abort_message(k: int, where: dict, error: BaseException) -> str:
  """Where iteration k failed, with what, and that it was discarded."""
  phase, i, j = where["phase"], where.get("rollout"), where.get("step")
  at = f"iteration {k}, {phase}"
  at += (f" rollout {i}" if i is not None else "") + (f" step {j}" if j is not None else "")
  return (
    f"host loop aborted at {at}: {type(error).__name__}: {error}. The iteration was discarded; "
    f"the state from before it is kept (HostLoopError.state, iteration {k})"
  )


def abort(loop: HostLoop, state: TrainState, k: int, where: dict, error: BaseException) -> NoReturn:
  """The safety stop, then the error with its context (module docstring): an `Exception`
  as a `HostLoopError` (``from`` it) holding `state`; KeyboardInterrupt and SystemExit as
  they are, the `abort_message` added as a note."""
  message = abort_message(k, where, error)
  if loop.safety_stop is not None:
    try:
      loop.safety_stop()
    except Exception as stop_error:  # report it, keep the original error
      message += f"; the safety stop itself raised {type(stop_error).__name__}: {stop_error}"
  if not isinstance(error, Exception):  # KeyboardInterrupt, SystemExit: keep their type
    error.add_note(message)
    raise error
  raise HostLoopError(message, state=state, iteration=k, phase=where["phase"], rollout=where.get("rollout"),
                      step=where.get("step")) from error


def run_iteration(loop: HostLoop, state: TrainState, hparams: HParams, callback: Callback | None = None):
  """One iteration (collect → fit → greedy test); atomic on failure (module docstring).
  Hands the new state and metrics to `callback(k, state, metrics)`, then returns them."""
  config = loop.config
  k = int(state.iteration)
  if k >= config.iterations:
    raise ValueError(
      f"state.iteration={k}: the buffer holds config.iterations={config.iterations} iterations of samples"
    )
  hparams = _as_arrays(hparams)
  run_key = _check_raw_key(state.key, "state.key")
  where = {"phase": "explore"}
  try:
    next_key, step_keys = _iteration_keys_jit(run_key, config.rollouts, config.steps)
    uniform = bool(config.random_first_iteration and k == 0)
    batch = explore(loop, state.learner_state, hparams, np.asarray(step_keys), uniform, where)
    where.update(phase="fit", rollout=None, step=None)
    new_state, fit_metrics = loop.fit(state, hparams, batch, next_key)
    where["phase"] = "test"
    test_reward = greedy_test_rollout(loop, new_state.learner_state, hparams, where)
  except BaseException as error:  # re-raised by abort
    abort(loop, state, k, where, error)
  metrics = host_metrics(fit_metrics, test_reward, loop.spec, k, loop.dtype)
  if callback is not None:
    callback(k, new_state, metrics)
  return new_state, metrics


def host_run(loop: HostLoop, state: TrainState, hparams: HParams, num_iterations: int | None = None,
             callback: Callback | None = None):
  """`num_iterations` more iterations (default: up to T). Metrics are [n] NumPy arrays."""
  if num_iterations is None:
    num_iterations = loop.config.iterations - int(state.iteration)
  rows = []
  for _ in range(num_iterations):
    state, metrics = run_iteration(loop, state, hparams, callback)
    rows.append(metrics)
  return state, _stack(rows)


def host_train(loop: HostLoop, key, hparams: HParams, callback: Callback | None = None):
  """A whole run: `host_init` then T iterations."""
  return host_run(loop, host_init(loop, key, hparams), hparams, loop.config.iterations, callback)


def make_host_trainer(
  env: HostEnv,
  learner: Learner,
  config: TrainConfig,
  *,
  safety_stop: Callable[[], Any] | None = None,
) -> HostTrainer:
  """Builds the host loop for one host environment, learner and static config.

  Args:
    env: a `HostEnv` (``spec``, ``reset()``, ``step(action)``).
    learner: any `Learner` built for ``env.spec`` (e.g. ``kdpp(env.spec)``).
    config: the `TrainConfig` (T, I, J, random_first_iteration).
    safety_stop: called (no arguments) when an iteration is aborted, before the
      exception propagates; default ``env.stop`` if the env has one.

  Returns:
    A `HostTrainer`: the stage functions bound to `make_host_loop`'s `HostLoop`.
  """
  loop = make_host_loop(env, learner, config, safety_stop)
  return HostTrainer(init=functools.partial(host_init, loop), act=loop.act, fit=loop.fit,
                     warmup=functools.partial(warmup, loop), run_iteration=functools.partial(run_iteration, loop),
                     run=functools.partial(host_run, loop), train=functools.partial(host_train, loop), config=config)


def _as_arrays(hparams: HParams) -> HParams:
  """Validated hyperparameters as arrays of the default float dtype, so that Python
  floats and arrays (and new values) all hit the same compiled act and fit."""
  validate_hparams(hparams)
  return hparams.as_arrays()


def _stack(rows: Sequence[dict]) -> dict:
  """Per-iteration metric dicts stacked into one dict of [n] arrays ({} for none)."""
  if not rows:
    return {}
  return {name: np.stack([row[name] for row in rows]) for name in rows[0]}


class GymnasiumHostEnv:
  """A `HostEnv` around a `gymnasium.Env` with a Box observation space.

  Actions: a ``Discrete(n)`` space has A = n actions (``start + a`` is sent), encoded by
  `action_table` [n, d_a] (default: one-hot, ``eye(n)``); a ``Box`` action space needs
  `action_table` [A, prod(shape)]: row a is the action sent (reshaped to the space's
  shape) and its encoding for kernels. ``done`` = terminated or truncated.

  Args:
    env: the Gymnasium environment (e.g. ``gymnasium.make("CartPole-v1")``).
    action_table: see above.
    obs_scale: [d_s] kernel/feature scale of the observation; default: half the range of
      each bounded observation dimension (|bound| < 1e6), 1 for unbounded ones.
    horizon: `spec.horizon`; default ``env.spec.max_episode_steps`` (or 200).
    success_threshold: the test reward must exceed it; default the Gymnasium spec's
      ``reward_threshold`` (or +inf: never).
    test_metric: ``"sum"`` (the episode return; default) or ``"last"``.
    terminal_reward: if given, the reward of a step that *terminates* the episode (not
      one that is truncated), e.g. −1 for CartPole's fall, whose Gymnasium reward is +1
      like every other step's: the transitions carry no terminal flag, so this is how
      the learner sees failure.
    seed: seeds the first ``reset`` (Gymnasium's ``reset(seed=...)``); later resets
      continue that generator, so a run is reproducible.
    name: `spec.name`; default the Gymnasium id.
  """

  def __init__(
    self,
    env,
    action_table=None,
    *,
    obs_scale=None,
    horizon: int | None = None,
    success_threshold: float | None = None,
    test_metric: str = "sum",
    terminal_reward: float | None = None,
    seed: int | None = None,
    name: str | None = None,
  ):
    from gymnasium import spaces  # optional dependency: only this adapter needs it

    obs_space, act_space = env.observation_space, env.action_space
    if not isinstance(obs_space, spaces.Box):
      raise TypeError(f"env.observation_space must be a gymnasium Box, got {type(obs_space).__name__}")
    obs_size = int(np.prod(obs_space.shape))
    table, self._start, self._commands = _gymnasium_actions(act_space, action_table)
    if obs_scale is None:
      obs_scale = _default_obs_scale(obs_space)
    gym_spec = getattr(env, "spec", None)
    if horizon is None:
      horizon = getattr(gym_spec, "max_episode_steps", None) or 200
    if success_threshold is None:
      threshold = getattr(gym_spec, "reward_threshold", None)
      success_threshold = float("inf") if threshold is None else float(threshold)
    self.env = env
    self.terminal_reward = None if terminal_reward is None else float(terminal_reward)
    self._seed = seed
    self.spec = EnvSpec(
      name=name or getattr(gym_spec, "id", None) or type(env).__name__,
      obs_size=obs_size,
      action_table=table,
      obs_scale=np.asarray(obs_scale, np.float64),
      horizon=int(horizon),
      success_threshold=float(success_threshold),
      test_metric=test_metric,
    )

  def reset(self) -> np.ndarray:
    seed, self._seed = self._seed, None
    obs, _ = self.env.reset(seed=seed)
    return np.asarray(obs, np.float64).ravel()

  def step(self, action: int) -> tuple[np.ndarray, float, bool]:
    action = int(action)
    if not 0 <= action < self.spec.num_actions:
      raise ValueError(f"action must be in [0, {self.spec.num_actions}), got {action}")
    command = self._start + action if self._commands is None else self._commands[action]
    obs, reward, terminated, truncated, _ = self.env.step(command)
    if terminated and self.terminal_reward is not None:
      reward = self.terminal_reward
    return np.asarray(obs, np.float64).ravel(), float(reward), bool(terminated or truncated)

  def close(self) -> None:
    self.env.close()


def _gymnasium_actions(act_space, action_table):
  """(action table [A, d_a], start, commands) for a Gymnasium action space (see
  `GymnasiumHostEnv`): a ``Discrete(n)`` sends ``start + a`` (commands None), its table
  default one-hot; a ``Box`` sends ``commands[a]``, row a of the required table reshaped
  to the space's shape and dtype, each row checked to lie in the space."""
  from gymnasium import spaces  # optional dependency: only this adapter needs it

  if isinstance(act_space, spaces.Discrete):
    n = int(act_space.n)
    table = np.eye(n) if action_table is None else np.asarray(action_table, np.float64)
    if table.ndim != 2 or table.shape[0] != n:
      raise ValueError(f"action_table must be [{n}, d_a] for Discrete({n}), got shape {table.shape}")
    return table, int(act_space.start), None
  if not isinstance(act_space, spaces.Box):
    raise TypeError(f"env.action_space must be Discrete or Box, got {type(act_space).__name__}")
  if action_table is None:
    raise ValueError("action_table is required for a Box action space: [A, prod(shape)] actions to choose from")
  table = np.asarray(action_table, np.float64)
  width = int(np.prod(act_space.shape))
  if table.ndim != 2 or table.shape[0] < 1 or table.shape[1] != width:
    raise ValueError(
      f"action_table must be [A, {width}] for a Box{act_space.shape} action space, got shape {table.shape}"
    )
  commands = table.reshape((-1,) + act_space.shape).astype(act_space.dtype)
  for a, command in enumerate(commands):
    if not act_space.contains(command):
      raise ValueError(f"action_table row {a} = {table[a]} lies outside the action space {act_space}")
  return table, 0, commands


def _default_obs_scale(obs_space) -> np.ndarray:
  """[d_s] half the range of each bounded dimension of a Box observation space (finite
  bounds, |bound| < 1e6, high > low), 1 for the others."""
  low, high = np.asarray(obs_space.low, np.float64).ravel(), np.asarray(obs_space.high, np.float64).ravel()
  bounded = np.isfinite(low) & np.isfinite(high) & (np.abs(low) < 1e6) & (np.abs(high) < 1e6) & (high > low)
  return np.where(bounded, (high - low) / 2, 1.0)
