"""Chapter 5 on the thesis's task (issue 33): choose on seeds 0–9, report on fresh seeds, one compile.

The reacher with relative (joint) angles, the `thesis` reading otherwise (λ = σ², zero
prior, §5.2.1's γ, σ, η, T, I, J). For one n and one set of static settings (capacity,
dtype, stopping protocol) ONE program of K runs is compiled; hyperparameters and keys are
its inputs, so the choosing grid (every grid point × seeds 0–9) and the chosen row's fresh
seeds go through the same program in calls of K runs, the last one padded with copies.
Compiling dominates on the card (minutes at n = 20), so this pays it once per n.

The choice is made on the choosing seeds only, by the rule `choose` states, before any
fresh run starts; `--choice FILE` reads another process's choice instead (a second
program, e.g. with `--stop-at-success`, waits for the first's choice and runs the same
fresh seeds; with `--choose-seeds` it also runs the grid on the choosing seeds, for the
record). Each cell's row goes to OUT/rows.jsonl as soon as its call returns; the
per-iteration metrics of each phase to OUT/<phase>.npz.

  python -m scripts.studies.ch5_relative --dof 5 --capacity 2048 --x64 --action-bandwidth 3,11.43 \
      --state-bandwidth 0.7,1,1.5 --tol 0.025,0.05,0.1 --eta-explore 0.003,0.01,0.03,0.1 \
      --chunk 120 --fresh-seeds 120 --out /tmp/res/ch5_5
  python -m scripts.studies.ch5_relative --markdown OUT/rows.jsonl[,MORE.jsonl]   # the rows as one table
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
from dpp_jax.learners import KernelExecution, make_learner  # noqa: E402
from scripts.studies.presets import get_preset  # noqa: E402
from dpp_jax.resources import available_bytes, compiled_memory_bytes  # noqa: E402
from scripts.studies.tables import device_name, summarise_grid  # noqa: E402
from dpp_jax.sweep import config_sweep  # noqa: E402
from dpp_jax.train import make_train  # noqa: E402


def first_success_sizes(metrics) -> dict:
  """Per cell: the dictionary's size at each successful run's first success (what the
  stopping protocol would keep) and the iteration of that success."""
  success = np.asarray(metrics["success"], bool)
  ever = success.any(axis=1)
  first = np.argmax(success, axis=1)
  out = dict(first_success_iterations=first[ever].tolist())
  if "dictionary_size" in metrics:
    size = np.asarray(metrics["dictionary_size"])[np.flatnonzero(ever), first[ever]]
    out.update(dict_at_first_success_mean=float(size.mean()) if size.size else None,
               dict_at_first_success_median=float(np.median(size)) if size.size else None,
               dict_final_median=float(np.median(np.asarray(metrics["dictionary_size"])[:, -1])))
  return out


def choose(rows: list[dict], slack: float) -> dict:
  """The rule, on the choosing seeds: the cells whose success ever is within `slack` of the
  best (0.1 = one run of 10, the resolution of 10 seeds), then the smallest median
  dictionary at first success (the thesis's second goal), then the larger success at the
  last iteration."""
  best = max(r["success_ever"] for r in rows)
  near = [r for r in rows if r["success_ever"] >= best - slack - 1e-9]
  key = lambda r: (r["dict_at_first_success_median"] if r["dict_at_first_success_median"] is not None else np.inf,  # noqa: E731
                   -r["success_final"], -r["success_ever"])
  return min(near, key=key)


# The README's table: (header, key); "grid.NAME" is a swept value, "–" the preset's.
TABLE_COLUMNS = (("phase", "phase"), ("ρ_a", "grid.action_bandwidth"), ("ρ_s", "grid.state_bandwidth"),
                 ("TOL", "grid.tol"), ("η_x", "grid.eta_explore"), ("C", "capacity"), ("dtype", "dtype"),
                 ("stop", "stop_at_success"), ("seeds", "seeds"), ("runs", "runs"), ("success ever", "success_ever"),
                 ("success final", "success_final"), ("first (median)", "first_success_median"),
                 ("dict at first success (median)", "dict_at_first_success_median"), ("dict final (mean)", "dict_final_mean"),
                 ("dict final (max)", "dict_final_max"), ("full", "dictionary_full_runs"), ("div", "diverged_runs"),
                 ("nan", "nan_runs"), ("jitter", "jitter_runs"))


def main(argv=None):
  if argv is None and len(sys.argv) > 2 and sys.argv[1] == "--markdown":  # print rows.jsonl files as one table
    from dpp_jax.results import markdown_table

    rows = [json.loads(line) for path in sys.argv[2].split(",") for line in open(path) if line.strip()]
    print(markdown_table(rows, TABLE_COLUMNS))
    return
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--dof", type=int, required=True)
  p.add_argument("--angles", default="relative")
  p.add_argument("--algo", default="kdpp")
  p.add_argument("--preset", default="thesis")
  p.add_argument("--kinematics", default="analytic")
  p.add_argument("--capacity", type=int, required=True)
  p.add_argument("--buckets", type=int, default=None, help="KernelExecution.buckets (default: the library's)")
  p.add_argument("--iterations", type=int, default=None)
  p.add_argument("--stop-at-success", action="store_true")
  p.add_argument("--x64", action="store_true")
  p.add_argument("--chunk", type=int, required=True, help="K, runs per compiled call (the most, with --per-run-gib)")
  p.add_argument("--per-run-gib", type=float, default=None,
                 help="a run's memory (GiB): K = min(--chunk, what fits headroom × the free memory)")
  p.add_argument("--choose-seeds", type=int, default=10, help="seeds 0.. of the choosing grid (0: no choosing phase)")
  p.add_argument("--slack", type=float, default=0.1, help="choose: success-ever slack before the dictionary decides")
  p.add_argument("--fresh-seeds", type=int, default=0)
  p.add_argument("--fresh-offset", type=int, default=1000)
  p.add_argument("--choice", help="read the chosen cell (JSON) from this file, waiting for it, instead of choosing")
  p.add_argument("--choice-wait", type=float, default=400.0, help="seconds to wait for --choice")
  p.add_argument("--deadline", type=float, default=1e9, help="seconds from start after which no choosing call starts")
  p.add_argument("--fresh-deadline", type=float, default=1e9, help="seconds from start after which no fresh call starts")
  p.add_argument("--order", default=None, help="comma list of grid fields, slowest first after tol")
  p.add_argument("--headroom", type=float, default=0.9)
  p.add_argument("--plan-only", action="store_true", help="compile, print XLA's memory estimate, exit")
  p.add_argument("--out", required=True)
  for flag, field in HPARAM_FLAGS.items():
    p.add_argument(f"--{flag}", type=_float_list, default=None, help=f"{field} (comma list: the choosing grid)")
  args = p.parse_args(argv)
  t_start = time.perf_counter()
  if args.x64:
    jax.config.update("jax_enable_x64", True)
  os.makedirs(args.out, exist_ok=True)
  log = lambda msg: print(f"[{time.perf_counter() - t_start:6.0f}s n={args.dof}] {msg}", file=sys.stderr, flush=True)  # noqa: E731

  preset = get_preset(args.preset, args.dof)
  cfg = dataclasses.replace(preset.train, iterations=args.iterations or preset.train.iterations,
                            stop_at_success=args.stop_at_success)
  options = dict(preset.learner, capacity=args.capacity)
  if args.buckets is not None:
    options["execution"] = KernelExecution(buckets=args.buckets)
  env = envs_mjx.make_env("reacher", dof=args.dof, angles=args.angles, kinematics=args.kinematics)
  learner = make_learner(args.algo, env.spec, **options)
  train = make_train(env, learner, cfg)
  grid = {f: getattr(args, f) for f in HPARAM_FLAGS.values() if getattr(args, f) is not None}
  # TOL slowest and descending: a call's capacity bucket is its largest dictionary, so calls
  # of one TOL, the coarse ones first, stay in the small buckets longest (and a deadline
  # drops the finest TOL's cells first); then --order, then the rest.
  order = [n for n in ["tol"] + (args.order.split(",") if args.order else []) if n in grid]
  names = list(dict.fromkeys(order + list(grid)))
  if "tol" in grid:
    grid["tol"] = sorted(grid["tol"], reverse=True)
  configs = [dict(zip(names, point)) for point in itertools.product(*(grid[n] for n in names))] or [{}]
  static = dict(algo=args.algo, dof=args.dof, angles=args.angles, preset=args.preset, iterations=cfg.iterations,
                rollouts=cfg.rollouts, steps=cfg.steps, stop_at_success=cfg.stop_at_success, device=device_name(),
                jax=jax.__version__, dtype="float64" if args.x64 else "float32", **options)

  fn = jax.jit(jax.vmap(lambda key, hp: train(key, hp)[1]))  # metrics only: no [C, C] states copied out
  probe = config_sweep(preset.hparams, [configs[0]], list(range(args.chunk)))
  available, where = available_bytes()
  if os.environ.get("JOB_GIB"):  # scripts/run_parallel.py's share of the card for this job
    share = float(os.environ["JOB_GIB"]) * 2**30
    available, where = (share, f"the job's share of {where}") if available is None or share < available else (available, where)
  chunk = args.chunk
  if args.per_run_gib and available:
    chunk = max(1, min(chunk, int(args.headroom * available / (args.per_run_gib * 2**30))))
  while True:
    t0 = time.perf_counter()
    compiled = fn.lower(probe.keys[:chunk], jax.tree.map(lambda x: x[:chunk], probe.hparams)).compile()
    compile_s = time.perf_counter() - t0
    mem = compiled_memory_bytes(compiled)
    peak = mem.get("peak_estimate")
    log(f"compiled K={chunk} in {compile_s:.0f}s; XLA peak {peak and peak / 2**30:.3g} GiB of "
        f"{available and available / 2**30:.3g} GiB ({where})")
    if args.plan_only or available is None or peak is None or peak <= args.headroom * available or chunk == 1:
      break
    chunk = max(1, int(chunk * args.headroom * available / peak))
  static.update(chunk=chunk, compile_s=round(compile_s, 1), peak_gib=peak and round(peak / 2**30, 2))
  with open(os.path.join(args.out, "plan.json"), "w") as f:
    json.dump(dict(static, memory=mem, available=available, where=where), f)
  if args.plan_only:
    return

  def run_cells(phase: str, cells: list[dict], seeds: list[int], deadline: float = 1e9) -> list[dict]:
    """Every cell × seeds in calls of `chunk` runs (a call holds whole cells where it can);
    appends each finished cell's row to rows.jsonl."""
    sweep = config_sweep(preset.hparams, cells, seeds)
    total, parts, rows, done_runs = sweep.size, [], [], 0
    for first in range(0, total, chunk):
      if time.perf_counter() - t_start > deadline:
        log(f"{phase}: deadline reached after {first} of {total} runs")
        break
      index = np.minimum(np.arange(first, first + chunk), total - 1)
      t0 = time.perf_counter()
      metrics = jax.device_get(compiled(sweep.keys[index], jax.tree.map(lambda x: x[index], sweep.hparams)))
      seconds = time.perf_counter() - t0
      real = min(chunk, total - first)
      parts.append({k: np.asarray(v)[:real] for k, v in metrics.items()})
      done_runs = first + real
      log(f"{phase}: runs {first}..{done_runs - 1} of {total} in {seconds:.1f}s")
    if not parts:
      return []
    metrics = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    whole = done_runs if len(cells) == 1 else (done_runs // len(seeds)) * len(seeds)  # complete cells only
    metrics = {k: v[:whole] for k, v in metrics.items()}
    sub = sweep._replace(grid=sweep.grid[:whole], seeds=sweep.seeds[:whole])
    np.savez_compressed(os.path.join(args.out, f"{phase}.npz"), seeds=np.asarray(sub.seeds),
                        grid=json.dumps(sub.grid), **{k: np.asarray(v) for k, v in metrics.items()})
    for row in summarise_grid(metrics, sub):
      idx = [i for i, g in enumerate(sub.grid) if g == row["grid"]]
      row.update(first_success_sizes({k: v[idx] for k, v in metrics.items()}))
      row = dict(static, phase=phase, seeds=f"{seeds[0]}-{seeds[min(len(seeds), whole) - 1]}", **row)
      rows.append(row)
      with open(os.path.join(args.out, "rows.jsonl"), "a") as f:
        f.write(json.dumps(row) + "\n")
      log(f"{phase} {row['grid']}: ever {row['success_ever']:.2f} final {row['success_final']:.2f} "
          f"first(med) {row['first_success_median']} dict@first(med) {row['dict_at_first_success_median']} "
          f"dict final mean {row['dict_final_mean']} max {row['dict_final_max']} full {row['dictionary_full_runs']} "
          f"div {row['diverged_runs']} nan {row['nan_runs']}")
    return rows

  chosen = configs[0]
  if args.choose_seeds:
    rows = run_cells("choose", configs, list(range(args.choose_seeds)), args.deadline)
    if not rows and not args.choice:
      log("no choosing cell finished: nothing to choose")
      return
    if not args.choice:
      chosen = choose(rows, args.slack)["grid"]
      with open(os.path.join(args.out, "choice.json.tmp"), "w") as f:
        json.dump(chosen, f)
      os.replace(os.path.join(args.out, "choice.json.tmp"), os.path.join(args.out, "choice.json"))
      log(f"chosen on seeds 0-{args.choose_seeds - 1}: {chosen}")
  if args.choice:  # another program's choice, on its choosing seeds
    waited = 0.0
    while not os.path.exists(args.choice) and waited < args.choice_wait:
      time.sleep(2.0)
      waited += 2.0
    if not os.path.exists(args.choice):
      log(f"no choice in {args.choice} after {waited:.0f}s")
      return
    chosen = json.load(open(args.choice))
    log(f"the choice of {args.choice}: {chosen}")
  if args.fresh_seeds:
    run_cells("fresh_stop" if args.stop_at_success else "fresh", [chosen],
              list(range(args.fresh_offset, args.fresh_offset + args.fresh_seeds)), args.fresh_deadline)
  log("done")


if __name__ == "__main__":
  main()
