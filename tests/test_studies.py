"""The chapter-5 study script in its small version (what CI runs of Figs. 5.2-5.8).

The full studies run on a GPU (scripts/gpu_ch5*.sh); here each study runs at a tiny size
end to end, and the written results are checked for what the figures need.
"""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MODULE = "scripts.studies.ch5_study"  # run as python -m MODULE from ROOT


def run_study(tmp_path, *args):
  out = tmp_path / "ch5"
  cmd = [sys.executable, "-m", MODULE, *args, "--small", "--kinematics", "analytic", "--iterations", "3", "--seeds", "2",
         "--out", str(out)]
  proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT)
  assert proc.returncode == 0, proc.stderr[-3000:]
  return out, proc.stdout


@pytest.fixture(scope="module")
def dof_study(tmp_path_factory):
  """The small dof study at 2 DOF, seeds {0, 1} (shared by the tests below)."""
  return run_study(tmp_path_factory.mktemp("dof"), "dof", "--dofs", "2")


def test_dof_study_small_runs_all_three_kernel_learners(dof_study):
  out, stdout = dof_study
  rows = json.loads((out / "dof.json").read_text())
  assert [r["algo"] for r in rows] == ["kdpp", "klspi", "klspe"]
  for r in rows:
    assert r["runs"] == 2 and r["iterations"] == 3
    assert len(r["curves"]["test_reward"]["mean"]) == 3
    assert len(r["curves"]["bellman_error"]["mean"]) == 3
    assert 1 <= r["dict_final_mean"] <= r["capacity"]
    assert (r["chunk"], r["calls"]) == (2, 1) and r["bytes_per_run"] > 0 and r["compile_s"] > 0
  for figure in ("fig5_2_reward", "fig5_3_success", "fig5_3_trajectories", "fig5_4_dictionary", "fig5_8_bellman"):
    assert (out / f"{figure}_thesis_relative.png").stat().st_size > 1000, figure
  assert "klspe 2 DOF" in stdout


@pytest.mark.slow  # ~35 s; the split itself: tests/test_sweep.py (planned_sweep)
def test_dof_study_splits_a_cell_that_does_not_fit_the_memory(dof_study, tmp_path):
  """--memory-gb below two runs' need (XLA's estimate, from the study above): two calls of one run."""
  kdpp = json.loads((dof_study[0] / "dof.json").read_text())[0]
  memory_gb = 1.5 * kdpp["bytes_per_run"] / 0.9 / 2**30
  out, stdout = run_study(tmp_path, "dof", "--dofs", "2", "--algos", "kdpp", "--memory-gb", f"{memory_gb:.6g}")
  row, = json.loads((out / "dof.json").read_text())
  assert (row["chunk"], row["calls"], row["runs"]) == (1, 2, 2)
  assert "compiled for 2 runs" in stdout and "compiled for 1 runs" in stdout


def test_tol_study_small_reports_sizes_per_run_under_one_capacity(tmp_path):
  out, _ = run_study(tmp_path, "tol", "--dof", "2", "--values", "0.02,1")
  rows = json.loads((out / "tol.json").read_text())
  assert [r["value"] for r in rows] == [0.02, 1.0]
  small, one = rows
  assert one["dictionary_final_per_run"] == [1, 1]  # TOL >= 1 admits only the first sample
  assert min(small["dictionary_final_per_run"]) > 1
  assert small["capacity"] == one["capacity"]
  assert (out / "fig5_7_tol_dictionary_thesis_relative_2dof.png").exists()


@pytest.mark.parametrize("name", ["eta"])
def test_eta_study_small_writes_one_row_per_value(tmp_path, name):
  out, _ = run_study(tmp_path, name, "--dof", "2", "--values", "0.01,1")
  rows = json.loads((out / f"{name}.json").read_text())
  assert [r["value"] for r in rows] == [0.01, 1.0] and all(r["runs"] == 2 for r in rows)


def test_dof_study_merges_disjoint_seed_ranges(dof_study, tmp_path):
  """The study's seeds {0, 1} and a KDPP call over seed {2} merge into one 3-run KDPP row
  recomputed from the runs; the KLSPI/KLSPE cells, in one part only, pass through."""

  def dof(out, seeds, offset):
    cmd = [sys.executable, "-m", MODULE, "dof", "--small", "--dofs", "2", "--algos", "kdpp", "--kinematics", "analytic",
           "--iterations", "3", "--seeds", str(seeds), "--seed-offset", str(offset), "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]

  a, b, merged = dof_study[0], tmp_path / "b", tmp_path / "ab"
  dof(b, 1, 2)
  merge = [sys.executable, "-m", MODULE, "merge", "--inputs", f"{b},{a}", "--out", str(merged)]
  proc = subprocess.run(merge, capture_output=True, text=True, timeout=600, cwd=ROOT)
  assert proc.returncode == 0, proc.stderr[-3000:]

  from scripts.studies.tables import summarise_runs

  row, *others = json.loads((merged / "dof.json").read_text())
  assert [r["algo"] for r in others] == ["klspi", "klspe"] and all(r["runs"] == 2 for r in others)
  runs = {p: np.load(p / "runs_kdpp_2dof.npz") for p in (a, b, merged)}
  assert row["runs"] == 3 and row["seeds"] == [0, 1, 2]
  assert runs[merged]["seeds"].tolist() == [0, 1, 2]
  for k in ("test_reward", "success", "dictionary_size", "bellman_error"):
    np.testing.assert_array_equal(runs[merged][k], np.concatenate([runs[a][k], runs[b][k]]), err_msg=k)
  expected = summarise_runs({k: runs[merged][k] for k in runs[merged].files})
  assert {k: row[k] for k in expected} == expected
  np.testing.assert_allclose(row["curves"]["test_reward"]["mean"], runs[merged]["test_reward"].mean(0))
  parts = [json.loads((p / "dof.json").read_text())[0] for p in (a, b)]  # their KDPP rows
  assert row["seconds"] == pytest.approx(sum(p["seconds"] for p in parts))
  assert (merged / "fig5_2_reward_thesis_relative.png").stat().st_size > 1000

  same = subprocess.run([sys.executable, "-m", MODULE, "merge", "--inputs", f"{a},{a}", "--out", str(tmp_path / "aa")],
                        capture_output=True, text=True, timeout=600, cwd=ROOT)
  assert same.returncode != 0 and "share seeds" in same.stderr
