"""The learning loop of Algorithms 4–6 as one compiled program.

`make_train(env, learner, config)` returns `train(key, hparams) -> (state, metrics)`.
One iteration k:
  1. I rollouts of J steps from `env.reset`, vmapped; actions drawn from
     softmax(η_explore·Ψ_k(s, ·)) (eqs. 3.26, 5.9) — uniformly at k = 0 when
     `config.random_first_iteration` (KDPP, §5.1.4);
  2. the I·J transitions are appended to the sample-reuse buffer (eqs. 3.24–3.25);
  3. `learner.fit` refits on all samples so far;
  4. a greedy test rollout of J steps from the initial state gives the test reward
     (`spec.test_metric`: the last step's reward, §5.2.1, or the sum, §3.3) and success
     (test reward > `spec.success_threshold`).
The T iterations are a `lax.scan`; static configuration (T, I, J) is closed over and
`hparams` is a pytree of arrays, so `jax.vmap(train)` sweeps seeds and hyperparameters.

Keeping what a run has learned (both off by default, both inside the compiled scan, so a
vmapped sweep stays one program):
  - `TrainConfig.stop_at_success`: the thesis's protocol (§5.2.1, "learning is deemed
    finished" at the first successful test). From the iteration after its first success a
    run carries its learner state and buffer unchanged and repeats that iteration's
    metrics, with ``stopped`` = 1; its success at the last iteration is then its success
    at some iteration, the statistic the thesis reports.
  - `TrainConfig.keep_best`: the learner's `snapshot` of the best test reward so far, in
    `TrainState.best` (saved by the checkpoints); metrics ``best_test_reward``,
    ``best_success`` and ``best_iteration``. Learning itself is unchanged.

Non-finite samples (a NaN or Inf in an observation or reward of step 1) are quarantined by
the buffer (`dpp_jax.buffer`): stored as zeros, excluded from this and every later fit,
and counted in the metric ``quarantined`` (rows of this iteration's batch left out;
``explore_reward`` is the mean over the others). They do not raise the ``nan`` flag, so
one bad step no longer ends a run's learning: ``nan`` means a fit went non-finite anyway
(the learner kept its last finite weights) or the greedy test reward is not finite.
``diverged`` flags a finite iterate whose regression targets left the range that the
learner's recursion can produce (`target_divergence`, `Learner.target_range`).

For progress reporting and checkpointing, `make_trainer` exposes the same loop as
`init` + `run(state, hparams, num_iterations)` chunks: running chunks back to back
gives exactly the arrays of one `train` call.

What is checked before anything compiles (one-line errors naming the argument):
  - `make_trainer` / `make_train`: the environment (`env.check_env`, one traced reset and
    step), the learner against it (`check_learner_env`), and the run's memory
    (`resources.check_learner_run_fits`; ``check_memory=False`` skips it, ``memory_limit``
    sets the bytes it may use);
  - `Trainer.init` / `train`: the key and each hyperparameter's shape against the
    environment (`hparams.check_hparams_shapes`), and concrete values
    (`hparams.validate_hparams`);
  - `Trainer.run`: the same, and the state against this trainer (`check_state`).
Shapes are static, so the entry checks also run inside `jax.jit` (on tracers) and per run
inside `jax.vmap`. Traced values cannot be checked on the host: the metric
``invalid_hparams`` carries them, and `hparams.raise_if_invalid(metrics)` raises on it.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dpp_jax import operators
from dpp_jax.batching import every_run
from dpp_jax.buffer import (Buffer, Transitions, buffer_add, buffer_init, buffer_valid_mask, masked_mean, newest_rows,
                            quarantine)
from dpp_jax.env import Env, EnvSpec, StepOnce, check_env
from dpp_jax.hparams import HParams, check_hparams_shapes, check_positive_int, hparams_violations, validate_hparams
from dpp_jax.learners.base import CapacityPlan, Learner, policy_snapshot


@dataclasses.dataclass(frozen=True)
class TrainConfig:
  """Static settings of a learning run (they fix array shapes and loop lengths).

  Attributes:
    iterations: T, learning iterations.
    rollouts: I, exploration rollouts per iteration.
    steps: J, steps per rollout (and of the greedy test rollout).
    random_first_iteration: explore uniformly at random in iteration 0 (§5.1.4).

    stop_at_success: hold a run's state from its first successful test on (module
      docstring).
    keep_best: keep the policy of the best test so far in `TrainState.best`.
  """

  iterations: int = 50
  rollouts: int = 5
  steps: int = 100
  random_first_iteration: bool = True
  stop_at_success: bool = False
  keep_best: bool = False

  def __post_init__(self):
    check_positive_int("iterations", self.iterations)
    check_positive_int("rollouts", self.rollouts)
    check_positive_int("steps", self.steps)
    for name in ("random_first_iteration", "stop_at_success", "keep_best"):
      if not isinstance(getattr(self, name), bool):
        raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")

  @property
  def samples_per_iteration(self) -> int:
    return self.rollouts * self.steps

  @property
  def buffer_capacity(self) -> int:
    return self.iterations * self.samples_per_iteration


class BestPolicy(NamedTuple):
  """The best test so far (`TrainConfig.keep_best`).

  Attributes:
    policy: `Learner.snapshot` of the learner state whose greedy test scored best.
    test_reward: [] that test reward (−inf before the first test; NaN never counts).
    iteration: int32 [] its iteration (−1 before the first test).
  """

  policy: Any
  test_reward: jax.Array
  iteration: jax.Array


class Held(NamedTuple):
  """The stopping protocol's carry (`TrainConfig.stop_at_success`).

  Attributes:
    stopped: bool [] the run has succeeded; its state no longer changes.
    metrics: the metrics of its first successful iteration, repeated while stopped.
  """

  stopped: jax.Array
  metrics: dict


class TrainState(NamedTuple):
  """Everything a run carries from one iteration to the next (`best` and `held` are None
  unless `TrainConfig.keep_best` / `stop_at_success` ask for them)."""

  learner_state: Any
  buffer: Buffer
  key: jax.Array
  iteration: jax.Array  # int32 [], iterations done
  best: BestPolicy | None = None
  held: Held | None = None


class Trainer(NamedTuple):
  init: Callable[[jax.Array, HParams], TrainState]
  run: Callable[..., tuple[TrainState, dict]]  # (state, hparams, num_iterations)
  train: Callable[[jax.Array, HParams], tuple[TrainState, dict]]
  config: TrainConfig


def step_traced_once(env: Env) -> Env:
  """`env` with its `step` under one nested `jax.jit` (`dpp_jax.env.StepOnce`), so a program
  traces the step once however many rollouts it holds: the exploration and the greedy test
  rollouts, and each capacity bucket's copy of the iteration (`bucketed_run`). The jit
  traces the step at one run's shapes and vmap batches that jaxpr, so tracing an MJX step
  (seconds for the bottle cap) is paid once; XLA inlines the call, so the computation is the
  same. An env that cannot be a static jit argument (unhashable) is returned as it is."""
  if isinstance(env, StepOnce):
    return env
  try:
    hash(env)
  except TypeError:
    return env
  return StepOnce(env)


def rollout(env: Env, params, policy_logits_fn, key, num_steps: int, greedy: bool):
  """One rollout of `num_steps` from `env.reset`, the env's step traced once per program
  (`step_traced_once`).

  Args:
    policy_logits_fn: obs [d_s] -> [A] logits (η_explore·Ψ) or preferences (greedy).
    greedy: take argmax instead of sampling.

  Returns:
    (Transitions [J, ...], final env state).
  """
  env = step_traced_once(env)
  key_reset, key_steps = jax.random.split(key)
  state0 = env.reset(params, key_reset)

  def step(env_state, step_key):
    obs = env.observe(params, env_state)
    logits = policy_logits_fn(obs)
    if greedy:
      action = operators.greedy_action(logits)
    else:
      action = jax.random.categorical(step_key, logits)
    action = action.astype(jnp.int32)
    next_state, reward = env.step(params, env_state, action)
    next_obs = env.observe(params, next_state)
    return next_state, Transitions(obs, action, reward, next_obs)

  final_state, traj = jax.lax.scan(step, state0, jax.random.split(key_steps, num_steps))
  return traj, final_state


def exploration_logits(psi, hparams: HParams, uniform):
  """[A] logits of the exploration policy: η_explore·Ψ(s, ·) (soft-max exploration,
  eqs. 3.26, 5.9), or 0 (uniform, π^random of §5.1.4) when `uniform`."""
  return jnp.where(uniform, jnp.zeros_like(psi), hparams.eta_explore * psi)


def test_score(rewards, metric: str, xp=jnp):
  """The greedy test rollout's score from its [J] rewards: the last step's reward
  (``"last"``, §5.2.1: "the reward from a test rollout of the last state") or their sum
  (``"sum"``, §3.3). `xp` is the array module: `jnp` in the compiled loop, `np` on the
  host (`dpp_jax.host`), whose pairwise sum adds float32 rewards in another order than
  XLA's reduction."""
  if metric == "last":
    return rewards[-1]
  if metric == "sum":
    return xp.sum(rewards)
  raise ValueError(f"test_metric must be 'last' or 'sum', got {metric!r}")


