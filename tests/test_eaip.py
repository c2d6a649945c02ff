"""dpp_jax.eaip against independent references: movement-primitives (DMPs), dtw-python (DTW),
float64 NumPy (A.11, A.14) and Monte Carlo (conditioning); plus behaviour and bad input."""

import numpy as np
import pytest

import jax
import jax.numpy as jnp

import dpp_jax.eaip as E
from dpp_jax.eaip import api, dmp, dtw, ip
from scripts.studies.eaip import study
from dpp_jax.eaip import toy

mp_dmp = pytest.importorskip("movement_primitives.dmp._dmp")
mp_ft = pytest.importorskip("movement_primitives.dmp._forcing_term")
dtw_py = pytest.importorskip("dtw")

T = 200
CFG = E.dmp_config(T, n_basis=12)


def _smooth(rng, n=T, d=1):
  s = np.linspace(0, 1, n)[:, None]
  k = np.arange(1, 4)[None]
  return (np.sin(np.pi * s * k) @ rng.normal(size=(3, d))) + 2.0 * s + rng.normal(size=d)


# ---------------------------------------------------------------- DMPs vs movement-primitives

def test_design_matrix_matches_movement_primitives(x64):
  ft = mp_ft.ForcingTerm(1, CFG.n_basis, 1.0, 0.0, CFG.overlap, CFG.alpha_x)
  times = np.linspace(0.0, 1.0, T)
  ours = np.asarray(dmp.design_matrix(T, CFG, jnp.float64))
  np.testing.assert_allclose(ours, ft.design_matrix(times).T, rtol=1e-10, atol=1e-14)


def test_fit_matches_movement_primitives(x64):
  y = _smooth(np.random.default_rng(0))[:, 0]
  times = np.linspace(0.0, 1.0, T)
  w_ref, *_, goal, _, _ = mp_dmp.dmp_imitate(times, y[:, None], CFG.n_basis, 0.0, CFG.alpha_y, CFG.beta_y,
                                              CFG.overlap, CFG.alpha_x, False)
  theta = np.asarray(dmp.fit_weights(jnp.asarray(y), CFG))
  np.testing.assert_allclose(theta[:-1], w_ref[0], rtol=1e-6, atol=1e-6 * np.abs(w_ref).max())
  assert theta[-1] == pytest.approx(goal[0])


def test_rollout_matches_movement_primitives(x64):
  rng = np.random.default_rng(1)
  ft = mp_ft.ForcingTerm(1, CFG.n_basis, 1.0, 0.0, CFG.overlap, CFG.alpha_x)
  ft.weights_ = rng.normal(0, 200, (1, CFG.n_basis))
  y0, g = np.array([0.3]), np.array([1.7])
  _, y_ref = mp_dmp.dmp_open_loop(1.0, 0.0, CFG.dt, y0.copy(), g, CFG.alpha_y, CFG.beta_y, ft, int_dt=CFG.dt,
                                  step_function=mp_dmp.dmp_step_euler)
  theta = jnp.asarray(np.append(ft.weights_[0], g))
  ours = np.asarray(dmp.rollout(theta, 0.3, 0.0, 1.0, T, CFG))
  np.testing.assert_allclose(ours, y_ref[:T, 0], rtol=1e-9, atol=1e-9)


