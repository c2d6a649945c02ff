"""dpp_jax.sweep beyond make_sweep: the grid syntax, the flat config × seed sweep, the runs
of each grid value, and the compile-and-time helpers (a trivial `train`: no learning)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpp_jax.hparams import HParams
from dpp_jax.resources import compiled_memory_bytes
from dpp_jax.sweep import (compile_chunked, compile_programs, config_sweep, make_sweep, parse_grid, planned_sweep,
                           split_by_grid, timed_sweep)


def test_grid_entries_multiply_and_tied_names_share_values():
  configs = parse_grid(["eta,eta_explore=1,10", "state_bandwidth=0.7,2,3"])
  assert len(configs) == 6
  assert configs[0] == dict(eta=1.0, eta_explore=1.0, state_bandwidth=0.7)
  assert configs[-1] == dict(eta=10.0, eta_explore=10.0, state_bandwidth=3.0)
  assert all(c["eta"] == c["eta_explore"] for c in configs)
  assert parse_grid([]) == [{}]


@pytest.mark.parametrize("entry, message", [
  ("eta", "expected name=v1,v2"), ("=1,2", "expected name=v1,v2"), ("foo=1", "unknown hyperparameter 'foo'"),
  ("eta=a,b", "must be numbers"), ("eta=", "no values")])
def test_bad_grid_entries_name_the_problem(entry, message):
  with pytest.raises(ValueError, match=message):
    parse_grid([entry])


def test_config_sweep_is_config_major_and_keeps_the_base_elsewhere():
  configs = parse_grid(["eta=1,10"])
  sweep = config_sweep(HParams(sigma=0.5), configs, seeds=[3, 4])
  assert sweep.size == 4 and sweep.seeds.tolist() == [3, 4, 3, 4]
  np.testing.assert_allclose(sweep.host_hparams.eta, [1, 1, 10, 10])
  np.testing.assert_allclose(sweep.host_hparams.sigma, [0.5] * 4)
  assert sweep.grid == [dict(eta=1.0)] * 2 + [dict(eta=10.0)] * 2
  assert sweep.keys.shape[0] == 4 and len({tuple(np.asarray(k).ravel()) for k in sweep.keys}) == 2  # key per seed


def test_config_sweep_validates_every_value_before_anything_compiles():
  with pytest.raises(ValueError, match="sigma"):
    config_sweep(HParams(), parse_grid(["sigma=-1"]), seeds=[0])


def test_split_by_grid_picks_each_values_runs():
  sweep = make_sweep(HParams(), seeds=[0, 1], grid={"eta": [0.1, 1.0]})
  metrics = dict(test_reward=np.arange(4.0)[:, None] * np.ones((4, 3)))
  parts = split_by_grid(metrics, sweep, {"eta": [0.1, 1.0]})
  assert [(suffix, values) for suffix, values, _ in parts] == [(" eta=0.1", dict(eta=0.1)), (" eta=1", dict(eta=1.0))]
  np.testing.assert_array_equal(parts[0][2]["test_reward"][:, 0], [0, 1])
  np.testing.assert_array_equal(parts[1][2]["test_reward"][:, 0], [2, 3])
  (suffix, values, same), = split_by_grid(metrics, sweep, None)
  assert (suffix, values) == ("", {}) and same is metrics


def train(key, hparams):
  """A stand-in for `dpp_jax.train`'s: (state, metrics [T]) from the key and η."""
  x = jax.random.uniform(key, (3,)) * hparams.eta
  return x, dict(test_reward=jnp.cumsum(x))


