"""LUDPP / LULSPI (Algorithm 5): the active set, one fit against a float64 NumPy reference
(brute-force NNS over every centre), inactive weights never changing, vmapping, learning, and
each stage of `fit` (NNS, targets, the active solve, the write-back, the metrics) against NumPy."""

import importlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpp_jax.buffer import buffer_add, buffer_init
from dpp_jax.features import rbf_grid
from dpp_jax.hparams import HParams
from dpp_jax.learners.ludpp import (LUDPPConfig, LUDPPState, active_set_init, active_set_insert, local_learner, ludpp,
                                    lulspi)
from dpp_jax.train import TrainConfig, make_train, make_trainer
from test_linear import _np_log_sum_exp, _np_phi, _np_softmax_mean, _random_batches
from toy_env import LineWorld

# The module itself: the attribute dpp_jax.learners.ludpp is the `ludpp` function (learners/__init__.py).
lu = importlib.import_module("dpp_jax.learners.ludpp")

HP = HParams(eta=0.7, gamma=0.9, sigma=0.1, beta=0.6)


def _grid(spec):
  return rbf_grid(spec, low=-1, high=1, per_state_dim=7, state_width=0.5, action_width=0.6)


def test_active_set_insert_dedupes_keeps_order_and_never_overwrites():
  insert = jax.jit(active_set_insert)
  active, _ = insert(active_set_init(5), jnp.asarray([7, 3, 7, 7, 7, 7, 7, 7], jnp.int32))
  assert int(active.size) == 2 and not bool(active.full)
  active, added = insert(active, jnp.asarray([3, 9, 9, 1, 7, 4, 8, 2], jnp.int32))
  assert int(added) == 3 and int(active.size) == 5
  np.testing.assert_array_equal(np.asarray(active.index), [7, 3, 9, 1, 4])
  assert bool(active.full)  # 8 and 2 were refused
  np.testing.assert_array_equal(np.asarray(active.mask), [True] * 5)
  active, added = insert(active, jnp.asarray([1, 3, 1, 3, 1, 3, 1, 3], jnp.int32))
  assert int(added) == 0 and bool(active.full)


def _np_nearest(grid, obs, act, num):
  """Brute force: the `num` centres with the smallest Σ‖Δ‖²/ξ² (largest φ), per sample."""
  phi = _np_phi(grid, obs, act)
  # A stable sort: ties are exact here (action 0 lies as far from the action centres −1 and
  # +1), and the library's `lax.top_k` takes the lower index; NumPy's default sort orders
  # ties by the CPU's instruction set (its AVX-512 path is another algorithm).
  return [set(np.argsort(-row, kind="stable")[:num].tolist()) for row in phi]


CASES = [("sadpp", "iteration", "active"), ("sadpp", "iteration", "residual"),
         ("lspi", "iteration", "residual"), ("lspi", "cumulative", "active")]


