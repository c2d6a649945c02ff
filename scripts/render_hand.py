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
and 5 on the cap: LUDPP with P_NNS = 10 on the finger as ``scripts/finger_study.py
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
this script imports mujoco (and `envs_mjx`, which imports it) only inside functions,
after `select_gl`; if the backend cannot start it exits with status 2 and says why.

Outputs in --out (default docs/results/hand/render): ``<task>_strip.png`` (--strip-frames
frames side by side, each labelled with time, step and the joint or cap angles),
``<task>.gif`` (Pillow; or ``<task>.mp4`` with --video mp4 when imageio and its ffmpeg
plugin are installed) and ``<task>_episode.json`` (where the policy came from, actions,
rewards, angles per step, timings).

  MUJOCO_GL=osmesa python scripts/render_hand.py --task finger      # CPU: ~60 s, most of it learning
  MUJOCO_GL=osmesa python scripts/render_hand.py --task cap         # CPU: ~80 s
  MUJOCO_GL=egl python scripts/render_hand.py --task finger --checkpoint runs/finger_ck --run 0
  python scripts/render_hand.py --check-gl                   # only test the GL backend
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from typing import Any, Callable, NamedTuple

from dpp_jax.xla_flags import configure_cpu

configure_cpu()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from dpp_jax import checkpoint as ckpt  # noqa: E402
from dpp_jax import features, operators  # noqa: E402
from dpp_jax.hparams import HParams  # noqa: E402
from dpp_jax.learners import make_learner  # noqa: E402
from dpp_jax.sweep import make_sweep, select_run  # noqa: E402
from dpp_jax.train import TrainConfig, make_trainer  # noqa: E402

TASKS = ("finger", "cap")
GL_BACKENDS = ("egl", "osmesa", "glfw")
OUT = os.path.join("docs", "results", "hand", "render")
# (iterations, rollouts) of the in-script run: finger as finger_study.py's repetition 0,
# whose greedy test succeeds from iteration 14 on; cap: the thesis's 10 rollouts.
QUICK_RUN = {"finger": (16, 5), "cap": (5, 10)}
APT_HINT = (
  "Debian/Ubuntu: apt-get install -y libosmesa6 for osmesa; egl needs libegl1 with libegl-mesa0 (software) or "
  "the NVIDIA driver")


class GLUnavailable(RuntimeError):
  """The chosen OpenGL backend cannot start (the message says which and why)."""


# --- the OpenGL backend ---------------------------------------------------------------


def select_gl(backend: str | None) -> str:
  """Sets MUJOCO_GL (and PYOPENGL_PLATFORM) for `backend`; returns the backend used.

  `backend` None means the environment's MUJOCO_GL, else ``osmesa``. Must run before
  mujoco is imported; if it already was, the backend it chose must be this one.

  Raises:
    GLUnavailable: unknown backend, or mujoco already imported with another one.
  """
  backend = (backend or os.environ.get("MUJOCO_GL") or "osmesa").lower().strip()
  if backend not in GL_BACKENDS:
    raise GLUnavailable(f"unknown GL backend {backend!r}; use one of {', '.join(GL_BACKENDS)}")
  if "mujoco" in sys.modules:
    current = os.environ.get("MUJOCO_GL", "").lower().strip() or "glfw"
    if current != backend:
      raise GLUnavailable(f"mujoco was imported with MUJOCO_GL={current!r} before --gl {backend} could take "
                          "effect; run this script in a fresh process")
    return backend
  os.environ["MUJOCO_GL"] = backend
  if backend in ("egl", "osmesa"):
    os.environ["PYOPENGL_PLATFORM"] = backend
  else:
    os.environ.pop("PYOPENGL_PLATFORM", None)
  return backend


