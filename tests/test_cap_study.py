"""KDPP on the bottle cap (thesis §5.3.1, Figs. 5.10–5.11): scripts/studies/cap_study.py --small end
to end, and its saved policies restored by the library.

One module-scoped run of the script's ``main([--small, --out tmp])`` (both variants, 2
reps × 2 iterations × 2 rollouts × 8 steps; ~70 s on this 2-core CPU, almost all of it
tracing and compiling the two MJX programs), then checks of what it wrote: the JSON rows
and their curve shapes, the dictionary sizes, the figures, and the saved policies restored
through `dpp_jax.checkpoint.restore_policy` with `scripts.studies.hand_tasks.env_from_meta` (the
recipe of the script's docstring) and rolled out by `scripts.studies.cap.greedy_rollout`.
The t-SNE step needs scikit-learn (the ``test`` extra has it); without it the run skips
the map and so do its checks.
"""

import importlib.util
import json
import math
import os
import runpy

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpp_jax.checkpoint import restore_policy
from scripts.studies.cap import greedy_rollout
from scripts.studies.hand_tasks import env_from_meta

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MODULE = "scripts.studies.cap_study"  # run as python -m MODULE from ROOT
HAVE_SKLEARN = importlib.util.find_spec("sklearn") is not None
# The study script on the MJX cap (~220 s, most of it compiling the cap); the env itself is
# tested in the quick tier (tests/test_bottle_cap.py, tests/test_reacher.py).
pytestmark = pytest.mark.slow
REPS, ITERATIONS, ROLLOUTS, STEPS = 2, 2, 2, 8  # the script's --small sizes


@pytest.fixture(scope="module")
def study():
  """The script's namespace (its `main` and `parse_args`), run as a module, not as __main__."""
  return runpy.run_module(MODULE, run_name="cap_study")


@pytest.fixture(scope="module")
def small_run(study, tmp_path_factory):
  """(output dir, returned summary, JSON as written) of one --small run."""
  out = tmp_path_factory.mktemp("cap")
  # The touch variant only: the no-touch one is the same code on a 24-D env, another ~90 s
  # of MJX tracing and compilation (its env and meta: test_no_touch_meta_rebuilds_the_24_d_env).
  argv = ["--small", "--variants", "touch", "--out", str(out)] + ([] if HAVE_SKLEARN else ["--tsne-points", "0"])
  # Module-scoped fixtures run outside conftest's per-test strict promotion: enter it here.
  with jax.numpy_dtype_promotion("strict"), jax.numpy_rank_promotion("raise"):
    summary = study["main"](argv)
  return out, summary, json.loads((out / "cap_study.json").read_text())


def test_small_run_writes_one_row_per_variant_with_curves_of_length_T(small_run):
  out, summary, written = small_run
  assert [r["variant"] for r in written["rows"]] == ["touch"]
  assert [r["obs_size"] for r in written["rows"]] == [32]
  for row in written["rows"]:
    assert (row["reps"], row["iterations"], row["rollouts"], row["steps"]) == (REPS, ITERATIONS, ROLLOUTS, STEPS)
    assert row["capacity"] == ITERATIONS * ROLLOUTS * STEPS  # default: T·I·J, never full
    for name in ("test_reward", "rotation_deg", "dictionary_size", "bellman_error", "explore_reward"):
      curve = row["curves"][name]
      assert len(curve["mean"]) == len(curve["std"]) == ITERATIONS, name
      assert np.shape(curve["per_rep"]) == (REPS, ITERATIONS), name
      assert np.all(np.isfinite(curve["per_rep"])), name
    assert np.shape(row["curves"]["success"]["per_rep"]) == (REPS, ITERATIONS)
    assert row["compile_s"] > 0 and row["run_s"] > 0 and row["fit_replay"]["run_s"] >= 0
    assert not row["nan"]
    # rotation (°) is the test reward (rad, reward_scale 1) in degrees
    np.testing.assert_allclose(row["curves"]["rotation_deg"]["per_rep"],
                               np.degrees(row["curves"]["test_reward"]["per_rep"]), rtol=1e-6, atol=1e-9)
    assert row["hparams"]["sigma"] == pytest.approx(0.1) and row["hparams"]["tol"] == pytest.approx(0.05)
  for name in ("fig5_10_learning.png", "fig5_10_dictionary.png"):
    assert (out / name).stat().st_size > 1000, name
  assert written["rows"][0]["final_rotation_deg"] == summary["rows"][0]["final_rotation_deg"]


