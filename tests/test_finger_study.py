"""scripts/finger_study.py at a tiny size: full SADPP (exact dual) on the hand's 3^12 grid."""

import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(ROOT, "scripts", "finger_study.py")
TINY = ("--reps", "2", "--iterations", "2", "--rollouts", "2", "--steps", "4", "--proxy-nearest", "3")


def run(*args):
  return subprocess.run([sys.executable, SCRIPT, *args], capture_output=True, text=True, timeout=600, cwd=ROOT)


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
