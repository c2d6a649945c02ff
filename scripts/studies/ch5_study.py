"""Thesis chapter 5 studies (Figs. 5.2–5.8) as vmapped programs, one call per grid.

Three studies, each writing `<out>/<study>.json` (per-row summaries and the mean curves)
and PNG figures:

  dof   Figs. 5.2–5.4, 5.8: n ∈ --dofs × algorithm ∈ --algos, S seeds per cell, one
        vmapped call per (n, algorithm): mean test-reward curves with the 10–90% band,
        success rate, first successful iteration, dictionary size per iteration, mean
        Bellman error per iteration (eq. 5.10), and the greedy reaching trajectories of
        the final policies (Fig. 5.3's image).
  eta   Fig. 5.5: KDPP at one n over η values, the grid × seeds as ONE vmapped call.
  tol   Figs. 5.6–5.7: KDPP at one n over TOL values, ONE vmapped call under one
        dictionary capacity; per-run dictionary sizes and the runs whose dictionary filled.
  merge one dof study from several that ran disjoint seed ranges of the same cells
        (--inputs DIR,DIR,...): a cell too big for one call (KLSPI at 40 DOF × 100 seeds
        on one GPU) runs as --seeds 50 --seed-offset 0 and --seeds 50 --seed-offset 50,
        and the merge recomputes every summary from the runs' metrics (runs_*.npz).

  python -m scripts.studies.ch5_study dof --dofs 2,5,10,20,40 --algos kdpp,klspi,klspe --seeds 100
  python -m scripts.studies.ch5_study eta --dof 5 --values 1e-4,1e-3,1e-2,1e-1,1 --seeds 10
  python -m scripts.studies.ch5_study tol --dof 5 --values 0.005,0.01,0.025,0.05,0.1,0.2,0.5,1 --seeds 10
  python -m scripts.studies.ch5_study all --small        # the CI-sized version of all three
  python -m scripts.studies.ch5_study merge --inputs out/a,out/b --out out/ab

Settings come from a named preset (`--preset thesis|default`, dpp_jax/presets.py); every
row records the device, wall time (compile included) and the settings it ran with.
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
import numpy as np  # noqa: E402

import envs_mjx  # noqa: E402
from dpp_jax.learners import make_learner  # noqa: E402
from scripts.studies.presets import get_preset  # noqa: E402
from scripts.studies.tables import band_curves, device_name, plot_band_panels, pyplot, summarise_runs, write_json  # noqa: E402
from dpp_jax.sweep import make_sweep, planned_sweep, run_sweep  # noqa: E402
from dpp_jax.train import make_trainer, rollout  # noqa: E402

SMALL = dict(dofs="2,5", seeds=3, iterations=6, values_eta="0.001,0.01,0.1", values_tol="0.05,0.2,1")


def learner_kwargs(algo: str, preset) -> dict:
  """The preset's learner options that the algorithm takes (KLSPI/KLSPE have no DPP prior
  choice beyond what their config defines; all three share capacity and ridge)."""
  kw = dict(preset.learner)
  if algo != "kdpp":
    kw.pop("prior", None)
  return kw


def build(algo: str, dof: int, preset_name: str, angles: str, kinematics: str, iterations: int | None):
  preset = get_preset(preset_name, dof)
  cfg = preset.train if iterations is None else dataclasses.replace(preset.train, iterations=iterations)
  env = envs_mjx.make_env("reacher", dof=dof, angles=angles, kinematics=kinematics)
  learner = make_learner(algo, env.spec, **learner_kwargs(algo, preset))
  return preset, cfg, env, learner


def timed_sweep(trainer, sweep, keep_runs: int | None = None, memory_gb: float | None = None):
  """The sweep's runs: (states of the first `keep_runs`, metrics, timing and memory).

  On one device `dpp_jax.sweep.planned_sweep` compiles ahead of time (compilation and run
  timed apart) and splits the runs into calls that fit the device's memory, by XLA's
  estimate; over several devices the batch is sharded and only the total is measured."""
  start = time.perf_counter()
  if jax.device_count() > 1:
    states, metrics = run_sweep(trainer.train, sweep, shard=True)  # split over devices
    metrics = jax.device_get(metrics)
    total = time.perf_counter() - start
    return states, metrics, dict(seconds=total, compile_s=None, run_s=None, chunk=sweep.size, calls=1,
                                 bytes_per_run=None)
  available = None if memory_gb is None else int(memory_gb * 2**30)
  states, metrics, info = planned_sweep(trainer.train, sweep, keep_runs=keep_runs, available=available,
                                        where=None if memory_gb is None else "--memory-gb",
                                        report=lambda line: print(f"   {line}", flush=True))
  plan = info["plan"]
  return states, metrics, dict(seconds=time.perf_counter() - start, compile_s=info["compile_s"], run_s=info["run_s"],
                               chunk=plan.chunk, calls=plan.calls, bytes_per_run=plan.bytes_per_run)


def greedy_trajectories(env, learner, num_steps: int, states, hparams, runs: int):
  """Joint angles [runs, J + 1, n] of the greedy policy of the first `runs` final states."""
  params = env.default_params()

  def one(state, hp):
    logits_fn = lambda obs: learner.preferences(state.learner_state, hp, obs)  # noqa: E731
    traj, final = rollout(env, params, logits_fn, jax.random.PRNGKey(0), num_steps, greedy=True)
    return jax.numpy.concatenate([traj.obs, final.theta[None]], axis=0)

  picked = jax.tree.map(lambda x: x[:runs], (states, hparams))
  return np.asarray(jax.jit(jax.vmap(one))(*picked))


def arm_points(theta: np.ndarray, angles: str) -> np.ndarray:
  """Base, joint and tip positions [n + 1, 2] of angles θ [n] (links 1/n m)."""
  phi = np.cumsum(theta) if angles == "relative" else theta
  seg = np.stack([np.cos(phi), np.sin(phi)], axis=-1) / theta.shape[-1]
  return np.concatenate([np.zeros((1, 2)), np.cumsum(seg, axis=0)], axis=0)


def curves(metrics, index=None) -> dict:
  """Mean, 10% and 90% per iteration of the plotted metrics, over runs `index`."""
  return band_curves(metrics, ("test_reward", "success", "dictionary_size", "bellman_error"), index)


def plot_panels(path: str, groups: dict, metric: str, ylabel: str, title: str, log: bool = False, hline=None):
  """One panel per key of `groups` (key -> {label -> curve dict}), mean and 10–90% band."""
  plot_band_panels(path, groups, metric, ylabel, title, log=log, hline=hline)


def plot_trajectories(path: str, trajectories: dict, angles: str, target):
  """Fig. 5.3's image: end-effector paths and final arm poses of greedy policies."""
  plt = pyplot()
  keys = list(trajectories)
  fig, axes = plt.subplots(1, len(keys), figsize=(3.2 * len(keys), 3.2), squeeze=False)
  for ax, key in zip(axes[0], keys):
    for theta in trajectories[key]:
      pts = np.stack([arm_points(t, angles)[-1] for t in theta])
      ax.plot(pts[:, 0], pts[:, 1], lw=0.8, alpha=0.7)
      arm = arm_points(theta[-1], angles)
      ax.plot(arm[:, 0], arm[:, 1], "k-", lw=0.6, alpha=0.4)
    ax.plot(*target, "r*", ms=10)
    ax.set_aspect("equal")
    ax.set_xlim(-0.2, 1.05)
    ax.set_ylim(-0.6, 0.6)
    ax.set_title(str(key), fontsize=9)
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)


