"""A vmapped hyperparameter search for KDPP on the bottle cap (§5.3.1).

`cap_study.py` runs the thesis's settings, which learn nothing on our cap model
(docs/results_hand.md, "Why KDPP learns nothing here"). This script asks which settings
do: every configuration × seed is one run of ONE ``jax.jit(jax.vmap(train))`` call, and
it prints, per configuration, the greedy test's cap rotation (best over the iterations,
at the last iteration) and the success rate (≥ 120°).

A ``--grid`` entry is ``name=v1,v2,...`` (an HParams field) or ``name1,name2=v1,v2,...``
(fields tied to the same value, e.g. ``eta,eta_explore=1,10``); entries multiply:

  python scripts/cap_tune.py --grid eta,eta_explore=1,10,100 --grid state_bandwidth=1,3 \
      --seeds 2 --iterations 8 --out docs/results/hand/cap_tune

Scaling the reward by c is the same run as η → c·η, η_explore → c·η_explore (the DPP
targets and the ridge fit are linear in r; the ALD test does not see r), so the η grid is
also the reward-scale grid. The base settings are a preset's (``--base thesis|default``,
its learner options included; ``--prior`` overrides the prior), the dictionary capacity
T·I·J so it cannot fill.
"""

from __future__ import annotations

import argparse
import itertools
import os
import sys
import time

from dpp_jax.xla_flags import configure_cpu

configure_cpu()

import jax  # noqa: E402
import numpy as np  # noqa: E402

import envs_mjx  # noqa: E402
from dpp_jax.hparams import HParams  # noqa: E402
from dpp_jax.learners import kdpp  # noqa: E402
from dpp_jax.presets import get_preset  # noqa: E402
from dpp_jax.results import device_name, write_json  # noqa: E402
from dpp_jax.sweep import Sweep, make_sweep  # noqa: E402
from dpp_jax.train import TrainConfig, make_trainer  # noqa: E402

from cap_study import StepOnce, env_params_for, learner_settings, rotation_degrees  # noqa: E402


def parse_grid(entries: list[str]) -> list[dict]:
  """The configurations of ``--grid`` entries: a list of {field: value} (the product of
  the entries; the names of one entry share its values)."""
  axes = []
  for entry in entries:
    names, sep, values = entry.partition("=")
    names = [n.strip() for n in names.split(",") if n.strip()]
    if not sep or not names:
      raise ValueError(f"--grid {entry!r}: expected name=v1,v2 or name1,name2=v1,v2")
    unknown = [n for n in names if n not in HParams._fields]
    if unknown:
      raise ValueError(f"--grid {entry!r}: unknown hyperparameter {unknown[0]!r}; known: {', '.join(HParams._fields)}")
    try:
      points = [float(v) for v in values.split(",") if v.strip()]
    except ValueError:
      raise ValueError(f"--grid {entry!r}: values must be numbers") from None
    if not points:
      raise ValueError(f"--grid {entry!r}: no values")
    axes.append([{n: v for n in names} for v in points])
  return [dict(kv for part in combo for kv in part.items()) for combo in itertools.product(*axes)] or [{}]


def config_sweep(base: HParams, configs: list[dict], seeds: list[int]) -> Sweep:
  """One flat `Sweep` over configs × seeds (config-major); validates every value first."""
  parts = [make_sweep(base._replace(**cfg), seeds) for cfg in configs]
  cat = lambda *xs: np.concatenate([np.asarray(x) for x in xs])  # noqa: E731
  return Sweep(keys=jax.numpy.concatenate([p.keys for p in parts]),
               hparams=jax.tree.map(lambda *xs: jax.numpy.concatenate(xs), *[p.hparams for p in parts]),
               seeds=cat(*[p.seeds for p in parts]),
               grid=[cfg for cfg in configs for _ in seeds],
               host_hparams=jax.tree.map(cat, *[p.host_hparams for p in parts]))


def summarise(configs: list[dict], seeds: list[int], metrics: dict, threshold_deg: float) -> list[dict]:
  """Per configuration: rotation curves per seed and the best / final / success figures."""
  rotation = rotation_degrees(metrics["test_reward"], 1.0).reshape(len(configs), len(seeds), -1)
  shape = rotation.shape
  field = lambda name: np.asarray(metrics[name]).reshape(shape)  # noqa: E731
  rows = []
  for i, cfg in enumerate(configs):
    rot = rotation[i]
    success = rot >= threshold_deg
    rows.append(dict(
      config=cfg, seeds=seeds, rotation_deg=rot.tolist(),
      best_deg=float(rot.max(1).mean()), final_deg=float(rot[:, -1].mean()),
      mean_over_iterations_deg=float(rot.mean()),
      success_ever=float(success.any(1).mean()), success_final=float(success[:, -1].mean()),
      success_rate=float(success.mean()),
      explore_reward=field("explore_reward")[i].mean(0).tolist(),
      dictionary_final=float(field("dictionary_size")[i][:, -1].mean()),
      dictionary_full=bool(field("dictionary_full")[i].any()), nan=bool(field("nan")[i].any())))
  return rows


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
    args.base_hparams = get_preset(args.preset, 20).hparams
    args.sweep = config_sweep(args.base_hparams, args.configs, args.seed_list)
  except ValueError as e:  # before anything compiles
    p.error(str(e))
  return args


def main(argv=None) -> dict:
  args = parse_args(argv)
  seeds, sweep = args.seed_list, args.sweep
  config = TrainConfig(iterations=args.iterations, rollouts=args.rollouts, steps=args.steps)
  learner_options = learner_settings(args.preset, config, prior=args.prior)
  env = StepOnce(envs_mjx.make_env("bottle_cap", touch=not args.notouch))
  learner = kdpp(env.spec, **learner_options)
  trainer = make_trainer(env, learner, config, env_params_for(env, 1.0, args.touch_scale))
  print(f"device {device_name()}, jax {jax.__version__}: {len(args.configs)} configs × {len(seeds)} seeds = "
        f"{sweep.size} runs of {args.iterations} × {args.rollouts}×{args.steps}, base {args.preset} "
        f"({learner_options})", flush=True)
  start = time.perf_counter()
  program = jax.jit(jax.vmap(trainer.train)).lower(sweep.keys, sweep.hparams).compile()
  compile_s = time.perf_counter() - start
  print(f"compiled in {compile_s:.1f} s", flush=True)
  start = time.perf_counter()
  _, metrics = jax.block_until_ready(program(sweep.keys, sweep.hparams))
  run_s = time.perf_counter() - start
  metrics = {k: np.asarray(v) for k, v in jax.device_get(metrics).items()}
  rows = summarise(args.configs, seeds, metrics, np.degrees(env.spec.success_threshold))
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