@pytest.mark.parametrize("solver", ["primal", "dual"])
@pytest.mark.parametrize("rule, active_set, targets", CASES)
def test_one_fit_equals_numpy_reference(x64, rule, active_set, targets, solver):
  """Three fits; the third is recomputed from θ_2 in NumPy (NNS by brute force), by the
  primal cap × cap solve and by the dual N × N one (blocks of 5 slots: a padded tail)."""
  spec = LineWorld().spec
  grid = _grid(spec)
  num = 2
  learner = local_learner(rule, spec, grid=grid, num_nearest=num, capacity=32, active_set=active_set, targets=targets,
                          solver=solver, block=5)
  hp = HP.as_arrays()
  batches = _random_batches(np.random.default_rng(4), 3, 6)
  buffer = buffer_init(24, 1)
  states = [learner.init(None, hp)]
  fit = jax.jit(learner.fit)
  for b in batches:
    buffer = buffer_add(buffer, b)
    state, metrics = fit(states[-1], buffer, b, hp)
    states.append(state)
  cat = lambda f: np.concatenate([np.asarray(f(b)) for b in batches])  # noqa: E731
  obs, act, rew, nxt = cat(lambda b: b.obs), cat(lambda b: b.action), cat(lambda b: b.reward), cat(lambda b: b.next_obs)
  n, num_a = len(act), spec.num_actions

  # NNS (eq. 4.5) of the third batch (or of every batch when cumulative).
  rows = slice(0, n) if active_set == "cumulative" else slice(12, 18)
  expected = set().union(*_np_nearest(grid, obs[rows], act[rows], num))
  active = np.asarray(states[3].active.index)[: int(states[3].active.size)]
  assert set(active.tolist()) == expected and len(active) == len(expected)
  assert int(metrics["active_count"]) == len(expected)
  np.testing.assert_allclose(float(metrics["active_fraction"]), len(expected) / grid.size)

  theta_prev = np.asarray(states[2].theta)
  idx = np.asarray(sorted(expected))
  def psi(o, cols):
    return np.stack([_np_phi(grid, o, np.full(len(o), a))[:, cols] @ theta_prev[cols] for a in range(num_a)], 1)

  psi_full = lambda o: psi(o, np.arange(grid.size))  # noqa: E731
  psi_act = lambda o: psi(o, idx)  # noqa: E731
  phi = _np_phi(grid, obs, act)[:, idx]
  reg = 0.1**2 * n * np.eye(len(idx))
  use_full = targets == "residual" and active_set == "iteration"
  p_s, p_n = (psi_full(obs), psi_full(nxt)) if use_full else (psi_act(obs), psi_act(nxt))
  other_s = (psi_full(obs) - psi_act(obs))[np.arange(n), act] if use_full else np.zeros(n)
  if rule == "sadpp":
    y = p_s[np.arange(n), act] + rew + 0.9 * _np_softmax_mean(p_n, 0.7) - _np_softmax_mean(p_s, 0.7) - other_s
    theta_active = np.linalg.solve(phi.T @ phi + reg, phi.T @ y)
  else:
    pi = p_n.argmax(1)
    other_n = (psi_full(nxt) - psi_act(nxt))[np.arange(n), pi] if use_full else np.zeros(n)
    phi_next = _np_phi(grid, nxt, pi)[:, idx]
    theta_active = np.linalg.solve(phi.T @ (phi - 0.9 * phi_next) + reg, phi.T @ (rew - other_s + 0.9 * other_n))
  ref = theta_prev.copy()
  ref[idx] = theta_active
  theta = np.asarray(states[3].theta)
  np.testing.assert_allclose(theta, ref, rtol=1e-9, atol=1e-10)
  inactive = np.setdiff1d(np.arange(grid.size), idx)
  np.testing.assert_array_equal(theta[inactive], theta_prev[inactive])  # untouched, bit for bit
  if active_set == "iteration":
    assert np.any(theta_prev[inactive] != 0)  # the test has inactive weights worth keeping

  # Preferences use every weight (the active-set gather when cumulative).
  query = np.linspace(-1, 1, 5)[:, None]
  got = np.stack([np.asarray(learner.preferences(states[3], hp, jnp.asarray(q))) for q in query])
  want = np.stack([_np_phi(grid, query, np.full(5, a)) @ theta for a in range(num_a)], 1)
  np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)


def test_inactive_weights_never_change_during_training():
  env = LineWorld()
  grid = rbf_grid(env.spec, low=-1, high=1, per_state_dim=11)
  learner = ludpp(env.spec, grid=grid, num_nearest=2, capacity=64)
  trainer = make_trainer(env, learner, TrainConfig(iterations=6, rollouts=2, steps=20))
  hp = HParams(eta=1.0, eta_explore=1.0, gamma=0.9, sigma=0.01).as_arrays()
  state = trainer.init(jax.random.PRNGKey(1), hp)
  run = jax.jit(trainer.run, static_argnums=2)
  changed_outside = 0
  for _ in range(6):
    new, m = run(state, hp, 1)
    old_theta, theta = np.asarray(state.learner_state.theta), np.asarray(new.learner_state.theta)
    act = new.learner_state.active
    active = np.asarray(act.index)[: int(act.size)]
    inactive = np.setdiff1d(np.arange(grid.size), active)
    np.testing.assert_array_equal(theta[inactive], old_theta[inactive])
    assert np.any(theta[active] != old_theta[active])
    changed_outside += int(np.any(old_theta[inactive] != 0))
    assert 0 < int(m["active_count"][0]) < grid.size and not bool(m["active_full"][0])
    state = new
  assert changed_outside > 0  # some iterations kept non-zero weights outside the active set