def print_row(row: dict):
  first = "-" if row["first_success_mean"] is None else f"{row['first_success_mean']:.1f}"
  print(f"{row['label']:>22} {row['runs']:>4} {row['success_ever']:>5.2f} {row['success_final']:>5.2f} {first:>6} "
        f"{row['dict_final_mean']:>7.1f} {row['dictionary_full_runs']:>4} {row['best_test_reward_median']:>9.2f} "
        f"{row['test_reward_final_median']:>9.2f} {row['seconds']:>7.1f} {_opt(row['compile_s']):>7} {_opt(row['run_s']):>7} "
        f"{_mb(row.get('bytes_per_run')):>7} {row.get('calls') or '-':>5}",
        flush=True)


def _mb(nbytes):
  return "-" if nbytes is None else f"{nbytes / 2**20:.0f}"


def _opt(seconds):
  return "-" if seconds is None else f"{seconds:.1f}"


HEADER = f"{'run group':>22} {'runs':>4} {'ever':>5} {'final':>5} {'first':>6} {'dict':>7} {'full':>4} {'best r':>9} {'final r':>9} {'s':>7} {'compile':>7} {'run':>7} {'MB/run':>7} {'calls':>5}"


def base_row(study, args, preset, cfg, env, learner, timing):
  return dict(study=study, preset=args.preset, angles=args.angles, kinematics=args.kinematics, device=device_name(),
              **timing, iterations=cfg.iterations, rollouts=cfg.rollouts, steps=cfg.steps,
              capacity=getattr(learner.config, "capacity", None), env=env.spec.name,
              hparams={k: float(v) for k, v in preset.hparams._asdict().items()})