def initial_state(learner: Learner, key, hparams: HParams, buffer_capacity: int, obs_size: int, state_type=None):
  """A run's state before iteration 0: the learner's init, an empty buffer, the run key.

  Shared by `make_trainer`, `dpp_jax.train_sampled` and `dpp_jax.host` so that one seed
  starts every loop identically. `state_type` (default `TrainState`) is any NamedTuple
  with the fields learner_state, buffer, key, iteration.
  """
  validate_hparams(hparams)
  key_learner, key_run = jax.random.split(key)
  return (state_type or TrainState)(
    learner_state=learner.init(key_learner, hparams),
    buffer=buffer_init(buffer_capacity, obs_size),
    key=key_run,
    iteration=jnp.zeros((), jnp.int32),
  )


def batch_metrics(batch: Transitions, rows: Transitions, valid) -> dict:
  """The loop's metrics of the iteration's batch: ``explore_reward``, the mean reward over
  its valid rows (NaN when every row was quarantined), and ``quarantined``, int32 [] the
  number of rows left out. `rows` and `valid` [N] are the batch as the buffer holds it
  (`buffer.newest_rows`: quarantined rows zeroed). With no row quarantined the mean is
  ``jnp.mean(batch.reward)`` itself, the code's value before the quarantine bit for bit
  (a mean over the buffer's rows sums in another order). Shared with the host loop
  (`dpp_jax.host.host_fit`)."""
  explore = jnp.where(jnp.all(valid), jnp.mean(batch.reward), masked_mean(rows.reward, valid))
  return {"explore_reward": explore, "quarantined": jnp.sum(~valid, dtype=jnp.int32)}


