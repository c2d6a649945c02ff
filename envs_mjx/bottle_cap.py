"""Two PAM-driven Shadow hand fingers unscrewing a bottle cap (thesis §5.3.1) in MJX.

The task (§5.3.1): two fingers of the Shadow hand, three joints each, every joint driven by
an antagonistic pair of pneumatic artificial muscles (PAMs), turn a bottle cap; a BioTac
at each fingertip reports pressure in four zones (up, down, left, right) normalised to
[0, 1]; per finger 3 × [θ, θ̇, P_1, P_2] + 4 touch = 16 dimensions, 32 for both (24
without touch, "KDPP successfully learned ... both the 24 dimensional state (without
tactile sensing) and 32 dimensional state"); 625 actions that "limit one joint in each
finger to inflate/deflate at each time step"; "The control loop runs at 1.25Hz while each
action operates for 0.25 seconds"; the fingers start "close to the bottle cap"; a high
reward when the cap unscrews, the test reward being the marker's vertical travel in the
Kinect's image ("R_test = (Y_start − Y_end)", success "R_test ≥ 18, when the cap has
rotated more than 120°").

Fingers (our choice). Two copies of the first-finger ("ff") chain of the Shadow hand of
gymnasium-robotics 1.4.2 (``hand/robot.xml``, ``shared.xml``; the numbers of
`envs_mjx.finger.KINEMATICS`), mounted facing each other across the cap, the second one
mirrored (rotated 180° about the cap axis). The real hand's second finger of the thesis
(Fig. 5.9) is not specified; the Shadow thumb has five joints of other ranges, so an
opposing copy of the first finger is the simplest two-finger grasp with "three joints"
per finger. Per finger, proximal to distal (the state order):

  ==========  ===================  ================  =========================================
  joint       Shadow name (ours)   range (rad)       tendon moment arm (m), robot.xml/shared
  ==========  ===================  ================  =========================================
  abduction   FFJ4 (their FFJ3)    [−0.349, 0.349]   0.01   (T_FFJ3r/l), body mass 0.008 kg
  MCP         FFJ3 (their FFJ2)    [0, 1.571]        0.01   (T_FFJ2u/d)
  PIP         FFJ2 (their FFJ1)    [0, 1.571]        0.00805 (T_FFJ1u/d)
  ==========  ===================  ================  =========================================

The DIP joint is welded at 0 (§4.3.2: the BioTac sits there). Links, masses, damping,
armature and timestep are the finger's (see `envs_mjx.finger`). Geometry (world frame,
z up, cap axis = z axis): the knuckle frame of finger f is rotated so that at the start
pose the distal phalanx points straight down (−z) with its pad (the distal frame's −y
side) facing the cap axis, and placed so that the pad centre (distal z = 0.018, the
centre of Shadow's ``Tch_fftip`` touch site) is ``START_GAP`` = 2 mm from the cap's side at
the cap's mid-height: finger 0 on the +x side, finger 1 on the −x side. Flexing MCP or
PIP presses the pad on the cap; positive abduction moves finger 0's pad towards +y and
finger 1's towards −y, both counter-clockwise seen from above.

Cap and contacts. The cap is a cylinder (radius 15 mm, half-height 10 mm, 20 g) on a hinge
about +z with damping 0.005 N·m·s/rad and dry friction (``frictionloss``) 0.02 N·m
(``params.cap_damping``, ``params.cap_frictionloss``; our choices, no screw coupling: the
cap turns without rising). The only colliding geoms are the cap and the two distal
capsules (Shadow's ``C_ffdistal``: radius 7.05 mm, half-length 12 mm, condim 3 here,
friction 1): capsule–cylinder, a pair MJX supports (see docs/reference/design_notes.md). No other finger geom
collides. Unscrewing is counter-clockwise seen from above ("lefty-loosey"), i.e. a
positive hinge angle φ about +z.

Touch (four zones per fingertip). MuJoCo touch sensors on four box sites in the distal
frame that split Shadow's touch site (box half-size 0.009 × 0.004 × 0.013 m at
(0, −0.004, 0.018)) into halves: ``up`` the proximal half (distal z ≤ 0.018 + 1 mm, world
up at the start pose), ``down`` the distal half (z ≥ 0.018 − 1 mm), ``left`` x ≥ −1 mm (the
side that positive abduction moves forward, i.e. towards the unscrewing direction) and
``right`` x ≤ 1 mm. Up/down and left/right overlap by 2 mm, so a contact at the pad
centre counts in all four zones and every pad contact in at least one up/down and one
left/right zone. A touch sensor sums the normal forces (N) of the contacts of its body
whose outward normal ray from the contact point hits its site (MuJoCo's rule; MJX
implements it). The observation is T_z = tanh(f_z / ``params.touch_scale``) ∈ [0, 1) with
touch_scale = 1 N by default (0 when not touching). f_z is the sensor of the last physics
substep of the step (computed by mjx.step at that substep's start, 2 ms before the end).

Muscles and tendons: as `envs_mjx.finger` (F.1)–(F.4), with 12 fixed tendons and motors
(gear −1, ctrl = pulling force), muscle order (finger, joint, muscle) flattened:
index 6f + 2j + k, k = 0 the muscle that raises θ_j (the flexor; for abduction the one
that abducts positively), k = 1 the one that lowers it. q_n = ``params.neutral_angle``
(default the start pose). Muscle constants: `envs_mjx.pam`'s default muscle, with the
pulley radii set to the moment arms.

State, observation, actions, reward:
  - `BottleCapState`: θ, θ̇ [6] in qpos order (finger-major, joints abduction, MCP, PIP),
    P [12] (Pa), the cap angle φ (rad, cumulative) and rate, raw touch forces [2, 4] (N,
    zones up, down, left, right), the solver warm start and ``done``.
  - `observe` (32-D, ``touch=True``): for finger f = 0, 1: [θ, θ̇, P_1, P_2] of its three
    joints (rad, rad/s, kPa absolute), then [T_up, T_down, T_left, T_right]. With
    ``touch=False`` (24-D) the touch values are left out.
  - 625 actions a = 25·o_0 + o_1, o_f ∈ [0, 25) the option of finger f (finger 0 the
    most significant). Option o < 24: joint j = o // 8 (0 abduction, 1 MCP, 2 PIP) gets
    valve commands (c_1, c_2) = the (o mod 8)-th pair of itertools.product((−1, 0, 1),
    repeat=2) with (0, 0) left out, i.e. (−1,−1), (−1,0), (−1,1), (0,−1), (0,1), (1,−1),
    (1,0), (1,1); the other valves of the finger hold. Option 24 holds every valve of the
    finger, so action 624 holds all. c = +1 inflates, −1 deflates, 0 holds. Indices
    outside [0, 625) hold every valve (documented clamp). ``spec.action_table`` [625, 12]
    holds the commands in muscle order.
  - One step (one decision) = ``control_period`` of ``timestep`` (2 ms) substeps, the
    valves following the action for its first ``action_time`` and holding (command 0,
    "holding the current pressure", one of the thesis's three valve actions) for the rest.
    Default 0.25 s / 0.25 s: a decision every 0.25 s, the valves acting throughout (125
    substeps). The thesis's loop (``BottleCap(**THESIS_TIMING)``): a decision every 0.8 s
    (1.25 Hz), the valves acting 0.25 s of it (125 substeps) and holding for 0.55 s (275
    substeps). Hold is our reading of the remaining 0.55 s: the text states what an action
    does for 0.25 s and no other valve command, and a closed valve is the one state of the
    three that commands nothing; the fingers and the cap keep moving under the held
    pressures.
  - Reward r_t = reward_scale·(φ_{t+1} − φ_t): the cap's rotation in the unscrewing
    direction during the step (negative if the cap turns back). reward_scale = 1 (the
    default): radians. ``reward_scale = IMAGE_UNITS_PER_RADIAN`` = 18 / (2π/3) = 27/π ≈
    8.594 per rad: the thesis's image units, read off its success criterion (18 units of
    marker travel ↔ 120° of rotation, so one unit ≈ 6.67°). This is a reading, not a
    stated calibration: the text gives that one pair of values, and the conversion assumes
    the marker's travel proportional to the rotation. The scale matters to learning through
    the exploration temperature: the exploration softmax's logits are η_explore·Ψ and Ψ
    grows with the rewards, so at the thesis's η = η_explore = 0.01 rewards in radians
    (8.6× smaller) explore nearly uniformly.
    Once φ − φ_0 ≥ ``params.success_angle`` (120° = 2π/3 rad) the episode stops: ``done``
    turns on and later steps return the state unchanged and r = 0. The spec's test metric
    is the sum of the rewards (the total rotation in reward units); success_threshold =
    reward_scale·(2π/3 − 1e-6), i.e. 120° in the constructor's units (≈ 18 in image units).
    Horizon J = 50 (§5.3.1: 10 × 50 samples per iteration), i.e. 12.5 s of simulated time
    per rollout by default and 40 s at the thesis's timing.
  - Start: abduction 0, MCP 0.5 rad, PIP 0.7 rad on both fingers, θ̇ = 0, P = 200 kPa,
    φ = 0 (deterministic; `key` unused).

Scaling (``spec.obs_scale``, ``obs_low``/``obs_high``): like `envs_mjx.finger`, every
dimension's bounds span π/2 after scaling: abduction [−0.349, 0.349], MCP/PIP [0, π/2],
θ̇ [−5, 5] rad/s, P [100, 300] kPa, touch [0, 1].

Input checks: `check_params` (host side, by `reset` when params are concrete) raises
ValueError on bad muscle constants, start pressures outside [P_min, P_max], angles
outside the joint ranges, negative damping/frictionloss, non-positive armature,
touch_scale, reward_scale or success_angle. The constructor raises ValueError (before any
compilation) on a non-bool ``touch``, on times that are not finite, positive whole
numbers of timesteps (``control_period`` > 0, 0 < ``action_time`` ≤ ``control_period``;
a period that is not a whole number of physics steps is refused rather than rounded,
since the rounding would change the decision rate silently) and on a ``reward_scale``
that is not a finite number > 0. In `step` (traced) pressures are clipped into [P_min, P_max] and
invalid actions hold every valve.

Dtypes: float32 by default, float64 under ``jax_enable_x64``. Call under `jax.jit`.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax.typing import ArrayLike

from dpp_jax.env import EnvSpec
from envs_mjx import pam, recipes
from envs_mjx._checks import check_init_pressure, check_signs, default_float, is_concrete
from envs_mjx._pam_hand import (
  PAMHandEnv, half_pi_spec, mjx_step, muscle_params, put_mjx, step_times, tendon_muscle_forces, valve_schedule,
  valve_step)
from envs_mjx.finger import KINEMATICS, tendon_jacobian

NUM_FINGERS = 2
JOINTS = ("abduction", "mcp", "pip")
NUM_JOINTS = NUM_FINGERS * len(JOINTS)  # 6 finger hinges; qpos[6] is the cap
NUM_MUSCLES = 2 * NUM_JOINTS  # 12
ZONES = ("up", "down", "left", "right")
ABDUCTION_RANGE = (-0.349, 0.349)  # rad, robot.xml FFJ3
ABDUCTION_MOMENT_ARM = 0.01  # m, shared.xml T_FFJ3r/l coef
KNUCKLE_MASS = 0.008  # kg, robot.xml ffknuckle inertial
PAD_Z = 0.018  # m, distal frame: centre of Shadow's Tch_fftip site
PAD_HALF = (0.009, 0.004, 0.013)  # Tch_fftip box half-sizes
PAD_Y = -0.004
ZONE_OVERLAP = 0.001  # m, each half reaches this far past the pad centre
CAP = dict(radius=0.015, half_height=0.01, mass=0.02, damping=0.005, frictionloss=0.02,
           armature=1e-5, friction=1.0)
START_GAP = 0.002  # m, pad surface to cap side at the start pose
INIT_THETA = (0.0, 0.5, 0.7)  # rad per finger (abduction, MCP, PIP)
INIT_PRESSURE = 200e3  # Pa
OPTIONS = 25  # per finger: 3 joints × 8 valve pairs + hold
HOLD_OPTION = 24
NUM_ACTIONS = OPTIONS**NUM_FINGERS  # 625
HOLD_ACTION = NUM_ACTIONS - 1
SUCCESS_ANGLE = 2.0 * math.pi / 3.0  # rad, 120°
HORIZON = 50
CONTROL_PERIOD = 0.25
# §5.3.1: "The control loop runs at 1.25Hz while each action operates for 0.25 seconds".
THESIS_CONTROL_PERIOD = 0.8
THESIS_ACTION_TIME = 0.25
THESIS_TIMING = dict(control_period=THESIS_CONTROL_PERIOD, action_time=THESIS_ACTION_TIME)
# §5.3.1: "R_test ≥ 18, when the cap has rotated more than 120°": image units per radian
# (our reading, module docstring).
THESIS_SUCCESS_REWARD = 18.0
IMAGE_UNITS_PER_RADIAN = THESIS_SUCCESS_REWARD / SUCCESS_ANGLE
SUCCESS_TOLERANCE = 1e-6  # rad: a rotation of exactly 120° counts as a success
VELOCITY_BOUND = 5.0
TOUCH_SCALE = 1.0  # N
KPA = 1e3
CAP_QPOS = NUM_JOINTS  # 6


class BottleCapParams(NamedTuple):
  """Physical constants and task settings (a pytree).

  Attributes:
    pam: `envs_mjx.pam.PAMParams`, leaves [12] in muscle order (module docstring).
    neutral_angle: [6] joint angles (rad, qpos order) where both muscles sit at ε_n.
    init_theta: [6] start angles (rad).
    init_pressure: [12] start pressures (Pa).
    damping: [6] finger joint damping (N·m·s/rad). armature: [6] (kg·m²).
    cap_damping: [] cap hinge damping (N·m·s/rad). cap_frictionloss: [] dry friction (N·m).
    touch_scale: [] T = tanh(f / touch_scale), f in N.
    reward_scale: [] r = reward_scale·Δφ (default the constructor's ``reward_scale``; the
      spec's success threshold is in the constructor's units, so a value other than it
      rescales the rewards but not the threshold).
    success_angle: [] total rotation (rad) at which the episode stops.
  """

  pam: pam.PAMParams
  neutral_angle: jax.Array
  init_theta: jax.Array
  init_pressure: jax.Array
  damping: jax.Array
  armature: jax.Array
  cap_damping: jax.Array
  cap_frictionloss: jax.Array
  touch_scale: jax.Array
  reward_scale: jax.Array
  success_angle: jax.Array


class BottleCapState(NamedTuple):
  """State of the two fingers and the cap.

  Attributes:
    theta, theta_dot: [6] finger joint angles (rad), rates (rad/s), qpos order.
    pressure: [12] muscle pressures (Pa), muscle order.
    cap_angle: [] φ (rad), positive = unscrewing. cap_velocity: [] φ̇ (rad/s).
    touch: [2, 4] raw zone forces (N) of (finger, zone up/down/left/right).
    qacc_warmstart: [7] solver warm start.
    start_angle: [] φ at reset (the total rotation is cap_angle − start_angle).
    done: [] bool, the total rotation reached success_angle.
  """

  theta: jax.Array
  theta_dot: jax.Array
  pressure: jax.Array
  cap_angle: jax.Array
  cap_velocity: jax.Array
  touch: jax.Array
  qacc_warmstart: jax.Array
  start_angle: jax.Array
  done: jax.Array


# --- the MJCF ----------------------------------------------------------------------------


def _pad_offset(theta) -> tuple[float, float]:
  """(h, v): the pad centre in the knuckle frame is (0, −h, v) at abduction 0."""
  k = KINEMATICS
  _, mcp, pip = theta
  l2 = k["middle_length"] + PAD_Z
  beta = mcp + pip
  h = k["proximal_length"] * math.sin(mcp) + l2 * math.sin(beta)
  v = k["proximal_length"] * math.cos(mcp) + l2 * math.cos(beta)
  return h, v


def _finger_xml(f: int, start_theta) -> str:
  k = KINEMATICS
  sign = 1.0 if f == 0 else -1.0
  _, mcp, pip = start_theta
  beta = mcp + pip
  cb, sb = math.cos(beta), math.sin(beta)
  # knuckle axes: x → (0, ±1, 0), y → (±cos β, 0, sin β); then the distal phalanx points
  # down with the pad (distal −y) towards the cap axis at the start pose.
  xyaxes = f"0 {sign!r} 0 {sign * cb!r} 0 {sb!r}"
  h, v = _pad_offset(start_theta)
  pad_x = CAP["radius"] + k["distal_radius"] + START_GAP
  # world offset of the pad from the knuckle: (±(v sin β − h cos β), 0, −h sin β − v cos β)
  base_x = sign * (pad_x - (v * sb - h * cb))
  base_z = h * sb + v * cb
  inertia = " ".join([repr(k["diag_inertia"])] * 3)
  m_p, m_m, m_d = k["masses"]
  c_p, c_m, c_d = k["com"]
  lo, hi = k["joint_range"]
  px, py, pz = PAD_HALF
  o = ZONE_OVERLAP
  zones = {  # (pos, half-size) in the distal frame
    "up": ((0, PAD_Y, PAD_Z - pz / 2 + o / 2), (px, py, pz / 2 + o / 2)),
    "down": ((0, PAD_Y, PAD_Z + pz / 2 - o / 2), (px, py, pz / 2 + o / 2)),
    "left": ((px / 2 - o / 2, PAD_Y, PAD_Z), (px / 2 + o / 2, py, pz)),
    "right": ((-px / 2 + o / 2, PAD_Y, PAD_Z), (px / 2 + o / 2, py, pz)),
  }
  sites = "\n".join(
    f'              <site name="f{f}_{z}" type="box" pos="{p[0]!r} {p[1]!r} {p[2]!r}" '
    f'size="{s[0]!r} {s[1]!r} {s[2]!r}"/>' for z, (p, s) in zones.items())
  hl = k["distal_capsule_half_length"]
  return f"""
    <body name="f{f}_knuckle" pos="{base_x!r} 0 {base_z!r}" xyaxes="{xyaxes}">
      <inertial pos="0 0 0" mass="{KNUCKLE_MASS!r}" diaginertia="{inertia}"/>
      <joint name="f{f}_abduction" axis="0 1 0" range="{ABDUCTION_RANGE[0]!r} {ABDUCTION_RANGE[1]!r}"/>
      <body name="f{f}_proximal">
        <inertial pos="0 0 {c_p!r}" mass="{m_p!r}" diaginertia="{inertia}"/>
        <joint name="f{f}_mcp" range="{lo!r} {hi!r}"/>
        <geom name="f{f}_proximal" fromto="0 0 0 0 0 {k['proximal_length']!r}" size="{k['proximal_radius']!r}"/>
        <body name="f{f}_middle" pos="0 0 {k['proximal_length']!r}">
          <inertial pos="0 0 {c_m!r}" mass="{m_m!r}" diaginertia="{inertia}"/>
          <joint name="f{f}_pip" range="{lo!r} {hi!r}"/>
          <geom name="f{f}_middle" fromto="0 0 0 0 0 {k['middle_length']!r}" size="{k['middle_radius']!r}"/>
          <body name="f{f}_distal" pos="0 0 {k['middle_length']!r}">
            <inertial pos="0 0 {c_d!r}" mass="{m_d!r}" diaginertia="{inertia}"/>
            <geom name="f{f}_tip" pos="0 0 {hl!r}" size="{k['distal_radius']!r} {hl!r}"
                  contype="1" conaffinity="0" condim="3" friction="{CAP['friction']!r} 0.005 0.0001"/>
{sites}
          </body>
        </body>
      </body>
    </body>"""


def bottle_cap_mjcf(*, timestep: float = KINEMATICS["timestep"]) -> str:
  """MJCF of the two fingers and the cap (module docstring).

  Joints (qpos order) ``f0_abduction, f0_mcp, f0_pip, f1_abduction, f1_mcp, f1_pip,
  cap``; tendons and motors ``f{f}_{joint}_{raise|lower}`` in muscle order; geoms
  ``f0_tip``, ``f1_tip`` (colliding distal capsules) and ``cap``; touch sensors
  ``f{f}_{zone}`` in the order (finger, zone).
  """
  k = KINEMATICS
  fingers = "".join(_finger_xml(f, INIT_THETA) for f in range(NUM_FINGERS))
  tendons, motors, sensors = [], [], []
  arms = (ABDUCTION_MOMENT_ARM, k["moment_arm_b"], k["moment_arm_a"])
  for f in range(NUM_FINGERS):
    for j, joint in enumerate(JOINTS):
      for name, coef in (("raise", -arms[j]), ("lower", arms[j])):
        t = f"f{f}_{joint}_{name}"
        tendons.append(f'    <fixed name="{t}"><joint joint="f{f}_{joint}" coef="{coef!r}"/></fixed>')
        motors.append(f'    <motor name="{t}" tendon="{t}"/>')
    for z in ZONES:
      sensors.append(f'    <touch name="f{f}_{z}" site="f{f}_{z}"/>')
  c = CAP
  izz = 0.5 * c["mass"] * c["radius"] ** 2
  ixx = c["mass"] * (3 * c["radius"] ** 2 + 4 * c["half_height"] ** 2) / 12
  nl = "\n"
  return f"""<mujoco model="shadow-bottle-cap-pam">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep!r}" jacobian="sparse"/>
  <default>
    <joint type="hinge" axis="1 0 0" limited="true" damping="{k['damping']!r}" armature="{k['armature']!r}"/>
    <geom type="capsule" contype="0" conaffinity="0" rgba="0.8 0.6 0.5 1"/>
    <site rgba="0.3 0.3 0.9 0.3"/>
    <motor gear="-1"/>
  </default>
  <worldbody>
{fingers}
    <body name="cap">
      <inertial pos="0 0 0" mass="{c['mass']!r}" diaginertia="{ixx!r} {ixx!r} {izz!r}"/>
      <joint name="cap" axis="0 0 1" limited="false" damping="{c['damping']!r}"
             frictionloss="{c['frictionloss']!r}" armature="{c['armature']!r}"/>
      <geom name="cap" type="cylinder" size="{c['radius']!r} {c['half_height']!r}"
            contype="0" conaffinity="1" rgba="0.9 0.2 0.2 1"/>
    </body>
  </worldbody>
  <tendon>
{nl.join(tendons)}
  </tendon>
  <actuator>
{nl.join(motors)}
  </actuator>
  <sensor>
{nl.join(sensors)}
  </sensor>
