"""Throughput of the PAM finger (envs_mjx/finger.py): MJX env steps per second.

One env step is one 0.25 s valve action = 125 physics substeps (muscle forces, `mjx.step`,
valve flow). Each row jits `vmap` over a batch of B fingers of a `lax.scan` over S env
steps with uniformly random actions, and reports the compile time and the steady-state
rate (best of --repeats calls after the compile). For reference the last rows time
MuJoCo C's `mj_step` on the same model from Python, open loop (ctrl given) and closed
loop (the PAM law in float64 NumPy each substep, as the tests' reference does).

  python -m scripts.bench.bench_finger                         # batch 1 and 1024 on this machine
  python -m scripts.bench.bench_finger --batch 1,64,1024 --json /tmp/bench_finger.json
  python -m scripts.bench.bench_finger --velocity-stats        # |θ̇| under random actions
"""

from __future__ import annotations

import argparse
import json
import time

from dpp_jax.xla_flags import configure_cpu

configure_cpu()

import jax  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

import envs_mjx  # noqa: E402
from envs_mjx import finger as finger_module  # noqa: E402
from scripts.studies.evaluation import random_rollouts  # noqa: E402
from scripts.studies.tables import device_name  # noqa: E402


def bench_mjx(env, batch: int, steps: int, repeats: int) -> dict:
  params = env.default_params()
  state = env.reset(params, jax.random.key(0))
  fn = random_rollouts(env, steps)
  keys = jax.random.split(jax.random.key(1), batch)
  t0 = time.perf_counter()
  compiled = fn.lower(params, state, keys).compile()
  compile_s = time.perf_counter() - t0
  best = float("inf")
  for i in range(repeats):
    keys = jax.random.split(jax.random.key(2 + i), batch)
    t0 = time.perf_counter()
    obs, r = jax.block_until_ready(compiled(params, state, keys))
    best = min(best, time.perf_counter() - t0)
  if not np.all(np.isfinite(np.asarray(obs))):
    raise RuntimeError("non-finite observations")
  env_steps = batch * steps
  return dict(engine="mjx", batch=batch, steps=steps, compile_s=compile_s, run_s=best,
              env_steps_per_s=env_steps / best, substeps_per_s=env_steps * env.substeps / best)


def bench_c(env, steps: int, closed_loop: bool) -> dict:
  m = env.mj_model
  d = mujoco.MjData(m)
  q_idx = list(finger_module.QPOS_INDEX)
  params = env.default_params()
  p = {k: np.asarray(v, np.float64) for k, v in params.pam._asdict().items()}
  neutral = np.asarray(params.neutral_angle, np.float64)
  jac = finger_module.tendon_jacobian(m)
  qn = np.zeros(2)
  qn[q_idx] = neutral
  d.qpos[q_idx] = np.asarray(params.init_theta, np.float64)
  pressure = np.full(4, 200e3)
  rng = np.random.default_rng(0)
  table = env.spec.action_table
  area = p["braid_length"] ** 2 / (4 * np.pi * p["braid_turns"] ** 2)
  cos2 = (p["rest_length"] / p["braid_length"]) ** 2
  ctrl = np.full(4, 20.0)
  t0 = time.perf_counter()
  for _ in range(steps):
    command = table[rng.integers(0, len(table))]
    for _ in range(env.substeps):
      if closed_loop:
        eps = p["neutral_contraction"] - jac @ (d.qpos - qn) / p["rest_length"]
        rate = -(jac @ d.qvel) / p["rest_length"]
        shape = 3 * (1 - np.maximum(eps, 1 - p["braid_length"] / p["rest_length"])) ** 2 * cos2 - 1
        fric = p["friction"] * np.tanh(rate / p["friction_rate"])
        gauge = np.maximum(pressure - p["atmospheric_pressure"], 0.0)
        ctrl = np.maximum(gauge * area * (shape - fric), 0.0)
        target = np.where(command > 0, p["supply_pressure"], p["atmospheric_pressure"])
        rate_k = np.where(command > 0, p["inflate_rate"], p["deflate_rate"])
        new = target + (pressure - target) * np.exp(-rate_k * m.opt.timestep)
        pressure = np.clip(np.where(command == 0, pressure, new), p["min_pressure"], p["max_pressure"])
      d.ctrl[:] = ctrl
      mujoco.mj_step(m, d)
  run_s = time.perf_counter() - t0
  return dict(engine="C closed loop (NumPy PAM)" if closed_loop else "C open loop", batch=1,
              steps=steps, compile_s=0.0, run_s=run_s, env_steps_per_s=steps / run_s,
              substeps_per_s=steps * env.substeps / run_s)


def velocity_stats(env, batch: int = 256, steps: int = 50) -> None:
  params = env.default_params()
  state = env.reset(params, jax.random.key(0))
  obs, _ = random_rollouts(env, steps)(params, state, jax.random.split(jax.random.key(1), batch))
  vel = np.abs(np.asarray(obs)[..., [1, 5]])
  print(f"|θ̇| at step ends over {batch}×{steps} random steps: max {vel.max():.3f}, "
        f"99.9% {np.percentile(vel, 99.9):.3f}, 99% {np.percentile(vel, 99):.3f}, "
        f"median {np.median(vel):.3f} rad/s")


def main():
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--batch", default="1,1024", help="comma-separated batch sizes")
  p.add_argument("--steps", default=None,
                 help="env steps per rollout, one per batch size (default: 20 at B ≤ 64, else 2)")
  p.add_argument("--repeats", type=int, default=2)
  p.add_argument("--c-steps", type=int, default=8, help="env steps for the MuJoCo C rows (0: skip)")
  p.add_argument("--velocity-stats", action="store_true")
  p.add_argument("--json", help="write the rows here")
  args = p.parse_args()
  env = envs_mjx.make_env("finger")
  if args.velocity_stats:
    velocity_stats(env)
    return
  batches = [int(b) for b in args.batch.split(",")]
  steps = ([int(s) for s in args.steps.split(",")] if args.steps
           else [20 if b <= 64 else 2 for b in batches])
  rows = [bench_mjx(env, b, s, args.repeats) for b, s in zip(batches, steps)]
  if args.c_steps:
    rows += [bench_c(env, args.c_steps, False), bench_c(env, args.c_steps, True)]
  print(f"device {device_name()}, jax {jax.__version__}, mujoco {mujoco.__version__}, "
        f"{env.substeps} substeps of {env.timestep} s per env step")
  print(f"{'engine':<28} {'batch':>6} {'steps':>6} {'compile s':>10} {'run s':>8} "
        f"{'env steps/s':>12} {'substeps/s':>12}")
  for r in rows:
    print(f"{r['engine']:<28} {r['batch']:>6} {r['steps']:>6} {r['compile_s']:>10.2f} "
          f"{r['run_s']:>8.3f} {r['env_steps_per_s']:>12.1f} {r['substeps_per_s']:>12.0f}")
  if args.json:
    with open(args.json, "w") as f:
      json.dump(dict(device=device_name(), rows=rows), f, indent=1)


if __name__ == "__main__":
  main()
