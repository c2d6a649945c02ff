"""What the PAM-driven Shadow hand envs (`envs_mjx.finger`, `envs_mjx.bottle_cap`) share:
their step times, observation scaling, the MJX model build, the muscles on fixed tendons
and one physics substep (F.1)–(F.4) of `envs_mjx.finger`'s docstring. Each env keeps its
own MJCF, joint order, state and task; these pieces only see arrays in qpos and muscle
order."""

from __future__ import annotations

import math
from typing import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax.typing import ArrayLike
from mujoco import mjx

from dpp_jax.env import EnvSpec
from envs_mjx import pam
from envs_mjx._checks import check_time

MAX_TIMESTEP = 0.05  # s


# --- step times ----------------------------------------------------------------------------


def step_times(timestep, control_period, action_time) -> dict[str, float]:
  """The env's times as floats, by field name; ``action_time=None`` means `control_period`.

  Raises:
    ValueError: a time that is not finite, positive and a whole number of timesteps, or
      ``action_time > control_period``.
  """
  if isinstance(timestep, bool) or not isinstance(timestep, (int, float, np.floating)):
    raise ValueError(f"timestep must be a float (s), got {timestep!r}")
  if not (math.isfinite(timestep) and 0 < timestep <= MAX_TIMESTEP):
    raise ValueError(f"timestep must be in (0, {MAX_TIMESTEP}] s, got {timestep}")
  dt = float(timestep)
  period = check_time("control_period", control_period, dt)
  action_time = control_period if action_time is None else action_time
  active = check_time("action_time", action_time, dt)
  if active > period:
    raise ValueError(f"action_time ({action_time} s) must be <= control_period ({control_period} s)")
  return dict(timestep=dt, control_period=float(control_period), action_time=float(action_time))


class PAMHandEnv:
  """Base of the PAM hand env dataclasses: their substep counts and MuJoCo model.

  A subclass has the float fields timestep, control_period and action_time, and sets
  `_build_mj_model` to its module's cached builder timestep → `mujoco.MjModel`.
  """

  _build_mj_model: Callable[[float], mujoco.MjModel]

  @property
  def substeps(self) -> int:
    """Physics substeps per env step (125 by default)."""
    return round(self.control_period / self.timestep)

  @property
  def valve_substeps(self) -> int:
    """Substeps of a step during which the valves follow the action."""
    return round(self.action_time / self.timestep)

  @property
  def mj_model(self) -> mujoco.MjModel:
    """The MuJoCo (C) model (cached; treat as read-only)."""
    return self._build_mj_model(self.timestep)


def valve_schedule(valves: jax.Array, substeps: int, valve_substeps: int) -> jax.Array:
  """[substeps, n] commands: `valves` [n] for the first `valve_substeps`, then hold (0)."""
  active = jnp.arange(substeps) < valve_substeps
  return jnp.where(active[:, None], valves[None, :], 0)


def half_pi_spec(low: np.ndarray, high: np.ndarray, **fields) -> EnvSpec:
  """`EnvSpec` whose observation bounds [low, high] each span π/2 after ``obs_scale``.

  So an RBF grid spacing and width mean the same on every dimension (the envs' docstrings,
  "Scaling"); `fields` are the spec's other fields (name, action_table, horizon, ...).
  """
  return EnvSpec(obs_size=low.size, obs_scale=(high - low) / (math.pi / 2), obs_low=low, obs_high=high, **fields)


# --- model and physics ---------------------------------------------------------------------


def put_mjx(m: mujoco.MjModel, dtype: np.dtype) -> tuple[mjx.Model, mjx.Data]:
  """(mjx.Model, mjx.Data at q = 0) of `m`, built eagerly (callers cache them per dtype).

  Raises:
    RuntimeError: MJX built qpos in another dtype than `dtype` (jax's default float).
  """
  with jax.ensure_compile_time_eval():
    model = mjx.put_model(m, impl="jax")
    data = mjx.make_data(model)
  if data.qpos.dtype != dtype:
    raise RuntimeError(f"mjx built qpos as {data.qpos.dtype}, expected {dtype}")
  return model, data


def muscle_params(moment_arms, dtype) -> pam.PAMParams:
  """`pam`'s default muscle once per moment arm [n] (m), its pulley radius set to the arm."""
  arms = jnp.asarray(moment_arms, dtype)
  muscle = pam.default_pam_params(dtype)
  muscles = pam.PAMParams(**{f: jnp.full(arms.shape, v, dtype) for f, v in muscle._asdict().items()})
  return muscles._replace(pulley_radius=arms)


def tendon_muscle_forces(muscles: pam.PAMParams, jac: jax.Array, q: jax.Array, qd: jax.Array,
                         q_neutral: jax.Array, pressure: jax.Array) -> jax.Array:
  """F [n] (N) of the muscles on fixed tendons ∂L/∂q = jac [n, nq] at (q, q̇): (F.1)–(F.2).

  q_neutral is the pose where every muscle sits at its neutral contraction; pressures are
  clipped into [min_pressure, max_pressure] first (a traced step cannot raise).
  """
  m = muscles
  excursion = jac @ (q - q_neutral)  # L_i(q) − L_i(q_n)
  contraction = m.neutral_contraction - excursion / m.rest_length
  rate = -(jac @ qd) / m.rest_length
  p = jnp.clip(pressure, m.min_pressure, m.max_pressure)
  return pam.mckibben_force(m, p, contraction, rate)


def mjx_step(model: mjx.Model, data: mjx.Data, force: jax.Array) -> mjx.Data:
  """(F.3): `mjx.step` with ctrl = the muscle forces (N), in the carry's dtypes."""
  # MJX's own code relies on NumPy rank promotion: trace it under the standard rules
  # even when the caller runs under strict promotion (as our tests do).
  with jax.numpy_rank_promotion("allow"), jax.numpy_dtype_promotion("standard"):
    new = mjx.step(model, data.replace(ctrl=force.astype(data.ctrl.dtype)))
  # mjx.step may widen a few int32 fields to int64 under x64: keep the carry's dtypes.
  return jax.tree.map(lambda x, y: y.astype(x.dtype) if hasattr(y, "astype") else y, data, new)


def valve_step(muscles: pam.PAMParams, pressure: jax.Array, command: ArrayLike,
               timestep: float) -> jax.Array:
  """(F.4): P after one substep of valve flow, the rates used as max(k, 0)."""
  m = muscles._replace(inflate_rate=jnp.maximum(muscles.inflate_rate, 0.0),
                       deflate_rate=jnp.maximum(muscles.deflate_rate, 0.0))
  return pam.pressure_step(m, pressure, command, timestep)
