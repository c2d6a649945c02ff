"""scripts/studies/finger_study.py at a tiny size (full SADPP, exact dual, on the hand's 3^12 grid), and
`scripts.studies.finger.merge_summaries` (the --merge of parts run apart)."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from scripts.studies.finger import convergence, merge_summaries

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MODULE = "scripts.studies.finger_study"  # run as python -m MODULE from ROOT
TINY = ("--reps", "2", "--iterations", "2", "--rollouts", "2", "--steps", "4", "--proxy-nearest", "3")


def run(*args):
  return subprocess.run([sys.executable, "-m", MODULE, *args], capture_output=True, text=True, timeout=600, cwd=ROOT)


@pytest.mark.slow  # ~100 s; the dual on the thesis's 531 441-RBF grid: tests/test_linear.py
def test_sadpp_dual_on_the_full_hand_grid_updates_every_rbf(tmp_path):
  proc = run("--algo", "sadpp-dual", *TINY, "--out", str(tmp_path))
  assert proc.returncode == 0, proc.stderr[-3000:]
  summary = json.loads((tmp_path / "finger_sadpp_dual.json").read_text())
  assert summary["algo"] == "sadpp-dual" and summary["solver"] == "dual"
  assert summary["grid_size"] == 3**12 and summary["capacity"] == 2 * 2 * 4  # T·I·J samples
  assert summary["active_fraction_mean"] == 1.0 and not summary["nan"]
  assert len(summary["curves"]["test_reward"]) == 2 and len(summary["curves"]["test_reward"][0]) == 2
  # P_NNS = 3 on 8 samples activates between 3 and 24 distinct centres per iteration
  proxy = [c for run_counts in summary["curves"]["proxy_count"] for c in run_counts]
  assert all(3 <= c <= 24 for c in proxy), proxy
  for figure in ("fig4_11_learning_sadpp_dual.png", "fig4_13_policy_sadpp_dual.png"):
    assert (tmp_path / figure).stat().st_size > 1000
  assert "global update" in proc.stdout


def test_sadpp_dual_refuses_random_initial_weights_before_compiling(tmp_path):
  proc = run("--algo", "sadpp-dual", "--theta0-scale", "1", *TINY, "--out", str(tmp_path))
  assert proc.returncode != 0 and "--theta0-scale" in proc.stderr
  assert "compiled" not in proc.stdout


def synthetic_summary(seeds, success, with_seeds=True):
  """A finger_study summary of len(seeds) reps × 3 iterations (what `study_summary` writes)."""
  reps = len(seeds)
  part = dict(device="cpu:test", jax="0", algo="ludpp", grid_size=100, num_nearest=5, capacity=50, solver="dual",
              iterations=3, rollouts=1, steps=2, hparams=dict(eta=1e-4), reps=reps, sequential=True,
              compile_s=1.0, run_s=3.0 * reps, seconds_per_iteration=1.0, active_full=False, nan=False,
              curves=dict(test_reward=[[-float(s)] * 3 for s in seeds], success=success,
                          active_count=[[10 + s] * 3 for s in seeds]))
  if with_seeds:
    part["seeds"] = list(seeds)
  return part


def test_merge_summaries_orders_reps_by_seed_and_recomputes_convergence():
  late = synthetic_summary([2], [[0, 1, 1]], with_seeds=False)
  early = synthetic_summary([0, 1], [[1, 1, 1], [0, 0, 1]])
  merged = merge_summaries([late, early], first_seeds=[2, 0])
  assert merged["seeds"] == [0, 1, 2] and merged["reps"] == 3
  assert merged["curves"]["test_reward"] == [[-0.0] * 3, [-1.0] * 3, [-2.0] * 3]
  assert merged["first_success"] == [1, 3, 2] and merged["converged_from"] == [1, 3, 2]
  assert merged["success_rate"] == [1 / 3, 2 / 3, 1.0]
  assert merged["active_fraction_mean"] == (10 + 11 + 12) / 3 / 100
  assert merged["seconds_per_iteration"] == 1.0  # 9 s over 3 reps × 3 iterations
  with pytest.raises(ValueError, match="share seeds"):
    merge_summaries([early, early])
  with pytest.raises(ValueError, match="differ in"):
    merge_summaries([early, dict(synthetic_summary([5], [[0, 0, 0]]), num_nearest=7)])
  with pytest.raises(ValueError, match="no seeds"):
    merge_summaries([early, late])


def test_convergence_is_the_first_success_and_the_first_iteration_of_lasting_success():
  success = np.array([[0, 1, 0, 1], [0, 0, 0, 0], [1, 1, 1, 1]], bool)
  first, stable = convergence(success)
  assert first.tolist() == [2, 0, 1] and stable.tolist() == [4, 0, 1]
