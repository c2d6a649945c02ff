"""Tests of the PAM-driven Shadow hand finger (envs_mjx/finger.py, thesis §4.3.3).

References: the numbers transcribed from gymnasium-robotics 1.4.2's Shadow hand model
(written out again here, not imported from the module), MuJoCo C (`mujoco.mj_step` on the
same MJCF) driven open loop by the force sequence MJX applied and closed loop by a float64
NumPy muscle model written here (Chou & Hannaford's F = P'(3L² − b²)/(4πn²) in the muscle
length L, the exponential valve flow), and hand-computed rewards.

Tolerances (float32 MJX against float64 C over 250 substeps = 2 env steps = 0.5 s, in
which both joints sweep more than 0.3 rad): open loop (MuJoCo C gets the forces MJX
applied) θ within 2e-6 rad, θ̇ within 1e-4 rad/s (measured 3.0e-7 and 4.8e-7; 3.7e-5
rad/s with random valve commands that hit the joint limits); closed loop (each engine
with its own muscle model) θ within 1e-5 rad, θ̇ 1e-4 rad/s, F rel. 1e-4 + 1e-3 N,
P rel. 1e-6 + 1 Pa (measured 1.3e-6 rad, 6.4e-6 rad/s, 5.3e-5 N, 0.19 Pa).

Compile budget: `Finger.simulate` and `Finger.step` each take ~5–15 s to compile on this
CPU, so every test here shares one jitted `simulate` of 250 substeps (`_simulate`) and one
jitted batch of rollouts (`_rollouts`, B = 8 envs × T = 6 steps); inputs keep their
shapes and dtypes so nothing recompiles.
"""

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import env_rollouts
import envs_mjx
from dpp_jax import features
from envs_mjx import Finger, FingerParams, FingerState, finger_mjcf, make_env, pam
from envs_mjx import finger as finger_module

ENV = Finger()
K = 2 * ENV.substeps  # 250 substeps: two env steps
B, T = 8, 6

# gymnasium-robotics 1.4.2, envs/assets/hand/robot.xml + shared.xml, first finger.
GYM = dict(
  ffmiddle_pos=0.045,  # proximal phalanx length
  ffdistal_pos=0.025,  # middle phalanx length
  fftip_site=0.026,  # distal phalanx to tip
  FFJ2_range=(0.0, 1.571),  # MCP flexion (Shadow/thesis "joint 3", J_b)
  FFJ1_range=(0.0, 1.571),  # PIP (Shadow/thesis "joint 2", J_a)
  capsule_radii=(0.01, 0.00805, 0.00705),
  masses=(0.014, 0.012, 0.010),
  damping=0.1,
  armature=0.001,
  T_FFJ2_coef=0.01,
  T_FFJ1_coef_FFJ1=0.00805,
  timestep=0.002,
)


@jax.jit
def _simulate(params, state, commands):
  return ENV.simulate(params, state, commands)


_rollouts = env_rollouts.batched_rollouts(ENV)  # obs [B, T, 8]


def _start(params=None):
  params = ENV.default_params() if params is None else params
  return params, ENV.reset(params, jax.random.key(0))


def _batch(state, n=B):
  return env_rollouts.broadcast_batch(state, n)


def _commands():
  """[K, 4]: flex both joints (100 substeps), extend J_b (75), extend J_a (75)."""
  phases = [([1, -1, 1, -1], 100), ([0, 0, -1, 1], 75), ([-1, 1, 0, 0], 75)]
  rows = np.concatenate([np.tile(c, (n, 1)) for c, n in phases])
  assert rows.shape == (K, 4)
  return jnp.asarray(rows, jnp.int32)


# --- the model's numbers -----------------------------------------------------------------


