"""A pure-JAX toy environment for fast learner tests (no MuJoCo).

A point on a line, x ∈ [−1, 1], starts at −0.8; actions move it by −0.1, 0 or +0.1;
reward −10·(x' − 0.5)² after the move. The greedy test succeeds when the last reward
exceeds −0.05 (|x − 0.5| < 0.07), i.e. the point learned to walk to and stay at 0.5.
"""

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from dpp_jax.env import EnvSpec


class LineParams(NamedTuple):
  goal: float = 0.5
  start: float = -0.8


class LineState(NamedTuple):
  x: jnp.ndarray


class LineWorld:
  moves = np.array([-0.1, 0.0, 0.1])

  def __init__(self):
    self.spec = EnvSpec(
      name="line",
      obs_size=1,
      action_table=self.moves[:, None] / 0.1,
      obs_scale=np.array([0.2]),
      horizon=30,
      success_threshold=-0.05,
    )

  def default_params(self):
    return LineParams()

  def reset(self, params, key):
    del key
    return LineState(x=jnp.asarray(params.start, jnp.result_type(float)))

  def step(self, params, state, action):
    x = jnp.clip(state.x + jnp.asarray(self.moves, state.x.dtype)[action], -1.0, 1.0)
    return LineState(x=x), -10.0 * (x - params.goal) ** 2

  def observe(self, params, state):
    del params
    return state.x[None]


# NaN injection: one bad sample at a chosen iteration and row --------------------------------


def nan_collect(iteration: int, row: int, field: str = "reward", value: float = float("nan")):
  """A `make_trainer(..., collect=...)` hook: `dpp_jax.train.collect_rollouts`, then `value`
  (NaN by default; ±inf works too) written into `field` (``"reward"``, ``"obs"`` or
  ``"next_obs"``) of batch row `row` at iteration `iteration` only — one bad env step
  (a sensor glitch) in one iteration of a run. The greedy test rollouts are untouched."""
  from dpp_jax.train import collect_rollouts

  if field not in ("reward", "obs", "next_obs"):
    raise ValueError(f"field must be reward, obs or next_obs, got {field!r}")

  def collect(loop, learner_state, hparams, key, k):
    batch = collect_rollouts(loop, learner_state, hparams, key, k)
    x = getattr(batch, field)
    hit = (k == iteration) & (jnp.arange(x.shape[0]) == row)
    hit = hit.reshape(hit.shape + (1,) * (x.ndim - 1))
    return batch._replace(**{field: jnp.where(hit, jnp.asarray(value, x.dtype), x)})

  return collect


class HostNaNLineWorld:
  """`LineWorld` as a host env (NumPy float32, as tests/test_host.py's HostLineWorld) whose
  `step` number `nan_step` (counted from 1 over the whole run, test rollouts included)
  returns a NaN reward (``field="reward"``) or observation (``"obs"``): the host loop's
  counterpart of `nan_collect`. Iteration k's exploration row r is step
  k·(I·J + J) + r + 1 (each iteration: I·J exploration steps, then J test steps)."""

  def __init__(self, nan_step: int | None = None, field: str = "reward"):
    self.spec = LineWorld().spec
    self.nan_step, self.field, self.steps = nan_step, field, 0

  def reset(self):
    self.x = np.float32(-0.8)
    return np.array([self.x])

  def step(self, action):
    self.steps += 1
    self.x = np.float32(np.clip(self.x + np.float32(LineWorld.moves[action]), -1.0, 1.0))
    obs, reward = np.array([self.x]), float(np.float32(-10.0) * (self.x - np.float32(0.5)) ** 2)
    if self.steps == self.nan_step:
      if self.field == "reward":
        reward = float("nan")
      else:
        obs = np.array([np.float32(np.nan)])
    return obs, reward