def test_vmap_over_seeds_and_eta_equals_separate_runs():
  env = LineWorld()
  cfg = TrainConfig(iterations=3, rollouts=2, steps=10)
  learner = ludpp(env.spec, grid=_grid(env.spec), num_nearest=2, capacity=48)
  train = make_train(env, learner, cfg)
  keys = jax.random.split(jax.random.PRNGKey(0), 2)
  hps = HParams(eta=jnp.asarray([0.3, 3.0]), eta_explore=jnp.asarray([1.0, 2.0]), gamma=0.9, sigma=0.05)
  hps = jax.tree.map(lambda x: jnp.broadcast_to(jnp.asarray(x, jnp.float32), (2,)), hps)
  _, batched = jax.jit(jax.vmap(train))(keys, hps)
  single = jax.jit(train)
  for r in range(2):
    _, m = single(keys[r], jax.tree.map(lambda x: x[r], hps))
    np.testing.assert_array_equal(np.asarray(batched["active_count"])[r], np.asarray(m["active_count"]))
    for key in ("test_reward", "bellman_error"):
      np.testing.assert_allclose(np.asarray(batched[key])[r], np.asarray(m[key]), rtol=1e-4, atol=1e-4, err_msg=key)


@pytest.mark.parametrize("make, sigma, num_nearest, iterations", [(ludpp, 0.01, 3, 12), (lulspi, 0.1, 10, 15)])
def test_learns_line_world(make, sigma, num_nearest, iterations):
  env = LineWorld()
  grid = rbf_grid(env.spec, low=-1, high=1, per_state_dim=11)
  cfg = TrainConfig(iterations=iterations, rollouts=5, steps=30)
  learner = make(env.spec, grid=grid, num_nearest=num_nearest, capacity=256)
  hp = HParams(eta=1.0, eta_explore=1.0, gamma=0.9, sigma=sigma).as_arrays()
  train = jax.jit(jax.vmap(make_train(env, learner, cfg), in_axes=(0, None)))
  _, m = train(jax.random.split(jax.random.PRNGKey(0), 8), hp)
  success = np.asarray(m["success"])
  assert not np.any(np.asarray(m["nan"]))
  assert success[:, 0].mean() < 0.5
  assert success[:, -1].mean() >= 0.75, np.asarray(m["test_reward"])[:, -1]
  assert np.all(np.asarray(m["active_fraction"]) <= 1.0)
  if make is ludpp:
    assert np.asarray(m["active_fraction"]).mean() < 0.8  # a local update, not the whole grid


def test_config_validation():
  spec = LineWorld().spec
  grid = _grid(spec)
  with pytest.raises(ValueError, match="grid must be an RBFGrid"):
    ludpp(spec)
  with pytest.raises(ValueError, match="num_nearest"):
    LUDPPConfig(grid=grid, num_nearest=grid.size + 1)
  with pytest.raises(ValueError, match="active_set"):
    LUDPPConfig(grid=grid, active_set="all")
  with pytest.raises(ValueError, match="targets"):
    LUDPPConfig(grid=grid, targets="full")
  with pytest.raises(ValueError, match="metric"):
    LUDPPConfig(grid=grid, metric="cosine")
  with pytest.raises(ValueError, match="solver"):
    LUDPPConfig(grid=grid, solver="woodbury")
  with pytest.raises(ValueError, match="block"):
    LUDPPConfig(grid=grid, block=0)
  with pytest.raises(ValueError, match="rule"):
    local_learner("lspe", spec, grid=grid)


