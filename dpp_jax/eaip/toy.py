"""The toy task of thesis §A.3: pass over one of three rectangles in a 2-D plane.

The thesis's 30 training and 15 test trajectories (500 steps, DoFs X and Y, in pixels) were
drawn by hand and are not published; `make_dataset` draws stand-ins with stated noise:

  - Objects are rectangles of width ``OBJECT_WIDTH`` centred at x = ``OBJECT_X`` on the ground
    y = 0, of heights e ∈ {125, 215, 305} px (the environmental parameter); every trajectory
    passes over one object, from near (50, 0) to near (550, 0), so X is nearly the same for
    every object ("all trajectories in X axis are very similar") and Y carries the height.
  - Per trajectory (all independent): start and end points jittered by N(0, 5²) px; the
    progress along X follows a minimum-jerk profile of a warped time u(s) = s + a sin(2πs)/2π,
    a ~ U(−0.3, 0.3) (monotone: a drawer's uneven speed); the height is
    y = (e + c)·sin(πξ)^p of the X progress ξ ∈ [0, 1], clearance c ~ U(30, 70) px and style
    exponent p ~ U(0.7, 1.3) (which makes the first steps of Y ambiguous across objects);
    plus smooth tremor Σ_{k=2..4} a_k sin(kπs), a_k ~ N(0, 2²) px, on each axis. There is no
    white noise: a hand-drawn curve is smooth, and A.3's second differences would amplify it.
  - The clearance keeps the rectangle's top corners below the curve for p ≤ 1.3 and c ≥ 30
    (checked by `clears`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

HEIGHTS = (125.0, 215.0, 305.0)  # objects A, B, C (px)
NEW_HEIGHTS = (170.0, 380.0)  # objects D, E of Fig. A-3 (not in training; the thesis gives no values)
OBJECT_X = 300.0
OBJECT_WIDTH = 100.0
N_STEPS = 500


class Dataset(NamedTuple):
  """Trajectories [S, T, 2] (columns X, Y, px), heights [S] (px) and object index [S]."""

  trajectories: np.ndarray
  heights: np.ndarray
  objects: np.ndarray


def trajectory(rng: np.random.Generator, height: float, n_steps: int = N_STEPS) -> np.ndarray:
  """One stand-in hand-drawn trajectory over an object of ``height`` px → [n_steps, 2] (module notes)."""
  s = np.linspace(0.0, 1.0, n_steps)
  start = np.array([50.0, 0.0]) + rng.normal(0.0, 5.0, 2)
  end = np.array([550.0, 0.0]) + rng.normal(0.0, 5.0, 2)
  a = rng.uniform(-0.3, 0.3)
  u = s + a * np.sin(2 * np.pi * s) / (2 * np.pi)
  xi = 10 * u**3 - 15 * u**4 + 6 * u**5
  clearance, p = rng.uniform(30.0, 70.0), rng.uniform(0.7, 1.3)
  x = start[0] + (end[0] - start[0]) * xi
  y = start[1] + (end[1] - start[1]) * xi + (height + clearance) * np.sin(np.pi * xi) ** p
  k = np.arange(2, 5)
  tremor = rng.normal(0.0, 2.0, (2, 3)) @ np.sin(np.pi * k[:, None] * s[None])
  return np.stack([x, y], axis=1) + tremor.T


def make_dataset(seed: int, per_object: int, heights=HEIGHTS, n_steps: int = N_STEPS) -> Dataset:
  """``per_object`` trajectories for each height, object-major order."""
  rng = np.random.default_rng(seed)
  objects = np.repeat(np.arange(len(heights)), per_object)
  trajs = np.stack([trajectory(rng, heights[o], n_steps) for o in objects])
  return Dataset(trajs, np.asarray(heights, np.float64)[objects], objects)


def train_test(seed: int = 0) -> tuple[Dataset, Dataset]:
  """The study's 30 training (10 per object) and 15 test (5 per object) trajectories."""
  return make_dataset(seed, 10), make_dataset(seed + 1000, 5)


def clears(traj: np.ndarray, height: float) -> bool:
  """Whether a trajectory [T, 2] stays above the rectangle of ``height`` px."""
  over = np.abs(traj[:, 0] - OBJECT_X) <= OBJECT_WIDTH / 2
  return bool(np.all(traj[over, 1] > height))
