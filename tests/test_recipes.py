"""Recipes: the settings an environment recommends, and the one path from them to a run
(`dpp_jax.from_recipe`) that the command line and a Python caller share."""

import dataclasses
import json
import warnings

import jax
import pytest

import envs_mjx
from dpp_jax import HParams, Recipe, TrainConfig, from_recipe, recipe_of
from dpp_jax.recipe import learner_options, recipe_names
from envs_mjx.recipes import RAW_RADIAN_ACTION_BANDWIDTH, REACHER_ROWS, reacher_recommended, reacher_thesis


@pytest.mark.parametrize("dof,rollouts,tol,capacity", [(5, 5, 0.025, 1024), (40, 10, 0.05, 4096)])
def test_the_reachers_thesis_recipe_is_section_5_2_1(dof, rollouts, tol, capacity):
  r = envs_mjx.make_env("reacher", dof=dof, kinematics="analytic").recipe("thesis")
  assert (r.algo, r.iterations, r.rollouts, r.steps) == ("kdpp", 50, rollouts, 100)
  hp = r.hparams
  assert (hp["gamma"], hp["sigma"], hp["eta"], hp["tol"]) == (0.95, 0.1, 0.01, tol)
  assert hp["action_bandwidth"] == pytest.approx(1 / 0.0875)
  assert r.learner == dict(capacity=capacity, ridge="feature", prior="zero", regularizer="sigma2")
  assert not (r.keep_best or r.stop_at_success or r.x64)


@pytest.mark.parametrize("angles", ["relative", "absolute"])
@pytest.mark.parametrize("dof", [1, 2, 3, 5, 7, 10, 20, 33, 40])
def test_recommended_differs_from_the_thesis_only_in_its_rows_fields(dof, angles):
  thesis, rec = reacher_thesis(dof), reacher_recommended(dof, angles)
  rows = REACHER_ROWS[angles] if dof <= REACHER_ROWS[angles][-1][0] else REACHER_ROWS["relative"]
  _, rho_s, tol, rho_a, eta_explore, capacity, x64 = next(row for row in rows if dof <= row[0])
  assert (rec.hparams["state_bandwidth"], rec.hparams["tol"], rec.hparams["action_bandwidth"],
          rec.hparams["eta_explore"]) == (rho_s, tol, rho_a, eta_explore)
  moved = ("state_bandwidth", "tol", "action_bandwidth", "eta_explore")
  assert {k: v for k, v in rec.hparams.items() if k not in moved} == {k: v for k, v in thesis.hparams.items()
                                                                       if k not in moved}
  assert rec.learner == dict(thesis.learner, capacity=capacity) and rec.x64 == x64 and rec.keep_best
  assert (rec.iterations, rec.rollouts, rec.steps) == (thesis.iterations, thesis.rollouts, thesis.steps)


def test_the_env_chooses_its_row_by_its_own_dof_and_angles():
  env = envs_mjx.make_env("reacher", dof=10, kinematics="analytic")
  assert env.recipe() == reacher_recommended(10, "relative") != reacher_recommended(5, "relative")
  absolute = envs_mjx.make_env("reacher", dof=2, angles="absolute", kinematics="analytic")
  assert absolute.recipe() == reacher_recommended(2, "absolute")


@pytest.mark.parametrize("name", envs_mjx.registered_envs())
def test_every_environment_answers_for_its_recipes(name):
  env = envs_mjx.make_env(name)
  names = recipe_names(env)
  assert names[0] == "recommended"
  for recipe_name in names:
    recipe = recipe_of(env, recipe_name)
    assert isinstance(recipe, Recipe) and set(recipe.hparams) <= set(HParams._fields)
  with pytest.raises(ValueError, match=f"no recipe 'nope' for env .*; its recipes: {', '.join(names)}"):
    recipe_of(env, "nope")


def test_an_environment_without_recipes_gets_the_neutral_start():
  env = envs_mjx.make_env("reacher_primitives")
  setup = from_recipe(env)
  assert setup.hparams == HParams() and setup.config == TrainConfig(steps=env.spec.horizon)
  assert setup.learner.name == "kdpp"


def test_from_recipe_builds_what_the_recipe_says():
  env = envs_mjx.make_env("reacher", dof=5, kinematics="analytic")
  recipe = env.recipe("thesis")
  learner, config, hparams = from_recipe(env, "thesis")
  assert (learner.name, learner.config.capacity, learner.config.regularizer, learner.config.prior) == (
    "kdpp", 1024, "sigma2", "zero")
  assert config == TrainConfig(iterations=50, rollouts=5, steps=100)
  assert hparams == HParams(**recipe.hparams)
  tweaked = from_recipe(env, dataclasses.replace(recipe, iterations=3, keep_best=True))
  assert tweaked.config == TrainConfig(iterations=3, rollouts=5, steps=100, keep_best=True)