@pytest.mark.parametrize("local, global_", [(ludpp, "sadpp"), (lulspi, "lspi")])
def test_every_rbf_active_equals_the_global_learner(x64, local, global_):
  """P_NNS = M puts every RBF in the active set each iteration: LUDPP is then SADPP and
  LULSPI is LSPI (same θ to round-off, same test rewards) over a whole training run."""
  from dpp_jax.learners.linear import linear_learner

  env = LineWorld()
  grid = _grid(env.spec)
  cfg = TrainConfig(iterations=5, rollouts=2, steps=15)
  hp = HParams(eta=1.0, eta_explore=1.0, gamma=0.9, sigma=0.05).as_arrays()
  key = jax.random.PRNGKey(3)
  loc = local(env.spec, grid=grid, num_nearest=grid.size, capacity=grid.size)
  state_l, m_l = jax.jit(make_train(env, loc, cfg))(key, hp)
  state_g, m_g = jax.jit(make_train(env, linear_learner(global_, env.spec, grid=grid), cfg))(key, hp)
  np.testing.assert_array_equal(np.asarray(m_l["active_count"]), grid.size)
  np.testing.assert_array_equal(np.asarray(m_l["active_fraction"]), 1.0)
  assert not np.any(np.asarray(m_l["active_full"]))
  theta_l, theta_g = np.asarray(state_l.learner_state.theta), np.asarray(state_g.learner_state.theta)
  assert np.abs(theta_g).max() > 1e-3  # a non-trivial solution
  np.testing.assert_allclose(theta_l, theta_g, rtol=1e-9, atol=1e-11)
  np.testing.assert_allclose(np.asarray(m_l["test_reward"]), np.asarray(m_g["test_reward"]), rtol=1e-12, atol=1e-12)
  np.testing.assert_array_equal(np.asarray(state_l.buffer.data.action), np.asarray(state_g.buffer.data.action))


def test_invalid_nearest_and_grid_raise_before_tracing():
  """P_NNS, grid sizes and widths are static settings: checked when the config is built."""
  spec = LineWorld().spec
  grid = _grid(spec)
  for bad in (0, -1, grid.size + 1):
    with pytest.raises(ValueError, match="num_nearest"):
      ludpp(spec, grid=grid, num_nearest=bad)
  for bad in (2.5, True, "10"):
    with pytest.raises(ValueError, match="num_nearest must be an integer"):
      lulspi(spec, grid=grid, num_nearest=bad)
  with pytest.raises(ValueError, match="capacity"):
    ludpp(spec, grid=grid, num_nearest=1, capacity=0)
  for bad in (0, -3, 2.5, True, (7, 7)):
    with pytest.raises(ValueError, match="per_state_dim"):
      rbf_grid(spec, low=-1, high=1, per_state_dim=bad)
  for kw in (dict(state_width=0.0), dict(state_width=-0.5), dict(state_width=float("nan")), dict(action_width=0.0),
             dict(action_width=float("inf"))):
    with pytest.raises(ValueError, match="widths must be finite and > 0"):
      rbf_grid(spec, low=-1, high=1, **kw)


@pytest.mark.parametrize("make", [ludpp, lulspi])
def test_dual_active_solve_equals_primal_over_a_run(x64, make):
  """A whole training run (exploration depends on every θ_k) is the same with either solve."""
  env = LineWorld()
  grid = _grid(env.spec)
  cfg = TrainConfig(iterations=5, rollouts=2, steps=15)
  hp = HParams(eta=1.0, eta_explore=1.0, gamma=0.9, sigma=0.05).as_arrays()
  key = jax.random.PRNGKey(5)
  runs = {}
  for solver in ("primal", "dual"):
    learner = make(env.spec, grid=grid, num_nearest=3, capacity=40, solver=solver, block=16)
    runs[solver] = jax.jit(make_train(env, learner, cfg))(key, hp)
  (state_p, m_p), (state_d, m_d) = runs["primal"], runs["dual"]
  theta_p, theta_d = np.asarray(state_p.learner_state.theta), np.asarray(state_d.learner_state.theta)
  assert np.abs(theta_p).max() > 1e-3
  np.testing.assert_allclose(theta_d, theta_p, rtol=1e-8, atol=1e-10)
  np.testing.assert_array_equal(np.asarray(state_d.buffer.data.action), np.asarray(state_p.buffer.data.action))
  np.testing.assert_allclose(np.asarray(m_d["test_reward"]), np.asarray(m_p["test_reward"]), rtol=1e-10, atol=1e-10)