# How far past `Learner.target_range` a target may lie before the run counts as diverged: the
# range's R is the largest |r| seen so far (not the supremum), and an approximate iterate
# overshoots by its fit error; both are far below 10×, while a diverged run's targets lie
# orders of magnitude outside (docs/results/deep_dpp.md).
DIVERGENCE_FACTOR = 10.0


def target_divergence(learner: Learner, fit_metrics: dict, buffer: Buffer, hparams: HParams, iteration):
  """bool []: the fit's targets (metrics ``target_min``, ``target_max``) lie more than
  `DIVERGENCE_FACTOR` times outside `learner.target_range` of this iteration, with R the
  largest |reward| of the buffer's valid rows (e.g. exact DPP's range,
  `operators.dpp_preference_bounds`). The iterate is finite but no longer one that DPP's
  recursion can produce; the ``nan`` flag does not see it. False for a learner without a
  range. Shared with the host loop (`dpp_jax.host.host_fit`)."""
  if learner.target_range is None or "target_min" not in fit_metrics:
    return jnp.zeros((), bool)
  reward = buffer.data.reward
  reward_bound = jnp.max(jnp.where(buffer_valid_mask(buffer), jnp.abs(reward), jnp.zeros_like(reward)))
  lower, upper = learner.target_range(iteration, reward_bound, hparams)
  return (fit_metrics["target_min"] < DIVERGENCE_FACTOR * lower) | (fit_metrics["target_max"] > DIVERGENCE_FACTOR * upper)


def iteration_metrics(fit_metrics: dict, test_reward, batch: Transitions, spec, iteration, rows=None,
                      valid=None) -> dict:
  """The learner's metrics plus the loop's: test reward, success, the batch's metrics
  (`batch_metrics`: exploration reward and ``quarantined``, from `rows` and `valid` of
  `buffer.newest_rows`; default: the batch with its non-finite rows quarantined), the NaN
  flag (the learner's or a non-finite test reward; a quarantined sample alone does not
  raise it) and the iteration index."""
  metrics = dict(fit_metrics)
  metrics["test_reward"] = test_reward
  metrics["success"] = test_reward > spec.success_threshold
  if rows is None:
    rows, valid = quarantine(batch)
  metrics.update(batch_metrics(batch, rows, valid))
  metrics["nan"] = jnp.logical_or(metrics.get("nan", False), ~jnp.isfinite(test_reward))
  metrics["iteration"] = iteration
  return metrics


def initial_best(learner: Learner, learner_state) -> BestPolicy:
  """No test yet: reward −inf, iteration −1, the initial state's snapshot."""
  dtype = jnp.result_type(float)
  return BestPolicy(policy_snapshot(learner, learner_state), jnp.full((), -jnp.inf, dtype), jnp.full((), -1, jnp.int32))


def update_best(learner: Learner, best: BestPolicy, learner_state, metrics: dict, success_threshold):
  """The best policy after this iteration's test (strictly better replaces: the first of
  equal tests is kept) and its metrics."""
  reward = metrics["test_reward"]
  better = reward > best.test_reward  # False for NaN
  snapshot = policy_snapshot(learner, learner_state)
  best = BestPolicy(
    policy=jax.tree.map(lambda new, old: jnp.where(better, new, old), snapshot, best.policy),
    test_reward=jnp.where(better, reward, best.test_reward),
    iteration=jnp.where(better, metrics["iteration"], best.iteration).astype(jnp.int32),
  )
  metrics = dict(metrics, best_test_reward=best.test_reward, best_success=best.test_reward > success_threshold,
                 best_iteration=best.iteration)
  return best, metrics


def hold_after_success(old: TrainState, new: TrainState, metrics: dict) -> tuple[TrainState, dict]:
  """The stopping protocol: a run that had succeeded before this iteration keeps its
  learner state, buffer and best policy, and reports its held metrics again."""
  stopped = old.held.stopped

  def keep(old_tree, new_tree):
    return jax.tree.map(lambda o, n: jnp.where(stopped, o, n), old_tree, new_tree)

  reported = keep(old.held.metrics, metrics)
  reported["iteration"] = metrics["iteration"]
  held = Held(stopped=stopped | metrics["success"], metrics=reported)
  state = new._replace(learner_state=keep(old.learner_state, new.learner_state), buffer=keep(old.buffer, new.buffer),
                       best=None if new.best is None else keep(old.best, new.best), held=held)
  return state, dict(reported, stopped=stopped)


