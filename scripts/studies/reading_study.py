"""The reading study of chapter 5: which reading of the text makes KDPP learn (issue 15).

The thesis leaves choices open that change what KDPP learns. Each is an axis here:
  - static (one compiled, vmapped program per combination): the learner (kdpp, klspi,
    klspe), n, the angle convention (relative / absolute), the regulariser's scale
    (σ²·N of Alg. 4 line 13 or σ² of eqs. 5.1–5.3, `KernelConfig.regularizer`) and the
    prior (`KernelConfig.prior`);
  - dynamic (vmapped in the same program): every `HParams` field given as a comma list,
    e.g. ``--action-bandwidth 1,11.43`` (11.43 = 1/0.0875: a kernel on the raw radian
    increments with ρ = 1, §5.2.1) or ``--state-bandwidth`` scaled with √n.
(`KernelConfig.ridge_centre` and `min_pivot_ratio`, two axes of earlier rounds, left the
library after them; their rows are in docs/results/chapter5.md, run at commit e782bfb or before.)
The base settings are a preset's (``--preset thesis``: §5.2.1's values). Every grid point
runs `--seeds` seeds from `--seed-offset`, so settings chosen on seeds 0–9 are reported on
fresh seeds with ``--seed-offset 100``. Each static combination's rows are appended to
`--json` (JSON lines) as soon as it finishes.

  python -m scripts.studies.reading_study --dofs 5 --angles absolute --regularizer sigma2_n,sigma2 \
      --prior zero,mean --action-bandwidth 1,11.43 --seeds 10 --json runs/reading.jsonl
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import os
import sys
import time

from dpp_jax.xla_flags import configure_cpu

configure_cpu()

import jax  # noqa: E402
import numpy as np  # noqa: E402

import envs_mjx  # noqa: E402
from dpp_jax.cli import HPARAM_FLAGS, _float_list  # noqa: E402
from dpp_jax.learners import make_learner  # noqa: E402
from scripts.studies.presets import get_preset  # noqa: E402
from scripts.studies.tables import device_name, markdown_table, summarise_grid  # noqa: E402
from dpp_jax.sweep import make_sweep, run_sweep  # noqa: E402
from dpp_jax.train import make_train  # noqa: E402


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--algos", default="kdpp", help="comma list of kdpp, klspi, klspe")
  p.add_argument("--dofs", default="5")
  p.add_argument("--angles", default="absolute", help="comma list of relative, absolute")
  p.add_argument("--regularizer", default="sigma2_n", help="comma list of sigma2_n, sigma2")
  p.add_argument("--prior", default=None, help="comma list of zero, mean, min (default: the preset's)")
  p.add_argument("--preset", default="thesis")
  p.add_argument("--capacity", type=int, default=None, help="dictionary capacity (default: the preset's)")
  p.add_argument("--kinematics", default="analytic")
  p.add_argument("--iterations", type=int, default=None, help="override T")
  p.add_argument("--stop-at-success", action="store_true", help="the thesis's protocol (TrainConfig.stop_at_success)")
  p.add_argument("--seeds", type=int, default=10)
  p.add_argument("--seed-offset", type=int, default=0)
  p.add_argument("--json", help="append one JSON line per grid point to this file (required to run)")
  p.add_argument("--markdown", help="comma list of JSON-lines files: print them as one Markdown table and exit")
  p.add_argument("--save-metrics", help="directory: the per-iteration metrics of each static combination as .npz")
  for flag, field in HPARAM_FLAGS.items():
    p.add_argument(f"--{flag}", type=_float_list, default=None, help=f"{field} (comma list: vmapped grid)")
  p.add_argument("--x64", action="store_true", help="run in float64 (is float32 what limits a reading?)")
  args = p.parse_args(argv)
  if args.markdown:
    rows = [json.loads(line) for path in args.markdown.split(",") for line in open(path) if line.strip()]
    print(markdown_table(rows, TABLE_COLUMNS))
    return
  if not args.json:
    p.error("--json is required to run a study")
  if args.x64:
    jax.config.update("jax_enable_x64", True)

  grid = {f: getattr(args, f) for f in HPARAM_FLAGS.values() if getattr(args, f) is not None}
  statics = itertools.product(args.algos.split(","), map(int, args.dofs.split(",")), args.angles.split(","),
                              args.regularizer.split(","), (args.prior or "").split(","))
  for algo, dof, angles, regularizer, prior in statics:
    preset = get_preset(args.preset, dof)
    cfg = dataclasses.replace(preset.train, iterations=args.iterations or preset.train.iterations,
                              stop_at_success=args.stop_at_success)
    options = dict(preset.learner, regularizer=regularizer)
    if prior:
      options["prior"] = prior
    if args.capacity:
      options["capacity"] = args.capacity
    env = envs_mjx.make_env("reacher", dof=dof, angles=angles, kinematics=args.kinematics)
    learner = make_learner(algo, env.spec, **options)
    sweep = make_sweep(preset.hparams, seeds=range(args.seed_offset, args.seed_offset + args.seeds), grid=grid)
    start = time.perf_counter()
    _, metrics = run_sweep(make_train(env, learner, cfg), sweep)
    metrics = jax.device_get(metrics)
    seconds = time.perf_counter() - start
    static = dict(algo=algo, dof=dof, angles=angles, preset=args.preset, seeds=args.seeds,
                  seed_offset=args.seed_offset, iterations=cfg.iterations, rollouts=cfg.rollouts,
                  stop_at_success=cfg.stop_at_success, seconds=round(seconds, 1), device=device_name(),
                  dtype="float64" if args.x64 else "float32", **options)
    rows = [dict(static, **row) for row in summarise_grid(metrics, sweep)]
    if args.save_metrics:
      os.makedirs(args.save_metrics, exist_ok=True)
      name = f"{algo}_{dof}_{angles}_{regularizer}_{options['prior']}_s{args.seed_offset}{'_x64' if args.x64 else ''}.npz"
      np.savez_compressed(os.path.join(args.save_metrics, name), seeds=np.asarray(sweep.seeds),
                          grid=json.dumps(sweep.grid), **{k: np.asarray(v) for k, v in metrics.items()})
    with open(args.json, "a") as f:
      for row in rows:
        f.write(json.dumps(row) + "\n")
    print(f"# {algo} n={dof} {angles} {regularizer} prior={options['prior']}: {sweep.size} runs, {seconds:.0f} s",
          file=sys.stderr, flush=True)
    for row in rows:
      print(_format(row), flush=True)


# "–" in a grid column: the preset's value (thesis: TOL 0.025, 0.05 from 20 DOF; η_explore 0.01).
TABLE_COLUMNS = (("algo", "algo"), ("n", "dof"), ("angles", "angles"), ("λ", "regularizer"), ("prior", "prior"),
                 ("centre", "ridge_centre"), ("ρ_a", "grid.action_bandwidth"), ("ρ_s", "grid.state_bandwidth"), ("TOL", "grid.tol"),
                 ("η", "grid.eta"), ("η_x", "grid.eta_explore"),
                 ("C", "capacity"), ("dtype", "dtype"), ("seeds", "seed_offset"), ("runs", "runs"),
                 ("success ever", "success_ever"), ("success final", "success_final"),
                 ("first", "first_success_mean"), ("dict", "dict_final_mean"), ("full", "dictionary_full_runs"),
                 ("jitter", "jitter_runs"), ("nan", "nan_runs"), ("div", "diverged_runs"), ("best r", "best_test_reward_median"),
                 ("final r", "test_reward_final_median"), ("s", "seconds"))


def _format(row) -> str:
  point = " ".join(f"{k}={v:g}" for k, v in row["grid"].items())
  first = "-" if row["first_success_mean"] is None else f"{row['first_success_mean']:.1f}"
  return (f"{row['algo']:>5} n={row['dof']:<2} {row['angles']:>8} {row['regularizer']:>8} {row['prior']:>4} {point:<28} "
          f"ever {row['success_ever']:.2f} final {row['success_final']:.2f} first {first:>5} "
          f"dict {row['dict_final_mean']:7.1f} full {row['dictionary_full_runs']:>2} nan {row['nan_runs']:>2} "
          f"jitter {row['jitter_runs']:>2} div {row.get('diverged_runs', 0):>2} best {row['best_test_reward_median']:8.2f}")


if __name__ == "__main__":
  main()
