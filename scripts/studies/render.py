"""Rendered frames of an episode of the two hand tasks: a PNG strip, a GIF (or mp4) and JSON.

Tasks (`scripts.studies.hand_tasks`): ``finger`` (the PAM finger reaching θ_a = 1.5, θ_b = 1.0
rad, thesis §4.3.3) and ``cap`` (two PAM fingers unscrewing a bottle cap, §5.3.1).

What is shown. A policy (`RenderPolicy`: greedy in a learner state restored from a
checkpoint, `checkpoint_policy`; learned here by a short run, `train_quick`; untrained,
`untrained_policy`; or uniformly random actions) is rolled out for J env steps by the MJX
env under `jax.jit`, exactly as `dpp_jax.train`'s greedy test rollout does it
(`scripts.studies.evaluation.record_episode`), and the env state after every step is kept.

One frame per env step, not per physics substep: frame t shows the physics state after
t actions (t = 0 the start state; one action is 0.25 s of simulated time), so the video
at 4 frames/s runs in real time. The joint angles (and the cap angle) of the env state
are copied into the qpos of a `mujoco.MjData` (qvel too), `mj_forward` places the bodies
and MuJoCo renders them. Nothing is interpolated or re-simulated: the frames are the MJX
states themselves.

The render model (`render_model`) is a copy of the env's MJCF (`finger_mjcf`,
`bottle_cap_mjcf`) built with `mujoco.MjSpec`, with render-only additions that do not
change the joints or the kinematics: a light, a gradient sky, a bigger offscreen buffer
when asked for, a palm block under the finger's knuckle, a bottle neck under the cap and
a white stripe on the cap's top so that its rotation shows. The finger's target pose is
drawn as a translucent green ghost; the cap task's touch zones (blue boxes on the
fingertip pads) turn yellow with their touch value T = tanh(f / 1 N).

Rendering is headless through `mujoco.Renderer` with MuJoCo's OpenGL backend, chosen by
``MUJOCO_GL`` before mujoco is first imported (importing this package imports it): set it
first (``scripts/studies/render_hand.py --gl`` does). `check_gl` says whether it renders.

  render_episode(task, env, policy, out=..., steps=..., ...)   # -> the JSON summary it wrote
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from typing import Any, Callable, NamedTuple

import jax
import mujoco
import numpy as np

from dpp_jax import checkpoint as ckpt
from dpp_jax import features
from dpp_jax.checkpoint import restore_policy
from dpp_jax.chunked import train_with_checkpoints
from scripts.studies.evaluation import Episode, record_episode
from dpp_jax.hparams import HParams
from dpp_jax.sweep import make_sweep, select_run
from dpp_jax.train import TrainConfig, make_trainer
from envs_mjx import hand_tasks
from envs_mjx.bottle_cap import CAP, ZONES, bottle_cap_mjcf
from envs_mjx.finger import QPOS_INDEX, finger_mjcf


class GLUnavailable(RuntimeError):
  """The chosen OpenGL backend cannot start (the message says which and why)."""


# --- the OpenGL backend ---------------------------------------------------------------


def check_gl(backend: str) -> None:
  """Renders one tiny scene off screen with MuJoCo's backend (MUJOCO_GL = `backend`).

  Raises:
    GLUnavailable: the context does not start, or the frame comes back blank.
  """
  try:
    model = mujoco.MjModel.from_xml_string(
      '<mujoco><worldbody><light pos="0 0 1"/><geom type="sphere" size="0.1"/></worldbody></mujoco>')
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    with mujoco.Renderer(model, 24, 32) as renderer:
      renderer.update_scene(data)
      pixels = renderer.render()
  except Exception as e:  # noqa: BLE001 -- the GL stacks raise ImportError, AttributeError, RuntimeError...
    raise GLUnavailable(f"MUJOCO_GL={backend} cannot render: {type(e).__name__}: {e}") from e
  if pixels.std() == 0:
    raise GLUnavailable(f"MUJOCO_GL={backend} rendered a blank frame")


# --- cameras and the render model -----------------------------------------------------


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


def env_mjcf(task: str, env) -> str:
  """The MJCF the env's MjModel was compiled from."""
  if task == "finger":
    return finger_mjcf(timestep=env.timestep)
  return bottle_cap_mjcf(timestep=env.timestep)


def render_model(task: str, env, width: int = 640, height: int = 480):
  """The env's MJCF plus render-only light, sky and props (module docstring), compiled.

  The joints, bodies and their kinematics are the env's; only geoms without collision,
  a light and a texture are added.
  """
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
    r, h = CAP["radius"], CAP["half_height"]
    spec.worldbody.add_geom(name="render_bottle", type=mujoco.mjtGeom.mjGEOM_CYLINDER, pos=[0, 0, -h - 0.03],
                            size=[0.8 * r, 0.03], rgba=[0.45, 0.75, 0.55, 0.6], **prop)
    spec.body("cap").add_geom(name="render_stripe", type=mujoco.mjtGeom.mjGEOM_BOX, pos=[0.45 * r, 0, h],
                              size=[0.45 * r, 0.003, 0.0006], rgba=[1, 1, 1, 1], **prop)
  model = spec.compile()
  if (model.nq, model.nv) != (env.mj_model.nq, env.mj_model.nv):
    raise RuntimeError(f"render model has nq, nv = {model.nq}, {model.nv}; "
                       f"the env's {env.mj_model.nq}, {env.mj_model.nv}")
  return model


