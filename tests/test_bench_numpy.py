"""scripts/bench/bench_numpy.py's NumPy float64 KDPP fit against the library's fit (float64).

The reference is written from the equations (eq. 5.8 ALD, eq. 3.17 targets, the ridge
solve) and calls no library function, so this is an independent check of one iteration
on a real run's state: the 2-DOF reacher, a few iterations, a small dictionary.
"""

import dataclasses
import importlib.util
import os

import jax
import numpy as np
import pytest

import envs_mjx
from dpp_jax.buffer import buffer_add
from dpp_jax.learners import KernelExecution, kdpp
from dpp_jax.learners.kernel_exec import resize_state
from scripts.studies.presets import thesis_preset
from dpp_jax.train import loop_init, make_loop

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MODULE = "scripts.bench.bench_numpy"  # run as python -m MODULE from ROOT


def _load():
  return importlib.import_module(MODULE)


@pytest.fixture(scope="module")
def bench():
  return _load()


def _last_iteration(learner, env, hp, iterations):
  """A reacher run of `iterations` − 1 iterations driven by the learner's own (jitted) fit
  on the loop's exploration rollouts (`train.collect_rollouts`), then the last
  iteration's batch and buffer: (fit, learner state before it, buffer, batch)."""
  cfg = dataclasses.replace(thesis_preset(2).train, iterations=iterations, rollouts=2, steps=40)
  loop = make_loop(env, learner, cfg)
  collect = jax.jit(lambda state, key, k: loop.collect(loop, state, hp, key, k))
  fit = jax.jit(learner.fit)
  add = jax.jit(buffer_add)
  state = jax.jit(lambda key: loop_init(loop, key, hp))(jax.random.PRNGKey(1))
  learner_state, buffer = state.learner_state, state.buffer
  for k in range(iterations):
    batch = collect(learner_state, jax.random.PRNGKey(100 + k), k)
    buffer = add(buffer, batch)
    if k < iterations - 1:
      learner_state, _ = fit(learner_state, buffer, batch, hp)
  return fit, learner_state, buffer, batch


def _compare(bench, learner, fit, env, prev, buffer, batch, hp, *, dict_atol=1e-12, psi_rtol=1e-7):
  new, metrics = fit(prev, buffer, batch, hp)
  inputs, valid = bench.reference_inputs(prev, buffer, env.spec, hp)
  config = learner.config
  ref = bench.numpy_fit(**inputs, batch_size=int(valid[-batch.action.shape[0]:].sum()), capacity=config.capacity,
                        prior=config.prior, regularizer=config.regularizer)
  size = int(new.dictionary.size)
  assert size == ref["points"].shape[0]
  assert int(metrics["dictionary_added"]) == ref["added"]
  assert bool(new.dictionary.full) == ref["full"]
  np.testing.assert_allclose(np.asarray(new.dictionary.points)[:size], ref["points"], atol=dict_atol)
  np.testing.assert_allclose(float(new.offset), ref["offset"], rtol=1e-10, atol=1e-10)
  alpha = np.asarray(new.alpha)
  np.testing.assert_allclose(alpha[:size], ref["alpha"], rtol=psi_rtol, atol=psi_rtol * np.abs(ref["alpha"]).max())
  assert np.all(alpha[size:] == 0)
  rows = np.linspace(0, inputs["obs"].shape[0] - 1, 100).astype(int)
  rel, psi_max = bench.psi_difference(learner, new, hp, ref, inputs, inputs["obs"][rows])
  assert psi_max > 0 and rel < psi_rtol, (rel, psi_max)
  return new, ref


def test_numpy_fit_equals_library_fit_on_a_reacher_run(x64, bench):
  env = envs_mjx.make_env("reacher", dof=2, kinematics="analytic")
  preset = thesis_preset(2)
  hp = preset.hparams.as_arrays()
  unbucketed = KernelExecution(buckets=0)
  learner = kdpp(env.spec, **dict(preset.learner, capacity=64), execution=unbucketed)
  fit, prev, buffer, batch = _last_iteration(learner, env, hp, 3)
  assert float(np.abs(np.asarray(prev.alpha)).max()) > 0  # a non-trivial Ψ_k: the targets exercise eq. 3.17
  _, ref = _compare(bench, learner, fit, env, prev, buffer, batch, hp)
  assert ref["added"] > 0 and not ref["full"]

  # The other prior and regulariser, on a dictionary that fills up (capacity = its size + 1,
  # so later candidates are refused): one more compiled fit, same data.
  cap = int(prev.dictionary.size) + 1
  other = kdpp(env.spec, **dict(preset.learner, capacity=cap, prior="mean", regularizer="sigma2_n"), execution=unbucketed)
  new, ref = _compare(bench, other, jax.jit(other.fit), env, resize_state(prev, cap), buffer, batch, hp)
  assert ref["full"] and int(new.dictionary.size) == cap
