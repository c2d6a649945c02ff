"""The settings that learn each environment: every env's ``recipe(name)`` reads this table.

Two names per environment:
  ``"recommended"``  what learns the task best in this project's studies: chosen on seeds 0–9,
                     reported on fresh seeds (each recipe's `source` names the page);
  ``"thesis"``       the values the thesis states for the task (§3.3, §4.3.3, §5.2.1,
                     §5.3.1), filled where it is silent with the choices docs/reference/algorithms.md
                     names.
They are data a user can read and replace (`dataclasses.replace(recipe, ...)`); how they
were found is in the docs, not here.
"""

from __future__ import annotations

from dpp_jax.env import RECOMMENDED, Recipe, unknown_recipe

NAMES = (RECOMMENDED, "thesis")

# ρ = 1 rad on the raw joint increments of §5.2.1 (±0.0175, ±0.0875 rad) in the reacher's
# action encoding, which divides the increments by 0.0875.
RAW_RADIAN_ACTION_BANDWIDTH = 1.0 / 0.0875

_REACHER_SOURCE = "docs/results/chapter5.md"

# The reacher's recommended rows, by angle convention: (largest n, ρ_s, TOL, ρ_a, η_explore,
# capacity, x64). An n between two rows takes the row above it. Beyond the last absolute
# row the relative rows apply: with absolute angles no greedy test can reach the target in
# J = 100 steps from 20 DOF on (`envs_mjx.reacher.success_step_bound`).
REACHER_ROWS = {
  "relative": (
    (2, 0.5, 0.05, 3.0, 0.01, 1024, False),
    (5, 1.0, 0.05, 3.0, 0.01, 1024, False),
    (10, 0.7, 0.1, 3.0, 0.01, 4096, True),
    (20, 1.5, 0.05, 3.0, 0.01, 4096, True),
    (40, 2.0, 0.05, 3.0, 0.01, 4096, True),
  ),
  "absolute": (
    (2, 0.7, 0.025, RAW_RADIAN_ACTION_BANDWIDTH, 0.01, 1024, False),
    (5, 0.7, 0.1, RAW_RADIAN_ACTION_BANDWIDTH, 0.01, 1024, False),
  ),
}


def reacher_thesis(dof: int) -> Recipe:
  """§5.2.1's stated values: γ = 0.95, σ = 0.1, η = 0.01, T = 50, I = 5, J = 100, TOL =
  0.025 (I = 10 and TOL = 0.05 from n = 20), under the reading of eqs. 5.1–5.3 (the ridge
  term σ², zero prior) with the kernel on the raw radian increments (ρ = 1). η_explore is
  not stated in chapter 5; 0.01 is the η of the same section."""
  big = dof >= 20
  return Recipe(
    algo="kdpp",
    learner=dict(capacity=4096 if big else 1024, ridge="feature", prior="zero", regularizer="sigma2"),
    hparams=dict(eta=0.01, eta_explore=0.01, gamma=0.95, sigma=0.1, tol=0.05 if big else 0.025,
                 state_bandwidth=1.0, action_bandwidth=RAW_RADIAN_ACTION_BANDWIDTH),
    iterations=50, rollouts=10 if big else 5, steps=100, source=_REACHER_SOURCE)


def reacher_recommended(dof: int, angles: str) -> Recipe:
  """`reacher_thesis` with the kernel widths, TOL, η_explore, capacity and dtype of
  `REACHER_ROWS` for n, and the best-policy snapshot kept (a greedy policy that succeeded
  can lose it at a later iteration; the snapshot is the policy to use)."""
  rows = REACHER_ROWS[angles]
  if dof > rows[-1][0]:
    rows = REACHER_ROWS["relative"]
  _, rho_s, tol, rho_a, eta_explore, capacity, x64 = next(row for row in rows if dof <= row[0])
  thesis = reacher_thesis(dof)
  hparams = dict(thesis.hparams, state_bandwidth=rho_s, tol=tol, action_bandwidth=rho_a, eta_explore=eta_explore)
  return Recipe(algo=thesis.algo, learner=dict(thesis.learner, capacity=capacity), hparams=hparams,
                iterations=thesis.iterations, rollouts=thesis.rollouts, steps=thesis.steps, keep_best=True, x64=x64,
                source=_REACHER_SOURCE)


def reacher(dof: int, angles: str, name: str) -> Recipe:
  if name == RECOMMENDED:
    return reacher_recommended(dof, angles)
  if name == "thesis":
    return reacher_thesis(dof)
  raise unknown_recipe(f"reacher-{dof}", name, NAMES)


def pendulum(name: str) -> Recipe:
  """§3.3 (Fig. 3.2): α = σ = 0.01, γ = 0.95, η = η_explore = 0.01, 30 iterations of 5
  rollouts of 200 steps (the longest rollout of Fig. 3.2's study; the thesis states no T or
  I for it). No study found better settings, so both names give these."""
  if name not in NAMES:
    raise unknown_recipe("pendulum", name, NAMES)
  return Recipe(algo="kdpp", learner=dict(capacity=1024, ridge="feature", prior="zero", regularizer="sigma2"),
                hparams=dict(eta=0.01, eta_explore=0.01, gamma=0.95, sigma=0.01),
                iterations=30, rollouts=5, steps=200, source="docs/results/chapters3_4.md")


def finger(name: str) -> Recipe:
  """§4.3.3: "other parameters as same as the simulation tasks'" (§4.2.1: η = 1e-4, γ =
  0.95, σ = 0.01), η_explore = 0.01, 20 iterations of 5 rollouts × 50 steps."""
  if name not in NAMES:
    raise unknown_recipe("finger", name, NAMES)
  return Recipe(algo="kdpp", learner=dict(capacity=1024, ridge="feature", prior="zero", regularizer="sigma2"),
                hparams=dict(eta=1e-4, eta_explore=0.01, gamma=0.95, sigma=0.01),
                iterations=20, rollouts=5, steps=50, source="docs/results/hand.md")


def bottle_cap(name: str) -> Recipe:
  """§5.3.1: KDPP with "the same parameters as used in the simulation experiment" (the
  n ≥ 20 row of §5.2.1: σ = 0.1, TOL = 0.05, η = η_explore = 0.01, γ = 0.95), 10 iterations
  of 10 rollouts × 50 steps, capacity T·I·J (never full). The reacher's raw-radian action
  width has no meaning for valve actions: unit widths and Alg. 4's σ²·N ridge."""
  if name not in NAMES:
    raise unknown_recipe("bottle_cap", name, NAMES)
  return Recipe(algo="kdpp", learner=dict(capacity=5000, ridge="feature", prior="zero", regularizer="sigma2_n"),
                hparams=dict(eta=0.01, eta_explore=0.01, gamma=0.95, sigma=0.1, tol=0.05, state_bandwidth=1.0,
                             action_bandwidth=1.0),
                iterations=10, rollouts=10, steps=50, source="docs/results/hand.md")