def check_gl(backend: str) -> None:
  """Imports mujoco and renders one tiny scene off screen.

  Raises:
    GLUnavailable: mujoco cannot import its GL backend, or the context does not start,
      or the frame comes back blank.
  """
  try:
    import mujoco

    model = mujoco.MjModel.from_xml_string(
      '<mujoco><worldbody><light pos="0 0 1"/><geom type="sphere" size="0.1"/></worldbody></mujoco>')
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    with mujoco.Renderer(model, 24, 32) as renderer:
      renderer.update_scene(data)
      pixels = renderer.render()
  except Exception as e:  # noqa: BLE001 -- the GL stacks raise ImportError, AttributeError, RuntimeError...
    raise GLUnavailable(f"MUJOCO_GL={backend} cannot render: {type(e).__name__}: {e}. {APT_HINT}") from e
  if pixels.std() == 0:
    raise GLUnavailable(f"MUJOCO_GL={backend} rendered a blank frame. {APT_HINT}")


# --- envs, cameras and the render model -------------------------------------------------


@dataclasses.dataclass(frozen=True)
class View:
  """A free camera: the point looked at (m), distance (m) and angles (degrees)."""

  lookat: tuple[float, float, float]
  distance: float
  azimuth: float
  elevation: float


VIEWS = {
  # The finger bends in the y–z plane (hinges about x); seen from +x it flexes to the left.
  "finger": View(lookat=(0.0, -0.045, 0.025), distance=0.18, azimuth=180.0, elevation=-12.0),
  # The fingers face each other along x over the cap at the origin; seen from −y and
  # above, so that abduction (along y, what turns the cap) and the cap's top stripe show.
  "cap": View(lookat=(0.0, 0.0, 0.03), distance=0.19, azimuth=90.0, elevation=-50.0),
}


def make_env(task: str, touch: bool = True):
  """The task's env with its defaults (``BottleCap(touch=...)`` for the cap)."""
  import envs_mjx

  if task == "finger":
    return envs_mjx.make_env("finger")
  return envs_mjx.make_env("bottle_cap", touch=touch)


def env_mjcf(task: str, env) -> str:
  """The MJCF the env's MjModel was compiled from."""
  import envs_mjx

  if task == "finger":
    return envs_mjx.finger_mjcf(timestep=env.timestep)
  return envs_mjx.bottle_cap_mjcf(timestep=env.timestep)


def render_model(task: str, env, width: int = 640, height: int = 480):
  """The env's MJCF plus render-only light, sky and props (module docstring), compiled.

  The joints, bodies and their kinematics are the env's; only geoms without collision,
  a light and a texture are added.
  """
  import mujoco

  spec = mujoco.MjSpec.from_string(env_mjcf(task, env))
  spec.visual.global_.offwidth = max(int(width), spec.visual.global_.offwidth)
  spec.visual.global_.offheight = max(int(height), spec.visual.global_.offheight)
  spec.visual.headlight.ambient = [0.3, 0.3, 0.3]
  spec.add_texture(name="render_sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX,
                   builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT, rgb1=[0.97, 0.97, 1.0],
                   rgb2=[0.62, 0.7, 0.8], width=256, height=256)
  spec.worldbody.add_light(name="render_key", pos=[0.25, -0.25, 0.45], dir=[-0.45, 0.45, -0.8],
                           diffuse=[0.6, 0.6, 0.6], specular=[0.2, 0.2, 0.2])
  prop = dict(contype=0, conaffinity=0, group=0)
  if task == "finger":
    spec.worldbody.add_geom(name="render_palm", type=mujoco.mjtGeom.mjGEOM_BOX, pos=[0, 0.004, -0.047],
                            size=[0.011, 0.014, 0.035], rgba=[0.55, 0.55, 0.6, 1], **prop)
  else:
    import envs_mjx.bottle_cap as bc

    r, h = bc.CAP["radius"], bc.CAP["half_height"]
    spec.worldbody.add_geom(name="render_bottle", type=mujoco.mjtGeom.mjGEOM_CYLINDER, pos=[0, 0, -h - 0.03],
                            size=[0.8 * r, 0.03], rgba=[0.45, 0.75, 0.55, 0.6], **prop)
    spec.body("cap").add_geom(name="render_stripe", type=mujoco.mjtGeom.mjGEOM_BOX, pos=[0.45 * r, 0, h],
                              size=[0.45 * r, 0.003, 0.0006], rgba=[1, 1, 1, 1], **prop)
  model = spec.compile()
  if (model.nq, model.nv) != (env.mj_model.nq, env.mj_model.nv):
    raise RuntimeError(f"render model has nq, nv = {model.nq}, {model.nv}; "
                       f"the env's {env.mj_model.nq}, {env.mj_model.nv}")
  return model


