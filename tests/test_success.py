"""Tests of dpp_jax/success.py against independent references: curves by hand, the group
distribution by enumerating every subset (itertools.combinations), scipy.stats where
installed (a test extra through scikit-learn), closed forms of the Clopper–Pearson ends,
and the stopping protocol of a real vmapped run on the toy line world."""

import dataclasses
import itertools
import math
from fractions import Fraction

import jax
import numpy as np
import pytest

from dpp_jax import success as su
from dpp_jax.hparams import HParams
from dpp_jax.learners import KernelExecution, kdpp
from dpp_jax.sweep import make_sweep
from dpp_jax.train import TrainConfig, make_trainer
from toy_env import LineWorld

F, T = False, True
# 4 runs × 5 iterations: run 0 succeeds at 1 and loses it, run 1 never, run 2 at 0 and 4,
# run 3 at 3 only.
SUCCESS = np.array([
  [F, T, F, F, F],
  [F, F, F, F, F],
  [T, F, F, F, T],
  [F, F, F, T, F],
])


def test_first_success_ever_and_curve_by_hand():
  np.testing.assert_array_equal(su.first_success(SUCCESS), [1, -1, 0, 3])
  np.testing.assert_array_equal(su.success_ever(SUCCESS), [T, F, T, T])
  # By iteration k: runs {2}, {0, 2}, {0, 2}, {0, 2, 3}, {0, 2, 3} of 4.
  np.testing.assert_array_equal(su.cumulative_success(SUCCESS), [0.25, 0.5, 0.5, 0.75, 0.75])
  assert su.cumulative_success(SUCCESS).dtype == np.float64
  # The per-iteration rate (ours, this iteration's policy) is not the thesis's curve.
  np.testing.assert_array_equal(SUCCESS.mean(axis=0), [0.25, 0.25, 0.0, 0.25, 0.25])


def _enumerated(ever, group):
  """Every group of `group` distinct runs, equally likely: (P(k) as Fractions, sorted rates)."""
  counts = np.zeros(group + 1, np.int64)
  rates = []
  for subset in itertools.combinations(range(len(ever)), group):
    k = int(sum(ever[i] for i in subset))
    counts[k] += 1
    rates.append(Fraction(k, group))
  total = int(counts.sum())
  return [Fraction(int(c), total) for c in counts], sorted(rates)


def _quantile(sorted_rates, p):
  """Lower quantile of the enumeration: the ceil(p·M)-th smallest of the M group rates."""
  m = len(sorted_rates)
  return float(sorted_rates[math.ceil(Fraction(p) * m) - 1])


@pytest.mark.parametrize("pool, group", [
  ([T, F, T, T, F, F, T], 4),
  ([T] * 6 + [F] * 3, 5),
  ([F] * 8, 3),  # nobody succeeded: the rate is 0 in every group
  ([T] * 8, 8),  # the whole pool: one group
  ([T, F, F, F, F, F, F, F, F, T, F, T], 10),
  ([T, F], 1),  # cdf = 0.5 exactly at rate 0: the lower median is 0, not 1
  ([T] + [F] * 9, 1),  # cdf = 0.9 exactly at rate 0: q(0.9) = 0
])
def test_group_distribution_matches_every_subset(pool, group):
  ever = np.array(pool)
  dist = su.group_success_distribution(ever, group, threshold=0.5)
  pmf, rates = _enumerated(ever, group)
  # Both are the same exact rational rounded once to float64 (C(K,k)·C(N−K,g−k) counts the
  # subsets with k successes): equal to the bit.
  np.testing.assert_array_equal(dist.pmf, [float(p) for p in pmf])
  np.testing.assert_array_equal(dist.rates, np.arange(group + 1) / group)
  assert dist.median == _quantile(rates, Fraction(1, 2))
  assert dist.band == (_quantile(rates, Fraction(1, 10)), _quantile(rates, Fraction(9, 10)))
  expected = sum(p for k, p in enumerate(pmf) if Fraction(k, group) >= Fraction(1, 2))
  assert dist.p_at_least == pytest.approx(float(expected), rel=1e-14, abs=1e-15)
  assert (dist.pool_runs, dist.pool_successes, dist.group) == (len(pool), sum(pool), group)


def test_group_distribution_thresholds_at_the_edges():
  ever = np.array([T, F, T, T, F, F, T])
  dist = su.group_success_distribution(ever, 4, threshold=0.0)
  assert dist.p_at_least == pytest.approx(1.0, abs=1e-15)
  assert su.group_success_distribution(ever, 4).p_at_least is None
  pmf, _ = _enumerated(ever, 4)
  # rate ≥ 0.75 means k ≥ 3 (0.75·4 = 3 exactly), not k ≥ 4.
  assert su.group_success_distribution(ever, 4, threshold=0.75).p_at_least == pytest.approx(float(pmf[3] + pmf[4]))