# The stages of one fit, each against a float64 NumPy reference of its equation -------------


def _stage_setup(rule, active_set="iteration", targets="residual", solver="primal", num=2):
  """A buffer of 24 samples in 28 rows (4 invalid), a random θ_k on every RBF, and the
  active set of the last batch."""
  spec = LineWorld().spec
  grid = _grid(spec)
  config = LUDPPConfig(grid=grid, num_nearest=num, capacity=32, active_set=active_set, targets=targets, solver=solver,
                       block=5)
  ls = lu.local_spec(rule, spec, config)
  rng = np.random.default_rng(13)
  batches = _random_batches(rng, 3, 6)
  buffer = buffer_init(28, 1)
  for b in batches:
    buffer = buffer_add(buffer, b)
  theta = rng.normal(size=grid.size)
  active, _ = lu.select_active(ls, lu.init(ls, None, None), batches[-1])
  state = LUDPPState(jnp.asarray(theta), active)
  np_data = [np.asarray(x)[:18] for x in buffer.data]  # obs, action, reward, next_obs
  return ls, grid, buffer, batches, state, np_data


def _np_active_psi(grid, theta, idx, obs, num_actions=3):
  """[N, A] Σ_{c ∈ idx} θ_c φ_c(s_n, a)."""
  return np.stack([_np_phi(grid, obs, np.full(len(obs), a))[:, idx] @ theta[idx] for a in range(num_actions)], 1)


def _used(active):
  return np.asarray(active.index)[: int(active.size)]


@pytest.mark.parametrize("active_set", ["iteration", "cumulative"])
def test_select_active_is_the_brute_force_nns(x64, active_set):
  """Eq. 4.5: the union of each new sample's P_NNS nearest centres; "cumulative" keeps the
  last set's slots first, "iteration" starts empty; ``full`` is sticky."""
  ls, grid, buffer, batches, _, _ = _stage_setup("sadpp", active_set=active_set, num=3)
  near = lambda b: set().union(*_np_nearest(grid, np.asarray(b.obs), np.asarray(b.action), 3))  # noqa: E731
  first, added = lu.select_active(ls, lu.init(ls, None, None), batches[0])
  assert set(_used(first).tolist()) == near(batches[0]) and int(added) == int(first.size)
  state = LUDPPState(jnp.zeros((grid.size,)), first._replace(full=jnp.asarray(True)))
  second, added = lu.select_active(ls, state, batches[1])
  if active_set == "cumulative":
    np.testing.assert_array_equal(_used(second)[: int(first.size)], _used(first))
    expected = near(batches[0]) | near(batches[1])
    assert int(added) == len(expected) - int(first.size)
  else:
    expected = near(batches[1])
    assert int(added) == len(expected)
  assert set(_used(second).tolist()) == expected and len(_used(second)) == len(expected)
  assert bool(second.full)


@pytest.mark.parametrize("rule, targets", [("sadpp", "active"), ("sadpp", "residual"), ("lspi", "active"),
                                           ("lspi", "residual")])
