"""From an environment's `Recipe` to the pieces of a run.

  learner, config, hparams = from_recipe(env)            # env.recipe("recommended")
  train = make_train(env, learner, config)
  state, metrics = jax.jit(train)(key, hparams.as_arrays())

An environment without recipes gets the neutral start: the kernel learner KDPP with its
defaults, `HParams()` and `TrainConfig()` with J = the spec's horizon. `dpp-train` builds
its runs the same way, so a Python caller and the command line learn alike.
"""

from __future__ import annotations

import warnings
from typing import Any, NamedTuple

import jax

from dpp_jax.env import RECOMMENDED, Env, Recipe, unknown_recipe
from dpp_jax.hparams import HParams, check_hparams_shapes, validate_hparams
from dpp_jax.learners import GRID_ALGOS, KERNEL_ALGOS, LEARNERS, Learner, make_learner
from dpp_jax.train import TrainConfig


class Setup(NamedTuple):
  """What `from_recipe` builds: ``make_train(env, setup.learner, setup.config)`` runs it."""

  learner: Learner
  config: TrainConfig
  hparams: HParams


def recipe_names(env: Env) -> tuple[str, ...]:
  """The recipes `env` offers (``("recommended",)`` for one without any of its own)."""
  return tuple(getattr(env, "recipe_names", (RECOMMENDED,)))


def recipe_of(env: Env, name: str = RECOMMENDED) -> Recipe:
  """``env.recipe(name)``, or for an environment without recipes the neutral start.

  Raises:
    ValueError: `env` has no recipe `name` (the message lists those it has).
  """
  if hasattr(env, "recipe"):
    return env.recipe(name)
  if name != RECOMMENDED:
    raise unknown_recipe(env.spec.name, name, (RECOMMENDED,))
  return Recipe(steps=env.spec.horizon, source="HParams() and TrainConfig(): no study of this environment")


def learner_options(recipe: Recipe, algo: str) -> dict[str, Any]:
  """The recipe's learner options that `algo` takes: all of them for the recipe's own
  learner; for another kernel learner the shared dictionary and ridge options (KLSPI and
  KLSPE set their own prior); none for another family."""
  options = dict(recipe.learner)
  if algo == recipe.algo:
    return options
  if algo in KERNEL_ALGOS and recipe.algo in KERNEL_ALGOS:
    options.pop("prior", None)
    return options
  return {}


def build_learner(env: Env, algo: str, options: dict[str, Any]) -> Learner:
  """`make_learner` with the RBF grid the grid learners need (``rbf_per_dim`` centres per
  state dimension, default 9, over the spec's observation bounds) when none is given."""
  options = dict(options)
  if algo in GRID_ALGOS and "grid" not in options:
    from dpp_jax.features import default_grid

    options["grid"] = default_grid(env.spec, per_state_dim=options.pop("rbf_per_dim", 9))
  return make_learner(algo, env.spec, **options)


def from_recipe(env: Env, recipe: Recipe | str = RECOMMENDED, *, algo: str | None = None) -> Setup:
  """The learner, static config and hyperparameters of `recipe` (a `Recipe`, or the name of
  one of `env`'s recipes) for `env`.

  Args:
    env: the environment (`dpp_jax.env.Env`).
    recipe: a `Recipe` or a recipe name of `env` (default ``"recommended"``).
    algo: another learner than the recipe's (its hyperparameters and loop sizes are kept;
      `learner_options` says which learner options carry over).

  Returns:
    `Setup(learner, config, hparams)`. `hparams` holds Python floats: `make_sweep` batches
    them, ``hparams.as_arrays()`` makes one run's.

  Raises:
    ValueError: before any learner is traced, one line for an unknown learner, a
      hyperparameter that is not an `HParams` field, out of range or of a shape that does
      not fit `env` (`check_hparams_shapes`), a learner option its constructor does not
      take, or T, I, J out of range.

  Warns:
    UserWarning: the recipe was chosen in float64 (`Recipe.x64`) and x64 is off.
  """
  if isinstance(recipe, str):
    recipe = recipe_of(env, recipe)
  if not isinstance(recipe, Recipe):
    raise TypeError(f"recipe must be a Recipe or a recipe name, got {type(recipe).__name__}")
  algo = recipe.algo if algo is None else algo
  if not isinstance(algo, str) or algo not in LEARNERS:
    raise ValueError(f"unknown algo {algo!r}; available: {', '.join(LEARNERS)}")
  unknown = sorted(set(recipe.hparams) - set(HParams._fields))
  if unknown:
    raise ValueError(f"recipe hparams {unknown} are not HParams fields ({', '.join(HParams._fields)})")
  hparams = HParams(**recipe.hparams)
  validate_hparams(hparams, dtype="float64" if recipe.x64 else None)  # an x64 recipe is run in float64
  check_hparams_shapes(hparams, env.spec)
  options = learner_options(recipe, algo)
  try:
    learner = build_learner(env, algo, options)
  except TypeError as e:  # an option the learner's constructor does not take
    raise ValueError(f"recipe learner options {sorted(options)} for {algo}: {e}") from e
  config = TrainConfig(iterations=recipe.iterations, rollouts=recipe.rollouts,
                       steps=env.spec.horizon if recipe.steps is None else recipe.steps,
                       keep_best=recipe.keep_best, stop_at_success=recipe.stop_at_success)
  if recipe.x64 and not jax.config.jax_enable_x64:
    warnings.warn(f"this recipe for {env.spec.name} was chosen in float64 and x64 is off; float32 rounding changes "
                  "what it learns (jax.config.update('jax_enable_x64', True) before building, or dpp-train --x64)",
                  stacklevel=2)
  return Setup(learner, config, hparams)

