"""Sharded vs one-device chapter-5 sweep: wall time, speed-up, per-device memory, equality.

For every (n, algorithm) cell of the Fig. 5.2 grid, the same sweep of S seeds runs twice in
one process: on one device (`run_sweep`) and split over all visible devices
(`run_sweep(..., shard=True)`, dpp_jax/sharding.py). The table gives both wall times
(compile included and excluded), the speed-up, the peak memory per device where the
backend reports it, and how far the two results are apart run for run (integer metrics
must be equal; float metrics within float32 rounding of the ridge solves).

  python -m scripts.studies.scaling_study --dofs 2,5,10,20,40 --seeds 100            # on a multi-GPU host
  XLA_FLAGS=--xla_force_host_platform_device_count=4 python -m scripts.studies.scaling_study --dofs 2 --seeds 8 --iterations 5
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

from dpp_jax.xla_flags import configure_cpu

configure_cpu()

import jax  # noqa: E402
import numpy as np  # noqa: E402

import envs_mjx  # noqa: E402
from dpp_jax.learners import make_learner  # noqa: E402
from scripts.studies.presets import get_preset  # noqa: E402
from dpp_jax import sharding  # noqa: E402
from dpp_jax.sweep import make_sweep  # noqa: E402
from dpp_jax.train import make_train  # noqa: E402

INTEGER_METRICS = ("success", "dictionary_size", "dictionary_full", "nan", "iteration")


def peak_memory_gib() -> list[float | None]:
  out = []
  for d in jax.local_devices():
    stats = d.memory_stats() if hasattr(d, "memory_stats") else None
    out.append(None if not stats else stats.get("peak_bytes_in_use", 0) / 2**30)
  return out


def timed(fn):
  start = time.perf_counter()
  result = jax.block_until_ready(fn())
  return result, time.perf_counter() - start


def compare(a: dict, b: dict) -> dict:
  """Max |difference| per metric, and whether the integer metrics are equal."""
  diffs, exact = {}, True
  for name in a:
    x, y = np.asarray(a[name]), np.asarray(b[name])
    if name in INTEGER_METRICS or x.dtype.kind in "biu":
      exact &= bool(np.array_equal(x, y))
    else:
      scale = max(1.0, float(np.nanmax(np.abs(x))))
      diffs[name] = float(np.nanmax(np.abs(x - y)) / scale)
  return dict(integer_metrics_equal=exact, max_rel_diff=diffs)


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--dofs", default="2,5,10,20,40")
  p.add_argument("--algos", default="kdpp,klspi,klspe")
  p.add_argument("--seeds", type=int, default=100)
  p.add_argument("--preset", default="thesis")
  p.add_argument("--iterations", type=int, default=None)
  p.add_argument("--json", default=None, help="write the rows here")
  args = p.parse_args(argv)
  devices = jax.devices()
  print(f"devices: {len(devices)} x {devices[0].device_kind} ({devices[0].platform}); jax {jax.__version__}")
  print(f"{'cell':>14} {'runs':>5} {'1-dev s':>8} {'(run)':>7} {'sharded s':>9} {'(run)':>7} {'speed-up':>8} "
        f"{'ints equal':>10} {'max rel diff':>12} {'peak GiB/dev':>12}")
  rows = []
  for dof in map(int, args.dofs.split(",")):
    for algo in args.algos.split(","):
      preset = get_preset(args.preset, dof)
      cfg = preset.train if args.iterations is None else dataclasses.replace(preset.train, iterations=args.iterations)
      env = envs_mjx.make_env("reacher", dof=dof, kinematics="analytic")
      learner = make_learner(algo, env.spec, **preset.learner)
      train = make_train(env, learner, cfg)
      sweep = make_sweep(preset.hparams, seeds=range(args.seeds))
      # Each program is built once and called twice: compile + run, then run alone.
      single = jax.jit(jax.vmap(train))
      (_, one), one_s = timed(lambda: single(sweep.keys, sweep.hparams))
      _, one_run_s = timed(lambda: single(sweep.keys, sweep.hparams))
      program, inputs = sharding.sharded_sweep_program(train, sweep)
      (_, sharded), shard_s = timed(lambda: program(*inputs))
      _, shard_run_s = timed(lambda: program(*inputs))
      one = jax.device_get(one)
      sharded = jax.tree.map(lambda x: np.asarray(x)[: sweep.size], jax.device_get(sharded))
      cmp = compare(one, sharded)
      worst = max(cmp["max_rel_diff"].values()) if cmp["max_rel_diff"] else 0.0
      mem = peak_memory_gib()
      row = dict(dof=dof, algo=algo, runs=sweep.size, devices=len(devices), device=devices[0].device_kind,
                 one_device_s=one_s, one_device_run_s=one_run_s, sharded_s=shard_s, sharded_run_s=shard_run_s,
                 speedup_run=one_run_s / shard_run_s, peak_gib_per_device=mem, **cmp)
      rows.append(row)
      mem_text = "-" if mem[0] is None else f"{max(m for m in mem if m is not None):.2f}"
      print(f"{algo + ' ' + str(dof) + ' DOF':>14} {sweep.size:>5} {one_s:>8.1f} {one_run_s:>7.2f} {shard_s:>9.1f} "
            f"{shard_run_s:>7.2f} {row['speedup_run']:>8.2f} {str(cmp['integer_metrics_equal']):>10} {worst:>12.2e} "
            f"{mem_text:>12}", flush=True)
      if args.json:
        with open(args.json, "w") as f:
          json.dump(rows, f, indent=2)
  return rows


if __name__ == "__main__":
  main()