def test_targets_stage_equals_numpy(x64, rule, targets):
  """Alg. 5 lines 5–11: y = OΨ'_k (eq. 3.17 on the active part) or OΨ_k − Ψ''_k(s, a);
  LULSPI's π_k greedy for Ψ'_k or Ψ_k and r̃ = r or r − Q''_k(s, a) + γQ''_k(s', π_k(s'))."""
  ls, grid, buffer, _, state, (obs, act, rew, nxt) = _stage_setup(rule, targets=targets)
  hp = HP.as_arrays()
  quantity, reward = lu.targets(ls, state, state.active, buffer.data, 2, hp)
  theta, idx, n = np.asarray(state.theta), _used(state.active), len(act)
  act_s, act_n = _np_active_psi(grid, theta, idx, obs), _np_active_psi(grid, theta, idx, nxt)
  full_s, full_n = _np_active_psi(grid, theta, np.arange(grid.size), obs), _np_active_psi(grid, theta,
                                                                                         np.arange(grid.size), nxt)
  p_s, p_n = (full_s, full_n) if targets == "residual" else (act_s, act_n)
  other_s = (full_s - act_s)[np.arange(n), act] if targets == "residual" else np.zeros(n)
  if rule == "sadpp":
    y = p_s[np.arange(n), act] + rew + 0.9 * _np_softmax_mean(p_n, 0.7) - _np_softmax_mean(p_s, 0.7) - other_s
    np.testing.assert_allclose(np.asarray(quantity)[:n], y, rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(reward)[:n], rew)
  else:
    pi = p_n.argmax(1)
    other_n = (full_n - act_n)[np.arange(n), pi] if targets == "residual" else np.zeros(n)
    np.testing.assert_array_equal(np.asarray(quantity)[:n], pi)
    np.testing.assert_allclose(np.asarray(reward)[:n], rew - other_s + 0.9 * other_n, rtol=1e-10, atol=1e-12)
  if targets == "residual":
    assert np.abs(other_s).max() > 0.1  # the inactive part matters in this case


@pytest.mark.parametrize("solver", ["primal", "dual"])
@pytest.mark.parametrize("rule", ["sadpp", "lspi"])
def test_active_solve_equals_numpy(x64, rule, solver):
  """Alg. 5 lines 12–14 on the active features φ': θ' = (Φ'ᵀΦ' + σ²N I)⁻¹Φ'ᵀy (LUDPP) or
  (Φ'ᵀ(Φ' − γΦ'_π) + σ²N I)⁻¹Φ'ᵀr̃ (LULSPI), by the primal and the dual system; 0 on unused slots."""
  ls, grid, buffer, _, state, (obs, act, rew, nxt) = _stage_setup(rule, solver=solver)
  hp, data, active = HP.as_arrays(), buffer.data, state.active
  rng = np.random.default_rng(5)
  w = lu.valid_weights(buffer, data.reward.dtype)
  reg = lu.regularizer(w, hp)
  quantity = jnp.asarray(rng.normal(size=28)) if rule == "sadpp" else jnp.asarray(rng.integers(0, 3, 28), jnp.int32)
  reward = jnp.asarray(rng.normal(size=28))
  if solver == "primal":
    theta_active = lu.primal_solve(ls, active, buffer, 2, quantity, reward, w, reg, hp)
  else:
    theta_active = lu.dual_solve(ls, active, data, w, quantity, reward, reg, hp)
  idx, n = _used(active), len(act)
  phi = _np_phi(grid, obs, act)[:, idx]
  lam = 0.1**2 * n * np.eye(len(idx))
  if rule == "sadpp":
    ref = np.linalg.solve(phi.T @ phi + lam, phi.T @ np.asarray(quantity)[:n])
  else:
    phi_next = _np_phi(grid, nxt, np.asarray(quantity)[:n])[:, idx]
    ref = np.linalg.solve(phi.T @ (phi - 0.9 * phi_next) + lam, phi.T @ np.asarray(reward)[:n])
  assert theta_active.shape == (32,)
  np.testing.assert_allclose(np.asarray(theta_active)[: len(idx)], ref, rtol=1e-9, atol=1e-10)
  np.testing.assert_array_equal(np.asarray(theta_active)[len(idx):], 0.0)


def test_update_writes_the_active_slots_only_and_keeps_theta_on_nan(x64):
  """Alg. 5 line 14: θ_{k+1}(i_active) = θ', every other weight bit for bit; NaN keeps θ_k."""
  ls, grid, _, _, state, _ = _stage_setup("sadpp")
  theta, idx = np.asarray(state.theta), _used(state.active)
  theta_active = jnp.asarray(np.random.default_rng(6).normal(size=32))
  new, finite = lu.update(ls, state, state.active, theta_active)
  ref = theta.copy()
  ref[idx] = np.asarray(theta_active)[: len(idx)]
  assert bool(finite)
  np.testing.assert_array_equal(np.asarray(new.theta), ref)
  np.testing.assert_array_equal(np.asarray(new.active.index), np.asarray(state.active.index))
  kept, finite = lu.update(ls, state, state.active, theta_active.at[0].set(jnp.inf))
  assert not bool(finite)
  np.testing.assert_array_equal(np.asarray(kept.theta), theta)


