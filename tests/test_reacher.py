"""Tests of the n-DOF planar reacher (envs_mjx/reacher.py, thesis §5.2.1).

References: a float64 NumPy forward kinematics written as a chain of 2-D rotations (not
the cumulative-angle formula of the analytic backend) and MuJoCo C (`mj_kinematics` on the
same MJCF and qpos). Tolerance 1e-5 (float32 JAX against float64 references).

Compile time budget (this CPU, docs/reference/design_notes.md): `mjx.kinematics` takes ~1 s to compile at n = 2,
~2 s at n = 5, ~4 s at n = 10, 13–27 s at n = 20 and 30–45 s at n = 40, so MJX is checked
at n ≤ 10, and n = 20, 40 only with the analytic backend against NumPy and MuJoCo C (the
two backends agree at n ≤ 10 here; at n = 20 they were measured within 6e-7). Jitted
helpers take the env as a static argument, so tests on equal envs and shapes share one
compilation; actions are passed as strongly typed int32 for the same reason.
"""

import functools
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs_mjx
from envs_mjx import Reacher, ReacherParams, ReacherState, make_env, reacher_mjcf
from envs_mjx import reacher as reacher_module

TOL = 1e-5
TARGET = np.array([0.6830, 0.0])


def _numpy_fk(theta, angles):
  """End effector [2] by chaining 2-D rotations and link offsets (float64)."""
  theta = np.asarray(theta, np.float64)
  n = theta.shape[0]
  qpos = theta if angles == "relative" else np.diff(theta, prepend=0.0)
  rot, pos = np.eye(2), np.zeros(2)
  for q in qpos:
    c, s = math.cos(q), math.sin(q)
    rot = rot @ np.array([[c, -s], [s, c]])
    pos = pos + rot @ np.array([1.0 / n, 0.0])
  return pos


def _mujoco_c_fk(theta, angles):
  """End effector [2] from MuJoCo C's mj_kinematics on the generated MJCF."""
  theta = np.asarray(theta, np.float64)
  m = mujoco.MjModel.from_xml_string(reacher_mjcf(theta.shape[0], angles=angles))
  d = mujoco.MjData(m)
  d.qpos[:] = theta if angles == "relative" else np.diff(theta, prepend=0.0)
  mujoco.mj_kinematics(m, d)
  return d.site_xpos[m.site("end_effector").id, :2].copy()


def _random_theta(n, batch, seed=0):
  rng = np.random.default_rng(seed + 1000 * n)
  return rng.uniform(-np.pi / 2, np.pi / 2, (batch, n))


@functools.partial(jax.jit, static_argnums=0)
def _ee_batch(env, theta):
  return jax.vmap(env.end_effector)(theta)


@functools.partial(jax.jit, static_argnums=0)
def _reset(env, params, key):
  return env.reset(params, key)


@functools.partial(jax.jit, static_argnums=0)
def _step(env, params, state, action):
  return env.step(params, state, action)


@functools.partial(jax.jit, static_argnums=0)
def _step_observe_batch(env, params, state, action):
  state, r = jax.vmap(env.step, in_axes=(None, 0, 0))(params, state, action)
  return state, r, jax.vmap(env.observe, in_axes=(None, 0))(params, state)


def _state(env, theta):
  """A state at θ; its end effector from the (cheap, eager) analytic backend."""
  theta = jnp.asarray(theta, jnp.float32)
  analytic = Reacher(env.dof, angles=env.angles, kinematics="analytic")
  return ReacherState(theta=theta, end_effector=analytic.end_effector(theta))


# --- the MJCF ------------------------------------------------------------------------


@pytest.mark.parametrize("angles", ["relative", "absolute"])
@pytest.mark.parametrize("n", [1, 2, 7, 40])
def test_mjcf_structure(n, angles):
  m = mujoco.MjModel.from_xml_string(reacher_mjcf(n, angles=angles))
  limit = np.pi / 2 if angles == "relative" else np.pi
  assert (m.njnt, m.nq, m.nv, m.nbody, m.nsite) == (n, n, n, n + 1, 1)
  assert np.all(m.jnt_type == mujoco.mjtJoint.mjJNT_HINGE)
  np.testing.assert_allclose(m.jnt_axis, np.tile([0.0, 0.0, 1.0], (n, 1)))
  assert np.all(m.jnt_limited == 1)
  np.testing.assert_allclose(m.jnt_range, np.tile([-limit, limit], (n, 1)))
  assert m.opt.jacobian == mujoco.mjtJacobian.mjJAC_SPARSE
  np.testing.assert_allclose(m.body_pos[1], 0.0)  # base at the origin
  np.testing.assert_allclose(m.body_pos[2:, 0], 1.0 / n)  # links of 1/n m
  np.testing.assert_allclose(m.site_pos[0], [1.0 / n, 0.0, 0.0])  # tip of the last link
  assert m.site_bodyid[0] == n


