"""`dpp-train`: a small sweep writes its files; bad input exits 2 before compiling."""

import csv
import io
import json
import os
import shutil
import subprocess
import sys

import pytest
import jax

from dpp_jax import cli


def test_small_sweep_writes_metrics_plot_and_summary(tmp_path, capsys):
  out = tmp_path / "run"
  code = cli.main([
    "--dof", "2", "--kinematics", "analytic", "--iterations", "3", "--rollouts", "2", "--steps", "10",
    "--seeds", "2", "--eta", "0.01,0.1", "--capacity", "64", "--out", str(out),
  ])
  assert code == 0
  printed = capsys.readouterr().out
  assert "iter   2 (3/3)" in printed
  with open(out / "metrics.csv") as f:
    rows = list(csv.DictReader(f))
  assert len(rows) == 2 * 2 * 3  # runs × iterations
  for column in ("run", "seed", "eta", "tol", "iteration", "test_reward", "success", "dictionary_size",
                 "dictionary_full", "bellman_error", "seconds"):
    assert column in rows[0], column
  assert {r["eta"] for r in rows} == {"0.01", "0.1"}
  assert (out / "learning_curve.png").stat().st_size > 1000
  summary = json.loads((out / "summary.json").read_text())
  assert summary["runs"] == 4 and summary["nan_runs"] == 0


@pytest.mark.parametrize(
  "args,needle",
  [
    (["--eta", "0"], "eta"),
    (["--sigma", "-1"], "sigma"),
    (["--tol", "0,0.1"], "tol"),
    (["--gamma", "1.0"], "gamma"),
    (["--capacity", "0"], "capacity"),
    (["--dof", "0"], "dof"),
    (["--dof", "41"], "dof"),
    (["--eta", "nan"], "eta"),
    (["--iterations", "0"], "iterations"),
    (["--algo", "klspi", "--eta", "0.01,0.1"], "eta: not a hyperparameter of klspi"),
    (["--algo", "kdpp", "--beta", "0.5,1"], "beta: not a hyperparameter of kdpp"),
  ],
)
def test_bad_input_exits_2_naming_the_parameter(tmp_path, capsys, args, needle):
  code = cli.main(["--kinematics", "analytic", "--out", str(tmp_path), *args])
  assert code == 2
  err = capsys.readouterr().err
  assert needle in err and "error" in err
  assert not (tmp_path / "metrics.csv").exists()


def test_module_entry_point_help():
  result = subprocess.run([sys.executable, "-m", "dpp_jax", "--help"], capture_output=True, text=True, env=dict(os.environ))
  assert result.returncode == 0
  for flag in ("--env", "--dof", "--algo", "--iterations", "--rollouts", "--steps", "--seeds", "--eta", "--eta-explore",
               "--sigma", "--gamma", "--tol", "--out"):
    assert flag in result.stdout


def test_nan_during_a_run_exits_nonzero_with_a_message(tmp_path, capsys, monkeypatch):
  """A NaN reward mid-run: metrics flag it, the CLI says so and exits 3."""
  import jax.numpy as jnp

  import envs_mjx

  real = envs_mjx.make_env

  class NaNReacher:
    def __init__(self, env):
      self._env, self.spec = env, env.spec

    def default_params(self):
      return self._env.default_params()

    def reset(self, params, key):
      return self._env.reset(params, key)

    def observe(self, params, state):
      return self._env.observe(params, state)

    def step(self, params, state, action):
      state, r = self._env.step(params, state, action)
      return state, jnp.where(state.theta[0] > 0.05, jnp.nan, r)

  monkeypatch.setattr(envs_mjx, "make_env", lambda name, **kw: NaNReacher(real(name, **kw)))
  code = cli.main(["--dof", "2", "--kinematics", "analytic", "--iterations", "2", "--rollouts", "2",
                   "--steps", "20", "--capacity", "32", "--out", str(tmp_path)])
  assert code == 3
  assert "NaN" in capsys.readouterr().err
  with open(tmp_path / "metrics.csv") as f:
    rows = list(csv.DictReader(f))
  assert any(r["nan"] == "1" for r in rows)


SMALL = ["--dof", "2", "--kinematics", "analytic", "--rollouts", "2", "--steps", "10", "--seeds", "2",
         "--eta", "0.01,0.1", "--capacity", "32"]


def _rows(path):
  """metrics.csv rows without the wall-clock column (the one thing allowed to differ)."""
  with open(path) as f:
    return [{k: v for k, v in r.items() if k != "seconds"} for r in csv.DictReader(f)]