class Loop(NamedTuple):
  """The static pieces of one training loop. `make_trainer` builds it; its hooks are where
  the loops of the library differ (Algorithm 3's sampled loop, `dpp_jax.train_sampled`,
  uses its own `collect` and `add_to_buffer`).

  Attributes:
    env: the environment.
    params: its parameters for exploration.
    eval_params: its parameters for the greedy test (default: `params`).
    learner: the learner.
    config: the static `TrainConfig` (T, I, J, first-iteration rule, keeping options).
    collect: ``(loop, learner_state, hparams, key, iteration) -> Transitions``, the
      iteration's new samples (default `collect_rollouts`).
    evaluate: ``(loop, learner_state, hparams, key) -> []`` the test reward (default
      `greedy_test`).
    add_to_buffer: ``(buffer, batch) -> buffer`` (default `buffer_add`: sample reuse).
    buffer_capacity: rows of the reuse buffer (default T·I·J).
  """

  env: Env
  params: Any
  eval_params: Any
  learner: Learner
  config: TrainConfig
  collect: Callable
  evaluate: Callable
  add_to_buffer: Callable
  buffer_capacity: int


def collect_rollouts(loop: Loop, learner_state, hparams: HParams, key, iteration) -> Transitions:
  """Step 1: I exploration rollouts of J steps (vmapped), flattened to [I·J] samples;
  uniform at random in iteration 0 when `TrainConfig.random_first_iteration` (§5.1.4)."""
  config, learner = loop.config, loop.learner
  uniform = jnp.logical_and(config.random_first_iteration, iteration == 0)

  def logits_fn(obs):
    return exploration_logits(learner.preferences(learner_state, hparams, obs), hparams, uniform)

  keys = jax.random.split(key, config.rollouts)
  traj, _ = jax.vmap(lambda k: rollout(loop.env, loop.params, logits_fn, k, config.steps, greedy=False))(keys)
  return jax.tree.map(lambda x: x.reshape((config.rollouts * config.steps,) + x.shape[2:]), traj)


def greedy_test(loop: Loop, learner_state, hparams: HParams, key):
  """Step 4: the test reward of a greedy rollout of J steps (`test_score` of the spec's
  `test_metric`)."""
  logits_fn = lambda obs: loop.learner.preferences(learner_state, hparams, obs)  # noqa: E731
  traj, _ = rollout(loop.env, loop.eval_params, logits_fn, key, loop.config.steps, greedy=True)
  return test_score(traj.reward, loop.env.spec.test_metric)


def learn(loop: Loop, hparams: HParams, state: TrainState):
  """One iteration of the loop (module docstring, 1–4) and the best-policy update."""
  spec, learner = loop.env.spec, loop.learner
  key, key_collect, key_test = jax.random.split(state.key, 3)
  batch = loop.collect(loop, state.learner_state, hparams, key_collect, state.iteration)
  buffer = loop.add_to_buffer(state.buffer, batch)
  learner_state, fit_metrics = learner.fit(state.learner_state, buffer, batch, hparams)
  fit_metrics = dict(fit_metrics, diverged=target_divergence(learner, fit_metrics, buffer, hparams, state.iteration))
  test_reward = loop.evaluate(loop, learner_state, hparams, key_test)
  rows, valid = newest_rows(buffer, batch.action.shape[0])  # the batch as the buffer holds it
  metrics = iteration_metrics(fit_metrics, test_reward, batch, spec, state.iteration, rows, valid)
  # Traced hyperparameters cannot be checked before the call; the mask flags them in the
  # metrics (`hparams.raise_if_invalid`; `train_with_checkpoints` raises on it).
  metrics["invalid_hparams"] = hparams_violations(hparams)
  best = state.best
  if loop.config.keep_best:
    best, metrics = update_best(learner, best, learner_state, metrics, spec.success_threshold)
  return state._replace(learner_state=learner_state, buffer=buffer, key=key, iteration=state.iteration + 1,
                        best=best), metrics


def loop_iteration(loop: Loop, hparams: HParams, state: TrainState, _=None):
  """`learn`, then the stopping protocol when asked for (the scan body)."""
  new_state, metrics = learn(loop, hparams, state)
  if loop.config.stop_at_success:
    return hold_after_success(state, new_state, metrics)
  return new_state, metrics


def loop_init(loop: Loop, key, hparams: HParams) -> TrainState:
  """A run's state before iteration 0, with the keeping options' carries.

  Raises ValueError (before tracing goes further) for a key that is not one PRNG key or
  hyperparameters whose shapes do not fit the environment (`check_hparams_shapes`)."""
  check_key(key)
  check_hparams_shapes(hparams, loop.env.spec)
  state = initial_state(loop.learner, key, hparams, loop.buffer_capacity, loop.env.spec.obs_size)
  if loop.config.keep_best:
    state = state._replace(best=initial_best(loop.learner, state.learner_state))
  if loop.config.stop_at_success:
    shapes = jax.eval_shape(lambda s: learn(loop, hparams, s)[1], state)
    zeros = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)
    state = state._replace(held=Held(stopped=jnp.zeros((), bool), metrics=zeros))
  return state