def test_group_distribution_against_scipy_hypergeom():
  stats = pytest.importorskip("scipy.stats")
  ever = np.array([T] * 70 + [F] * 30)  # a 100-run pool at 0.70 (the 10-DOF rate)
  dist = su.group_success_distribution(ever, 10, threshold=0.8)
  ref = stats.hypergeom(100, 70, 10)
  np.testing.assert_allclose(dist.pmf, ref.pmf(np.arange(11)), rtol=1e-12, atol=1e-300)
  assert dist.p_at_least == pytest.approx(ref.sf(7), rel=1e-12)
  # scipy's ppf is the same lower quantile (min k with cdf ≥ q).
  assert dist.median == ref.ppf(0.5) / 10
  assert dist.band == (ref.ppf(0.1) / 10, ref.ppf(0.9) / 10)


@pytest.mark.parametrize("k, n", [(0, 10), (3, 10), (10, 10), (70, 100), (86, 100), (1, 3000)])
def test_binomial_interval_against_scipy(k, n):
  stats = pytest.importorskip("scipy.stats")
  ref = stats.binomtest(k, n)
  for method, name in (("clopper-pearson", "exact"), ("wilson", "wilson")):
    ci = ref.proportion_ci(0.95, name)
    low, high = su.binomial_interval(k, n, 0.95, method=method)
    np.testing.assert_allclose([low, high], [ci.low, ci.high], rtol=1e-9, atol=1e-12, err_msg=method)


def test_clopper_pearson_closed_form_ends():
  # k = 0: (1 − p_U)^n = α/2; k = n: p_L^n = α/2 (no scipy needed).
  for n in (1, 5, 10, 57):
    assert su.binomial_interval(0, n) == (0.0, pytest.approx(1 - 0.025 ** (1 / n), rel=1e-12))
    assert su.binomial_interval(n, n) == (pytest.approx(0.025 ** (1 / n), rel=1e-12), 1.0)
  low, high = su.binomial_interval(5, 10, confidence=0.5)
  assert low < 0.5 < high and (low, high) == pytest.approx((1 - high, 1 - low), rel=1e-12)  # symmetric at k = n/2


def test_success_summary_by_hand():
  out = su.success_summary({"success": SUCCESS, "test_reward": np.zeros(SUCCESS.shape)})
  assert (out["runs"], out["iterations"], out["ever_count"]) == (4, 5, 3)
  assert out["ever"] == 0.75 and out["final"] == 0.25
  assert out["first_success_median"] == 1.0  # median of 1, 0, 3
  assert out["curve"] == [0.25, 0.5, 0.5, 0.75, 0.75]
  assert out["ever_interval"] == pytest.approx(list(su.binomial_interval(3, 4)))
  # 4 runs < 10: no 10-run band.
  assert out["group_band"] is None and out["group_median"] is None and out["group"] == 10
  small = su.success_summary({"success": SUCCESS}, threshold=1.0, group=2)
  dist = su.group_success_distribution(np.array([T, F, T, T]), 2, threshold=1.0)
  assert small["group_band"] == list(dist.band) and small["group_median"] == dist.median
  assert small["group_p_at_least"] == dist.p_at_least == pytest.approx(0.5)  # 3 of the 6 pairs are both successes
  none = su.success_summary({"success": np.zeros((12, 3), bool)})
  assert none["first_success_median"] is None and none["group_band"] == [0.0, 0.0] and none["ever"] == 0.0


def test_summary_is_json_ready():
  import json

  out = su.success_summary({"success": np.ones((10, 2), bool)}, threshold=0.8)
  assert json.loads(json.dumps(out)) == out


# --- the stopping protocol of a real run ---------------------------------------------------

ENV = LineWorld()
# chunk_batches=1: the free and the stopped run are two programs, equal per batch up to the
# first success (tests/test_keep_learned.py). TOL = 0.5: a coarse dictionary, with which
# some of these 6 runs succeed and then lose it.
LEARNER = kdpp(ENV.spec, capacity=64, prior="zero", execution=KernelExecution(chunk_batches=1))
HP = HParams(eta=1.0, eta_explore=2.0, gamma=0.9, sigma=0.1, tol=0.5)
CFG = TrainConfig(iterations=8, rollouts=2, steps=30)


def _metrics(cfg):
  trainer = make_trainer(ENV, LEARNER, cfg)
  sweep = make_sweep(HP, seeds=range(6))
  fn = jax.jit(jax.vmap(lambda k, h: trainer.run(trainer.init(k, h), h, cfg.iterations)))
  return jax.tree.map(np.asarray, fn(sweep.keys, sweep.hparams)[1])


