"""scripts/studies/deep_dpp_study.py end to end at a tiny size: what the GPU `deep` stage and the
bench rows of docs/results/deep_dpp.md run."""

import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MODULE = "scripts.studies.deep_dpp_study"  # run as python -m MODULE from ROOT


def _run(*args):
  proc = subprocess.run([sys.executable, "-m", MODULE, *args], capture_output=True, text=True, timeout=900, cwd=ROOT)
  assert proc.returncode == 0, proc.stderr[-3000:]
  return proc.stdout


def test_bench_runs_what_fits_and_reports_what_does_not(tmp_path):
  """A row per learner and batch; a program over --max-run-gb is compiled and reported,
  not run (its time is NaN, its memory figure is XLA's)."""
  ran, skipped = tmp_path / "ran.json", tmp_path / "skipped.json"
  _run("bench", "--dof", "2", "--batch", "1,2", "--iterations", "1", "--algos", "deep_dpp,kdpp", "--deep-steps", "4",
       "--json", str(ran))
  rows = json.loads(ran.read_text())["rows"]
  assert [(r["algo"], r["batch"]) for r in rows] == [("deep_dpp", 1), ("deep_dpp", 2), ("kdpp", 1), ("kdpp", 2)]
  for r in rows:
    assert r["ran"] and r["s_per_iteration"] > 0 and r["bytes_per_run"] > 0
    assert r["samples_per_s"] == pytest.approx(r["batch"] * r["rollouts"] * r["steps"] / r["run_s"])
  stdout = _run("bench", "--dof", "2", "--batch", "1", "--iterations", "1", "--algos", "deep_dpp", "--deep-steps", "4",
                "--max-run-gb", "1e-9", "--json", str(skipped))
  (row,) = json.loads(skipped.read_text())["rows"]
  assert not row["ran"] and row["run_s"] != row["run_s"] and row["bytes_per_run"] > 0
  assert "not run" in stdout


@pytest.mark.slow
def test_compare_writes_rows_curves_and_figures(tmp_path):
  out = tmp_path / "compare"
  _run("compare", "--dofs", "2", "--seeds", "0-1", "--iterations", "2", "--deep-steps", "4", "--out", str(out))
  rows = json.loads((out / "compare.json").read_text())["rows"]
  assert [r["algo"] for r in rows] == ["deep_dpp", "kdpp", "deep_fqi"]
  for r in rows:
    assert r["runs"] == 2 and len(r["curves"]["test_reward"]) == 2
  for name in ("compare_2dof.png", "diagnostics_2dof.png"):
    assert (out / name).stat().st_size > 1000