def test_rollout_from_a_later_phase_continues_the_full_rollout(x64):
  theta = jnp.asarray(np.append(np.random.default_rng(2).normal(0, 100, CFG.n_basis), 1.0))
  full = dmp.rollout(theta, 0.0, 0.0, 1.0, T, CFG)
  # The state at step 50 (velocity from the scheme's own update) restarts the same trajectory.
  vel = (full[50] - full[49]) / CFG.dt
  tail = dmp.rollout(theta, full[50], vel, dmp.phase(jnp.asarray(50.0), CFG), T - 50, CFG)
  np.testing.assert_allclose(np.asarray(tail), np.asarray(full[50:]), rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("length", [3, 7, T])
def test_finite_differences_match_np_gradient(length, x64):
  y = np.random.default_rng(3).normal(size=T)
  ours = np.asarray(dmp.finite_differences(jnp.asarray(y), jnp.asarray(length), 0.1))
  np.testing.assert_allclose(ours[:length], np.gradient(y[:length], 0.1), rtol=1e-12)
  assert np.all(ours[length:] == 0)


def test_dmp_reproduces_its_demonstration():
  demo = toy.train_test(0)[0].trajectories[4]
  cfg = E.dmp_config(toy.N_STEPS)
  theta = E.fit_dmp(demo, cfg)
  rec = np.asarray(E.rollout(theta, demo[0], toy.N_STEPS, cfg))
  err = np.abs(rec - demo)
  assert err.mean() < 2.0 and err.max() < 5.0, (err.mean(), err.max())  # px, on a 500 px movement
  np.testing.assert_allclose(np.asarray(theta[:, -1]), demo[-1], rtol=1e-6)


# ---------------------------------------------------------------- DTW vs dtw-python

@pytest.mark.parametrize("seed", range(4))
def test_open_end_dtw_matches_dtw_python(seed):
  rng = np.random.default_rng(seed)
  n, m, d = rng.integers(5, 40), rng.integers(20, 60), 2
  q, r = rng.normal(size=(n, d)), rng.normal(size=(m, d)).cumsum(0) * 0.3
  closed = dtw_py.dtw(q, r, keep_internals=True)  # symmetric2
  qp = np.zeros((60, d), np.float32)
  qp[:n] = q
  row = np.asarray(dtw.last_row(jnp.asarray(qp), jnp.asarray(r, jnp.float32), jnp.asarray(n)))
  np.testing.assert_allclose(row, closed.costMatrix[-1], rtol=1e-5)
  opened = dtw_py.dtw(q, r, open_end=True)
  t_star, dist = dtw.open_end_dtw(jnp.asarray(qp), jnp.asarray(r, jnp.float32), jnp.asarray(n))
  assert int(t_star) == int(opened.index2[-1])
  assert float(dist) == pytest.approx(opened.normalizedDistance, rel=1e-5)
  assert float(dtw.dtw_distance(jnp.asarray(q, jnp.float32), jnp.asarray(r, jnp.float32))) == pytest.approx(
    closed.distance, rel=1e-5)


def test_estimate_phase_batches_queries_of_different_lengths():
  rng = np.random.default_rng(5)
  ref = rng.normal(size=(50, 1)).cumsum(0)
  queries = [ref[: k] + 0.05 * rng.normal(size=(k, 1)) for k in (5, 17, 33, 50)]
  t_star, x_star, dist = E.estimate_phase(ref, queries, config=CFG)
  for k, q in enumerate(queries):
    al = dtw_py.dtw(q, ref, open_end=True)
    assert int(t_star[k]) == int(al.index2[-1])
    assert float(dist[k]) == pytest.approx(al.normalizedDistance, rel=1e-5)
  np.testing.assert_allclose(np.asarray(x_star), np.exp(-CFG.alpha_x * CFG.tau * CFG.dt * np.asarray(t_star)), rtol=1e-6)


# ---------------------------------------------------------------- A.11, A.12, A.14

def test_observed_forcing_matches_numpy(x64):
  rng = np.random.default_rng(6)
  y = _smooth(rng)[:, 0]
  n, t_star = 40, 59
  f, valid = ip.observed_forcing(jnp.asarray(y), jnp.asarray(n), jnp.asarray(t_star), T, CFG)
  y_res = np.interp(np.arange(t_star + 1) * (n - 1) / t_star, np.arange(n), y[:n])
  yd = np.gradient(y_res, CFG.dt)
  ydd = np.gradient(yd, CFG.dt)
  ref = ydd / CFG.tau**2 - CFG.alpha_y * (-CFG.beta_y * y_res - yd / CFG.tau)
  np.testing.assert_allclose(np.asarray(f)[: t_star + 1], ref, rtol=1e-9, atol=1e-9)
  assert np.asarray(valid).sum() == t_star + 1 and np.all(np.asarray(f)[t_star + 1 :] == 0)


def test_observation_matrix_maps_theta_to_observed_forcing(x64):
  # A.11 = A.12: Φ̃θ of a fitted DoF reproduces its forcing f* = Φw + α_yβ_y g (least-squares residual only).
  y = _smooth(np.random.default_rng(7), d=2)
  theta = np.asarray(E.fit_dmp(y, CFG)).reshape(-1)
  omega = np.asarray(ip.observation_matrix(T, 2, 0, CFG, jnp.float64))
  assert omega.shape == (2 * T, 2 * (CFG.n_basis + 1))
  for d in range(2):
    f, _ = ip.observed_forcing(jnp.asarray(y[:, d]), jnp.asarray(T), jnp.asarray(T - 1), T, CFG)
    pred = (omega @ theta)[d * T : (d + 1) * T]
    rel = np.linalg.norm(pred[:-1] - np.asarray(f)[:-1]) / np.linalg.norm(np.asarray(f)[:-1])
    assert rel < 0.05, rel
  np.testing.assert_array_equal(omega[:T, CFG.n_basis + 1 :], 0)


def _problem(rng, p=12, s=5, k=9):
  thetas = rng.normal(size=(s, p)) * rng.uniform(0.5, 3, p)
  omega = rng.normal(size=(k, p))
  prec = rng.uniform(0.5, 4, k)
  prec[[1, 4]] = 0.0  # unobserved rows
  f = rng.normal(size=k) * 3
  return thetas, omega, f, prec


def test_condition_matches_numpy_a14(x64):
  thetas, omega, f, prec = _problem(np.random.default_rng(8))
  mu = thetas.mean(0)
  sigma = (thetas - mu).T @ (thetas - mu) / len(thetas)  # A.8, rank S−1 < P
  obs = prec > 0
  om, a = omega[obs], np.diag(1 / prec[obs]) + omega[obs] @ sigma @ omega[obs].T
  mean_ref = mu + sigma @ om.T @ np.linalg.solve(a, f[obs] - om @ mu)
  cov_ref = sigma - sigma @ om.T @ np.linalg.solve(a, om @ sigma)
  post = ip.condition(ip.fit_gaussian(jnp.asarray(thetas)), jnp.asarray(omega), jnp.asarray(f), jnp.asarray(prec))
  np.testing.assert_allclose(np.asarray(post.mean), mean_ref, rtol=1e-9, atol=1e-9)
  np.testing.assert_allclose(np.asarray(ip.covariance(post)), cov_ref, rtol=1e-8, atol=1e-9)


def test_condition_float32_close_to_float64():
  thetas, omega, f, prec = _problem(np.random.default_rng(9))
  with jax.enable_x64(True):
    ref = ip.condition(ip.fit_gaussian(jnp.asarray(thetas)), jnp.asarray(omega), jnp.asarray(f), jnp.asarray(prec))
    ref_mean = np.asarray(ref.mean)
  post = ip.condition(ip.fit_gaussian(jnp.asarray(thetas, jnp.float32)), jnp.asarray(omega, jnp.float32),
                      jnp.asarray(f, jnp.float32), jnp.asarray(prec, jnp.float32))
  np.testing.assert_allclose(np.asarray(post.mean), ref_mean, rtol=1e-4, atol=1e-4 * np.abs(ref_mean).max())


def test_condition_float32_with_nearly_noiseless_rows():
  # Precisions of 1e8: cond(Λ) ~ 1e9, past a float32 Cholesky; the QR of [R^½ΩD; I] copes.
  thetas, omega, f, prec = _problem(np.random.default_rng(13))
  prec = prec * 1e8
  with jax.enable_x64(True):
    ref = ip.condition(ip.fit_gaussian(jnp.asarray(thetas)), jnp.asarray(omega), jnp.asarray(f), jnp.asarray(prec))
    ref_mean, ref_cov = np.asarray(ref.mean), np.asarray(ip.covariance(ref))
  post = ip.condition(ip.fit_gaussian(jnp.asarray(thetas, jnp.float32)), jnp.asarray(omega, jnp.float32),
                      jnp.asarray(f, jnp.float32), jnp.asarray(prec, jnp.float32))
  scale = np.abs(thetas).max()
  np.testing.assert_allclose(np.asarray(post.mean), ref_mean, atol=1e-3 * scale)
  np.testing.assert_allclose(np.asarray(ip.covariance(post)), ref_cov, atol=1e-4 * scale**2)


def test_condition_matches_a_sampled_joint_gaussian():
  # Draw (θ, F) jointly from the singular prior and the noise model; the regression of θ
  # on the observed rows of F estimates E[θ | F] independently of A.14's algebra.
  rng = np.random.default_rng(10)
  thetas, omega, f, prec = _problem(rng)
  n = 400_000
  mu = thetas.mean(0)
  th = mu + rng.normal(size=(n, len(thetas))) @ (thetas - mu) / np.sqrt(len(thetas))
  obs = prec > 0
  fs = th @ omega[obs].T + rng.normal(size=(n, obs.sum())) / np.sqrt(prec[obs])
  x = np.column_stack([np.ones(n), fs])
  coef = np.linalg.lstsq(x, th, rcond=None)[0]
  mc_mean = np.concatenate([[1.0], f[obs]]) @ coef
  resid = th - x @ coef
  mc_cov = resid.T @ resid / n
  post = ip.condition(ip.fit_gaussian(jnp.asarray(thetas, jnp.float32)), jnp.asarray(omega, jnp.float32),
                      jnp.asarray(f, jnp.float32), jnp.asarray(prec, jnp.float32))
  scale = np.sqrt(np.diag(thetas.T @ thetas / len(thetas))).max()
  np.testing.assert_allclose(np.asarray(post.mean), mc_mean, atol=0.03 * scale)
  np.testing.assert_allclose(np.asarray(ip.covariance(post)), mc_cov, atol=0.03 * scale**2)


def test_sampling_a_rank_deficient_prior():
  rng = np.random.default_rng(11)
  thetas = rng.normal(size=(4, 10))
  g = ip.fit_gaussian(jnp.asarray(thetas, jnp.float32))
  draws = np.asarray(ip.sample(g, jax.random.key(0), 100_000), np.float64)
  mu = thetas.mean(0)
  sigma = (thetas - mu).T @ (thetas - mu) / 4
  np.testing.assert_allclose(np.cov(draws.T, bias=True), sigma, atol=0.03 * np.abs(sigma).max())
  # Every draw stays in the span of the demonstrations' deviations (rank 3 of 10).
  basis = np.linalg.svd(thetas - mu)[2][:3]
  dev = draws - mu
  assert np.abs(dev - dev @ basis.T @ basis).max() < 1e-3 * np.abs(dev).max()


# ---------------------------------------------------------------- behaviour on the toy task

@pytest.fixture(scope="module")
def toy_data():
  return toy.train_test(0)


def test_fully_observed_human_predicts_the_robot_of_a_training_demo(toy_data):
  # Ten demos: the human DoF X (26 parameters) pins down the 10 coordinates of the prior.
  # The DTW reference is the demo itself, so t* = T − 1 and A.11 sees the demo unresampled.
  train, _ = toy_data
  cfg = E.dmp_config(toy.N_STEPS)
  demos = train.trajectories[::3]
  j = 4
  model = E.fit(demos, cfg)._replace(reference=jnp.asarray(demos[j], jnp.float32))
  pred = E.predict(model, demos[j][None, :, :1], observed=(0,), config=cfg, noise_var=1e4)
  assert int(pred.t_star[0]) == toy.N_STEPS - 1
  robot = np.asarray(E.rollout(pred.posterior.mean[0], demos[j, 0], toy.N_STEPS, cfg))[:, 1]
  own = np.asarray(E.rollout(model.thetas[j], demos[j, 0], toy.N_STEPS, cfg))[:, 1]
  others = np.asarray(E.rollout(model.thetas, demos[:, 0], toy.N_STEPS, cfg))[:, :, 1]
  nearest = np.abs(others - own).mean(axis=1)[np.arange(len(demos)) != j].min()
  err = np.abs(robot - own).mean()
  assert err < 0.5 * nearest, (err, nearest)  # px: closer to its own Y than to any other demo's


def test_eaip_beats_ip_at_short_observation(toy_data):
  train, test = toy_data
  cfg = E.dmp_config(toy.N_STEPS)
  settings = study.Settings(lengths=(25, 50, 100))
  res = study.fig_a4(train, test, cfg, settings)
  for obs in ("full", "x_only"):
    ip_err, ea_err = res[f"ip_{obs}"].mean(1), res[f"eaip_{obs}"].mean(1)
    # Stated margin: at every short length the EaIP's mean error is at most 70 % of the IP's.
    assert np.all(ea_err <= 0.7 * ip_err), (obs, ip_err, ea_err)


def test_posterior_y_scales_with_the_environment(toy_data):
  train, test = toy_data
  cfg = E.dmp_config(toy.N_STEPS)
  sets = study.fig_a3(train, test.trajectories[0], (125.0, 305.0, 380.0), cfg, n_samples=20)
  peaks = [s.mean[:, 1].max() for s in sets]
  assert peaks[0] < peaks[1] < peaks[2]
  for s in sets:
    assert toy.clears(s.mean, s.height)


# ---------------------------------------------------------------- bad input

@pytest.fixture(scope="module")
def small_model():
  rng = np.random.default_rng(12)
  demos = np.stack([_smooth(rng, d=2) for _ in range(6)])
  return demos, E.fit(demos, CFG, env=np.arange(6.0))


def _no_compile(monkeypatch):
  def boom(*a, **k):
    raise AssertionError("a kernel was called before validation failed")
  for name in ("_predict", "_fit_dmps", "_phases", "_rollouts"):
    monkeypatch.setattr(api, name, boom)


@pytest.mark.parametrize("bad, match", [(np.nan, "demos"), (np.inf, "demos")])
def test_fit_rejects_non_finite(bad, match, small_model, monkeypatch):
  demos = small_model[0].copy()
  demos[2, 10, 1] = bad
  _no_compile(monkeypatch)
  with pytest.raises(ValueError, match=match):
    E.fit(demos, CFG)


def test_fit_rejects_ragged_demos(monkeypatch):
  _no_compile(monkeypatch)
  with pytest.raises(ValueError, match="demos: every trajectory must have the same length"):
    E.fit([np.zeros((10, 2)), np.zeros((12, 2))], CFG)


@pytest.mark.parametrize("field", ["alpha_y", "beta_y", "alpha_x", "tau", "dt"])
@pytest.mark.parametrize("value", [0.0, -1.0])
def test_non_positive_constants(field, value, small_model, monkeypatch):
  _no_compile(monkeypatch)
  with pytest.raises(ValueError, match=f"config.{field}"):
    E.fit(small_model[0], CFG._replace(**{field: value}))


def test_bad_n_basis(small_model, monkeypatch):
  _no_compile(monkeypatch)
  with pytest.raises(ValueError, match="config.n_basis"):
    E.fit_dmp(small_model[0][0], CFG._replace(n_basis=0))


def test_predict_rejects_bad_observations(small_model, monkeypatch):
  demos, model = small_model
  _no_compile(monkeypatch)
  env = np.array([1.0])
  with pytest.raises(ValueError, match="queries"):
    E.predict(model, [], observed=(0,), config=CFG, env=env)
  with pytest.raises(ValueError, match="queries"):
    E.predict(model, np.zeros((1, 0, 1)), observed=(0,), config=CFG, env=env)
  with pytest.raises(ValueError, match="longer than the reference"):
    E.predict(model, np.zeros((1, T + 5, 1)), observed=(0,), config=CFG, env=env)
  q = demos[:1, :50, :1].copy()
  q[0, 3, 0] = np.nan
  with pytest.raises(ValueError, match="queries has a NaN"):
    E.predict(model, q, observed=(0,), config=CFG, env=env)
  with pytest.raises(ValueError, match="lengths"):
    E.predict(model, demos[:1, :50, :1], [60], observed=(0,), config=CFG, env=env)
  with pytest.raises(ValueError, match="columns"):
    E.predict(model, demos[:1, :50], observed=(0,), config=CFG, env=env)
  with pytest.raises(ValueError, match="observed"):
    E.predict(model, demos[:1, :50, :1], observed=(5,), config=CFG, env=env)


def test_predict_rejects_bad_env(small_model, monkeypatch):
  demos, model = small_model
  _no_compile(monkeypatch)
  q = demos[:2, :50, :1]
  with pytest.raises(ValueError, match="env must be"):
    E.predict(model, q, observed=(0,), config=CFG, env=np.zeros((2, 3)))
  with pytest.raises(ValueError, match="env is required"):
    E.predict(model, q, observed=(0,), config=CFG)
  with pytest.raises(ValueError, match="env has a NaN"):
    E.predict(model, q, observed=(0,), config=CFG, env=np.array([[np.nan], [1.0]]))
  with pytest.raises(ValueError, match="noise_var"):
    E.predict(model, q, observed=(0,), config=CFG, env=np.ones(1), noise_var=0.0)
  with pytest.raises(ValueError, match="env must be"):
    E.fit(demos, CFG, env=np.zeros(4))


def test_estimate_phase_rejects_wrong_width(monkeypatch):
  _no_compile(monkeypatch)
  with pytest.raises(ValueError, match="columns"):
    E.estimate_phase(np.zeros((20, 2)), np.zeros((1, 10, 3)), config=CFG)