# --- policies: a checkpoint, a quick learning run, or random ----------------------------


class Policy(NamedTuple):
  """What picks the actions.

  Attributes:
    kind: ``"greedy"`` or ``"random"``.
    learner: the `Learner` (None for random).
    learner_state: its state (None for random).
    hparams: the run's HParams as arrays (None for random).
    info: JSON-able provenance (checkpoint, step, training metrics, ...).
  """

  kind: str
  learner: Any
  learner_state: Any
  hparams: Any
  info: dict


def quick_learner(task: str, env, *, capacity: int | None, nearest: int, rollouts: int):
  """(learner, HParams) of the in-script run: LUDPP on the finger, KDPP on the cap.

  Finger: the `scripts/finger_study.py --small` setting (3 RBFs per dimension, P_NNS =
  `nearest`, active-set capacity `rollouts`·J·P_NNS by default, thesis §4.2.1's γ, η,
  η_explore, σ). Cap: KDPP with the library's default HParams and a dictionary of
  `capacity` entries (default 256).
  """
  if task == "finger":
    from dpp_jax.learners.ludpp import ludpp

    grid = features.default_grid(env.spec, per_state_dim=3)
    cap = capacity or min(grid.size, rollouts * env.spec.horizon * nearest)
    learner = ludpp(env.spec, grid=grid, num_nearest=nearest, capacity=cap)
    return learner, HParams(eta=1e-4, eta_explore=0.01, gamma=0.95, sigma=0.01)
  from dpp_jax.learners.kdpp import kdpp

  return kdpp(env.spec, capacity=capacity or 256), HParams()


def train_quick(task: str, env, *, iterations: int, rollouts: int, seed: int, capacity: int | None,
                nearest: int, save_dir: str | None = None) -> Policy:
  """Learns for `iterations` iterations of `rollouts` × J samples (one run, `seed`).

  With `save_dir` the final state is saved there as a `Checkpointer` step (so a later
  ``--checkpoint save_dir`` renders the same policy without training).
  """
  learner, hparams = quick_learner(task, env, capacity=capacity, nearest=nearest, rollouts=rollouts)
  config = TrainConfig(iterations=iterations, rollouts=rollouts, steps=env.spec.horizon)
  trainer = make_trainer(env, learner, config)
  sweep = make_sweep(hparams, seeds=[seed])
  key, hp = sweep.keys[0], select_run(sweep.hparams, 0)
  host_hp = select_run(sweep.host_hparams, 0)
  meta = ckpt.run_meta(env.spec, learner, config, host_hp, seed=seed, source="scripts/render_hand.py")
  checkpointer = ckpt.Checkpointer(save_dir, max_to_keep=1) if save_dir else None

  def progress(p):
    m = p.chunk_metrics
    print(f"  iteration {p.iteration}/{p.total}: test reward {float(m['test_reward'][-1]):.4g}, "
          f"success {bool(m['success'][-1])} ({p.elapsed:.0f} s)", flush=True)

  t0 = time.perf_counter()
  try:
    state = jax.jit(trainer.init)(key, hp)
    result = ckpt.train_with_checkpoints(trainer, state, hp, iterations, 1, checkpointer, progress, meta=meta,
                                         on_nan="continue")
  finally:
    if checkpointer is not None:
      checkpointer.close()
  learner_config = dict(meta["learner_config"])
  if "grid" in learner_config:  # 3^12 RBFs: name it rather than list its centres
    learner_config["grid"] = "features.default_grid(spec, per_state_dim=3)"
  info = dict(source="train", algo=learner.name, iterations=iterations, rollouts=rollouts, seed=seed,
              learner_config=learner_config, hparams=meta["hparams"], train_seconds=time.perf_counter() - t0,
              saved_to=save_dir, **curves(result.metrics))
  return Policy("greedy", learner, result.state.learner_state, hp, info)


