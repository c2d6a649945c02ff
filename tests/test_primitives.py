"""DMP primitives as DPP's action set (envs_mjx.primitives; thesis ch. 6, Appendix A)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_mjx
from envs_mjx import primitives as prim
from envs_mjx.reacher import ACTION_UNIT, Reacher


@pytest.fixture(scope="module")
def built():
  base = Reacher(2, angles="absolute", kinematics="analytic")
  movements, demos = prim.reacher_primitives(2)
  env = prim.PrimitiveActions(base, movements, 10)
  return base, env, movements, demos


def test_spec_is_net_displacement_and_shorter_horizon(built):
  base, env, movements, _ = built
  spec = env.spec
  assert spec.num_actions == 25 and spec.horizon == base.spec.horizon // 10 == 10
  np.testing.assert_allclose(spec.action_table, (movements[:, -1] - movements[:, 0]) / ACTION_UNIT)
  # the zero move sits at the origin of the action encoding, the ±20° moves at ≈ ±4 (20°/5°)
  assert np.any(np.all(spec.action_table == 0.0, axis=1))
  assert np.abs(spec.action_table).max() == pytest.approx(4.0, abs=0.02)
  assert spec.test_metric == "last" and spec.obs_size == 2


def test_dmp_reproduces_its_demonstration(built):
  """A DMP per joint (A.3–A.4 fit, A.1 rollout from rest) stays within 5 % of the move
  size of the minimum-jerk demonstration at every sample and ends within 0.5 %."""
  _, _, movements, demos = built
  size = np.abs(demos[:, -1]).max(axis=1)
  moving = size > 0
  err = np.abs(movements - demos).max(axis=(1, 2))
  end = np.abs(movements[:, -1] - demos[:, -1]).max(axis=1)
  assert np.all(err[moving] <= 0.05 * size[moving])
  assert np.all(end[moving] <= 0.005 * size[moving])
  np.testing.assert_allclose(movements[~moving], 0.0, atol=1e-6)  # the zero move stays put
  # the increments reproduce the demonstration's increments (the quantity the env tracks)
  d_err = np.abs(np.diff(movements, axis=1) - np.diff(demos, axis=1)).max(axis=(1, 2))
  assert np.all(d_err[moving] <= 0.02 * size[moving])


def test_step_equals_base_inner_steps_by_hand(built):
  base, env, _, _ = built
  params = env.default_params()
  bp = params.base
  deltas = np.stack([np.asarray(base.delta(bp, a)) for a in range(base.spec.num_actions)])
  wp = np.asarray(params.waypoints)
  step = jax.jit(env.step)
  base_step = jax.jit(base.step)
  state = env.reset(params, jax.random.key(0))
  for k in [24, 20, 13, 3, 12, 7]:  # a macro-step sequence
    theta0 = np.asarray(state.theta)
    ref = state
    for t in range(env.steps_per_action):
      err = np.asarray(ref.theta)[None] + deltas - (theta0 + wp[k, t + 1])[None]
      a = int(np.argmin((err * err).sum(1)))
      ref, r_ref = base_step(bp, ref, a)
    state, r = step(params, state, k)
    # Two programs (env.step's scan against base.step per inner step, its action picked in
    # NumPy) agree to float32 rounding only, which differs with the CPU (FMA, threads). A
    # diagonal move ties two base actions exactly (which joint goes first); rounding may
    # break the tie either way and reach the same θ by the other order. So: 16 float32 ulps
    # at 1.0 (8 at |θ| = π, ≈ 1.9e-6 rad; links are 1/n m, so the same in metres for the end
    # effector). A wrong inner action is off by a whole increment, 0.0875 rad.
    tol = 16 * np.finfo(np.float32).eps
    np.testing.assert_allclose(np.asarray(state.theta), np.asarray(ref.theta), rtol=0, atol=tol)
    np.testing.assert_allclose(np.asarray(state.end_effector), np.asarray(ref.end_effector), rtol=0, atol=tol)
    # the reward of the last inner step, −c‖p − target‖²: p's error amplified by 2/‖p − target‖
    np.testing.assert_allclose(float(r), float(r_ref), rtol=1e-5)


def test_primitives_land_on_their_net_displacement(built):
  """From rest, every primitive's tracked movement ends at its displacement (within the
  DMP's endpoint error): the one-joint-per-step base actions catch up in the hold."""
  base, env, _, _ = built
  params = env.default_params()
  s0 = env.reset(params, jax.random.key(0))
  final, _, _ = jax.jit(jax.vmap(env.inner_actions, in_axes=(None, None, 0)))(params, s0, jnp.arange(25))
  np.testing.assert_allclose(np.asarray(final.theta), env.spec.action_table * ACTION_UNIT, atol=2e-3)


def test_jit_vmap_and_registry(built):
  _, env, _, _ = built
  params = env.default_params()
  keys = jax.random.split(jax.random.key(1), 4)
  states = jax.vmap(env.reset, in_axes=(None, 0))(params, keys)
  actions = jnp.array([0, 5, 24, 12])
  vs, vr = jax.jit(jax.vmap(env.step, in_axes=(None, 0, 0)))(params, states, actions)
  for i in range(4):
    s, r = jax.jit(env.step)(params, jax.tree.map(lambda x: x[i], states), actions[i])
    np.testing.assert_allclose(np.asarray(vs.theta[i]), np.asarray(s.theta), atol=1e-7)
    np.testing.assert_allclose(float(vr[i]), float(r), rtol=1e-6)
  assert vr.shape == (4,) and jax.vmap(env.observe, in_axes=(None, 0))(params, vs).shape == (4, 2)
  made = envs_mjx.make_env("reacher_primitives", dof=2)
  assert made == env and hash(made) == hash(env)
  assert "reacher_primitives" in envs_mjx.registered_envs()


def test_out_of_range_action_runs_the_zero_move(built):
  _, env, _, _ = built
  params = env.default_params()
  s0 = env.reset(params, jax.random.key(0))
  s1, _ = jax.jit(env.step)(params, s0, 24)
  for bad in (-1, 25):
    s2, _ = jax.jit(env.step)(params, s1, bad)
    # bit-equal by construction: every inner step picks the stop action, θ + 0.0 = θ
    np.testing.assert_array_equal(np.asarray(s2.theta), np.asarray(s1.theta))


def test_bad_input_names_the_argument(built):
  base, _, movements, _ = built
  for bad in (0, -3, 1.5, True):
    with pytest.raises(ValueError, match="steps_per_action"):
      prim.PrimitiveActions(base, movements, bad)
  with pytest.raises(ValueError, match="steps_per_action"):
    prim.PrimitiveActions(base, movements, 101)  # longer than the base horizon
  with pytest.raises(ValueError, match="trajectories"):
    prim.PrimitiveActions(base, np.zeros((0, 11, 2)), 10)
  with pytest.raises(ValueError, match="trajectories"):
    prim.PrimitiveActions(base, movements[:, :, :1], 10)  # wrong number of joints
  with pytest.raises(ValueError, match="sizes"):
    prim.reacher_primitives(2, sizes=())
  with pytest.raises(ValueError, match="mode"):
    prim.reacher_primitives(2, mode="diagonal")
  with pytest.raises(ValueError, match="steps_per_action"):
    prim.reacher_primitives(2, steps_per_action=0)
