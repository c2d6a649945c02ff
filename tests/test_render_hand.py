"""Headless frames of the finger and bottle-cap tasks: scripts/studies/render_hand.py end to end and
`scripts.studies.render` (the render model, the policy restored from a checkpoint).

MuJoCo picks its OpenGL backend from MUJOCO_GL when it is first imported, and this test
process may import mujoco (other test modules do) before any choice could be made here,
so the script runs in subprocesses with MUJOCO_GL set: the environment's value if set,
else the first of osmesa (the script's default; Debian: ``apt-get install -y libosmesa6``)
and egl that renders. If none does, the rendering tests skip with the script's reason.
Each run is tiny (64×48 frames, 3 steps, no learning) and checks that the files exist
and show the model.
"""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MODULE = "scripts.studies.render_hand"  # run as python -m MODULE from ROOT
BACKENDS = [os.environ["MUJOCO_GL"]] if os.environ.get("MUJOCO_GL") else ["osmesa", "egl"]
TINY = ("--width", "64", "--height", "48", "--steps", "3", "--strip-frames", "3")


def run_script(backend, *args, timeout=180):
  env = dict(os.environ, MUJOCO_GL=backend)
  env.pop("PYOPENGL_PLATFORM", None)  # the script sets it for the backend
  return subprocess.run([sys.executable, "-m", MODULE, *args], capture_output=True, text=True, env=env, timeout=timeout,
                        cwd=ROOT)


def import_render():
  """scripts.studies.render (it imports mujoco: skips where mujoco does not import with this
  process's MUJOCO_GL)."""
  try:
    from scripts.studies import render
  except Exception as e:  # noqa: BLE001 -- MUJOCO_GL=osmesa without libOSMesa: AttributeError from PyOpenGL
    pytest.skip(f"mujoco does not import with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}: {type(e).__name__}: {e}")
  return render


@pytest.fixture(scope="module")
def gl():
  """The first backend of BACKENDS that renders; skips the test if none does."""
  reasons = []
  for backend in BACKENDS:
    proc = run_script(backend, "--check-gl", timeout=120)
    if proc.returncode == 0:
      return backend
    reasons.append((proc.stderr.strip().splitlines() or [f"MUJOCO_GL={backend}: exit {proc.returncode}"])[-1])
  pytest.skip("no OpenGL backend renders: " + " | ".join(reasons))


def assert_shows_the_model(image: np.ndarray):
  """Not one colour, and reddish pixels (finger skin, cap) on the bluish sky."""
  rgb = np.asarray(image, np.float64)[..., :3]
  assert rgb.std() > 5.0, rgb.std()
  reddish = (rgb[..., 0] - rgb[..., 2]) > 30
  assert reddish.mean() > 0.01, reddish.mean()


def gif_frames(path):
  from PIL import Image, ImageSequence

  with Image.open(path) as im:
    return [np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(im)]


def check_outputs(out, task, steps=3):
  from PIL import Image

  strip = np.asarray(Image.open(out / f"{task}_strip.png").convert("RGB"))
  assert strip.shape[0] > 48 and strip.shape[1] >= 3 * 64, strip.shape  # 3 labelled tiles
  assert_shows_the_model(strip)
  frames = gif_frames(out / f"{task}.gif")
  assert len(frames) == steps + 1
  for frame in frames:
    assert_shows_the_model(frame)
  summary = json.loads((out / f"{task}_episode.json").read_text())
  assert len(summary["episode"]["actions"]) == steps and len(summary["episode"]["qpos"]) == steps + 1
  return summary


