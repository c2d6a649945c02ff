"""The environment protocol shared by learners and environments.

An environment is a static Python object (hashable by value of its construction
arguments) plus a params pytree of physical constants and a state pytree. All methods
are pure and jittable; they act on one environment and callers `vmap` for batches:

  params = env.default_params()
  state = env.reset(params, key)
  state, r_t = env.step(params, state, a_t)     # a_t: int32 index into spec.action_table
  obs = env.observe(params, state)              # [spec.obs_size]

The static `EnvSpec` tells learners what they need to build features or kernels:
the number of discrete actions, an encoding of each action as a vector
(`action_table`, [A, d_a]), a per-dimension scale of the observation (kernels and
features see `obs / obs_scale`), the default horizon J and the success threshold of
the greedy test rollout. No MuJoCo here: learners import this module, environments
implement it.

An environment may also say how to learn it: ``env.recipe(name="recommended")`` returns a
`Recipe` (plain data: a learner name and options, hyperparameters, the loop's sizes), which
`dpp_jax.from_recipe` turns into a learner, a `TrainConfig` and `HParams`. The recipe lives
with the environment because the settings that learn a task are a property of the task;
`dpp_jax` holds the algorithms and stays neutral (`HParams()` is a starting point, not a
recipe for any task).

`check_env(env)` is the environment checker (gymnasium's ``check_env`` for a JAX
environment): it traces one reset, observation and step with `jax.eval_shape` (nothing is
compiled or run) and raises a one-line error for what would otherwise fail deep inside the
training program. `make_trainer` runs it at construction.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Literal, Mapping, NamedTuple, Protocol

import jax
import jax.numpy as jnp
import numpy as np

TestMetric = Literal["last", "sum"]


@dataclasses.dataclass(frozen=True, eq=False)
class EnvSpec:
  """Static description of an environment.

  Attributes:
    name: short name, e.g. ``"reacher-5"``.
    obs_size: length d_s of `observe(...)`.
    action_table: [A, d_a] float array; row a encodes discrete action a.
    obs_scale: [d_s] positive floats; features/kernels use obs / obs_scale.
    horizon: default rollout length J.
    success_threshold: a test rollout succeeds when its test reward is > this.
    test_metric: ``"last"``: the test reward is the reward of the last step (thesis
      §5.2.1); ``"sum"``: the accumulated reward of the test rollout (thesis §3.3).
    obs_low, obs_high: optional [d_s] bounds of the observation (joint limits, clipped
      velocities); RBF grids (`dpp_jax.features.rbf_grid`) span them by default.
  """

  name: str
  obs_size: int
  action_table: np.ndarray
  obs_scale: np.ndarray
  horizon: int
  success_threshold: float
  test_metric: TestMetric = "last"
  obs_low: np.ndarray | None = None
  obs_high: np.ndarray | None = None

  def __post_init__(self):
    table = np.asarray(self.action_table, dtype=np.float64)
    scale = np.asarray(self.obs_scale, dtype=np.float64)
    if table.ndim != 2 or table.shape[0] < 1:
      raise ValueError(f"action_table must be [A, d_a] with A >= 1, got {table.shape}")
    if scale.shape != (self.obs_size,) or not np.all(scale > 0):
      raise ValueError(f"obs_scale must be [{self.obs_size}] positive, got {scale}")
    if self.test_metric not in ("last", "sum"):
      raise ValueError(f"test_metric must be 'last' or 'sum', got {self.test_metric!r}")
    object.__setattr__(self, "action_table", table)
    object.__setattr__(self, "obs_scale", scale)
    if (self.obs_low is None) != (self.obs_high is None):
      raise ValueError("obs_low and obs_high must be given together")
    if self.obs_low is not None:
      low = np.broadcast_to(np.asarray(self.obs_low, np.float64), (self.obs_size,)).copy()
      high = np.broadcast_to(np.asarray(self.obs_high, np.float64), (self.obs_size,)).copy()
      if not np.all(high > low):
        raise ValueError(f"obs_high must exceed obs_low in every dimension, got {low} and {high}")
      object.__setattr__(self, "obs_low", low)
      object.__setattr__(self, "obs_high", high)

  @property
  def num_actions(self) -> int:
    return int(self.action_table.shape[0])

  @property
  def action_dim(self) -> int:
    return int(self.action_table.shape[1])


class Env(Protocol):
  """What `make_train` needs of an environment (see module docstring)."""

  spec: EnvSpec

  def default_params(self) -> Any: ...

  def reset(self, params: Any, key: Any) -> Any: ...

  def step(self, params: Any, state: Any, action: Any) -> tuple[Any, Any]: ...

  def observe(self, params: Any, state: Any) -> Any: ...


class EnvShapes(NamedTuple):
  """What `check_env` found: the shapes and dtypes of one traced reset and step.

  Attributes:
    state: the state pytree of `reset` (and of `step`), as `jax.ShapeDtypeStruct` leaves.
    obs: `observe`'s [obs_size] float observation.
    reward: `step`'s scalar reward.
  """

  state: Any
  obs: jax.ShapeDtypeStruct
  reward: jax.ShapeDtypeStruct


# What the training loop passes: a raw PRNG key (`jax.random.PRNGKey`) and an int32 [] action.
_KEY = jax.ShapeDtypeStruct((2,), jnp.uint32)
_ACTION = jax.ShapeDtypeStruct((), jnp.int32)


def _first_line(error: BaseException) -> str:
  text = str(error).strip().splitlines()
  return f"{type(error).__name__}: {text[0] if text else ''}"


def _traced(name: str, call: str, fn, *args):
  """`jax.eval_shape(fn, *args)`, or a ValueError naming the call that cannot be traced."""
  try:
    return jax.eval_shape(fn, *args)
  except Exception as e:  # any tracing error: the user's code, reported with its first line
    raise ValueError(f"env {name}: {call} cannot be traced ({_first_line(e)})") from e


def _describe(x) -> str:
  return f"{getattr(x, 'dtype', type(x).__name__)}{list(np.shape(x))}"


def check_env(env: Any, params: Any = None) -> EnvShapes:
  """Checks that `env` implements `Env` as the training loop calls it; returns its shapes.

  One `reset`, `observe` and `step` are traced with `jax.eval_shape` (no compilation, no
  device work) on `params` (default ``env.default_params()``), a raw PRNG key and a traced
  int32 [] action, the loop's own arguments: the loop draws the action as an index into
  ``spec.action_table`` and casts it to int32, so `step` must accept a traced int32
  index (a Python ``if action == 0`` fails here, not in the compiled program). Checked:

    - ``env.spec`` is an `EnvSpec` and `default_params`, `reset`, `step`, `observe` exist;
    - `observe` gives one float array of shape [spec.obs_size];
    - `step` returns a pair (state, reward) with a scalar real reward;
    - `step` keeps the state's structure, and every leaf's shape and dtype (a scan carry).

  Raises:
    TypeError: `spec` is not an `EnvSpec`, or a method is missing.
    ValueError: one line naming the call, what it gave and what is expected.
  """
  spec = getattr(env, "spec", None)
  if not isinstance(spec, EnvSpec):
    raise TypeError(f"env.spec must be a dpp_jax.EnvSpec, got {type(spec).__name__}")
  name = spec.name
  for method in ("default_params", "reset", "step", "observe"):
    if not callable(getattr(env, method, None)):
      raise TypeError(f"env {name}: has no method {method}() (dpp_jax.env.Env: default_params, reset, step, observe)")
  if params is None:
    params = env.default_params()
  state = _traced(name, "reset(params, key)", env.reset, params, _KEY)
  obs = _traced(name, "observe(params, state)", env.observe, params, state)
  if not isinstance(obs, jax.ShapeDtypeStruct):
    raise ValueError(f"env {name}: observe(params, state) gives a {type(obs).__name__}: expected one array "
                     f"[{spec.obs_size}] (spec.obs_size)")
  if tuple(obs.shape) != (spec.obs_size,):
    raise ValueError(f"env {name}: observe(params, state) has shape {list(obs.shape)}: expected [{spec.obs_size}] "
                     "(spec.obs_size)")
  if not jnp.issubdtype(obs.dtype, jnp.floating):
    raise ValueError(f"env {name}: observe(params, state) has dtype {obs.dtype}: expected a float dtype")
  out = _traced(name, "step(params, state, action int32[])", env.step, params, state, _ACTION)
  if not isinstance(out, (tuple, list)) or len(out) != 2:
    raise ValueError(f"env {name}: step(params, state, action) gives {type(out).__name__}"
                     f"{'' if not isinstance(out, (tuple, list)) else f' of {len(out)} items'}: expected a pair "
                     "(next state, reward)")
  next_state, reward = out
  if not isinstance(reward, jax.ShapeDtypeStruct) or tuple(reward.shape) != ():
    raise ValueError(f"env {name}: step's reward is {_describe(reward)}: expected a scalar []")
  if not (jnp.issubdtype(reward.dtype, jnp.floating) or jnp.issubdtype(reward.dtype, jnp.integer)):
    raise ValueError(f"env {name}: step's reward has dtype {reward.dtype}: expected a real number (float)")
  before, after = jax.tree_util.tree_structure(state), jax.tree_util.tree_structure(next_state)
  if before != after:
    raise ValueError(f"env {name}: step changes the state's structure from {before} to {after}: expected the "
                     "structure reset gives")
  paths = jax.tree_util.tree_flatten_with_path(state)[0]
  for (path, old), new in zip(paths, jax.tree_util.tree_leaves(next_state)):
    if tuple(old.shape) != tuple(new.shape) or old.dtype != new.dtype:
      raise ValueError(f"env {name}: step changes state{jax.tree_util.keystr(path)} from {_describe(old)} to "
                       f"{_describe(new)}: expected the shape and dtype reset gives")
  return EnvShapes(state=state, obs=obs, reward=reward)


RECOMMENDED = "recommended"


@dataclasses.dataclass(frozen=True)
class Recipe:
  """How to learn one environment: what `dpp_jax.from_recipe` builds a run from.

  Plain data (no learner or trainer types), so that environments can state it without
  importing the trainer.

  Attributes:
    algo: the learner's name (`dpp_jax.learners.LEARNERS`).
    learner: static options of that learner's constructor (e.g. ``capacity``, ``prior``).
    hparams: `HParams` fields that differ from `HParams()`.
    iterations, rollouts: T and I of the loop.
    steps: J, steps per rollout; None takes the spec's horizon.
    keep_best: keep the policy of the best test so far (`TrainConfig.keep_best`).
    stop_at_success: the thesis's stopping protocol (`TrainConfig.stop_at_success`).
    x64: the settings were chosen in float64, and float32 rounding changes what they learn
      (a process-wide switch: `from_recipe` warns when it is off; `dpp-train` turns it on
      for its call).
    source: where the settings were found and measured (a page under docs/).
  """

  algo: str = "kdpp"
  learner: Mapping[str, Any] = dataclasses.field(default_factory=dict)
  hparams: Mapping[str, float] = dataclasses.field(default_factory=dict)
  iterations: int = 50
  rollouts: int = 5
  steps: int | None = None
  keep_best: bool = False
  stop_at_success: bool = False
  x64: bool = False
  source: str = ""

  def __post_init__(self):
    object.__setattr__(self, "learner", dict(self.learner))
    object.__setattr__(self, "hparams", dict(self.hparams))


def unknown_recipe(env_name: str, name: str, names) -> ValueError:
  """The one-line error for a recipe an environment does not have."""
  return ValueError(f"no recipe {name!r} for env {env_name!r}; its recipes: {', '.join(names)}")


@functools.partial(jax.jit, static_argnums=0)
def _step(env, params, state, action):
  return env.step(params, state, action)


@dataclasses.dataclass(frozen=True)
class StepOnce:
  """`env` with its `step` under one `jax.jit` (a nested call, the same computation): a
  program with several rollouts (exploration and greedy test) then traces the step once
  instead of once per rollout, which matters where a step is an expensive MJX trace (the
  bottle cap; docs/reference/performance.md). Other attributes (``recipe``) are `env`'s."""

  env: Any

  def __getattr__(self, name):
    if name == "env":  # not set yet (copy, unpickling): no recursion through __getattr__
      raise AttributeError(name)
    return getattr(self.env, name)

  @property
  def spec(self):
    return self.env.spec

  def default_params(self):
    return self.env.default_params()

  def reset(self, params, key):
    return self.env.reset(params, key)

  def step(self, params, state, action):
    return _step(self.env, params, state, action)

  def observe(self, params, state):
    return self.env.observe(params, state)
