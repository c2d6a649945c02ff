"""scripts/cap_tune.py: the grid syntax, the flat config × seed sweep and the per-config
summary (no simulation: the search itself is a study, docs/results_hand.md)."""

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "scripts"))

import cap_tune  # noqa: E402
from dpp_jax.hparams import HParams  # noqa: E402


def test_grid_entries_multiply_and_tied_names_share_values():
  configs = cap_tune.parse_grid(["eta,eta_explore=1,10", "state_bandwidth=0.7,2,3"])
  assert len(configs) == 6
  assert configs[0] == dict(eta=1.0, eta_explore=1.0, state_bandwidth=0.7)
  assert configs[-1] == dict(eta=10.0, eta_explore=10.0, state_bandwidth=3.0)
  assert all(c["eta"] == c["eta_explore"] for c in configs)
  assert cap_tune.parse_grid([]) == [{}]


@pytest.mark.parametrize("entry, message", [
  ("eta", "expected name=v1,v2"), ("=1,2", "expected name=v1,v2"), ("foo=1", "unknown hyperparameter 'foo'"),
  ("eta=a,b", "must be numbers"), ("eta=", "no values")])
def test_bad_grid_entries_name_the_problem(entry, message):
  with pytest.raises(ValueError, match=message):
    cap_tune.parse_grid([entry])


def test_out_of_range_values_are_refused_by_the_parser_before_compiling(capsys):
  with pytest.raises(SystemExit):
    cap_tune.parse_args(["--grid", "sigma=-1"])
  assert "sigma" in capsys.readouterr().err


def test_config_sweep_is_config_major_and_keeps_the_base_elsewhere():
  configs = cap_tune.parse_grid(["eta=1,10"])
  sweep = cap_tune.config_sweep(HParams(sigma=0.5), configs, seeds=[3, 4])
  assert sweep.size == 4 and sweep.seeds.tolist() == [3, 4, 3, 4]
  np.testing.assert_allclose(sweep.host_hparams.eta, [1, 1, 10, 10])
  np.testing.assert_allclose(sweep.host_hparams.sigma, [0.5] * 4)
  assert sweep.grid == [dict(eta=1.0)] * 2 + [dict(eta=10.0)] * 2
  assert sweep.keys.shape[0] == 4 and len({tuple(np.asarray(k).ravel()) for k in sweep.keys}) == 2  # key per seed


def test_summary_groups_runs_by_config():
  configs = [dict(eta=1.0), dict(eta=10.0)]
  rad = np.radians
  test_reward = np.array([[0, rad(130)], [rad(10), rad(20)], [rad(-5), rad(5)], [rad(125), rad(121)]])
  metrics = dict(test_reward=test_reward, explore_reward=np.zeros((4, 2)), dictionary_size=np.array([[1, 2]] * 4),
                 dictionary_full=np.zeros((4, 2), bool), nan=np.zeros((4, 2), bool))
  rows = cap_tune.summarise(configs, [0, 1], metrics, threshold_deg=120.0)
  assert rows[0]["success_ever"] == 0.5 and rows[0]["success_final"] == 0.5
  assert rows[0]["best_deg"] == pytest.approx((130 + 20) / 2)
  assert rows[1]["success_ever"] == 0.5 and rows[1]["final_deg"] == pytest.approx((5 + 121) / 2)
  assert rows[1]["success_rate"] == pytest.approx(0.5)
