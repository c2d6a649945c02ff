"""Tests of the two-finger PAM bottle-cap env (envs_mjx/bottle_cap.py, thesis §5.3.1).

References: MuJoCo C (`mujoco.mj_forward` on the same MJCF) for contacts and touch
sensors; the Shadow hand numbers of gymnasium-robotics 1.4.2 (written out here); the
action indexing of the module docstring, rebuilt here with itertools.

Tolerances (float32 MJX against float64 C, one pressed configuration, capsule–cylinder):
the same set of touching geom pairs (MJX returns several points per capsule–cylinder
pair, C one), deepest penetration depth within 1e-4 m, the same touch zones
non-zero and touch forces within 30 % (measured 23 %: MJX's capsule–cylinder collider
returns several points per pair where C returns one, so the soft contact forces differ;
docs/reference/design_notes.md).

Compile budget: one jitted `mjx.forward` (`_forward`) and one jitted vmapped rollout of
B = 8 envs × T = 6 steps (`_rollouts`, ~11 s to compile on this CPU), reused by every
test with fixed shapes and dtypes.
"""

import functools
import itertools
import math
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import env_rollouts
from envs_mjx import BottleCap, bottle_cap_mjcf, make_env
from envs_mjx import bottle_cap as bc

ENV = BottleCap()
B, T = 8, 6
PRESSED = np.array([0.0, 0.5, 0.85, 0.0, 0.5, 0.85, 0.0])  # qpos: both pads pressed into the cap
APART = np.array([0.0, 0.5, 0.7, 0.0, 0.5, 0.7, 0.0])  # the start pose: 2 mm gaps


@functools.lru_cache(maxsize=None)
def _forward():
  model = mjx.put_model(ENV.mj_model, impl="jax")

  @jax.jit
  def fwd(qpos):
    with jax.numpy_rank_promotion("allow"), jax.numpy_dtype_promotion("standard"):
      d = mjx.make_data(model).replace(qpos=qpos)
      return mjx.forward(model, d)

  return fwd


_rollouts = env_rollouts.batched_rollouts(ENV)  # obs [B, T, 32]


def _batch(state, n=B):
  return env_rollouts.broadcast_batch(state, n)


o = bc.option
PRESS = bc.encode_action(o("pip", 1, -1), o("pip", 1, -1))
UNSCREW = bc.encode_action(o("abduction", 1, -1), o("abduction", 1, -1))
TIGHTEN = bc.encode_action(o("abduction", -1, 1), o("abduction", -1, 1))
HOLD = bc.HOLD_ACTION


def _actions():
  rows = np.full((B, T), HOLD, np.int32)
  rows[0] = [PRESS, UNSCREW, UNSCREW, HOLD, HOLD, HOLD]  # close, then move tangentially
  rows[1] = [PRESS, TIGHTEN, TIGHTEN, HOLD, HOLD, HOLD]
  rows[2] = [UNSCREW] * T  # never pressed: no touch, no rotation
  rows[3:] = np.random.default_rng(0).integers(0, bc.NUM_ACTIONS, (B - 3, T))
  rows[4, 0] = -1  # invalid: holds every valve
  rows[5, 0] = 10**6
  return jnp.asarray(rows)


@functools.lru_cache(maxsize=None)
def _default_run():
  params = ENV.default_params()
  out = _rollouts(params, _batch(ENV.reset(params, jax.random.key(0))), _actions())
  return params, jax.tree.map(np.asarray, out)


# --- the model -----------------------------------------------------------------------------


