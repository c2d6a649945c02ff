"""A vmapped hyperparameter search for KDPP on the bottle cap (§5.3.1).

`cap_study.py` runs the thesis's settings, which learn nothing on our cap model
(docs/results/hand.md, "Why KDPP learns nothing here"). This script asks which settings
do: every configuration × seed is one run of ONE ``jax.jit(jax.vmap(train))`` call, and
it prints, per configuration, the greedy test's cap rotation (best over the iterations,
at the last iteration) and the success rate (≥ 120°).

A ``--grid`` entry is ``name=v1,v2,...`` (an HParams field) or ``name1,name2=v1,v2,...``
(fields tied to the same value, e.g. ``eta,eta_explore=1,10``); entries multiply:

  python -m scripts.studies.cap_tune --grid eta,eta_explore=1,10,100 --grid state_bandwidth=1,3 \
      --seeds 2 --iterations 8 --out docs/results/hand/cap_tune

Scaling the reward by c is the same run as η → c·η, η_explore → c·η_explore (the DPP
targets and the ridge fit are linear in r; the ALD test does not see r), so the η grid is
also the reward-scale grid. The base settings are a preset's (``--base thesis|default``,
its learner options included; ``--prior`` overrides the prior), the dictionary capacity
T·I·J so it cannot fill. The grid syntax and the flat sweep are `dpp_jax.sweep.parse_grid`
and `config_sweep`, the per-configuration summary `scripts.studies.cap.tune_rows`.
"""

from __future__ import annotations

import argparse
import os
import sys

from dpp_jax.xla_flags import configure_cpu

configure_cpu()

import jax  # noqa: E402
import numpy as np  # noqa: E402

from dpp_jax.env import StepOnce  # noqa: E402
from dpp_jax.learners import kdpp  # noqa: E402
from scripts.studies.tables import device_name, write_json  # noqa: E402
from scripts.studies.cap import learner_settings, study_hparams, tune_rows  # noqa: E402
from dpp_jax.sweep import config_sweep, parse_grid, timed_sweep  # noqa: E402
from dpp_jax.train import TrainConfig, make_trainer  # noqa: E402
from scripts.studies.hand_tasks import cap_params, task_env  # noqa: E402


def print_rows(rows: list[dict]) -> None:
  names = sorted({k for r in rows for k in r["config"]})
  head = " ".join(f"{n:>15}" for n in names)
  print(f"\n{head} {'best °':>8} {'final °':>8} {'mean °':>8} {'ever':>5} {'final':>5} {'rate':>5} "
        f"{'explore r':>9} {'dict':>7} full nan")
  for r in rows:
    cfg = " ".join(f"{r['config'].get(n, float('nan')):>15.4g}" for n in names)
    print(f"{cfg} {r['best_deg']:>8.1f} {r['final_deg']:>8.1f} {r['mean_over_iterations_deg']:>8.1f} "
          f"{r['success_ever']:>5.2f} {r['success_final']:>5.2f} {r['success_rate']:>5.2f} "
          f"{np.mean(r['explore_reward']):>9.4f} {r['dictionary_final']:>7.0f} {int(r['dictionary_full']):>4} "
          f"{int(r['nan']):>3}")


def parse_args(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--grid", action="append", default=[], help="name=v1,v2 or name1,name2=v1,v2 (repeatable)")
  p.add_argument("--base", dest="preset", default="default", choices=["thesis-literal", "thesis", "default"],
                 help="preset for the other settings")
  p.add_argument("--prior", default=None, choices=["zero", "mean"], help="override the preset's prior")
  p.add_argument("--seeds", type=int, default=2)
  p.add_argument("--seed-offset", type=int, default=0)
  p.add_argument("--iterations", type=int, default=8)
  p.add_argument("--rollouts", type=int, default=10)
  p.add_argument("--steps", type=int, default=50)
  p.add_argument("--notouch", action="store_true", help="the 24-D variant without touch")
  p.add_argument("--touch-scale", type=float, default=1.0)
  p.add_argument("--out", default=None, help="folder for cap_tune.json")
  args = p.parse_args(argv)
  for name in ("seeds", "iterations", "rollouts", "steps"):
    if getattr(args, name) < 1:
      p.error(f"--{name} must be >= 1, got {getattr(args, name)}")
  try:
    args.configs = parse_grid(args.grid)
    args.seed_list = list(range(args.seed_offset, args.seed_offset + args.seeds))
    # the n >= 20 row: I = 10 as in §5.3.1
    args.base_hparams = study_hparams(args.preset)
    args.sweep = config_sweep(args.base_hparams, args.configs, args.seed_list)
  except ValueError as e:  # before anything compiles
    p.error(str(e))
  return args


def main(argv=None) -> dict:
  args = parse_args(argv)
  seeds, sweep = args.seed_list, args.sweep
  config = TrainConfig(iterations=args.iterations, rollouts=args.rollouts, steps=args.steps)
  learner_options = learner_settings(args.preset, config, prior=args.prior)
  env = StepOnce(task_env("cap", touch=not args.notouch))
  learner = kdpp(env.spec, **learner_options)
  trainer = make_trainer(env, learner, config, cap_params(env, 1.0, args.touch_scale))
  print(f"device {device_name()}, jax {jax.__version__}: {len(args.configs)} configs × {len(seeds)} seeds = "
        f"{sweep.size} runs of {args.iterations} × {args.rollouts}×{args.steps}, base {args.preset} "
        f"({learner_options})", flush=True)
  _, metrics, seconds = timed_sweep(trainer.train, sweep,
                                    on_compiled=lambda s: print(f"compiled in {s:.1f} s", flush=True))
  compile_s, run_s = seconds["compile_s"], seconds["run_s"]
  metrics = {k: np.asarray(v) for k, v in metrics.items()}
  rows = tune_rows(args.configs, seeds, metrics, np.degrees(env.spec.success_threshold))
  print(f"ran in {run_s:.1f} s")
  print_rows(rows)
  summary = dict(device=device_name(), jax=jax.__version__, argv=sys.argv[1:] if argv is None else list(argv),
                 base=args.preset, learner=learner_options,
                 base_hparams=args.base_hparams._asdict(), touch=not args.notouch, iterations=args.iterations,
                 rollouts=args.rollouts, steps=args.steps, compile_s=compile_s, run_s=run_s, rows=rows)
  if args.out:
    os.makedirs(args.out, exist_ok=True)
    write_json(os.path.join(args.out, "cap_tune.json"), summary)
  return summary


if __name__ == "__main__":
  main()
