"""Learning from samples of a given state distribution μ (thesis Algorithm 3) as one program.

`make_sampled_train(env, learner, config, state_sampler)` returns `train(key, hparams) ->
(state, metrics)`, the counterpart of `dpp_jax.train.make_train` for SADPP as Azar et
al. (2012) ran it, with a generative model instead of rollouts. One iteration k:
  1. N environment states s_n = ``state_sampler(params, key_n)`` (vmapped over N keys):
     the state part of Alg. 3's distribution μ (line 3);
  2. one action per state, uniformly at random (``actions="uniform"``, the action part of
     μ; the default) or from the soft-max exploration policy of eq. (3.26)
     (``"explore"``); one `env.step` gives (s_n, a_n, r_n, s'_n);
  3. `learner.fit` on the iteration's N samples only (Alg. 3, lines 4–13, sums over
     n = 1:N), or on all iterations' samples with ``reuse=True`` (Alg. 4's sample reuse);
  4. the greedy test rollout of `dpp_jax.train` (`greedy_test`, J = ``steps`` steps from
     `env.reset`) gives ``test_reward`` and ``success``.
The metrics have the keys of `dpp_jax.train`: the learner's fit metrics, ``test_reward``,
``success``, ``explore_reward`` (the mean sampled reward), ``quarantined`` (non-finite
samples left out of the fits, `dpp_jax.buffer`), ``nan``, ``iteration``.
The K iterations are a `lax.scan`; `jax.vmap(train)` sweeps seeds and hyperparameters.

Conventions: ``state_sampler(params, key) -> env_state`` draws ONE state (pure, jittable;
the caller's μ, e.g. uniform over the state box); env states must be valid inputs of
`env.step` and `env.observe`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Literal

import jax
import jax.numpy as jnp

from dpp_jax.buffer import Buffer, Transitions, buffer_add, buffer_replace
from dpp_jax.env import Env
from dpp_jax.hparams import HParams, check_positive_int
from dpp_jax.learners.base import Learner
from dpp_jax.train import TrainConfig, Trainer, TrainState, make_loop, trainer_of

StateSampler = Callable[[Any, jax.Array], Any]


@dataclasses.dataclass(frozen=True)
class SampledConfig:
  """Static settings of a run of Algorithm 3.

  Attributes:
    iterations: K, learning iterations.
    samples: N, sampled states (and transitions) per iteration.
    steps: J, steps of the greedy test rollout.
    reuse: fit on all iterations' samples (Alg. 4's reuse) instead of the current N.
    actions: ``"uniform"`` (Alg. 3's μ) or ``"explore"`` (soft-max of η_explore·Ψ_k).
  """

  iterations: int = 50
  samples: int = 200
  steps: int = 100
  reuse: bool = False
  actions: Literal["uniform", "explore"] = "uniform"

  def __post_init__(self):
    check_positive_int("iterations", self.iterations)
    check_positive_int("samples", self.samples)
    check_positive_int("steps", self.steps)
    if self.actions not in ("uniform", "explore"):
      raise ValueError(f"actions must be 'uniform' or 'explore', got {self.actions!r}")

  @property
  def buffer_capacity(self) -> int:
    return self.iterations * self.samples if self.reuse else self.samples


SampledState = TrainState  # the loop's state (kept under this name for existing code)


def sample_transitions(env: Env, params, learner: Learner, config: SampledConfig, state_sampler: StateSampler,
                       learner_state, hparams: HParams, key) -> Transitions:
  """Steps 1–2: N states from μ and one action and step each (module docstring)."""
  n, spec = config.samples, env.spec
  key_states, key_actions = jax.random.split(key)
  states = jax.vmap(state_sampler, in_axes=(None, 0))(params, jax.random.split(key_states, n))
  obs = jax.vmap(env.observe, in_axes=(None, 0))(params, states)
  if config.actions == "uniform":
    action = jax.random.randint(key_actions, (n,), 0, spec.num_actions, dtype=jnp.int32)
  else:
    psi = jax.vmap(lambda o: learner.preferences(learner_state, hparams, o))(obs)
    action = jax.random.categorical(key_actions, hparams.eta_explore * psi).astype(jnp.int32)
  next_states, reward = jax.vmap(env.step, in_axes=(None, 0, 0))(params, states, action)
  next_obs = jax.vmap(env.observe, in_axes=(None, 0))(params, next_states)
  return Transitions(obs, action, reward.astype(obs.dtype), next_obs)


def replace_buffer(buffer: Buffer, batch: Transitions) -> Buffer:
  """Alg. 3 without reuse: the buffer holds the iteration's samples only (non-finite ones
  quarantined, `buffer.buffer_replace`)."""
  del buffer
  return buffer_replace(batch)


def make_sampled_trainer(env: Env, learner: Learner, config: SampledConfig, state_sampler: StateSampler,
                         env_params: Any = None) -> Trainer:
  """`init`, `run(state, hparams, num_iterations)` and `train` for Algorithm 3: the loop
  of `dpp_jax.train` with `sample_transitions` as its collect hook."""
  if not isinstance(config, SampledConfig):
    raise TypeError(f"config must be a SampledConfig, got {type(config).__name__}")
  if learner.name == "lspe" and getattr(learner.config, "solver", None) == "dual" and not config.reuse:
    raise ValueError("dual LSPE needs reuse=True: its θ_k lives on the earlier samples")
  if not config.reuse and getattr(getattr(learner.config, "execution", None), "gram", None) == "incremental":
    # The incremental Gram adds each new batch to the old sums: it assumes the buffer grows.
    raise ValueError("reuse=False replaces the buffer every iteration: build the kernel learner with "
                     "execution=KernelExecution(gram='full')")
  params = env.default_params() if env_params is None else env_params

  def collect(loop, learner_state, hparams, key, iteration):
    del loop, iteration
    return sample_transitions(env, params, learner, config, state_sampler, learner_state, hparams, key)

  loop_config = TrainConfig(iterations=config.iterations, rollouts=1, steps=config.steps, random_first_iteration=False)
  loop = make_loop(env, learner, loop_config, params, collect=collect,
                   add_to_buffer=buffer_add if config.reuse else replace_buffer,
                   buffer_capacity=config.buffer_capacity)
  return trainer_of(loop, config)


def make_sampled_train(env: Env, learner: Learner, config: SampledConfig, state_sampler: StateSampler,
                       env_params: Any = None):
  """`train(key, hparams) -> (SampledState, metrics)` for Algorithm 3 (see the module docstring)."""
  return make_sampled_trainer(env, learner, config, state_sampler, env_params).train