def loop_run(loop: Loop, state: TrainState, hparams: HParams, num_iterations: int):
  """Runs `num_iterations` (a static int) more iterations; metrics are [num_iterations].

  Raises ValueError when the state's iteration is concrete and the run would pass the
  T iterations whose samples the buffer was sized for (their rows would overwrite the
  last ones), for hyperparameters whose shapes do not fit the environment, and for a state
  that is not one of this trainer's (`check_loop_state`)."""
  check_hparams_shapes(hparams, loop.env.spec)
  validate_hparams(hparams)
  check_positive_int("num_iterations", num_iterations)
  check_loop_state(loop, state, hparams)
  if not isinstance(state.iteration, jax.core.Tracer):
    done = int(np.max(np.asarray(state.iteration)))
    if done + num_iterations > loop.config.iterations:
      raise ValueError(f"num_iterations={num_iterations} after {done} iterations passes the "
                       f"{loop.config.iterations} iterations this trainer's buffer holds (TrainConfig.iterations)")
  plan = loop.learner.capacity
  if plan is None or len(plan.ladder) == 1:
    return jax.lax.scan(lambda s, x: loop_iteration(loop, hparams, s, x), state, None, length=num_iterations)
  return bucketed_run(loop, plan, state, hparams, num_iterations)


def _resize_run(plan: CapacityPlan, state: TrainState, capacity: int) -> TrainState:
  """A run's state with its learner state (and best-policy snapshot) at `capacity`."""
  best = None if state.best is None else state.best._replace(policy=plan.resize(state.best.policy, capacity))
  return state._replace(learner_state=plan.resize(state.learner_state, capacity), best=best)


def _embed_run(plan: CapacityPlan, full: TrainState, part: TrainState) -> TrainState:
  """`part` (a `_resize_run` of `full`, run on since) with its learner state and best
  policy written into `full`'s."""
  best = None if part.best is None else part.best._replace(policy=plan.embed(full.best.policy, part.best.policy))
  return part._replace(learner_state=plan.embed(full.learner_state, part.learner_state), best=best)


def bucketed_run(loop: Loop, plan: CapacityPlan, state: TrainState, hparams: HParams, num_iterations: int):
  """`num_iterations` iterations, each at the smallest capacity of `plan.ladder` that
  holds every run's state: one `while_loop` per bucket, ascending, on the learner built
  for that capacity. An iteration in which some run's fit needs a slot beyond the bucket
  (`CapacityPlan.overflowed`) is dropped for the whole batch and repeated — same key,
  same samples — at the next bucket; a bucket too small for the state at its start runs
  no iteration. Metrics are written into [num_iterations] arrays, so the result is
  `lax.scan`'s up to float rounding (the matrices are smaller)."""
  small = loop._replace(learner=plan.at_capacity(plan.ladder[0]))
  shapes = jax.eval_shape(lambda s: loop_iteration(small, hparams, s)[1], _resize_run(plan, state, plan.ladder[0]))
  metrics = jax.tree.map(lambda x: jnp.zeros((num_iterations,) + x.shape, x.dtype), shapes)
  carry = (jnp.zeros((), jnp.int32), state, metrics)
  for capacity in plan.ladder[:-1]:
    fits = ~every_run(plan.size(state.learner_state) >= capacity)
    carry = jax.lax.cond((carry[0] < num_iterations) & fits, functools.partial(_bucket_phase, loop, plan, capacity, hparams,
                                                                               num_iterations), lambda c: c, carry)
    state = carry[1]

  def rest(carry):
    def step(j, run_out):
      run, step_metrics = loop_iteration(loop, hparams, run_out[0])
      return run, jax.tree.map(lambda o, v: o.at[j].set(v), run_out[1], step_metrics)

    return jax.lax.fori_loop(carry[0], num_iterations, step, carry[1:])

  return jax.lax.cond(carry[0] < num_iterations, rest, lambda c: c[1:], carry)


def _bucket_phase(loop: Loop, plan: CapacityPlan, capacity: int, hparams: HParams, num_iterations: int, carry):
  """`bucketed_run`'s iterations at one capacity: from (iterations done, the runs' state
  at full capacity, metrics) while no run's fit overflows; the state back at full
  capacity if an iteration was kept (else as it came: then nothing changed)."""
  part_loop = loop._replace(learner=plan.at_capacity(capacity))
  done, state, metrics = carry

  def cond(carry):
    j, _, _, stop = carry
    return (j < num_iterations) & ~stop

  def body(carry):
    j, run, out, _ = carry
    new, step = loop_iteration(part_loop, hparams, run)
    stop = ~every_run(~plan.overflowed(run.learner_state, new.learner_state))
    run = jax.tree.map(lambda old, n: jnp.where(stop, old, n), run, new)
    return j + (~stop).astype(jnp.int32), run, jax.tree.map(lambda o, v: o.at[j].set(v), out, step), stop

  start = (done, _resize_run(plan, state, capacity), metrics, jnp.zeros((), bool))
  end, part, metrics, _ = jax.lax.while_loop(cond, body, start)
  state = jax.lax.cond(end > done, functools.partial(_embed_run, plan), lambda old, _: old, state, part)
  return end, state, metrics


def loop_train(loop: Loop, key, hparams: HParams):
  """A whole run: T iterations. Returns (final TrainState, metrics dict of [T] arrays)."""
  return loop_run(loop, loop_init(loop, key, hparams), hparams, loop.config.iterations)