def curves(metrics: dict) -> dict:
  """The per-iteration test reward, success and (kernel learners) dictionary size, as JSON."""
  names = ("test_reward", "success", "dictionary_size", "active_count")
  return {k: np.asarray(metrics[k]).tolist() for k in names if k in metrics}


def _tuples(x):
  """JSON lists back into the nested tuples of a frozen config."""
  return tuple(_tuples(v) for v in x) if isinstance(x, list) else x


def learner_from_meta(spec, meta: dict):
  """Rebuilds the learner a checkpoint was written with from its saved meta."""
  options = {k: v for k, v in meta["learner_config"].items() if k != "type"}
  if isinstance(options.get("grid"), dict):
    options["grid"] = features.RBFGrid(**{k: _tuples(v) for k, v in options["grid"].items()})
  return make_learner(meta["algo"], spec, **options)


def _runs_in(meta: dict) -> int | None:
  """B of a batched (sweep) checkpoint, None for a single run: η is one number per run."""
  eta = (meta.get("hparams") or {}).get("eta")
  return len(eta) if isinstance(eta, list) else None


def restore_policy(task: str, directory: str, *, step: int | None, run: int) -> tuple[Any, Policy]:
  """(env, greedy Policy) of run `run` of the checkpoint in `directory` (newest step default).

  The env is the task's with default constants (the cap's touch variant follows the
  saved spec's name); the learner, TrainConfig and HParams are rebuilt from the saved
  meta, and `Checkpointer.restore` checks them against it before reading any array.
  The checkpointer is opened ``read_only``: the directory of a run that is still saving
  can be read (its newest finished step) without disturbing the step in progress.

  Raises:
    ValueError: the checkpoint belongs to another task, or `run` is out of range.
    dpp_jax.checkpoint.CheckpointError (and FileNotFoundError): as `Checkpointer.restore`.
  """
  if not os.path.isdir(directory):  # a Checkpointer would create it
    raise FileNotFoundError(f"no checkpoint directory {directory}")
  with ckpt.Checkpointer(directory, max_to_keep=None, read_only=True) as checkpointer:
    saved = checkpointer.read_meta(step)
    name = saved["env"]["name"]
    if (task == "finger") != (name == "finger") or (task == "cap" and not name.startswith("bottle_cap")):
      raise ValueError(f"{directory} holds a run of env {name!r}, not of --task {task}")
    env = make_env(task, touch=(name == "bottle_cap"))
    learner = learner_from_meta(env.spec, saved)
    config = TrainConfig(**saved["train_config"])
    host_hp = HParams(**{f: np.asarray(v, np.float64) for f, v in saved["hparams"].items()})
    meta = ckpt.run_meta(env.spec, learner, config, host_hp, **saved["extra"])
    batch = _runs_in(saved)
    trainer = make_trainer(env, learner, config)
    if batch is None:
      keys, hp = make_sweep(HParams(), seeds=[0]).keys[0], host_hp.as_arrays()
    else:
      if not 0 <= run < batch:
        raise ValueError(f"--run {run} is out of range: the checkpoint holds {batch} runs")
      keys, hp = make_sweep(HParams(), seeds=range(batch)).keys, host_hp.as_arrays()
    target = ckpt.abstract_state(trainer, keys, hp, batched=batch is not None)
    restored = checkpointer.restore(target, meta, step=step)
  state = restored.state if batch is None else select_run(restored.state, run)
  hp = hp if batch is None else select_run(hp, run)
  history = restored.metrics if batch is None else {k: v[run] for k, v in restored.metrics.items()}
  info = dict(source="checkpoint", checkpoint=os.path.abspath(directory), step=restored.step, run=run,
              runs=batch, algo=learner.name, env=name, **curves(history))
  return env, Policy("greedy", learner, state.learner_state, hp, info)