def test_mjcf_matches_transcribed_shadow_hand_finger():
  m = mujoco.MjModel.from_xml_string(finger_mjcf())
  assert (m.nq, m.nv, m.njnt, m.ntendon, m.nu) == (2, 2, 2, 4, 4)
  jb, ja = m.joint("J_b"), m.joint("J_a")
  np.testing.assert_allclose(m.jnt_range[jb.id], GYM["FFJ2_range"])
  np.testing.assert_allclose(m.jnt_range[ja.id], GYM["FFJ1_range"])
  assert np.all(m.jnt_limited == 1) and np.all(m.jnt_type == mujoco.mjtJoint.mjJNT_HINGE)
  # Link lengths: joint-to-joint and joint-to-tip distances in the straight finger.
  d = mujoco.MjData(m)
  mujoco.mj_kinematics(m, d)
  xa = d.xanchor[ja.id]
  xb = d.xanchor[jb.id]
  tip = d.site_xpos[m.site("fingertip").id]
  np.testing.assert_allclose(np.linalg.norm(xa - xb), GYM["ffmiddle_pos"], atol=1e-12)
  np.testing.assert_allclose(np.linalg.norm(tip - xa), GYM["ffdistal_pos"] + GYM["fftip_site"], atol=1e-12)
  np.testing.assert_allclose(m.body_pos[m.body("distal").id, 2], GYM["ffdistal_pos"])
  np.testing.assert_allclose(m.site_pos[0, 2], GYM["fftip_site"])
  np.testing.assert_allclose(m.geom_size[:, 0], GYM["capsule_radii"])
  np.testing.assert_allclose(m.body_mass[1:], GYM["masses"])
  np.testing.assert_allclose(m.dof_damping, GYM["damping"])
  np.testing.assert_allclose(m.dof_armature, GYM["armature"])
  assert m.opt.timestep == GYM["timestep"]
  assert m.opt.jacobian == mujoco.mjtJacobian.mjJAC_SPARSE
  # Tendons: flexor −r, extensor +r, in muscle order a1, a2, b1, b2 (qpos = (θ_b, θ_a)).
  r_a, r_b = GYM["T_FFJ1_coef_FFJ1"], GYM["T_FFJ2_coef"]
  expected = np.array([[0, -r_a], [0, r_a], [-r_b, 0], [r_b, 0]])
  np.testing.assert_allclose(finger_module.tendon_jacobian(m), expected)
  assert [m.actuator(i).name for i in range(4)] == list(finger_module.MUSCLE_NAMES)
  np.testing.assert_allclose(m.actuator_gear[:, 0], -1.0)  # ctrl = pulling force
  # Gravity on, nothing collides.
  np.testing.assert_allclose(m.opt.gravity, [0, 0, -9.81])
  assert np.all(m.geom_contype == 0) and np.all(m.geom_conaffinity == 0)


def test_spec_and_action_table():
  spec = ENV.spec
  assert spec.obs_size == 8 and spec.num_actions == 81 and spec.action_dim == 4
  assert spec.horizon == 50 and spec.success_threshold == -100.0 and spec.test_metric == "last"
  import itertools

  expected = np.array(list(itertools.product([-1.0, 0.0, 1.0], repeat=4)))
  np.testing.assert_array_equal(spec.action_table, expected)
  np.testing.assert_array_equal(spec.action_table[finger_module.HOLD_ACTION], np.zeros(4))
  for a in (0, 1, 40, 80, 27 + 9 + 3 + 2):
    np.testing.assert_array_equal(finger_module.valve_commands(jnp.int32(a)), spec.action_table[a])
  for a in (-1, 81, 10**6):  # outside [0, 81): every valve holds
    np.testing.assert_array_equal(finger_module.valve_commands(jnp.int32(a)), np.zeros(4))
  # Every dimension's bounds span π/2 in scaled units.
  span = (spec.obs_high - spec.obs_low) / spec.obs_scale
  np.testing.assert_allclose(span, math.pi / 2)
  np.testing.assert_allclose(spec.obs_low[[2, 3, 6, 7]], 100.0)
  np.testing.assert_allclose(spec.obs_high[[2, 3, 6, 7]], 300.0)
  grid = features.default_grid(spec, per_state_dim=3)
  assert grid.size == 3**12 == 531441


