"""Throughput of the two-finger PAM bottle cap (envs_mjx/bottle_cap.py): MJX env steps/s.

One env step is one 0.25 s valve action = 125 physics substeps (12 muscle forces,
`mjx.step` with the fingertip–cap contacts and touch sensors, valve flow). Each row jits
`vmap` over a batch of B envs of a `lax.scan` over S env steps with uniformly random
actions, and prints the compile time and the steady-state rate (best of --repeats calls
after the compile). No learning is run.

  python -m scripts.bench.bench_bottle_cap                    # batch 1 and 256
  python -m scripts.bench.bench_bottle_cap --batch 1,64 --steps 4
"""

from __future__ import annotations

import argparse
import time

from dpp_jax.xla_flags import configure_cpu

configure_cpu()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import envs_mjx  # noqa: E402
from scripts.studies.evaluation import random_rollouts  # noqa: E402
from scripts.studies.tables import device_name  # noqa: E402


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--batch", default="1,256", help="comma-separated batch sizes")
  parser.add_argument("--steps", type=int, default=8, help="env steps per call")
  parser.add_argument("--repeats", type=int, default=3)
  parser.add_argument("--no-touch", action="store_true", help="the 24-D variant")
  args = parser.parse_args(argv)
  if args.steps < 1 or args.repeats < 1:
    raise ValueError(f"--steps and --repeats must be >= 1, got {args.steps}, {args.repeats}")
  batches = [int(b) for b in args.batch.split(",")]
  if any(b < 1 for b in batches):
    raise ValueError(f"--batch sizes must be >= 1, got {batches}")
  env = envs_mjx.make_env("bottle_cap", touch=not args.no_touch)
  params = env.default_params()
  print(f"device {device_name()}, substeps/step {env.substeps}, steps/call {args.steps}")
  for b in batches:
    fn = random_rollouts(env, args.steps, state_axis=0)
    state = env.reset(params, jax.random.key(0))
    states = jax.tree.map(lambda x: jnp.broadcast_to(x, (b,) + x.shape), state)
    keys = jax.random.split(jax.random.key(1), b)
    t0 = time.perf_counter()
    jax.block_until_ready(fn(params, states, keys))
    compile_s = time.perf_counter() - t0
    best = float("inf")
    for _ in range(args.repeats):
      t0 = time.perf_counter()
      jax.block_until_ready(fn(params, states, keys))
      best = min(best, time.perf_counter() - t0)
    rate = b * args.steps / best
    print(f"batch {b:5d}: compile+first {compile_s:6.1f} s, {rate:9.1f} env steps/s, "
          f"{rate * env.substeps:11.0f} physics substeps/s")


if __name__ == "__main__":
  main()