def test_another_learner_keeps_the_shared_options_only():
  env = envs_mjx.make_env("reacher", dof=2, kinematics="analytic")
  recipe = env.recipe()
  assert "prior" not in learner_options(recipe, "klspi")
  assert learner_options(recipe, "klspi")["capacity"] == recipe.learner["capacity"]
  assert learner_options(recipe, "lspi") == {} and learner_options(recipe, "kdpp") == recipe.learner
  klspi = from_recipe(env, algo="klspi")
  assert klspi.learner.name == "klspi" and klspi.learner.config.capacity == recipe.learner["capacity"]
  sadpp = from_recipe(env, algo="sadpp")  # the grid is built from the spec's bounds
  assert sadpp.learner.name == "sadpp"


def test_a_float64_recipe_warns_when_x64_is_off():
  env = envs_mjx.make_env("reacher", dof=10, kinematics="analytic")
  assert env.recipe().x64
  with pytest.warns(UserWarning, match="chosen in float64 and x64 is off"):
    from_recipe(env)
  with jax.enable_x64(True), warnings.catch_warnings():
    warnings.simplefilter("error")
    from_recipe(env)


def test_bad_recipes_are_refused():
  env = envs_mjx.make_env("reacher", dof=2, kinematics="analytic")
  with pytest.raises(ValueError, match=r"recipe hparams \['etta'\] are not HParams fields"):
    from_recipe(env, Recipe(hparams={"etta": 0.1}))
  with pytest.raises(TypeError, match="recipe must be a Recipe or a recipe name"):
    from_recipe(env, {"algo": "kdpp"})
  with pytest.raises(ValueError, match="iterations"):
    from_recipe(env, Recipe(iterations=0))


def test_the_command_line_and_from_recipe_build_the_same_run(tmp_path):
  """The CLI's learner, loop sizes and hyperparameters are `from_recipe`'s: a Python caller
  with `from_recipe(env)` learns what `dpp-train` learns."""
  from dpp_jax import cli

  argv = ["--dof", "2", "--kinematics", "analytic", "--seeds", "1", "--out", str(tmp_path)]
  run = cli._prepare(cli.build_parser().parse_args(argv), argv)
  setup = from_recipe(envs_mjx.make_env("reacher", dof=2, kinematics="analytic"))
  assert run.learner.config == setup.learner.config and run.train_cfg == setup.config
  assert [float(getattr(run.sweep.host_hparams, f)[0]) for f in HParams._fields] == pytest.approx(list(setup.hparams))


def test_the_cli_runs_the_environments_recipe(tmp_path, capsys):
  from dpp_jax import cli

  code = cli.main(["--env", "pendulum", "--algo", "sadpp", "--rbf-per-dim", "3", "-T", "1", "-I", "1", "-J", "5",
                   "--seeds", "1", "--quiet", "--out", str(tmp_path)])
  assert code == 0
  summary = json.loads((tmp_path / "summary.json").read_text())
  assert summary["recipe"] == "recommended" and summary["train_config"]["steps"] == 5
  assert cli.main(["--env", "pendulum", "--recipe", "default", "--out", str(tmp_path / "b")]) == 2
  assert "no recipe 'default' for env 'pendulum'; its recipes: recommended, thesis" in capsys.readouterr().err


def test_the_cli_notes_a_float64_recipe_run_in_float32(tmp_path):
  from dpp_jax import cli

  argv = ["--dof", "10", "--kinematics", "analytic", "--no-x64", "--out", str(tmp_path)]
  args = cli.build_parser().parse_args(argv)
  assert cli._wants_x64(args) is False
  run = cli._prepare(args, argv)
  assert "chosen in float64" in cli._precision_note(args, run)
  assert cli._wants_x64(cli.build_parser().parse_args(["--dof", "10"])) is True
  assert cli._wants_x64(cli.build_parser().parse_args(["--dof", "5"])) is False
  assert cli._wants_x64(cli.build_parser().parse_args(["--dof", "99"])) is False  # _prepare reports the dof
  thesis = cli.build_parser().parse_args(["--dof", "10", "--recipe", "thesis", "--out", str(tmp_path / "t")])
  assert cli._wants_x64(thesis) is False and cli._precision_note(thesis, cli._prepare(thesis, [])) is None


def test_the_study_presets_are_the_recipes():
  from scripts.studies.presets import get_preset, of_recipe

  for dof in (2, 5, 20):
    assert get_preset("thesis", dof) == of_recipe(reacher_thesis(dof))
  literal, thesis = get_preset("thesis-literal", 5), get_preset("thesis", 5)
  assert literal.hparams == thesis.hparams._replace(action_bandwidth=1.0)
  assert literal.learner == dict(thesis.learner, regularizer="sigma2_n")
  assert thesis.hparams.action_bandwidth == RAW_RADIAN_ACTION_BANDWIDTH
  with pytest.raises(ValueError, match="thesis-literal"):
    get_preset("thesis_literal", 5)
