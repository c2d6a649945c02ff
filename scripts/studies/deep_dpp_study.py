"""Deep DPP vs KDPP vs deep FQI on the n-DOF reacher (analytic kinematics, absolute angles).

Two steps, on different seeds so that the reported numbers are not the ones the settings
were chosen on:

  # 1. choose the deep learners' settings on seeds 0-3 (n = 5): variants x learning rates
  python -m scripts.studies.deep_dpp_study tune --out docs/results/deep/tune
  python -m scripts.studies.deep_dpp_study tune --algos deep_fqi --variants norm+mse,norm+mse+1000steps \
      --out docs/results/deep/tune_fqi
  # 2. report on seeds 10-14 at the same T, I, J for all three learners, with the settings
  #    that were best on seeds 0-3 (success ever, then success at the last iteration)
  python -m scripts.studies.deep_dpp_study compare --dofs 5,10 --learning-rate deep_dpp=3e-3,deep_fqi=1e-3 --out docs/results/deep/compare
  # 3. the bottle cap with touch (32-D, 625 actions; §5.3.1's T = 10, I = 10, J = 50) on the
  #    seeds 5-9 that KDPP's cap search held out (docs/results/hand.md), η = η_explore = 10
  #    as found for KDPP there; the deep settings are step 1's, unchanged
  python -m scripts.studies.deep_dpp_study cap --seeds 5-9 --out docs/results/deep/cap
  # 4. speed and memory at n = 40 (the thesis's I = 10, J = 100): 1 and 100 vmapped runs
  python -m scripts.studies.deep_dpp_study bench --dof 40 --batch 1,100 --iterations 2 --json docs/results/deep/bench_cpu.json

Every cell is one vmapped call over seeds (and learning rates); the wall time per
iteration is the compiled call's time (compilation apart) divided by T, for the whole
batch of seeds. KDPP uses the library's `default` preset (docs/results/chapter5.md); the deep
learners use the preset's η, η_explore and γ and their own `DeepConfig`.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

from dpp_jax.xla_flags import configure_cpu

configure_cpu()

import numpy as np  # noqa: E402

import envs_mjx  # noqa: E402
from dpp_jax.learners import deep_dpp, deep_fqi, kdpp  # noqa: E402
from scripts.studies.presets import get_preset  # noqa: E402
from scripts.studies.tables import device_name, plot_learning_curves, summarise_runs, write_json  # noqa: E402
from dpp_jax.sweep import make_sweep, timed_sweep  # noqa: E402
from dpp_jax.train import make_train  # noqa: E402

# Tuning variants: name -> DeepConfig overrides (docs/results/deep_dpp.md discusses them).
VARIANTS = {
  "norm+mse": dict(steps=200),  # per-iteration target normalisation, squared error
  "raw+mse": dict(target_norm="none", steps=200),  # the raw targets
  "norm+huber": dict(loss="huber", steps=200),
  "norm+mse+1000steps": dict(steps=1000),  # the library's defaults
}
DIAGNOSTICS = ("target_std", "action_gap", "action_gap_max", "fit_rmse", "bellman_error")


def _ints(text):
  if "-" in text and "," not in text:
    lo, hi = map(int, text.split("-"))
    return list(range(lo, hi + 1))
  return [int(v) for v in text.split(",") if v]


def _floats(text):
  return [float(v) for v in text.split(",") if v]


def run_cell(env, learner, train_cfg, base, seeds, grid=None, env_params=None):
  """One compiled, vmapped call over seeds (x grid). Returns (metrics [B, T], sweep, seconds)."""
  sweep = make_sweep(base, seeds, grid)
  _, metrics, seconds = timed_sweep(make_train(env, learner, train_cfg, env_params), sweep)
  return metrics, sweep, seconds


def _diagnostics(metrics):
  """Medians over runs of the diagnostic metrics at a few iterations (first, middle, last)."""
  out = {}
  for name in DIAGNOSTICS:
    if name in metrics:
      values = np.asarray(metrics[name], np.float64)
      T = values.shape[1]
      out[name] = {str(t): float(np.median(values[:, t])) for t in sorted({0, T // 2, T - 1})}
  return out


def _row(label, metrics, sweep_rows, seconds, num_iterations, **extra):
  summary = summarise_runs(metrics)
  return dict(label=label, **extra, **summary, compile_s=seconds["compile_s"], run_s=seconds["run_s"],
              s_per_iteration=seconds["run_s"] / num_iterations, diagnostics=_diagnostics(metrics))


def _print_header():
  print(f"{'cell':<34} {'runs':>4} {'ever':>5} {'final':>5} {'best r':>8} {'final r':>8} {'tgt std':>9} {'fit rmse':>9} "
        f"{'s/it':>6} {'compile':>7}")


def _print_row(row):
  d = row["diagnostics"]
  last = lambda name: list(d[name].values())[-1] if name in d else float("nan")  # noqa: E731
  best = row["best_test_reward_median"]
  print(f"{row['label']:<34} {row['runs']:>4} {row['success_ever']:>5.2f} {row['success_final']:>5.2f} "
        f"{best if best is not None else float('nan'):>8.2f} {row['test_reward_final_median']:>8.2f} "
        f"{last('target_std'):>9.1f} {last('fit_rmse'):>9.2f} {row['s_per_iteration']:>6.2f} {row['compile_s']:>7.1f}",
        flush=True)


def plot_diagnostics(path, rows, dof):
  """Per iteration, medians over seeds: target spread, action gap, fit residual / spread."""
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
  for row in rows:
    c = row["curves"]
    if "target_std" in c:
      axes[0].plot(c["target_std"], label=row["algo"])
    if "action_gap" in c:
      axes[1].plot(c["action_gap"], label=row["algo"])
    if "fit_rmse" in c:
      axes[2].plot(np.asarray(c["fit_rmse"]) / np.maximum(np.asarray(c["target_std"]), 1e-9), label=row["algo"])
  for ax, title in zip(axes, ("target std (over the buffer)", "mean action gap max−min Ψ (or Q)", "fit RMSE / target std")):
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("iteration")
    ax.legend(fontsize=7)
  axes[0].set_yscale("log")
  axes[1].set_yscale("log")
  fig.suptitle(f"{dof}-DOF reacher: numerics diagnostics (medians over seeds)", fontsize=10)
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)


def _env(dof):
  # Absolute angles at n < 20 (the 2-DOF target needs them); relative from 20 on, where no
  # 100-step rollout can succeed with absolute ones (envs_mjx.reacher.success_step_bound).
  angles = "relative" if dof >= 20 else "absolute"
  return envs_mjx.make_env("reacher", dof=dof, angles=angles, kinematics="analytic")


def _train_cfg(dof, iterations):
  return dataclasses.replace(get_preset("default", dof).train, iterations=iterations)


def tune(args):
  os.makedirs(args.out, exist_ok=True)
  env, cfg = _env(args.dof), _train_cfg(args.dof, args.iterations)
  base = get_preset("default", args.dof).hparams
  rates = _floats(args.learning_rates)
  rows, curves, labels = [], {}, []
  _print_header()
  variants = [v for v in args.variants.split(",") if v]
  for algo in args.algos.split(","):
    make = {"deep_dpp": deep_dpp, "deep_fqi": deep_fqi}[algo]
    for variant in variants:
      learner = make(env.spec, **VARIANTS[variant])
      metrics, sweep, seconds = run_cell(env, learner, cfg, base, _ints(args.seeds), {"learning_rate": rates})
      for lr in rates:
        idx = [i for i, g in enumerate(sweep.grid) if g["learning_rate"] == lr]
        sub = {k: np.asarray(v)[idx] for k, v in metrics.items()}
        label = f"{algo} {variant} lr={lr:g}"
        row = _row(label, sub, None, seconds, cfg.iterations, algo=algo, variant=variant, learning_rate=lr,
                   seeds=_ints(args.seeds), config=dataclasses.asdict(learner.config))
        rows.append(row)
        _print_row(row)
        for k, v in sub.items():
          curves.setdefault(k, []).append(v)
        labels += [label] * len(idx)
  stacked = {k: np.concatenate(v) for k, v in curves.items() if k in ("test_reward", "success")}
  plot_learning_curves(os.path.join(args.out, f"tune_{args.dof}dof.png"), stacked, labels,
                       title=f"deep learners, {args.dof}-DOF reacher (absolute), tuning seeds {args.seeds}",
                       success_threshold=env.spec.success_threshold)
  write_json(os.path.join(args.out, "tune.json"), dict(
    command="tune", dof=args.dof, iterations=cfg.iterations, rollouts=cfg.rollouts, steps=cfg.steps,
    device=device_name(), hparams={k: float(v) for k, v in base._asdict().items()}, rows=rows))


def compare(args):
  os.makedirs(args.out, exist_ok=True)
  seeds = _ints(args.seeds)
  deep_options = dict(steps=args.deep_steps)
  rows = []
  _print_header()
  for dof in _ints(args.dofs):
    env, cfg = _env(dof), _train_cfg(dof, args.iterations)
    preset = get_preset("default", dof)
    all_metrics, labels = {}, []
    for algo in args.algos.split(","):
      if algo == "kdpp":
        learner, base = kdpp(env.spec, **preset.learner), preset.hparams
      else:
        make = {"deep_dpp": deep_dpp, "deep_fqi": deep_fqi}[algo]
        rate = dict(pair.split("=") for pair in args.learning_rate.split(","))[algo]
        learner, base = make(env.spec, **deep_options), preset.hparams._replace(learning_rate=float(rate))
      metrics, _, seconds = run_cell(env, learner, cfg, base, seeds)
      row = _row(f"{dof}-DOF {algo}", metrics, None, seconds, cfg.iterations, dof=dof, algo=algo, seeds=seeds,
                 iterations=cfg.iterations, rollouts=cfg.rollouts, steps=cfg.steps,
                 hparams={k: float(v) for k, v in base._asdict().items()},
                 config=dataclasses.asdict(learner.config),
                 curves={k: np.median(np.asarray(metrics[k], np.float64), axis=0).tolist()
                         for k in ("test_reward", "success", *DIAGNOSTICS) if k in metrics})
      rows.append(row)
      _print_row(row)
      for k in ("test_reward", "success"):
        all_metrics.setdefault(k, []).append(np.asarray(metrics[k]))
      labels += [algo] * len(seeds)
    stacked = {k: np.concatenate(v) for k, v in all_metrics.items()}
    plot_learning_curves(os.path.join(args.out, f"compare_{dof}dof.png"), stacked, labels,
                         title=f"{dof}-DOF reacher (absolute angles), seeds {args.seeds}, T={cfg.iterations}",
                         success_threshold=env.spec.success_threshold)
    plot_diagnostics(os.path.join(args.out, f"diagnostics_{dof}dof.png"), [r for r in rows if r["dof"] == dof], dof)
    write_json(os.path.join(args.out, "compare.json"), dict(command="compare", device=device_name(), rows=rows))


def cap_study(args):
  """The deep learners on the bottle cap with touch, beside KDPP's row of the same seeds."""
  from dpp_jax.env import StepOnce
  from scripts.studies import cap
  from dpp_jax.train import TrainConfig
  from scripts.studies.hand_tasks import cap_params, task_env

  os.makedirs(args.out, exist_ok=True)
  seeds = _ints(args.seeds)
  env = StepOnce(task_env("cap", touch=True))
  params = cap_params(env, 1.0, 1.0)
  cfg = TrainConfig(iterations=args.iterations, rollouts=10, steps=50)
  base = cap.study_hparams("default", eta=args.eta, eta_explore=args.eta, state_bandwidth=2.0)
  rows, all_metrics, labels = [], {}, []
  _print_header()
  for algo in args.algos.split(","):
    if algo == "kdpp":  # the searched cap setting (docs/results/hand.md): default preset, ρ_s = 2, C = T·I·J
      learner, hp = kdpp(env.spec, **cap.learner_settings("default", cfg)), base
    else:
      rate = dict(pair.split("=") for pair in args.learning_rate.split(","))[algo]
      make = {"deep_dpp": deep_dpp, "deep_fqi": deep_fqi}[algo]
      learner, hp = make(env.spec, steps=args.deep_steps), base._replace(learning_rate=float(rate))
    metrics, _, seconds = run_cell(env, learner, cfg, hp, seeds, env_params=params)
    rotation = cap.rotation_degrees(metrics["test_reward"], 1.0)
    row = _row(f"cap touch {algo}", metrics, None, seconds, cfg.iterations, algo=algo, seeds=seeds,
               iterations=cfg.iterations, rollouts=cfg.rollouts, steps=cfg.steps,
               hparams={k: float(v) for k, v in hp._asdict().items()}, config=dataclasses.asdict(learner.config),
               rotation_final_deg=rotation[:, -1].tolist(), rotation_best_deg=rotation.max(axis=1).tolist(),
               curves={"rotation_deg_mean": rotation.mean(axis=0).tolist(),
                       **{k: np.median(np.asarray(metrics[k], np.float64), axis=0).tolist()
                          for k in ("success", *DIAGNOSTICS) if k in metrics}})
    rows.append(row)
    _print_row(row)
    print(f"   rotation at T per seed: {', '.join(f'{r:.0f}' for r in rotation[:, -1])} deg; "
          f"best: {', '.join(f'{r:.0f}' for r in rotation.max(axis=1))} deg", flush=True)
    for k in ("test_reward", "success"):
      all_metrics.setdefault(k, []).append(np.asarray(metrics[k]))
    labels += [algo] * len(seeds)
    write_json(os.path.join(args.out, "cap.json"), dict(command="cap", device=device_name(), rows=rows))
  stacked = {k: np.concatenate(v) for k, v in all_metrics.items()}
  plot_learning_curves(os.path.join(args.out, "cap_touch.png"), stacked, labels,
                       title=f"bottle cap with touch, seeds {args.seeds}, T={cfg.iterations}",
                       success_threshold=env.spec.success_threshold)