# --- the rollout ------------------------------------------------------------------------


class Episode(NamedTuple):
  """One rollout, on the host.

  Attributes:
    states: the env state pytree with a leading [J + 1] axis (t = 0 the start state).
    actions: [J] int. rewards: [J].
  """

  states: Any
  actions: np.ndarray
  rewards: np.ndarray


def make_action_fn(policy: Policy, num_actions: int) -> Callable:
  """action_fn(args, obs, key) -> int action; args = (learner_state, hparams) or ()."""
  if policy.kind == "random":
    return lambda args, obs, key: jax.random.randint(key, (), 0, num_actions, jnp.int32)
  learner = policy.learner

  def greedy(args, obs, key):
    del key
    learner_state, hparams = args
    return operators.greedy_action(learner.preferences(learner_state, hparams, obs)).astype(jnp.int32)

  return greedy


def record_episode(env, policy: Policy, steps: int, seed: int = 0) -> Episode:
  """Rolls `policy` out for `steps` env steps from `env.reset` (jitted), keeping every state."""
  params = env.default_params()
  action_fn = make_action_fn(policy, env.spec.num_actions)
  args = () if policy.kind == "random" else (policy.learner_state, policy.hparams)

  @jax.jit
  def run(args, key):
    key_reset, key_steps = jax.random.split(key)
    state0 = env.reset(params, key_reset)

    def body(state, key):
      action = action_fn(args, env.observe(params, state), key)
      new, reward = env.step(params, state, action)
      return new, (new, action, reward)

    _, (states, actions, rewards) = jax.lax.scan(body, state0, jax.random.split(key_steps, steps))
    states = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), state0, states)
    return states, actions, rewards

  states, actions, rewards = jax.device_get(run(args, jax.random.PRNGKey(seed)))
  return Episode(jax.tree.map(np.asarray, states), np.asarray(actions), np.asarray(rewards))


def joint_states(task: str, episode: Episode) -> tuple[np.ndarray, np.ndarray]:
  """(qpos, qvel) [J + 1, nq] of the env's MjModel for every recorded state."""
  s = episode.states
  if task == "finger":
    from envs_mjx.finger import QPOS_INDEX

    qpos, qvel = np.zeros_like(s.theta), np.zeros_like(s.theta_dot)
    qpos[:, list(QPOS_INDEX)], qvel[:, list(QPOS_INDEX)] = s.theta, s.theta_dot
    return qpos, qvel
  return (np.concatenate([s.theta, s.cap_angle[:, None]], axis=1),
          np.concatenate([s.theta_dot, s.cap_velocity[:, None]], axis=1))


# --- frames -----------------------------------------------------------------------------


def finger_target_qpos(env) -> np.ndarray:
  """qpos of the finger's target pose (θ_a, θ_b) = params.target."""
  from envs_mjx.finger import QPOS_INDEX

  qpos = np.zeros(2)
  qpos[list(QPOS_INDEX)] = np.asarray(env.default_params().target, np.float64)
  return qpos


def touch_values(env, touch: np.ndarray) -> np.ndarray:
  """T = tanh(f / touch_scale) ∈ [0, 1) of raw zone forces f [..., 2, 4] (N), as the env observes."""
  return np.tanh(np.maximum(np.asarray(touch, np.float64), 0.0) / float(env.default_params().touch_scale))


def touch_colours(model, values: np.ndarray) -> np.ndarray:
  """site_rgba [nsite, 4] with the zones f{f}_{zone} blended blue → yellow by T [2, 4] ∈ [0, 1]."""
  import mujoco
  from envs_mjx.bottle_cap import ZONES

  rgba = model.site_rgba.copy()
  idle, pressed = np.array([0.3, 0.3, 0.9, 0.3]), np.array([1.0, 0.85, 0.0, 0.95])
  for f in range(values.shape[0]):
    for z, zone in enumerate(ZONES):
      i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, f"f{f}_{zone}")
      rgba[i] = idle + float(np.clip(values[f, z], 0, 1)) * (pressed - idle)
  return rgba