@pytest.fixture(scope="module")
def checkpointed(tmp_path_factory):
  """A 4-iteration sweep checkpointed every 2 iterations, run as on a terminal (progress bar)."""

  tmp = tmp_path_factory.mktemp("cli_ckpt")
  ckpt, out = str(tmp / "ckpt"), tmp / "first"
  with pytest.MonkeyPatch.context() as mp, jax.numpy_dtype_promotion("strict"), jax.numpy_rank_promotion("raise"):
    stdout, stderr = io.StringIO(), _TTY()
    mp.setattr(sys, "stdout", stdout)
    mp.setattr(sys, "stderr", stderr)
    code = cli.main([*SMALL, "--iterations", "4", "--checkpoint-every", "2", "--checkpoint-dir", ckpt, "--out", str(out)])
  return ckpt, code, stdout.getvalue(), stderr.getvalue()


class _TTY(io.StringIO):
  def isatty(self):
    return True


def test_progress_bar_on_a_terminal(checkpointed):
  ckpt, code, out, err = checkpointed
  assert code == 0 and sorted(os.listdir(ckpt)) == ["2", "4"]
  assert "iter   0 (1/4)" not in out  # the bar replaces the per-iteration lines
  assert "4/4" in err and "reward=" in err and "success=" in err


def test_checkpoint_then_resume_to_more_iterations_equals_one_straight_run(checkpointed, tmp_path, capsys):
  ckpt = str(tmp_path / "ckpt")
  shutil.copytree(checkpointed[0], ckpt)
  assert cli.main([*SMALL, "--iterations", "6", "--checkpoint-every", "2", "--out", str(tmp_path / "straight")]) == 0
  capsys.readouterr()
  assert cli.main([*SMALL, "--iterations", "6", "--checkpoint-every", "2", "--checkpoint-dir", ckpt, "--resume",
                   "--out", str(tmp_path / "resumed")]) == 0
  printed = capsys.readouterr().out
  assert "resuming from iteration 4" in printed and "iter   4 (5/6)" in printed and "iter   0 (1/6)" not in printed
  straight, resumed = _rows(tmp_path / "straight" / "metrics.csv"), _rows(tmp_path / "resumed" / "metrics.csv")
  assert len(straight) == 2 * 2 * 6
  assert resumed == straight
  summary = json.loads((tmp_path / "resumed" / "summary.json").read_text())
  assert summary["resumed_from"] == 4 and summary["iterations_done"] == 6
  assert sorted(os.listdir(ckpt)) == ["2", "4", "6"]


def test_checkpoint_flags_fail_clearly(checkpointed, tmp_path, capsys):
  ckpt, out = checkpointed[0], ["--out", str(tmp_path / "out")]
  empty = str(tmp_path / "empty")
  assert cli.main([*SMALL, "--iterations", "2", "--checkpoint-dir", empty, "--resume", *out]) == 2
  assert "no checkpoint in" in capsys.readouterr().err
  assert cli.main([*SMALL, "--iterations", "2", "--resume", *out]) == 2
  assert "--resume needs --checkpoint-dir" in capsys.readouterr().err
  assert cli.main([*SMALL, "--iterations", "2", "--checkpoint-every", "0", *out]) == 2
  assert "checkpoint-every" in capsys.readouterr().err
  # The directory is in use: starting over without --resume would mix two runs.
  assert cli.main([*SMALL, "--iterations", "4", "--checkpoint-dir", ckpt, *out]) == 2
  assert "already holds checkpoints" in capsys.readouterr().err
  # Other settings than the checkpoint's: refused, naming what differs, before anything runs.
  other = [a if a != "32" else "48" for a in SMALL]
  assert cli.main([*other, "--iterations", "4", "--checkpoint-dir", ckpt, "--resume", *out]) == 2
  err = capsys.readouterr().err
  assert "learner_config.capacity: saved 32, now 48" in err and "error" in err
  assert cli.main([*SMALL, "--eta", "0.01,0.2", "--iterations", "4", "--checkpoint-dir", ckpt, "--resume", *out]) == 2
  assert "hparams.eta" in capsys.readouterr().err
  assert cli.main([*SMALL, "--iterations", "3", "--checkpoint-dir", ckpt, "--resume", *out]) == 2
  assert "past the requested 3" in capsys.readouterr().err
  assert sorted(os.listdir(ckpt)) == ["2", "4"] and not os.path.exists(tmp_path / "out" / "metrics.csv")