def test_timed_sweep_and_chunks_run_the_same_program_as_run_sweep():
  sweep = make_sweep(HParams(eta=2.0), seeds=[0, 1, 2])
  expected = jax.jit(jax.vmap(train))(sweep.keys, sweep.hparams)[1]["test_reward"]
  compiled = []
  _, metrics, seconds = timed_sweep(train, sweep, on_compiled=compiled.append)
  assert compiled == [seconds["compile_s"]] and seconds["run_s"] >= 0
  np.testing.assert_array_equal(metrics["test_reward"], expected)  # bit-equal by construction: the same program
  run, compile_s = compile_chunked(train, sweep, 1)
  assert compile_s > 0
  for i in range(3):
    _, part, call_s = run(i)
    assert isinstance(part["test_reward"], np.ndarray) and call_s >= 0
    # A batch of 1 against one of 3 is another program: a 3-term cumsum of positive values
    # to 4 float32 ulps (relative) whatever XLA fuses into it.
    np.testing.assert_allclose(part["test_reward"], expected[i:i + 1], rtol=4 * np.finfo(np.float32).eps)


def test_compile_programs_compiles_each_lowering_and_reports_its_seconds():
  lines = []
  x = jnp.arange(3.0)
  programs = compile_programs({"double": lambda: jax.jit(lambda v: 2 * v).lower(x),
                               "square": lambda: jax.jit(lambda v: v * v).lower(x)}, lines.append)
  assert list(programs) == ["double", "square"] and len(lines) == 2 and lines[0].startswith("[double] traced")
  np.testing.assert_array_equal(programs["square"].executable(x), [0, 1, 4])
  p = programs["double"]
  assert p.compile_s == pytest.approx(p.lower_s + p.xla_s) and p.lower_s >= 0 and p.xla_s >= 0


def big_state_train(key, hparams):
  """A run whose output state is 256 KB, so a batch's memory grows with its size."""
  x = jax.random.uniform(key, (256, 256)) * hparams.eta
  return x, dict(test_reward=jnp.cumsum(x[:, :4].sum(0)))


def test_planned_sweep_splits_what_does_not_fit_and_returns_the_same_runs():
  sweep = make_sweep(HParams(eta=2.0), seeds=range(7))
  states, expected = jax.jit(jax.vmap(big_state_train))(sweep.keys, sweep.hparams)
  whole = compiled_memory_bytes(jax.jit(jax.vmap(big_state_train)).lower(sweep.keys, sweep.hparams).compile())
  assert whole["peak_estimate"] > 7 * 256 * 256 * 4  # the states alone
  # Everything fits: one compile, one call.
  _, metrics, info = planned_sweep(big_state_train, sweep, available=10 * whole["peak_estimate"], where="test")
  assert (info["plan"].chunk, info["plan"].calls, info["plan"].compiles) == (7, 1, 1)
  # bit-equal by construction: one call of 7 runs is the program `expected` came from
  np.testing.assert_array_equal(metrics["test_reward"], expected["test_reward"])
  # A third of it: split into calls of at most 3 runs, the last one padded; the same results.
  lines = []
  kept, metrics, info = planned_sweep(big_state_train, sweep, available=whole["peak_estimate"] // 3, where="test",
                                      keep_runs=4, report=lines.append)
  plan = info["plan"]
  assert plan.chunk <= 3 and plan.calls == -(-7 // plan.chunk) and plan.compiles >= 2 and len(lines) == plan.compiles
  assert plan.bytes_per_call <= 0.9 * plan.available and plan.bytes_per_run == plan.bytes_per_call / plan.chunk
  # Another batch size may vectorise the sum differently: equal to rounding.
  np.testing.assert_allclose(metrics["test_reward"], expected["test_reward"], rtol=1e-6)
  assert kept.shape == (4, 256, 256)
  # bit-equal by construction: each state entry is one rounded product of the same draw
  np.testing.assert_array_equal(kept, np.asarray(states)[:4])


def test_planned_sweep_refuses_a_run_that_alone_does_not_fit_before_running_it():
  sweep = make_sweep(HParams(eta=2.0), seeds=range(2))
  with pytest.raises(ValueError, match="one run needs .* of test memory"):
    planned_sweep(big_state_train, sweep, available=1000, where="test memory")
  with pytest.raises(ValueError, match="headroom must be in"):
    planned_sweep(big_state_train, sweep, headroom=0.0)
  with pytest.raises(ValueError, match="available must be a positive"):
    planned_sweep(big_state_train, sweep, available=0)
