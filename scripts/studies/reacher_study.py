"""KDPP on the n-DOF reacher with a named preset: success rate, first success, dictionary size.

One vmapped call per (n, angle convention) over S seeds; prints a table and writes it as
JSON (and a learning-curve figure per n) for docs/results/chapter5.md.

  python -m scripts.studies.reacher_study --dofs 2,5,10 --seeds 10 --preset thesis --angles relative,absolute
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

from dpp_jax.xla_flags import configure_cpu

configure_cpu()

import jax  # noqa: E402

import envs_mjx  # noqa: E402
from dpp_jax.learners import kdpp  # noqa: E402
from scripts.studies.presets import get_preset  # noqa: E402
from scripts.studies.tables import plot_learning_curves, summarise_runs  # noqa: E402
from dpp_jax.sweep import make_sweep, run_sweep  # noqa: E402
from dpp_jax.train import make_train  # noqa: E402


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--dofs", default="2,5,10")
  p.add_argument("--angles", default="relative,absolute")
  p.add_argument("--seeds", type=int, default=10)
  p.add_argument("--preset", default="thesis")
  p.add_argument("--kinematics", default="mjx")
  p.add_argument("--iterations", type=int, default=None, help="override T (small CI versions)")
  p.add_argument("--out", default="docs/results")
  args = p.parse_args(argv)
  os.makedirs(args.out, exist_ok=True)
  device = jax.devices()[0]
  rows = []
  print(f"{'dof':>4} {'angles':>9} {'runs':>4} {'ever':>5} {'final':>5} {'first':>6} {'dict':>7} {'full':>4} {'best r':>8} {'final r':>8} {'s':>6}")
  for dof in map(int, args.dofs.split(",")):
    for angles in args.angles.split(","):
      preset = get_preset(args.preset, dof)
      cfg = preset.train if args.iterations is None else dataclasses.replace(preset.train, iterations=args.iterations)
      env = envs_mjx.make_env("reacher", dof=dof, angles=angles, kinematics=args.kinematics)
      learner = kdpp(env.spec, **preset.learner)
      sweep = make_sweep(preset.hparams, seeds=range(args.seeds))
      start = time.perf_counter()
      _, metrics = run_sweep(make_train(env, learner, cfg), sweep)
      metrics = jax.device_get(metrics)
      seconds = time.perf_counter() - start
      row = dict(dof=dof, angles=angles, preset=args.preset, seconds=seconds, device=str(device.device_kind),
                 iterations=cfg.iterations, rollouts=cfg.rollouts, steps=cfg.steps,
                 hparams={k: float(v) for k, v in preset.hparams._asdict().items()}, learner=preset.learner,
                 **summarise_runs(metrics))
      rows.append(row)
      first = "-" if row["first_success_mean"] is None else f"{row['first_success_mean']:.1f}"
      print(f"{dof:>4} {angles:>9} {row['runs']:>4} {row['success_ever']:>5.2f} {row['success_final']:>5.2f} {first:>6} "
            f"{row['dict_final_mean']:>7.1f} {row['dictionary_full_runs']:>4} {row['best_test_reward_median']:>8.2f} "
            f"{row['test_reward_final_median']:>8.2f} {seconds:>6.1f}", flush=True)
      plot_learning_curves(os.path.join(args.out, f"kdpp_{args.preset}_{angles}_{dof}dof.png"), metrics,
                           [f"{dof}-DOF {angles}"] * sweep.size, title=f"KDPP ({args.preset}) on the {dof}-DOF reacher",
                           success_threshold=env.spec.success_threshold)
      with open(os.path.join(args.out, f"kdpp_{args.preset}.json"), "w") as f:  # after every row
        json.dump(rows, f, indent=2)


if __name__ == "__main__":
  main()