# --- validation ----------------------------------------------------------------------


@pytest.mark.parametrize("dof", [0, -3, 41, 100, 2.0, True, "5"])
def test_invalid_dof_raises_before_any_build(dof, monkeypatch):
  def fail(*args, **kwargs):
    raise AssertionError("a model was built before the dof check")

  monkeypatch.setattr(reacher_module, "_mj_model", fail)
  monkeypatch.setattr(reacher_module, "_mjx_model_and_data", fail)
  monkeypatch.setattr(reacher_module.mjx, "put_model", fail)
  with pytest.raises(ValueError, match=r"dof.*\[1, 40\]"):
    Reacher(dof)
  with pytest.raises(ValueError, match=r"dof.*\[1, 40\]"):
    make_env("reacher", dof=dof)
  with pytest.raises(ValueError, match=r"dof.*\[1, 40\]"):
    reacher_mjcf(dof)


def test_invalid_options_raise():
  with pytest.raises(ValueError, match="angles"):
    Reacher(2, angles="cumulative")
  with pytest.raises(ValueError, match="kinematics"):
    Reacher(2, kinematics="mujoco")
  with pytest.raises(ValueError, match="unknown env"):
    make_env("no-such-env")


# --- forward kinematics against NumPy and MuJoCo C -----------------------------------


@pytest.mark.parametrize(
  "n, kinematics, angles",
  [(n, "mjx", a) for n in (2, 5, 10) for a in ("relative", "absolute")]
  + [(n, "analytic", a) for n in (2, 5, 10, 20, 40) for a in ("relative", "absolute")],
)
def test_end_effector_matches_numpy_and_mujoco_c(n, kinematics, angles):
  env = Reacher(n, angles=angles, kinematics=kinematics)
  theta = _random_theta(n, 32)
  got = np.asarray(_ee_batch(env, jnp.asarray(theta, jnp.float32)))
  assert got.dtype == np.float32 and got.shape == (32, 2)
  ref_np = np.stack([_numpy_fk(t, angles) for t in theta])
  ref_c = np.stack([_mujoco_c_fk(t, angles) for t in theta])
  np.testing.assert_allclose(ref_np, ref_c, atol=1e-12)  # the two references agree
  np.testing.assert_allclose(got, ref_np, atol=TOL, rtol=0)
  np.testing.assert_allclose(got, ref_c, atol=TOL, rtol=0)


@pytest.mark.parametrize("angles", ["relative", "absolute"])
@pytest.mark.parametrize("n", [2, 5, 10])
def test_backends_agree(n, angles):
  theta = jnp.asarray(_random_theta(n, 32), jnp.float32)  # same shapes: cached compiles
  ee_mjx = _ee_batch(Reacher(n, angles=angles, kinematics="mjx"), theta)
  ee_analytic = _ee_batch(Reacher(n, angles=angles, kinematics="analytic"), theta)
  np.testing.assert_allclose(ee_mjx, ee_analytic, atol=TOL, rtol=0)


@pytest.mark.parametrize("kinematics", ["mjx", "analytic"])
def test_float64_matches_mujoco_c(x64, kinematics):
  env = Reacher(5, angles="absolute", kinematics=kinematics)
  params = env.default_params()
  assert all(leaf.dtype == jnp.float64 for leaf in params)
  theta = _random_theta(5, 16, seed=7)
  got = np.asarray(_ee_batch(env, jnp.asarray(theta)))
  assert got.dtype == np.float64
  ref_c = np.stack([_mujoco_c_fk(t, "absolute") for t in theta])
  np.testing.assert_allclose(got, ref_c, atol=1e-12, rtol=0)
  small = Reacher(2, kinematics=kinematics)  # dtypes of reset/step (cheap compiles)
  state = _reset(small, params, jax.random.key(0))
  for action in (jnp.asarray(3, jnp.int32), jnp.asarray(3, jnp.int64)):
    state, r = _step(small, params, state, action)
    assert state.theta.dtype == state.end_effector.dtype == r.dtype == jnp.float64


