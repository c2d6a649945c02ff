"""The bottle-cap hyperparameter search (scripts/studies/cap_tune.py): the per-config summary of
`scripts.studies.cap.tune_rows`, and the script refusing bad values before compiling (no
simulation: the search itself is a study, docs/results/hand.md). The grid syntax and the
config × seed sweep are dpp_jax.sweep's (tests/test_sweep.py)."""

import os
import subprocess
import sys

import numpy as np
import pytest

from scripts.studies.cap import cumulative_rotation, rotation_degrees, tune_rows

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MODULE = "scripts.studies.cap_tune"  # run as python -m MODULE from ROOT


def test_out_of_range_values_are_refused_by_the_parser_before_compiling():
  proc = subprocess.run([sys.executable, "-m", MODULE, "--grid", "sigma=-1"], capture_output=True, text=True, timeout=300,
                        cwd=ROOT)
  assert proc.returncode == 2 and "sigma" in proc.stderr, proc.stderr[-2000:]
  assert "compiled" not in proc.stdout


def test_summary_groups_runs_by_config():
  configs = [dict(eta=1.0), dict(eta=10.0)]
  rad = np.radians
  test_reward = np.array([[0, rad(130)], [rad(10), rad(20)], [rad(-5), rad(5)], [rad(125), rad(121)]])
  metrics = dict(test_reward=test_reward, explore_reward=np.zeros((4, 2)), dictionary_size=np.array([[1, 2]] * 4),
                 dictionary_full=np.zeros((4, 2), bool), nan=np.zeros((4, 2), bool))
  rows = tune_rows(configs, [0, 1], metrics, threshold_deg=120.0)
  assert rows[0]["success_ever"] == 0.5 and rows[0]["success_final"] == 0.5
  assert rows[0]["best_deg"] == pytest.approx((130 + 20) / 2)
  assert rows[1]["success_ever"] == 0.5 and rows[1]["final_deg"] == pytest.approx((5 + 121) / 2)
  assert rows[1]["success_rate"] == pytest.approx(0.5)


def test_the_cap_rotation_is_read_from_the_telescoping_rewards():
  reward = np.radians([[10.0, 20.0, -5.0]]) * 2.0  # reward_scale 2
  np.testing.assert_allclose(rotation_degrees(reward.sum(-1), 2.0), [25.0])
  np.testing.assert_allclose(cumulative_rotation(reward, 2.0), [[0.0, 10.0, 30.0, 25.0]])


def test_the_thesis_reading_keeps_the_caps_own_action_width():
  """ρ_a = 1/0.0875 is the reacher's radian increments; on the cap's valve commands the
  `thesis` reading keeps ρ_a = 1 and changes the ridge only."""
  from scripts.studies.presets import RAW_RADIAN_ACTION_BANDWIDTH, get_preset
  from scripts.studies.cap import learner_settings, study_hparams
  from dpp_jax.train import TrainConfig

  assert get_preset("thesis", 20).hparams.action_bandwidth == pytest.approx(RAW_RADIAN_ACTION_BANDWIDTH)
  thesis, literal = study_hparams("thesis"), study_hparams("thesis-literal")
  assert thesis == literal and thesis.action_bandwidth == 1.0
  config = TrainConfig(iterations=10, rollouts=10, steps=50)
  assert learner_settings("thesis", config)["regularizer"] == "sigma2"
  assert learner_settings("thesis-literal", config)["regularizer"] == "sigma2_n"
  assert study_hparams("thesis", eta=10.0).eta == 10.0
