"""The two PAM hand tasks as the studies, the renderer and saved policies name them.

Tasks: ``finger`` (`envs_mjx.Finger`, thesis §4.3.3) and ``cap`` (`envs_mjx.BottleCap`,
§5.3.1, with touch, 32-D, or without, 24-D: `CAP_VARIANTS`).

  task_env(task, touch)          the task's env with its default constants
  cap_params(env, r, t)          the cap's params with reward_scale r and touch_scale t
  task_of(env_name)              "finger" / "cap" / None for an `EnvSpec.name`
  env_from_meta(meta)            (env, params) of a saved run (`dpp_jax.checkpoint.restore_policy`)
"""

from __future__ import annotations

import jax.numpy as jnp

from envs_mjx.bottle_cap import BottleCap
from envs_mjx.finger import Finger

TASKS = ("finger", "cap")
CAP_VARIANTS = {"touch": True, "notouch": False}  # the cap study's variants: touch observed or not


def task_env(task: str, touch: bool = True):
  """The task's env with its defaults (``BottleCap(touch=...)`` for the cap)."""
  if task == "finger":
    return Finger()
  if task == "cap":
    return BottleCap(touch=touch)
  raise ValueError(f"unknown hand task {task!r}; use one of {', '.join(TASKS)}")


def cap_params(env, reward_scale: float, touch_scale: float):
  """The cap env's default params with r = reward_scale·Δφ and T = tanh(f / touch_scale)."""
  params = env.default_params()
  dtype = params.reward_scale.dtype
  return params._replace(reward_scale=jnp.asarray(reward_scale, dtype), touch_scale=jnp.asarray(touch_scale, dtype))


def task_of(env_name: str) -> str | None:
  """The hand task of an env spec's name (``finger``, ``bottle_cap``, ``bottle_cap-notouch``),
  None for another env."""
  if env_name == "finger":
    return "finger"
  if env_name.startswith("bottle_cap"):
    return "cap"
  return None


def env_from_meta(meta: dict):
  """(env, params) of a saved run of a hand task, from its `dpp_jax.checkpoint.run_meta`.

  The cap's touch variant is the meta's ``extra["touch"]`` where saved (the cap study),
  else the spec's name; its reward and touch scales are the extras' where saved, else
  the defaults.

  Raises:
    ValueError: the run is not of a hand task.
  """
  name = meta["env"]["name"]
  task = task_of(name)
  if task is None:
    raise ValueError(f"env {name!r} is not a hand task ({', '.join(TASKS)})")
  if task == "finger":
    env = task_env("finger")
    return env, env.default_params()
  extra = meta.get("extra") or {}
  env = task_env("cap", touch=bool(extra.get("touch", name == "bottle_cap")))
  if "reward_scale" in extra or "touch_scale" in extra:
    defaults = env.default_params()
    return env, cap_params(env, extra.get("reward_scale", float(defaults.reward_scale)),
                           extra.get("touch_scale", float(defaults.touch_scale)))
  return env, env.default_params()
