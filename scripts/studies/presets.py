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

`reading`: the `thesis` reading with the kernel widths and TOL that the reading study
chose per n on seeds 0–9 and reported on fresh seeds (docs/results.md, "Per n: the state
kernel's width"): a narrower state kernel at n ≤ 10 (it places the greedy policy's stop
within a step of the target), a narrower action kernel from n = 10, wider state kernels at
20 and 40 DOF (a dictionary that fits 4096 slots).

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


# The reading study's choices per n (docs/results.md): (largest n, ρ_s, TOL, ρ_a, capacity).
# Measured at n = 2, 5 with absolute angles and at 10, 20, 40 with relative ones; an n in
# between takes the row of the next measured n above it.
READING_ROWS = (
  (2, 0.7, 0.025, RAW_RADIAN_ACTION_BANDWIDTH, 1024),
  (5, 0.7, 0.1, RAW_RADIAN_ACTION_BANDWIDTH, 1024),
  (10, 0.7, 0.1, 3.0, 4096),
  (20, 1.5, 0.05, 3.0, 4096),
  (40, 2.0, 0.05, 3.0, 4096),
)


def reading_angles(dof: int) -> str:
  """The reacher's angle convention `READING_ROWS`' row for n was chosen with: absolute at
  n ≤ 5 (the 2-DOF target is out of reach with relative angles), relative from 10 on (with
  absolute ones no rollout can succeed from 20 DOF on)."""
  return "absolute" if dof <= 5 else "relative"


def reading_preset(dof: int) -> Preset:
  """`thesis` (λ = σ², zero prior, §5.2.1's γ, σ, η, T, I, J) with ρ_s, TOL, ρ_a and the
  capacity of `READING_ROWS` for n: TOL departs from the stated 0.025 at n = 5 and 10 (a
  dictionary 3.4× smaller at 5 DOF with the same success on seeds 0–9; 0.025 fills 4096
  slots at 10). At 10 and 20 DOF these rows learn more in float64 (`dpp-train --x64`: no
  runaway at 10 DOF, success 0.36 against 0.18 at 20; docs/results.md); a preset cannot
  switch the dtype, which is the process's."""
  thesis = thesis_preset(dof)
  _, rho_s, tol, rho_a, capacity = next((row for row in READING_ROWS if dof <= row[0]), READING_ROWS[-1])
  return Preset(
    train=thesis.train,
    hparams=thesis.hparams._replace(state_bandwidth=rho_s, tol=tol, action_bandwidth=rho_a),
    learner=dict(thesis.learner, capacity=capacity),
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


PRESETS = {"thesis": thesis_preset, "thesis-literal": thesis_literal_preset, "reading": reading_preset,
           "default": default_preset}


def pendulum_thesis_preset() -> Preset:
  """§3.3 (Fig. 3.2): SADPP's α = σ = 0.01, γ = 0.95, η = η_explore = 0.01, 30 iterations of
  5 rollouts of 200 steps (the longest rollout of the study of Fig. 3.2; the thesis states
  no T or I for it). For the RBF-grid learners; the kernel options are the reacher's."""
  return Preset(
    train=TrainConfig(iterations=30, rollouts=5, steps=200),
    hparams=HParams(eta=0.01, eta_explore=0.01, gamma=0.95, sigma=0.01),
    learner=dict(capacity=1024, ridge="feature", prior="zero", regularizer="sigma2"),
  )


def finger_thesis_preset() -> Preset:
  """§4.3.3: LUDPP on the PAM finger with "other parameters as same as the simulation
  tasks'" (§4.2.1: η = 1e-4, γ = 0.95, σ = 0.01), η_explore = 0.01, 20 iterations of 5
  rollouts × 50 steps."""
  return Preset(
    train=TrainConfig(iterations=20, rollouts=5, steps=50),
    hparams=HParams(eta=1e-4, eta_explore=0.01, gamma=0.95, sigma=0.01),
    learner=dict(capacity=1024, ridge="feature", prior="zero", regularizer="sigma2"),
  )


def bottle_cap_thesis_preset() -> Preset:
  """§5.3.1: KDPP with "the same parameters as used in the simulation experiment" (the
  n ≥ 20 row of §5.2.1: σ = 0.1, TOL = 0.05, η = η_explore = 0.01, γ = 0.95), 10 iterations
  of 10 rollouts × 50 steps, capacity T·I·J (never full). The reacher's `thesis` reading
  (ρ_a on raw radian increments) has no meaning for the cap's valve actions, so this is
  the literal reading, which `scripts/cap_study.py` runs by default (docs/results_hand.md)."""
  reacher = thesis_literal_preset(20)
  return Preset(train=TrainConfig(iterations=10, rollouts=10, steps=50), hparams=reacher.hparams,
                learner=dict(reacher.learner, capacity=5000))


# Presets by environment: name -> factory(**env options the preset depends on). The
# first name of each environment is its default (what `dpp-train` uses without --preset).
ENV_PRESETS: dict[str, dict[str, Any]] = {
  "reacher": {"default": default_preset, "thesis": thesis_preset, "thesis-literal": thesis_literal_preset,
              "reading": reading_preset},
  "pendulum": {"thesis": pendulum_thesis_preset},
  "finger": {"thesis": finger_thesis_preset},
  "bottle_cap": {"thesis": bottle_cap_thesis_preset},
}


def default_preset_name(env: str) -> str | None:
  """The preset `dpp-train` uses for `env` without --preset, or None (library defaults)."""
  return next(iter(ENV_PRESETS.get(env, {})), None)


def env_preset(name: str, env: str, *, dof: int | None = None) -> Preset:
  """The preset `name` of environment `env` (a name `envs_mjx.make_env` accepts).

  The reacher's presets depend on its DOF (`dof`, default 5); the others take none.

  Raises:
    ValueError: `env` has no preset `name` (the message lists the ones it has).
  """
  presets = ENV_PRESETS.get(env, {})
  if name not in presets:
    known = ", ".join(presets) or "none: flags and the library defaults (HParams(), TrainConfig())"
    raise ValueError(f"no preset {name!r} for env {env!r}; its presets: {known}")
  return presets[name](5 if dof is None else dof) if env == "reacher" else presets[name]()


def library_default_preset(horizon: int) -> Preset:
  """What an environment without presets gets: `HParams()`, `TrainConfig()` with J = its
  horizon, and the kernel learners' defaults."""
  return Preset(train=TrainConfig(steps=horizon), hparams=HParams(), learner={})


def get_preset(name: str, dof: int) -> Preset:
  """The reacher's preset `name` at `dof` DOF (`env_preset` for any environment)."""
  if name not in PRESETS:
    raise ValueError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}")
  return PRESETS[name](dof)