def study_dof(args):
  rows, reward_groups, traj_groups = [], {}, {}
  for dof in map(int, args.dofs.split(",")):
    reward_groups[f"{dof} DOF"] = {}
    for algo in args.algos.split(","):
      preset, cfg, env, learner = build(algo, dof, args.preset, args.angles, args.kinematics, args.iterations)
      trainer = make_trainer(env, learner, cfg)
      sweep = make_sweep(preset.hparams, seeds=range(args.seed_offset, args.seed_offset + args.seeds))
      states, metrics, timing = timed_sweep(trainer, sweep, keep_runs=min(args.seeds, 10), memory_gb=args.memory_gb)
      seeds = list(range(args.seed_offset, args.seed_offset + args.seeds))
      row = dict(base_row("dof", args, preset, cfg, env, learner, timing), label=f"{algo} {dof} DOF", algo=algo, dof=dof,
                 seeds=seeds, **summarise_runs(metrics), curves=curves(metrics))
      rows.append(row)
      save_runs(args.out, row, metrics)
      print_row(row)
      reward_groups[f"{dof} DOF"][algo] = row["curves"]
      traj_groups[f"{algo} {dof} DOF"] = greedy_trajectories(env, learner, cfg.steps, states, sweep.hparams,
                                                             min(args.seeds, 10))
      write_json(os.path.join(args.out, "dof.json"), rows)
  tag = f"{args.preset}_{args.angles}"
  plot_dof_figures(args.out, tag, reward_groups, rows)
  plot_trajectories(os.path.join(args.out, f"fig5_3_trajectories_{tag}.png"), traj_groups, args.angles,
                    np.asarray(envs_mjx.reacher.TARGET))
  return rows


RUN_METRICS = ("test_reward", "success", "dictionary_size", "dictionary_full", "bellman_error", "nan")


def runs_path(out: str, row: dict) -> str:
  return os.path.join(out, f"runs_{row['algo']}_{row['dof']}dof.npz")


def save_runs(out: str, row: dict, metrics):
  """The per-run [S, T] metrics of a dof cell and its seeds (what `merge` needs)."""
  arrays = {k: np.asarray(metrics[k]) for k in RUN_METRICS if k in metrics}
  np.savez_compressed(runs_path(out, row), seeds=np.asarray(row["seeds"]), **arrays)


def merge_rows(parts: list[tuple[dict, dict]]) -> tuple[dict, dict]:
  """One dof row from rows of the same cell over disjoint seeds, each with its runs.

  Args:
    parts: [(row, runs)] with `runs` the arrays `save_runs` wrote.

  Returns:
    (row, metrics): the row with every summary and curve recomputed over all runs, the
    seeds in order and the timings of each part (`seconds` and `run_s` their sums: the
    calls ran one after another; `compile_s` their mean), and the merged [S, T] metrics.
  """
  rows = [row for row, _ in parts]
  keys = ("algo", "dof", "preset", "angles", "kinematics", "iterations", "rollouts", "steps", "capacity", "hparams")
  for row in rows[1:]:
    differs = [k for k in keys if row.get(k) != rows[0].get(k)]
    if differs:
      raise ValueError(f"cannot merge {row['label']!r}: settings differ in {differs}")
  seeds = [s for row in rows for s in row["seeds"]]
  if len(set(seeds)) != len(seeds):
    raise ValueError(f"cannot merge {rows[0]['label']!r}: the parts share seeds")
  order = np.argsort(seeds)
  metrics = {k: np.concatenate([runs[k] for _, runs in parts])[order] for k in parts[0][1] if k != "seeds"}
  merged = {k: rows[0][k] for k in ("study", *keys, "label")}
  merged.update(
    device=sorted({row["device"] for row in rows}), seeds=sorted(seeds),
    seconds=float(sum(row["seconds"] for row in rows)),
    compile_s=None, run_s=None,
    parts=[dict(seeds=[row["seeds"][0], row["seeds"][-1]], seconds=row["seconds"], compile_s=row["compile_s"],
                run_s=row["run_s"], device=row["device"]) for row in rows],
  )
  if all(row["run_s"] is not None for row in rows):
    merged["run_s"] = float(sum(row["run_s"] for row in rows))
    merged["compile_s"] = float(np.mean([row["compile_s"] for row in rows]))
  merged.update(summarise_runs(metrics), curves=curves(metrics))
  return merged, metrics


