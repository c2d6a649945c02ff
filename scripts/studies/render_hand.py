"""Rendered frames of the learned behaviour of the two hand tasks: a PNG strip and a GIF.

Tasks: ``finger`` (the PAM-driven Shadow hand finger reaching θ_a = 1.5, θ_b = 1.0 rad,
thesis §4.3.3, `envs_mjx.Finger`) and ``cap`` (two PAM fingers unscrewing a bottle cap,
§5.3.1, `envs_mjx.BottleCap`).

What is shown. A policy is rolled out for J env steps (default the env's horizon, 50) by
the MJX env under `jax.jit`, exactly as `dpp_jax.train`'s greedy test rollout does it
(`env.reset`, then per step `operators.greedy_action(learner.preferences(...))` and
`env.step`), and the env state after every step is kept. The policy is the greedy policy
of a learner state restored from a `dpp_jax.checkpoint.Checkpointer` directory
(``--checkpoint``, e.g. one written by ``dpp-train --env finger --checkpoint-dir ...``),
or of a short learning run made here (``--train-iterations K``, default 16 on the finger
and 5 on the cap: LUDPP with P_NNS = 10 on the finger as ``scripts/studies/finger_study.py
--small``, KDPP with a 256-entry dictionary on the cap; ``--save-checkpoint DIR`` keeps
it), or uniformly random actions (``--policy random``).

One frame per env step, not per physics substep: frame t shows the physics state after
t actions (t = 0 the start state; one action is 0.25 s of simulated time), so the video
at its default 4 frames/s runs in real time. The joint angles (and the cap angle) of the
env state are copied into the qpos of a `mujoco.MjData` (qvel too), `mj_forward`
places the bodies and MuJoCo renders them. Nothing is interpolated or re-simulated: the
frames are the MJX states themselves (finer frames would need the forces of every
substep, which `BottleCap.simulate` does not return; re-simulating in MuJoCo C would
show C's trajectory, not MJX's).

The render model is a copy of the env's MJCF (`finger_mjcf`, `bottle_cap_mjcf`) built
with `mujoco.MjSpec`, with render-only additions that do not change the joints or the
kinematics: a light, a gradient sky, a bigger offscreen buffer when asked for, a palm
block under the finger's knuckle, a bottle neck under the cap and a white stripe on the
cap's top so that its rotation shows. The finger's target pose is drawn as a translucent
green ghost; the cap task's touch zones (blue boxes on the fingertip pads) turn yellow with
their touch value T = tanh(f / 1 N).

Rendering is headless through `mujoco.Renderer`; the OpenGL backend is MuJoCo's
``MUJOCO_GL``: ``--gl egl`` (GPU machines, or Mesa's EGL), ``osmesa`` (software; Debian:
``apt-get install -y libosmesa6``) or ``glfw`` (needs a display). The default is the
environment's MUJOCO_GL, else osmesa. It must be chosen before mujoco is imported, so
this script imports `envs_mjx` (which imports mujoco) only after `select_gl`; if the
backend cannot start it exits with status 2 and says why.

The work is `scripts.studies.render` (policies, the rollout, the render model, frames and
files); this script parses the flags, picks the policy and prints.

Outputs in --out (default docs/results/hand/render): ``<task>_strip.png`` (--strip-frames
frames side by side, each labelled with time, step and the joint or cap angles),
``<task>.gif`` (Pillow; or ``<task>.mp4`` with --video mp4 when imageio and its ffmpeg
plugin are installed) and ``<task>_episode.json`` (where the policy came from, actions,
rewards, angles per step, timings).

  MUJOCO_GL=osmesa python -m scripts.studies.render_hand --task finger      # CPU: ~60 s, most of it learning
  MUJOCO_GL=osmesa python -m scripts.studies.render_hand --task cap         # CPU: ~80 s
  MUJOCO_GL=egl python -m scripts.studies.render_hand --task finger --checkpoint runs/finger_ck --run 0
  python -m scripts.studies.render_hand --check-gl                   # only test the GL backend
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from dpp_jax.xla_flags import configure_cpu

configure_cpu()

from dpp_jax import checkpoint as ckpt  # noqa: E402

TASKS = ("finger", "cap")  # scripts.studies.hand_tasks.TASKS (not imported here: it imports mujoco)
GL_BACKENDS = ("egl", "osmesa", "glfw")
OUT = os.path.join("docs", "results", "hand", "render")
# (iterations, rollouts) of the in-script run: finger as finger_study.py's repetition 0,
# whose greedy test succeeds from iteration 14 on; cap: the thesis's 10 rollouts.
QUICK_RUN = {"finger": (16, 5), "cap": (5, 10)}
APT_HINT = (
  "Debian/Ubuntu: apt-get install -y libosmesa6 for osmesa; egl needs libegl1 with libegl-mesa0 (software) or "
  "the NVIDIA driver")


class GLError(RuntimeError):
  """The --gl backend cannot be used (the message says which and why)."""


def select_gl(backend: str | None) -> str:
  """Sets MUJOCO_GL (and PYOPENGL_PLATFORM) for `backend`; returns the backend used.

  `backend` None means the environment's MUJOCO_GL, else ``osmesa``. Must run before
  mujoco is imported (MuJoCo reads MUJOCO_GL at its import, and importing envs_mjx
  imports it); if it already was, the backend it chose must be this one.

  Raises:
    GLError: unknown backend, or mujoco already imported with another one.
  """
  backend = (backend or os.environ.get("MUJOCO_GL") or "osmesa").lower().strip()
  if backend not in GL_BACKENDS:
    raise GLError(f"unknown GL backend {backend!r}; use one of {', '.join(GL_BACKENDS)}")
  if "mujoco" in sys.modules:
    current = os.environ.get("MUJOCO_GL", "").lower().strip() or "glfw"
    if current != backend:
      raise GLError(f"mujoco was imported with MUJOCO_GL={current!r} before --gl {backend} could take "
                    "effect; run this script in a fresh process")
    return backend
  os.environ["MUJOCO_GL"] = backend
  if backend in ("egl", "osmesa"):
    os.environ["PYOPENGL_PLATFORM"] = backend
  else:
    os.environ.pop("PYOPENGL_PLATFORM", None)
  return backend


def import_render(backend: str):
  """scripts.studies.render, imported after `select_gl`; checks that the backend renders.

  Raises:
    GLError: mujoco cannot import its GL backend (mujoco 4.0.1 with MUJOCO_GL=osmesa and
      no libOSMesa: PyOpenGL raises AttributeError), or `scripts.studies.render.check_gl` fails.
  """
  try:
    from scripts.studies import render
  except Exception as e:  # noqa: BLE001 -- the GL stacks raise ImportError, AttributeError, RuntimeError...
    raise GLError(f"MUJOCO_GL={backend} cannot render: {type(e).__name__}: {e}. {APT_HINT}") from e
  try:
    render.check_gl(backend)
  except render.GLUnavailable as e:
    raise GLError(f"{e}. {APT_HINT}") from e
  return render


def build_parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--task", choices=TASKS, help="finger (§4.3.3) or cap (§5.3.1)")
  p.add_argument("--checkpoint", help="a dpp_jax.checkpoint directory of a run on this task's env "
                 "(read only: a run may still be saving into it)")
  p.add_argument("--step", type=int, help="checkpoint step (default: the newest)")
  p.add_argument("--run", type=int, default=0, help="run of a batched (sweep) checkpoint (default 0)")
  p.add_argument("--train-iterations", type=int,
                 help="without --checkpoint: learn this many iterations here first (default: finger 16, cap 5; "
                 "0: the untrained learner)")
  p.add_argument("--rollouts", type=int,
                 help="exploration rollouts per iteration (default: the thesis's, finger 5, cap 10)")
  p.add_argument("--capacity", type=int, help="LUDPP active-set capacity (finger, default 2500) or KDPP "
                 "dictionary capacity (cap, default 256)")
  p.add_argument("--nearest", type=int, default=10, help="finger: LUDPP's P_NNS (default 10)")
  p.add_argument("--save-checkpoint", help="save the in-script run here (a Checkpointer directory)")
  p.add_argument("--policy", choices=["greedy", "random"], default="greedy",
                 help="greedy (the learned policy) or uniformly random actions (no learning)")
  p.add_argument("--seed", type=int, default=0, help="learning run's seed; the random policy's key")
  p.add_argument("--steps", type=int, help="rollout length J (default: the env's horizon, 50)")
  p.add_argument("--width", type=int, default=480)
  p.add_argument("--height", type=int, default=360)
  p.add_argument("--strip-frames", type=int, default=8, help="frames in the PNG strip (default 8)")
  p.add_argument("--video", choices=["gif", "mp4", "none"], default="gif",
                 help="gif (Pillow, default), mp4 (needs imageio + imageio-ffmpeg, else a GIF) or none")
  p.add_argument("--fps", type=float, help="video frames per second (default: real time, 1 / 0.25 s)")
  p.add_argument("--out", default=OUT, help=f"output directory (default {OUT})")
  p.add_argument("--gl", choices=GL_BACKENDS, help="OpenGL backend (default: $MUJOCO_GL, else osmesa)")
  p.add_argument("--check-gl", action="store_true", help="only check that the GL backend renders; exit 0 or 2")
  return p


def check_args(args) -> None:
  """Raises ValueError on values out of range; fills in the per-task defaults."""
  if not args.check_gl and args.task is None:
    raise ValueError("--task is required")
  for name in ("width", "height", "strip_frames", "nearest"):
    if getattr(args, name) < 1:
      raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
  for name in ("steps", "capacity", "fps", "rollouts"):
    value = getattr(args, name)
    if value is not None and not value > 0:
      raise ValueError(f"--{name} must be > 0, got {value}")
  if args.train_iterations is not None and args.train_iterations < 0:
    raise ValueError(f"--train-iterations must be >= 0, got {args.train_iterations}")
  if args.task is not None:
    iterations, rollouts = QUICK_RUN[args.task]
    args.train_iterations = iterations if args.train_iterations is None else args.train_iterations
    args.rollouts = rollouts if args.rollouts is None else args.rollouts


def print_progress(p):
  m = p.chunk_metrics
  print(f"  iteration {p.iteration}/{p.total}: test reward {float(m['test_reward'][-1]):.4g}, "
        f"success {bool(m['success'][-1])} ({p.elapsed:.0f} s)", flush=True)


def get_policy(render, args):
  """(env, RenderPolicy) from the flags: a checkpoint, a quick run, the untrained or a random policy."""
  if args.checkpoint and args.policy == "greedy":
    return render.checkpoint_policy(args.task, args.checkpoint, step=args.step, run=args.run)
  from scripts.studies.hand_tasks import task_env

  env = task_env(args.task)
  if args.policy == "random":
    return env, render.random_policy(args.seed)
  options = dict(capacity=args.capacity, nearest=args.nearest, rollouts=args.rollouts)
  if args.train_iterations == 0:
    return env, render.untrained_policy(args.task, env, seed=args.seed, **options)
  print(f"render_hand: learning {args.train_iterations} iteration(s) on {args.task} "
        f"({args.rollouts} rollouts × {env.spec.horizon} steps each)", flush=True)
  return env, render.train_quick(args.task, env, iterations=args.train_iterations, seed=args.seed,
                                 save_dir=args.save_checkpoint, source="scripts/studies/render_hand.py",
                                 progress=print_progress, **options)


def run(render, args) -> dict:
  """Gets the policy, then `scripts.studies.render.render_episode`; prints and returns the summary."""
  t0 = time.perf_counter()
  env, policy = get_policy(render, args)
  summary = render.render_episode(args.task, env, policy, out=args.out, steps=args.steps, seed=args.seed,
                                  width=args.width, height=args.height, strip_frames=args.strip_frames,
                                  video=args.video, fps=args.fps, policy_seconds=time.perf_counter() - t0)
  if args.video == "mp4" and not summary["written"][1].endswith(".mp4"):
    print("render_hand: imageio / imageio-ffmpeg not installed: writing a GIF instead of the mp4", file=sys.stderr)
  ep, seconds = summary["episode"], summary["seconds"]
  print(f"render_hand: {args.task}: {policy.kind} policy ({policy.info.get('source')}), {summary['steps']} steps, "
        f"test reward ({ep['test_metric']}) {ep['test_reward']:.4g}, success {ep['success']}; "
        f"{seconds['total']:.1f} s (policy {seconds['policy']:.1f}, rollout "
        f"{seconds['rollout']:.1f}, render {seconds['render']:.1f})", flush=True)
  print("render_hand: wrote " + ", ".join(summary["written"]), flush=True)
  return summary


def main(argv=None) -> int:
  args = build_parser().parse_args(argv)
  try:
    check_args(args)
    backend = select_gl(args.gl)
    render = import_render(backend)
  except (ValueError, GLError) as e:
    print(f"render_hand: error: {e}", file=sys.stderr)
    return 2
  if args.check_gl:
    print(f"render_hand: MUJOCO_GL={backend} renders", flush=True)
    return 0
  try:
    run(render, args)
  except (ValueError, RuntimeError, FileNotFoundError, ckpt.CheckpointError) as e:
    print(f"render_hand: error: {e}", file=sys.stderr)
    return 2
  return 0


if __name__ == "__main__":
  sys.exit(main())
