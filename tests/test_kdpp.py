"""KDPP's fit against a float64 NumPy reference, and the incremental Gram against the full one."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpp_jax.buffer import Transitions, buffer_add, buffer_init
from dpp_jax.hparams import HParams
from dpp_jax.learners import kdpp
from dpp_jax.train import TrainConfig, make_train
from toy_env import LineWorld


def _np_kernel(x, y, rho):
  return np.exp(-(((x[:, None, :] - y[None, :, :]) / rho) ** 2).sum(-1))


def _np_softmax_mean(psi, eta):
  z = eta * (psi - psi.max(axis=1, keepdims=True))
  p = np.exp(z) / np.exp(z).sum(axis=1, keepdims=True)
  return (p * psi).sum(axis=1)


@pytest.mark.parametrize("prior", ["zero", "mean", "min"])
@pytest.mark.parametrize("ridge", ["feature", "sor"])
def test_one_fit_equals_numpy_reference(x64, prior, ridge):
  """Two fits on random transitions; the second (non-zero Ψ_k) is checked in float64."""
  env = LineWorld()
  spec = env.spec
  learner = kdpp(spec, capacity=40, prior=prior, ridge=ridge)
  hp = HParams(eta=0.7, gamma=0.9, sigma=0.2, tol=0.1, state_bandwidth=0.8, action_bandwidth=1.3).as_arrays()
  rng = np.random.default_rng(0)
  buffer = buffer_init(60, 1)
  state = learner.init(jax.random.PRNGKey(0), hp)
  batches = []
  for _ in range(2):
    obs = rng.uniform(-1, 1, size=(30, 1))
    batch = Transitions(jnp.asarray(obs), jnp.asarray(rng.integers(0, 3, 30), jnp.int32),
                        jnp.asarray(rng.normal(size=30)), jnp.asarray(obs + rng.normal(scale=0.1, size=(30, 1))))
    batches.append(batch)
    buffer = buffer_add(buffer, batch)
    prev = state
    state, _ = learner.fit(state, buffer, batch, hp)

  # Reference for the second fit, from the previous state's weights and the new dictionary.
  d = state.dictionary
  size = int(d.size)
  pts = np.asarray(d.points)[:size]
  table = spec.action_table
  scale = spec.obs_scale
  obs = np.concatenate([np.asarray(b.obs) for b in batches]) / scale
  nxt = np.concatenate([np.asarray(b.next_obs) for b in batches]) / scale
  act = np.concatenate([np.asarray(b.action) for b in batches])
  rew = np.concatenate([np.asarray(b.reward) for b in batches])
  alpha_prev = np.asarray(prev.alpha)[:size]
  b_prev = float(prev.offset)
  ka = _np_kernel(pts[:, 1:], table, 1.3)  # [C, A]

  def psi_all(s):
    return (_np_kernel(s, pts[:, :1], 0.8) * alpha_prev) @ ka + b_prev

  p_s, p_n = psi_all(obs), psi_all(nxt)
  y = p_s[np.arange(len(act)), act] + rew + 0.9 * _np_softmax_mean(p_n, 0.7) - _np_softmax_mean(p_s, 0.7)
  phi = _np_kernel(obs, pts[:, :1], 0.8) * ka[:, act].T
  offset = {"zero": 0.0, "mean": y.mean(), "min": y.min()}[prior]
  reg = 0.2**2 * len(y)
  k_dd = _np_kernel(np.concatenate([pts[:, :1], pts[:, 1:]], 1), np.concatenate([pts[:, :1], pts[:, 1:]], 1), np.array([0.8, 1.3]))
  penalty = reg * (np.eye(size) if ridge == "feature" else k_dd)
  alpha_ref = np.linalg.solve(phi.T @ phi + penalty, phi.T @ (y - offset))
  np.testing.assert_allclose(np.asarray(state.alpha)[:size], alpha_ref, rtol=1e-7, atol=1e-8)
  assert np.all(np.asarray(state.alpha)[size:] == 0)
  np.testing.assert_allclose(float(state.offset), offset, rtol=1e-10)


@pytest.mark.parametrize("window", [1, 3, 64])
def test_incremental_gram_equals_full_recomputation(x64, window):
  env = LineWorld()
  cfg = TrainConfig(iterations=6, rollouts=3, steps=20)
  hp = HParams(eta=1.0, eta_explore=1.0, gamma=0.9, sigma=0.1, tol=0.05).as_arrays()
  key = jax.random.PRNGKey(1)
  out = {}
  for gram in ("incremental", "full"):
    learner = kdpp(env.spec, capacity=48, gram=gram, gram_window=window)
    out[gram] = jax.jit(make_train(env, learner, cfg))(key, hp)
  (s_inc, m_inc), (s_full, m_full) = out["incremental"], out["full"]
  np.testing.assert_array_equal(m_inc["dictionary_size"], m_full["dictionary_size"])
  assert int(m_inc["dictionary_size"][-1]) > int(m_inc["dictionary_size"][0])  # it did grow
  np.testing.assert_allclose(s_inc.learner_state.gram, s_full.learner_state.gram, rtol=1e-10, atol=1e-10)
  np.testing.assert_allclose(s_inc.learner_state.alpha, s_full.learner_state.alpha, rtol=1e-7, atol=1e-7)
  np.testing.assert_allclose(m_inc["test_reward"], m_full["test_reward"], rtol=1e-9)


@pytest.mark.parametrize("field,value", [("ridge_centre", "prev"), ("regularizer", "sigma"), ("prior", "max"),
                                         ("ridge", "full"), ("gram", "none"), ("min_pivot_ratio", -0.1),
                                         ("min_pivot_ratio", 1.0), ("min_pivot_ratio", "1e-6")])
def test_unknown_kernel_options_are_refused_naming_the_field(field, value):
  from dpp_jax.learners.kernel import KernelConfig

  with pytest.raises(ValueError, match=f"{field} must be"):
    KernelConfig(**{field: value})


def test_min_pivot_ratio_reaches_the_fits_solve():
  """An unattainable floor (0.99: the pivots of a kernel Gram spread far more) makes every
  fit's solve go through all the jitter levels; 0 leaves the levels to finiteness."""
  from dpp_jax.solvers import JITTER_LEVELS

  env = LineWorld()
  hp = HParams(eta=0.7, gamma=0.9, sigma=0.2, tol=0.1, state_bandwidth=0.8, action_bandwidth=1.3).as_arrays()
  rng = np.random.default_rng(0)
  obs = rng.uniform(-1, 1, size=(30, 1))
  batch = Transitions(jnp.asarray(obs, jnp.float32), jnp.asarray(rng.integers(0, 3, 30), jnp.int32),
                      jnp.asarray(rng.normal(size=30), jnp.float32), jnp.asarray(obs + 0.1, jnp.float32))
  jitter = {}
  for floor in (0.0, 0.99):
    learner = kdpp(env.spec, capacity=40, min_pivot_ratio=floor)
    buffer = buffer_add(buffer_init(60, 1), batch)
    _, metrics = learner.fit(learner.init(jax.random.PRNGKey(0), hp), buffer, batch, hp)
    jitter[floor] = float(metrics["solve_jitter"])
  assert jitter[0.0] == 0.0 and jitter[0.99] == pytest.approx(JITTER_LEVELS[-1])