def study_merge(args):
  """Merges dof studies over disjoint seeds (module docstring): `dof.json` and the figures
  but Fig. 5.3's trajectories (they need the final states; the parts' own images stay)."""
  if not args.inputs:
    raise ValueError("merge needs --inputs DIR,DIR,... (dof study outputs with runs_*.npz)")
  cells: dict[str, list] = {}
  for directory in args.inputs.split(","):
    with open(os.path.join(directory, "dof.json")) as f:
      for row in json.load(f):
        path = runs_path(directory, row)
        if not os.path.exists(path):
          raise ValueError(f"{path} is missing: merge needs the per-run metrics that dof studies now save")
        with np.load(path) as runs:
          cells.setdefault(row["label"], []).append((row, dict(runs)))
  rows, groups = [], {}
  for parts in cells.values():
    row, metrics = merge_rows(parts)
    rows.append(row)
    print_row(row)
    save_runs(args.out, row, metrics)
    groups.setdefault(f"{row['dof']} DOF", {})[row["algo"]] = row["curves"]
  write_json(os.path.join(args.out, "dof.json"), rows)
  tag = f"{rows[0]['preset']}_{rows[0]['angles']}"
  plot_dof_figures(args.out, tag, groups, rows)
  return rows


def plot_dof_figures(out: str, tag: str, groups: dict, rows: list[dict]):
  """Figs. 5.2, 5.4, 5.8 (curves per DOF panel) and Fig. 5.3's success bars of a dof study."""
  plot_panels(os.path.join(out, f"fig5_2_reward_{tag}.png"), groups, "test_reward", "test reward",
              "Fig. 5.2: test reward (mean, 10–90%)", log=True, hline=-1.0)
  plot_panels(os.path.join(out, f"fig5_4_dictionary_{tag}.png"), groups, "dictionary_size",
              "dictionary size", "Fig. 5.4: dictionary size")
  plot_panels(os.path.join(out, f"fig5_8_bellman_{tag}.png"), groups, "bellman_error",
              "mean Bellman error (eq. 5.10)", "Fig. 5.8: Bellman error", log=True)
  plot_success(os.path.join(out, f"fig5_3_success_{tag}.png"), rows)


def plot_success(path: str, rows):
  plt = pyplot()
  algos = list(dict.fromkeys(r["algo"] for r in rows))
  dofs = list(dict.fromkeys(r["dof"] for r in rows))
  fig, ax = plt.subplots(figsize=(5, 3.2))
  width = 0.8 / len(algos)
  for i, algo in enumerate(algos):
    ever = [next((r["success_ever"] for r in rows if r["algo"] == algo and r["dof"] == d), np.nan) for d in dofs]
    ax.bar(np.arange(len(dofs)) + i * width, ever, width, label=algo)
  ax.set_xticks(np.arange(len(dofs)) + 0.4 - width / 2, [str(d) for d in dofs])
  ax.set_xlabel("DOF")
  ax.set_ylabel("success rate (ever)")
  ax.set_ylim(0, 1.02)
  ax.legend(fontsize=7)
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)