def test_mjcf_structure():
  m = mujoco.MjModel.from_xml_string(bottle_cap_mjcf())
  assert (m.nq, m.nv, m.ntendon, m.nu, m.nsensor) == (7, 7, 12, 12, 8)
  names = [m.joint(i).name for i in range(m.njnt)]
  assert names == ["f0_abduction", "f0_mcp", "f0_pip", "f1_abduction", "f1_mcp", "f1_pip", "cap"]
  for f in range(2):  # Shadow ranges: FFJ3 ±0.349, FFJ2/FFJ1 [0, 1.571] (robot.xml)
    np.testing.assert_allclose(m.jnt_range[3 * f:3 * f + 3], [[-0.349, 0.349], [0, 1.571], [0, 1.571]])
  np.testing.assert_allclose(m.jnt_axis[6], [0, 0, 1])
  assert m.jnt_limited[6] == 0 and m.dof_frictionloss[6] > 0 and m.dof_damping[6] > 0
  # Tendon Jacobian: raise −r, lower +r on its joint; arms 0.01, 0.01, 0.00805 (shared.xml).
  jac = bc.tendon_jacobian(m)
  expected = np.zeros((12, 7))
  for f, (j, r) in itertools.product(range(2), enumerate((0.01, 0.01, 0.00805))):
    expected[6 * f + 2 * j, 3 * f + j] = -r
    expected[6 * f + 2 * j + 1, 3 * f + j] = r
  np.testing.assert_allclose(jac, expected)
  # Only the two distal capsules and the cap collide; the cap is a cylinder, tips capsules.
  colliding = {m.geom(i).name for i in range(m.ngeom) if m.geom_contype[i] or m.geom_conaffinity[i]}
  assert colliding == {"f0_tip", "f1_tip", "cap"}
  assert m.geom("cap").type[0] == mujoco.mjtGeom.mjGEOM_CYLINDER
  assert m.geom("f0_tip").type[0] == mujoco.mjtGeom.mjGEOM_CAPSULE
  np.testing.assert_allclose(m.geom("f0_tip").size[0], 0.00705)
  assert all(m.sensor_type == mujoco.mjtSensor.mjSENS_TOUCH)


def test_spec_and_action_indexing():
  spec = ENV.spec
  assert spec.obs_size == 32 and spec.num_actions == 625 and spec.action_dim == 12
  assert BottleCap(touch=False).spec.obs_size == 24
  assert spec.test_metric == "sum" and spec.horizon == 50
  assert abs(spec.success_threshold - 2 * math.pi / 3) < 1e-5
  pairs = [p for p in itertools.product((-1, 0, 1), repeat=2) if p != (0, 0)]
  table = spec.action_table
  for o0, o1 in [(0, 0), (7, 9), (16, 23), (24, 3), (24, 24)]:
    a = 25 * o0 + o1
    assert bc.encode_action(o0, o1) == a
    for f, opt in enumerate((o0, o1)):
      expect = np.zeros(6)
      if opt < 24:
        j, v = divmod(opt, 8)
        expect[2 * j:2 * j + 2] = pairs[v]
      np.testing.assert_array_equal(table[a, 6 * f:6 * f + 6], expect)
    np.testing.assert_array_equal(bc.valve_commands(jnp.int32(a)), table[a])
  np.testing.assert_array_equal(table[624], np.zeros(12))
  # Each action moves at most one joint per finger.
  moved = np.abs(table).reshape(625, 2, 3, 2).sum(-1) > 0
  assert moved.sum(-1).max() == 1
  assert len({tuple(r) for r in table}) == 625
  for a in (-1, 625, 10**6):
    np.testing.assert_array_equal(bc.valve_commands(jnp.int32(a)), np.zeros(12))
  assert bc.option("mcp", 1, -1) == 8 + pairs.index((1, -1))


# --- contacts and touch against MuJoCo C ---------------------------------------------------


def _c_forward(qpos):
  m = ENV.mj_model
  d = mujoco.MjData(m)
  d.qpos[:] = qpos
  mujoco.mj_forward(m, d)
  return m, d


