"""Two-joint PAM-driven finger of the Shadow Dexterous Hand (thesis §4.3.1–4.3.3) in MJX.

The task (§4.3.3): move the proximal-interphalangeal joint J_a ("joint 2") and the
metacarpal-phalangeal joint J_b ("joint 3") of one finger to θ_a = 1.5 rad, θ_b = 1.0 rad;
each joint is driven by an antagonistic pair of pneumatic artificial muscles (PAMs) whose
valves inflate, deflate or hold.

Kinematics (transcribed, not measured). The first finger ("ff") of the Shadow hand model
shipped with gymnasium-robotics 1.4.2 (``gymnasium_robotics/envs/assets/hand/robot.xml``
and ``shared.xml``, obtained with ``pip download gymnasium-robotics --no-deps``); that
file numbers the joints one lower than Shadow and the thesis do (its FFJ2 is Shadow's
FFJ3 = MCP flexion, its FFJ1 Shadow's FFJ2 = PIP, its FFJ0 Shadow's FFJ1 = DIP):

  ========================  =========================  ======================================
  quantity                  value                      source in robot.xml / shared.xml
  ========================  =========================  ======================================
  proximal phalanx          0.045 m, capsule r 0.01    ffmiddle pos, C_ffproximal size
  middle phalanx            0.025 m, capsule r 0.00805 ffdistal pos, C_ffmiddle size
  distal phalanx to tip     0.026 m, capsule r 0.00705 S_fftip pos, C_ffdistal size
  J_b (MCP) range           [0, 1.571] rad             FFJ2 range
  J_a (PIP) range           [0, 1.571] rad             FFJ1 range
  masses                    0.014, 0.012, 0.010 kg     inertial of ffproximal/middle/distal
  centres of mass (z)       0.023, 0.011, 0.015 m      (diaginertia 1e-5 kg·m² each)
  joint damping, armature   0.1 N·m·s/rad, 0.001 kg·m² robot0:asset_class joint default
  tendon moment arm J_b     0.01 m                     T_FFJ2u/T_FFJ2d coef
  tendon moment arm J_a     0.00805 m                  T_FFJ1u/T_FFJ1d coef of FFJ1
  timestep                  0.002 s                    manipulate_*.xml <option>
  ========================  =========================  ======================================

Our choices: the DIP joint is welded at 0 (§4.3.2: "The joint 1 of each finger is
disabled since a BioTac tactile sensor ... is attached on"), the abduction joint (their
FFJ3) is left out, the knuckle sits at the world origin with the finger along +z and the
hinges about x (as in robot.xml), gravity is on (−z; its torque, ≤ 0.01 N·m, is small
against the muscles'), no geom collides (contype = conaffinity = 0: the finger touches
nothing in this task), and the joint ``frictionloss`` (0.001 N·m) and limit ``margin``
(0.01) of shared.xml are dropped (the PAM model carries its own friction, (M.4)).
`finger_mjcf` writes the model; `KINEMATICS` holds the numbers and the tests check the
compiled model against them.

Muscles and tendons (thesis eq. 4.7; `envs_mjx.pam` (M.1)–(M.6)). Four fixed tendons, in
the muscle order of the state, ``a_flexor, a_extensor, b_flexor, b_extensor``: the flexor
of joint j has coefficient −r_j on its hinge, the extensor +r_j, so MuJoCo's tendon length
is L_i(q) = J_i·q (J the constant [4, 2] tendon Jacobian of fixed tendons) and flexing
(θ ↑) shortens the flexor. A motor actuator with ``gear = −1`` on each tendon turns its
control into a pulling force: ctrl_i = F_i ≥ 0 (N) gives the joint torque
τ_j = r_j·(F_flexor − F_extensor), eq. (4.7) with the moment arm. Each physics substep:

  ε_i = ε_n,i − (L_i(q) − L_i(q_n))/L_0,i,   ε̇_i = −(J_i·q̇)/L_0,i                 (F.1)
  F_i = mckibben_force(P_i, ε_i, ε̇_i)        (Chou & Hannaford 1996, (M.4))         (F.2)
  (q, q̇) ← mjx.step(model, data with ctrl = F)                                    (F.3)
  P_i ← pressure_step(P_i, c_i, Δt)            ((M.1), exact first-order valve flow)  (F.4)

i.e. forces and valve flow are held over one substep Δt (zero-order hold) and computed
from the state at its start. q_n (``params.neutral_angle``) is the pose at which both
muscles of a joint sit at their neutral contraction ε_n (equal pressures balance there);
by default it is the start pose, so the finger starts at rest. The moment arms r_j live
in the MJCF (they are geometry); ``params.pam.pulley_radius`` is set to the same values
so that `envs_mjx.pam.antagonistic_joint_torque` gives the env's torque (a test), but the
env itself reads the tendons. The muscles are `envs_mjx.pam`'s default muscle
(L_0 = 0.1 m, α_0 = 25°, ε_n = 0.1, k_in = k_out = 2 /s; chosen by us, not measured).

State, actions, reward (thesis §4.3.3):
  - s = [θ_a, θ̇_a, P_a1, P_a2, θ_b, θ̇_b, P_b1, P_b2] (8-D). `observe` returns it in rad,
    rad/s and kPa (absolute); `FingerState` keeps P in Pa.
  - 3^4 = 81 actions. Action a = Σ_i k_i·3^(3−i) over the valves i = (a1, a2, b1, b2)
    (valve a1 the most significant base-3 digit, the order of
    ``itertools.product(range(3), repeat=4)``); valve command c_i = k_i − 1: −1 deflate,
    0 hold, +1 inflate. Action 40 holds every valve. Indices outside [0, 81) hold every
    valve (documented clamp). ``spec.action_table`` [81, 4] holds c ∈ {−1, 0, 1}^4, so
    `dpp_jax.features.default_grid` gives 3 action centres per valve.
  - One step lasts ``control_period`` = 0.25 s of simulated time (§4.3.3: "each action
    operates for 0.25 s"): ``control_period / timestep`` = 125 substeps (F.1)–(F.4) in a
    `lax.scan`, the valves commanded for the first ``action_time`` (default 0.25 s, the
    whole step) and held after. (§4.3.3 also says "the control loop runs at 1.25 Hz";
    ``Finger(control_period=0.8)`` reads that as 0.25 s of valve action per 0.8 s.)
  - Start: θ_a = 0, θ_b = 0.6 rad, θ̇ = 0, every P = 200 kPa (the thesis gives no start
    pressure; 200 kPa is mid-range). Reward after the move,
    r = −1000·((θ_a − 1.5)² + (θ_b − 1.0)²); horizon J = 50 (5×50 samples per
    iteration); the greedy test rollout succeeds when its last reward > −100
    (``test_metric = "last"``; the thesis writes ≥ −100, `dpp_jax.train` tests >).

Scaling for kernels and RBF grids (``spec.obs_scale``, ``obs_low``/``obs_high``): every
dimension's bounds map onto a span of π/2, the joints' range in radians, so a grid of 3
centres per dimension has the same spacing π/4 on each and one RBF width (thesis
ξ = 0.5) means the same everywhere: θ ∈ [0, π/2] rad (scale 1), θ̇ ∈ [−5, 5] rad/s
(scale 20/π ≈ 6.37, wider than the velocities uniformly random actions reach:
docs/results/hand.md, ``scripts/bench/bench_finger.py --velocity-stats``),
P ∈ [100, 300] kPa (scale 400/π ≈ 127 kPa). Observations are not clipped to these
bounds (they only place the grid).

Input checks and clamps: `check_params` (host side, called by `reset` when the params
are concrete) raises ValueError on muscle constants outside their ranges
(`envs_mjx.pam.check_pam_params`), start pressures outside [P_min, P_max], angles outside
the joint ranges, negative damping or non-positive armature. Inside `step` (traced, no
raise possible): pressures are clipped into [P_min, P_max] before use, valve rates are
used as max(k, 0), and invalid action indices hold every valve. Joint angles are kept in
range by the MJCF joint limits (soft constraints: under random actions θ went up to
0.036 rad past a limit).

Params (`FingerParams`, a pytree, vmappable): the muscle constants (leaves [4], muscle
order), neutral pose, start state, target, reward scale, and the joints' damping and
armature, which replace the MJCF's in the `mjx.Model` at each step (so they can be swept
or randomised). Static (constructor): timestep, control period, action time.

Call the methods under `jax.jit` (eager calls dispatch hundreds of small ops; a step's
compile time is in docs/results/hand.md). Dtypes: float32 by default, float64 under
``jax_enable_x64`` (the MJX model is built per dtype and cached).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax.typing import ArrayLike
from mujoco import mjx

from dpp_jax.env import EnvSpec
from envs_mjx import pam, recipes
from envs_mjx._checks import check_init_pressure, check_signs, default_float, is_concrete
from envs_mjx._pam_hand import (
  PAMHandEnv, half_pi_spec, mjx_step, muscle_params, put_mjx, step_times, tendon_muscle_forces, valve_schedule,
  valve_step)

# --- the Shadow hand first finger, transcribed (module docstring) ----------------------

KINEMATICS = dict(
  proximal_length=0.045,  # m, J_b (MCP) → J_a (PIP)
  middle_length=0.025,  # m, J_a (PIP) → welded DIP
  distal_length=0.026,  # m, DIP → fingertip site
  proximal_radius=0.01,
  middle_radius=0.00805,
  distal_radius=0.00705,
  distal_capsule_half_length=0.012,  # centred at z = 0.012 in the distal body
  masses=(0.014, 0.012, 0.010),  # kg: proximal, middle, distal
  com=(0.023, 0.011, 0.015),  # m along the link
  diag_inertia=1e-5,  # kg·m²
  joint_range=(0.0, 1.571),  # rad, both joints
  damping=0.1,  # N·m·s/rad
  armature=0.001,  # kg·m²
  moment_arm_a=0.00805,  # m, PIP tendons
  moment_arm_b=0.01,  # m, MCP tendons
  timestep=0.002,  # s
)
JOINT_NAMES = ("J_a", "J_b")  # state order; the MJCF chain has J_b first (qpos[0])
QPOS_INDEX = (1, 0)  # qpos index of (θ_a, θ_b)
MUSCLE_NAMES = ("a_flexor", "a_extensor", "b_flexor", "b_extensor")
TIP_SITE = "fingertip"

NUM_VALVES = 4
NUM_ACTIONS = 3**NUM_VALVES  # 81
HOLD_ACTION = (NUM_ACTIONS - 1) // 2  # 40: every valve holds
TARGET = (1.5, 1.0)  # rad, (θ_a, θ_b)
INIT_THETA = (0.0, 0.6)  # rad
INIT_PRESSURE = 200e3  # Pa, every muscle
REWARD_SCALE = 1000.0
HORIZON = 50
SUCCESS_THRESHOLD = -100.0
CONTROL_PERIOD = 0.25  # s
VELOCITY_BOUND = 5.0  # rad/s, obs_low/obs_high of θ̇ (module docstring)
KPA = 1e3


class FingerParams(NamedTuple):
  """Physical constants and task settings (a pytree; vmap over it with ``in_axes``).

  Attributes:
    pam: `envs_mjx.pam.PAMParams` with leaves [4], one per muscle (a1, a2, b1, b2).
    neutral_angle: [2] (θ_a, θ_b) rad where both muscles of a joint sit at ε_n.
    init_theta: [2] start angles (rad).
    init_pressure: [4] start pressures (Pa).
    target: [2] target angles (rad).
    reward_scale: [] r = −reward_scale·‖θ − target‖².
    damping: [2] joint damping (N·m·s/rad) of (J_a, J_b); replaces the MJCF's.
    armature: [2] joint armature (kg·m²) of (J_a, J_b); replaces the MJCF's.
  """

  pam: pam.PAMParams
  neutral_angle: jax.Array
  init_theta: jax.Array
  init_pressure: jax.Array
  target: jax.Array
  reward_scale: jax.Array
  damping: jax.Array
  armature: jax.Array


class FingerState(NamedTuple):
  """State of one finger.

  Attributes:
    theta: [2] (θ_a, θ_b) joint angles (rad).
    theta_dot: [2] (θ̇_a, θ̇_b) (rad/s).
    pressure: [4] (P_a1, P_a2, P_b1, P_b2) absolute muscle pressures (Pa).
    qacc_warmstart: [2] MuJoCo's solver warm start (qpos order), carried between steps
      as `mujoco.mj_step` carries it.
  """

  theta: jax.Array
  theta_dot: jax.Array
  pressure: jax.Array
  qacc_warmstart: jax.Array


class SubstepTrace(NamedTuple):
  """Per-substep record of `Finger.simulate` (each [K, ...]).

  Attributes:
    theta, theta_dot: [K, 2] after the substep.
    pressure: [K, 4] after the substep.
    force: [K, 4] the muscle forces (N) applied during the substep (the ctrl of (F.3)).
  """

  theta: jax.Array
  theta_dot: jax.Array
  pressure: jax.Array
  force: jax.Array


# --- the MJCF --------------------------------------------------------------------------


def finger_mjcf(*, timestep: float = KINEMATICS["timestep"]) -> str:
  """MJCF of the two-joint finger (module docstring), hinge J_b at the world origin.

  Bodies ``proximal`` (hinge ``J_b``), ``middle`` (hinge ``J_a``), ``distal`` (welded),
  the site ``fingertip``; fixed tendons and tendon motors ``a_flexor, a_extensor,
  b_flexor, b_extensor`` (gear −1: ctrl is the muscle's pulling force in N).
  """
  k = KINEMATICS
  lo, hi = k["joint_range"]
  m_p, m_m, m_d = k["masses"]
  c_p, c_m, c_d = k["com"]
  inertia = " ".join([repr(k["diag_inertia"])] * 3)
  r_a, r_b = k["moment_arm_a"], k["moment_arm_b"]
  return f"""<mujoco model="shadow-finger-pam">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep!r}" jacobian="sparse"/>
  <default>
    <joint type="hinge" axis="1 0 0" limited="true" range="{lo!r} {hi!r}"
           damping="{k['damping']!r}" armature="{k['armature']!r}"/>
    <geom type="capsule" contype="0" conaffinity="0" rgba="0.8 0.6 0.5 1"/>
    <motor gear="-1"/>
  </default>
  <worldbody>
    <body name="proximal">
      <inertial pos="0 0 {c_p!r}" mass="{m_p!r}" diaginertia="{inertia}"/>
      <joint name="J_b"/>
      <geom name="proximal" fromto="0 0 0 0 0 {k['proximal_length']!r}" size="{k['proximal_radius']!r}"/>
      <body name="middle" pos="0 0 {k['proximal_length']!r}">
        <inertial pos="0 0 {c_m!r}" mass="{m_m!r}" diaginertia="{inertia}"/>
        <joint name="J_a"/>
        <geom name="middle" fromto="0 0 0 0 0 {k['middle_length']!r}" size="{k['middle_radius']!r}"/>
        <body name="distal" pos="0 0 {k['middle_length']!r}">
          <inertial pos="0 0 {c_d!r}" mass="{m_d!r}" diaginertia="{inertia}"/>
          <geom name="distal" pos="0 0 {k['distal_capsule_half_length']!r}"
                size="{k['distal_radius']!r} {k['distal_capsule_half_length']!r}"/>
          <site name="{TIP_SITE}" pos="0 0 {k['distal_length']!r}" size="0.004"/>
        </body>
      </body>
    </body>
  </worldbody>
  <tendon>
    <fixed name="a_flexor"><joint joint="J_a" coef="{-r_a!r}"/></fixed>
    <fixed name="a_extensor"><joint joint="J_a" coef="{r_a!r}"/></fixed>
    <fixed name="b_flexor"><joint joint="J_b" coef="{-r_b!r}"/></fixed>
    <fixed name="b_extensor"><joint joint="J_b" coef="{r_b!r}"/></fixed>
  </tendon>
  <actuator>
    <motor name="a_flexor" tendon="a_flexor"/>
    <motor name="a_extensor" tendon="a_extensor"/>
    <motor name="b_flexor" tendon="b_flexor"/>
    <motor name="b_extensor" tendon="b_extensor"/>
  </actuator>