</mujoco>
"""


@functools.lru_cache(maxsize=None)
def _mj_model(timestep: float) -> mujoco.MjModel:
  return mujoco.MjModel.from_xml_string(bottle_cap_mjcf(timestep=timestep))


@functools.lru_cache(maxsize=None)
def _mjx_model_and_data(timestep: float, dtype: np.dtype):
  """(mjx.Model, mjx.Data at q = 0, tendon Jacobian [12, 7] as NumPy), built once."""
  m = _mj_model(timestep)
  return (*put_mjx(m, dtype), tendon_jacobian(m))


# --- actions -------------------------------------------------------------------------------

_PAIRS = np.array([p for p in itertools.product((-1, 0, 1), repeat=2) if p != (0, 0)])  # [8, 2]


def _option_table() -> np.ndarray:
  """[25, 6] commands of one finger's options (its muscles in order)."""
  table = np.zeros((OPTIONS, 2 * len(JOINTS)), np.int64)
  for o in range(HOLD_OPTION):
    j, v = divmod(o, 8)
    table[o, 2 * j:2 * j + 2] = _PAIRS[v]
  return table


def action_table() -> np.ndarray:
  """[625, 12] valve commands c ∈ {−1, 0, 1} of each action (module docstring)."""
  opt = _option_table()
  a = np.arange(NUM_ACTIONS)
  return np.concatenate([opt[a // OPTIONS], opt[a % OPTIONS]], axis=1).astype(np.float64)


def valve_commands(action: ArrayLike) -> jax.Array:
  """int32 [12] commands of action a (muscle order); all 0 outside [0, 625)."""
  action = jnp.asarray(action, jnp.int32)
  valid = (action >= 0) & (action < NUM_ACTIONS)
  table = jnp.asarray(action_table(), jnp.int32)
  return jnp.where(valid, table[jnp.clip(action, 0, NUM_ACTIONS - 1)], 0)


def encode_action(option0: int, option1: int) -> int:
  """a = 25·o_0 + o_1 (host side). Raises ValueError outside [0, 25)."""
  for name, o in (("option0", option0), ("option1", option1)):
    if isinstance(o, bool) or not isinstance(o, (int, np.integer)) or not 0 <= o < OPTIONS:
      raise ValueError(f"{name} must be an int in [0, {OPTIONS}), got {o!r}")
  return int(option0) * OPTIONS + int(option1)


def option(joint: str, c_raise: int, c_lower: int) -> int:
  """The finger option moving `joint` with commands (c_raise, c_lower), host side.

  Raises:
    ValueError: unknown joint or commands not in {−1, 0, 1}² \\ {(0, 0)}.
  """
  if joint not in JOINTS:
    raise ValueError(f"joint must be one of {JOINTS}, got {joint!r}")
  matches = np.nonzero((_PAIRS == (c_raise, c_lower)).all(axis=1))[0]
  if matches.size != 1:
    raise ValueError(f"(c_raise, c_lower) must be in {{-1, 0, 1}}^2 without (0, 0), got {(c_raise, c_lower)}")
  return 8 * JOINTS.index(joint) + int(matches[0])


# --- the env -------------------------------------------------------------------------------


def _check_reward_scale(value) -> float:
  """`value` as a float, finite and > 0; ValueError otherwise."""
  ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))
  if not ok or not math.isfinite(value) or value <= 0:
    raise ValueError(f"reward_scale must be a finite number > 0 (1 = radians, IMAGE_UNITS_PER_RADIAN = "
                     f"{IMAGE_UNITS_PER_RADIAN:.4f} = the thesis's image units), got {value!r}")
  return float(value)


def _joint_bounds() -> tuple[np.ndarray, np.ndarray]:
  lo, hi = KINEMATICS["joint_range"]
  low = np.array([ABDUCTION_RANGE[0], lo, lo] * NUM_FINGERS)
  high = np.array([ABDUCTION_RANGE[1], hi, hi] * NUM_FINGERS)
  return low, high


@dataclasses.dataclass(frozen=True)
class BottleCap(PAMHandEnv):
  """Two-finger PAM bottle-cap unscrewing of thesis §5.3.1 (see the module docstring).

  Args:
    touch: observe the 8 touch values (32-D, default) or not (24-D).
    timestep: physics substep (s), default 0.002.
    control_period: simulated time of one step, i.e. between two decisions (s), > 0 and a
      whole number of timesteps; default 0.25 (the thesis: 0.8, `THESIS_TIMING`).
    action_time: how long the valves follow the action within a step (s), in
      (0, control_period] and a whole number of timesteps; they hold for the rest.
      Default: the whole step (the thesis: 0.25).
    reward_scale: r = reward_scale·Δφ (Δφ in rad), finite and > 0; default 1 (radians);
      `IMAGE_UNITS_PER_RADIAN` for the thesis's image units. Sets ``default_params()``'s
      reward_scale and the spec's success threshold (120° in these units).

  Raises:
    ValueError: a non-bool `touch`, times that are not positive whole numbers of
      timesteps, ``action_time > control_period``, or a reward_scale that is not a finite
      number > 0.
  """

  _build_mj_model = staticmethod(_mj_model)  # for `mj_model`; no annotation: not a field
  touch: bool = True
  timestep: float = KINEMATICS["timestep"]
  control_period: float = CONTROL_PERIOD
  action_time: float | None = None
  reward_scale: float = 1.0
  spec: EnvSpec = dataclasses.field(init=False, compare=False, repr=False)

  def __post_init__(self):
    if not isinstance(self.touch, (bool, np.bool_)):
      raise ValueError(f"touch must be a bool, got {self.touch!r}")
    object.__setattr__(self, "touch", bool(self.touch))
    for name, value in step_times(self.timestep, self.control_period, self.action_time).items():
      object.__setattr__(self, name, value)  # frozen: the validated floats replace the inputs
    object.__setattr__(self, "reward_scale", _check_reward_scale(self.reward_scale))
    jlo, jhi = _joint_bounds()
    lo, hi = [], []
    for f in range(NUM_FINGERS):
      for j in range(len(JOINTS)):
        lo += [jlo[3 * f + j], -VELOCITY_BOUND, 100.0, 100.0]
        hi += [jhi[3 * f + j], VELOCITY_BOUND, 300.0, 300.0]
      if self.touch:
        lo += [0.0] * 4
        hi += [1.0] * 4
    name = "bottle_cap" if self.touch else "bottle_cap-notouch"
    spec = half_pi_spec(np.array(lo), np.array(hi), name=name, action_table=action_table(), horizon=HORIZON,
                        success_threshold=self.reward_scale * (SUCCESS_ANGLE - SUCCESS_TOLERANCE), test_metric="sum")
    object.__setattr__(self, "spec", spec)

  # Params ---------------------------------------------------------------------------------

  recipe_names = recipes.NAMES

  def recipe(self, name: str = recipes.RECOMMENDED):
    """The settings that learn the unscrewing (`envs_mjx.recipes.bottle_cap`, §5.3.1)."""
    return recipes.bottle_cap(name)

  def default_params(self) -> BottleCapParams:
    """The defaults of the module docstring, in jax's default float dtype."""
    dtype = default_float()
    k = KINEMATICS
    arms = np.repeat([ABDUCTION_MOMENT_ARM, k["moment_arm_b"], k["moment_arm_a"]] * NUM_FINGERS, 2)
    arr = functools.partial(jnp.asarray, dtype=dtype)
    theta0 = INIT_THETA * NUM_FINGERS
    return BottleCapParams(
      pam=muscle_params(arms, dtype),
      neutral_angle=arr(theta0),
      init_theta=arr(theta0),
      init_pressure=jnp.full((NUM_MUSCLES,), INIT_PRESSURE, dtype),
      damping=jnp.full((NUM_JOINTS,), k["damping"], dtype),
      armature=jnp.full((NUM_JOINTS,), k["armature"], dtype),
      cap_damping=arr(CAP["damping"]),
      cap_frictionloss=arr(CAP["frictionloss"]),
      touch_scale=arr(TOUCH_SCALE),
      reward_scale=arr(self.reward_scale),
      success_angle=arr(SUCCESS_ANGLE),
    )

  def check_params(self, params: BottleCapParams) -> BottleCapParams:
    """Validates concrete params on the host; returns them unchanged.

    Raises:
      ValueError: naming the first field outside its allowed range.
    """
    pam.check_pam_params(params.pam)
    check_init_pressure(params.pam, params.init_pressure, NUM_MUSCLES)
    lo, hi = _joint_bounds()
    for name in ("init_theta", "neutral_angle"):
      v = np.asarray(getattr(params, name), np.float64)
      if v.shape != (NUM_JOINTS,) or not np.all(np.isfinite(v) & (v >= lo) & (v <= hi)):
        raise ValueError(f"{name} must be [6] within the joint ranges {lo} .. {hi} rad, got {v}")
    check_signs(params, positive=("armature", "touch_scale", "success_angle", "reward_scale"),
                nonnegative=("damping", "cap_damping", "cap_frictionloss"))
    return params

  # Physics --------------------------------------------------------------------------------

  def _model(self, params: BottleCapParams):
    model, data, jac = _mjx_model_and_data(self.timestep, default_float())
    dtype = model.dof_damping.dtype
    damping = jnp.concatenate([jnp.asarray(params.damping, dtype), jnp.asarray(params.cap_damping, dtype)[None]])
    armature = jnp.concatenate([jnp.asarray(params.armature, dtype), model.dof_armature[CAP_QPOS:]])
    friction = model.dof_frictionloss.at[CAP_QPOS].set(jnp.asarray(params.cap_frictionloss, dtype))
    model = model.replace(dof_damping=damping, dof_armature=armature, dof_frictionloss=friction)
    return model, data, jnp.asarray(jac, dtype)

  def muscle_forces(self, params: BottleCapParams, qpos: ArrayLike, qvel: ArrayLike,
                    pressure: ArrayLike) -> jax.Array:
    """F [12] (N) at (q, q̇) [7] and P [12] (Pa): (F.1)–(F.2) of `envs_mjx.finger`."""
    _, _, jac = _mjx_model_and_data(self.timestep, default_float())
    dtype = params.init_theta.dtype
    jac = jnp.asarray(jac, dtype)[:, :NUM_JOINTS]
    q = jnp.asarray(qpos, dtype)[:NUM_JOINTS]
    qd = jnp.asarray(qvel, dtype)[:NUM_JOINTS]
    return tendon_muscle_forces(params.pam, jac, q, qd, params.neutral_angle, jnp.asarray(pressure, dtype))

  def _substep(self, params, model, carry, command):
    data, pressure = carry
    force = self.muscle_forces(params, data.qpos, data.qvel, pressure)
    new = mjx_step(model, data, force)
    return (new, valve_step(params.pam, pressure, command, self.timestep)), None

  def simulate(self, params: BottleCapParams, state: BottleCapState, commands: ArrayLike) -> BottleCapState:
    """Runs K substeps with per-substep valve commands [K, 12] ∈ {−1, 0, 1} (no done logic)."""
    model, template, _ = self._model(params)
    dtype = template.qpos.dtype
    m = params.pam
    data = template.replace(
      qpos=jnp.concatenate([jnp.asarray(state.theta, dtype), jnp.asarray(state.cap_angle, dtype)[None]]),
      qvel=jnp.concatenate([jnp.asarray(state.theta_dot, dtype), jnp.asarray(state.cap_velocity, dtype)[None]]),
      qacc_warmstart=jnp.asarray(state.qacc_warmstart, dtype),
    )
    pressure = jnp.clip(jnp.asarray(state.pressure, dtype), m.min_pressure, m.max_pressure)
    body = functools.partial(self._substep, params, model)
    (data, pressure), _ = jax.lax.scan(body, (data, pressure), jnp.asarray(commands, jnp.int32))
    return state._replace(
      theta=data.qpos[:NUM_JOINTS],
      theta_dot=data.qvel[:NUM_JOINTS],
      pressure=pressure,
      cap_angle=data.qpos[CAP_QPOS],
      cap_velocity=data.qvel[CAP_QPOS],
      touch=data.sensordata.reshape(NUM_FINGERS, len(ZONES)).astype(dtype),
      qacc_warmstart=data.qacc_warmstart,
    )

  # Env protocol ---------------------------------------------------------------------------

  def reset(self, params: BottleCapParams, key: ArrayLike) -> BottleCapState:
    """The start state (deterministic; `key` unused). Checks concrete params."""
    del key
    if is_concrete(params):
      self.check_params(params)
    dtype = params.init_theta.dtype
    zero = jnp.zeros((), dtype)
    return BottleCapState(
      theta=jnp.asarray(params.init_theta, dtype) + 0.0,
      theta_dot=jnp.zeros((NUM_JOINTS,), dtype),
      pressure=jnp.asarray(params.init_pressure, dtype) + 0.0,
      cap_angle=zero,
      cap_velocity=zero,
      touch=jnp.zeros((NUM_FINGERS, len(ZONES)), dtype),
      qacc_warmstart=jnp.zeros((NUM_JOINTS + 1,), dtype),
      start_angle=zero,
      done=jnp.zeros((), jnp.bool_),
    )

  def step(self, params: BottleCapParams, state: BottleCapState, action: ArrayLike
           ) -> tuple[BottleCapState, jax.Array]:
    """One decision: `action_time` of the action's valve commands, then hold to `control_period`;
    r_t = reward_scale·Δφ (Δφ in rad), 0 once done.

    Args:
      action: int scalar in [0, 625) (module docstring); others hold every valve.

    Returns:
      (next state, r_t []).
    """
    commands = valve_schedule(valve_commands(action), self.substeps, self.valve_substeps)
    new = self.simulate(params, state, commands)
    done = new.cap_angle - new.start_angle >= params.success_angle
    new = new._replace(done=done)
    new = jax.tree.map(lambda old, nw: jnp.where(state.done, old, nw), state, new)
    reward = jnp.where(state.done, 0.0, params.reward_scale * (new.cap_angle - state.cap_angle))
    return new, reward.astype(params.reward_scale.dtype)

  def touch_values(self, params: BottleCapParams, state: BottleCapState) -> jax.Array:
    """[2, 4] T = tanh(f / touch_scale) ∈ [0, 1) of (finger, zone up/down/left/right)."""
    return jnp.tanh(jnp.maximum(state.touch, 0.0) / params.touch_scale)

  def observe(self, params: BottleCapParams, state: BottleCapState) -> jax.Array:
    """[32] (or [24] without touch): per finger 3 × [θ, θ̇, P_1, P_2] (rad, rad/s, kPa) + touch."""
    p = (state.pressure / KPA).reshape(NUM_JOINTS, 2)
    joints = jnp.concatenate([state.theta[:, None], state.theta_dot[:, None], p], axis=1)  # [6, 4]
    joints = joints.reshape(NUM_FINGERS, 4 * len(JOINTS))
    if self.touch:
      joints = jnp.concatenate([joints, self.touch_values(params, state)], axis=1)
    return joints.reshape(-1)