def test_mjx_contacts_and_touch_match_mujoco_c():
  m, d = _c_forward(PRESSED)
  dx = _forward()(jnp.asarray(PRESSED, jnp.float32))
  pairs_c = {(int(c.geom[0]), int(c.geom[1])) for c in d.contact[:d.ncon]}
  dist_x = np.asarray(dx._impl.contact.dist)
  geom_x = np.asarray(dx._impl.contact.geom)
  active = dist_x < 0  # MJX keeps a fixed number of candidate contacts; penetrating ones are real
  # MJX's capsule–cylinder collider returns several points per pair where C returns one
  # (docs/reference/design_notes.md): compare the set of touching geom pairs and each pair's deepest point.
  pairs_x = {tuple(int(g) for g in geom_x[i]) for i in np.nonzero(active)[0]}
  assert d.ncon == 2 and pairs_c == pairs_x
  tips = {m.geom("f0_tip").id, m.geom("f1_tip").id}
  assert {p[0] for p in pairs_c} | {p[1] for p in pairs_c} == tips | {m.geom("cap").id}
  for g in tips:
    depth_c = min(c.dist for c in d.contact[:d.ncon] if g in c.geom)
    depth_x = dist_x[active & (geom_x == g).any(axis=1)].min()
    assert depth_c < -1e-3  # really pressed
    np.testing.assert_allclose(depth_x, depth_c, atol=1e-4)
  touch_c = d.sensordata.copy()
  touch_x = np.asarray(dx.sensordata)
  # Same zones touched; magnitudes differ because MJX spreads the pair's force over more
  # contact points with their own soft-constraint impedance (measured: MJX 2.31 N, C 1.88 N).
  np.testing.assert_array_equal(touch_x > 1e-3, touch_c > 1e-3)  # flags: touched zones read > 0.1, others 0
  np.testing.assert_allclose(touch_x, touch_c, rtol=0.3, atol=1e-3)
  assert touch_c.max() > 0.1  # pressed: non-zero
  # Apart (start pose): no contact, all touch zero in both engines.
  _, d0 = _c_forward(APART)
  dx0 = _forward()(jnp.asarray(APART, jnp.float32))
  assert d0.ncon == 0 and not np.any(np.asarray(dx0._impl.contact.dist) < 0)
  np.testing.assert_array_equal(np.asarray(dx0.sensordata), 0.0)


def test_touch_values_normalised():
  params = ENV.default_params()
  dx = _forward()(jnp.asarray(PRESSED, jnp.float32))
  state = ENV.reset(params, jax.random.key(0))
  pressed = state._replace(touch=jnp.asarray(dx.sensordata).reshape(2, 4))
  values = np.asarray(ENV.touch_values(params, pressed))
  assert np.all((values >= 0) & (values <= 1)) and values.max() > 0.1
  np.testing.assert_array_equal(ENV.touch_values(params, state), 0.0)
  obs = np.asarray(ENV.observe(params, pressed))
  np.testing.assert_allclose(obs[12:16], values[0])
  np.testing.assert_allclose(obs[28:32], values[1])
  np.testing.assert_allclose(obs[2:4], [200.0, 200.0])
  obs24 = BottleCap(touch=False).observe(params, pressed)
  np.testing.assert_allclose(obs24, np.concatenate([obs[:12], obs[16:28]]))


# --- dynamics ------------------------------------------------------------------------------


def test_press_then_move_tangentially_unscrews_the_cap():
  _, (states, rewards, obs) = _default_run()
  cap = states.cap_angle
  # Positive abduction of both fingers with the pads pressed: counter-clockwise = unscrewing.
  assert cap[0, -1] > 0.3, cap[0]
  assert cap[1, -1] < -0.3, cap[1]  # negative abduction tightens
  # Pressed: touch non-zero after PRESS; the never-pressed fingers feel nothing, cap still.
  assert states.touch[0, 0].max() > 0.1
  np.testing.assert_array_equal(states.touch[2], 0.0)
  np.testing.assert_allclose(cap[2], 0.0, atol=1e-6)
  # r_t = Δφ (rad); the sum is the total rotation.
  phi = np.concatenate([np.zeros((B, 1)), cap], axis=1)
  np.testing.assert_allclose(rewards, np.diff(phi, axis=1), atol=1e-6)