# --- the two angle conventions -------------------------------------------------------


def test_angle_conventions_differ_and_map_by_differences():
  theta = np.array([0.4, -0.3, 1.2])
  rel = Reacher(3, angles="relative", kinematics="analytic")
  ab = Reacher(3, angles="absolute", kinematics="analytic")
  np.testing.assert_allclose(rel.qpos(theta), theta)
  np.testing.assert_allclose(ab.qpos(theta), [0.4, -0.7, 1.5], atol=1e-6)
  # absolute angles θ are the cumulative sums of relative ones.
  np.testing.assert_allclose(
    ab.end_effector(jnp.asarray(np.cumsum(theta), jnp.float32)),
    rel.end_effector(jnp.asarray(theta, jnp.float32)),
    atol=1e-6,
  )


@pytest.mark.parametrize("kinematics", ["mjx", "analytic"])
def test_absolute_two_dof_reaches_target(kinematics):
  env = Reacher(2, angles="absolute", kinematics=kinematics)
  params = env.default_params()
  a = math.acos(0.6830)
  theta = jnp.asarray([[a, -a]], jnp.float32)
  r = env.reward(params, _ee_batch(env, theta)[0])
  assert r > -1e-6


def test_relative_two_dof_cannot_reach_target():
  env = Reacher(2, angles="relative", kinematics="analytic")
  params = env.default_params()
  grid = np.linspace(-np.pi / 2, np.pi / 2, 721)
  theta = np.stack(np.meshgrid(grid, grid, indexing="ij"), -1).reshape(-1, 2)
  ee = _ee_batch(env, jnp.asarray(theta, jnp.float32))
  r = np.asarray(jax.vmap(env.reward, in_axes=(None, 0))(params, ee))
  best = (np.sqrt(0.5) - 0.6830) ** 2 * -1000.0  # elbow at ±π/2: |p| = √2/2
  assert abs(best - (-0.5812)) < 1e-3
  np.testing.assert_allclose(r.max(), best, rtol=1e-3)
  assert np.isclose(abs(theta[r.argmax(), 1]), np.pi / 2)  # only at the elbow's limit
  assert np.all(np.linalg.norm(np.asarray(ee), axis=1) > np.sqrt(0.5) - 1e-6)


# --- the step budget: can a 100-step rollout reach the target at all? ----------------


def _moves(theta):
  """Single-joint actions taking θ = 0 to `theta` (on the 0.0175 lattice): 5° moves first."""
  actions = []
  for i, t in enumerate(np.asarray(theta)):
    k_small = int(round(abs(t) / 0.0175))
    big, small = divmod(k_small, 5)
    sign = t >= 0
    actions += [4 * i + (3 if sign else 0)] * big + [4 * i + (2 if sign else 1)] * small
  return actions


def _fk_np(theta, angles):
  phi = np.cumsum(theta, -1) if angles == "relative" else theta
  return np.stack([np.cos(phi).sum(-1), np.sin(phi).sum(-1)], -1) / theta.shape[-1]


def _scripted_reach(n, angles):
  """A configuration on the action lattice that succeeds, found by a small grid search.

  absolute: m links bent alternately to ±b (symmetric, so p_y = 0), m the smallest even
  number with cos b ≥ 0; relative: bends at joints 0, n/3, 2n/3 (0 and 1 at n = 2) to
  (−c, b, b), b and c on the lattice, the best of the grid."""
  lattice = np.arange(0, 91) * 0.0175  # 0 … 1.575 rad
  lattice = lattice[lattice <= np.pi / 2]
  if angles == "absolute":
    m = 2 * math.ceil(n * (1 - TARGET[0]) / 2)
    theta = np.zeros((lattice.size, n))
    theta[:, :m:2], theta[:, 1:m:2] = lattice[:, None], -lattice[:, None]
  else:
    joints = (0, 1) if n == 2 else (0, round(n / 3), round(2 * n / 3))
    b, c = np.meshgrid(lattice, lattice, indexing="ij")
    theta = np.zeros(b.shape + (n,))
    theta[..., joints[0]] = -c
    for j in joints[1:]:
      theta[..., j] = b
    theta = theta.reshape(-1, n)
  reward = -1000.0 * ((_fk_np(theta, angles) - TARGET) ** 2).sum(-1)
  return theta[reward.argmax()]


