"""Vmapped hyperparameter search for KDPP on the n-DOF reacher.

Runs the grid given on the command line (every combination × seeds) as one vmapped
program per static configuration (capacity, ridge form, centring), and prints a table
sorted by success rate: "ever" (any iteration's greedy test succeeded) and "final"
(the last iteration's did). Used to find the library's default settings
(docs/results/chapter5.md records the runs).

  python -m scripts.studies.tune_kdpp --dof 5 --state-bandwidth 0.5,1,2 --eta-explore 0.01,0.1 --seeds 3
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time

from dpp_jax.xla_flags import configure_cpu

configure_cpu()

import jax  # noqa: E402
import numpy as np  # noqa: E402

import envs_mjx  # noqa: E402
from dpp_jax.cli import HPARAM_FLAGS, _float_list  # noqa: E402
from dpp_jax.hparams import HParams  # noqa: E402
from dpp_jax.learners import kdpp  # noqa: E402
from dpp_jax.sweep import make_sweep, run_sweep  # noqa: E402
from dpp_jax.train import TrainConfig, make_train  # noqa: E402


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--dof", type=int, default=5)
  p.add_argument("--angles", default="relative")
  p.add_argument("--kinematics", default="analytic")
  p.add_argument("--iterations", type=int, default=50)
  p.add_argument("--rollouts", type=int, default=5)
  p.add_argument("--steps", type=int, default=100)
  p.add_argument("--seeds", type=int, default=3)
  p.add_argument("--capacity", type=int, default=512)
  p.add_argument("--ridge", default="feature", help="comma list of feature,sor")
  p.add_argument("--prior", default="zero", help="comma list of zero,mean,min")
  p.add_argument("--json", help="append results as JSON lines to this file")
  for flag, field in HPARAM_FLAGS.items():
    p.add_argument(f"--{flag}", type=_float_list, default=None)
  args = p.parse_args(argv)

  env = envs_mjx.make_env("reacher", dof=args.dof, angles=args.angles, kinematics=args.kinematics)
  cfg = TrainConfig(iterations=args.iterations, rollouts=args.rollouts, steps=args.steps)
  grid = {f: getattr(args, f) for f in HPARAM_FLAGS.values() if getattr(args, f) is not None}
  base = HParams(tol=0.025 if args.dof < 20 else 0.05)
  results = []
  for ridge, prior in itertools.product(args.ridge.split(","), args.prior.split(",")):
    learner = kdpp(env.spec, capacity=args.capacity, ridge=ridge, prior=prior)
    sweep = make_sweep(base, range(args.seeds), grid)
    start = time.perf_counter()
    _, metrics = run_sweep(make_train(env, learner, cfg), sweep)
    metrics = jax.device_get(metrics)
    seconds = time.perf_counter() - start
    success = np.asarray(metrics["success"], bool)
    reward = np.asarray(metrics["test_reward"])
    size = np.asarray(metrics["dictionary_size"])
    full = np.asarray(metrics["dictionary_full"], bool)
    nan = np.asarray(metrics["nan"], bool)
    rows = {}
    for r, point in enumerate(sweep.grid):
      rows.setdefault(tuple(sorted(point.items())), []).append(r)
    for point, idx in rows.items():
      s = success[idx]
      ever = s.any(axis=1)
      results.append(dict(
        ridge=ridge, prior=prior, **dict(point),
        ever=float(ever.mean()), final=float(s[:, -1].mean()),
        last5=float(s[:, -5:].mean()),
        first=float(np.mean([np.argmax(x) for x in s[ever]])) if ever.any() else None,
        reward_final=float(np.median(reward[idx, -1])), dict_final=float(size[idx, -1].mean()),
        full=int(full[idx].any(axis=1).sum()), nan=int(nan[idx].any(axis=1).sum()),
      ))
    print(f"# ridge={ridge} prior={prior}: {sweep.size} runs in {seconds:.1f}s", file=sys.stderr, flush=True)
    _print_table([r for r in results if r["ridge"] == ridge and r["prior"] == prior][:15], sys.stderr)
  _print_table(results, sys.stdout)
  if args.json:
    with open(args.json, "a") as f:
      for row in results:
        f.write(json.dumps(dict(row, dof=args.dof, angles=args.angles, seeds=args.seeds, iterations=args.iterations)) + "\n")


def _print_table(results, file):
  results = sorted(results, key=lambda d: (d["last5"], d["ever"], d["reward_final"]), reverse=True)
  if not results:
    return
  keys = [k for k in results[0] if k not in ("first",)] + ["first"]
  print(" ".join(f"{k:>10s}" for k in keys), file=file)
  for row in results:
    print(" ".join(f"{row[k]:>10.4g}" if isinstance(row[k], float) else f"{str(row[k]):>10s}" for k in keys), file=file, flush=True)


if __name__ == "__main__":
  main()