def test_batch_shapes_ranges_and_finiteness():
  params, (states, rewards, obs) = _default_run()
  assert obs.shape == (B, T, 32) and rewards.shape == (B, T)
  assert np.all(np.isfinite(obs)) and np.all(np.isfinite(rewards))
  p = states.pressure
  assert p.min() >= 100e3 - 1e-3 and p.max() <= 300e3 + 1e-3
  touch = obs[..., np.r_[12:16, 28:32]]
  assert np.all((touch >= 0) & (touch <= 1))
  # Invalid first actions hold every valve: the pressures stay at 200 kPa in step 0.
  np.testing.assert_allclose(p[4:6, 0], 200e3, rtol=1e-6)


def test_success_stops_the_episode():
  params = ENV.default_params()._replace(success_angle=jnp.float32(0.1))
  states, rewards, _ = jax.tree.map(
    np.asarray, _rollouts(params, _batch(ENV.reset(params, jax.random.key(0))), _actions()))
  done = states.done[0]
  t_done = int(np.argmax(done))
  assert done[-1] and states.cap_angle[0, t_done] >= 0.1
  np.testing.assert_array_equal(rewards[0, t_done + 1:], 0.0)
  np.testing.assert_array_equal(states.cap_angle[0, t_done:], states.cap_angle[0, t_done])
  assert abs(rewards[0].sum() - states.cap_angle[0, -1]) < 1e-6
  assert not states.done[2].any()


# --- the decision period, the action time and the reward scale ----------------------------

GOLDEN = os.path.join(os.path.dirname(__file__), "data", "bottle_cap_default_rollout.npz")


def test_defaults_match_the_recorded_rollout():
  """`BottleCap()` behaves as before the timing and scale became arguments: the rollout of
  `_default_run` against the one recorded with the code of commit e782bfb
  (tests/data/make_bottle_cap_default_rollout.py), at the tests' XLA level -O1. A recording
  from one machine: another x86 CPU may compile the contact physics with other roundings (FMA,
  vector width), so the floats are compared to float32 rounding over 50 steps, not to the bit
  (docs/testing.md); integer and boolean leaves stay exact."""
  _, (states, rewards, obs) = _default_run()
  golden = np.load(GOLDEN)

  def close(got, want, name):
    got, want = np.asarray(got), np.asarray(want)
    if np.issubdtype(want.dtype, np.floating):
      np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5, err_msg=name)
    else:
      np.testing.assert_array_equal(got, want, err_msg=name)

  close(rewards, golden["rewards"], "rewards")
  close(obs, golden["obs"], "obs")
  for name, value in states._asdict().items():
    close(value, golden[f"state_{name}"], name)
  # The static pieces: the same env, spec threshold and params as before.
  assert ENV == BottleCap(control_period=0.25, action_time=0.25, reward_scale=1.0)
  assert (ENV.substeps, ENV.valve_substeps) == (125, 125)
  assert ENV.spec.success_threshold == 2 * math.pi / 3 - 1e-6
  assert float(ENV.default_params().reward_scale) == 1.0


def _counted_step(env, action, monkeypatch):
  """One jitted `env.step` from reset, counting the physics substeps it runs: every
  `mjx_step` and the valve command and pressure of every `valve_step`, recorded by host
  callbacks (traced once inside the substep scan, called once per substep)."""
  calls, commands, pressures = [], [], []
  mjx_step, valve_step = bc.mjx_step, bc.valve_step

  def counting_mjx_step(model, data, force):
    jax.debug.callback(lambda: calls.append(1))
    return mjx_step(model, data, force)

  def recording_valve_step(muscles, pressure, command, timestep):
    jax.debug.callback(lambda c, p: (commands.append(np.asarray(c)), pressures.append(np.asarray(p))),
                       command, pressure, ordered=True)
    return valve_step(muscles, pressure, command, timestep)

  monkeypatch.setattr(bc, "mjx_step", counting_mjx_step)
  monkeypatch.setattr(bc, "valve_step", recording_valve_step)
  params = env.default_params()
  state, reward = jax.jit(env.step)(params, env.reset(params, jax.random.key(0)), jnp.int32(action))
  jax.effects_barrier()
  return jax.tree.map(np.asarray, state), np.asarray(reward), len(calls), np.stack(commands), np.stack(pressures)


