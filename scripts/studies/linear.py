"""Thesis chapters 3–4 studies of the RBF-grid learners (Figs. 3.2–3.4, 4.4–4.9): the pieces.

`scripts/studies/linear_study.py` builds the environments and grids, loops over the studies' rows
and prints; these run the rows and compute, summarise and draw what they report.

  run_reps          one vmapped call over reps × (grid values): states, metrics, seconds, sweep
  run_grid_study    one row per (algorithm, swept value): learners built first, then one call each
  base_row, summarise, curves   a row's settings, its summary (what the thesis quotes), its curves
  plot_panels, plot_maps, plot_final_vs_length   the figures
  bench_one         seconds per iteration and compiled memory of one learner
"""

from __future__ import annotations

import time

import jax
import numpy as np

from scripts.studies.evaluation import train_with_test
from dpp_jax.hparams import HParams
from scripts.studies.rbf_learners import AlgoSpec, build_learner
from dpp_jax.resources import compiled_memory_bytes
from scripts.studies.tables import band_curves, device_name, plot_band_panels, pyplot, summarise_runs
from dpp_jax.sweep import make_sweep, split_by_grid, timed_sweep
from dpp_jax.train import TrainConfig, make_trainer

THESIS = {
  "fig4_4": {"ludpp@1": dict(active_percent=30.6, note="converges, a few more iterations than SADPP"),
             "lulspi@1": dict(note="does not converge")},
  "fig4_6": {
    2: {"ludpp@10": dict(active_percent=14.38), "ludpp@50": dict(active_percent=25.68),
        "ludpp@100": dict(active_percent=36.64), "note": "LUDPP at P = 10/50/100 converges within 30 iterations; LULSPI poor"},
    3: {"ludpp@10": dict(active_percent=6.87), "ludpp@100": dict(active_percent=15.60),
        "ludpp@1000": dict(active_percent=36.26), "note": "LUDPP close to SADPP within 30 iterations; LSPI/LULSPI unstable"},
    4: {"ludpp@100": dict(active_percent=1.68), "ludpp@1000": dict(active_percent=5.17),
        "note": "LUDPP success rate high at P = 100, 1000; LULSPI never converges"},
  },
}


def run_reps(train, hparams: HParams, reps: int, seed_offset: int = 0, grid: dict | None = None):
  """One vmapped call over reps × (grid values) (`dpp_jax.sweep.timed_sweep`).

  Returns:
    (states, metrics on the host, seconds: compilation and the run, the sweep).
  """
  sweep = make_sweep(hparams, seeds=range(seed_offset, seed_offset + reps), grid=grid)
  states, metrics, seconds = timed_sweep(train, sweep)
  return states, metrics, seconds["compile_s"] + seconds["run_s"], sweep


def curves(metrics, names=("test_reward", "success", "active_fraction", "bellman_error")) -> dict:
  """Mean, 10% and 90% per iteration over the runs of each metric present."""
  return band_curves(metrics, names)


def summarise(metrics, tail: int = 5) -> dict:
  """`summarise_runs` plus the numbers the thesis quotes: the mean test reward over the last
  `tail` iterations, "unstable" runs (final reward more than 10% of |best| below the run's
  best, or NaN) and the mean active fraction (percent of M, over runs and iterations)."""
  out = summarise_runs(metrics)
  reward = np.asarray(metrics["test_reward"], np.float64)
  best = np.nanmax(reward, axis=1)
  final = reward[:, -1]
  out.update(
    reward_tail_mean=float(np.nanmean(reward[:, -tail:])),
    reward_final_mean=float(np.nanmean(final)),
    reward_best_mean=float(np.nanmean(best)),
    unstable_runs=int(np.sum(~np.isfinite(final) | (final < best - 0.1 * np.abs(best)))),
  )
  if "active_fraction" in metrics:
    frac = np.asarray(metrics["active_fraction"], np.float64)
    out.update(active_percent=float(100 * frac.mean()), active_count_mean=float(np.asarray(metrics["active_count"]).mean()),
               active_full_runs=int(np.asarray(metrics["active_full"], bool).any(axis=1).sum()))
  return out


def base_row(study, label, algo: AlgoSpec, learner, env, grid, cfg, hparams, seconds, test_steps, *, reps: int,
             small: bool) -> dict:
  """The settings and timing of one row."""
  return dict(study=study, label=label, algo=algo.label, family=algo.family, env=env.spec.name, rbfs=grid.size,
              grid=list(grid.shape), device=device_name(), seconds=seconds, iterations=cfg.iterations,
              rollouts=cfg.rollouts, steps=cfg.steps, test_steps=test_steps, reps=reps,
              active_capacity=getattr(learner.config, "capacity", None) if algo.local else None,
              targets=learner.config.targets if algo.local else None,
              active_set=learner.config.active_set if algo.local else None,
              hparams={k: float(v) for k, v in hparams._asdict().items()}, small=bool(small))


def run_grid_study(study, env, grid, cfg: TrainConfig, algos: list[AlgoSpec], hparams: HParams, test_steps: int, *,
                   reps: int, seed_offset: int = 0, max_active: int, ludpp_options: dict | None = None,
                   sweep_grid: dict | None = None, small: bool = False, tag: str = "", env_params=None,
                   report=None) -> list[dict]:
  """One row per (algorithm, value of `sweep_grid`): every learner is built first (so every
  setting is validated before anything compiles), then one vmapped call per algorithm
  (`run_reps`) over reps × the swept values, tested by `train_with_test` under `env_params`.
  `report` gets each row as it is done."""
  learners = [(algo, build_learner(algo, env.spec, grid, cfg, max_active, **(ludpp_options or {}))) for algo in algos]
  make_sweep(hparams, seeds=range(reps), grid=sweep_grid)  # validates the swept values
  rows = []
  for algo, learner in learners:
    train = train_with_test(env, learner, cfg, test_steps, env_params=env_params, test_params=env_params)
    _, metrics, seconds, sweep = run_reps(train, hparams, reps, seed_offset, sweep_grid)
    for suffix, values, picked in split_by_grid(metrics, sweep, sweep_grid):
      row = dict(base_row(study, f"{algo.label}{tag}{suffix}", algo, learner, env, grid, cfg, hparams, seconds,
                          test_steps, reps=reps, small=small), **summarise(picked), curves=curves(picked))
      row["hparams"].update(values)
      row["runs_in_call"] = sweep.size
      rows.append(row)
      if report is not None:
        report(row)
  return rows