def test_default_params_and_torque_matches_pam_pair():
  params = ENV.default_params()
  assert isinstance(params, FingerParams)
  ENV.check_params(params)
  assert params.pam.rest_length.shape == (4,) and params.init_pressure.shape == (4,)
  np.testing.assert_allclose(params.pam.pulley_radius, [0.00805, 0.00805, 0.01, 0.01])
  # The env's joint torque r·(F_flex − F_ext) equals pam's antagonistic pair (eq. 4.7)
  # at θ − θ_n (pam puts the neutral pose at θ = 0).
  theta = jnp.asarray([1.2, 0.3], jnp.float32)
  theta_dot = jnp.asarray([0.5, -0.4], jnp.float32)
  pressure = jnp.asarray([260e3, 150e3, 120e3, 280e3], jnp.float32)
  force = ENV.muscle_forces(params, theta, theta_dot, pressure)
  for j, (i1, i2) in enumerate(((0, 1), (2, 3))):
    one = jax.tree.map(lambda x: x[i1], params.pam)
    tau = pam.antagonistic_joint_torque(one, pressure[i1], pressure[i2],
                                        theta[j] - params.neutral_angle[j], theta_dot[j])
    r = float(params.pam.pulley_radius[i1])
    np.testing.assert_allclose(r * (force[i1] - force[i2]), tau, rtol=1e-5, atol=1e-7)


def test_reset_and_observe():
  params, state = _start()
  np.testing.assert_allclose(state.theta, [0.0, 0.6], atol=1e-7)
  np.testing.assert_array_equal(state.theta_dot, np.zeros(2))
  np.testing.assert_allclose(state.pressure, 200e3)
  obs = ENV.observe(params, state)
  np.testing.assert_allclose(obs, [0.0, 0.0, 200, 200, 0.6, 0.0, 200, 200], atol=1e-5)
  np.testing.assert_allclose(ENV.reward(params, state.theta), -1000 * (1.5**2 + 0.4**2), rtol=1e-6)


# --- MJX against MuJoCo C ----------------------------------------------------------------


def _numpy_forces(p, theta, theta_dot, pressure, neutral, arms):
  """F [4] (N) in float64 NumPy: the muscle length, then Chou & Hannaford's static law
  and the friction term (M.4), written from their definitions."""
  sign = np.array([-1.0, 1.0, -1.0, 1.0])  # flexors shorten as θ grows
  joint = np.array([0, 0, 1, 1])
  excursion = sign * arms * (theta[joint] - neutral[joint])
  length = (1 - p["neutral_contraction"]) * p["rest_length"] + excursion  # L of the muscle
  length = np.minimum(length, p["braid_length"])
  gauge = np.maximum(pressure - p["atmospheric_pressure"], 0.0)
  static = (3 * length**2 - p["braid_length"] ** 2) / (4 * np.pi * p["braid_turns"] ** 2)
  rate = -sign * arms * theta_dot[joint] / p["rest_length"]
  area = p["braid_length"] ** 2 / (4 * np.pi * p["braid_turns"] ** 2)
  friction = p["friction"] * np.tanh(rate / p["friction_rate"]) * area
  return np.maximum(gauge * (static - friction), 0.0)


def _numpy_pressure(p, pressure, command, dt):
  inflated = p["supply_pressure"] + (pressure - p["supply_pressure"]) * np.exp(-p["inflate_rate"] * dt)
  deflated = p["atmospheric_pressure"] + (pressure - p["atmospheric_pressure"]) * np.exp(-p["deflate_rate"] * dt)
  new = np.where(command > 0, inflated, np.where(command < 0, deflated, pressure))
  return np.clip(new, p["min_pressure"], p["max_pressure"])