def bench(args):
  """Seconds per iteration, samples per second and XLA's memory figures per run, at one n."""
  import jax

  env = _env(args.dof)
  preset = get_preset("thesis", args.dof)
  cfg = dataclasses.replace(preset.train, iterations=args.iterations)
  rows = []
  print(f"{'learner':>9} {'B':>4} {'compile s':>9} {'s/iter':>8} {'samples/s':>10} {'MB/run':>8}  (n={args.dof}, "
        f"T={cfg.iterations}, I={cfg.rollouts}, J={cfg.steps}, {device_name()})", flush=True)
  for algo in args.algos.split(","):
    if algo == "kdpp":
      learner, hp = kdpp(env.spec, **preset.learner), preset.hparams
    else:
      make = {"deep_dpp": deep_dpp, "deep_fqi": deep_fqi}[algo]
      learner, hp = make(env.spec, steps=args.deep_steps), preset.hparams._replace(learning_rate=3e-3)
    train = make_train(env, learner, cfg)
    for batch in _ints(args.batch):
      sweep = make_sweep(hp, range(batch))
      start = time.perf_counter()
      compiled = jax.jit(jax.vmap(train)).lower(sweep.keys, sweep.hparams).compile()
      compile_s = time.perf_counter() - start
      memory = compiled.memory_analysis()
      total = sum(getattr(memory, f, 0) for f in ("argument_size_in_bytes", "output_size_in_bytes",
                                                  "temp_size_in_bytes")) if memory is not None else float("nan")
      # XLA's figure before running: a program that would not fit the memory is reported, not run.
      fits = not total > args.max_run_gb * 2**30
      run_s = float("nan")
      if fits:
        start = time.perf_counter()
        jax.block_until_ready(compiled(sweep.keys, sweep.hparams))
        run_s = time.perf_counter() - start
      row = dict(algo=algo, dof=args.dof, batch=batch, iterations=cfg.iterations, rollouts=cfg.rollouts,
                 steps=cfg.steps, compile_s=compile_s, run_s=run_s, s_per_iteration=run_s / cfg.iterations,
                 samples_per_s=batch * cfg.iterations * cfg.samples_per_iteration / run_s,
                 bytes_per_run=total / batch, ran=fits, device=device_name(),
                 config=dataclasses.asdict(learner.config))
      rows.append(row)
      print(f"{algo:>9} {batch:>4} {compile_s:>9.1f} {row['s_per_iteration']:>8.2f} {row['samples_per_s']:>10.0f} "
            f"{row['bytes_per_run'] / 2**20:>8.1f}" + ("" if fits else f"  (not run: {total / 2**30:.1f} GB > "
                                                            f"--max-run-gb {args.max_run_gb})"), flush=True)
      if args.json:
        write_json(args.json, dict(command="bench", rows=rows))


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  sub = p.add_subparsers(dest="command", required=True)
  t = sub.add_parser("tune", help="choose the deep learners' settings (seeds 0-3)")
  t.add_argument("--dof", type=int, default=5)
  t.add_argument("--seeds", default="0-3")
  t.add_argument("--iterations", type=int, default=30)
  t.add_argument("--algos", default="deep_dpp")
  t.add_argument("--variants", default=",".join(VARIANTS))
  t.add_argument("--learning-rates", default="3e-4,1e-3,3e-3")
  t.add_argument("--out", default="docs/results/deep/tune")
  c = sub.add_parser("compare", help="report Deep DPP vs KDPP vs deep FQI (seeds 10-14)")
  c.add_argument("--dofs", default="5,10")
  c.add_argument("--seeds", default="10-14")
  c.add_argument("--iterations", type=int, default=30)
  c.add_argument("--algos", default="deep_dpp,kdpp,deep_fqi")
  c.add_argument("--learning-rate", default="deep_dpp=3e-3,deep_fqi=1e-3",
                 help="per deep learner, ALGO=RATE,... (default: the tuned ones, docs/results/deep_dpp.md)")
  c.add_argument("--deep-steps", type=int, default=1000, help="optimiser steps per iteration of the deep learners")
  c.add_argument("--out", default="docs/results/deep/compare")
  k = sub.add_parser("cap", help="the bottle cap with touch: the deep learners (and kdpp if asked)")
  k.add_argument("--seeds", default="5-9")
  k.add_argument("--iterations", type=int, default=10)
  k.add_argument("--algos", default="deep_dpp,deep_fqi")
  k.add_argument("--eta", type=float, default=10.0, help="η = η_explore (KDPP's cap search: 10)")
  k.add_argument("--learning-rate", default="deep_dpp=3e-3,deep_fqi=1e-3")
  k.add_argument("--deep-steps", type=int, default=1000)
  k.add_argument("--out", default="docs/results/deep/cap")
  b = sub.add_parser("bench", help="seconds per iteration and memory per run, deep_dpp beside kdpp")
  b.add_argument("--dof", type=int, default=40)
  b.add_argument("--batch", default="1,100")
  b.add_argument("--iterations", type=int, default=2)
  b.add_argument("--algos", default="deep_dpp,kdpp")
  b.add_argument("--deep-steps", type=int, default=1000)
  b.add_argument("--max-run-gb", type=float, default=16.0,
                 help="compile, but do not run, a program whose XLA memory figure exceeds this (GB)")
  b.add_argument("--json", help="write the rows here")
  args = p.parse_args(argv)
  {"tune": tune, "compare": compare, "cap": cap_study, "bench": bench}[args.command](args)


if __name__ == "__main__":
  main()
