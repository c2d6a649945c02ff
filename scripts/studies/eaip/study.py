"""The §A.3 evaluation: prediction error vs observed length (Fig. A-4) and per-object samples (Fig. A-3).

A prediction for a test trajectory observed for its first L steps is the posterior mean θ
(A.14) rolled out over the whole T steps from the trajectory's start at rest (the human's
observed start, the robot's own start for unobserved DoFs); its error is the closed-end DTW
distance to the whole true trajectory (both DoFs), divided by T (px per step, so errors
read as a mean distance). The thesis's DTW distances are unnormalised ("unitless").
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import jax
import numpy as np

from dpp_jax.eaip import api
from dpp_jax.eaip.dmp import DMPConfig

FULL = (0, 1)  # both X and Y observed
X_ONLY = (0,)  # X observed (the human part), Y predicted (the robot part)


class Settings(NamedTuple):
  """The study's constants (the appendix gives none)."""

  noise_var: float = 1e8  # σ² of A.10 in (px/time²)²: forcing terms here are ~1e4–1e5; smaller σ² overfits short observations
  env_noise_var: float = 1.0  # px², the height read with ~1 px accuracy
  lengths: tuple[int, ...] = (10, 25, 50, 75, 100, 150, 200, 300, 400, 500)


def predictions(model: api.IPModel, test: np.ndarray, lengths: Sequence[int], observed: tuple[int, ...],
                config: DMPConfig, settings: Settings, env: np.ndarray | None = None) -> np.ndarray:
  """Predicted whole trajectories for every (length, test trajectory): → [len(lengths), B, T, N]."""
  b, t, n = test.shape
  lengths = np.asarray(lengths)
  queries = np.zeros((len(lengths), b, t, len(observed)), np.float32)
  for i, length in enumerate(lengths):
    queries[i, :, :length] = test[:, :length, list(observed)]
  env_q = None if env is None else np.tile(np.asarray(env, np.float32).reshape(b, -1), (len(lengths), 1))
  pred = api.predict(model, queries.reshape(-1, t, len(observed)), np.repeat(lengths, b), observed=observed,
                     config=config, env=env_q, noise_var=settings.noise_var, env_noise_var=settings.env_noise_var)
  y0 = np.tile(test[:, 0], (len(lengths), 1))
  trajs = api.rollout(pred.posterior.mean, y0, t, config)
  return np.asarray(trajs).reshape(len(lengths), b, t, n)


def errors(predicted: np.ndarray, test: np.ndarray) -> np.ndarray:
  """DTW distance per step between predicted [L, B, T, N] and true [B, T, N] trajectories → [L, B]."""
  l, b, t, n = predicted.shape
  truth = np.broadcast_to(test, predicted.shape).reshape(-1, t, n)
  d = api.dtw_distances(predicted.reshape(-1, t, n), truth)
  return np.asarray(d).reshape(l, b) / t


def fig_a4(train, test, config: DMPConfig, settings: Settings = Settings()) -> dict[str, np.ndarray]:
  """Mean-over-test-set error [len(lengths)] for IP and EaIP, full and X-only observation, and per trajectory."""
  ip_model = api.fit(train.trajectories, config)
  ea_model = api.fit(train.trajectories, config, env=train.heights)
  out = {}
  for obs_name, observed in (("full", FULL), ("x_only", X_ONLY)):
    for name, model, env in (("ip", ip_model, None), ("eaip", ea_model, test.heights)):
      pred = predictions(model, test.trajectories, settings.lengths, observed, config, settings, env)
      out[f"{name}_{obs_name}"] = errors(pred, test.trajectories)
  return out


class SampleSet(NamedTuple):
  """Fig. A-3 for one object: samples [n, T, 2] and the posterior mean trajectory [T, 2]."""

  height: float
  samples: np.ndarray
  mean: np.ndarray
  t_star: int


def fig_a3(train, query: np.ndarray, heights: Sequence[float], config: DMPConfig, settings: Settings = Settings(),
           length: int = 100, n_samples: int = 100, seed: int = 0) -> list[SampleSet]:
  """Posterior samples for one test trajectory [T, 2] observed on X for ``length`` steps, one set per height."""
  model = api.fit(train.trajectories, config, env=train.heights)
  t = query.shape[0]
  q = np.zeros((len(heights), t, 1), np.float32)
  q[:, :length, 0] = query[:length, 0]
  pred = api.predict(model, q, np.full(len(heights), length), observed=X_ONLY, config=config,
                     env=np.asarray(heights, np.float32)[:, None], noise_var=settings.noise_var,
                     env_noise_var=settings.env_noise_var)
  keys = jax.random.split(jax.random.key(seed), len(heights))
  out = []
  for i, h in enumerate(heights):
    post = jax.tree.map(lambda a: a[i], pred.posterior)
    thetas = api.sample_posterior(post, keys[i], n_samples)
    y0 = np.broadcast_to(query[0], (n_samples, 2))
    samples = np.asarray(api.rollout(thetas, y0, t, config))
    mean = np.asarray(api.rollout(post.mean, query[0], t, config))
    out.append(SampleSet(float(h), samples, mean, int(pred.t_star[i])))
  return out