def save_untrained_checkpoint(directory, runs=2):
  """A batched step-0 checkpoint of LUDPP on the finger (no learning: θ = 0)."""
  import envs_mjx
  from dpp_jax import checkpoint as ckpt
  from dpp_jax import features
  from dpp_jax.hparams import HParams
  from dpp_jax.learners.ludpp import ludpp
  from dpp_jax.sweep import make_sweep
  from dpp_jax.train import TrainConfig, make_trainer

  env = envs_mjx.make_env("finger")
  learner = ludpp(env.spec, grid=features.default_grid(env.spec, per_state_dim=3), num_nearest=2, capacity=16)
  config = TrainConfig(iterations=1, rollouts=1, steps=3)
  sweep = make_sweep(HParams(eta=1e-4, sigma=0.01), seeds=range(runs))
  state = jax.vmap(make_trainer(env, learner, config).init)(sweep.keys, sweep.hparams)
  meta = ckpt.run_meta(env.spec, learner, config, sweep.host_hparams, seeds=sweep.seeds.tolist())
  with ckpt.Checkpointer(directory) as checkpointer:
    checkpointer.save(0, state, {}, meta)


def test_render_model_keeps_the_env_kinematics():
  render = import_render()
  import mujoco

  from scripts.studies.hand_tasks import TASKS, task_env

  rng = np.random.default_rng(0)
  for task in TASKS:
    env = task_env(task)
    m_env, m_render = env.mj_model, render.render_model(task, env)
    d_env, d_render = mujoco.MjData(m_env), mujoco.MjData(m_render)
    d_env.qpos[:] = d_render.qpos[:] = rng.uniform(0.0, 0.3, m_env.nq)
    mujoco.mj_forward(m_env, d_env)
    mujoco.mj_forward(m_render, d_render)
    np.testing.assert_allclose(d_render.xpos, d_env.xpos, atol=1e-12)
    np.testing.assert_allclose(d_render.xquat, d_env.xquat, atol=1e-12)
    assert m_render.nbody == m_env.nbody and m_render.nsite == m_env.nsite


def test_checkpoint_policy_picks_a_run_of_its_task(tmp_path):
  """No GL: `scripts.studies.render.checkpoint_policy` restores run 1 of a batched finger
  checkpoint (through `dpp_jax.checkpoint.restore_policy`) and refuses the other task."""
  render = import_render()
  ck = tmp_path / "ck"
  save_untrained_checkpoint(ck)
  env, policy = render.checkpoint_policy("finger", str(ck), run=1)
  assert env.spec.name == "finger" and policy.kind == "greedy"
  assert (policy.info["run"], policy.info["runs"], policy.info["step"], policy.info["algo"]) == (1, 2, 0, "ludpp")
  np.testing.assert_allclose(policy.hparams.eta, 1e-4)
  with pytest.raises(ValueError, match="not of --task cap"):
    render.checkpoint_policy("cap", str(ck))
  with pytest.raises(ValueError, match="run 2 is out of range"):
    render.checkpoint_policy("finger", str(ck), run=2)


@pytest.mark.slow  # a MuJoCo render subprocess that compiles an MJX hand
def test_cap_random_policy_renders(gl, tmp_path):
  proc = run_script(gl, "--task", "cap", "--policy", "random", *TINY, "--out", str(tmp_path))
  assert proc.returncode == 0, proc.stderr[-3000:]
  summary = check_outputs(tmp_path, "cap")
  assert summary["policy"] == "random" and summary["env"] == "bottle_cap"


@pytest.mark.slow  # a MuJoCo render subprocess that compiles an MJX hand
def test_finger_greedy_policy_from_a_batched_checkpoint_renders(gl, tmp_path):
  ck = tmp_path / "ck"
  save_untrained_checkpoint(ck)
  out = tmp_path / "out"
  proc = run_script(gl, "--task", "finger", "--checkpoint", str(ck), "--run", "1", *TINY, "--out", str(out))
  assert proc.returncode == 0, proc.stderr[-3000:]
  summary = check_outputs(out, "finger")
  assert summary["source"]["source"] == "checkpoint" and summary["source"]["runs"] == 2
  assert summary["source"]["run"] == 1 and summary["source"]["algo"] == "ludpp"
  assert summary["episode"]["actions"] == [0, 0, 0]  # θ = 0: all preferences tie, argmax takes action 0
  # The same checkpoint does not pass for the other task.
  wrong = run_script(gl, "--task", "cap", "--checkpoint", str(ck), *TINY, "--out", str(out))
  assert wrong.returncode == 2 and "not of --task cap" in wrong.stderr