def family_panels(rows, dpp_title, pi_title, tag=""):
  """{dpp_title: {label: curves}, pi_title: {...}}: the rows split by algorithm family."""
  panels = {dpp_title: {}, pi_title: {}}
  for r in rows:
    panels[dpp_title if r["family"] == "dpp" else pi_title][r["label"].replace(tag, "")] = r["curves"]
  return panels


def plot_panels(path, panels: dict, metric: str, ylabel: str, title: str, log=False, hline=None, scale=1.0):
  """One panel per key (key -> {line label -> curves}); mean line and 10–90% band."""
  plot_band_panels(path, panels, metric, ylabel, title, log=log, hline=hline, scale=scale, first_iteration=1,
                   panel_width=4.2)


def plot_maps(path_value, path_policy, maps: dict, torques):
  """Figs. 3.3 (V) and 3.4 (greedy action: red/green/blue = −1/0/+1 for three torques)."""
  plt = pyplot()
  from matplotlib.colors import ListedColormap

  keys = list(maps)
  for path, kind in ((path_value, "value"), (path_policy, "policy")):
    fig, axes = plt.subplots(1, len(keys), figsize=(4.2 * len(keys), 3.5), squeeze=False)
    for ax, key in zip(axes[0], keys):
      theta, theta_dot, v, a = maps[key]
      extent = (theta[0], theta[-1], theta_dot[0], theta_dot[-1])
      if kind == "value":
        im = ax.imshow(v, origin="lower", extent=extent, aspect="auto", cmap="jet")
        fig.colorbar(im, ax=ax)
      else:
        n = len(torques)
        cmap = ListedColormap(["red", "green", "blue"]) if n == 3 else plt.get_cmap("coolwarm", n)
        im = ax.imshow(a, origin="lower", extent=extent, aspect="auto", cmap=cmap, vmin=-0.5, vmax=n - 0.5)
        bar = fig.colorbar(im, ax=ax, ticks=range(n))
        bar.ax.set_yticklabels([f"{u:g}" for u in torques])
      ax.set_title(key, fontsize=9)
      ax.set_xlabel("θ (rad)")
      ax.set_ylabel("θ̇ (rad/s)")
    fig.suptitle("Fig. 3.3: V = M_ηΨ (SADPP), max_a Q (LSPI)" if kind == "value" else
                 "Fig. 3.4: greedy action (torque, N·m)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_final_vs_length(path, rows):
  """The final test reward (mean of the last iterations ± std) over the rollout length J."""
  plt = pyplot()
  fig, ax = plt.subplots(figsize=(4.8, 3.3))
  for algo in dict.fromkeys(r["algo"] for r in rows):
    sel = [r for r in rows if r["algo"] == algo]
    ax.errorbar([r["steps"] for r in sel], [r["reward_tail_mean"] for r in sel],
                yerr=[r["reward_tail_std"] for r in sel], marker="o", capsize=3, label=algo)
  ax.set_xscale("log", base=2)
  ax.set_xlabel("rollout length J (I = 5 rollouts per iteration)")
  ax.set_ylabel("test reward, mean of last iterations")
  ax.legend(fontsize=8)
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)


def scaled_pendulum_params(env, torque_scale: float):
  """The pendulum's default params with torques s·u (the spec's action table, u/max|u|, and
  so the RBF grid, stay the same)."""
  if not (torque_scale > 0 and np.isfinite(torque_scale)):
    raise ValueError(f"torque_scale={torque_scale} is out of range: allowed > 0")
  params = env.default_params()
  return params._replace(torques=torque_scale * params.torques)


def bench_one(env, grid, algo: AlgoSpec, cfg: TrainConfig, hparams, max_active, timed_iterations: int):
  """Seconds per iteration (mean of `timed_iterations` after one warm-up iteration, the
  buffer filling towards `cfg.buffer_capacity`) of one run, and compiled memory."""
  learner = build_learner(algo, env.spec, grid, cfg, max_active, solver="auto")
  trainer = make_trainer(env, learner, cfg)
  hp = hparams.as_arrays()
  state = trainer.init(jax.random.PRNGKey(0), hp)
  start = time.perf_counter()
  compiled = jax.jit(trainer.run, static_argnums=2).lower(state, hp, 1).compile()
  compile_s = time.perf_counter() - start
  state, m = compiled(state, hp)
  jax.block_until_ready(m)
  times = []
  for _ in range(timed_iterations):
    start = time.perf_counter()
    state, m = compiled(state, hp)
    jax.block_until_ready(m)
    times.append(time.perf_counter() - start)
  return dict(algo=algo.label, rbfs=grid.size, compile_s=compile_s, seconds_per_iteration=float(np.mean(times)),
              seconds_last_iteration=float(times[-1]), samples_final=int(state.buffer.size),
              active_capacity=getattr(learner.config, "capacity", None) if algo.local else None,
              solver=getattr(learner.config, "solver", None),
              active_count=int(m["active_count"][0]) if "active_count" in m else None, **compiled_memory_bytes(compiled))