# --- policies: a checkpoint, a quick learning run, untrained or random ------------------


class RenderPolicy(NamedTuple):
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


def random_policy(seed: int) -> RenderPolicy:
  """Uniformly random actions (the episode's key is ``PRNGKey(seed)``)."""
  return RenderPolicy("random", None, None, None, dict(source="random", seed=seed))


def quick_learner(task: str, env, *, capacity: int | None, nearest: int, rollouts: int):
  """(learner, HParams) of a short learning run: LUDPP on the finger, KDPP on the cap.

  Finger: the `scripts/studies/finger_study.py --small` setting (3 RBFs per dimension, P_NNS =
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


def untrained_policy(task: str, env, *, seed: int, capacity: int | None, nearest: int, rollouts: int) -> RenderPolicy:
  """The greedy policy of `quick_learner`'s initial state (no learning)."""
  learner, hparams = quick_learner(task, env, capacity=capacity, nearest=nearest, rollouts=rollouts)
  sweep = make_sweep(hparams, seeds=[seed])
  state = learner.init(jax.random.split(sweep.keys[0])[0], select_run(sweep.hparams, 0))
  info = dict(source="untrained", algo=learner.name)
  return RenderPolicy("greedy", learner, state, select_run(sweep.hparams, 0), info)


def train_quick(task: str, env, *, iterations: int, rollouts: int, seed: int, capacity: int | None,
                nearest: int, save_dir: str | None = None, source: str = "scripts.studies.render",
                progress: Callable | None = None) -> RenderPolicy:
  """Learns for `iterations` iterations of `rollouts` × J samples (one run, `seed`).

  With `save_dir` the final state is saved there as a `Checkpointer` step (so a later
  `checkpoint_policy` of save_dir renders the same policy without training); its meta's
  extra holds `seed` and `source`. `progress` gets a `dpp_jax.chunked.ProgressInfo`
  after every iteration.
  """
  learner, hparams = quick_learner(task, env, capacity=capacity, nearest=nearest, rollouts=rollouts)
  config = TrainConfig(iterations=iterations, rollouts=rollouts, steps=env.spec.horizon)
  trainer = make_trainer(env, learner, config)
  sweep = make_sweep(hparams, seeds=[seed])
  key, hp = sweep.keys[0], select_run(sweep.hparams, 0)
  host_hp = select_run(sweep.host_hparams, 0)
  meta = ckpt.run_meta(env.spec, learner, config, host_hp, seed=seed, source=source)
  checkpointer = ckpt.Checkpointer(save_dir, max_to_keep=1) if save_dir else None

  t0 = time.perf_counter()
  try:
    state = jax.jit(trainer.init)(key, hp)
    result = train_with_checkpoints(trainer, state, hp, iterations, 1, checkpointer, progress, meta=meta,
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
  return RenderPolicy("greedy", learner, result.state.learner_state, hp, info)


def curves(metrics: dict) -> dict:
  """The per-iteration test reward, success and (kernel learners) dictionary size, as JSON."""
  names = ("test_reward", "success", "dictionary_size", "active_count")
  return {k: np.asarray(metrics[k]).tolist() for k in names if k in metrics}


def checkpoint_policy(task: str, directory: str, *, step: int | None = None, run: int = 0):
  """(env, greedy RenderPolicy) of run `run` of the checkpoint in `directory` (newest step
  default), restored by `dpp_jax.checkpoint.restore_policy` with the task's env
  (`hand_tasks.env_from_meta`; opened read only, so a run still saving can be read).

  Raises:
    ValueError: the checkpoint belongs to another task, or `run` is out of range.
    dpp_jax.checkpoint.CheckpointError (and FileNotFoundError): as `restore_policy`.
  """

  def env_for(meta):
    name = meta["env"]["name"]
    if hand_tasks.task_of(name) != task:
      raise ValueError(f"{directory} holds a run of env {name!r}, not of --task {task}")
    return hand_tasks.env_from_meta(meta)

  policy = restore_policy(directory, env_for, step=step, run=run)
  info = dict(source="checkpoint", checkpoint=os.path.abspath(directory), step=policy.step, run=run,
              runs=policy.runs, algo=policy.learner.name, env=policy.meta["env"]["name"], **curves(policy.metrics))
  return policy.env, RenderPolicy("greedy", policy.learner, policy.learner_state, policy.hparams, info)


def record(env, policy: RenderPolicy, steps: int, seed: int = 0) -> Episode:
  """`record_episode` of `policy` under the env's default params."""
  if policy.kind == "random":
    return record_episode(env, env.default_params(), steps, seed)
  return record_episode(env, env.default_params(), steps, seed, policy.learner, policy.learner_state, policy.hparams)


# --- frames -----------------------------------------------------------------------------


def joint_states(task: str, episode: Episode) -> tuple[np.ndarray, np.ndarray]:
  """(qpos, qvel) [J + 1, nq] of the env's MjModel for every recorded state."""
  s = episode.states
  if task == "finger":
    qpos, qvel = np.zeros_like(s.theta), np.zeros_like(s.theta_dot)
    qpos[:, list(QPOS_INDEX)], qvel[:, list(QPOS_INDEX)] = s.theta, s.theta_dot
    return qpos, qvel
  return (np.concatenate([s.theta, s.cap_angle[:, None]], axis=1),
          np.concatenate([s.theta_dot, s.cap_velocity[:, None]], axis=1))


def finger_target_qpos(env) -> np.ndarray:
  """qpos of the finger's target pose (θ_a, θ_b) = params.target."""
  qpos = np.zeros(2)
  qpos[list(QPOS_INDEX)] = np.asarray(env.default_params().target, np.float64)
  return qpos


def touch_values(env, touch: np.ndarray) -> np.ndarray:
  """T = tanh(f / touch_scale) ∈ [0, 1) of raw zone forces f [..., 2, 4] (N), as the env observes."""
  return np.tanh(np.maximum(np.asarray(touch, np.float64), 0.0) / float(env.default_params().touch_scale))


def touch_colours(model, values: np.ndarray) -> np.ndarray:
  """site_rgba [nsite, 4] with the zones f{f}_{zone} blended blue → yellow by T [2, 4] ∈ [0, 1]."""
  rgba = model.site_rgba.copy()
  idle, pressed = np.array([0.3, 0.3, 0.9, 0.3]), np.array([1.0, 0.85, 0.0, 0.95])
  for f in range(values.shape[0]):
    for z, zone in enumerate(ZONES):
      i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, f"f{f}_{zone}")
      rgba[i] = idle + float(np.clip(values[f, z], 0, 1)) * (pressed - idle)
  return rgba