def add_ghost(model, qpos: np.ndarray, scene, rgba=(0.2, 0.8, 0.3, 0.3)) -> None:
  """Adds the model's geoms at `qpos` to `scene`, translucent (the target pose)."""
  import mujoco

  data = mujoco.MjData(model)
  data.qpos[:] = qpos
  mujoco.mj_forward(model, data)
  first = scene.ngeom
  option = mujoco.MjvOption()
  mujoco.mjv_addGeoms(model, data, option, mujoco.MjvPerturb(), mujoco.mjtCatBit.mjCAT_DYNAMIC, scene)
  for i in range(first, scene.ngeom):
    scene.geoms[i].rgba[:] = rgba


def render_frames(task: str, env, model, episode: Episode, view: View, width: int, height: int) -> np.ndarray:
  """[J + 1, height, width, 3] uint8 frames of every recorded state."""
  import mujoco

  qpos, qvel = joint_states(task, episode)
  data = mujoco.MjData(model)
  camera = mujoco.MjvCamera()
  camera.type = mujoco.mjtCamera.mjCAMERA_FREE
  camera.lookat[:], camera.distance = view.lookat, view.distance
  camera.azimuth, camera.elevation = view.azimuth, view.elevation
  ghost = finger_target_qpos(env) if task == "finger" else None
  touch = None if task == "finger" else touch_values(env, episode.states.touch)
  frames = np.zeros((qpos.shape[0], height, width, 3), np.uint8)
  with mujoco.Renderer(model, height, width) as renderer:
    for t in range(qpos.shape[0]):
      data.qpos[:], data.qvel[:] = qpos[t], qvel[t]
      mujoco.mj_forward(model, data)
      if touch is not None:
        model.site_rgba[:] = touch_colours(model, touch[t])
      renderer.update_scene(data, camera)
      if ghost is not None:
        add_ghost(model, ghost, renderer.scene)
      frames[t] = renderer.render()
  return frames


def frame_label(task: str, env, episode: Episode, t: int) -> list[str]:
  """Text lines for frame t: time and step, then the joint angles or the cap state."""
  s = jax.tree.map(lambda x: x[t], episode.states)
  lines = [f"t = {t * env.control_period:.2f} s (step {t})"]
  if task == "finger":
    a, b = np.asarray(s.theta, np.float64)
    lines.append(f"θa {a:.2f} θb {b:.2f} rad")
    lines.append("target 1.50, 1.00 (green)" if t == 0 else f"r = {float(episode.rewards[t - 1]):.0f}")
  else:
    phi = math.degrees(float(s.cap_angle - s.start_angle))
    touch = touch_values(env, s.touch).max(axis=1)
    lines.append(f"cap φ = {phi:.1f}° (goal 120°)")
    lines.append(f"touch {touch[0]:.2f} / {touch[1]:.2f}")
  return lines


def _font(size: int):
  """DejaVu Sans (matplotlib's bundled font: it has θ, φ, °) at `size` px, else Pillow's."""
  from PIL import ImageFont

  try:
    from matplotlib import font_manager

    return ImageFont.truetype(font_manager.findfont("DejaVu Sans", fallback_to_default=True), size)
  except (ImportError, OSError):
    try:
      return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: a fixed bitmap font
      return ImageFont.load_default()


def labelled(frame: np.ndarray, lines: list[str], font_size: int):
  """A PIL image: a white text band with `lines` over `frame`."""
  from PIL import Image, ImageDraw

  band = int(1.25 * font_size * len(lines) + 0.5 * font_size)
  image = Image.new("RGB", (frame.shape[1], frame.shape[0] + band), "white")
  image.paste(Image.fromarray(frame), (0, band))
  draw = ImageDraw.Draw(image)
  font = _font(font_size)
  for i, line in enumerate(lines):
    draw.text((0.3 * font_size, 0.25 * font_size + 1.25 * font_size * i), line, fill="black", font=font)
  return image


