"""n-DOF planar reacher (thesis §5.2.1 and §4.2.2) as a MuJoCo MJX model.

Conventions:
  - The arm is a chain of ``dof`` = n hinge joints about the z-axis in the x–y plane, base
    at the origin, every link 1/n m long, pointing along +x at θ = 0; the MJCF is generated
    for any n by `reacher_mjcf` and ends in the site ``end_effector`` at the tip.
  - State θ ∈ [−π/2, π/2]^n (radians), θ = 0 at reset. Discrete actions, A = 4n + 1, in
    joint-major order: action ``a = 4·i + k`` (i = 0…n−1, k = 0…3) adds
    ``increments[k]`` = (−0.0875, −0.0175, +0.0175, +0.0875) rad (−5°, −1°, +1°, +5°) to
    joint i alone; the last action ``a = 4n`` is "stop" (no change). Indices outside
    [0, A) change nothing. One step (the thesis's kinematic task, no dynamics):

      θ' = clip(θ + Δ(a), −π/2, π/2),   p' = FK(θ'),   r = −1000·‖p' − (0.6830, 0)‖²,

    the reward evaluated after the move (at the new state). The observation is θ
    (``spec.obs_scale`` = 1 rad), the horizon J = 100, and a greedy test rollout succeeds
    when the reward of its last step is > −1 (``spec.test_metric = "last"``).
  - ``spec.action_table`` [A, n] is Δ(a) / 0.0875: rows in {−1, −0.2, 0, +0.2, +1} on one
    joint, stop = 0. This is the action encoding kernels and features see, so that a
    Gaussian kernel on [s, a] rates neighbouring increments as similar actions: ±1° on one
    joint lie 0.2 from stop and 0.8 from ±5° on the same joint; moves of different joints
    are orthogonal, and stop sits at the origin among the small moves.

Action set (``actions=``):
  - ``"single_joint"`` (default): the §5.2.1 set above, A = 4n + 1, one joint per action.
  - ``"all_joints"``: the §4.2.2 set, "Discrete actions [u_1, u_2, …, u_n]^T have three
    values for each joint: increase/decrease 0.0875 rad joint angle and maintain the
    current angle", all joints moving at once: A = 3^n, n ≤ 8 (3^8 = 6561 actions).
    Action a = Σ_i k_i·3^(n−1−i) (joint 0 the most significant base-3 digit, i.e. the
    order of ``itertools.product(range(3), repeat=n)``) adds ``increments[k_i]`` =
    (−0.0875, 0, +0.0875) rad to joint i; ``a = (3^n − 1)/2`` (every k_i = 1) is "stop".
    ``spec.action_table`` rows are Δ(a) / 0.0875 ∈ {−1, 0, +1}^n. Dynamics, reward,
    horizon and success threshold are those above (§4.2.2 states the same reward and
    "the reward of the last state in the test roll-out is more than −1"; it gives no
    rollout length, so J = 100 is kept).

Angle convention (``angles=``), a choice the thesis leaves open:
  - ``"relative"`` (default): θ_i is the angle of joint i relative to link i−1, i.e. the
    MJCF hinge chain itself, ``qpos = θ``; the hinge ranges are ±π/2 (limited). With this
    reading the 2-DOF target is out of reach: a two-link arm with the elbow in ±π/2 never
    comes closer than 2·(1/2)·cos(π/4) = √2/2 ≈ 0.7071 to the base, farther than the
    target's 0.6830, so the best reward is −1000·(0.7071 − 0.6830)² ≈ −0.58, and only with
    the elbow at its limit (still a success at the threshold −1).
  - ``"absolute"``: θ_i is the absolute angle of link i from the x-axis, clipped to ±π/2,
    and the hinges get ``qpos_i = θ_i − θ_{i−1}`` (θ_{−1} = 0), which lies in [−π, π]; the
    same chain is generated with hinge ranges ±π. The 2-DOF target is then reachable
    exactly: θ = (arccos 0.683, −arccos 0.683). But one step turns one link alone, so the
    tip moves ≤ 0.0875/n per step, and success needs at least ≈ 5.12·n steps
    (`success_step_bound`, proved there): 52 of the 100 at n = 10, and more than the
    horizon from n = 20 on. Absolute angles therefore cannot be the thesis's convention
    at 20 and 40 DOF, where it reports success; the text's "angle in the i-th joint" is
    the relative one.

Kinematics backend (``kinematics=``): ``"mjx"`` (default) runs `mujoco.mjx.kinematics` on
an `mjx.Data` with ``qpos`` set and reads ``site_xpos`` of the end-effector site;
``"analytic"`` is the closed-form planar forward kinematics with cumulative angles,
p = (1/n)·Σ_i (cos φ_i, sin φ_i), φ = cumsum(θ) (relative) or θ (absolute). Both agree
(tests: within 1e-5 of each other, of float64 NumPy and of MuJoCo C). The analytic one
is a few elementwise operations, so it runs and compiles much faster than
`mjx.kinematics`, whose compile time grows with n (docs/reference/design_notes.md).

Call the methods under `jax.jit`: with the MJX backend, eager (op-by-op) calls of `reset`,
`step` or `end_effector` dispatch hundreds of small ops and take seconds.

Dtypes: float32 by default, float64 under ``jax_enable_x64``; the arrays follow the
params' dtype (`default_params` creates them in the default float dtype at call time).
The MJX model is built per (dof, angles, dtype) once and cached.

The env object is a frozen dataclass that compares and hashes by its construction
arguments (dof, angles, kinematics), so two equal instances share compiled code when used
as a static argument, and different ones do not.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax.typing import ArrayLike
from mujoco import mjx

from dpp_jax.env import EnvSpec
from envs_mjx import recipes

Angles = Literal["relative", "absolute"]
Kinematics = Literal["mjx", "analytic"]
ActionSet = Literal["single_joint", "all_joints"]

MIN_DOF = 1
MAX_DOF = 40
TARGET = (0.6830, 0.0)
REWARD_SCALE = 1000.0
INCREMENTS = (-0.0875, -0.0175, 0.0175, 0.0875)  # rad: −5°, −1°, +1°, +5°
ALL_JOINTS_INCREMENTS = (-0.0875, 0.0, 0.0875)  # rad: §4.2.2, per joint, all at once
MAX_ALL_JOINTS_DOF = 8  # 3^8 = 6561 actions
THETA_LIMIT = math.pi / 2
ACTION_UNIT = 0.0875  # action_table = Δ(a) / ACTION_UNIT
HORIZON = 100
SUCCESS_THRESHOLD = -1.0
SITE_NAME = "end_effector"


class ReacherParams(NamedTuple):
  """Constants of the task (a pytree; vmap over it with ``in_axes``).

  Attributes:
    target: [2] target position (m) of the end effector.
    reward_scale: [] r = −reward_scale·‖p − target‖².
    increments: joint increments (rad) in action order k: [4] for
      ``actions="single_joint"`` (k = 0…3 of each joint's four moves), [3] for
      ``"all_joints"`` (k_i = 0, 1, 2 of every joint). `Reacher.spec.action_table` encodes
      the default increments.
    theta_limit: [] θ is clipped to [−theta_limit, theta_limit] (rad).
    init_noise: [] reset draws θ_0 uniformly in [−init_noise, init_noise]^n (then
      clipped); 0 (default) gives the thesis's deterministic θ_0 = 0.
  """

  target: jax.Array
  reward_scale: jax.Array
  increments: jax.Array
  theta_limit: jax.Array
  init_noise: jax.Array


class ReacherState(NamedTuple):
  """State of one arm.

  Attributes:
    theta: [n] joint angles (rad), in the env's angle convention.
    end_effector: [2] end-effector position (m) at `theta`.
  """

  theta: jax.Array
  end_effector: jax.Array


def _check_dof(dof) -> int:
  if isinstance(dof, bool) or not isinstance(dof, (int, np.integer)):
    raise ValueError(f"dof must be an int in [{MIN_DOF}, {MAX_DOF}], got {dof!r}")
  if not MIN_DOF <= dof <= MAX_DOF:
    raise ValueError(f"dof must be in [{MIN_DOF}, {MAX_DOF}], got {dof}")
  return int(dof)


def _check_angles(angles) -> str:
  if angles not in ("relative", "absolute"):
    raise ValueError(f"angles must be 'relative' or 'absolute', got {angles!r}")
  return angles


def reacher_mjcf(dof: int, *, angles: Angles = "relative") -> str:
  """MJCF of the n-DOF planar arm.

  A chain of ``dof`` bodies ``link0…link{n−1}``, each with a z-axis hinge ``joint{i}`` at
  its origin and a capsule along +x of length 1/n; ``link{i+1}`` sits at the tip of
  ``link{i}``, ``link0`` at the origin, and the site ``end_effector`` at the tip of the
  last link. Hinge ranges: ±π/2 for ``angles="relative"`` (qpos = θ), ±π for
  ``angles="absolute"`` (qpos_i = θ_i − θ_{i−1} ∈ [−π, π]). Gravity is off and the
  sparse Jacobian is used (see docs/reference/design_notes.md: the dense one deadlocked `mjx.step` on the CPU).

  Args:
    dof: number of joints n, 1…40.
    angles: the angle convention, which sets the hinge ranges.

  Returns:
    The MJCF document as a string.
  """
  n = _check_dof(dof)
  limit = math.pi / 2 if _check_angles(angles) == "relative" else math.pi
  length = 1.0 / n
  radius = min(0.02, 0.2 * length)
  lines = [
    f'<mujoco model="reacher-{n}">',
    '  <compiler angle="radian" autolimits="true"/>',
    '  <option jacobian="sparse" gravity="0 0 0" timestep="0.01"/>',
    "  <default>",
    f'    <joint type="hinge" axis="0 0 1" limited="true" range="{-limit!r} {limit!r}"'
    ' damping="1"/>',
    f'    <geom type="capsule" size="{radius!r}" density="1000" contype="0"'
    ' conaffinity="0"/>',
    "  </default>",
    "  <worldbody>",
  ]
  indent = "    "
  for i in range(n):
    pos = "0 0 0" if i == 0 else f"{length!r} 0 0"
    lines.append(f'{indent}<body name="link{i}" pos="{pos}">')
    lines.append(f'{indent}  <joint name="joint{i}"/>')
    lines.append(f'{indent}  <geom name="geom{i}" fromto="0 0 0 {length!r} 0 0"/>')
    indent += "  "
  lines.append(f'{indent}<site name="{SITE_NAME}" pos="{length!r} 0 0" size="0.01"/>')
  for i in reversed(range(n)):
    indent = indent[:-2]
    lines.append(f"{indent}</body>")
  lines += ["  </worldbody>", "</mujoco>", ""]
  return "\n".join(lines)


@functools.lru_cache(maxsize=None)
def _mj_model(dof: int, angles: str) -> mujoco.MjModel:
  return mujoco.MjModel.from_xml_string(reacher_mjcf(dof, angles=angles))


@functools.lru_cache(maxsize=None)
def _mjx_model_and_data(dof: int, angles: str, dtype: np.dtype):
  """(mjx.Model, mjx.Data at qpos = 0, end-effector site id), built eagerly once.

  Built under `jax.ensure_compile_time_eval` so that a first call from inside a trace
  caches concrete arrays, never tracers. `dtype` is the float dtype of the model's arrays
  (jax's default float dtype at build time: float64 only under x64).
  """
  m = _mj_model(dof, angles)
  site_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, SITE_NAME)
  with jax.ensure_compile_time_eval():
    model = mjx.put_model(m, impl="jax")
    data = mjx.make_data(model)
  if data.qpos.dtype != dtype:
    raise RuntimeError(f"mjx built qpos as {data.qpos.dtype}, expected {dtype}")
  return model, data, site_id


def _default_float() -> np.dtype:
  return jax.dtypes.canonicalize_dtype(np.float64)


def _check_actions(actions, dof: int) -> str:
  if actions not in ("single_joint", "all_joints"):
    raise ValueError(f"actions must be 'single_joint' or 'all_joints', got {actions!r}")
  if actions == "all_joints" and dof > MAX_ALL_JOINTS_DOF:
    raise ValueError(
      f"dof must be in [{MIN_DOF}, {MAX_ALL_JOINTS_DOF}] for actions='all_joints' "
      f"(3^dof actions; 3^{MAX_ALL_JOINTS_DOF} = {3**MAX_ALL_JOINTS_DOF}), got {dof}"
    )
  return actions


def _digit_powers(dof: int) -> np.ndarray:
  """3^(n−1−i) for i = 0…n−1: the place value of joint i's base-3 digit (all_joints)."""
  return 3 ** np.arange(dof - 1, -1, -1, dtype=np.int64)


def _action_table(dof: int, actions: str = "single_joint") -> np.ndarray:
  if actions == "all_joints":
    digits = (np.arange(3**dof)[:, None] // _digit_powers(dof)[None, :]) % 3
    return np.asarray(ALL_JOINTS_INCREMENTS)[digits] / ACTION_UNIT
  table = np.zeros((4 * dof + 1, dof), np.float64)
  for i in range(dof):
    for k, inc in enumerate(INCREMENTS):
      table[4 * i + k, i] = inc / ACTION_UNIT
  return table


def success_step_bound(dof: int, angles: Angles = "relative") -> int:
  """A proven lower bound on the steps from θ = 0 to a successful last state (§5.2.1 task).

  Success needs ‖p − target‖ < d, d = √(−SUCCESS_THRESHOLD / REWARD_SCALE) ≈ 0.0316 m;
  one step of the single-joint action set changes one θ_i by at most Δ = 0.0875 rad.
  - ``"absolute"``: success needs p_x = (1/n)·Σ cos θ_i < x_t + d, so
    Σ (1 − cos θ_i) > n·(1 − x_t − d). On |θ| ≤ π/2, 1 − cos θ ≤ (2/π)·|θ| (1 − cos is
    convex there, so it lies below its chord), hence Σ|θ_i| > n·(1 − x_t − d)·π/2; each step
    adds at most Δ to Σ|θ_i|. The bound is ≈ 5.12·n steps: 52 at n = 10, 103 at n = 20 and
    205 at n = 40, past the horizon J = 100 from n = 20 on (no rollout of the task can
    succeed there), and more than half the horizon of only full-size moves at n = 10.
  - ``"relative"``: a step rotates the chain beyond joint i about that joint by at most Δ,
    moving the tip by at most Δ·(distance to the joint) ≤ Δ·1 m, so at least
    (‖p_0 − target‖ − d)/Δ ≈ 3.3 steps, a weak bound: a scripted reach bending three joints
    succeeds in 33–45 steps at every n from 2 to 40 (tests/test_reacher.py), within the
    horizon. The same test reaches the absolute target in 22, 36 and 72 steps at n = 2, 5, 10.

  Returns the smallest integer k that the inequality allows (the bound is strict).
  """
  n = _check_dof(dof)
  d = math.sqrt(-SUCCESS_THRESHOLD / REWARD_SCALE)
  x_t, y_t = TARGET
  if _check_angles(angles) == "absolute":
    need = n * (1.0 - x_t - d) * (math.pi / 2) / ACTION_UNIT
  else:
    need = (math.hypot(1.0 - x_t, y_t) - d) / ACTION_UNIT
  return math.floor(need) + 1


@dataclasses.dataclass(frozen=True)
class Reacher:
  """The n-DOF planar reacher of thesis §5.2.1 and §4.2.2 (see the module docstring).

  Args:
    dof: number of joints n, 1…40.
    angles: ``"relative"`` (qpos = θ, default) or ``"absolute"`` (θ_i = angle of link i
      from the x-axis).
    kinematics: ``"mjx"`` (`mjx.kinematics`, default) or ``"analytic"`` (closed form).
    state_scaling: what `spec.obs_scale` tells kernels and features: ``"radians"``
      (default; every angle in rad) or ``"lever"``: angle i is weighted by its lever arm
      (n − i)/n, the distance from joint i to the tip of the straight arm, so a kernel
      bandwidth is roughly a length of end-effector travel and the joints near the base,
      whose moves carry the tip farthest, are resolved more finely than those near the tip.
    actions: ``"single_joint"`` (§5.2.1, A = 4n + 1, default) or ``"all_joints"``
      (§4.2.2, three values per joint moving all joints at once, A = 3^n, n ≤ 8).

  Raises:
    ValueError: `dof` not an int in 1…40 (1…8 with ``actions="all_joints"``), or an
      unknown `angles` / `kinematics` / `state_scaling` / `actions`.
  """

  dof: int = 2
  angles: Angles = "relative"
  kinematics: Kinematics = "mjx"
  state_scaling: Literal["radians", "lever"] = "radians"
  actions: ActionSet = "single_joint"
  spec: EnvSpec = dataclasses.field(init=False, compare=False, repr=False)

  def __post_init__(self):
    object.__setattr__(self, "dof", _check_dof(self.dof))
    _check_angles(self.angles)
    if self.kinematics not in ("mjx", "analytic"):
      raise ValueError(f"kinematics must be 'mjx' or 'analytic', got {self.kinematics!r}")
    if self.state_scaling not in ("radians", "lever"):
      raise ValueError(f"state_scaling must be 'radians' or 'lever', got {self.state_scaling!r}")
    _check_actions(self.actions, self.dof)
    suffix = "" if self.angles == "relative" else "-absolute"
    suffix += "" if self.actions == "single_joint" else "-all-joints"
    lever = (self.dof - np.arange(self.dof)) / self.dof
    obs_scale = np.ones(self.dof) if self.state_scaling == "radians" else 1.0 / lever
    spec = EnvSpec(
      name=f"reacher-{self.dof}{suffix}",
      obs_size=self.dof,
      action_table=_action_table(self.dof, self.actions),
      obs_scale=obs_scale,
      horizon=HORIZON,
      success_threshold=SUCCESS_THRESHOLD,
      test_metric="last",
      obs_low=-THETA_LIMIT * np.ones(self.dof),
      obs_high=THETA_LIMIT * np.ones(self.dof),
    )
    object.__setattr__(self, "spec", spec)

  @property
  def mj_model(self) -> mujoco.MjModel:
    """The MuJoCo (C) model of the arm (cached; treat as read-only)."""
    return _mj_model(self.dof, self.angles)

  recipe_names = recipes.NAMES

  def recipe(self, name: str = recipes.RECOMMENDED):
    """The settings that learn this reacher (`envs_mjx.recipes`): ``"recommended"`` (per n
    and angle convention) or ``"thesis"`` (§5.2.1)."""
    return recipes.reacher(self.dof, self.angles, name)

  def default_params(self) -> ReacherParams:
    """The thesis's constants, in jax's default float dtype (float64 under x64)."""
    dtype = _default_float()
    increments = INCREMENTS if self.actions == "single_joint" else ALL_JOINTS_INCREMENTS
    return ReacherParams(
      target=jnp.asarray(TARGET, dtype),
      reward_scale=jnp.asarray(REWARD_SCALE, dtype),
      increments=jnp.asarray(increments, dtype),
      theta_limit=jnp.asarray(THETA_LIMIT, dtype),
      init_noise=jnp.asarray(0.0, dtype),
    )

  def qpos(self, theta: ArrayLike) -> jax.Array:
    """MJCF joint positions [n] of the state angles θ [n] (the angle convention)."""
    theta = jnp.asarray(theta)
    if self.angles == "relative":
      return theta
    return theta - jnp.concatenate([jnp.zeros((1,), theta.dtype), theta[:-1]])

  def end_effector(self, theta: ArrayLike) -> jax.Array:
    """Forward kinematics: end-effector position [2] (x, y in m) of θ [n]."""
    theta = jnp.asarray(theta)
    if self.kinematics == "analytic":
      phi = jnp.cumsum(theta) if self.angles == "relative" else theta
      length = 1.0 / self.dof
      return length * jnp.stack([jnp.sum(jnp.cos(phi)), jnp.sum(jnp.sin(phi))])
    model, data, site_id = _mjx_model_and_data(self.dof, self.angles, _default_float())
    qpos = self.qpos(theta).astype(data.qpos.dtype)
    data = mjx.kinematics(model, data.replace(qpos=qpos))
    return data.site_xpos[site_id, :2].astype(theta.dtype)

  def reward(self, params: ReacherParams, end_effector: ArrayLike) -> jax.Array:
    """r = −reward_scale·‖p − target‖² (thesis §5.2.1), a scalar."""
    err = jnp.asarray(end_effector) - params.target
    return -params.reward_scale * jnp.sum(err * err)

  def reset(self, params: ReacherParams, key: ArrayLike) -> ReacherState:
    """θ_0 = 0 (plus uniform noise of scale ``params.init_noise``, default 0)."""
    dtype = params.theta_limit.dtype
    noise = jax.random.uniform(key, (self.dof,), dtype, -1.0, 1.0) * params.init_noise
    theta = jnp.clip(noise, -params.theta_limit, params.theta_limit) + 0.0  # no −0.0
    return ReacherState(theta=theta, end_effector=self.end_effector(theta))

  def delta(self, params: ReacherParams, action: ArrayLike) -> jax.Array:
    """Joint increment Δ(a) [n] of discrete action a (zero outside [0, A)).

    ``"single_joint"``: joint-major, stop last. ``"all_joints"``: base-3 digits of a,
    joint 0 most significant.
    """
    action = jnp.asarray(action)
    if self.actions == "all_joints":
      powers = jnp.asarray(_digit_powers(self.dof), action.dtype)
      digits = (action // powers) % 3
      valid = (action >= 0) & (action < 3**self.dof)
      return jnp.where(valid, params.increments[digits], 0.0)
    joint, k = action // 4, action % 4
    inc = jnp.where(action < 4 * self.dof, params.increments[k], 0.0)
    return jnp.where(jnp.arange(self.dof, dtype=action.dtype) == joint, inc, 0.0)

  def step(
    self, params: ReacherParams, state: ReacherState, action: ArrayLike
  ) -> tuple[ReacherState, jax.Array]:
    """θ' = clip(θ + Δ(a), ±theta_limit); r_t = reward at the new end effector.

    Args:
      params: `ReacherParams`.
      state: `ReacherState` with theta [n].
      action: int scalar in [0, A): ``"single_joint"``: 4i + k moves joint i by
        increments[k], 4n = stop; ``"all_joints"``: Σ_i k_i·3^(n−1−i) moves every joint i
        by increments[k_i].

    Returns:
      (next state, r_t []).
    """
    theta = jnp.clip(
      state.theta + self.delta(params, action), -params.theta_limit, params.theta_limit
    )
    p = self.end_effector(theta)
    return ReacherState(theta=theta, end_effector=p), self.reward(params, p)

  def observe(self, params: ReacherParams, state: ReacherState) -> jax.Array:
    """The observation θ [n] (rad)."""
    del params
    return state.theta