def test_mjx_matches_mujoco_c_open_and_closed_loop():
  params, state = _start()
  commands = _commands()
  final, trace = _simulate(params, state, commands)
  m = ENV.mj_model
  q_idx = list(finger_module.QPOS_INDEX)

  # Open loop: MuJoCo C gets the forces MJX applied, substep by substep.
  d = mujoco.MjData(m)
  d.qpos[q_idx] = np.asarray(state.theta, np.float64)
  theta_c, vel_c = [], []
  for f in np.asarray(trace.force, np.float64):
    d.ctrl[:] = f
    mujoco.mj_step(m, d)
    theta_c.append(d.qpos[q_idx].copy())
    vel_c.append(d.qvel[q_idx].copy())
  theta_c, vel_c = np.array(theta_c), np.array(vel_c)
  assert np.ptp(theta_c[:, 0]) > 0.3 and np.ptp(theta_c[:, 1]) > 0.3  # it moves
  print('open loop max |Δθ|, |Δθ̇|:', np.abs(trace.theta - theta_c).max(), np.abs(trace.theta_dot - vel_c).max())
  np.testing.assert_allclose(trace.theta, theta_c, atol=2e-6)
  np.testing.assert_allclose(trace.theta_dot, vel_c, atol=1e-4)

  # Closed loop: MuJoCo C with a float64 NumPy muscle and valve model.
  p = {k: np.asarray(v, np.float64) for k, v in params.pam._asdict().items()}
  neutral = np.asarray(params.neutral_angle, np.float64)
  arms = p["pulley_radius"]
  d = mujoco.MjData(m)
  d.qpos[q_idx] = np.asarray(state.theta, np.float64)
  pressure = np.asarray(state.pressure, np.float64)
  theta_c, vel_c, p_c, f_c = [], [], [], []
  for c in np.asarray(commands):
    force = _numpy_forces(p, d.qpos[q_idx], d.qvel[q_idx], pressure, neutral, arms)
    d.ctrl[:] = force
    mujoco.mj_step(m, d)
    pressure = _numpy_pressure(p, pressure, c, m.opt.timestep)
    theta_c.append(d.qpos[q_idx].copy())
    vel_c.append(d.qvel[q_idx].copy())
    p_c.append(pressure)
    f_c.append(force)
  print('closed loop max |Δθ|, |Δθ̇|, |ΔP|, |ΔF|:', np.abs(trace.theta - np.array(theta_c)).max(),
        np.abs(trace.theta_dot - np.array(vel_c)).max(), np.abs(trace.pressure - np.array(p_c)).max(),
        np.abs(trace.force - np.array(f_c)).max())
  np.testing.assert_allclose(trace.pressure, np.array(p_c), rtol=1e-6, atol=1.0)
  np.testing.assert_allclose(trace.force, np.array(f_c), rtol=1e-4, atol=1e-3)
  np.testing.assert_allclose(trace.theta, np.array(theta_c), atol=1e-5)
  np.testing.assert_allclose(trace.theta_dot, np.array(vel_c), atol=1e-4)
  np.testing.assert_allclose(final.theta, trace.theta[-1])


def test_step_is_simulate_with_held_commands():
  params, state = _start()
  action = 27 * 2 + 9 * 0 + 3 * 1 + 1  # inflate a1, deflate a2, hold b1, deflate b2
  commands = jnp.broadcast_to(finger_module.valve_commands(jnp.int32(action)), (K, 4))
  _, trace = _simulate(params, state, commands)
  states, rewards, obs = _rollouts(params, _batch(state), jnp.full((B, T), action, jnp.int32))
  n = ENV.substeps
  for t in (0, 1):
    np.testing.assert_allclose(states.theta[0, t], trace.theta[(t + 1) * n - 1], atol=1e-6)
    np.testing.assert_allclose(states.pressure[0, t], trace.pressure[(t + 1) * n - 1], rtol=1e-6)
    np.testing.assert_allclose(rewards[0, t], ENV.reward(params, trace.theta[(t + 1) * n - 1]), rtol=1e-5)