def add_ghost(model, qpos: np.ndarray, scene, rgba=(0.2, 0.8, 0.3, 0.3)) -> None:
  """Adds the model's geoms at `qpos` to `scene`, translucent (the target pose)."""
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

  mp4 needs imageio and imageio-ffmpeg; without them the GIF is written instead. Returns
  the path written (so a caller sees which).
  """
  font_size = max(8, frames.shape[1] // 24)
  images = [labelled(f, lab[:2], font_size) for f, lab in zip(frames, labels)]
  if kind == "mp4":
    if write_mp4(stem + ".mp4", images, fps):
      return stem + ".mp4"
  palette = [im.convert("P", palette=1, colors=128) for im in images]  # 1 = Image.Palette.ADAPTIVE
  palette[0].save(stem + ".gif", save_all=True, append_images=palette[1:], duration=int(round(1000 / fps)), loop=0,
                  optimize=True)
  return stem + ".gif"


# --- the episode ------------------------------------------------------------------------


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


def render_episode(task: str, env, policy: RenderPolicy, *, out: str, steps: int | None = None, seed: int = 0,
                   width: int = 480, height: int = 360, strip_frames: int = 8, video: str = "gif",
                   fps: float | None = None, policy_seconds: float = 0.0) -> dict:
  """Rolls `policy` out, renders every state and writes ``<task>_strip.png``, the video
  (``video`` gif / mp4 / none) and ``<task>_episode.json`` into `out`.

  Args:
    steps: rollout length J (default: the env's horizon).
    fps: video frames per second (default: real time, 1 / control period).
    policy_seconds: the time it took to get the policy (recorded in the JSON).

  Returns:
    The JSON summary written, with ``written``: the paths of every file.
  """
  t_policy = time.perf_counter()
  steps = steps or env.spec.horizon
  episode = record(env, policy, steps, seed=seed)
  t_rollout = time.perf_counter()
  model = render_model(task, env, width, height)
  frames = render_frames(task, env, model, episode, VIEWS[task], width, height)
  t_render = time.perf_counter()
  labels = [frame_label(task, env, episode, t) for t in range(frames.shape[0])]
  os.makedirs(out, exist_ok=True)
  strip = os.path.join(out, f"{task}_strip.png")
  write_strip(strip, frames, labels, strip_indices(frames.shape[0], strip_frames))
  written = [strip]
  if video != "none":
    written.append(write_video(os.path.join(out, task), frames, labels, fps or 1.0 / env.control_period, video))
  qpos, _ = joint_states(task, episode)
  summary = dict(task=task, env=env.spec.name, policy=policy.kind, steps=steps, control_period=env.control_period,
                 width=width, height=height, gl=os.environ.get("MUJOCO_GL"), view=dataclasses.asdict(VIEWS[task]),
                 source=policy.info, episode=episode_summary(task, env, episode, qpos),
                 seconds=dict(policy=policy_seconds, rollout=t_rollout - t_policy, render=t_render - t_rollout,
                              total=policy_seconds + time.perf_counter() - t_policy),
                 files=[os.path.basename(w) for w in written])
  path = os.path.join(out, f"{task}_episode.json")
  with open(path, "w") as f:
    json.dump(summary, f, indent=1)
  return dict(summary, written=written + [path])