def make_loop(env: Env, learner: Learner, config: TrainConfig, env_params: Any = None, *, eval_params: Any = None,
              collect: Callable = collect_rollouts, evaluate: Callable = greedy_test,
              add_to_buffer: Callable = buffer_add, buffer_capacity: int | None = None) -> Loop:
  """The `Loop` of one environment, learner and static config, with the default hooks
  unless others are given."""
  if not isinstance(config, TrainConfig):
    raise TypeError(f"config must be a TrainConfig, got {type(config).__name__}")
  params = env.default_params() if env_params is None else env_params
  return Loop(env=env, params=params, eval_params=params if eval_params is None else eval_params, learner=learner,
              config=config, collect=collect, evaluate=evaluate, add_to_buffer=add_to_buffer,
              buffer_capacity=config.buffer_capacity if buffer_capacity is None else buffer_capacity)


def trainer_of(loop: Loop, config: Any = None) -> Trainer:
  """`init`, `run` and `train` of a `Loop` (`config`: what `Trainer.config` reports,
  default the loop's `TrainConfig`)."""
  return Trainer(init=functools.partial(loop_init, loop), run=functools.partial(loop_run, loop),
                 train=functools.partial(loop_train, loop), config=loop.config if config is None else config)


def make_trainer(env: Env, learner: Learner, config: TrainConfig, env_params: Any = None, *,
                 check_memory: bool = True, memory_limit: int | None = None, **hooks) -> Trainer:
  """Builds `init`, `run` and `train` for one environment, learner and static config;
  keyword `hooks` are `make_loop`'s (``eval_params``, ``collect``, ``evaluate``,
  ``add_to_buffer``, ``buffer_capacity``).

  Before returning, and before anything compiles, `check_loop` checks the environment
  (`env.check_env`), the learner against it (`check_learner_env`) and one run's memory
  (`resources.check_learner_run_fits`).

  Args:
    check_memory: refuse a run whose estimated arrays alone exceed the available memory
      (default True). False skips the estimate: for a device whose memory the estimate
      cannot see, or a run you know fits.
    memory_limit: the bytes a run may use (default: `resources.available_bytes()`, the
      device's free memory or the host's MemAvailable).

  Raises:
    TypeError / ValueError: one line naming what does not fit (module docstring).
  """
  loop = make_loop(env, learner, config, env_params, **hooks)
  check_loop(loop, check_memory=check_memory, memory_limit=memory_limit, default_params=env_params is None)
  return trainer_of(loop)


def make_train(env: Env, learner: Learner, config: TrainConfig, env_params: Any = None, *,
               check_memory: bool = True, memory_limit: int | None = None, **hooks):
  """`train(key, hparams) -> (TrainState, metrics)` for one env, learner and config
  (`make_trainer(...).train`, with its checks and arguments)."""
  return make_trainer(env, learner, config, env_params, check_memory=check_memory, memory_limit=memory_limit,
                      **hooks).train


# Entry checks --------------------------------------------------------------------------------


def _shape(x) -> tuple[int, ...]:
  return tuple(int(d) for d in np.shape(x))


def check_key(key, name: str = "key") -> None:
  """ValueError unless `key` is one PRNG key: raw uint32 [2] (`jax.random.PRNGKey`) or a
  typed key [] (`jax.random.key`). Works on tracers (per run under `jax.vmap`)."""
  dtype = getattr(key, "dtype", None)
  if dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key):
    if _shape(key) == ():
      return
  elif _shape(key) == (2,) and dtype == jnp.uint32:
    return
  raise ValueError(f"{name} has shape {list(_shape(key))} and dtype {dtype}: allowed one PRNG key "
                   "(jax.random.PRNGKey(seed), uint32 [2], or jax.random.key(seed)); for a batch of runs "
                   "jax.vmap over the keys")


def _bound_spec_shapes(learner: Learner):
  """(obs_size, action table shape) of the environment a library learner was built for,
  read from the static spec its functions are bound to (a `KernelSpec`; the RBF grid of a
  `LinearSpec` / `LocalSpec`; the `EnvSpec` of a deep learner), or None."""
  fn = learner.preferences
  bound = list(getattr(fn, "args", ())) + list(getattr(fn, "keywords", {}).values())
  for item in bound:
    for candidate in (item, getattr(item, "grid", None)):
      if isinstance(candidate, EnvSpec):
        return candidate.obs_size, tuple(candidate.action_table.shape)
      if hasattr(candidate, "obs_size") and hasattr(candidate, "action_table"):
        try:
          return int(candidate.obs_size), _shape(np.asarray(candidate.action_table))
        except (TypeError, ValueError):
          continue
  return None


def check_bound_spec(learner: Learner, spec: EnvSpec) -> None:
  """The static half of `check_learner_env` (no tracing): a library learner's bound spec
  (`_bound_spec_shapes`) has the environment's observation size and action table shape."""
  if not isinstance(learner, Learner):
    raise TypeError(f"learner must be a dpp_jax.Learner, got {type(learner).__name__}")
  table = tuple(spec.action_table.shape)
  bound = _bound_spec_shapes(learner)
  if bound is not None and bound != (spec.obs_size, table):
    obs_size, learner_table = bound
    raise ValueError(f"learner {learner.name} was built for observations [{obs_size}] and an action table "
                     f"{list(learner_table)}, env {spec.name} has [{spec.obs_size}] and {list(table)}: build the "
                     f"learner from this env's spec ({learner.name}(env.spec, ...))")


