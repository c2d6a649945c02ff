"""Tests of dpp_jax.operators against hand-computed values and float64 NumPy/SciPy.

References are independent of the code under test: `scipy.special.logsumexp` and
`scipy.special.softmax` in float64, or closed forms. float32 results are compared with
the float64 reference of the same (float32-rounded) inputs at rtol 1e-5.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import special

from dpp_jax import operators as ops
from dpp_jax import tabular

ETAS = (1e-3, 1e-1, 1.0, 10.0, 1e3)
NUM_ACTIONS = (1, 2, 5, 81)


def _over_batch(fn):
  """jit(vmap(fn)) over a batch [B, A] of states at one eta; returns NumPy."""
  batched = jax.jit(jax.vmap(fn, (0, None)))
  return lambda psi, eta: np.asarray(batched(psi, eta))


lse_b = _over_batch(ops.scaled_log_sum_exp)
boltzmann_b = _over_batch(ops.boltzmann_softmax)
policy_b = _over_batch(ops.softmax_policy)


def _np_lse(psi, eta):
  """L_η in float64 (eq. 3.14), through SciPy's logsumexp."""
  return special.logsumexp(eta * np.asarray(psi, np.float64)) / eta


def _np_softmax(psi, eta):
  return special.softmax(eta * np.asarray(psi, np.float64))


def _np_boltzmann(psi, eta):
  """M_η in float64 (eq. 3.15)."""
  return np.sum(_np_softmax(psi, eta) * np.asarray(psi, np.float64))


def _random_psi(seed, num_actions, scale=3.0, batch=64):
  rng = np.random.default_rng(seed)
  return scale * rng.standard_normal((batch, num_actions))


# ---------------------------------------------------------------------------------
# Hand-computed values.


def test_hand_computed_two_actions():
  # psi = [0, log 3], eta = 1: exp(psi) = [1, 3].
  psi = jnp.array([0.0, math.log(3.0)])
  np.testing.assert_allclose(ops.scaled_log_sum_exp(psi, 1.0), math.log(4.0), rtol=1e-6)
  np.testing.assert_allclose(ops.softmax_policy(psi, 1.0), [0.25, 0.75], rtol=1e-6)
  np.testing.assert_allclose(
      ops.boltzmann_softmax(psi, 1.0), 0.75 * math.log(3.0), rtol=1e-6)


def test_uniform_preferences_attain_the_gap_bound():
  # Equal preferences: pi uniform, M = c, L = c + log|A|/eta, so eq. (3.16) is tight.
  psi = jnp.full((4,), 2.5)
  for eta in (0.5, 2.0):
    np.testing.assert_allclose(ops.boltzmann_softmax(psi, eta), 2.5, rtol=1e-6)
    np.testing.assert_allclose(
        ops.scaled_log_sum_exp(psi, eta), 2.5 + math.log(4.0) / eta, rtol=1e-6)
    np.testing.assert_allclose(ops.softmax_policy(psi, eta), np.full(4, 0.25), rtol=1e-6)


def test_dpp_target_hand_computed():
  # O psi = psi(s, a) + r + gamma M psi(s') - M psi(s) (eq. 3.17)
  #       = log 3 + 0.5 + 0.9 * 1 - 0.75 log 3.
  psi_tm1 = jnp.array([0.0, math.log(3.0)])
  psi_t = jnp.array([1.0, 1.0])
  target = ops.dpp_target(psi_tm1, 1, 0.5, 0.9, psi_t, 1.0)
  np.testing.assert_allclose(target, 0.25 * math.log(3.0) + 1.4, rtol=1e-6)
  # Terminal transition: discount 0 drops the bootstrap term.
  target = ops.dpp_target(psi_tm1, 0, 0.5, 0.0, psi_t, 1.0)
  np.testing.assert_allclose(target, 0.0 + 0.5 - 0.75 * math.log(3.0), rtol=1e-6)