def study_grid(args, name: str, values: list[float]):
  """η (Fig. 5.5) or TOL (Figs. 5.6–5.7): the grid × seeds as one vmapped call."""
  preset, cfg, env, learner = build("kdpp", args.dof, args.preset, args.angles, args.kinematics, args.iterations)
  trainer = make_trainer(env, learner, cfg)
  sweep = make_sweep(preset.hparams, seeds=range(args.seed_offset, args.seed_offset + args.seeds), grid={name: values})
  _, metrics, timing = timed_sweep(trainer, sweep, keep_runs=0, memory_gb=args.memory_gb)
  field = np.asarray(getattr(sweep.host_hparams, name))
  rows, groups = [], {f"KDPP {args.dof} DOF": {}}
  for value in values:
    index = np.flatnonzero(np.isclose(field, value))
    picked = jax.tree.map(lambda x: np.asarray(x)[index], metrics)
    row = dict(base_row(name, args, preset, cfg, env, learner, timing), label=f"{name}={value:g}", value=value,
               dof=args.dof, **summarise_runs(picked), curves=curves(picked),
               dictionary_final_per_run=np.asarray(picked["dictionary_size"])[:, -1].tolist())
    rows.append(row)
    print_row(row)
    groups[f"KDPP {args.dof} DOF"][f"{name}={value:g}"] = row["curves"]
  write_json(os.path.join(args.out, f"{name}.json"), rows)
  tag = f"{args.preset}_{args.angles}_{args.dof}dof"
  figure = "fig5_5" if name == "eta" else "fig5_6"
  plot_panels(os.path.join(args.out, f"{figure}_{name}_reward_{tag}.png"), groups, "test_reward", "test reward",
              f"KDPP over {name}: test reward", log=True, hline=-1.0)
  if name == "tol":
    plot_panels(os.path.join(args.out, f"fig5_7_tol_dictionary_{tag}.png"), groups, "dictionary_size",
                f"dictionary size (capacity {learner.config.capacity})", "KDPP over TOL: dictionary size")
  return rows


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("study", choices=("dof", "eta", "tol", "all", "merge"))
  p.add_argument("--dofs", default=None, help="n values of the dof study (default 2,5,10,20,40; --small: 2,5)")
  p.add_argument("--algos", default="kdpp,klspi,klspe")
  p.add_argument("--dof", type=int, default=5, help="n for the eta and tol studies")
  p.add_argument("--values", default=None, help="comma list of eta or TOL values")
  p.add_argument("--seeds", type=int, default=None, help="repetitions per cell (default 10; --small: 3)")
  p.add_argument("--seed-offset", type=int, default=0)
  p.add_argument("--preset", default="thesis")
  p.add_argument("--angles", default="relative")
  p.add_argument("--kinematics", default="mjx")
  p.add_argument("--iterations", type=int, default=None, help="override T")
  p.add_argument("--memory-gb", type=float, default=None,
                 help="plan each cell's calls for this much device memory (default: what the device reports)")
  p.add_argument("--small", action="store_true", help="the CI-sized version (few seeds, short runs)")
  p.add_argument("--inputs", default=None, help="merge: comma list of dof study output folders")
  p.add_argument("--out", default="docs/results/ch5")
  args = p.parse_args(argv)
  if args.small:  # the CI-sized defaults; explicit flags still win
    args.dofs = args.dofs or SMALL["dofs"]
    args.seeds = args.seeds or SMALL["seeds"]
    args.iterations = args.iterations or SMALL["iterations"]
  args.dofs = args.dofs or "2,5,10,20,40"
  args.seeds = args.seeds or 10
  os.makedirs(args.out, exist_ok=True)
  if args.study == "merge":
    print(HEADER)
    return {"dof": study_merge(args)}
  print(f"device {device_name()}; preset {args.preset}; angles {args.angles}")
  print(HEADER)
  results = {}
  if args.study in ("dof", "all"):
    results["dof"] = study_dof(args)
  for name in ("eta", "tol"):
    if args.study in (name, "all"):
      default = SMALL[f"values_{name}"] if args.small else ("1e-4,1e-3,1e-2,1e-1,1" if name == "eta" else "0.005,0.01,0.025,0.05,0.1,0.2,0.5,1")
      values = [float(v) for v in (args.values if args.study == name and args.values else default).split(",")]
      results[name] = study_grid(args, name, values)
  return results


if __name__ == "__main__":
  main()