# Inflate the MCP raiser and deflate its lowerer on both fingers: pressures move every substep
# while the valves act (300 kPa is not reached within 0.25 s from 200 kPa).
MOVE = bc.encode_action(o("mcp", 1, -1), o("mcp", 1, -1))


def test_decision_period_sets_the_physics_steps_and_the_hold_keeps_valves_neutral(monkeypatch):
  thesis = BottleCap(**bc.THESIS_TIMING)
  assert (thesis.control_period, thesis.action_time) == (0.8, 0.25)
  default_state, _, default_calls, default_cmd, _ = _counted_step(ENV, MOVE, monkeypatch)
  state, _, calls, cmd, pressure = _counted_step(thesis, MOVE, monkeypatch)
  # Counted: 0.25 s / 2 ms = 125 substeps by default, 0.8 s / 2 ms = 400 at the thesis's 1.25 Hz.
  assert default_calls == len(default_cmd) == 125
  assert calls == len(cmd) == 400 == thesis.substeps
  table = bc.action_table()[MOVE]
  assert np.count_nonzero(table) == 4
  np.testing.assert_array_equal(default_cmd, np.broadcast_to(table, (125, 12)))
  # The valves act for the first 0.25 s (125 substeps), then hold: every command 0 ...
  np.testing.assert_array_equal(cmd[:125], np.broadcast_to(table, (125, 12)))
  np.testing.assert_array_equal(cmd[125:], 0)
  # ... so the pressures change while they act and stay where the action left them.
  assert np.all(np.abs(np.diff(pressure[:126, table != 0], axis=0)) > 0)
  np.testing.assert_array_equal(pressure[126:], np.broadcast_to(pressure[125], (274, 12)))
  np.testing.assert_array_equal(state.pressure, pressure[125])
  # Same valve flow as the default step's 125 substeps (two programs: to float32 rounding).
  np.testing.assert_allclose(state.pressure, default_state.pressure, rtol=1e-6)
  # The joints keep moving in the hold phase under the held pressures.
  assert not np.allclose(state.theta, default_state.theta, atol=1e-4)


def test_reward_scale_multiplies_the_reward_exactly():
  params, (states, rewards, _) = _default_run()
  scale = bc.IMAGE_UNITS_PER_RADIAN
  scaled = params._replace(reward_scale=jnp.float32(scale))
  s2, r2, _ = jax.tree.map(np.asarray, _rollouts(scaled, _batch(ENV.reset(scaled, jax.random.key(0))), _actions()))
  # The same program with another reward_scale leaf: the physics is unchanged and
  # r = scale·Δφ is one float32 multiplication of the same Δφ (exact by construction).
  np.testing.assert_array_equal(s2.cap_angle, states.cap_angle)
  np.testing.assert_array_equal(r2, np.float32(scale) * rewards)
  assert np.abs(r2).max() > 1.0  # the rollout turns the cap: the check is not on zeros


def test_image_units_read_from_the_success_criterion():
  # 18 image units <-> 120 degrees: 27/pi per radian, and a 120-degree turn scores 18.
  assert bc.IMAGE_UNITS_PER_RADIAN == pytest.approx(27 / math.pi, rel=1e-15)
  assert bc.IMAGE_UNITS_PER_RADIAN * math.radians(120) == pytest.approx(18.0, rel=1e-15)
  env = BottleCap(reward_scale=bc.IMAGE_UNITS_PER_RADIAN, **bc.THESIS_TIMING)
  assert float(env.default_params().reward_scale) == np.float32(27 / math.pi)
  # The spec's threshold is 120 degrees in the env's units (less the 1e-6 rad tolerance).
  assert env.spec.success_threshold == pytest.approx(18.0 - 27 / math.pi * 1e-6, rel=1e-15)
  assert env != ENV and env.spec.obs_size == ENV.spec.obs_size