@functools.partial(jax.jit, static_argnums=0)
def _run_actions(env, params, actions):
  """Step `env` from reset through `actions`; returns every state and reward."""
  def body(state, a):
    state, reward = env.step(params, state, a)
    return state, (state, reward)
  return jax.lax.scan(body, env.reset(params, jax.random.key(0)), actions)[1]


@pytest.mark.parametrize("n, angles", [(2, "absolute"), (5, "absolute"), (10, "absolute"),
                                       (2, "relative"), (10, "relative"), (20, "relative"),
                                       (40, "relative")])
def test_scripted_reach_within_the_horizon(n, angles):
  """The task is solvable within J = 100 steps where the bound allows it: a scripted
  single-joint action sequence, run through `Reacher.step`, ends with reward > −1, in at
  least `success_step_bound` steps."""
  env = Reacher(n, angles=angles, kinematics="analytic")
  actions = _moves(_scripted_reach(n, angles))
  bound = reacher_module.success_step_bound(n, angles)
  assert bound <= len(actions) <= env.spec.horizon
  stop = 4 * n
  padded = jnp.asarray(actions + [stop] * (env.spec.horizon - len(actions)), jnp.int32)
  _, rewards = _run_actions(env, env.default_params(), padded)
  assert rewards[-1] > env.spec.success_threshold
  assert np.all(np.asarray(rewards[: bound - 1]) <= env.spec.success_threshold)  # not before the bound


def test_success_step_bound_values():
  bound = reacher_module.success_step_bound
  assert [bound(n, "absolute") for n in (2, 5, 10, 20, 40)] == [11, 26, 52, 103, 205]
  assert all(bound(n, "relative") == 4 for n in (2, 10, 40))
  with pytest.raises(ValueError, match="angles"):
    bound(5, "polar")


@pytest.mark.parametrize("n, angles", [(20, "absolute"), (10, "relative")])
def test_one_step_moves_the_tip_at_most_the_bound_allows(n, angles):
  """The premises of `success_step_bound`, on the real step over random actions: one step
  moves the tip by at most Δ/n (absolute: one link of length 1/n turns by ≤ Δ) or Δ
  (relative: the rest of the arm turns about one joint), and Σ|θ_i| grows by at most Δ."""
  env = Reacher(n, angles=angles, kinematics="analytic")
  actions = jax.random.randint(jax.random.key(4), (200,), 0, env.spec.num_actions, jnp.int32)
  states, _ = _run_actions(env, env.default_params(), actions)
  tips = np.concatenate([[[1.0, 0.0]], np.asarray(states.end_effector)])
  moved = np.linalg.norm(np.diff(tips, axis=0), axis=1)
  limit = 0.0875 / n if angles == "absolute" else 0.0875
  assert moved.max() <= limit * (1 + 1e-4)
  assert moved.max() > 0.5 * limit  # the premise is nearly attained, not vacuous
  l1 = np.abs(np.asarray(states.theta)).sum(1)
  assert np.all(l1 <= 0.0875 * np.arange(1, 201) + 1e-5)


# --- reward, clipping, stop, actions -------------------------------------------------


def test_action_table():
  n = 3
  env = Reacher(n, kinematics="analytic")
  table = env.spec.action_table
  assert table.shape == (4 * n + 1, n) and env.spec.num_actions == 13
  assert env.spec.action_dim == n
  expected = np.zeros((13, 3))
  for i in range(n):
    expected[4 * i : 4 * i + 4, i] = [-1.0, -0.2, 0.2, 1.0]
  np.testing.assert_allclose(table, expected)
  # the table is the action's increment / 0.0875, as step applies it.
  params = env.default_params()
  deltas = jax.vmap(env.delta, in_axes=(None, 0))(params, jnp.arange(13))
  np.testing.assert_allclose(np.asarray(deltas) / 0.0875, table, atol=1e-6)
  np.testing.assert_allclose(
    np.asarray(deltas)[:4, 0], [-0.0875, -0.0175, 0.0175, 0.0875], atol=1e-7
  )
  # spec
  assert env.spec.name == "reacher-3" and env.spec.obs_size == 3
  np.testing.assert_array_equal(env.spec.obs_scale, np.ones(3))
  assert env.spec.horizon == 100 and env.spec.success_threshold == -1.0
  assert env.spec.test_metric == "last"
  assert Reacher(3, angles="absolute").spec.name == "reacher-3-absolute"


