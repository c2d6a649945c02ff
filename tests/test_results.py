"""Host-side result helpers: the run summaries and the band curves the study figures draw."""

import numpy as np

from scripts.studies.tables import band_curves, device_name, plot_band_panels, summarise_runs


def test_band_curves_match_numpy_percentiles_and_skip_nan():
  rng = np.random.default_rng(0)
  reward = rng.normal(size=(7, 4))
  reward[2, 1] = np.nan
  out = band_curves({"test_reward": reward, "other": reward}, ("test_reward", "missing"))
  assert set(out) == {"test_reward"}
  column = np.delete(reward[:, 1], 2)
  # NaN-aware reductions along an axis against plain ones of a column: two NumPy code paths,
  # so to float64 rounding (4 ulps); skipping the NaN wrongly would give NaN or another mean.
  rtol = 4 * np.finfo(np.float64).eps
  np.testing.assert_allclose(out["test_reward"]["mean"][1], np.mean(column), rtol=rtol)
  np.testing.assert_allclose(out["test_reward"]["p10"][1], np.percentile(column, 10), rtol=rtol)
  np.testing.assert_allclose(out["test_reward"]["p90"][3], np.percentile(reward[:, 3], 90), rtol=rtol)
  picked = band_curves({"test_reward": reward}, ("test_reward",), index=[0, 3])
  np.testing.assert_allclose(picked["test_reward"]["mean"], reward[[0, 3]].mean(0))


def test_summarise_runs_counts_success_and_first_iteration():
  success = np.array([[0, 1, 1], [0, 0, 0], [1, 0, 1]], bool)
  out = summarise_runs({"success": success, "test_reward": -np.arange(9.0).reshape(3, 3)})
  assert out["runs"] == 3 and out["success_ever"] == 2 / 3 and out["success_final"] == 2 / 3
  assert out["first_success_mean"] == 0.5  # runs 0 and 2: iterations 1 and 0


def test_plot_band_panels_writes_a_png(tmp_path):
  curves = band_curves({"test_reward": np.ones((3, 5))}, ("test_reward",))
  path = tmp_path / "panels.png"
  plot_band_panels(str(path), {"a": {"x": curves}, "b": {"y": curves}}, "test_reward", "r", "t", log=True, hline=-1)
  assert path.stat().st_size > 1000
  one = tmp_path / "one.png"  # the empty panel "b" is dropped
  plot_band_panels(str(one), {"a": {"x": curves}, "b": {}}, "test_reward", "r", "t")
  import matplotlib.image

  assert matplotlib.image.imread(str(one)).shape[1] < matplotlib.image.imread(str(path)).shape[1]


def test_device_name_names_the_platform():
  assert device_name().split(":")[0] in ("cpu", "gpu", "cuda", "tpu")


def test_retention_diagnostics_by_hand():
  from scripts.studies.tables import retention_diagnostics

  success = np.array([[0, 1, 1, 0, 0], [0, 0, 0, 0, 0], [1, 0, 1, 1, 1]], bool)
  reward = np.array([[-9, -.5, -.5, -3, -40], [-9] * 5, [-.1, -2, -.2, -.3, -.4]], float)
  added = np.array([[5, 4, 0, 3, 3], [1] * 5, [2, 1, 0, 0, 0]], float)
  d = retention_diagnostics(dict(success=success, test_reward=reward, dictionary_added=added))
  # After the first successes: run 0 has iterations 2-4 (kept 1 of 3), run 2 iterations 1-4 (kept 3 of 4).
  assert d["after_iterations"] == 7 and d["retention"] == 4 / 7
  # Lost: (0,3) r=-3 near, (0,4) r=-40 gross, (2,1) r=-2 near.
  assert d["lost_near_miss_share"] == 2 / 3 and d["lost_reward_median"] == -3
  assert d["added_when_lost"] == (3 + 3 + 1) / 3 and d["added_when_kept"] == 0


def test_final_cycle_finds_the_period_a_greedy_rollout_ends_in():
  from scripts.studies.tables import final_cycle

  walk = np.arange(10.0)[:, None] * np.array([[1.0, 0.0]])  # a straight path: no cycle
  assert final_cycle(walk) == 0
  still = np.concatenate([walk, np.repeat(walk[-1:], 3, axis=0)])  # stops
  assert final_cycle(still) == 1
  dither = np.concatenate([walk, np.tile(walk[-2:], (3, 1))])  # a move and its reverse
  assert final_cycle(dither) == 2
  assert final_cycle(dither[:-1]) == 2  # either phase
  three = np.concatenate([walk, np.tile(walk[-3:], (2, 1)), walk[-3:-2]])
  assert final_cycle(three) == 3
  assert final_cycle(np.concatenate([walk, walk[-2:-1], walk[-1:]])) == 0  # one revisit is not a cycle yet
  np.testing.assert_array_equal(final_cycle(np.stack([walk, still[-10:], dither[-10:]])), [0, 1, 2])