@pytest.mark.parametrize("kwargs, match", [
  (dict(control_period=0.0), "control_period must be finite and > 0"),
  (dict(control_period=-0.8), "control_period must be finite and > 0"),
  (dict(control_period=float("nan")), "control_period must be finite and > 0"),
  (dict(control_period=float("inf")), "control_period must be finite and > 0"),
  (dict(control_period="0.8"), "control_period must be a float"),
  (dict(control_period=0.8001), "control_period = 0.8001 s must be a whole number of timesteps"),
  (dict(control_period=0.8, action_time=0.0), "action_time must be finite and > 0"),
  (dict(control_period=0.8, action_time=-0.25), "action_time must be finite and > 0"),
  (dict(control_period=0.8, action_time=0.9), r"action_time \(0.9 s\) must be <= control_period \(0.8 s\)"),
  (dict(control_period=0.8, action_time=0.2501), "action_time = 0.2501 s must be a whole number"),
  (dict(reward_scale=0.0), "reward_scale must be a finite number > 0"),
  (dict(reward_scale=-8.6), "reward_scale must be a finite number > 0"),
  (dict(reward_scale=float("nan")), "reward_scale must be a finite number > 0"),
  (dict(reward_scale=float("inf")), "reward_scale must be a finite number > 0"),
  (dict(reward_scale=True), "reward_scale must be a finite number > 0"),
  (dict(reward_scale="8.6"), "reward_scale must be a finite number > 0"),
])
def test_bad_timing_and_reward_scale_refused(kwargs, match):
  with pytest.raises(ValueError, match=match):
    BottleCap(**kwargs)


# --- errors and registry -------------------------------------------------------------------


@pytest.mark.parametrize("kwargs, match", [
  (dict(touch="yes"), "touch must be a bool"),
  (dict(touch=1), "touch must be a bool"),
  (dict(control_period=0.003), "whole number of timesteps"),
  (dict(action_time=0.5), "must be <= control_period"),
])
def test_invalid_construction_raises(kwargs, match):
  with pytest.raises(ValueError, match=match):
    make_env("bottle_cap", **kwargs)


@pytest.mark.parametrize("field, value, match", [
  ("init_pressure", np.full(12, 350e3, np.float32), "init_pressure"),
  ("init_pressure", np.full(4, 200e3, np.float32), "init_pressure"),
  ("init_theta", np.array([0.5, 0.5, 0.7, 0, 0.5, 0.7], np.float32), "init_theta"),
  ("touch_scale", np.float32(0.0), "touch_scale"),
  ("cap_frictionloss", np.float32(-1.0), "cap_frictionloss"),
  ("success_angle", np.float32(0.0), "success_angle"),
  ("reward_scale", np.float32(0.0), "reward_scale"),
  ("reward_scale", np.float32(np.nan), "reward_scale"),
])
def test_bad_params_raise(field, value, match):
  params = ENV.default_params()._replace(**{field: jnp.asarray(value)})
  with pytest.raises(ValueError, match=match):
    ENV.reset(params, jax.random.key(0))


def test_bad_action_helpers_raise():
  with pytest.raises(ValueError, match="joint must be one of"):
    bc.option("wrist", 1, -1)
  with pytest.raises(ValueError, match="without"):
    bc.option("pip", 0, 0)
  with pytest.raises(ValueError, match="option0"):
    bc.encode_action(25, 0)


def test_registry():
  import envs_mjx

  assert "bottle_cap" in envs_mjx.registered_envs()
  assert make_env("bottle_cap") == ENV and hash(make_env("bottle_cap")) == hash(ENV)
  assert make_env("bottle_cap", touch=False) != ENV
