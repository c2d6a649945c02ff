"""MuJoCo MJX environments of the thesis (the only package that imports mujoco).

Every environment follows `dpp_jax.env.Env`: a static object (hashable by its
construction arguments) with ``spec``, ``default_params()``, ``reset(params, key)``,
``step(params, state, action) -> (state, reward)`` and ``observe(params, state)``.
`make_env(name, **kwargs)` builds one by its registered name (`registered_envs()`).
"""

from dpp_jax.xla_flags import configure_cpu

configure_cpu()  # before jax creates its CPU backend (see dpp_jax/xla_flags.py)

import contextlib  # noqa: E402
import io  # noqa: E402

# mujoco.mjx prints "Failed to import warp" on stdout when the optional MuJoCo Warp
# backend is absent; we never use it, so keep that line out of our users' output.
with contextlib.redirect_stdout(io.StringIO()):
  from mujoco import mjx  # noqa: F401

from envs_mjx.bottle_cap import BottleCap, BottleCapParams, BottleCapState, bottle_cap_mjcf  # noqa: E402
from envs_mjx.finger import Finger, FingerParams, FingerState, finger_mjcf  # noqa: E402
from envs_mjx.host_reacher import MujocoReacherHostEnv  # noqa: E402
from envs_mjx.pendulum import Pendulum, PendulumParams, PendulumState  # noqa: E402
from envs_mjx.reacher import Reacher, ReacherParams, ReacherState, reacher_mjcf  # noqa: E402
from envs_mjx.primitives import PrimitiveActions, reacher_primitive_env, reacher_primitives  # noqa: E402

_REGISTRY = {
  "bottle_cap": BottleCap,
  "finger": Finger,
  "pendulum": Pendulum,
  "reacher": Reacher,
  "reacher_primitives": reacher_primitive_env,
}


def registered_envs() -> tuple[str, ...]:
  """Names accepted by `make_env`, sorted."""
  return tuple(sorted(_REGISTRY))


def make_env(name: str, **kwargs):
  """Builds the environment registered as `name` with its constructor's `kwargs`.

  Example: ``make_env("reacher", dof=10, kinematics="analytic")``.

  Raises:
    ValueError: unknown `name` (or invalid `kwargs`, from the constructor).
  """
  try:
    cls = _REGISTRY[name]
  except KeyError:
    raise ValueError(f"unknown env {name!r}; registered: {registered_envs()}") from None
  return cls(**kwargs)


__all__ = [
  "MujocoReacherHostEnv",
  "BottleCap",
  "BottleCapParams",
  "BottleCapState",
  "Finger",
  "FingerParams",
  "FingerState",
  "Pendulum",
  "PendulumParams",
  "PendulumState",
  "PrimitiveActions",
  "Reacher",
  "ReacherParams",
  "ReacherState",
  "bottle_cap_mjcf",
  "finger_mjcf",
  "make_env",
  "reacher_mjcf",
  "reacher_primitive_env",
  "reacher_primitives",
  "registered_envs",
]
