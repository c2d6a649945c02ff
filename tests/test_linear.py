"""SADPP, LSPI and LSPE on an RBF grid: float64 NumPy references of one fit, the dual
(Woodbury / push-through) form against the primal one, exactness of the dual on the thesis's
531441-RBF grid, vmapping, learning LineWorld, Algorithm 3 (`train_sampled`), and each stage
of `fit` (`solve`, `update`, the dual weights, `guard`, the metrics) against NumPy."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpp_jax.buffer import Transitions, buffer_add, buffer_init
from dpp_jax.env import EnvSpec
from dpp_jax.features import rbf_grid
import dpp_jax.learners.linear as lin
from dpp_jax.hparams import HParams
from dpp_jax.learners.linear import LinearConfig, linear_learner, lspe, sadpp
from dpp_jax.train import TrainConfig, make_train
from dpp_jax.train_sampled import SampledConfig, make_sampled_train
from toy_env import LineState, LineWorld

RULES = ["sadpp", "lspi", "lspe"]
HP = HParams(eta=0.7, gamma=0.9, sigma=0.1, beta=0.6)


def _np_phi(grid, obs, act):
  """[N, M] dense features by brute force over every centre (eq. 4.4), float64."""
  s = np.asarray(obs) / np.asarray(grid.obs_scale)
  table = np.asarray(grid.action_table)
  axes = [(s[:, d:d + 1], np.asarray(c)[:, None], w)
          for d, (c, w) in enumerate(zip(grid.state_centers, grid.state_widths))]
  axes += [(table[act][:, list(cols)], np.asarray(c), w)
           for cols, c, w in zip(grid.action_columns, grid.action_centers, grid.action_widths)]
  phi = np.ones((len(act), 1))
  for x, c, w in axes:
    v = np.exp(-((x[:, None, :] - c[None, :, :]) ** 2).sum(-1) / w**2)
    phi = (phi[:, :, None] * v[:, None, :]).reshape(len(act), -1)
  return phi


def _np_softmax_mean(psi, eta):
  z = eta * (psi - psi.max(axis=1, keepdims=True))
  p = np.exp(z) / np.exp(z).sum(axis=1, keepdims=True)
  return (p * psi).sum(axis=1)


def _random_batches(rng, num, size, d_s=1, num_actions=3):
  out = []
  for _ in range(num):
    obs = rng.uniform(-1, 1, size=(size, d_s))
    out.append(Transitions(jnp.asarray(obs), jnp.asarray(rng.integers(0, num_actions, size), jnp.int32),
                           jnp.asarray(rng.normal(size=size)),
                           jnp.asarray(np.clip(obs + rng.normal(scale=0.1, size=(size, d_s)), -1, 1))))
  return out


def _fit_sequence(learner, batches, capacity, hp):
  state = learner.init(jax.random.PRNGKey(0), hp)
  buffer = buffer_init(capacity, batches[0].obs.shape[1])
  states, metrics = [state], []
  fit = jax.jit(learner.fit)
  for b in batches:
    buffer = buffer_add(buffer, b)
    state, m = fit(state, buffer, b, hp)
    states.append(state)
    metrics.append(m)
  return states, metrics


def _line_grid(spec, per_state_dim=7):
  return rbf_grid(spec, low=-1, high=1, per_state_dim=per_state_dim, state_width=0.5, action_width=0.6)


@pytest.mark.parametrize("rule", RULES)
def test_primal_fit_equals_numpy_reference(x64, rule):
  """Three fits on a partly filled buffer; the third (θ_k ≠ 0) is recomputed in NumPy."""
  spec = LineWorld().spec
  grid = _line_grid(spec)
  hp = HP.as_arrays()
  batches = _random_batches(np.random.default_rng(0), 3, 20)
  states, _ = _fit_sequence(linear_learner(rule, spec, grid=grid), batches, 80, hp)
  theta_prev = np.asarray(states[2].theta)
  obs = np.concatenate([np.asarray(b.obs) for b in batches])
  nxt = np.concatenate([np.asarray(b.next_obs) for b in batches])
  act = np.concatenate([np.asarray(b.action) for b in batches])
  rew = np.concatenate([np.asarray(b.reward) for b in batches])
  n, num_a = len(act), spec.num_actions
  psi = lambda o: np.stack([_np_phi(grid, o, np.full(len(o), a)) @ theta_prev for a in range(num_a)], 1)  # noqa: E731
  p_s, p_n = psi(obs), psi(nxt)
  phi = _np_phi(grid, obs, act)
  a_mat = phi.T @ phi + 0.1**2 * n * np.eye(grid.size)
  if rule == "sadpp":
    y = p_s[np.arange(n), act] + rew + 0.9 * _np_softmax_mean(p_n, 0.7) - _np_softmax_mean(p_s, 0.7)
    ref = np.linalg.solve(a_mat, phi.T @ y)
  elif rule == "lspe":
    # θ + β·A⁻¹B, B = Φᵀ(y − Φθ) − λθ: the kernel KLSPE's update (Jung & Polani 2007).
    td = rew + 0.9 * p_n.max(1) - p_s[np.arange(n), act]
    ref = theta_prev + 0.6 * np.linalg.solve(a_mat, phi.T @ td - 0.1**2 * n * theta_prev)
  else:
    phi_next = _np_phi(grid, nxt, p_n.argmax(1))
    ref = np.linalg.solve(phi.T @ (phi - 0.9 * phi_next) + 0.1**2 * n * np.eye(grid.size), phi.T @ rew)
  assert np.abs(theta_prev).max() > 0.1  # the reference is not a trivial θ_k = 0 case
  np.testing.assert_allclose(np.asarray(states[3].theta), ref, rtol=1e-9, atol=1e-10)


@pytest.mark.parametrize("rule", RULES)
def test_dual_equals_primal(x64, rule):
  """Same buffers (capacity 60 with a dual capacity of 64: invalid and padded rows)."""
  spec = LineWorld().spec
  grid = _line_grid(spec)
  hp = HP.as_arrays()
  batches = _random_batches(np.random.default_rng(1), 3, 20)
  test_obs = jnp.linspace(-1, 1, 13)[:, None]
  prefs, metrics = [], []
  for solver in ("primal", "dual"):
    learner = linear_learner(rule, spec, grid=grid, solver=solver, capacity=64)
    states, ms = _fit_sequence(learner, batches, 60, hp)
    prefs.append(np.stack([np.asarray(jax.vmap(lambda o: learner.preferences(s, hp, o))(test_obs))
                           for s in states[1:]]))
    metrics.append(ms)
  assert np.abs(prefs[0]).max() > 0.5
  np.testing.assert_allclose(prefs[1], prefs[0], rtol=1e-8, atol=1e-8)
  for mp, md in zip(*metrics):
    for key in ("bellman_error", "fit_residual"):
      np.testing.assert_allclose(float(md[key]), float(mp[key]), rtol=1e-8, atol=1e-10)


def test_dual_is_exact_on_the_thesis_531441_rbf_grid(x64):
  """3^12 = 531441 RBFs (8-D state, 3^4 actions): the first SADPP fit (θ_0 = 0, so y = r)
  equals φ(x)ᵀΦᵀ(ΦΦᵀ + σ²N I)⁻¹r (eq. 5.2) with Φ formed densely in NumPy."""
  table = np.array(list(itertools.product([-1.0, 0.0, 1.0], repeat=4)))
  spec = EnvSpec("pam-like", 8, table, np.ones(8), horizon=10, success_threshold=0.0)
  grid = rbf_grid(spec, low=-1, high=1, per_state_dim=3)
  assert grid.size == 531441
  rng = np.random.default_rng(2)
  n = 24
  batch = _random_batches(rng, 1, n, d_s=8, num_actions=81)[0]
  learner = sadpp(spec, grid=grid, solver="dual", capacity=n)
  hp = HP.as_arrays()
  state, _ = learner.fit(learner.init(None, hp), buffer_add(buffer_init(n, 8), batch), batch, hp)
  query = np.concatenate([np.asarray(batch.obs)[:2], rng.uniform(-1, 1, size=(2, 8))])
  query_actions = np.array([int(batch.action[0]), int(batch.action[1]), 5, 40])
  got = jax.vmap(lambda q: learner.preferences(state, hp, q))(jnp.asarray(query))
  got = np.asarray(got)[np.arange(4), query_actions]
  phi = _np_phi(grid, np.asarray(batch.obs), np.asarray(batch.action))  # [24, 531441]
  dual = np.linalg.solve(phi @ phi.T + 0.1**2 * n * np.eye(n), np.asarray(batch.reward))
  ref = _np_phi(grid, query, query_actions) @ (phi.T @ dual)
  assert np.abs(ref).max() > 1e-3
  np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-12)


def test_vmap_over_seeds_and_eta_equals_separate_runs():
  """Dual SADPP (the most state: samples, α, cached action weights) under vmap."""
  env = LineWorld()
  cfg = TrainConfig(iterations=3, rollouts=2, steps=10)
  learner = sadpp(env.spec, grid=_line_grid(env.spec), solver="dual", capacity=cfg.buffer_capacity)
  train = make_train(env, learner, cfg)
  keys = jax.random.split(jax.random.PRNGKey(0), 2)
  hps = HParams(eta=jnp.asarray([0.3, 3.0]), eta_explore=jnp.asarray([1.0, 2.0]), gamma=0.9, sigma=0.05)
  hps = jax.tree.map(lambda x: jnp.broadcast_to(jnp.asarray(x, jnp.float32), (2,)), hps)
  _, batched = jax.jit(jax.vmap(train))(keys, hps)
  single = jax.jit(train)
  for r in range(2):
    _, m = single(keys[r], jax.tree.map(lambda x: x[r], hps))
    for key in ("test_reward", "bellman_error", "fit_residual"):
      np.testing.assert_allclose(np.asarray(batched[key])[r], np.asarray(m[key]), rtol=1e-4, atol=1e-4, err_msg=key)
  assert not np.allclose(np.asarray(batched["bellman_error"])[0], np.asarray(batched["bellman_error"])[1])


@pytest.mark.parametrize("rule, sigma", [("sadpp", 0.01), ("lspi", 0.1), ("lspe", 0.01)])
def test_learns_line_world(rule, sigma):
  env = LineWorld()
  cfg = TrainConfig(iterations=12, rollouts=5, steps=30)
  learner = linear_learner(rule, env.spec, grid=rbf_grid(env.spec, low=-1, high=1, per_state_dim=11))
  hp = HParams(eta=1.0, eta_explore=1.0, gamma=0.9, sigma=sigma, beta=0.7).as_arrays()
  train = jax.jit(jax.vmap(make_train(env, learner, cfg), in_axes=(0, None)))
  _, m = train(jax.random.split(jax.random.PRNGKey(0), 8), hp)
  success = np.asarray(m["success"])
  assert not np.any(np.asarray(m["nan"]))
  assert success[:, 0].mean() < 0.5  # not solved before learning
  assert success[:, -1].mean() >= 0.75, np.asarray(m["test_reward"])[:, -1]


def test_algorithm3_sampled_states_learns_line_world():
  """Alg. 3: N = 300 states uniform on the line, uniform actions, no reuse."""
  env = LineWorld()
  sampler = lambda params, key: LineState(x=jax.random.uniform(key, (), minval=-1.0, maxval=1.0))  # noqa: E731
  cfg = SampledConfig(iterations=10, samples=300, steps=30)
  learner = sadpp(env.spec, grid=rbf_grid(env.spec, low=-1, high=1, per_state_dim=11))
  hp = HParams(eta=1.0, eta_explore=1.0, gamma=0.9, sigma=0.01).as_arrays()
  train = jax.jit(jax.vmap(make_sampled_train(env, learner, cfg, sampler), in_axes=(0, None)))
  state, m = train(jax.random.split(jax.random.PRNGKey(0), 8), hp)
  assert set(m) == {"bellman_error", "fit_residual", "nan", "test_reward", "success", "explore_reward", "iteration",
                    "invalid_hparams", "quarantined", "target_min", "target_max", "diverged"}
  assert m["test_reward"].shape == (8, 10)
  assert state.buffer.data.action.shape == (8, 300)  # Alg. 3: the iteration's samples only
  obs = np.asarray(state.buffer.data.obs)
  assert obs.min() < -0.9 and obs.max() > 0.9  # states from μ, not from rollouts
  assert np.asarray(m["success"])[:, -1].mean() >= 0.75


def test_config_validation():
  spec = LineWorld().spec
  grid = _line_grid(spec)
  with pytest.raises(ValueError, match="grid must be an RBFGrid"):
    sadpp(spec)
  with pytest.raises(ValueError, match="solver"):
    sadpp(spec, grid=grid, solver="woodbury")
  with pytest.raises(ValueError, match="capacity"):
    LinearConfig(grid=grid, capacity=0)
  with pytest.raises(ValueError, match="capacity is required"):
    LinearConfig(grid=grid, solver="dual")
  with pytest.raises(ValueError, match="rule"):
    linear_learner("q", spec, grid=grid)
  other = EnvSpec("other", 1, spec.action_table, np.array([1.0]), horizon=5, success_threshold=0.0)
  with pytest.raises(ValueError, match="does not match"):
    sadpp(other, grid=grid)
  learner = sadpp(spec, grid=grid, solver="dual", capacity=10)
  batch = _random_batches(np.random.default_rng(0), 1, 20)[0]
  hp = HP.as_arrays()
  with pytest.raises(ValueError, match="capacity=10 is out of range"):
    learner.fit(learner.init(None, hp), buffer_add(buffer_init(20, 1), batch), batch, hp)
  env = LineWorld()
  with pytest.raises(ValueError, match="reuse=True"):
    make_sampled_train(env, lspe(spec, grid=grid, solver="dual", capacity=200), SampledConfig(),
                       lambda p, k: LineState(x=0.0))


# The stages of one fit, each against a float64 NumPy reference of its equation -------------


def _stage_setup(rule, solver="primal"):
  """A buffer of 24 samples in 28 rows (4 invalid), chunks of 4 rows, and a random θ_k."""
  spec = LineWorld().spec
  grid = _line_grid(spec)
  config = LinearConfig(grid=grid, solver=solver, capacity=32 if solver == "dual" else None)
  ls = lin.linear_spec(rule, spec, config)
  rng = np.random.default_rng(11)
  buffer = buffer_init(28, 1)
  for b in _random_batches(rng, 3, 8):
    buffer = buffer_add(buffer, b)
  np_data = [np.asarray(x)[:24] for x in buffer.data]  # obs, action, reward, next_obs
  return ls, grid, buffer, rng, np_data


def _np_psi(grid, theta, obs, num_actions=3):
  """[N, A] φ(s_n, a)ᵀθ by dense NumPy features."""
  return np.stack([_np_phi(grid, obs, np.full(len(obs), a)) @ theta for a in range(num_actions)], 1)


def _np_log_sum_exp(psi, eta):
  """L_ηΨ (eq. 3.11)."""
  top = psi.max(axis=1)
  return top + np.log(np.exp(eta * (psi - top[:, None])).sum(axis=1)) / eta


def test_regularizer_is_sigma_squared_times_the_valid_rows(x64):
  w = jnp.asarray([1.0, 1.0, 0.0, 1.0, 0.0])
  np.testing.assert_allclose(float(lin.regularizer(w, HP.as_arrays())), 0.1**2 * 3, rtol=1e-15)


@pytest.mark.parametrize("rule", RULES)
def test_solve_and_update_stages_equal_numpy(x64, rule):
  """`solve`: θ* = A⁻¹B (eq. 3.23 ridge of OΨ_k; ridge of r + γ max Q_k for LSPE; LSTD-Q for
  LSPI); `update`: θ* one-shot, θ_k + β(θ* − θ_k) for LSPE (§5.2.1)."""
  ls, grid, buffer, rng, (obs, act, rew, nxt) = _stage_setup(rule)
  theta = 0.5 * rng.normal(size=grid.size)
  state = lin.PrimalState(jnp.asarray(theta))
  hp = HP.as_arrays()
  data = buffer.data
  w = lin.valid_weights(buffer, data.reward.dtype)
  chunk = lin.chunk_rows(buffer, 8)
  psi_tm1, psi_t = lin.all_preferences(ls, state, data.obs, chunk), lin.all_preferences(ls, state, data.next_obs, chunk)
  quantity = lin.rule_targets(rule, psi_tm1, data.action, data.reward, psi_t, hp)
  solution = lin.solve(ls, state, buffer, chunk, psi_tm1, quantity, w, lin.regularizer(w, hp), hp)
  new = lin.update(ls, state, solution, hp)

  n = len(act)
  p_s, p_n = _np_psi(grid, theta, obs), _np_psi(grid, theta, nxt)
  np.testing.assert_allclose(np.asarray(psi_tm1)[:n], p_s, rtol=1e-10, atol=1e-12)
  phi = _np_phi(grid, obs, act)
  lam = 0.1**2 * n * np.eye(grid.size)
  if rule == "sadpp":
    y = p_s[np.arange(n), act] + rew + 0.9 * _np_softmax_mean(p_n, 0.7) - _np_softmax_mean(p_s, 0.7)
    star = np.linalg.solve(phi.T @ phi + lam, phi.T @ y)
    ref_new = star
  elif rule == "lspe":
    star = np.linalg.solve(phi.T @ phi + lam, phi.T @ (rew + 0.9 * p_n.max(1)))
    ref_new = theta + 0.6 * (star - theta)
  else:
    np.testing.assert_array_equal(np.asarray(quantity)[:n], p_n.argmax(1))
    phi_next = _np_phi(grid, nxt, p_n.argmax(1))
    star = np.linalg.solve(phi.T @ (phi - 0.9 * phi_next) + lam, phi.T @ rew)
    ref_new = star
  np.testing.assert_allclose(np.asarray(solution), star, rtol=1e-9, atol=1e-10)
  np.testing.assert_allclose(np.asarray(new), ref_new, rtol=1e-9, atol=1e-10)
  assert np.abs(new - theta).max() > 0.1  # the update moved θ


@pytest.mark.parametrize("rule", ["sadpp", "lspi"])
def test_dual_weights_are_the_woodbury_and_push_through_solutions(x64, rule):
  """`ridge_weights` (dual): α = (K + λI)⁻¹y on the valid rows (eq. 5.2); `lstd_weights`
  (dual): α = (K − γK'_π + λI)⁻¹r; 0 on invalid and padded rows; `with_weights` and
  `all_preferences` then give Ψ(x) = Σ_n α_n φ(x)ᵀφ(x_n)."""
  ls, grid, buffer, rng, (obs, act, rew, nxt) = _stage_setup(rule, solver="dual")
  n, hp = len(act), HP.as_arrays()
  w = lin.valid_weights(buffer, buffer.data.reward.dtype)
  reg, chunk = lin.regularizer(w, hp), lin.chunk_rows(buffer, 8)
  phi = _np_phi(grid, obs, act)
  lam = 0.1**2 * n * np.eye(n)
  if rule == "sadpp":
    y = rng.normal(size=28) * np.asarray(w)
    alpha = lin.ridge_weights(ls, buffer, chunk, jnp.asarray(y), reg)
    ref = np.linalg.solve(phi @ phi.T + lam, y[:n])
  else:
    pi = rng.integers(0, 3, size=28)
    alpha = lin.lstd_weights(ls, buffer, chunk, jnp.asarray(pi, jnp.int32), 0.9, reg)
    ref = np.linalg.solve(phi @ phi.T - 0.9 * _np_phi(grid, nxt, pi[:n]) @ phi.T + lam, rew)
  assert alpha.shape == (32,)
  np.testing.assert_allclose(np.asarray(alpha)[:n], ref, rtol=1e-9, atol=1e-10)
  np.testing.assert_array_equal(np.asarray(alpha)[n:], 0.0)
  state = lin.with_weights(ls, lin.init_state(ls), buffer, alpha)
  query = np.linspace(-1, 1, 5)[:, None]
  got = lin.all_preferences(ls, state, jnp.asarray(query))
  np.testing.assert_allclose(np.asarray(got), _np_psi(grid, phi.T @ ref, query), rtol=1e-9, atol=1e-10)


@pytest.mark.parametrize("solver", ["primal", "dual"])
def test_guard_keeps_the_previous_state_when_weights_are_not_finite(x64, solver):
  ls, grid, buffer, rng, _ = _stage_setup("sadpp", solver=solver)
  size = grid.size if solver == "primal" else 32
  state = lin.with_weights(ls, lin.init_state(ls), buffer, jnp.asarray(rng.normal(size=size)))
  bad = jnp.asarray(rng.normal(size=size)).at[3].set(jnp.nan)
  kept, finite = lin.guard(ls, state, buffer, bad)
  assert not bool(finite)
  for a, b in zip(jax.tree.leaves(kept), jax.tree.leaves(state)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  good = jnp.asarray(rng.normal(size=size))
  new, finite = lin.guard(ls, state, buffer, good)
  assert bool(finite)
  expected = np.asarray(good)
  if solver == "dual":  # α is stored on the valid rows only
    expected = expected * np.concatenate([np.asarray(lin.valid_weights(buffer, good.dtype)), np.zeros(4)])
  np.testing.assert_array_equal(np.asarray(lin.weights(ls, new)), expected)


@pytest.mark.parametrize("rule", RULES)
def test_fit_residual_and_bellman_error_equal_numpy(x64, rule):
  """`fit_residual`: RMS of Ψ_{k+1}(s, a) − t over the valid rows (t = OΨ_k, r + γ max Q_k(s'),
  r + γQ_{k+1}(s', π_k(s'))); `bellman_error`: eq. 5.10 over the batch (V = L_ηΨ for SADPP)."""
  ls, grid, buffer, rng, (obs, act, rew, nxt) = _stage_setup(rule)
  theta_k, theta_new = 0.5 * rng.normal(size=grid.size), 0.5 * rng.normal(size=grid.size)
  state, new_state = lin.PrimalState(jnp.asarray(theta_k)), lin.PrimalState(jnp.asarray(theta_new))
  hp = HP.as_arrays()
  data = buffer.data
  w = lin.valid_weights(buffer, data.reward.dtype)
  chunk = lin.chunk_rows(buffer, 8)
  psi_tm1, psi_t = lin.all_preferences(ls, state, data.obs, chunk), lin.all_preferences(ls, state, data.next_obs, chunk)
  quantity = lin.rule_targets(rule, psi_tm1, data.action, data.reward, psi_t, hp)
  got = float(lin.fit_residual(ls, new_state, buffer, chunk, psi_t, quantity, w, hp))

  n = len(act)
  p_s, p_n = _np_psi(grid, theta_k, obs), _np_psi(grid, theta_k, nxt)
  fitted = _np_psi(grid, theta_new, obs)[np.arange(n), act]
  if rule == "sadpp":
    target = p_s[np.arange(n), act] + rew + 0.9 * _np_softmax_mean(p_n, 0.7) - _np_softmax_mean(p_s, 0.7)
  elif rule == "lspe":
    target = rew + 0.9 * p_n.max(1)
  else:
    target = rew + 0.9 * _np_psi(grid, theta_new, nxt)[np.arange(n), p_n.argmax(1)]
  np.testing.assert_allclose(got, np.sqrt(np.mean((fitted - target) ** 2)), rtol=1e-10)

  batch = Transitions(*(x[16:24] for x in buffer.data))
  value = (lambda p: _np_log_sum_exp(p, 0.7)) if rule == "sadpp" else (lambda p: p.max(1))  # noqa: E731
  ref = np.mean(np.abs(value(_np_psi(grid, theta_new, obs[16:])) - (rew[16:] + 0.9 * value(p_n[16:]))))
  np.testing.assert_allclose(float(lin.bellman_error(ls, new_state, state, batch, hp)), ref, rtol=1e-10)