@pytest.mark.parametrize("kinematics", ["mjx", "analytic"])
def test_reward_after_the_move_matches_formula(kinematics):
  env = Reacher(5, kinematics=kinematics)
  params = env.default_params()
  state = _reset(env, params, jax.random.key(0))
  np.testing.assert_array_equal(state.theta, np.zeros(5))
  np.testing.assert_allclose(state.end_effector, [1.0, 0.0], atol=1e-6)
  theta = np.zeros(5)
  rng = np.random.default_rng(3)
  for a in rng.integers(0, 21, 15):
    state, r = _step(env, params, state, jnp.asarray(a, jnp.int32))
    if a < 20:
      theta[a // 4] += [-0.0875, -0.0175, 0.0175, 0.0875][a % 4]
    theta = np.clip(theta, -np.pi / 2, np.pi / 2)
    np.testing.assert_allclose(state.theta, theta, atol=1e-6)
    p = _numpy_fk(theta, "relative")
    np.testing.assert_allclose(state.end_effector, p, atol=TOL)
    np.testing.assert_allclose(r, -1000.0 * np.sum((p - TARGET) ** 2), rtol=1e-4, atol=1e-3)
    assert r.shape == () and r.dtype == jnp.float32


@pytest.mark.parametrize("angles", ["relative", "absolute"])
def test_clipping_at_limits(angles):
  env = Reacher(3, angles=angles, kinematics="analytic")
  params = env.default_params()
  state = env.reset(params, jax.random.key(0))
  for _ in range(25):  # 25 · 5° > 90°
    state, _ = _step(env, params, state, jnp.asarray(3, jnp.int32))  # +5° on joint 0
    state, _ = _step(env, params, state, jnp.asarray(8, jnp.int32))  # −5° on joint 2
  half_pi = np.float32(np.pi / 2)
  np.testing.assert_array_equal(state.theta, [half_pi, 0.0, -half_pi])
  again, _ = _step(env, params, state, jnp.asarray(3, jnp.int32))
  np.testing.assert_array_equal(again.theta, state.theta)


@pytest.mark.parametrize("kinematics", ["mjx", "analytic"])
def test_stop_changes_nothing(kinematics):
  env = Reacher(5, kinematics=kinematics)
  params = env.default_params()
  state = _state(env, _random_theta(5, 1)[0])
  stop = env.spec.num_actions - 1
  new, r = _step(env, params, state, jnp.asarray(stop, jnp.int32))
  np.testing.assert_array_equal(new.theta, state.theta)
  np.testing.assert_allclose(new.end_effector, state.end_effector, atol=1e-7)
  np.testing.assert_allclose(r, env.reward(params, state.end_effector), rtol=1e-6)
  np.testing.assert_array_equal(env.spec.action_table[stop], np.zeros(5))


def test_reset_noise():
  env = Reacher(4, kinematics="analytic")
  params = env.default_params()._replace(init_noise=jnp.asarray(0.3, jnp.float32))
  s0 = env.reset(params, jax.random.key(0))
  s1 = env.reset(params, jax.random.key(1))
  assert np.all(np.abs(s0.theta) <= 0.3) and not np.allclose(s0.theta, s1.theta)
  np.testing.assert_allclose(s0.end_effector, _numpy_fk(s0.theta, "relative"), atol=TOL)
  a = env.reset(env.default_params(), jax.random.key(0))
  b = env.reset(env.default_params(), jax.random.key(5))
  np.testing.assert_array_equal(a.theta, b.theta)  # deterministic by default


# --- jit, vmap, hashing --------------------------------------------------------------


@pytest.mark.parametrize("n, kinematics", [(5, "mjx"), (10, "analytic")])
def test_jit_vmap_batch_matches_unbatched(n, kinematics):
  env = Reacher(n, kinematics=kinematics)
  params = env.default_params()
  batch = 1024
  theta = jnp.asarray(_random_theta(n, batch, seed=11), jnp.float32)
  state = ReacherState(theta=theta, end_effector=jnp.zeros((batch, 2), jnp.float32))
  action = jax.random.randint(jax.random.key(2), (batch,), 0, env.spec.num_actions)
  new, r, obs = _step_observe_batch(env, params, state, action)
  assert new.theta.shape == obs.shape == (batch, n) and r.shape == (batch,)
  assert new.end_effector.shape == (batch, 2)
  assert np.all(np.isfinite(r)) and np.all(np.isfinite(obs))
  for i in range(0, batch, 128):
    one = jax.tree.map(lambda x: x[i], state)
    s1, r1 = _step(env, params, one, action[i])
    np.testing.assert_allclose(new.theta[i], s1.theta, atol=1e-7)
    np.testing.assert_allclose(new.end_effector[i], s1.end_effector, atol=1e-6)
    np.testing.assert_allclose(r[i], r1, rtol=1e-5, atol=1e-5)
    # bit-equal by construction: θ' = clip(θ + Δ) is one rounding in any program
    np.testing.assert_array_equal(obs[i], env.observe(params, s1))


def test_env_hashes_by_construction_arguments():
  assert Reacher(5) == Reacher(5) and hash(Reacher(5)) == hash(Reacher(5))
  assert Reacher(5) != Reacher(5, kinematics="analytic")
  assert Reacher(5) != Reacher(5, angles="absolute") and Reacher(5) != Reacher(6)
  traces = []

  @functools.partial(jax.jit, static_argnums=0)
  def f(env, theta):
    traces.append(env)
    return env.end_effector(theta)

  theta = jnp.zeros(3, jnp.float32)
  f(Reacher(3, kinematics="analytic"), theta)
  f(Reacher(3, kinematics="analytic"), theta)  # equal instance: reuses the compile
  assert len(traces) == 1
  f(Reacher(3, angles="absolute", kinematics="analytic"), theta)
  assert len(traces) == 2


# --- every registered environment (Playground style) ---------------------------------


@pytest.mark.parametrize("name", envs_mjx.registered_envs())
def test_every_registered_env(name):
  env = make_env(name)
  spec = env.spec
  params = env.default_params()
  reset = jax.jit(env.reset)
  step = jax.jit(env.step)
  observe = jax.jit(env.observe)
  key, akey = jax.random.split(jax.random.key(0))
  state = reset(params, key)
  shapes = jax.eval_shape(env.reset, params, key)
  obs = observe(params, state)
  assert obs.shape == (spec.obs_size,) and obs.dtype == jnp.float32
  assert spec.action_table.shape == (spec.num_actions, spec.action_dim)
  for a in jax.random.randint(akey, (20,), 0, spec.num_actions):
    state, r = step(params, state, a)
    obs = observe(params, state)
    assert jax.tree.map(lambda x: (x.shape, x.dtype), state) == jax.tree.map(
      lambda x: (x.shape, x.dtype), shapes
    )
    assert r.shape == () and obs.shape == (spec.obs_size,)
    assert np.all(np.isfinite(obs)) and np.isfinite(r)
    assert not any(np.any(np.isnan(x)) for x in jax.tree.leaves(state))


def test_public_api():
  assert set(envs_mjx.__all__) >= {
    "Reacher",
    "ReacherParams",
    "ReacherState",
    "make_env",
    "reacher_mjcf",
  }
  assert isinstance(make_env("reacher", dof=3), Reacher)
  params = Reacher(3).default_params()
  assert isinstance(params, ReacherParams)
  assert params.target.shape == (2,) and params.reward_scale.shape == ()


# --- the §4.2.2 action set: three values per joint, all joints at once ---------------


def test_all_joints_action_table_and_spec():
  import itertools

  n = 3
  env = Reacher(n, kinematics="analytic", actions="all_joints")
  table = env.spec.action_table
  assert table.shape == (27, 3) and env.spec.num_actions == 27 and env.spec.action_dim == 3
  expected = np.array(list(itertools.product([-1.0, 0.0, 1.0], repeat=n)))
  np.testing.assert_array_equal(table, expected)  # joint 0 is the most significant digit
  assert len({tuple(row) for row in table}) == 27  # every combination exactly once
  np.testing.assert_array_equal(table[13], np.zeros(3))  # stop = (3^n − 1) / 2
  params = env.default_params()
  np.testing.assert_allclose(params.increments, [-0.0875, 0.0, 0.0875], atol=1e-7)
  deltas = jax.vmap(env.delta, in_axes=(None, 0))(params, jnp.arange(27))
  np.testing.assert_allclose(np.asarray(deltas) / 0.0875, table, atol=1e-6)
  np.testing.assert_allclose(deltas[0], [-0.0875] * 3, atol=1e-7)
  np.testing.assert_allclose(deltas[1], [-0.0875, -0.0875, 0.0], atol=1e-7)  # digits 0,0,1
  np.testing.assert_allclose(deltas[9 + 3 + 2], [0.0, 0.0, 0.0875], atol=1e-7)  # 1,1,2
  np.testing.assert_allclose(deltas[26], [0.0875] * 3, atol=1e-7)
  for a in (-1, 27, 1000):  # outside [0, A): no move
    np.testing.assert_array_equal(env.delta(params, jnp.asarray(a, jnp.int32)), np.zeros(3))
  assert env.spec.name == "reacher-3-all-joints"
  assert Reacher(2, angles="absolute", actions="all_joints").spec.name == (
    "reacher-2-absolute-all-joints"
  )
  assert env.spec.horizon == 100 and env.spec.success_threshold == -1.0
  assert env.spec.test_metric == "last"
  # the default is unchanged
  assert Reacher(3).actions == "single_joint" and Reacher(3).spec.num_actions == 13
  assert Reacher(8, actions="all_joints").spec.num_actions == 3**8


@pytest.mark.parametrize("kinematics", ["mjx", "analytic"])
def test_all_joints_step_moves_every_joint(kinematics):
  n = 4
  env = Reacher(n, kinematics=kinematics, actions="all_joints")
  params = env.default_params()
  state = _reset(env, params, jax.random.key(0))
  theta = np.zeros(n)
  rng = np.random.default_rng(5)
  for a in rng.integers(0, 3**n, 20):
    state, r = _step(env, params, state, jnp.asarray(a, jnp.int32))
    digits = [(a // 3 ** (n - 1 - i)) % 3 for i in range(n)]
    theta = np.clip(theta + 0.0875 * (np.asarray(digits) - 1.0), -np.pi / 2, np.pi / 2)
    np.testing.assert_allclose(state.theta, theta, atol=1e-6)
    p = _numpy_fk(theta, "relative")
    np.testing.assert_allclose(state.end_effector, p, atol=TOL)
    np.testing.assert_allclose(r, -1000.0 * np.sum((p - TARGET) ** 2), rtol=1e-4, atol=1e-3)
  # all joints +5° for 40 steps (200° > 180°): every joint clipped at π/2 together
  for _ in range(40):
    state, _ = _step(env, params, state, jnp.asarray(3**n - 1, jnp.int32))
  np.testing.assert_array_equal(state.theta, np.full(n, np.float32(np.pi / 2)))


def test_all_joints_batch_and_hash():
  env = Reacher(5, kinematics="analytic", actions="all_joints")
  params = env.default_params()
  theta = jnp.asarray(_random_theta(5, 256, seed=4), jnp.float32)
  state = ReacherState(theta=theta, end_effector=jnp.zeros((256, 2), jnp.float32))
  action = jax.random.randint(jax.random.key(1), (256,), 0, 3**5)
  new, r, _ = _step_observe_batch(env, params, state, action)
  table = env.spec.action_table[np.asarray(action)]
  ref = np.clip(np.asarray(theta, np.float64) + 0.0875 * table, -np.pi / 2, np.pi / 2)
  np.testing.assert_allclose(new.theta, ref, atol=1e-6)
  assert r.shape == (256,) and np.all(np.isfinite(r))
  assert env != Reacher(5, kinematics="analytic") and env == Reacher(
    5, kinematics="analytic", actions="all_joints"
  )
  assert hash(env) == hash(Reacher(5, kinematics="analytic", actions="all_joints"))


@pytest.mark.parametrize("dof", [9, 10, 40])
def test_all_joints_too_many_joints_raises(dof, monkeypatch):
  monkeypatch.setattr(reacher_module, "_mj_model", lambda *a: pytest.fail("model built"))
  with pytest.raises(ValueError, match=r"dof must be in \[1, 8\] for actions='all_joints'"):
    Reacher(dof, actions="all_joints")
  Reacher(dof, kinematics="analytic")  # the single-joint set still allows it


@pytest.mark.parametrize("actions", ["all", "single", None])
def test_unknown_action_set_raises(actions):
  with pytest.raises(ValueError, match="actions must be 'single_joint' or 'all_joints'"):
    Reacher(3, actions=actions)


def test_make_env_all_joints():
  env = make_env("reacher", dof=2, actions="all_joints", kinematics="analytic")
  assert isinstance(env, Reacher) and env.spec.num_actions == 9
  assert set(envs_mjx.registered_envs()) >= {"pendulum", "reacher"}