def strip_indices(num_states: int, count: int) -> list[int]:
  """`count` evenly spaced state indices in [0, num_states), the first and last included."""
  return sorted({int(round(x)) for x in np.linspace(0, num_states - 1, max(1, min(count, num_states)))})


def write_strip(path: str, frames: np.ndarray, labels: list[list[str]], indices: list[int]) -> None:
  """The frames at `indices` side by side, each with its label, as one PNG."""
  from PIL import Image

  font_size = max(8, frames.shape[1] // 20)
  tiles = [labelled(frames[i], labels[i], font_size) for i in indices]
  gap = max(2, frames.shape[2] // 100)
  strip = Image.new("RGB", (sum(t.width for t in tiles) + gap * (len(tiles) - 1), tiles[0].height), "white")
  x = 0
  for tile in tiles:
    strip.paste(tile, (x, 0))
    x += tile.width + gap
  strip.save(path, optimize=True)


def write_mp4(path: str, images: list, fps: float) -> bool:
  """H.264 through imageio's ffmpeg plugin (optional); False if that is not installed."""
  try:
    import imageio.v3 as iio
    import imageio_ffmpeg  # noqa: F401 -- the plugin's ffmpeg binary
  except ImportError:
    return False
  arrays = np.stack([np.asarray(im)[: im.height // 2 * 2, : im.width // 2 * 2] for im in images])  # even sizes
  iio.imwrite(path, arrays, fps=fps, codec="libx264", macro_block_size=1)
  return True


def write_video(stem: str, frames: np.ndarray, labels: list[list[str]], fps: float, kind: str = "gif") -> str:
  """Writes the labelled frames to ``stem.gif`` (Pillow) or ``stem.mp4`` (`kind` mp4).

  mp4 needs imageio and imageio-ffmpeg; without them the GIF is written instead (and
  the script says so). Returns the path written.
  """
  font_size = max(8, frames.shape[1] // 24)
  images = [labelled(f, lab[:2], font_size) for f, lab in zip(frames, labels)]
  if kind == "mp4":
    if write_mp4(stem + ".mp4", images, fps):
      return stem + ".mp4"
    print("render_hand: imageio / imageio-ffmpeg not installed: writing a GIF instead of the mp4", file=sys.stderr)
  palette = [im.convert("P", palette=1, colors=128) for im in images]  # 1 = Image.Palette.ADAPTIVE
  palette[0].save(stem + ".gif", save_all=True, append_images=palette[1:], duration=int(round(1000 / fps)), loop=0,
                  optimize=True)
  return stem + ".gif"


# --- main -------------------------------------------------------------------------------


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


def get_policy(args) -> tuple[Any, Policy]:
  """(env, Policy) from the flags: a checkpoint, a quick run, the untrained or a random policy."""
  if args.checkpoint and args.policy == "greedy":
    return restore_policy(args.task, args.checkpoint, step=args.step, run=args.run)
  env = make_env(args.task)
  if args.policy == "random":
    return env, Policy("random", None, None, None, dict(source="random", seed=args.seed))
  if args.train_iterations == 0:
    learner, hparams = quick_learner(args.task, env, capacity=args.capacity, nearest=args.nearest,
                                     rollouts=args.rollouts)
    sweep = make_sweep(hparams, seeds=[args.seed])
    state = learner.init(jax.random.split(sweep.keys[0])[0], select_run(sweep.hparams, 0))
    info = dict(source="untrained", algo=learner.name)
    return env, Policy("greedy", learner, state, select_run(sweep.hparams, 0), info)
  print(f"render_hand: learning {args.train_iterations} iteration(s) on {args.task} "
        f"({args.rollouts} rollouts × {env.spec.horizon} steps each)", flush=True)
  return env, train_quick(args.task, env, iterations=args.train_iterations, rollouts=args.rollouts, seed=args.seed,
                          capacity=args.capacity, nearest=args.nearest, save_dir=args.save_checkpoint)


def episode_summary(task: str, env, episode: Episode, qpos: np.ndarray) -> dict:
  """Actions, rewards, angles and the env's test metric of the episode, as JSON."""
  spec = env.spec
  metric = float(episode.rewards[-1] if spec.test_metric == "last" else episode.rewards.sum())
  out = dict(actions=episode.actions.tolist(), rewards=episode.rewards.tolist(),
             test_metric=spec.test_metric, test_reward=metric, success=bool(metric > spec.success_threshold),
             qpos=np.round(qpos, 5).tolist())
  if task == "cap":
    out["cap_rotation_deg"] = math.degrees(float(episode.states.cap_angle[-1] - episode.states.start_angle[-1]))
  return out


def run(args) -> dict:
  """Gets the policy, rolls it out, renders and writes the files; returns the summary."""
  t0 = time.perf_counter()
  env, policy = get_policy(args)
  t_policy = time.perf_counter()
  steps = args.steps or env.spec.horizon
  episode = record_episode(env, policy, steps, seed=args.seed)
  t_rollout = time.perf_counter()
  model = render_model(args.task, env, args.width, args.height)
  frames = render_frames(args.task, env, model, episode, VIEWS[args.task], args.width, args.height)
  t_render = time.perf_counter()
  labels = [frame_label(args.task, env, episode, t) for t in range(frames.shape[0])]
  os.makedirs(args.out, exist_ok=True)
  strip = os.path.join(args.out, f"{args.task}_strip.png")
  write_strip(strip, frames, labels, strip_indices(frames.shape[0], args.strip_frames))
  written = [strip]
  if args.video != "none":
    fps = args.fps or 1.0 / env.control_period
    written.append(write_video(os.path.join(args.out, args.task), frames, labels, fps, args.video))
  qpos, _ = joint_states(args.task, episode)
  summary = dict(task=args.task, env=env.spec.name, policy=policy.kind, steps=steps, control_period=env.control_period,
                 width=args.width, height=args.height, gl=os.environ.get("MUJOCO_GL"),
                 view=dataclasses.asdict(VIEWS[args.task]),
                 source=policy.info, episode=episode_summary(args.task, env, episode, qpos),
                 seconds=dict(policy=t_policy - t0, rollout=t_rollout - t_policy, render=t_render - t_rollout,
                              total=time.perf_counter() - t0),
                 files=[os.path.basename(w) for w in written])
  path = os.path.join(args.out, f"{args.task}_episode.json")
  with open(path, "w") as f:
    json.dump(summary, f, indent=1)
  written.append(path)
  ep = summary["episode"]
  print(f"render_hand: {args.task}: {policy.kind} policy ({policy.info.get('source')}), {steps} steps, "
        f"test reward ({ep['test_metric']}) {ep['test_reward']:.4g}, success {ep['success']}; "
        f"{summary['seconds']['total']:.1f} s (policy {summary['seconds']['policy']:.1f}, rollout "
        f"{summary['seconds']['rollout']:.1f}, render {summary['seconds']['render']:.1f})", flush=True)
  print("render_hand: wrote " + ", ".join(written), flush=True)
  return summary


def main(argv=None) -> int:
  args = build_parser().parse_args(argv)
  try:
    check_args(args)
    backend = select_gl(args.gl)
    check_gl(backend)
  except (ValueError, GLUnavailable) as e:
    print(f"render_hand: error: {e}", file=sys.stderr)
    return 2
  if args.check_gl:
    print(f"render_hand: MUJOCO_GL={backend} renders", flush=True)
    return 0
  try:
    run(args)
  except (ValueError, RuntimeError, FileNotFoundError, ckpt.CheckpointError) as e:
    print(f"render_hand: error: {e}", file=sys.stderr)
    return 2
  return 0


if __name__ == "__main__":
  sys.exit(main())
