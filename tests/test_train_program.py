"""The training loop's program: the env's step is traced once (`train.step_traced_once`).

The exploration rollouts, the greedy test rollout and every capacity bucket's copy of the
iteration call the step through one nested jit, so its Python trace (seconds for an MJX
step) is paid once per program. The nested call is the same computation and XLA inlines
it, so a run gives the same arrays, to the bit, as with the step traced inline at each
rollout; `test_same_run_as_the_inline_step` holds that on the README's environment (MJX
kinematics; one capacity, to keep the test's two compiles short: the copies of the
iteration that buckets add are the same code again).
"""

import dataclasses

import jax
import numpy as np

import envs_mjx
from dpp_jax import train as train_module
from dpp_jax.hparams import HParams
from dpp_jax.learners import KernelExecution, kdpp
from dpp_jax.sweep import make_sweep
from dpp_jax.recipe import recipe_of
from dpp_jax.train import TrainConfig, make_train
from scripts.bench.compile_budget import recipe_program, tiny
from toy_env import LineWorld


class CountingLine(LineWorld):
  """`LineWorld` counting how often its step is traced."""

  def __init__(self):
    super().__init__()
    self.step_traces = 0

  def step(self, params, state, action):
    self.step_traces += 1
    return super().step(params, state, action)


def test_env_step_traced_once_per_program():
  env = CountingLine()
  learner = kdpp(env.spec, capacity=64, execution=KernelExecution(buckets=16))  # two buckets: two copies of the iteration
  assert learner.capacity.ladder == (16, 64)
  config = TrainConfig(iterations=2, rollouts=2, steps=8, keep_best=True)
  sweep = make_sweep(HParams(), seeds=range(2))
  train = make_train(env, learner, config)  # its env check traces one step (`check_env`)
  env.step_traces = 0
  jax.jit(jax.vmap(train)).trace(sweep.keys, sweep.hparams)
  # inline: exploration and test rollouts in each of the two copies, 4 traces
  assert env.step_traces == 1


def _run(program):
  train = program.build(None)
  out = jax.jit(jax.vmap(train))(program.sweep.keys, program.sweep.hparams)
  return jax.tree.leaves(jax.device_get(out))


def test_same_run_as_the_inline_step(monkeypatch):
  env = envs_mjx.make_env("reacher", dof=2)  # the README's env: MJX kinematics
  program = recipe_program("readme-tiny", env, recipe=dataclasses.replace(tiny(recipe_of(env)), iterations=3))
  shared = _run(program)
  monkeypatch.setattr(train_module, "step_traced_once", lambda env: env)
  inline = _run(program)
  assert len(shared) == len(inline)
  for a, b in zip(shared, inline):
    np.testing.assert_array_equal(a, b)  # bit for bit: the same computation (module docstring)