def check_learner_env(learner: Learner, spec: EnvSpec) -> None:
  """Raises when `learner` was built for another environment than `spec`'s.

  A library learner binds the spec it was built for: its observation size and action
  table shape [A, d_a] must be the environment's. Any learner (a custom one too) is then
  traced with `jax.eval_shape` (nothing compiles): `init`, and `preferences` on one
  observation [obs_size], which must give [A] values.

  Raises:
    TypeError: `learner` is not a `Learner`.
    ValueError: one line naming the learner, the environment and the shapes that differ.
  """
  check_bound_spec(learner, spec)
  dtype = jnp.result_type(float)
  scalar = jax.ShapeDtypeStruct((), dtype)
  hparams = HParams(*[scalar] * len(HParams._fields))
  obs = jax.ShapeDtypeStruct((spec.obs_size,), dtype)
  key = jax.ShapeDtypeStruct((2,), jnp.uint32)
  try:
    out = jax.eval_shape(lambda k, h, o: learner.preferences(learner.init(k, h), h, o), key, hparams, obs)
  except Exception as e:  # any tracing error of the learner's own code: reported with its first line
    first = (str(e).strip().splitlines() or [""])[0]
    raise ValueError(f"learner {learner.name} does not run on env {spec.name}: preferences(state, hparams, "
                     f"obs [{spec.obs_size}]) cannot be traced ({type(e).__name__}: {first})") from e
  if not hasattr(out, "shape") or _shape(out) != (spec.num_actions,):
    raise ValueError(f"learner {learner.name} gives preferences of shape {list(_shape(out))} for one observation "
                     f"[{spec.obs_size}] of env {spec.name}: expected [{spec.num_actions}] (one per action)")


# `check_env` traces the environment; a trainer is often rebuilt for the same environment
# (one per test, per study cell), so the default parameters' check is kept per environment
# object (hashable by value) and dtype.
_CHECKED_ENVS: dict = {}


def _check_env_once(env: Env, params: Any, default: bool) -> None:
  try:
    key = (env, str(jnp.result_type(float))) if default else None
    hash(key)
  except TypeError:
    key = None
  if key is not None and key in _CHECKED_ENVS:
    return
  check_env(env, params)
  if key is not None:
    if len(_CHECKED_ENVS) > 64:
      _CHECKED_ENVS.clear()
    _CHECKED_ENVS[key] = True


def check_loop(loop: Loop, *, check_memory: bool = True, memory_limit: int | None = None,
               default_params: bool = False) -> None:
  """`make_trainer`'s checks of a `Loop`, all before anything compiles: the learner's
  bound spec against the environment's (`check_bound_spec`), one run's memory
  (`resources.check_learner_run_fits`, unless `check_memory` is False; `memory_limit`:
  the bytes available, default what the device reports), the environment
  (`env.check_env`) on its exploration and test parameters (`default_params`: they are
  ``env.default_params()``, whose check is kept per environment), then the learner traced
  on it (`check_learner_env`)."""
  spec = getattr(loop.env, "spec", None)
  if not isinstance(spec, EnvSpec):
    raise TypeError(f"env.spec must be a dpp_jax.EnvSpec, got {type(spec).__name__}")
  if not isinstance(check_memory, bool):
    raise ValueError(f"check_memory must be True or False, got {check_memory!r}")
  if memory_limit is not None and (isinstance(memory_limit, bool) or not isinstance(memory_limit, (int, np.integer))
                                   or memory_limit <= 0):
    raise ValueError(f"memory_limit={memory_limit!r} is out of range: allowed a number of bytes > 0, or None")
  check_bound_spec(loop.learner, spec)
  if check_memory:
    from dpp_jax.resources import check_learner_run_fits

    check_learner_run_fits(spec, loop.learner, loop.config, buffer_capacity=loop.buffer_capacity,
                           available=None if memory_limit is None else int(memory_limit))
  _check_env_once(loop.env, loop.params, default=default_params)
  if loop.eval_params is not loop.params:
    check_env(loop.env, loop.eval_params)
  check_learner_env(loop.learner, spec)


# The state against the trainer ----------------------------------------------------------------


def _abstract(x):
  return jax.ShapeDtypeStruct(_shape(x), jnp.result_type(x))


def _expected_state(loop: Loop, key, hparams: HParams) -> TrainState:
  """The shapes of `loop_init`'s state (`jax.eval_shape`), without the stopping
  protocol's held metrics (they would trace a whole iteration): ``held`` is its
  ``stopped`` flag only."""

  def build(k, h):
    state = initial_state(loop.learner, k, h, loop.buffer_capacity, loop.env.spec.obs_size)
    if loop.config.keep_best:
      state = state._replace(best=initial_best(loop.learner, state.learner_state))
    return state

  state = jax.eval_shape(build, _abstract(key), jax.tree.map(_abstract, hparams))
  if loop.config.stop_at_success:
    state = state._replace(held=jax.ShapeDtypeStruct((), jnp.bool_))
  return state


