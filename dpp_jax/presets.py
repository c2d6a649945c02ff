"""Named settings: the thesis's stated ones and the library's working defaults.

`thesis-literal`: §5.2.1 exactly where the thesis states a value (γ = 0.95, σ = 0.1,
T = 50, I = 5, J = 100, η = 0.01, TOL = 0.025; I = 10 and TOL = 0.05 for n ≥ 20), with
Alg. 4's regulariser σ²·N and unit bandwidths on the library's action encoding (joint
increments / 0.0875). What the thesis leaves open (η_explore, bandwidths, ridge form) is
filled with the values documented in docs/algorithms.md.

`thesis`: the same stated values under the reading of chapter 5 that reproduces the
thesis best in the reading study (docs/results.md, "The reading study"): the ridge
term σ² of eqs. 5.1–5.3 (not σ²·N) and a kernel on the raw radian increments of §5.2.1
with ρ = 1, i.e. ρ_a = 1/0.0875 = 11.43 on the library's encoding.

`default`: the settings found by the library's own vmapped sweeps to make KDPP learn
the reacher (docs/results.md has the sweep and its numbers).
"""

from __future__ import annotations

import dataclasses
from typing import Any

from dpp_jax.hparams import HParams
from dpp_jax.train import TrainConfig


@dataclasses.dataclass(frozen=True)
class Preset:
  train: TrainConfig
  hparams: HParams
  learner: dict[str, Any]


# ρ = 1 rad on the raw joint increments (§5.2.1: ±0.0175, ±0.0875 rad) in the library's
# encoding, which divides the increments by 0.0875.
RAW_RADIAN_ACTION_BANDWIDTH = 1.0 / 0.0875


def thesis_literal_preset(dof: int) -> Preset:
  big = dof >= 20
  return Preset(
    train=TrainConfig(iterations=50, rollouts=10 if big else 5, steps=100),
    hparams=HParams(eta=0.01, eta_explore=0.01, gamma=0.95, sigma=0.1, tol=0.05 if big else 0.025,
                    state_bandwidth=1.0, action_bandwidth=1.0),
    learner=dict(capacity=4096 if big else 1024, ridge="feature", prior="zero", regularizer="sigma2_n"),
  )


def thesis_preset(dof: int) -> Preset:
  """`thesis-literal` with λ = σ² (eqs. 5.1–5.3) and ρ_a on the raw radian increments."""
  literal = thesis_literal_preset(dof)
  return Preset(
    train=literal.train,
    hparams=literal.hparams._replace(action_bandwidth=RAW_RADIAN_ACTION_BANDWIDTH),
    learner=dict(literal.learner, regularizer="sigma2"),
  )


def default_preset(dof: int) -> Preset:
  """The thesis's T, I, J, γ and η with the kernel, regulariser and exploration settings
  that made KDPP learn the relative-angle 5-DOF reacher in our sweeps (docs/results.md):
  mean prior (unexplored regions look average, not optimistic), σ = 0.001 (σ = 0.1 with
  the σ²N regulariser shrinks the accumulated action gaps of DPP away), TOL = 0.2 with
  ρ_s = 0.7 rad (a dictionary of a few hundred entries), ρ_a = 1, η_explore = 0.03."""
  thesis = thesis_literal_preset(dof)
  return Preset(
    train=thesis.train,
    hparams=HParams(eta=0.01, eta_explore=0.03, gamma=0.95, sigma=0.001, tol=0.2,
                    state_bandwidth=0.7, action_bandwidth=1.0),
    learner=dict(capacity=4096 if dof >= 20 else 1024, ridge="feature", prior="mean"),
  )


PRESETS = {"thesis": thesis_preset, "thesis-literal": thesis_literal_preset, "default": default_preset}


def get_preset(name: str, dof: int) -> Preset:
  if name not in PRESETS:
    raise ValueError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}")
  return PRESETS[name](dof)
