"""Writes tests/data/bottle_cap_default_rollout.npz: the cap env's default rollout before
the decision period and reward scale became construction arguments, for
tests/test_bottle_cap.py::test_defaults_match_the_recorded_rollout.

It was run with the library as of commit e782bfb (the cap's step fixed at 0.25 s of valve
action, r = Δφ in rad), at the tests' XLA optimisation level (-O1, tests/conftest.py):

  git archive e782bfb dpp_jax envs_mjx tests | tar -x -C /tmp/cap0
  PYTHONPATH=/tmp/cap0 TESTS_DIR=/tmp/cap0/tests python tests/data/make_bottle_cap_default_rollout.py OUT.npz

B = 8 envs × T = 6 steps of `BottleCap()` with `default_params()` from `reset`, the
actions of test_bottle_cap.py's ``_actions`` (rebuilt here): every state field, the
rewards and the observations, float32.
"""

import os
import sys

os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=1").strip()
sys.path.insert(0, os.environ.get("TESTS_DIR", os.path.join(os.path.dirname(__file__), "..")))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import env_rollouts  # noqa: E402
from dpp_jax.xla_flags import configure_cpu  # noqa: E402
from envs_mjx import BottleCap  # noqa: E402
from envs_mjx import bottle_cap as bc  # noqa: E402

configure_cpu()
B, T = 8, 6


def actions():
  o = bc.option
  press = bc.encode_action(o("pip", 1, -1), o("pip", 1, -1))
  unscrew = bc.encode_action(o("abduction", 1, -1), o("abduction", 1, -1))
  tighten = bc.encode_action(o("abduction", -1, 1), o("abduction", -1, 1))
  hold = bc.HOLD_ACTION
  rows = np.full((B, T), hold, np.int32)
  rows[0] = [press, unscrew, unscrew, hold, hold, hold]
  rows[1] = [press, tighten, tighten, hold, hold, hold]
  rows[2] = [unscrew] * T
  rows[3:] = np.random.default_rng(0).integers(0, bc.NUM_ACTIONS, (B - 3, T))
  rows[4, 0] = -1
  rows[5, 0] = 10**6
  return jnp.asarray(rows)


def main(out):
  env = BottleCap()
  params = env.default_params()
  state = env_rollouts.broadcast_batch(env.reset(params, jax.random.key(0)), B)
  states, rewards, obs = jax.tree.map(np.asarray, env_rollouts.batched_rollouts(env)(params, state, actions()))
  np.savez(out, rewards=rewards, obs=obs, **{f"state_{k}": v for k, v in states._asdict().items()})


if __name__ == "__main__":
  main(sys.argv[1])