# --- behaviour -----------------------------------------------------------------------


def test_inflating_flexor_a_raises_theta_a():
  """Inflating J_a's flexor (valve a1) with the others held flexes J_a (θ_a ↑, eq. 4.7);
  inflating its extensor instead keeps it at its lower limit; J_b barely moves."""
  params, state = _start()
  inflate_a1 = jnp.broadcast_to(jnp.asarray([1, 0, 0, 0], jnp.int32), (K, 4))
  _, trace = _simulate(params, state, inflate_a1)
  theta_a = np.asarray(trace.theta[:, 0])
  assert theta_a[-1] > 0.3  # 0.5 s of inflation (measured 0.47 rad)
  assert np.all(np.diff(theta_a[::25]) > 0)  # rising throughout
  assert np.all(np.asarray(trace.pressure[:, 0]) > 200e3)
  np.testing.assert_allclose(trace.pressure[:, 1:], 200e3)  # held
  assert abs(float(trace.theta[-1, 1]) - 0.6) < 0.05
  inflate_a2 = jnp.broadcast_to(jnp.asarray([0, 1, 0, 0], jnp.int32), (K, 4))
  _, trace = _simulate(params, state, inflate_a2)
  assert float(jnp.max(trace.theta[:, 0])) < 0.01  # pushed into the limit at 0


def test_random_actions_keep_pressures_in_range_and_finite():
  params, state = _start()
  actions = jax.random.randint(jax.random.key(1), (B, T), 0, 81, jnp.int32)
  states, rewards, obs = _rollouts(params, _batch(state), actions)
  assert obs.shape == (B, T, 8) and rewards.shape == (B, T) and obs.dtype == jnp.float32
  p = np.asarray(states.pressure)
  assert np.all(np.isfinite(p)) and p.min() >= 100e3 and p.max() <= 300e3
  assert np.all(np.isfinite(np.asarray(obs))) and np.all(np.isfinite(np.asarray(rewards)))
  lo, hi = finger_module.KINEMATICS["joint_range"]
  theta = np.asarray(states.theta)
  assert theta.min() > lo - 0.05 and theta.max() < hi + 0.05  # soft joint limits
  assert np.abs(np.asarray(states.theta_dot)).max() < 10.0
  # vmapped rows are independent: two rows with the same actions agree.
  actions = actions.at[1].set(actions[0])
  states2, rewards2, _ = _rollouts(params, _batch(state), actions)
  np.testing.assert_allclose(rewards2[1], rewards2[0], rtol=1e-6)
  np.testing.assert_allclose(rewards2[0], rewards[0], rtol=1e-6)


def test_bad_inputs_clamp_never_nan():
  """Out-of-range actions hold every valve; out-of-range pressures in a state are clipped
  into [P_min, P_max]; negative valve rates act as 0. No NaN anywhere."""
  params, state = _start()
  hold = jnp.full((B, T), finger_module.HOLD_ACTION, jnp.int32)
  states_hold, r_hold, _ = _rollouts(params, _batch(state), hold)
  bad = jnp.asarray([-1, 81, 2**30, -(2**30), 500, -81], jnp.int32)
  bad_actions = jnp.broadcast_to(bad, (B, T))
  states_bad, r_bad, _ = _rollouts(params, _batch(state), bad_actions)
  np.testing.assert_array_equal(r_bad, r_hold)  # bit-equal by construction: one program, the same valve commands
  # Extreme pressures in the state and negative rates in the params.
  wild = _batch(state)._replace(pressure=jnp.asarray(
    [[1e12, -1e12, 0.0, 5e5]] * B, jnp.float32))
  neg = params._replace(pam=params.pam._replace(
    inflate_rate=-params.pam.inflate_rate, deflate_rate=-params.pam.deflate_rate))
  actions = jax.random.randint(jax.random.key(2), (B, T), 0, 81, jnp.int32)
  states, rewards, obs = _rollouts(neg, wild, actions)
  p = np.asarray(states.pressure)
  assert p.min() >= 100e3 and p.max() <= 300e3
  assert np.all(np.isfinite(np.asarray(obs))) and np.all(np.isfinite(np.asarray(rewards)))
  # With rates < 0 used as 0 the valves do nothing: the clipped start pressures stay.
  np.testing.assert_allclose(p[:, -1], np.broadcast_to([300e3, 100e3, 100e3, 300e3], (B, 4)))