def test_dictionary_grows_within_capacity_and_the_replay_repeats_it(small_run):
  _, _, written = small_run
  for row in written["rows"]:
    sizes = np.asarray(row["curves"]["dictionary_size"]["per_rep"])
    assert np.all(np.diff(sizes, axis=1) >= 0) and row["dictionary_non_decreasing"]
    assert sizes.min() >= 1 and sizes.max() <= row["capacity"]
    assert row["fit_replay"]["matches_run_dictionary"], (row["fit_replay"]["dictionary_size"], sizes[0])


@pytest.mark.skipif(not HAVE_SKLEARN, reason="the t-SNE map needs scikit-learn (the test extra)")
def test_tsne_map_of_the_touch_states(small_run):
  out, _, written = small_run
  tsne = written["tsne"]
  assert tsne["variant"] == "touch"
  assert (out / "fig5_11_tsne.png").stat().st_size > 1000
  assert tsne["samples"] == ITERATIONS * ROLLOUTS * STEPS  # every sample fits under --tsne-points 60
  assert tsne["points"] == tsne["samples"] + ITERATIONS * (STEPS + 1)
  assert all(math.isfinite(v) for v in tsne["value_range"])
  # The replayed iteration-k policies: one greedy test rotation per iteration (equal to the
  # run's up to argmax ties flipped by float rounding; the full run reports the difference).
  assert len(tsne["replay_test_rotation_deg"]) == ITERATIONS
  assert np.all(np.isfinite(tsne["replay_test_rotation_deg"]))
  assert len(tsne["final_policy"]["rotation_deg"]) == STEPS + 1


def test_no_touch_meta_rebuilds_the_24_d_env(study):
  env, params = env_from_meta({"env": {"name": "bottle_cap"}, "extra": dict(variant="notouch", touch=False,
                                                                          reward_scale=2.0, touch_scale=1.0)})
  assert not env.touch and env.spec.obs_size == 24 and float(params.reward_scale) == 2.0
  env, _ = env_from_meta({"env": {"name": "bottle_cap"}, "extra": dict(variant="touch", touch=True)})
  assert env.touch and env.spec.obs_size == 32


@pytest.mark.parametrize("variant, obs_size", [("touch", 32)])
def test_saved_policy_restores_with_its_metrics(small_run, variant, obs_size):
  out, _, written = small_run
  row = next(r for r in written["rows"] if r["variant"] == variant)
  policy = restore_policy(str(out / f"policy_{variant}"), env_from_meta)
  assert policy.restored.step == policy.step == ITERATIONS and policy.env.spec.obs_size == obs_size
  assert policy.env.touch == (variant == "touch") and policy.meta["extra"]["variant"] == variant
  assert float(policy.env_params.reward_scale) == row["reward_scale"] == 1.0
  np.testing.assert_allclose(policy.restored.metrics["test_reward"], row["curves"]["test_reward"]["per_rep"][0],
                             rtol=1e-6)
  obs = policy.env.observe(policy.env_params, policy.env.reset(policy.env_params, jax.random.PRNGKey(0)))
  psi = policy.learner.preferences(policy.learner_state, policy.hparams, obs)
  assert psi.shape == (625,) and bool(jnp.all(jnp.isfinite(psi)))
  assert int(policy.learner_state.dictionary.size) == row["curves"]["dictionary_size"]["per_rep"][0][-1]
  if variant == "touch":  # one short MJX rollout (compiling one costs ~20 s here)
    traj = greedy_rollout(policy, steps=3)
    assert traj["obs"].shape == (4, obs_size) and traj["action"].shape == (3,)
    np.testing.assert_allclose(traj["rotation_deg"][-1], np.degrees(traj["reward"].sum()), rtol=1e-6, atol=1e-9)


def test_bad_variant_is_refused_before_anything_compiles(study):
  with pytest.raises(SystemExit):
    study["main"](["--variants", "touch,thumb"])