def test_greedy_action_and_ties():
  assert int(ops.greedy_action(jnp.array([0.1, 3.0, -2.0]))) == 1
  assert int(ops.greedy_action(jnp.array([1.0, 2.0, 2.0]))) == 1  # lowest index


def test_bellman_error_hand_computed():
  # |V_{k+1}(s) - (r + gamma V_k(s'))| = |1 - (0.5 + 0.9 * 2)| = 1.3 (eq. 5.10).
  np.testing.assert_allclose(ops.bellman_error(1.0, 0.5, 0.9, 2.0), 1.3, rtol=1e-6)
  np.testing.assert_allclose(ops.bellman_error(2.3, 0.5, 0.9, 2.0), 0.0, atol=1e-6)


# ---------------------------------------------------------------------------------
# Float64 / float32 agreement with NumPy on random inputs.


@pytest.mark.parametrize("num_actions", NUM_ACTIONS)
@pytest.mark.parametrize("eta", ETAS)
def test_matches_numpy_float64(x64, num_actions, eta):
  psi = _random_psi(num_actions, num_actions)
  batch = jnp.asarray(psi, jnp.float64)
  lse, m, pi = lse_b(batch, eta), boltzmann_b(batch, eta), policy_b(batch, eta)
  assert lse.dtype == m.dtype == pi.dtype == np.float64
  np.testing.assert_allclose(lse, [_np_lse(p, eta) for p in psi], rtol=1e-12)
  np.testing.assert_allclose(m, [_np_boltzmann(p, eta) for p in psi], rtol=1e-12,
                             atol=1e-12)
  np.testing.assert_allclose(pi, [_np_softmax(p, eta) for p in psi], rtol=1e-12,
                             atol=1e-300)


@pytest.mark.parametrize("num_actions", NUM_ACTIONS)
@pytest.mark.parametrize("eta", ETAS)
def test_matches_numpy_float32(num_actions, eta):
  """float32 within rtol 1e-5 (atol 1e-5 · scale) of float64 on the same inputs."""
  psi32 = _random_psi(100 + num_actions, num_actions).astype(np.float32)
  batch = jnp.asarray(psi32)
  lse, m, pi = lse_b(batch, eta), boltzmann_b(batch, eta), policy_b(batch, eta)
  assert lse.dtype == m.dtype == pi.dtype == np.float32
  scale = np.max(np.abs(psi32))
  np.testing.assert_allclose(lse, [_np_lse(p, eta) for p in psi32], rtol=1e-5,
                             atol=1e-5 * scale)
  np.testing.assert_allclose(m, [_np_boltzmann(p, eta) for p in psi32], rtol=1e-5,
                             atol=1e-5 * scale)
  np.testing.assert_allclose(pi, [_np_softmax(p, eta) for p in psi32], rtol=1e-4,
                             atol=1e-6)