@pytest.mark.parametrize(
  "field, value, match",
  [
    ("init_pressure", [350e3, 200e3, 200e3, 200e3], "init_pressure"),
    ("init_pressure", [200e3, 200e3, 200e3, 50e3], "init_pressure"),
    ("init_theta", [-0.3, 0.6], "init_theta"),
    ("target", [1.5, 2.0], "target"),
    ("neutral_angle", [float("nan"), 0.6], "neutral_angle"),
    ("damping", [-0.1, 0.1], "damping"),
    ("armature", [0.0, 0.001], "armature"),
  ],
)
def test_check_params_raises(field, value, match):
  params = ENV.default_params()
  bad = params._replace(**{field: jnp.asarray(value, jnp.float32)})
  with pytest.raises(ValueError, match=match):
    ENV.check_params(bad)
  with pytest.raises(ValueError, match=match):
    ENV.reset(bad, jax.random.key(0))  # concrete params are checked


@pytest.mark.parametrize("field", ["inflate_rate", "deflate_rate"])
def test_negative_valve_rates_raise_on_the_host(field):
  params = ENV.default_params()
  bad = params._replace(pam=params.pam._replace(**{field: jnp.full((4,), -1.0, jnp.float32)}))
  with pytest.raises(ValueError, match=field):
    ENV.check_params(bad)


@pytest.mark.parametrize(
  "kwargs, match",
  [
    (dict(timestep=0.0), "timestep"),
    (dict(timestep=float("nan")), "timestep"),
    (dict(control_period=0.2501), "whole number"),
    (dict(control_period=-0.25), "control_period"),
    (dict(action_time=0.5), "action_time"),
    (dict(timestep="fast"), "timestep"),
  ],
)
def test_invalid_construction_raises(kwargs, match):
  with pytest.raises(ValueError, match=match):
    Finger(**kwargs)
  with pytest.raises(ValueError, match=match):
    make_env("finger", **kwargs)


def test_registry_hashing_and_public_api():
  assert "finger" in envs_mjx.registered_envs()
  env = make_env("finger")
  assert isinstance(env, Finger) and env == ENV and hash(env) == hash(ENV)
  assert Finger(control_period=0.8, action_time=0.25) != ENV
  slow = Finger(control_period=0.8, action_time=0.25)
  assert (slow.substeps, slow.valve_substeps) == (400, 125)
  assert (ENV.substeps, ENV.valve_substeps) == (125, 125)
  assert {"Finger", "FingerParams", "FingerState", "finger_mjcf"} <= set(envs_mjx.__all__)
  assert isinstance(ENV.reset(ENV.default_params(), jax.random.key(0)), FingerState)


def test_params_are_traced_not_baked_in():
  """New param values (damping, target) reuse the compiled rollout and change the result."""
  params, state = _start()
  actions = jnp.full((B, T), 27 * 2 + 9 * 0 + 3 * 2 + 0, jnp.int32)  # inflate a1, b1
  _rollouts(params, _batch(state), actions)
  before = _rollouts._cache_size()
  stiff = params._replace(damping=params.damping * 5.0, target=params.target * 0.5)
  s1, r1, _ = _rollouts(params, _batch(state), actions)
  s2, r2, _ = _rollouts(stiff, _batch(state), actions)
  assert _rollouts._cache_size() == before
  assert float(s2.theta[0, 0, 0]) < float(s1.theta[0, 0, 0])  # more damping: slower
  assert not np.allclose(r1, r2)
