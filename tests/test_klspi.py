"""KLSPI and KLSPE (the kernel baselines of Table 5.1) against float64 NumPy references, and
their learning runs on the 2-DOF reacher.

KLSPI's fit is checked against an independent LSTD-Q and KLSPE's against a ridge fit to the
one-step TD targets (fitted Q-iteration), both on random transitions with a fixed
dictionary; the Bellman error of eq. 5.10 is checked for all three kernel learners.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpp_jax.buffer import Transitions, buffer_add, buffer_init
from dpp_jax.hparams import HParams
from dpp_jax.learners.kdpp import kdpp
from dpp_jax.learners.kernel import KernelConfig, kernel_learner
from dpp_jax.learners.kernel_exec import KernelExecution
from dpp_jax.learners.klspe import klspe
from dpp_jax.learners.klspi import klspi
from dpp_jax.sweep import make_sweep, run_sweep
from dpp_jax.train import TrainConfig, make_train
from envs_mjx import make_env
from toy_env import LineWorld

HP = HParams(eta=0.7, gamma=0.9, sigma=0.2, tol=0.1, state_bandwidth=0.8, action_bandwidth=1.3, beta=1.0)
FIXED_TOL = 1.5  # δ ≤ 1 < TOL: the second fit adds nothing to the dictionary


def _np_kernel(x, y, rho):
  return np.exp(-(((x[:, None, :] - y[None, :, :]) / rho) ** 2).sum(-1))


def _np_lse(psi, eta):
  m = psi.max(axis=1)
  return m + np.log(np.exp(eta * (psi - m[:, None])).sum(axis=1)) / eta


def _random_batch(rng, n=30):
  obs = rng.uniform(-1, 1, size=(n, 1))
  return Transitions(jnp.asarray(obs), jnp.asarray(rng.integers(0, 3, n), jnp.int32),
                     jnp.asarray(rng.normal(size=n)), jnp.asarray(obs + rng.normal(scale=0.1, size=(n, 1))))


def _two_fits(learner, hp):
  """Fit 1 grows the dictionary from random data (TOL 0.1); fit 2, checked against the
  references, reuses both batches with the dictionary fixed (TOL > 1)."""
  rng = np.random.default_rng(0)
  buffer = buffer_init(60, 1)
  state = learner.init(jax.random.PRNGKey(0), hp)
  batches = []
  for tol in (hp.tol, jnp.asarray(FIXED_TOL, hp.tol.dtype)):
    batch = _random_batch(rng)
    batches.append(batch)
    buffer = buffer_add(buffer, batch)
    prev = state
    state, metrics = learner.fit(state, buffer, batch, hp._replace(tol=tol))
  assert int(state.dictionary.size) == int(prev.dictionary.size) > 3  # fixed, non-trivial
  return prev, state, metrics, batches


class _Reference:
  """The float64 NumPy view of a fit: features, the previous and new functions."""

  def __init__(self, spec, prev, state, batches, hp):
    size = int(state.dictionary.size)
    pts = np.asarray(state.dictionary.points)[:size]
    self.size, self.rho_s = size, float(hp.state_bandwidth)
    self.pts_s = pts[:, :1]
    self.ka = _np_kernel(pts[:, 1:], spec.action_table, float(hp.action_bandwidth))  # [C, A]
    cat = lambda f: np.concatenate([np.asarray(f(b)) for b in batches])  # noqa: E731
    self.obs, self.nxt = cat(lambda b: b.obs) / spec.obs_scale, cat(lambda b: b.next_obs) / spec.obs_scale
    self.act, self.rew = cat(lambda b: b.action), cat(lambda b: b.reward)
    self.n_new = batches[-1].action.shape[0]
    self.prev = (np.asarray(prev.alpha)[:size], float(prev.offset))
    self.new = (np.asarray(state.alpha)[:size], float(state.offset))
    assert np.all(np.asarray(state.alpha)[size:] == 0)

  def f(self, weights, s):
    """[N, A] b + Σ_c α_c k_s(s, s_c) k_a(a_c, a)."""
    alpha, b = weights
    return (_np_kernel(s, self.pts_s, self.rho_s) * alpha) @ self.ka + b

  def phi(self, s, a):
    return _np_kernel(s, self.pts_s, self.rho_s) * self.ka[:, a].T


def _prior(y, prior):
  return {"zero": 0.0, "mean": y.mean(), "min": y.min()}[prior]


def _np_penalty(state, hp, ridge, n):
  """σ²N·P with P = I ("feature") or K_DD ("sor") on the used slots."""
  size = int(state.dictionary.size)
  reg = float(hp.sigma) ** 2 * n
  if ridge == "feature":
    return reg * np.eye(size)
  pts = np.asarray(state.dictionary.points)[:size]
  return reg * _np_kernel(pts, pts, np.array([float(hp.state_bandwidth), float(hp.action_bandwidth)]))


@pytest.mark.parametrize("prior,ridge,column_block", [("zero", "feature", 0), ("mean", "feature", 0), ("min", "feature", 0),
                                                     ("mean", "sor", 0), ("mean", "feature", 8), ("zero", "sor", 5)])
def test_klspi_fit_equals_numpy_lstdq(x64, prior, ridge, column_block):
  """α = (Φᵀ(Φ − γΦ'_π) + σ²N·P)⁻¹ Φᵀ(r − (1 − γ)b), π the greedy policy of Q_k; the
  cross term ΦᵀΦ'_π in one block and in blocks of 8 and 5 slots."""
  spec = LineWorld().spec
  hp = HP.as_arrays()
  learner = klspi(spec, capacity=40, prior=prior, ridge=ridge, execution=KernelExecution(column_block=column_block))
  prev, state, _, batches = _two_fits(learner, hp)
  ref = _Reference(spec, prev, state, batches, hp)
  gamma, n = 0.9, len(ref.act)
  q_next = ref.f(ref.prev, ref.nxt)
  greedy = q_next.argmax(axis=1)
  assert len(set(greedy.tolist())) > 1  # π_k is not one action everywhere
  phi, phi_next = ref.phi(ref.obs, ref.act), ref.phi(ref.nxt, greedy)
  b = _prior(ref.rew + gamma * q_next.max(axis=1), prior)
  a = phi.T @ (phi - gamma * phi_next) + _np_penalty(state, hp, ridge, n)
  alpha = np.linalg.solve(a, phi.T @ (ref.rew - (1 - gamma) * b))
  np.testing.assert_allclose(ref.new[0], alpha, rtol=1e-7, atol=1e-8)
  np.testing.assert_allclose(ref.new[1], b, rtol=1e-10, atol=1e-12)
  # The new Q is the regularised fixed point of the projected Bellman equation of π_k.
  q_new, q_new_next = ref.f(ref.new, ref.obs)[np.arange(n), ref.act], ref.f(ref.new, ref.nxt)[np.arange(n), greedy]
  residual = phi.T @ (q_new - ref.rew - gamma * q_new_next)
  np.testing.assert_allclose(residual, -_np_penalty(state, hp, ridge, n) @ ref.new[0], atol=1e-8)


@pytest.mark.parametrize("beta", [1.0, 0.4])
@pytest.mark.parametrize("prior", ["zero", "mean"])
def test_klspe_fit_equals_ridge_fit_to_td_targets(x64, beta, prior):
  """β = 1: α_{k+1} = (ΦᵀΦ + σ²N I)⁻¹Φᵀ(y − b), y = r + γ max_a Q_k(s', a) (fitted
  Q-iteration); β < 1 moves (α, b) that fraction of the way from (α_k, b_k)."""
  spec = LineWorld().spec
  hp = HP._replace(beta=beta).as_arrays()
  prev, state, _, batches = _two_fits(klspe(spec, capacity=40, prior=prior), hp)
  ref = _Reference(spec, prev, state, batches, hp)
  y = ref.rew + 0.9 * ref.f(ref.prev, ref.nxt).max(axis=1)
  b = _prior(y, prior)
  phi = ref.phi(ref.obs, ref.act)
  ridge = np.linalg.solve(phi.T @ phi + 0.2**2 * len(y) * np.eye(ref.size), phi.T @ (y - b))
  alpha_prev, b_prev = ref.prev
  np.testing.assert_allclose(ref.new[0], alpha_prev + beta * (ridge - alpha_prev), rtol=1e-7, atol=1e-8)
  np.testing.assert_allclose(ref.new[1], b_prev + beta * (b - b_prev), rtol=1e-10, atol=1e-12)
  if beta == 1.0:  # the fit is the ridge regression itself: its residual is orthogonal
    q = ref.f(ref.new, ref.obs)[np.arange(len(y)), ref.act]
    np.testing.assert_allclose(phi.T @ (y - q), 0.2**2 * len(y) * ref.new[0], atol=1e-8)


@pytest.mark.parametrize("algo", ["kdpp", "klspi", "klspe"])
def test_bellman_error_is_eq_5_10_over_the_new_samples(x64, algo):
  """mean over the iteration's samples of |V_{k+1}(s) − (r + γ V_k(s'))|, V = L_ηΨ (KDPP)
  or max_a Q (KLSPI, KLSPE)."""
  spec = LineWorld().spec
  hp = HP._replace(beta=0.5).as_arrays()
  learner = {"kdpp": kdpp, "klspi": klspi, "klspe": klspe}[algo](spec, capacity=40)
  prev, state, metrics, batches = _two_fits(learner, hp)
  ref = _Reference(spec, prev, state, batches, hp)
  value = (lambda f: _np_lse(f, 0.7)) if algo == "kdpp" else (lambda f: f.max(axis=1))
  new = slice(len(ref.act) - ref.n_new, None)
  v_new = value(ref.f(ref.new, ref.obs[new]))
  v_old_next = value(ref.f(ref.prev, ref.nxt[new]))
  expected = np.mean(np.abs(v_new - (ref.rew[new] + 0.9 * v_old_next)))
  np.testing.assert_allclose(float(metrics["bellman_error"]), expected, rtol=1e-9)
  assert expected > 1e-3


def test_the_three_learners_share_everything_but_target_and_update():
  spec = LineWorld().spec
  names = {f(spec).name for f in (kdpp, klspi, klspe)}
  assert names == {"kdpp", "klspi", "klspe"}
  assert all(isinstance(f(spec, capacity=8).config, KernelConfig) for f in (kdpp, klspi, klspe))
  with pytest.raises(ValueError, match="target must be"):
    kernel_learner(spec, KernelConfig(), target="max", update="one_shot", name="x")
  with pytest.raises(ValueError, match="update must be"):
    kernel_learner(spec, KernelConfig(), target="greedy", update="lspe", name="x")
  with pytest.raises(ValueError, match="capacity"):
    klspe(spec, capacity=0)


@pytest.mark.parametrize("column_block", [0, 8])
def test_klspi_tol_sweep_under_one_capacity_matches_separate_runs(column_block):
  """A vmapped TOL grid (dictionaries of different sizes in one program) equals its runs
  one by one; with blocks of 8 slots each run's block loop under `vmap` runs to the
  batch's largest trip count, which must add nothing to the smaller dictionaries."""
  env = LineWorld()
  cfg = TrainConfig(iterations=5, rollouts=3, steps=20)
  train = make_train(env, klspi(env.spec, capacity=48, execution=KernelExecution(column_block=column_block)), cfg)
  hp = HParams(eta_explore=1.0, gamma=0.9, sigma=0.1, state_bandwidth=2.0)
  sweep = make_sweep(hp, seeds=[0], grid={"tol": [0.02, 0.3, 0.9]})
  _, batched = run_sweep(train, sweep)
  single = jax.jit(train)
  for r in range(sweep.size):
    _, m = single(sweep.keys[r], jax.tree.map(lambda x: x[r], sweep.hparams))
    np.testing.assert_array_equal(np.asarray(batched["dictionary_size"])[r], np.asarray(m["dictionary_size"]))
    np.testing.assert_allclose(np.asarray(batched["test_reward"])[r], np.asarray(m["test_reward"]), rtol=1e-4, atol=1e-4)
  sizes = np.asarray(batched["dictionary_size"])[:, -1]
  assert sizes[0] > sizes[1] > sizes[2] >= 1, sizes  # smaller TOL, larger dictionary
  assert not np.asarray(batched["dictionary_full"]).any()


# Hyperparameters from a small grid (σ ∈ {0.001 … 0.1}, η_explore ∈ {0.03, 0.1}, β ∈ {0.5, 1})
# on seeds 0–7; the rest are `HParams` defaults. Measured (float32, this CPU), the mean over
# 4 seeds of each run's best greedy test reward, for the 8 groups of seeds 0–3, 4–7, …,
# 28–31: KLSPI −2.1 … −3.6, KLSPE −0.9 … −6.8; a policy that has learned nothing scores
# −100.5 (stop at θ = 0) and the iteration-0 greedy policies averaged −97 … −209.
REACHER_RUNS = {
  "klspi": (klspi, HParams(sigma=0.03), -10.0),
  "klspe": (klspe, HParams(sigma=0.01, eta_explore=0.1, beta=0.5), -15.0),
}


@pytest.mark.parametrize("algo", sorted(REACHER_RUNS))
def test_learns_the_two_dof_reacher(algo):
  """Absolute angles (the target is reachable), T = 20, I = 5, J = 50, seeds 0–3."""
  factory, hp, threshold = REACHER_RUNS[algo]
  env = make_env("reacher", dof=2, angles="absolute", kinematics="analytic")
  train = make_train(env, factory(env.spec, capacity=256), TrainConfig(iterations=20, rollouts=5, steps=50))
  _, m = run_sweep(train, make_sweep(hp, seeds=range(4)))
  best = np.asarray(m["test_reward"]).max(axis=1)
  assert best.mean() > threshold, best
  assert not np.asarray(m["nan"]).any()
  assert not np.asarray(m["dictionary_full"]).any()
