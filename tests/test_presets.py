"""Presets: the thesis's stated values, literally and under the reading study's reading."""

import pytest

from dpp_jax.presets import RAW_RADIAN_ACTION_BANDWIDTH, get_preset


@pytest.mark.parametrize("dof,rollouts,tol,capacity", [(5, 5, 0.025, 1024), (40, 10, 0.05, 4096)])
def test_thesis_literal_is_section_5_2_1(dof, rollouts, tol, capacity):
  p = get_preset("thesis-literal", dof)
  assert (p.train.iterations, p.train.rollouts, p.train.steps) == (50, rollouts, 100)
  hp = p.hparams
  assert (hp.gamma, hp.sigma, hp.eta, hp.tol) == (0.95, 0.1, 0.01, tol)
  assert (hp.state_bandwidth, hp.action_bandwidth) == (1.0, 1.0)
  assert p.learner == dict(capacity=capacity, ridge="feature", prior="zero", regularizer="sigma2_n")


def test_thesis_differs_from_the_literal_reading_in_two_choices_only():
  literal, reading = get_preset("thesis-literal", 5), get_preset("thesis", 5)
  assert reading.train == literal.train
  assert reading.hparams._replace(action_bandwidth=1.0) == literal.hparams
  assert reading.hparams.action_bandwidth == pytest.approx(1 / 0.0875) == RAW_RADIAN_ACTION_BANDWIDTH
  assert reading.learner == dict(literal.learner, regularizer="sigma2")


def test_unknown_preset_names_the_known_ones():
  with pytest.raises(ValueError, match="thesis-literal"):
    get_preset("thesis_literal", 5)


def test_presets_are_keyed_by_environment():
  from dpp_jax.presets import ENV_PRESETS, default_preset_name, env_preset

  assert env_preset("thesis", "reacher", dof=20) == get_preset("thesis", 20)
  pend = env_preset("thesis", "pendulum")
  assert (pend.train.steps, pend.hparams.sigma, pend.hparams.eta) == (200, 0.01, 0.01)  # §3.3
  finger = env_preset("thesis", "finger")
  assert (finger.train.iterations, finger.train.rollouts, finger.train.steps, finger.hparams.eta) == (20, 5, 50, 1e-4)
  cap = env_preset("thesis", "bottle_cap")
  assert (cap.train.iterations, cap.train.rollouts, cap.hparams.tol, cap.hparams.action_bandwidth) == (10, 10, 0.05, 1.0)
  assert default_preset_name("reacher") == "default" and default_preset_name("pendulum") == "thesis"
  assert default_preset_name("reacher_primitives") is None
  with pytest.raises(ValueError, match="no preset 'default' for env 'pendulum'; its presets: thesis"):
    env_preset("default", "pendulum")
  with pytest.raises(ValueError, match="library defaults"):
    env_preset("thesis", "reacher_primitives")
  assert set(ENV_PRESETS) <= {"reacher", "pendulum", "finger", "bottle_cap"}


def test_cli_uses_the_environments_preset(tmp_path, capsys):
  from dpp_jax import cli

  code = cli.main(["--env", "pendulum", "--algo", "sadpp", "--rbf-per-dim", "3", "-T", "1", "-I", "1", "-J", "5",
                   "--seeds", "1", "--quiet", "--out", str(tmp_path)])
  assert code == 0
  import json
  summary = json.loads((tmp_path / "summary.json").read_text())
  assert summary["preset"] == "thesis" and summary["train_config"]["steps"] == 5
  assert cli.main(["--env", "pendulum", "--preset", "default", "--out", str(tmp_path / "b")]) == 2
  assert "no preset 'default' for env 'pendulum'" in capsys.readouterr().err


@pytest.mark.parametrize("dof,rho_s,tol,rho_a,capacity", [
  (2, 0.7, 0.025, RAW_RADIAN_ACTION_BANDWIDTH, 1024), (5, 0.7, 0.1, RAW_RADIAN_ACTION_BANDWIDTH, 1024),
  (10, 0.7, 0.1, 3.0, 4096), (20, 1.5, 0.05, 3.0, 4096), (40, 2.0, 0.05, 3.0, 4096), (7, 0.7, 0.1, 3.0, 4096)])
def test_reading_is_the_thesis_reading_with_the_studys_widths_per_n(dof, rho_s, tol, rho_a, capacity):
  """docs/results.md, "Per n": only ρ_s, TOL, ρ_a and the capacity differ from `thesis`."""
  thesis, reading = get_preset("thesis", dof), get_preset("reading", dof)
  assert reading.train == thesis.train
  hp = reading.hparams
  assert (hp.state_bandwidth, hp.tol, hp.action_bandwidth) == (rho_s, tol, rho_a)
  assert hp._replace(state_bandwidth=1.0, tol=thesis.hparams.tol, action_bandwidth=thesis.hparams.action_bandwidth) \
    == thesis.hparams
  assert reading.learner == dict(thesis.learner, capacity=capacity)


@pytest.mark.slow
def test_reading_keeps_what_it_learns_at_two_dof_where_the_thesis_widths_do_not():
  """The reason the `reading` preset exists (docs/results.md, "Per n"): at 2 DOF with
  absolute angles, seeds 100–103 (the fresh set), its narrower state kernel still succeeds
  at the last iteration in most runs, and in more than with ρ_s = 1 (the `thesis` preset),
  the same seeds and program otherwise (4 against 2 of 4 here). ~2 min on the 2-core CPU."""
  import numpy as np

  import envs_mjx
  from dpp_jax.learners import kdpp
  from dpp_jax.sweep import make_sweep, run_sweep
  from dpp_jax.train import make_train

  env = envs_mjx.make_env("reacher", dof=2, angles="absolute", kinematics="analytic")
  preset = get_preset("reading", 2)
  train = make_train(env, kdpp(env.spec, **preset.learner), preset.train)
  sweep = make_sweep(preset.hparams, seeds=range(100, 104), grid={"state_bandwidth": [0.7, 1.0]})
  _, metrics = run_sweep(train, sweep)
  final = np.asarray(metrics["success"])[:, -1].reshape(2, 4).sum(axis=1)
  assert final[0] >= 3 and final[0] > final[1], final
  assert np.asarray(metrics["dictionary_size"])[:4, -1].max() < 120


@pytest.mark.parametrize("argv, note", [
  (["--preset", "reading", "--dof", "2"], "2-DOF row was chosen with --angles absolute"),
  (["--preset", "reading", "--dof", "10", "--angles", "absolute"], "10-DOF row was chosen with --angles relative"),
  (["--preset", "reading", "--dof", "2", "--angles", "absolute"], None),
  (["--preset", "thesis", "--dof", "2"], None),
  (["--env", "pendulum"], None)])
def test_the_cli_notes_a_reading_row_run_in_the_other_angle_convention(argv, note):
  from dpp_jax import cli

  got = cli._angles_note(cli.build_parser().parse_args(argv))
  assert got == note if note is None else note in got