def test_on_nan_stop_keeps_the_last_good_checkpoint(tmp_path, capsys, monkeypatch):
  """--on-nan stop: the run stops at the first chunk that flags NaN; that chunk is not saved."""
  import jax.numpy as jnp

  import envs_mjx

  real = envs_mjx.make_env

  class NaNAfterReacher:  # NaN rewards once the first joint has turned past 0.4 rad (first at iteration 2)
    def __init__(self, env):
      self._env, self.spec = env, env.spec
      self.default_params, self.reset, self.observe = env.default_params, env.reset, env.observe

    def step(self, params, state, action):
      state, r = self._env.step(params, state, action)
      return state, jnp.where(jnp.abs(state.theta[0]) > 0.4, jnp.nan, r)

  monkeypatch.setattr(envs_mjx, "make_env", lambda name, **kw: NaNAfterReacher(real(name, **kw)))
  ckpt = tmp_path / "ckpt"
  code = cli.main([*SMALL, "--iterations", "6", "--checkpoint-every", "1", "--checkpoint-dir", str(ckpt),
                   "--on-nan", "stop", "--out", str(tmp_path / "out")])
  assert code == 3
  err = capsys.readouterr().err
  assert "stopped after iteration" in err and "not saved" in err
  rows = list(csv.DictReader(open(tmp_path / "out" / "metrics.csv")))
  done = max(int(r["iteration"]) for r in rows) + 1
  assert 2 <= done < 6, "the reacher must stay finite for an iteration or two for this test to mean something"
  assert any(r["nan"] == "1" for r in rows if int(r["iteration"]) == done - 1)
  assert not any(r["nan"] == "1" for r in rows if int(r["iteration"]) < done - 1)
  steps = sorted(int(p) for p in os.listdir(ckpt) if p.isdigit())
  assert steps and steps[-1] == done - 1  # the flagged chunk was not saved


def test_resuming_into_an_out_with_metrics_needs_overwrite(checkpointed, capsys):
  """The first run's metrics.csv is not replaced silently, not even by its own resume."""
  ckpt = checkpointed[0]
  first = os.path.join(os.path.dirname(ckpt), "first")
  before, steps = open(os.path.join(first, "metrics.csv")).read(), sorted(os.listdir(ckpt))
  assert cli.main([*SMALL, "--iterations", "6", "--checkpoint-dir", ckpt, "--resume", "--out", first]) == 2
  err = capsys.readouterr().err
  assert f"--out {first} already holds a run's metrics.csv: pass --overwrite" in err
  assert open(os.path.join(first, "metrics.csv")).read() == before
  assert sorted(os.listdir(ckpt)) == steps  # refused before the checkpoints were opened


def test_keeping_options_and_the_reading_flags_reach_the_run(tmp_path, capsys):
  out = tmp_path / "run"
  code = cli.main([
    "--dof", "2", "--angles", "absolute", "--kinematics", "analytic", "--recipe", "thesis", "--iterations", "3",
    "--rollouts", "2", "--steps", "10", "--seeds", "2", "--capacity", "64", "--keep-best", "--stop-at-success",
    "--column-block", "8", "--buckets", "0", "--out", str(out),
  ])
  assert code == 0
  assert "best-policy snapshot" in capsys.readouterr().out
  summary = json.loads((out / "summary.json").read_text())
  assert summary["train_config"]["keep_best"] and summary["train_config"]["stop_at_success"]
  assert summary["learner_config"]["regularizer"] == "sigma2"  # the thesis recipe's reading
  assert summary["learner_config"]["execution"]["column_block"] == 8  # how it ran, beside what it computed
  assert summary["learner_config"]["execution"]["buckets"] == 0
  with open(out / "metrics.csv") as f:
    rows = list(csv.DictReader(f))
  assert {"best_test_reward", "best_success", "stopped", "solve_jitter"} <= set(rows[0])
  assert all(float(r["action_bandwidth"]) == pytest.approx(1 / 0.0875, rel=1e-6) for r in rows)


def test_x64_runs_in_float64_for_that_call_only(tmp_path, capsys):
  """--x64: the run is float64 (summary.json says so; its random draws differ from float32's,
  so the runs are not compared), and the process is back in float32 after the call."""
  import jax.numpy as jnp

  common = ["--dof", "2", "--kinematics", "analytic", "--iterations", "2", "--rollouts", "2", "--steps", "10",
            "--capacity", "32", "--no-progress"]
  assert cli.main([*common, "--x64", "--out", str(tmp_path / "f64")]) == 0
  assert jnp.result_type(float) == jnp.float32
  assert cli.main([*common, "--out", str(tmp_path / "f32")]) == 0
  f64, f32 = (json.loads((tmp_path / d / "summary.json").read_text()) for d in ("f64", "f32"))
  assert (f64["dtype"], f32["dtype"]) == ("float64", "float32")
  assert "chosen in float64" not in capsys.readouterr().err  # the note is for float64 recipes run in float32


def test_kernel_flags_are_refused_for_other_learners(capsys):
  assert cli.main(["--algo", "sadpp", "--dof", "2", "--regularizer", "sigma2"]) == 2
  assert "--regularizer applies to the kernel learners" in capsys.readouterr().err
  assert cli.main(["--algo", "sadpp", "--dof", "2", "--chunk-batches", "2"]) == 2
  assert "--chunk-batches applies to the kernel learners" in capsys.readouterr().err


def test_bad_kernel_execution_values_are_refused_with_one_line(capsys):
  assert cli.main(["--dof", "2", "--column-block", "-1"]) == 2
  assert "dpp-train: error: column_block=-1 is out of range: allowed >= 0" in capsys.readouterr().err
  assert cli.main(["--dof", "2", "--buckets", "-4"]) == 2
  assert "dpp-train: error: buckets must be an integer >= 0" in capsys.readouterr().err