def test_dpp_target_matches_numpy(x64):
  rng = np.random.default_rng(7)
  batch, num_actions, eta = 50, 6, 0.7
  psi_tm1 = rng.standard_normal((batch, num_actions))
  psi_t = rng.standard_normal((batch, num_actions))
  a_tm1 = rng.integers(0, num_actions, batch)
  r_t = rng.uniform(-1, 1, batch)
  discount_t = rng.uniform(0, 1, batch)
  got = jax.jit(jax.vmap(ops.dpp_target, (0, 0, 0, 0, 0, None)))(
      psi_tm1, a_tm1, r_t, discount_t, psi_t, eta)
  want = [psi_tm1[n, a_tm1[n]] + r_t[n] + discount_t[n] * _np_boltzmann(psi_t[n], eta)
          - _np_boltzmann(psi_tm1[n], eta) for n in range(batch)]
  np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_dpp_target_expectation_is_the_exact_dpp_step(x64):
  """E_{s'~P(s,a,.)} of the sampled operator = exact recursion (eq. 3.17)."""
  num_states, num_actions, gamma, eta = 6, 3, 0.8, 1.3
  rng = np.random.default_rng(3)
  P = rng.dirichlet(np.ones(num_states), (num_states, num_actions))
  R = rng.uniform(0, 1, (num_states, num_actions))
  psi = rng.standard_normal((num_states, num_actions))
  s, a, t = (g.ravel() for g in np.meshgrid(np.arange(num_states), np.arange(num_actions),
                                            np.arange(num_states), indexing="ij"))
  sampled = jax.jit(jax.vmap(ops.dpp_target, (0, 0, 0, None, 0, None)))(
      psi[s], a, R[s, a], gamma, psi[t], eta)
  expected = np.sum(P * np.asarray(sampled).reshape(P.shape), axis=-1)
  np.testing.assert_allclose(expected, tabular.dpp_step(psi, P, R, gamma, eta),
                             rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------------------------
# Inequalities: eq. (3.16) and orderings.


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_ordering_and_gap_bound(x64, dtype):
  """mean <= M_eta <= max <= L_eta <= max + log|A|/eta, so 0 <= L - M <= log|A|/eta.

  Also max - M_eta <= (|A| - 1)/(e eta), since x exp(-eta x) <= 1/(e eta).
  """
  tol = 1e-5 if dtype == np.float32 else 1e-12
  for num_actions in NUM_ACTIONS:
    psi = _random_psi(200 + num_actions, num_actions, batch=500).astype(dtype)
    hi, mean = psi.max(axis=1), psi.mean(axis=1, dtype=np.float64)
    for eta in ETAS:
      lse, m = lse_b(psi, eta), boltzmann_b(psi, eta)
      bound = math.log(num_actions) / eta
      # Exact in floating point by construction (max subtracted, weights >= 0).
      assert np.all(m <= hi) and np.all(hi <= lse)
      assert np.all(lse - m <= bound * (1 + tol) + tol * np.abs(hi))
      assert np.all(lse - hi <= bound * (1 + tol) + tol * np.abs(hi))
      assert np.all(hi - m <= (num_actions - 1) / (math.e * eta) * (1 + tol)
                    + tol * np.abs(hi))
      assert np.all(m >= mean - tol * (1 + np.abs(mean)))


def test_monotone_in_eta_and_limits(x64):
  """dM_eta/d eta = Var_pi(psi) >= 0 and dL_eta/d eta = -H(pi)/eta^2 <= 0."""
  psi = _random_psi(5, 7, batch=100)
  etas = np.geomspace(1e-3, 1e3, 40)
  m = np.stack([boltzmann_b(psi, eta) for eta in etas], axis=1)
  lse = np.stack([lse_b(psi, eta) for eta in etas], axis=1)
  assert np.all(np.diff(m, axis=1) >= -1e-12)
  assert np.all(np.diff(lse, axis=1) <= 1e-12)
  hi, mean = psi.max(axis=1), psi.mean(axis=1)
  spread = hi - psi.min(axis=1)
  # eta -> 0: pi(a) in [e^{-eta D}, e^{eta D}]/|A| (D = spread), so
  # 0 <= M - mean <= (e^{eta D} - 1) D: M -> mean.
  assert np.all(m - mean[:, None] >= -1e-12)
  small = etas <= 1.0
  assert np.all(m[:, small] - mean[:, None]
                <= np.expm1(etas[small] * spread[:, None]) * spread[:, None])
  assert np.max(m[:, 0] - mean) < 0.5
  # eta -> inf: M -> max and L -> max.
  assert np.max(hi - m[:, -1]) < 3e-3
  assert np.max(lse[:, -1] - hi) <= math.log(7) / 1e3


# ---------------------------------------------------------------------------------
# Stability at extreme eta * psi in float32.


@pytest.mark.parametrize("scale,eta", [(1e4, 1.0), (1e6, 1e-2), (1.0, 1e4), (1e2, 1e2)])
def test_extreme_float32_reaches_hard_max(scale, eta):
  """|eta psi| ~ 1e4: finite, L = M = max and pi one-hot at the argmax."""
  rng = np.random.default_rng(11)
  psi = (scale * rng.standard_normal((256, 5))).astype(np.float32)
  # Keep rows whose top-two gap times eta is large, so the hard-max limit is exact.
  top2 = np.sort(psi, axis=1)[:, -2:]
  psi = psi[eta * (top2[:, 1] - top2[:, 0]) > 40.0]
  assert psi.shape[0] > 200
  lse, m, pi = lse_b(psi, eta), boltzmann_b(psi, eta), policy_b(psi, eta)
  hi = psi.max(axis=1)
  for x in (lse, m, pi):
    assert x.dtype == np.float32 and np.all(np.isfinite(x))
  np.testing.assert_allclose(lse, hi, rtol=1e-6)
  np.testing.assert_allclose(m, hi, rtol=1e-6)
  np.testing.assert_array_equal(pi.argmax(axis=1), psi.argmax(axis=1))
  np.testing.assert_allclose(pi.max(axis=1), 1.0, rtol=1e-6)
  grad = _over_batch(jax.grad(ops.scaled_log_sum_exp))(psi, eta)
  np.testing.assert_allclose(grad, pi, atol=1e-6)


def test_large_offset_small_eta_float32():
  """psi = 1e6 + O(50) offsets, eta = 1e-2: the offset does not swamp the soft part."""
  rng = np.random.default_rng(12)
  psi32 = (1e6 + 50.0 * rng.standard_normal((64, 4))).astype(np.float32)
  eta = 1e-2
  lse, m = lse_b(psi32, eta), boltzmann_b(psi32, eta)
  assert np.all(np.isfinite(lse)) and np.all(np.isfinite(m))
  # Absolute accuracy: a few float32 ulps of 1e6 (0.0625).
  np.testing.assert_allclose(lse, [_np_lse(p, eta) for p in psi32], rtol=0, atol=0.2)
  np.testing.assert_allclose(m, [_np_boltzmann(p, eta) for p in psi32], rtol=0, atol=0.2)
  constant = np.full((1, 4), 1e6, np.float32)
  np.testing.assert_allclose(lse_b(constant, eta), 1e6 + math.log(4) / eta, rtol=0,
                             atol=0.2)


def test_grad_of_log_sum_exp_is_softmax(x64):
  psi = jnp.asarray(_random_psi(8, 5, batch=1)[0])
  for eta in (0.3, 3.0):
    np.testing.assert_allclose(jax.grad(ops.scaled_log_sum_exp)(psi, eta),
                               _np_softmax(psi, eta), rtol=1e-12, atol=1e-15)


# ---------------------------------------------------------------------------------
# Transformations: jit, vmap over batches and over a traced eta, no retracing.


def test_jit_vmap_batch_and_traced_eta(x64):
  psi = jnp.asarray(_random_psi(9, 4, batch=16))
  etas = jnp.asarray([1e-3, 0.5, 2.0, 1e3])
  # Batch over states x eta (eta traced through vmap and jit).
  f = jax.jit(jax.vmap(jax.vmap(ops.boltzmann_softmax, (0, None)), (None, 0)))
  g = jax.jit(jax.vmap(jax.vmap(ops.scaled_log_sum_exp, (0, None)), (None, 0)))
  h = jax.jit(jax.vmap(jax.vmap(ops.softmax_policy, (0, None)), (None, 0)))
  got_m, got_l, got_pi = f(psi, etas), g(psi, etas), h(psi, etas)
  assert got_m.shape == got_l.shape == (4, 16) and got_pi.shape == (4, 16, 4)
  for i, eta in enumerate(np.asarray(etas)):
    np.testing.assert_allclose(got_m[i], [_np_boltzmann(p, eta) for p in psi], rtol=1e-12)
    np.testing.assert_allclose(got_l[i], [_np_lse(p, eta) for p in psi], rtol=1e-12)
    np.testing.assert_allclose(got_pi[i], [_np_softmax(p, eta) for p in psi],
                               rtol=1e-12, atol=1e-300)


def test_new_eta_does_not_retrace():
  traces = []

  @jax.jit
  def target(psi_tm1, a_tm1, r_t, discount_t, psi_t, eta):
    traces.append(None)
    return ops.dpp_target(psi_tm1, a_tm1, r_t, discount_t, psi_t, eta)

  psi = jnp.arange(3.0)
  outs = [target(psi, 1, 0.5, discount, psi[::-1], eta)
          for eta, discount in [(1.0, 0.9), (2.0, 0.5), (1e3, 0.0)]]
  assert len(traces) == 1
  assert len({float(o) for o in outs}) == 3


def test_rank_errors():
  with pytest.raises(ValueError, match="rank 1"):
    ops.boltzmann_softmax(jnp.zeros((2, 3)), 1.0)
  with pytest.raises(ValueError, match="rank 1"):
    ops.dpp_target(jnp.zeros(3), 0, 0.0, 0.9, jnp.zeros((2, 3)), 1.0)


# ---------------------------------------------------------------------------------
# The range of exact DPP's iterates (`dpp_preference_bounds`).


@pytest.mark.parametrize("gamma,eta,num_actions", [(0.95, 0.01, 5), (0.9, 1.0, 3), (0.5, 10.0, 9)])
def test_dpp_iterates_stay_in_the_stated_range(x64, gamma, eta, num_actions):
  """Exact DPP (`tabular.dpp`, float64) on Garnet MDPs with mixed-sign rewards: every
  iterate Ψ_k and every sampled target OΨ_k lie in the range of iteration k (k + 1)."""
  num_iterations, reward_bound = 60, 2.0
  for seed in range(3):
    P, R = (np.asarray(x) for x in tabular.random_mdp(jax.random.key(seed), 7, num_actions, branching=3,
                                                        reward_range=(-reward_bound, 1.0)))
    _, history = tabular.dpp(P, R, gamma, eta, num_iterations=num_iterations, return_history=True)
    history = np.asarray(history)
    k = np.arange(num_iterations + 1)
    lower, upper = (np.asarray(b) for b in ops.dpp_preference_bounds(k, reward_bound, gamma, eta, num_actions))
    assert np.all(history.min(axis=(1, 2)) >= lower - 1e-9)
    assert np.all(history.max(axis=(1, 2)) <= upper + 1e-9)
    # Sampled targets of iterate k: every (s, a, s') with a successor of positive probability.
    s, a, t = np.nonzero(P > 0)
    targets = jax.vmap(jax.vmap(ops.dpp_target, (0, 0, 0, None, 0, None)), (0, None, None, None, 0, None))(
      history[:, s], a, R[s, a], gamma, history[:, t], eta)
    lower_next, _ = ops.dpp_preference_bounds(k + 1, reward_bound, gamma, eta, num_actions)
    assert np.all(np.asarray(targets).min(axis=1) >= np.asarray(lower_next) - 1e-9)
    assert np.all(np.asarray(targets).max(axis=1) <= upper + 1e-9)


def test_dpp_lower_range_must_grow_with_k(x64):
  """The lower end has to fall with k: a suboptimal action's preference does (its gap
  grows linearly), below any k-free range [−B, B]; and the range is not vacuous: the
  iterate falls at more than half the rate c/((1 + γ)/(1 − γ)) (the bound's slack: the
  worst case takes every next-state value at its extreme)."""
  gamma, eta, num_iterations = 0.9, 1.0, 200
  P = np.zeros((1, 2, 1)); P[..., 0] = 1.0  # one state, a good and a bad action
  R = np.array([[1.0, -1.0]])
  psi = np.asarray(tabular.dpp(P, R, gamma, eta, num_iterations=num_iterations))
  lower, upper = (float(b) for b in ops.dpp_preference_bounds(num_iterations, 1.0, gamma, eta, 2))
  assert psi.min() < -upper
  assert lower <= psi.min() < 0.5 * lower * (1 - gamma) / (1 + gamma)
