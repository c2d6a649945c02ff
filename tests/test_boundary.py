"""The public boundary refuses bad input before anything compiles, in one line.

Each refusal is asserted twice: its message (the argument, its shape or value, what is
expected) and that XLA lowered nothing on the way (`compiles` counts JAX's lowering and
backend-compile events; tracing and `jax.eval_shape` are not compilation). The valid
counterparts still run (a two-iteration run on the toy line and on the reacher), which
also shows that the counter sees a real compile.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dpp_jax
import envs_mjx
from dpp_jax import HParams, TrainConfig, cli, kdpp, make_sweep, make_train, make_trainer, run_sweep
from dpp_jax.env import Recipe, check_env
from dpp_jax.features import default_grid, rbf_grid
from dpp_jax.learners import Learner, deep_dpp, klspi, lspi, ludpp, sadpp
from dpp_jax.resources import learner_run_bytes
from dpp_jax.train import check_state
from toy_env import LineWorld

LINE = LineWorld()
REACHER = envs_mjx.make_env("reacher", dof=2, kinematics="analytic")
ENVS = {"line": LINE, "reacher": REACHER}
CFG = TrainConfig(iterations=2, rollouts=1, steps=5)
KEY = jax.random.PRNGKey(0)
HP = HParams().as_arrays()

_COMPILE_EVENTS = ("/jax/core/compile/jaxpr_to_mlir_module_duration", "/jax/core/compile/backend_compile_duration")


class _Compiles:
  """Counts XLA lowerings and compilations while active."""

  def __init__(self):
    self.count = 0

  def __call__(self, event, duration, **kwargs):
    del duration, kwargs
    if event in _COMPILE_EVENTS:
      self.count += 1


@pytest.fixture
def compiles():
  counter = _Compiles()
  jax.monitoring.register_event_duration_secs_listener(counter)
  try:
    yield counter
  finally:
    jax.monitoring.unregister_event_duration_listener(counter)


def refused(compiles, error, match, fn, *args, **kwargs) -> str:
  """Calls fn, asserts it raises `error` matching `match` in one line and compiled nothing."""
  before = compiles.count
  with pytest.raises(error, match=match) as info:
    fn(*args, **kwargs)
  message = str(info.value)
  assert "\n" not in message, message
  assert compiles.count == before, f"compiled before refusing: {message}"
  return message


def _batched(tree, n):
  return jax.tree.map(lambda x: jnp.stack([x] * n), tree)


# ----------------------------------------------------------------------------- 1. hyperparameter shapes


@pytest.mark.parametrize("env_name", sorted(ENVS))
def test_hparams_of_the_wrong_shape_are_refused_under_jit(compiles, env_name):
  env = ENVS[env_name]
  obs, width = env.spec.obs_size, env.spec.action_dim
  train = make_train(env, kdpp(env.spec, capacity=8), CFG)
  eta3 = HParams(eta=jnp.ones(3))
  refused(compiles, ValueError, r"hparams\.eta has shape \[3\] per run: allowed a scalar", jax.jit(train), KEY, eta3)
  refused(compiles, ValueError, rf"hparams\.state_bandwidth has shape \[{obs + 3}\] per run: allowed a scalar or "
          rf"\[{obs}\] \(one per observation dimension of {env.spec.name}\)",
          jax.jit(train), KEY, HParams(state_bandwidth=jnp.ones(obs + 3)))
  refused(compiles, ValueError, rf"hparams\.action_bandwidth has shape \[7\] per run: allowed a scalar or \[{width}\]",
          jax.jit(train), KEY, HParams(action_bandwidth=jnp.ones(7)))
  trainer = make_trainer(env, kdpp(env.spec, capacity=8), CFG)
  refused(compiles, ValueError, r"hparams\.eta has shape \[3\]", trainer.init, KEY, eta3)
  refused(compiles, ValueError, r"hparams\.eta has shape \[3\]", jax.jit(trainer.init), KEY, eta3)
  state = jax.eval_shape(trainer.init, KEY, HP)
  refused(compiles, ValueError, r"hparams\.eta has shape \[3\]", jax.eval_shape, lambda s, h: trainer.run(s, h, 1),
          state, eta3)
  # Per run under vmap: a [2, 3] eta is a vector of 3 in each of 2 runs.
  keys = jax.random.split(KEY, 2)
  refused(compiles, ValueError, r"hparams\.eta has shape \[3\] per run", jax.jit(jax.vmap(train)), keys,
          _batched(HP, 2)._replace(eta=jnp.ones((2, 3))))
  # A bandwidth per state dimension is allowed: the program traces (eval_shape compiles nothing).
  per_dimension = HP._replace(state_bandwidth=jnp.ones(obs))
  before = compiles.count
  jax.eval_shape(train, KEY, per_dimension)
  assert compiles.count == before


def test_a_batch_of_keys_without_vmap_is_refused(compiles):
  train = make_train(LINE, kdpp(LINE.spec, capacity=8), CFG)
  keys = jax.random.split(KEY, 3)
  refused(compiles, ValueError, r"key has shape \[3, 2\] and dtype uint32: allowed one PRNG key", jax.jit(train), keys,
          HP)


# ----------------------------------------------------------------------------- 1. the learner against the env


GRID_LINE = rbf_grid(LINE.spec, low=-1, high=1, per_state_dim=5)
FOR_LINE = {
  "kdpp": lambda: kdpp(LINE.spec, capacity=8),
  "klspi": lambda: klspi(LINE.spec, capacity=8),
  "sadpp": lambda: sadpp(LINE.spec, grid=GRID_LINE),
  "lspi dual": lambda: lspi(LINE.spec, grid=GRID_LINE, solver="dual", capacity=10),
  "ludpp": lambda: ludpp(LINE.spec, grid=GRID_LINE, num_nearest=2, capacity=8),
  "deep_dpp": lambda: deep_dpp(LINE.spec, hidden=(4,), steps=2, batch_size=4),
}


@pytest.mark.parametrize("name", sorted(FOR_LINE))
def test_a_learner_built_for_another_env_is_refused(compiles, name):
  learner = FOR_LINE[name]()
  message = refused(compiles, ValueError, rf"learner {learner.name} was built for observations \[1\] and an "
                    r"action table \[3, 1\], env reacher-2 has \[2\] and \[9, 2\]", make_trainer, REACHER, learner, CFG)
  assert "env.spec" in message
  refused(compiles, ValueError, "was built for observations", make_sweep, HParams(), [0], spec=REACHER.spec,
          learner=learner)


def test_a_custom_learner_is_traced_against_the_env(compiles):
  """A learner that binds no spec: `preferences` is traced on one observation."""
  def init(key, hparams):
    del key, hparams
    return jnp.zeros((4,))

  def preferences(state, hparams, obs):
    del hparams
    return state[:3] * obs[0]  # 3 actions: LineWorld's, not the reacher's 9

  custom = Learner(name="custom", init=init, preferences=preferences, fit=lambda s, b, n, h: (s, {}), config=None)
  refused(compiles, ValueError, r"learner custom gives preferences of shape \[3\] for one observation \[2\] of env "
          r"reacher-2: expected \[9\]", make_trainer, REACHER, custom, CFG)
  make_trainer(LINE, custom, CFG)  # it fits the line
  broken = custom._replace(preferences=lambda s, h, obs: s[:3] @ obs)  # [3] @ [2]: a shape error of its own
  refused(compiles, ValueError, r"learner custom does not run on env reacher-2: preferences\(state, hparams, obs \[2\]\) "
          r"cannot be traced \(TypeError", make_trainer, REACHER, broken, CFG)
  refused(compiles, TypeError, "learner must be a dpp_jax.Learner, got dict", make_trainer, LINE, {}, CFG)


# ----------------------------------------------------------------------------- 1. the state against the trainer


def test_a_state_of_another_trainer_is_refused(compiles):
  small = make_trainer(REACHER, kdpp(REACHER.spec, capacity=16), CFG)
  big = make_trainer(REACHER, kdpp(REACHER.spec, capacity=32), CFG)
  state = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), jax.eval_shape(big.init, KEY, HP))
  match = (r"state\.learner_state\.dictionary\.points has shape \[32, 4\] and dtype float32, this trainer's is "
           r"\[16, 4\] and float32: a state of another trainer")
  refused(compiles, ValueError, match, small.run, state, HP, 1)
  refused(compiles, ValueError, match, jax.jit(small.run, static_argnums=2), state, HP, 1)
  longer = make_trainer(REACHER, kdpp(REACHER.spec, capacity=16), dataclasses.replace(CFG, iterations=3))
  small_state = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), jax.eval_shape(small.init, KEY, HP))
  refused(compiles, ValueError, r"state\.buffer\.data\.obs has shape \[10, 2\] .* this trainer's is \[15, 2\]",
          longer.run, small_state, HP, 1)
  keeping = make_trainer(REACHER, kdpp(REACHER.spec, capacity=16), dataclasses.replace(CFG, keep_best=True))
  refused(compiles, ValueError, r"state\.best is None, this trainer's TrainConfig\.keep_best=True", keeping.run,
          small_state, HP, 1)
  refused(compiles, TypeError, "state must be a TrainState", small.run, {"iteration": 0}, HP, 1)


def test_a_state_of_two_runs_with_hparams_of_three_is_refused(compiles):
  trainer = make_trainer(REACHER, kdpp(REACHER.spec, capacity=16), CFG)
  keys = jax.random.split(KEY, 2)
  state = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), jax.eval_shape(jax.vmap(trainer.init), keys,
                                                                             _batched(HP, 2)))
  hp3 = _batched(HP, 3)
  refused(compiles, ValueError, r"hparams\.eta has shape \[3\], the state holds 2 run\(s\): every hyperparameter needs "
          r"the leading axis \[2\]", check_state, trainer, state, hp3)
  check_state(trainer, state, _batched(HP, 2))
  # trainer.run itself sees one run: a batched state without vmap is named as such.
  refused(compiles, ValueError, r"state holds a batch of 2 runs .* jax\.vmap\(trainer\.run, in_axes=\(0, 0, None\)\)",
          trainer.run, state, HP, 1)
  # Under vmap the sizes disagree before trainer.run is called: JAX's own check names both arguments.
  with pytest.raises(ValueError, match=r"(?s)inconsistent sizes.*size 2.*argument state.*size 3.*argument hparams"):
    jax.vmap(trainer.run, in_axes=(0, 0, None))(state, hp3, 1)


# ----------------------------------------------------------------------------- 1. the environment checker


class _Wrapped:
  """LineWorld with one method replaced."""

  def __init__(self, **methods):
    self.spec, self._env = LINE.spec, LINE
    for name, fn in methods.items():
      setattr(self, name, fn)

  def default_params(self):
    return self._env.default_params()

  def reset(self, params, key):
    return self._env.reset(params, key)

  def step(self, params, state, action):
    return self._env.step(params, state, action)

  def observe(self, params, state):
    return self._env.observe(params, state)


def _step_then(transform):
  def step(params, state, action):
    return transform(*LINE.step(params, state, action))
  return step


BAD_ENVS = {
  "reward [1]": (_Wrapped(step=_step_then(lambda s, r: (s, r[None]))),
                 r"env line: step's reward is float32\[1\]: expected a scalar \[\]"),
  "observation [2]": (_Wrapped(observe=lambda p, s: jnp.stack([s.x, s.x])),
                      r"env line: observe\(params, state\) has shape \[2\]: expected \[1\] \(spec\.obs_size\)"),
  "integer observation": (_Wrapped(observe=lambda p, s: s.x[None].astype(jnp.int32)),
                          r"observe\(params, state\) has dtype int32: expected a float dtype"),
  "step of three": (_Wrapped(step=_step_then(lambda s, r: (s, r, r))),
                    r"step\(params, state, action\) gives tuple of 3 items: expected a pair \(next state, reward\)"),
  "state reshaped": (_Wrapped(step=_step_then(lambda s, r: (s._replace(x=s.x[None]), r))),
                     r"step changes state\.x from float32\[\] to float32\[1\]: expected the shape and dtype reset gives"),
  "state of another type": (_Wrapped(step=_step_then(lambda s, r: ({"x": s.x}, r))),
                            r"step changes the state's structure"),
  "python branch on the action": (_Wrapped(step=lambda p, s, a: LINE.step(p, s, 0 if a == 0 else 1)),
                                  r"env line: step\(params, state, action int32\[\]\) cannot be traced "
                                  r"\(TracerBoolConversionError"),
  "boolean reward": (_Wrapped(step=_step_then(lambda s, r: (s, r > 0))),
                     r"step's reward has dtype bool: expected a real number"),
}


@pytest.mark.parametrize("case", sorted(BAD_ENVS))
def test_the_env_checker_refuses_a_broken_env_at_construction(compiles, case):
  env, match = BAD_ENVS[case]
  refused(compiles, ValueError, match, make_trainer, env, kdpp(LINE.spec, capacity=8), CFG)


def test_the_env_checker_passes_the_library_envs_and_reports_their_shapes(compiles):
  line, reacher = check_env(LINE), check_env(REACHER)
  assert line.obs.shape == (1,) and line.reward.shape == () and jnp.issubdtype(line.obs.dtype, jnp.floating)
  assert reacher.obs.shape == (2,) and reacher.state.theta.shape == (2,)
  assert compiles.count == 0
  no_spec = _Wrapped()
  no_spec.spec = {"obs_size": 1}
  refused(compiles, TypeError, "env.spec must be a dpp_jax.EnvSpec, got dict", check_env, no_spec)
  assert dpp_jax.check_env is check_env


# ----------------------------------------------------------------------------- 2. memory


def test_a_run_that_cannot_fit_is_refused_by_make_train_at_once(compiles):
  learner = kdpp(REACHER.spec, capacity=10**8)
  refused(compiles, ValueError, r"the run needs at least .* kdpp's Gram and factor 2·C² = 2·100000000² .* available: "
          r".*make_trainer\(\.\.\., check_memory=False\)", make_train, REACHER, learner, CFG)
  make_train(REACHER, learner, CFG, check_memory=False)  # the override: built, not compiled
  small = kdpp(REACHER.spec, capacity=8)
  refused(compiles, ValueError, r"only 9\.31e-07 GiB of memory is available", make_train, REACHER, small, CFG,
          memory_limit=1000)
  refused(compiles, ValueError, "memory_limit=0 is out of range", make_train, REACHER, small, CFG, memory_limit=0)
  assert compiles.count == 0


GRID_LEARNERS = {
  "sadpp primal, 10^5 centres per dimension": (
    lambda: sadpp(REACHER.spec, grid=default_grid(REACHER.spec, per_state_dim=100000)),
    r"sadpp's normal equations and factor 2·M² = 2·90000000000² \(M = 100000 × 100000 × 9 RBFs\)"),
  "lspi dual": (lambda: lspi(REACHER.spec, grid=default_grid(REACHER.spec), solver="dual", capacity=10**7),
                r"lspi's dual Gram and factor 2·C² = 2·10000000²"),
  "ludpp active capacity": (lambda: ludpp(REACHER.spec, grid=default_grid(REACHER.spec), capacity=10**6),
                            r"ludpp's active system and factor 2·cap² = 2·1000000²"),
}


@pytest.mark.parametrize("case", sorted(GRID_LEARNERS))
def test_every_learner_family_counts_its_largest_arrays(compiles, case):
  make, match = GRID_LEARNERS[case]
  refused(compiles, ValueError, match, make_train, REACHER, make(), CFG)


def test_the_estimate_counts_the_state_and_the_fit_by_hand():
  """State bytes: the arrays `learner.init` really allocates; fit: the formulas at float32."""
  item = 4
  cases = {
    "kdpp": (kdpp(LINE.spec, capacity=8), 2 * 8 * 8 * item),
    "sadpp": (sadpp(LINE.spec, grid=GRID_LINE), (2 * GRID_LINE.size ** 2 + 5 * GRID_LINE.size) * item),
    "ludpp": (ludpp(LINE.spec, grid=GRID_LINE, num_nearest=2, capacity=8), 2 * 8 * 8 * item),
    "ludpp dual": (ludpp(LINE.spec, grid=GRID_LINE, num_nearest=2, capacity=8, solver="dual", block=4),
                   (2 * 10 * 10 + 10 * 4) * item),
  }
  for name, (learner, fit) in cases.items():
    parts = learner_run_bytes(LINE.spec, learner, CFG, dtype=np.float32)
    state = learner.init(KEY, HP)
    allocated = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(state))
    assert parts.learner_state == allocated, name
    assert parts.fit == fit, name
    row = 2 * 1 + 2
    assert parts.buffer == 10 * row * item and parts.batch == 5 * row * item
    assert parts.total == parts.buffer + parts.batch + parts.learner_state + parts.fit
  deep = deep_dpp(LINE.spec, hidden=(4,), steps=2, batch_size=4)
  parts = learner_run_bytes(LINE.spec, deep, CFG, runs=3, dtype=np.float32)
  params = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(deep.init(KEY, HP)))
  assert parts.learner_state == params and parts.fit == params + 2 * 4 * (1 + 4 + 3) * item
  assert parts.total == 3 * (parts.buffer + parts.batch + 2 * params + 2 * 4 * (1 + 4 + 3) * item)


def test_run_sweep_checks_the_memory_of_all_its_runs(compiles):
  learner = kdpp(REACHER.spec, capacity=64)
  train = make_train(REACHER, learner, CFG)
  sweep = make_sweep(HParams(), seeds=range(4))
  one = learner_run_bytes(REACHER.spec, learner, CFG).total
  refused(compiles, ValueError, r"× 4 run\(s\).*run_sweep\(\.\.\., check_memory=False\)", run_sweep, train, sweep,
          memory_limit=2 * one)
  wrong = sweep._replace(hparams=sweep.hparams._replace(state_bandwidth=jnp.ones((4, 5))))
  refused(compiles, ValueError, r"hparams\.state_bandwidth has shape \[5\] per run: allowed a scalar or \[2\]",
          run_sweep, train, wrong)


def test_the_cli_refuses_an_rbf_grid_that_cannot_fit(capsys, tmp_path, monkeypatch):
  def refuse(*a, **k):
    raise AssertionError("the trainer was built: the check came too late")
  monkeypatch.setattr(cli, "make_trainer", refuse)
  code = cli.main(["--kinematics", "analytic", "--dof", "2", "-T", "1", "-I", "1", "-J", "5", "--seeds", "1",
                   "--algo", "sadpp", "--rbf-per-dim", "100000", "--out", str(tmp_path / "o")])
  err = capsys.readouterr().err
  assert code == 2 and "2·M² = 2·90000000000²" in err and "--rbf-per-dim" in err
  assert len(err.strip().splitlines()) == 1


# ----------------------------------------------------------------------------- 3. the checked mode


def test_raise_if_invalid_under_jit_and_vmap():
  train = make_train(LINE, kdpp(LINE.spec, capacity=8), CFG)
  _, metrics = jax.jit(train)(KEY, HP._replace(eta=jnp.asarray(-1.0)))  # runs to its end: tracers are not checked
  assert metrics["invalid_hparams"].shape == (2,)
  with pytest.raises(ValueError, match=r"^invalid hyperparameter\(s\) eta \(from iteration 0\) .*eta: allowed eta > 0$"):
    dpp_jax.raise_if_invalid(metrics)
  keys = jax.random.split(KEY, 3)
  hp = _batched(HP, 3)._replace(gamma=jnp.asarray([0.9, 1.5, 0.9]))
  _, metrics = jax.jit(jax.vmap(train))(keys, hp)
  assert metrics["invalid_hparams"].shape == (3, 2)
  with pytest.raises(ValueError, match=r"gamma in run\(s\) \[1\] \(from iteration 0\).*0 < gamma < 1") as info:
    dpp_jax.raise_if_invalid(metrics)
  assert "\n" not in str(info.value)
  _, ok = jax.jit(jax.vmap(train))(keys, _batched(HP, 3))
  dpp_jax.raise_if_invalid(ok)  # valid runs pass
  with pytest.raises(KeyError, match="invalid_hparams"):
    dpp_jax.raise_if_invalid({"test_reward": ok["test_reward"]})


# ----------------------------------------------------------------------------- 4. the CLI's scalar flags


TINY = ["--kinematics", "analytic", "--dof", "2", "-T", "1", "-I", "1", "-J", "5", "--seeds", "1", "--capacity", "8"]


class _Built(Exception):
  pass


@pytest.fixture
def built(monkeypatch):
  """Building the trainer raises `_Built`: a call that gets there passed every check."""
  def build(*a, **k):
    raise _Built()
  monkeypatch.setattr(cli, "make_trainer", build)


@pytest.mark.parametrize("argv,needle", [
  (["--learning-rate", "0.01"], "--learning-rate 0.01: kdpp does not read learning_rate (it reads"),
  (["--beta", "0.5"], "--beta 0.5: kdpp does not read beta"),
  (["--algo", "klspi", "--eta", "0.1"], "--eta 0.1: klspi does not read eta"),
  (["--algo", "klspi", "--eta", "0.1,0.2"], "eta: not a hyperparameter of klspi"),  # a grid: as before
])
def test_the_cli_refuses_a_flag_the_learner_never_reads(capsys, tmp_path, built, argv, needle):
  code = cli.main([*TINY, *argv, "--out", str(tmp_path / "o")])
  err = capsys.readouterr().err
  assert code == 2 and needle in err and len(err.strip().splitlines()) == 1


def test_the_cli_takes_the_flags_the_learner_reads(tmp_path, built):
  with pytest.raises(_Built):
    cli.main([*TINY, "--eta", "0.1", "--tol", "0.1", "--eta-explore", "0.5", "--out", str(tmp_path / "o")])
  with pytest.raises(_Built):
    cli.main([*TINY[:-2], "--algo", "klspe", "--beta", "0.5", "--out", str(tmp_path / "p")])


# ----------------------------------------------------------------------------- from_recipe


def test_from_recipe_refuses_bad_recipes_before_building_a_learner(compiles):
  refused(compiles, ValueError, r"hparams\.state_bandwidth has shape \[5\] per run: allowed a scalar or \[2\]",
          dpp_jax.from_recipe, REACHER, Recipe(hparams={"state_bandwidth": np.ones(5)}))
  refused(compiles, ValueError, r"recipe learner options \['capcity'\] for kdpp: .*capcity", dpp_jax.from_recipe,
          REACHER, Recipe(learner={"capcity": 8}))
  refused(compiles, ValueError, "unknown algo 'kdp'", dpp_jax.from_recipe, REACHER, Recipe(algo="kdp"))
  refused(compiles, ValueError, r"eta=-1\.0 is out of range", dpp_jax.from_recipe, REACHER, Recipe(hparams={"eta": -1.0}))


# ----------------------------------------------------------------------------- valid input still runs


@pytest.mark.parametrize("env_name", sorted(ENVS))
def test_a_tiny_valid_run_passes_every_check(compiles, env_name):
  env = ENVS[env_name]
  learner = kdpp(env.spec, capacity=8)
  hp = HP._replace(state_bandwidth=jnp.full((env.spec.obs_size,), 0.7))
  state, metrics = jax.jit(make_train(env, learner, CFG))(KEY, hp)
  assert compiles.count > 0  # the counter sees a real compile
  assert metrics["test_reward"].shape == (2,) and np.all(np.isfinite(metrics["test_reward"]))
  dpp_jax.raise_if_invalid(metrics)
  trainer = make_trainer(env, learner, CFG)
  part = trainer.init(KEY, hp)
  part, first = trainer.run(part, hp, 1)
  check_state(trainer, part, hp)
  part, second = trainer.run(part, hp, 1)
  assert int(part.iteration) == 2 and np.isfinite(second["test_reward"]).all()
  sweep = make_sweep(HParams(), seeds=[0, 1], spec=env.spec, learner=learner)
  _, swept = run_sweep(make_train(env, learner, CFG), sweep)
  assert swept["test_reward"].shape == (2, 2)