def test_curve_of_free_runs_is_the_stopping_protocols_success():
  """The docstring's claim: under `stop_at_success` the share of runs succeeding at
  iteration k is the cumulative curve of the same runs made without the protocol."""
  free = _metrics(CFG)
  held = _metrics(dataclasses.replace(CFG, stop_at_success=True))
  curve = su.cumulative_success(free["success"])
  assert 0 < curve[-1] and not np.array_equal(curve, free["success"].mean(axis=0)), \
    "the runs must succeed and lose it for this test to mean anything"
  np.testing.assert_array_equal(held["success"].mean(axis=0, dtype=np.float64), curve)
  np.testing.assert_array_equal(su.first_success(held["success"]), su.first_success(free["success"]))


# --- bad input -----------------------------------------------------------------------------


@pytest.mark.parametrize("fn, args, match", [
  (su.cumulative_success, (np.ones((3, 4), np.int32),), "must be a bool array"),
  (su.cumulative_success, (np.ones((3, 4)),), "must be a bool array"),
  (su.cumulative_success, (np.ones(4, bool),), r"\[runs, T\]"),
  (su.cumulative_success, (np.ones((0, 4), bool),), "runs ≥ 1"),
  (su.first_success, (np.ones((2, 0), bool),), "T ≥ 1"),
  (su.success_ever, (np.ones((2, 3, 1), bool),), r"\[runs, T\]"),
  (su.group_success_distribution, (np.ones(5, bool), 6), r"group must be an int in \[1, runs = 5\]"),
  (su.group_success_distribution, (np.ones(5, bool), 0), "group must be"),
  (su.group_success_distribution, (np.ones(5, bool), True), "group must be"),
  (su.group_success_distribution, (np.ones(5, bool), 2.0), "group must be"),
  (su.group_success_distribution, (np.ones((5, 2), bool),), r"ever must be \[runs\]"),
  (su.group_success_distribution, (np.ones(5, np.float32),), "ever must be a bool array"),
  (su.group_success_distribution, (np.ones(5, bool), 2, 1.5), r"threshold must be a number in \[0, 1\]"),
  (su.group_success_distribution, (np.ones(5, bool), 2, float("nan")), "threshold"),
  (su.binomial_interval, (3, 2), r"successes must be an int in \[0, runs = 2\]"),
  (su.binomial_interval, (1, 0), "runs must be an int ≥ 1"),
  (su.binomial_interval, (1, 2, 1.0), r"confidence must be a number in \(0, 1\)"),
  (su.binomial_interval, (1, 2, 0.9, "normal"), "method must be"),
  (su.success_summary, ({"test_reward": np.zeros((2, 2))},), "metrics must hold 'success'"),
  (su.success_summary, ({"success": np.zeros((2, 2))},), "must be a bool array"),
  (su.success_summary, ({"success": np.zeros((2, 2), bool)}, None, 0), "group must be an int ≥ 1"),
  (su.success_summary, ({"success": np.zeros((2, 2), bool)}, 2.0), "threshold"),
])
def test_bad_input_raises(fn, args, match):
  with pytest.raises(ValueError, match=match):
    fn(*args)


def test_public_names():
  import dpp_jax

  names = {"cumulative_success", "first_success", "success_ever", "group_success_distribution", "GroupDistribution",
           "binomial_interval", "success_summary"}
  assert names <= set(dpp_jax.__all__)
  assert dpp_jax.success_summary is su.success_summary


def test_success_band_script_reads_the_stored_rows(tmp_path, capsys):
  """scripts/studies/success_band.py (docs/results/thesis_figures.md's tables) runs on the stored files and
  its numbers are the library's: the 2-DOF 80-run file recomputed here."""
  import importlib
  import json
  import pathlib

  root = pathlib.Path(__file__).resolve().parent.parent
  band = importlib.import_module("scripts.studies.success_band")
  band.RESULTS = str(root / "docs" / "results")
  assert band.main(["--json", str(tmp_path / "band.json")]) == 0
  out = json.loads((tmp_path / "band.json").read_text())
  success = np.load(root / "docs/results/reading_cpu18/npz/kdpp_2_absolute_sigma2_zero_s120.npz")["success"]
  row = out["reacher"][0]
  assert row["runs"] == 80 and row["ever_count"] == int(success.any(axis=1).sum())
  assert row["group_band"] == list(su.group_success_distribution(success.any(axis=1), 10).band)
  assert "| KDPP 2 DOF |" in capsys.readouterr().out
