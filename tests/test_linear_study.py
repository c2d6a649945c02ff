"""The thesis's chapters 3–4 studies (scripts/studies/linear_study.py, Figs. 3.2–3.4, 4.4–4.9):
every invalid setting refused before anything compiles (the script's `main` with the
library's runners replaced), the named RBF-grid learners (`scripts.studies.rbf_learners`), and
the small version of the §3.3 study end to end (what CI runs)."""

import json
import os
import runpy
import subprocess
import sys

import pytest

from scripts.studies.rbf_learners import active_capacity, parse_algos
from scripts.studies import linear

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MODULE = "scripts.studies.linear_study"  # run as python -m MODULE from ROOT


@pytest.fixture
def no_compile(monkeypatch):
  """The script's `main`, failing the test if a study gets as far as running (compiling)
  a sweep or a benchmark (`scripts.studies.linear.run_reps`, `bench_one`)."""

  def refuse(*args, **kwargs):
    raise AssertionError("a sweep was compiled before the invalid setting was reported")

  monkeypatch.setattr(linear, "run_reps", refuse)
  monkeypatch.setattr(linear, "bench_one", refuse)
  return runpy.run_module(MODULE, run_name="linear_study")["main"]


@pytest.mark.parametrize("argv, match", [
  (["fig4_6", "--small", "--algos", "ludpp@0"], "P_NNS=0 is out of range"),
  (["fig4_6", "--small", "--algos", "sadpp,ludpp@730"], r"P_NNS=730 is out of range: allowed 1 <= P_NNS <= M = 729"),
  (["fig4_4", "--small", "--algos", "lulspi@2.5"], "P_NNS must be an integer"),
  (["fig4_4", "--small", "--algos", "ludpp"], "P_NNS is given as"),
  (["fig4_4", "--small", "--algos", "sadpp@3"], "P_NNS is given as"),
  (["fig3_2", "--small", "--algos", "kdpp"], "unknown algorithm"),
  (["fig4_6", "--small", "--per-state-dim", "0"], "per_state_dim=0 is out of range"),
  (["fig4_4", "--small", "--state-width", "-0.5"], "state_widths must be finite and > 0"),
  (["fig3_2", "--small", "--action-width", "0"], "action_widths must be finite and > 0"),
  (["fig3_2", "--small", "--lengths", "50,0"], "rollout length=0 is out of range"),
  (["fig4_6", "--small", "--test-steps", "0"], "test_steps=0 is out of range"),
  (["fig4_6", "--small", "--dofs", "4", "--algos", "sadpp"], "needs an M×M system"),
  (["bench", "--small", "--cases", "reacher2-729", "--algos", "ludpp@1000"], "P_NNS=1000 is out of range"),
])
def test_invalid_settings_raise_before_compilation(no_compile, tmp_path, argv, match):
  with pytest.raises(ValueError, match=match):
    no_compile([*argv, "--out", str(tmp_path)])


def test_active_capacity_and_algorithm_names():
  algos = parse_algos("sadpp, lspi,ludpp@10,lulspi@1,sadpp-dual")
  assert [a.label for a in algos] == ["sadpp", "lspi", "ludpp@10", "lulspi@1", "sadpp-dual"]
  assert [a.family for a in algos] == ["dpp", "pi", "dpp", "pi", "dpp"]
  assert active_capacity(729, 500, 100, 32768) == 729  # at most every RBF
  assert active_capacity(3600, 2000, 1, 32768) == 2000  # at most samples × P_NNS
  assert active_capacity(531441, 500, 1000, 32768) == 32768  # the cap


@pytest.mark.slow  # ~50 s of the study script; the learners: tests/test_linear.py
def test_fig3_2_small_runs(tmp_path):
  """`linear_study.py fig3_2 --small` end to end: one row per (algorithm, rollout length),
  the curves, the value and policy maps of Figs. 3.3–3.4."""
  out = tmp_path / "linear"
  proc = subprocess.run([sys.executable, "-m", MODULE, "fig3_2", "--small", "--out", str(out)], capture_output=True,
                        text=True, timeout=300, cwd=ROOT)
  assert proc.returncode == 0, proc.stderr[-3000:]
  rows = json.loads((out / "fig3_2.json").read_text())
  assert [(r["algo"], r["steps"]) for r in rows] == [("sadpp", 25), ("lspi", 25), ("sadpp", 50), ("lspi", 50)]
  for r in rows:
    assert r["rbfs"] == 363 and r["grid"] == [11, 11, 3]
    assert r["runs"] == 3 and r["nan_runs"] == 0 and r["small"]
    assert r["hparams"]["eta"] == pytest.approx(0.01) and r["hparams"]["gamma"] == pytest.approx(0.95)
    reward = r["curves"]["test_reward"]["mean"]
    assert len(reward) == 3 and all(-100 * 3.2**2 <= x <= 0 for x in reward)  # 100-step sums of −θ²
  for figure in ("fig3_2_reward", "fig3_2_final_vs_length", "fig3_3_value", "fig3_4_policy"):
    assert (out / f"{figure}.png").stat().st_size > 1000, figure
  assert "sadpp 2x50" in proc.stdout and "lspi 2x50" in proc.stdout