@pytest.mark.parametrize("active_set", ["iteration", "cumulative"])
def test_preferences_use_every_weight(x64, active_set):
  """Ψ(s, ·) = θᵀφ(s, ·) over all M weights (eq. 4.4); Ψ' over the active ones only."""
  ls, grid, _, _, state, _ = _stage_setup("sadpp", active_set=active_set)
  theta, idx = np.asarray(state.theta), _used(state.active)
  if active_set == "cumulative":  # the cumulative state's non-zero weights are all active
    theta = np.where(np.isin(np.arange(grid.size), idx), theta, 0.0)
    state = state._replace(theta=jnp.asarray(theta))
  query = np.linspace(-1, 1, 7)[:, None]
  got = lu.all_preferences(ls, state, jnp.asarray(query))
  np.testing.assert_allclose(np.asarray(got), _np_active_psi(grid, theta, np.arange(grid.size), query), rtol=1e-10,
                             atol=1e-12)
  part = lu.active_preferences(ls, state.theta[state.active.index], state.active, jnp.asarray(query))
  np.testing.assert_allclose(np.asarray(part), _np_active_psi(grid, theta, idx, query), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("rule", ["sadpp", "lspi"])
def test_fit_residual_and_bellman_error_equal_numpy(x64, rule):
  """`fit_residual`: RMS over the valid rows of Ψ'_{k+1}(s, a) − t (t = y, or r̃ + γQ'_{k+1}(s', π));
  `bellman_error`: eq. 5.10 over the batch with the full Ψ (V = L_ηΨ for LUDPP, max Q for LULSPI)."""
  ls, grid, buffer, batches, state, (obs, act, rew, nxt) = _stage_setup(rule)
  hp, active = HP.as_arrays(), state.active
  rng = np.random.default_rng(8)
  w = lu.valid_weights(buffer, buffer.data.reward.dtype)
  quantity = jnp.asarray(rng.normal(size=28)) if rule == "sadpp" else jnp.asarray(rng.integers(0, 3, 28), jnp.int32)
  reward = jnp.asarray(rng.normal(size=28))
  theta_active = jnp.where(active.mask, jnp.asarray(rng.normal(size=32)), 0.0)
  got = float(lu.fit_residual(ls, active, theta_active, buffer.data, 2, quantity, reward, w, hp))
  idx, n = _used(active), len(act)
  theta_new = np.zeros(grid.size)
  theta_new[idx] = np.asarray(theta_active)[: len(idx)]
  fitted = _np_active_psi(grid, theta_new, idx, obs)[np.arange(n), act]
  if rule == "sadpp":
    target = np.asarray(quantity)[:n]
  else:
    target = np.asarray(reward)[:n] + 0.9 * _np_active_psi(grid, theta_new, idx, nxt)[np.arange(n),
                                                                                    np.asarray(quantity)[:n]]
  np.testing.assert_allclose(got, np.sqrt(np.mean((fitted - target) ** 2)), rtol=1e-10)

  new_state, _ = lu.update(ls, state, active, theta_active)
  every = np.arange(grid.size)
  b = batches[-1]
  b_obs, b_rew, b_nxt = np.asarray(b.obs), np.asarray(b.reward), np.asarray(b.next_obs)
  if rule == "sadpp":
    value = lambda p: _np_log_sum_exp(p, 0.7)  # noqa: E731  L_η, eq. 3.11
  else:
    value = lambda p: p.max(1)  # noqa: E731
  v_new = value(_np_active_psi(grid, np.asarray(new_state.theta), every, b_obs))
  v_old = value(_np_active_psi(grid, np.asarray(state.theta), every, b_nxt))
  ref = np.mean(np.abs(v_new - (b_rew + 0.9 * v_old)))
  np.testing.assert_allclose(float(lu.bellman_error(ls, new_state, state, b, hp)), ref, rtol=1e-10)