</mujoco>
"""


@functools.lru_cache(maxsize=None)
def _mj_model(timestep: float) -> mujoco.MjModel:
  return mujoco.MjModel.from_xml_string(finger_mjcf(timestep=timestep))


def tendon_jacobian(m: mujoco.MjModel) -> np.ndarray:
  """[4, 2] ∂L/∂q of the fixed tendons (qpos order), from MuJoCo C at q = 0."""
  d = mujoco.MjData(m)
  mujoco.mj_forward(m, d)
  values = np.asarray(d.ten_J, np.float64)
  if values.size == m.ntendon * m.nv:  # dense storage
    return values.reshape(m.ntendon, m.nv).copy()
  jac = np.zeros((m.ntendon, m.nv))  # sparse rows (mujoco ≥ 3.5: pattern in the model)
  for i in range(m.ntendon):
    adr, nnz = m.ten_J_rowadr[i], m.ten_J_rownnz[i]
    jac[i, m.ten_J_colind[adr:adr + nnz]] = values[adr:adr + nnz]
  return jac


@functools.lru_cache(maxsize=None)
def _mjx_model_and_data(timestep: float, dtype: np.dtype):
  """(mjx.Model, mjx.Data at q = 0, tendon Jacobian [4, 2] as NumPy), built eagerly once."""
  m = _mj_model(timestep)
  return (*put_mjx(m, dtype), tendon_jacobian(m))


# --- actions ---------------------------------------------------------------------------


def _digit_powers() -> np.ndarray:
  return 3 ** np.arange(NUM_VALVES - 1, -1, -1, dtype=np.int64)  # (27, 9, 3, 1)


def action_table() -> np.ndarray:
  """[81, 4] valve commands c ∈ {−1, 0, 1} of each action (module docstring)."""
  digits = (np.arange(NUM_ACTIONS)[:, None] // _digit_powers()[None, :]) % 3
  return (digits - 1).astype(np.float64)


def valve_commands(action: ArrayLike) -> jax.Array:
  """int32 [4] commands (a1, a2, b1, b2) ∈ {−1, 0, 1} of action a; all 0 outside [0, 81)."""
  action = jnp.asarray(action, jnp.int32)
  digits = (action // jnp.asarray(_digit_powers(), jnp.int32)) % 3
  valid = (action >= 0) & (action < NUM_ACTIONS)
  return jnp.where(valid, digits - 1, 0).astype(jnp.int32)


@dataclasses.dataclass(frozen=True)
class Finger(PAMHandEnv):
  """The two-joint PAM finger reaching task of thesis §4.3.3 (see the module docstring).

  Args:
    timestep: physics substep Δt (s); default 0.002 (the Shadow hand model's).
    control_period: simulated time of one env step (s), a multiple of `timestep`;
      default 0.25.
    action_time: how long the valves follow the action within a step (s), a multiple of
      `timestep`, ≤ `control_period`; default: `control_period`. They hold after.

  Raises:
    ValueError: a time that is not finite, positive and a whole number of timesteps, or
      ``action_time > control_period``.
  """

  _build_mj_model = staticmethod(_mj_model)  # for `mj_model`; no annotation: not a field
  timestep: float = KINEMATICS["timestep"]
  control_period: float = CONTROL_PERIOD
  action_time: float | None = None
  spec: EnvSpec = dataclasses.field(init=False, compare=False, repr=False)

  def __post_init__(self):
    for name, value in step_times(self.timestep, self.control_period, self.action_time).items():
      object.__setattr__(self, name, value)  # frozen: the validated floats replace the inputs
    lo = np.array([0.0, -VELOCITY_BOUND, 100.0, 100.0] * 2)
    hi = np.array([math.pi / 2, VELOCITY_BOUND, 300.0, 300.0] * 2)
    spec = half_pi_spec(lo, hi, name="finger", action_table=action_table(), horizon=HORIZON,
                        success_threshold=SUCCESS_THRESHOLD, test_metric="last")
    object.__setattr__(self, "spec", spec)

  # Params -------------------------------------------------------------------------------

  recipe_names = recipes.NAMES

  def recipe(self, name: str = recipes.RECOMMENDED):
    """The settings that learn the finger's reaching (`envs_mjx.recipes.finger`, §4.3.3)."""
    return recipes.finger(name)

  def default_params(self) -> FingerParams:
    """The defaults of the module docstring, in jax's default float dtype."""
    dtype = default_float()
    k = KINEMATICS
    arms = (k["moment_arm_a"], k["moment_arm_a"], k["moment_arm_b"], k["moment_arm_b"])
    arr = functools.partial(jnp.asarray, dtype=dtype)
    return FingerParams(
      pam=muscle_params(arms, dtype),
      neutral_angle=arr(INIT_THETA),
      init_theta=arr(INIT_THETA),
      init_pressure=jnp.full((NUM_VALVES,), INIT_PRESSURE, dtype),
      target=arr(TARGET),
      reward_scale=arr(REWARD_SCALE),
      damping=arr((k["damping"], k["damping"])),
      armature=arr((k["armature"], k["armature"])),
    )

  def check_params(self, params: FingerParams) -> FingerParams:
    """Validates concrete params on the host; returns them unchanged.

    Raises:
      ValueError: naming the first constant outside its allowed range.
    """
    pam.check_pam_params(params.pam)
    check_init_pressure(params.pam, params.init_pressure, NUM_VALVES)
    lo, hi = KINEMATICS["joint_range"]
    for name in ("init_theta", "neutral_angle", "target"):
      v = np.asarray(getattr(params, name), np.float64)
      if v.shape[-1:] != (2,) or not np.all(np.isfinite(v) & (v >= lo) & (v <= hi)):
        raise ValueError(f"{name} must be [2] within the joint range [{lo}, {hi}] rad, got {v}")
    check_signs(params, positive=("armature",), nonnegative=("damping", "reward_scale"))
    return params

  # Physics ------------------------------------------------------------------------------

  def _model_and_template(self, params: FingerParams):
    model, data, jac = _mjx_model_and_data(self.timestep, default_float())
    idx = np.asarray(QPOS_INDEX)
    order = np.argsort(idx)  # dof order → (a, b) index
    dtype = model.dof_damping.dtype
    model = model.replace(
      dof_damping=jnp.asarray(params.damping, dtype)[order],
      dof_armature=jnp.asarray(params.armature, dtype)[order],
    )
    return model, data, jnp.asarray(jac, dtype)

  def _qpos(self, theta_ab: jax.Array) -> jax.Array:
    return theta_ab[np.argsort(np.asarray(QPOS_INDEX))]

  def _theta(self, q: jax.Array) -> jax.Array:
    return q[np.asarray(QPOS_INDEX)]

  def muscle_forces(
    self, params: FingerParams, theta: ArrayLike, theta_dot: ArrayLike, pressure: ArrayLike
  ) -> jax.Array:
    """F [4] (N) of the muscles at (θ, θ̇) [2] and P [4] (Pa): (F.1)–(F.2)."""
    _, _, jac = _mjx_model_and_data(self.timestep, default_float())
    dtype = params.init_theta.dtype
    jac = jnp.asarray(jac, dtype)
    q = self._qpos(jnp.asarray(theta, dtype))
    qd = self._qpos(jnp.asarray(theta_dot, dtype))
    qn = self._qpos(jnp.asarray(params.neutral_angle, dtype))
    return tendon_muscle_forces(params.pam, jac, q, qd, qn, jnp.asarray(pressure, dtype))

  def _substep(self, params, model, carry, command):
    """One substep (F.1)–(F.4) on carry = (mjx.Data, P [4]); valve rates used as max(k, 0)."""
    data, pressure = carry
    force = self.muscle_forces(params, self._theta(data.qpos), self._theta(data.qvel), pressure)
    new = mjx_step(model, data, force)
    return (new, valve_step(params.pam, pressure, command, self.timestep)), force

  def simulate(
    self, params: FingerParams, state: FingerState, commands: ArrayLike
  ) -> tuple[FingerState, SubstepTrace]:
    """Runs K substeps (F.1)–(F.4) with per-substep valve commands [K, 4] ∈ {−1, 0, 1}.

    `step` is this with its action's commands for `valve_substeps` substeps, then holds.

    Returns:
      (state after K substeps, `SubstepTrace` [K, ...]).
    """
    model, template, _ = self._model_and_template(params)
    dtype = template.qpos.dtype
    m = params.pam
    data = template.replace(
      qpos=self._qpos(jnp.asarray(state.theta, dtype)),
      qvel=self._qpos(jnp.asarray(state.theta_dot, dtype)),
      qacc_warmstart=jnp.asarray(state.qacc_warmstart, dtype),
    )
    pressure = jnp.clip(jnp.asarray(state.pressure, dtype), m.min_pressure, m.max_pressure)

    def body(carry, command):
      (data, p), force = self._substep(params, model, carry, command)
      out = SubstepTrace(self._theta(data.qpos), self._theta(data.qvel), p, force)
      return (data, p), out

    commands = jnp.asarray(commands, jnp.int32)
    (data, pressure), trace = jax.lax.scan(body, (data, pressure), commands)
    new_state = FingerState(
      theta=self._theta(data.qpos),
      theta_dot=self._theta(data.qvel),
      pressure=pressure,
      qacc_warmstart=data.qacc_warmstart,
    )
    return new_state, trace

  # Env protocol -------------------------------------------------------------------------

  def reset(self, params: FingerParams, key: ArrayLike) -> FingerState:
    """The start state (deterministic; `key` is unused). Checks concrete params."""
    del key
    if is_concrete(params):
      self.check_params(params)
    dtype = params.init_theta.dtype
    return FingerState(
      theta=jnp.asarray(params.init_theta, dtype) + 0.0,
      theta_dot=jnp.zeros((2,), dtype),
      pressure=jnp.asarray(params.init_pressure, dtype),
      qacc_warmstart=jnp.zeros((2,), dtype),
    )

  def reward(self, params: FingerParams, theta: ArrayLike) -> jax.Array:
    """r = −reward_scale·Σ_j (θ_j − target_j)² (thesis §4.3.3), a scalar."""
    err = jnp.asarray(theta) - params.target
    return -params.reward_scale * jnp.sum(err * err)

  def step(
    self, params: FingerParams, state: FingerState, action: ArrayLike
  ) -> tuple[FingerState, jax.Array]:
    """One 0.25 s action: `substeps` substeps (F.1)–(F.4); r_t at the new state.

    Args:
      params: `FingerParams`.
      state: `FingerState`.
      action: int scalar in [0, 81) (module docstring); others hold every valve.

    Returns:
      (next state, r_t []).
    """
    commands = valve_schedule(valve_commands(action), self.substeps, self.valve_substeps)
    new_state, _ = self.simulate(params, state, commands)
    return new_state, self.reward(params, new_state.theta)

  def observe(self, params: FingerParams, state: FingerState) -> jax.Array:
    """[8] = [θ_a, θ̇_a, P_a1, P_a2, θ_b, θ̇_b, P_b1, P_b2] in rad, rad/s, kPa."""
    del params
    p = state.pressure / KPA
    return jnp.stack([state.theta[0], state.theta_dot[0], p[0], p[1],
                      state.theta[1], state.theta_dot[1], p[2], p[3]])

  def fingertip(self, state: FingerState) -> jax.Array:
    """[3] fingertip site position (m), by `mjx.kinematics` (for plots)."""
    model, data, _ = _mjx_model_and_data(self.timestep, default_float())
    site = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_SITE, TIP_SITE)
    data = mjx.kinematics(model, data.replace(qpos=self._qpos(state.theta.astype(data.qpos.dtype))))
    return data.site_xpos[site]
