"""DMP movements as the discrete action set of a DPP learner (thesis ch. 6 and Appendix A).

Chapter 6 remarks that movements learned by (Ea)IPs could form DPP's action set. Here a
"primitive" k is a fixed joint-space movement, a Dynamic Movement Primitive (A.1–A.4)
fitted to a demonstration and rolled out from rest, and the wrapper `PrimitiveActions`
turns a base joint-space env into one whose discrete action k executes movement k for
``steps_per_action`` control steps of the base env.

How a movement is executed (the choice, for `envs_mjx.reacher.Reacher`): the reacher's
`step` takes only its discrete increments (§5.2.1: ±1°, ±5° on one joint, or stop) and
exposes no way to set joint-angle targets through `step`, so the wrapper tracks the
movement with the base actions themselves. A macro step from θ_0 resamples movement k to
``steps_per_action`` + 1 waypoints y_0 = 0, …, y_K (its displacement from the start) and at
each inner step t = 0…K−1 applies the base action

    a_t = argmin_a ‖θ_t + Δ(a) − (θ_0 + y_{t+1})‖²        (Δ: `base_env.delta`)

(ties: the lowest index), i.e. the base action whose increment is closest to the desired
increment, closed-loop on the current angles, so quantisation errors do not accumulate.
Every inner step is a genuine base `step` (its clipping, kinematics and reward), so the
wrapper's dynamics are exactly the base env's on the chosen action sequence (tested).
Writing θ directly would bypass the base env; we prefer the base actions.

The wrapped env (the `dpp_jax.env.Env` protocol):
  - state, observation and `reset`: the base env's;
  - reward of a macro step: the base reward of its last inner step (the reacher's test
    metric, ``spec.test_metric = "last"``, is the last step's reward);
  - ``spec.action_table`` [P, n]: each primitive's net joint displacement y_K, in the base
    encoding's unit (rad / 0.0875 for the reacher, `envs_mjx.reacher.ACTION_UNIT`), so a
    kernel on [s, a] rates primitives that end in similar displacements as similar
    actions, with the same bandwidth meaning as on the base actions;
  - ``spec.horizon`` = base horizon // steps_per_action (the same control time).
The waypoints [P, K+1, n] live in `PrimitiveParams` (arrays); the env object is static
and hashable by (base_env, trajectories, steps_per_action).

`reacher_primitives(dof, ...)` builds the primitive set: minimum-jerk joint moves of a few
sizes and directions as synthetic demonstrations, each fitted by a DMP per joint
(`dpp_jax.eaip.fit_dmp`, A.3–A.4) and rolled out from rest (`dpp_jax.eaip.rollout`, A.1);
the rollouts are the trajectories. `reacher_primitive_env(...)` builds the wrapped reacher
(registered as ``"reacher_primitives"``).
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

import dpp_jax.eaip as eaip
from dpp_jax.env import EnvSpec
from envs_mjx import reacher as reacher_mod

DEFAULT_SIZES = (0.0875, 0.35)  # rad: 5° and 20° joint moves
DEFAULT_STEPS_PER_ACTION = 10
DEFAULT_MOVE_FRACTION = 0.6  # the move takes 6 of 10 steps, the tracker settles in the last 4
DEMO_SAMPLES_PER_STEP = 10  # the DMP is fitted and integrated on a 10× finer grid
MAX_PRIMITIVES = 4096


class PrimitiveParams(NamedTuple):
  """Params of `PrimitiveActions` (a pytree).

  Attributes:
    base: the base env's params.
    waypoints: [P, K+1, n] each primitive's displacement from its start at the K+1
      inner-step boundaries (waypoints[:, 0] = 0).
  """

  base: Any
  waypoints: jax.Array


def min_jerk(displacement: np.ndarray, n_samples: int, move_fraction: float = 1.0) -> np.ndarray:
  """Minimum-jerk path from 0 to ``displacement`` [n] in ``n_samples`` samples → [n_samples, n].

  y(s) = d·(10 s³ − 15 s⁴ + 6 s⁵) with s = min(t / move_fraction, 1), t ∈ [0, 1]: at rest
  at both ends, the move in the first ``move_fraction`` of the time and a hold at d for
  the rest; the synthetic demonstration of a joint move (Appendix A fits DMPs to
  demonstrations).
  """
  s = np.minimum(np.linspace(0.0, 1.0, n_samples) / move_fraction, 1.0)[:, None]
  return (10 * s**3 - 15 * s**4 + 6 * s**5) * np.asarray(displacement, np.float64)[None, :]


def primitive_displacements(dof: int, sizes: Sequence[float] = DEFAULT_SIZES, mode: str = "grid") -> np.ndarray:
  """Net joint displacements [P, dof] (rad) of the primitive set.

  ``"grid"``: every joint takes one of {0, ±sizes} at once, (2·len(sizes)+1)^dof moves
  (25 for 2 DOF and two sizes), the zero move included. ``"single_joint"``: one joint
  moves by ±size, plus the zero move, 2·len(sizes)·dof + 1 moves (the §5.2.1 pattern).
  """
  sizes = np.asarray(sizes, np.float64)
  if sizes.ndim != 1 or sizes.size == 0 or not np.all(np.isfinite(sizes)) or np.any(sizes <= 0):
    raise ValueError(f"sizes must be a non-empty sequence of positive numbers, got {sizes.tolist()}")
  values = np.concatenate([-sizes[::-1], [0.0], sizes])
  if mode == "grid":
    if values.size**dof > MAX_PRIMITIVES:
      raise ValueError(f"mode='grid' gives {values.size}^{dof} primitives (> {MAX_PRIMITIVES}); use mode='single_joint'")
    return np.asarray(list(itertools.product(values, repeat=dof)), np.float64)
  if mode == "single_joint":
    rows = [np.zeros(dof)]
    for i in range(dof):
      for v in values[values != 0]:
        row = np.zeros(dof)
        row[i] = v
        rows.append(row)
    return np.stack(rows)
  raise ValueError(f"mode must be 'grid' or 'single_joint', got {mode!r}")


def dmp_movements(demos: np.ndarray, config: eaip.DMPConfig | None = None) -> np.ndarray:
  """DMP reproductions [P, T, n] of demonstrations [P, T, n] (A.3–A.4 fit, A.1 rollout from rest).

  Each demonstration's joints get one DMP each (`dpp_jax.eaip.fit_dmp`), integrated from
  the demonstration's first sample for T samples (`dpp_jax.eaip.rollout`).
  """
  demos = np.asarray(demos, np.float64)
  config = eaip.dmp_config(demos.shape[1]) if config is None else config
  thetas = np.stack([np.asarray(eaip.fit_dmp(d, config)) for d in demos])
  out = eaip.rollout(thetas.reshape(len(demos), -1), demos[:, 0], demos.shape[1], config)
  return np.asarray(out, np.float64)


def reacher_primitives(dof: int = 2, sizes: Sequence[float] = DEFAULT_SIZES, mode: str = "grid",
                       steps_per_action: int = DEFAULT_STEPS_PER_ACTION, move_fraction: float = DEFAULT_MOVE_FRACTION,
                       config: eaip.DMPConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
  """The reacher's primitive set: DMPs fitted to minimum-jerk joint moves (ch. 6, App. A).

  Args:
    dof: joints n.
    sizes: move sizes (rad); see `primitive_displacements` for ``mode``.
    steps_per_action: K, the control steps a primitive lasts; demonstrations have
      10·K + 1 samples (the DMP's integration grid, finer than the control steps).
    move_fraction: the demonstrated move takes this fraction of the K steps and holds its
      end for the rest, so the base actions' tracking (one joint per step on the reacher)
      can catch up with the movement before the macro step ends.
    config: DMP constants (default `dpp_jax.eaip.dmp_config` of the demo length).

  Returns:
    (movements [P, 10K+1, n]: the DMP rollouts, the trajectories of `PrimitiveActions`;
     demos [P, 10K+1, n]: the minimum-jerk demonstrations they were fitted to).
  """
  k = _check_steps(steps_per_action)
  n_samples = DEMO_SAMPLES_PER_STEP * k + 1
  if not 0.0 < move_fraction <= 1.0:
    raise ValueError(f"move_fraction must lie in (0, 1], got {move_fraction!r}")
  demos = np.stack([min_jerk(d, n_samples, move_fraction) for d in primitive_displacements(dof, sizes, mode)])
  return dmp_movements(demos, config), demos


def _check_steps(steps_per_action) -> int:
  if isinstance(steps_per_action, bool) or not isinstance(steps_per_action, (int, np.integer)) or steps_per_action < 1:
    raise ValueError(f"steps_per_action must be an integer >= 1, got {steps_per_action!r}")
  return int(steps_per_action)


def resample(trajectories: np.ndarray, n_points: int) -> np.ndarray:
  """Displacements [P, n_points, n] of paths [P, L, n] from their first sample, linearly
  interpolated at n_points equally spaced times (first and last samples kept exactly)."""
  traj = np.asarray(trajectories, np.float64)
  traj = traj - traj[:, :1]
  src = np.linspace(0.0, 1.0, traj.shape[1])
  dst = np.linspace(0.0, 1.0, n_points)
  out = np.empty((traj.shape[0], n_points, traj.shape[2]))
  for p in range(traj.shape[0]):
    for j in range(traj.shape[2]):
      out[p, :, j] = np.interp(dst, src, traj[p, :, j])
  return out


def _check_trajectories(trajectories, dof: int) -> np.ndarray:
  arr = np.asarray(trajectories, dtype=np.float64)
  if arr.ndim != 3 or arr.shape[0] == 0:
    raise ValueError(f"trajectories must be a non-empty [P, L, n] array of joint paths, got shape {arr.shape}")
  if arr.shape[1] < 2 or arr.shape[2] != dof:
    raise ValueError(f"trajectories must be [P, L >= 2, n = {dof}] (the base env's joints), got shape {arr.shape}")
  if not np.all(np.isfinite(arr)):
    raise ValueError("trajectories has a NaN or infinite entry")
  if arr.shape[0] > MAX_PRIMITIVES:
    raise ValueError(f"trajectories holds {arr.shape[0]} primitives, more than {MAX_PRIMITIVES}")
  return arr


def track_action(delta_table: jax.Array, theta: jax.Array, desired: jax.Array) -> jax.Array:
  """argmin_a ‖θ + Δ(a) − desired‖² over the base actions (Δ [A, n]); ties → lowest a."""
  err = theta[None, :] + delta_table - desired[None, :]
  return jnp.argmin(jnp.sum(err * err, axis=1)).astype(jnp.int32)


@dataclasses.dataclass(frozen=True)
class PrimitiveActions:
  """A base joint-space env whose discrete action k runs movement k (module docstring).

  Args:
    base_env: the base env; it must expose ``delta(params, action) -> [n]`` (the joint
      increment of a base action, as `envs_mjx.reacher.Reacher` does) and observe the
      joint angles θ [n].
    trajectories: [P, L, n] joint paths (any L ≥ 2; only the displacement from the
      first sample matters), e.g. the movements of `reacher_primitives`. Stored as nested
      tuples so that the env stays hashable.
    steps_per_action: K ≥ 1 base control steps per primitive; the paths are resampled
      to K + 1 waypoints.
    action_unit: divisor of the displacements in ``spec.action_table`` (default: the
      reacher's 0.0875 rad, the base encoding's unit).

  Raises:
    ValueError: ``steps_per_action`` < 1 or not an int; empty or misshapen
      ``trajectories``; a base env without ``delta``; a base horizon shorter than K.
  """

  base_env: Any
  trajectories: Any
  steps_per_action: int = DEFAULT_STEPS_PER_ACTION
  action_unit: float = reacher_mod.ACTION_UNIT
  spec: EnvSpec = dataclasses.field(init=False, compare=False, repr=False)

  def __post_init__(self):
    k = _check_steps(self.steps_per_action)
    object.__setattr__(self, "steps_per_action", k)
    if not callable(getattr(self.base_env, "delta", None)):
      raise ValueError(f"base_env must expose delta(params, action) (joint increments), got {type(self.base_env).__name__}")
    base = self.base_env.spec
    arr = _check_trajectories(self.trajectories, base.obs_size)
    object.__setattr__(self, "trajectories", tuple(tuple(tuple(float(v) for v in row) for row in p) for p in arr))
    if base.horizon // k < 1:
      raise ValueError(f"steps_per_action={k} exceeds the base horizon {base.horizon}")
    if not (np.isfinite(self.action_unit) and self.action_unit > 0):
      raise ValueError(f"action_unit must be a positive number, got {self.action_unit!r}")
    net = arr[:, -1] - arr[:, 0]
    spec = dataclasses.replace(
      base, name=f"{base.name}-primitives{arr.shape[0]}x{k}", action_table=net / self.action_unit,
      horizon=base.horizon // k)
    object.__setattr__(self, "spec", spec)

  def waypoints(self) -> np.ndarray:
    """[P, K+1, n] float64: each primitive's displacement at the inner-step boundaries."""
    return resample(np.asarray(self.trajectories), self.steps_per_action + 1)

  def default_params(self) -> PrimitiveParams:
    base = self.base_env.default_params()
    dtype = jax.tree.leaves(base)[0].dtype
    return PrimitiveParams(base=base, waypoints=jnp.asarray(self.waypoints(), dtype))

  def reset(self, params: PrimitiveParams, key):
    return self.base_env.reset(params.base, key)

  def observe(self, params: PrimitiveParams, state) -> jax.Array:
    return self.base_env.observe(params.base, state)

  def delta_table(self, params: PrimitiveParams) -> jax.Array:
    """[A_base, n] joint increments of every base action."""
    a = jnp.arange(self.base_env.spec.num_actions, dtype=jnp.int32)
    return jax.vmap(self.base_env.delta, in_axes=(None, 0))(params.base, a)

  def inner_actions(self, params: PrimitiveParams, state, action):
    """Run primitive ``action`` from ``state``: (final state, base actions [K], base rewards [K]).

    Actions outside [0, P) run the zero displacement (every inner step the base action
    closest to no change, i.e. the reacher's stop).
    """
    p = self.spec.num_actions
    valid = (action >= 0) & (action < p)
    path = jnp.where(valid, params.waypoints[jnp.clip(action, 0, p - 1)], 0.0)
    table = self.delta_table(params)
    theta0 = self.base_env.observe(params.base, state)

    def inner(carry, desired):
      theta = self.base_env.observe(params.base, carry)
      a = track_action(table, theta, theta0 + desired)
      carry, r = self.base_env.step(params.base, carry, a)
      return carry, (a, r)

    state, (actions, rewards) = jax.lax.scan(inner, state, path[1:])
    return state, actions, rewards

  def step(self, params: PrimitiveParams, state, action):
    """One macro step: K base steps tracking primitive ``action``; reward of the last one."""
    state, _, rewards = self.inner_actions(params, state, action)
    return state, rewards[-1]


def reacher_primitive_env(dof: int = 2, angles: str = "absolute", kinematics: str = "analytic",
                          steps_per_action: int = DEFAULT_STEPS_PER_ACTION,
                          sizes: Sequence[float] = DEFAULT_SIZES, mode: str = "grid",
                          move_fraction: float = DEFAULT_MOVE_FRACTION) -> PrimitiveActions:
  """The §5.2.1 reacher (single-joint base actions) with `reacher_primitives` as its action set."""
  base = reacher_mod.Reacher(dof=dof, angles=angles, kinematics=kinematics)
  movements, _ = reacher_primitives(dof, sizes, mode, steps_per_action, move_fraction)
  return PrimitiveActions(base, movements, steps_per_action)