def check_loop_state(loop: Loop, state, hparams: HParams, batch: tuple[int, ...] = ()) -> None:
  """ValueError unless `state` is a `TrainState` of this loop (per run, with `batch`
  leading axes): the learner state, buffer, iteration counter and best policy must have
  this trainer's tree structure, shapes and dtypes (a state of another capacity, buffer
  size, learner or environment is refused, naming the first leaf that differs)."""
  if not isinstance(state, TrainState):
    raise TypeError(f"state must be a TrainState (trainer.init's), got {type(state).__name__}")
  config = loop.config
  for field, option, wanted in (("best", "keep_best", config.keep_best),
                                ("held", "stop_at_success", config.stop_at_success)):
    present = getattr(state, field) is not None
    if present != wanted:
      raise ValueError(f"state.{field} is {'set' if present else 'None'}, this trainer's TrainConfig.{option}={wanted}: "
                       f"a state of a trainer with {option}={present}")
  iteration_shape = _shape(state.iteration)
  if iteration_shape != tuple(batch):
    if not batch and len(iteration_shape) == 1:
      raise ValueError(f"state holds a batch of {iteration_shape[0]} runs (state.iteration has shape "
                       f"{list(iteration_shape)}), this call runs one: jax.vmap(trainer.run, in_axes=(0, 0, None)) "
                       "runs one per row")
    raise ValueError(f"state.iteration has shape {list(iteration_shape)}: expected {list(batch)} (one counter per run)")
  per_run_key = jax.tree.map(lambda x: jax.ShapeDtypeStruct(_shape(x)[len(batch):], jnp.result_type(x)), state.key)
  per_run_hp = jax.tree.map(lambda x: jax.ShapeDtypeStruct(_shape(x)[len(batch):], jnp.result_type(x)), hparams)
  try:
    check_key(per_run_key, "state.key")
  except ValueError:
    raise ValueError(f"state.key has shape {list(_shape(state.key))}: allowed one PRNG key per run "
                     f"(batch {list(batch)})") from None
  expected = _expected_state(loop, per_run_key, per_run_hp)
  for field in ("learner_state", "buffer", "iteration", "best"):
    _compare_tree(f"state.{field}", getattr(state, field), getattr(expected, field), batch)
  if state.held is not None:
    _compare_tree("state.held.stopped", state.held.stopped, expected.held, batch)


def _compare_tree(name: str, got, expected, batch: tuple[int, ...]) -> None:
  got_def, want_def = jax.tree_util.tree_structure(got), jax.tree_util.tree_structure(expected)
  if got_def != want_def:
    raise ValueError(f"{name} has the structure {got_def}, this trainer's is {want_def}: a state of another "
                     "learner or trainer")
  paths = jax.tree_util.tree_flatten_with_path(expected)[0]
  for (path, want), leaf in zip(paths, jax.tree_util.tree_leaves(got)):
    shape, dtype = _shape(leaf), jnp.result_type(leaf)
    wanted = tuple(batch) + tuple(want.shape)
    if shape == wanted and dtype == want.dtype:
      continue
    where = f"{name}{jax.tree_util.keystr(path)}"
    hint = "a state of another trainer (another capacity, buffer size T·I·J, learner or environment)"
    if shape[1:] == wanted and not batch:
      hint = f"a batch of {shape[0]} runs: jax.vmap(trainer.run, in_axes=(0, 0, None)) runs one per row"
    elif shape[:len(batch)] != tuple(batch):
      hint = f"its leading axes must be the runs' {list(batch)}, those of hparams"
    raise ValueError(f"{where} has shape {list(shape)} and dtype {dtype}, this trainer's is {list(wanted)} and "
                     f"{want.dtype}: {hint}")


def loop_of(trainer_or_train) -> Loop | None:
  """The `Loop` a `Trainer` (or `make_train`'s `train`) was built from, or None for one
  built otherwise."""
  fn = getattr(trainer_or_train, "run", trainer_or_train)
  args = getattr(fn, "args", ())
  return args[0] if args and isinstance(args[0], Loop) else None


def check_state(trainer: Trainer, state, hparams: HParams) -> None:
  """Checks a state and its hyperparameters against `trainer`, before a (vmapped) run.

  A batched state (a sweep's: ``state.iteration`` of shape [B]) needs hyperparameters with
  the same B leading every leaf; each run's state must be one of this trainer's
  (`check_loop_state`), and the hyperparameters' shapes must fit its environment. What
  `Trainer.run` does per run, once for the whole batch; `train_with_checkpoints` and a
  resumed run call it on a restored state.

  Raises:
    ValueError: one line naming the leaf, its shape and the expected one.
  """
  loop = loop_of(trainer)
  if loop is None:
    return
  if not isinstance(state, TrainState):
    raise TypeError(f"state must be a TrainState (trainer.init's), got {type(state).__name__}")
  batch = _shape(state.iteration)
  if len(batch) > 1:
    raise ValueError(f"state.iteration has shape {list(batch)}: allowed [] (one run) or [B] (a batch of runs)")
  if not isinstance(hparams, HParams):
    raise TypeError(f"hparams must be dpp_jax.HParams, got {type(hparams).__name__}")
  for field, value in zip(HParams._fields, hparams):
    if batch and _shape(value)[:1] != batch:
      raise ValueError(f"hparams.{field} has shape {list(_shape(value))}, the state holds {batch[0]} run(s): "
                       f"every hyperparameter needs the leading axis [{batch[0]}] (one value per run)")
  check_hparams_shapes(hparams, loop.env.spec, batch_shape=batch)
  check_loop_state(loop, state, hparams, batch)
