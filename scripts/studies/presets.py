"""The study's named settings for the reacher, built on the environments' recipes.

`thesis`: `envs_mjx.recipes.reacher_thesis` (§5.2.1's stated values under the reading of
eqs. 5.1–5.3: ridge σ², the kernel on the raw radian increments).

`thesis-literal`: the same stated values under the literal reading of Alg. 4: the
regulariser σ²·N and unit bandwidths on the library's action encoding (increments / 0.0875).

`reading`: the reading study's rows (docs/lab/chapter5_reading_study.md, "The reading study"), chosen
with absolute angles at n ≤ 5 and relative ones from 10 (`reading_angles`): the history the
recommended recipe grew from, kept so its rows reproduce.

`recommended`: `envs_mjx.recipes.reacher_recommended` for relative angles.

`default`: the library's first vmapped sweep (mean prior, σ = 0.001, TOL = 0.2, ρ_s = 0.7,
η_explore = 0.03); the Deep DPP study's baseline.

Studies take a `Preset` (a `TrainConfig`, `HParams` and the learner options); `from_recipe`
is the library's way to the same pieces.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from dpp_jax.env import Recipe
from dpp_jax.hparams import HParams
from dpp_jax.train import TrainConfig
from envs_mjx import recipes
from envs_mjx.recipes import RAW_RADIAN_ACTION_BANDWIDTH  # noqa: F401  (the studies' name for it)


@dataclasses.dataclass(frozen=True)
class Preset:
  train: TrainConfig
  hparams: HParams
  learner: dict[str, Any]


def of_recipe(recipe: Recipe) -> Preset:
  """A recipe as a study preset (its keeping options stay the study's to set)."""
  return Preset(train=TrainConfig(iterations=recipe.iterations, rollouts=recipe.rollouts, steps=recipe.steps),
                hparams=HParams(**recipe.hparams), learner=dict(recipe.learner))


def thesis_preset(dof: int) -> Preset:
  return of_recipe(recipes.reacher_thesis(dof))


def thesis_literal_preset(dof: int) -> Preset:
  """`thesis` with Alg. 4's σ²·N and ρ_a = 1 on the library's action encoding."""
  thesis = thesis_preset(dof)
  return dataclasses.replace(thesis, hparams=thesis.hparams._replace(action_bandwidth=1.0),
                             learner=dict(thesis.learner, regularizer="sigma2_n"))


# The reading study's choices per n: (largest n, ρ_s, TOL, ρ_a, capacity); measured at
# n = 2, 5 with absolute angles and at 10, 20, 40 with relative ones.
READING_ROWS = (
  (2, 0.7, 0.025, RAW_RADIAN_ACTION_BANDWIDTH, 1024),
  (5, 0.7, 0.1, RAW_RADIAN_ACTION_BANDWIDTH, 1024),
  (10, 0.7, 0.1, 3.0, 4096),
  (20, 1.5, 0.05, 3.0, 4096),
  (40, 2.0, 0.05, 3.0, 4096),
)


def reading_angles(dof: int) -> str:
  """The angle convention `READING_ROWS`' row for n was chosen with."""
  return "absolute" if dof <= 5 else "relative"


def reading_preset(dof: int) -> Preset:
  thesis = thesis_preset(dof)
  _, rho_s, tol, rho_a, capacity = next((row for row in READING_ROWS if dof <= row[0]), READING_ROWS[-1])
  return dataclasses.replace(thesis, hparams=thesis.hparams._replace(state_bandwidth=rho_s, tol=tol,
                                                                     action_bandwidth=rho_a),
                             learner=dict(thesis.learner, capacity=capacity))


def recommended_preset(dof: int) -> Preset:
  return of_recipe(recipes.reacher_recommended(dof, "relative"))


def default_preset(dof: int) -> Preset:
  """The library's first sweep: mean prior (unexplored regions look average, not
  optimistic), σ = 0.001, TOL = 0.2 with ρ_s = 0.7 rad, ρ_a = 1, η_explore = 0.03."""
  thesis = thesis_literal_preset(dof)
  return Preset(
    train=thesis.train,
    hparams=HParams(eta=0.01, eta_explore=0.03, gamma=0.95, sigma=0.001, tol=0.2,
                    state_bandwidth=0.7, action_bandwidth=1.0),
    learner=dict(capacity=4096 if dof >= 20 else 1024, ridge="feature", prior="mean"),
  )


PRESETS = {"thesis": thesis_preset, "thesis-literal": thesis_literal_preset, "reading": reading_preset,
           "recommended": recommended_preset, "default": default_preset}


def get_preset(name: str, dof: int) -> Preset:
  """The reacher's preset `name` at `dof` DOF."""
  if name not in PRESETS:
    raise ValueError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}")
  return PRESETS[name](dof)


def bottle_cap_thesis_preset() -> Preset:
  return of_recipe(recipes.bottle_cap("thesis"))


def finger_thesis_preset() -> Preset:
  return of_recipe(recipes.finger("thesis"))


def pendulum_thesis_preset() -> Preset:
  return of_recipe(recipes.pendulum("thesis"))
