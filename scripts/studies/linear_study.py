"""Thesis chapters 3–4 studies of the RBF-grid learners (Figs. 3.2–3.4, 4.4–4.9) as vmapped programs.

Four subcommands, each writing `<out>/<study>.json` (per-row summaries and mean curves),
PNG figures and a printed table. Every (algorithm, setting) row is ONE vmapped call over
its repetitions (`dpp_jax.sweep.make_sweep` / `run_sweep`).

  fig3_2  §3.3, Figs. 3.2–3.4: SADPP vs LSPI on the pendulum (torques {−1, 0, 1}),
          11×11×3 = 363 RBFs, γ = 0.95, η = η_explore = 0.01, σ = α = 0.01, I = 5
          rollouts of J ∈ --lengths steps per iteration, random initial weights (§3.3),
          a fixed greedy test of --test-steps = 200 steps (summed reward, success > −300).
          Plus the value map V(θ, θ̇) (M_ηΨ for SADPP, max_a Q for LSPI) and the greedy
          action map of one final learned state (Figs. 3.3–3.4).
  fig4_4  §4.2.1, Fig. 4.4: pendulum (nine torques), 20×20×9 = 3600 RBFs, 10×200 samples
          per iteration, a 500-step greedy test; SADPP and LSPI, LUDPP and LULSPI at
          P_NNS ∈ --nearest (100, 10, 1); mean active fraction per iteration.
  fig4_6  §4.2.2, Figs. 4.6, 4.8, 4.9: the reacher with the 3^n all-joints actions, 9 RBFs
          per state and 3 per action dimension (2-DOF 729, 3-DOF 19683, 4-DOF 531441),
          10×50 samples per iteration; SADPP/LSPI (at 4 DOF exact dual SADPP only) and LUDPP/LULSPI over
          P_NNS; success rates, curves and active fractions beside the thesis's numbers.
  bench   seconds per iteration and compiled memory (XLA `memory_analysis`) of SADPP
          (primal, dual), LUDPP and LULSPI at the study sizes.

  python -m scripts.studies.linear_study fig3_2 --small          # CI size, ~15 s on 2 CPU cores
  python -m scripts.studies.linear_study fig3_2 --reps 10 --iterations 30 --lengths 25,50,100,200
  python -m scripts.studies.linear_study fig4_4                   # thesis sizes: GPU
  python -m scripts.studies.linear_study fig4_6 --dofs 2,3,4      # thesis sizes: GPU (4 DOF: H200)
  python -m scripts.studies.linear_study bench --small

Diagnostics beyond the thesis: ``--torque-scale s`` (fig3_2, fig4_4) multiplies the pendulum's
torques (the RBF grid is unchanged, the action encoding being u/max|u|); ``--sweep
NAME=v1,v2`` (fig4_4, fig4_6) puts a hyperparameter grid × the repetitions into each
algorithm's one vmapped call and prints a row per value.

Algorithms are named ``sadpp``, ``lspi``, ``sadpp-dual`` (the exact dual form of
`dpp_jax.learners.linear`), ``ludpp@P`` and ``lulspi@P`` (P = P_NNS; `scripts.studies.rbf_learners`). The LUDPP active
set holds at most min(M, samples per iteration × P, --max-active) RBFs (its static
capacity); a run whose set overflowed is counted in the ``full`` column.

Test rollouts: `dpp_jax.train` tests the greedy policy for J steps (the exploration
rollout length). The thesis's pendulum tests are longer than (§4.2.1: 500 vs 200) or
independent of (§3.3: several J) the rollout length, so every study here re-tests each
iteration's policy with a greedy rollout of --test-steps steps from the deterministic
start (`scripts.studies.evaluation.train_with_test`); ``test_reward`` and ``success`` below are
that test's.

Settings the thesis leaves open and what is used (docs/results/chapters3_4.md discusses them):
σ = "α = 0.01" of §3.3/§4.2.1; η_explore = 0.01 in §4.2.1 (it gives η = 1e-4 and "β =
0.01"); 10×50 samples per iteration on the 2- and 3-DOF reacher ("10 samples/iteration";
10×50 is stated for 4 DOF); relative joint angles; analytic kinematics (equal to
mjx.kinematics within 1e-5, and much faster to compile on the CPU).

The rows, summaries, figures and the benchmark are `scripts.studies.linear`; this script
builds the environments and grids, runs the studies' rows and prints.
"""

from __future__ import annotations

import argparse
import os

from dpp_jax.xla_flags import configure_cpu

# jaxlib's CPU Cholesky/LU call scipy's OpenBLAS, whose own threads fight XLA's on a small
# (or shared) CPU: on 2 shared cores a 363×363 Cholesky took 0.48 s with the default
# threads and 0.8 ms with one (729×729 LU: 0.32 s vs 7 ms). Set before jax loads LAPACK.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
configure_cpu()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import envs_mjx  # noqa: E402
from scripts.studies.evaluation import train_with_test, value_and_policy_maps  # noqa: E402
from dpp_jax.features import default_grid  # noqa: E402
from dpp_jax.hparams import HParams, check_positive_int  # noqa: E402
from scripts.studies.rbf_learners import build_learner, parse_algos, with_random_init  # noqa: E402
from scripts.studies.tables import device_name, write_json  # noqa: E402
from scripts.studies import linear  # noqa: E402
from dpp_jax.train import TrainConfig  # noqa: E402

SMALL = {
  "fig3_2": dict(reps=3, iterations=3, lengths="25,50", rollouts=2, test_steps=100, map_points=25),
  "fig4_4": dict(reps=2, iterations=3, per_state_dim=6, rollouts=2, steps=50, test_steps=500,
                 algos="sadpp,ludpp@10,lulspi@1"),
  "fig4_6": dict(reps=2, iterations=3, dofs="2", rollouts=2, steps=25, algos="sadpp,ludpp@10,lulspi@10"),
}
FIG4_6_ALGOS = {2: "sadpp,lspi,ludpp@1,ludpp@10,ludpp@50,ludpp@100,lulspi@1,lulspi@10,lulspi@50,lulspi@100",
                3: "sadpp,lspi,ludpp@1,ludpp@10,ludpp@100,ludpp@1000,lulspi@1,lulspi@10,lulspi@100,lulspi@1000",
                4: "sadpp-dual,ludpp@1,ludpp@10,ludpp@100,ludpp@1000,lulspi@1,lulspi@10,lulspi@100,lulspi@1000"}


HEADER = (f"{'row':>26} {'M':>7} {'runs':>4} {'ever':>5} {'final':>5} {'first':>5} {'r tail':>9} {'r best':>9} "
          f"{'unst':>4} {'act %':>6} {'full':>4} {'nan':>3} {'s':>7}")


def print_row(row: dict):
  first = "-" if row["first_success_mean"] is None else f"{row['first_success_mean']:.1f}"
  active = "-" if row.get("active_percent") is None else f"{row['active_percent']:.2f}"
  full = "-" if row.get("active_full_runs") is None else str(row["active_full_runs"])
  print(f"{row['label']:>26} {row['rbfs']:>7} {row['runs']:>4} {row['success_ever']:>5.2f} {row['success_final']:>5.2f} "
        f"{first:>5} {row['reward_tail_mean']:>9.1f} {row['reward_best_mean']:>9.1f} {row['unstable_runs']:>4} "
        f"{active:>6} {full:>4} {row['nan_runs']:>3} {row['seconds']:>7.1f}", flush=True)


def pick(given, default):
  """`given` unless it is None (0 stays 0 and is rejected by the checks downstream)."""
  return default if given is None else given


def hparams_from(args, eta, eta_explore, sigma) -> HParams:
  return HParams(eta=pick(args.eta, eta), eta_explore=pick(args.eta_explore, eta_explore), gamma=0.95,
                 sigma=pick(args.sigma, sigma))


def pendulum_grid(env, per_state_dim, args):
  return default_grid(env.spec, per_state_dim=per_state_dim, state_width=args.state_width,
                      action_width=args.action_width)


def parse_sweep(text: str | None) -> dict:
  """``"eta_explore=0.01,0.1,1"`` -> {"eta_explore": [0.01, 0.1, 1.0]} ({} for None)."""
  if not text:
    return {}
  name, _, values = text.partition("=")
  if name not in HParams._fields or not values:
    raise ValueError(f"--sweep takes NAME=v1,v2,... with NAME one of {', '.join(HParams._fields)}; got {text!r}")
  try:
    return {name: [float(v) for v in values.split(",")]}
  except ValueError:
    raise ValueError(f"--sweep values must be numbers, got {values!r}") from None


def ludpp_options(args) -> dict:
  return dict(targets=args.targets, active_set=args.active_set, solver=args.ludpp_solver)


def run_grid_study(study, args, env, grid, cfg, algos, hparams, test_steps, tag="", env_params=None):
  """`scripts.studies.linear.run_grid_study` with the flags' settings; prints each row."""
  return linear.run_grid_study(study, env, grid, cfg, algos, hparams, test_steps, reps=args.reps,
                               seed_offset=args.seed_offset, max_active=args.max_active,
                               ludpp_options=ludpp_options(args), sweep_grid=parse_sweep(args.sweep), small=args.small,
                               tag=tag, env_params=env_params, report=print_row)


def study_fig3_2(args):
  """§3.3: SADPP vs LSPI over rollout lengths J, one vmapped call per (algorithm, J)."""
  env = envs_mjx.make_env("pendulum", torques="three")
  grid = pendulum_grid(env, pick(args.per_state_dim, 11), args)
  hparams = hparams_from(args, eta=0.01, eta_explore=0.01, sigma=0.01)
  test_params = linear.scaled_pendulum_params(env, args.torque_scale)
  params = test_params._replace(init_noise=jnp.full((2,), args.init_noise, test_params.dt.dtype))
  lengths = [check_positive_int("rollout length", int(j)) for j in pick(args.lengths, "25,50,100,200").split(",")]
  algos = parse_algos(args.algos or "sadpp,lspi")
  test_steps = pick(args.test_steps, 200)
  jobs = []  # build (and so validate) everything before the first compile
  for j in lengths:
    cfg = TrainConfig(iterations=pick(args.iterations, 30), rollouts=pick(args.rollouts, 5), steps=j)
    for algo in algos:
      learner = with_random_init(build_learner(algo, env.spec, grid, cfg, args.max_active), args.theta0_scale)
      jobs.append((j, cfg, algo, learner))
  rows, panels, maps = [], {}, {}
  map_length = args.map_length or max(lengths)
  for j, cfg, algo, learner in jobs:
    train = train_with_test(env, learner, cfg, test_steps, env_params=params, test_params=test_params)
    states, metrics, seconds, sweep = linear.run_reps(train, hparams, args.reps, args.seed_offset)
    label = f"{algo.label} {cfg.rollouts}x{j}"
    tail = np.asarray(metrics["test_reward"], np.float64)[:, -min(5, cfg.iterations):].mean(axis=1)
    row = dict(linear.base_row("fig3_2", label, algo, learner, env, grid, cfg, hparams, seconds, test_steps,
                               reps=args.reps, small=args.small),
               **linear.summarise(metrics), reward_tail_std=float(tail.std()), curves=linear.curves(metrics),
               theta0_scale=args.theta0_scale, init_noise=args.init_noise, torque_scale=args.torque_scale)
    rows.append(row)
    print_row(row)
    panels.setdefault(algo.label.upper(), {})[f"{cfg.rollouts}×{j}"] = row["curves"]
    if j == map_length:
      first = jax.tree.map(lambda x: x[0], (states.learner_state, sweep.hparams))
      maps[f"{algo.label.upper()} ({cfg.rollouts}×{j}, final, rep 0)"] = value_and_policy_maps(
        learner, *first, algo.family, pick(args.map_points, 101), (-np.pi, np.pi), (-3 * np.pi, 3 * np.pi))
    write_json(os.path.join(args.out, "fig3_2.json"), rows)
  torques = "{" + ", ".join(f"{args.torque_scale * u:g}" for u in envs_mjx.pendulum.TORQUES["three"]) + "}"
  linear.plot_panels(os.path.join(args.out, "fig3_2_reward.png"), panels, "test_reward",
                     f"test reward ({test_steps}-step sum)",
                     f"Fig. 3.2: SADPP vs LSPI, pendulum u ∈ {torques} N·m, {grid.size} RBFs",
                     hline=env.spec.success_threshold)
  linear.plot_final_vs_length(os.path.join(args.out, "fig3_2_final_vs_length.png"), rows)
  if maps:
    keys = sorted(maps, key=lambda k: not k.startswith("LSPI"))  # LSPI left, SADPP right (thesis)
    linear.plot_maps(os.path.join(args.out, "fig3_3_value.png"), os.path.join(args.out, "fig3_4_policy.png"),
                     {k: maps[k] for k in keys}, [args.torque_scale * u for u in envs_mjx.pendulum.TORQUES["three"]])
  return rows


def study_fig4_4(args):
  """§4.2.1: pendulum (nine torques), SADPP/LSPI and LUDPP/LULSPI over P_NNS."""
  env = envs_mjx.make_env("pendulum", torques="nine")
  grid = pendulum_grid(env, pick(args.per_state_dim, 20), args)
  cfg = TrainConfig(iterations=pick(args.iterations, 30), rollouts=pick(args.rollouts, 10), steps=pick(args.steps, 200))
  hparams = hparams_from(args, eta=1e-4, eta_explore=0.01, sigma=0.01)
  algos = parse_algos(args.algos or "sadpp,lspi,ludpp@100,ludpp@10,ludpp@1,lulspi@100,lulspi@10,lulspi@1")
  test_steps = pick(args.test_steps, 500)
  params = linear.scaled_pendulum_params(env, args.torque_scale)
  rows = []
  for row in run_grid_study("fig4_4", args, env, grid, cfg, algos, hparams, test_steps, env_params=params):
    row["thesis"] = linear.THESIS["fig4_4"].get(row["algo"])
    row["torque_scale"] = args.torque_scale
    rows.append(row)
    write_json(os.path.join(args.out, "fig4_4.json"), rows)
  panels = linear.family_panels(rows, "SADPP / LUDPP", "LSPI / LULSPI")
  title = f"Fig. 4.4: pendulum, {grid.size} RBFs, {cfg.rollouts}×{cfg.steps} samples/iteration"
  linear.plot_panels(os.path.join(args.out, "fig4_4_reward.png"), panels, "test_reward",
                     f"test reward ({test_steps}-step sum)", title, hline=env.spec.success_threshold)
  linear.plot_panels(os.path.join(args.out, "fig4_4_active.png"), panels, "active_fraction", "active RBFs (% of M)",
                     title + ": active set", scale=100.0)
  return rows


def study_fig4_6(args):
  """§4.2.2: n-DOF reacher (3^n actions), one row per (n, algorithm)."""
  rows = []
  plans = []
  for dof in map(int, pick(args.dofs, "2").split(",")):
    env = envs_mjx.make_env("reacher", dof=dof, actions="all_joints", angles=args.angles, kinematics=args.kinematics)
    grid = default_grid(env.spec, per_state_dim=pick(args.per_state_dim, 9), state_width=args.state_width,
                        action_width=args.action_width)
    cfg = TrainConfig(iterations=pick(args.iterations, 30), rollouts=pick(args.rollouts, 10), steps=pick(args.steps, 50))
    algos = parse_algos(args.algos or FIG4_6_ALGOS.get(dof, FIG4_6_ALGOS[4]))
    for algo in algos:  # validate every (n, algorithm) before the first compile
      build_learner(algo, env.spec, grid, cfg, args.max_active, **ludpp_options(args))
    plans.append((dof, env, grid, cfg, algos))
  hparams = hparams_from(args, eta=1e-4, eta_explore=0.01, sigma=0.01)
  for dof, env, grid, cfg, algos in plans:
    test_steps = args.test_steps or env.spec.horizon
    dof_rows = run_grid_study("fig4_6", args, env, grid, cfg, algos, hparams, test_steps, tag=f" {dof}-DOF")
    for row in dof_rows:
      row["dof"] = dof
      row["thesis"] = linear.THESIS["fig4_6"].get(dof, {}).get(row["algo"])
    rows += dof_rows
    write_json(os.path.join(args.out, "fig4_6.json"), rows)
    figure = {2: "fig4_6", 3: "fig4_8", 4: "fig4_9"}.get(dof, f"fig4_x_{dof}dof")
    panels = linear.family_panels(dof_rows, "SADPP / LUDPP", "LSPI / LULSPI", tag=f" {dof}-DOF")
    title = f"{dof}-DOF reacher, {grid.size} RBFs, {cfg.rollouts}×{cfg.steps} samples/iteration"
    linear.plot_panels(os.path.join(args.out, f"{figure}_reward.png"), panels, "test_reward", "test reward (last step)",
                       title, log=True, hline=env.spec.success_threshold)
    linear.plot_panels(os.path.join(args.out, f"{figure}_success.png"), panels, "success", "success rate", title)
    linear.plot_panels(os.path.join(args.out, f"{figure}_active.png"), panels, "active_fraction", "active RBFs (% of M)",
                       title + ": active set", scale=100.0)
  return rows


# Benchmark --------------------------------------------------------------------------------


BENCH_CASES = {
  # name: (env factory, per_state_dim, rollouts, steps, algorithms)
  "pendulum-363": (lambda a: envs_mjx.make_env("pendulum", torques="three"), 11, 5, 200,
                   "sadpp,sadpp-dual,lspi,ludpp@10,lulspi@10"),
  "pendulum-3600": (lambda a: envs_mjx.make_env("pendulum", torques="nine"), 20, 10, 200,
                    "sadpp,sadpp-dual,ludpp@1,ludpp@10,ludpp@100,lulspi@1"),
  "reacher2-729": (lambda a: envs_mjx.make_env("reacher", dof=2, actions="all_joints", kinematics="analytic"), 9, 10, 50,
                   "sadpp,sadpp-dual,ludpp@10,ludpp@100,lulspi@10"),
  "reacher3-19683": (lambda a: envs_mjx.make_env("reacher", dof=3, actions="all_joints", kinematics="analytic"), 9, 10, 50,
                     "sadpp,sadpp-dual,ludpp@1,ludpp@10,ludpp@100,ludpp@1000,lulspi@10"),
  "reacher4-531441": (lambda a: envs_mjx.make_env("reacher", dof=4, actions="all_joints", kinematics="analytic"), 9, 10, 50,
                      "sadpp-dual,ludpp@1,ludpp@10,ludpp@100,ludpp@1000,lulspi@10"),
  # The thesis's hand task (§4.3.3): 8-D state × 4 valve dimensions, 3 per dimension = 3^12.
  "finger-531441": (lambda a: envs_mjx.make_env("finger"), 3, 5, 50, "sadpp-dual,ludpp@10,ludpp@500"),
}
BENCH_SMALL = {  # CPU-sized: fewer samples per iteration on the pendulum's 3600 RBFs, no P = 1000
  "pendulum-363": (5, 200, "sadpp,sadpp-dual,lspi,ludpp@10,lulspi@10"),
  "pendulum-3600": (5, 200, "sadpp,sadpp-dual,ludpp@1,ludpp@10,lulspi@1"),
  "reacher2-729": (10, 50, "sadpp,sadpp-dual,ludpp@10,ludpp@100,lulspi@10"),
  "reacher3-19683": (10, 50, "sadpp-dual,ludpp@1,ludpp@10,lulspi@1"),
  "reacher4-531441": (10, 50, "ludpp@1,lulspi@1"),
  "finger-531441": (2, 10, "sadpp-dual,ludpp@10"),
}


def study_bench(args):
  cases = args.cases.split(",") if args.cases else list(BENCH_SMALL if args.small else BENCH_CASES)
  hparams = HParams(eta=1e-4, eta_explore=0.01, gamma=0.95, sigma=0.01)
  timed = pick(args.iterations, 3)
  plans = []
  for name in cases:
    if name not in BENCH_CASES or (args.small and name not in BENCH_SMALL):
      raise ValueError(f"unknown bench case {name!r}: allowed {', '.join(BENCH_SMALL if args.small else BENCH_CASES)}")
    make_env, per_dim, rollouts, steps, algos = BENCH_CASES[name]
    if args.small:
      rollouts, steps, algos = BENCH_SMALL[name]
    env = make_env(args)
    grid = default_grid(env.spec, per_state_dim=per_dim)
    cfg = TrainConfig(iterations=timed + 1, rollouts=rollouts, steps=steps)
    for algo in parse_algos(args.algos or algos):
      build_learner(algo, env.spec, grid, cfg, args.max_active)  # validate everything before timing
      plans.append((name, env, grid, cfg, algo))
  rows = []
  print(f"{'case':>16} {'algo':>12} {'M':>7} {'cap':>6} {'N end':>6} {'s/iter':>8} {'compile':>8} {'peak MiB':>9}")
  for name, env, grid, cfg, algo in plans:
    row = dict(case=name, device=device_name(), rollouts=cfg.rollouts, steps=cfg.steps,
               **linear.bench_one(env, grid, algo, cfg, hparams, args.max_active, timed))
    rows.append(row)
    peak = row.get("peak_estimate")
    cap = "-" if row["active_capacity"] is None else str(row["active_capacity"])
    print(f"{name:>16} {row['algo']:>12} {row['rbfs']:>7} {cap:>6} {row['samples_final']:>6} "
          f"{row['seconds_per_iteration']:>8.3f} {row['compile_s']:>8.1f} "
          f"{'-' if peak is None else f'{peak / 2**20:.1f}':>9}", flush=True)
    write_json(os.path.join(args.out, "bench.json"), rows)
  return rows


# Command line -----------------------------------------------------------------------------


def build_parser():
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("study", choices=("fig3_2", "fig4_4", "fig4_6", "bench"))
  p.add_argument("--small", action="store_true", help="the CI-sized version (seconds to a minute on a CPU)")
  p.add_argument("--reps", type=int, default=10, help="repetitions per row, one vmapped call (thesis: 10)")
  p.add_argument("--seed-offset", type=int, default=0)
  p.add_argument("--iterations", type=int, default=None, help="T (default 30; bench: timed iterations, 3)")
  p.add_argument("--rollouts", type=int, default=None, help="I rollouts per iteration")
  p.add_argument("--steps", type=int, default=None, help="J steps per rollout (fig4_4, fig4_6)")
  p.add_argument("--lengths", default=None, help="fig3_2: rollout lengths J (default 25,50,100,200)")
  p.add_argument("--test-steps", type=int, default=None, help="greedy test length (fig3_2 200, fig4_4 500, reacher 100)")
  p.add_argument("--algos", default=None, help="comma list: sadpp, lspi, sadpp-dual, ludpp@P, lulspi@P")
  p.add_argument("--dofs", default=None, help="fig4_6: reacher DOFs (default 2; the thesis's 2,3,4)")
  p.add_argument("--angles", default="relative")
  p.add_argument("--kinematics", default="analytic")
  p.add_argument("--per-state-dim", type=int, default=None, help="RBFs per state dimension (11 / 20 / 9)")
  p.add_argument("--state-width", type=float, default=0.5, help="ξ on the scaled state (thesis 0.5)")
  p.add_argument("--action-width", type=float, default=0.2, help="ξ on the action encoding (thesis 0.2)")
  p.add_argument("--targets", default="residual", choices=("residual", "active"),
                 help="LUDPP/LULSPI targets (dpp_jax.learners.ludpp): block-coordinate (default) or Alg. 5 line 7 literally")
  p.add_argument("--active-set", default="iteration", choices=("iteration", "cumulative"),
                 help="LUDPP/LULSPI active set: this iteration's NNS (thesis) or the union so far")
  p.add_argument("--max-active", type=int, default=32768, help="cap on the LUDPP active-set capacity")
  p.add_argument("--ludpp-solver", default="auto", choices=("auto", "primal", "dual"),
                 help="LUDPP/LULSPI active-block solve; auto: dual when the capacity exceeds the buffer")
  p.add_argument("--eta", type=float, default=None)
  p.add_argument("--eta-explore", type=float, default=None)
  p.add_argument("--sigma", type=float, default=None)
  p.add_argument("--theta0-scale", type=float, default=1.0, help="fig3_2: θ_0 ~ N(0, s²) (§3.3 random weights); 0: θ_0 = 0")
  p.add_argument("--init-noise", type=float, default=0.05, help="fig3_2: exploration starts U(±δ) around [−π, 0] (§3.3)")
  p.add_argument("--torque-scale", type=float, default=1.0,
                 help="fig3_2/fig4_4: torques s·u N·m (thesis s = 1; with s = 1 and {−1, 0, 1} no swing-up exists)")
  p.add_argument("--map-length", type=int, default=None, help="fig3_2: J of the maps (default the largest)")
  p.add_argument("--map-points", type=int, default=None, help="fig3_2: map resolution (101)")
  p.add_argument("--sweep", default=None,
                 help="fig4_4/fig4_6: NAME=v1,v2,... one hyperparameter grid × reps in each algorithm's vmapped call")
  p.add_argument("--cases", default=None, help="bench: comma list of " + ", ".join(BENCH_CASES))
  p.add_argument("--out", default="docs/results/linear")
  return p


def apply_small(args):
  for key, value in SMALL.get(args.study, {}).items():
    if key == "reps":
      args.reps = min(args.reps, value)
    elif getattr(args, key, None) is None:
      setattr(args, key, value)


def main(argv=None):
  args = build_parser().parse_args(argv)
  if args.small:
    apply_small(args)
  check_positive_int("reps", args.reps)
  check_positive_int("max_active", args.max_active)
  for name in ("iterations", "rollouts", "steps", "test_steps", "per_state_dim", "map_points", "map_length"):
    if getattr(args, name) is not None:
      check_positive_int(name, getattr(args, name))
  os.makedirs(args.out, exist_ok=True)
  print(f"device {device_name()}; study {args.study}{' (small)' if args.small else ''}")
  if args.study == "bench":
    return study_bench(args)
  print(HEADER)
  return {"fig3_2": study_fig3_2, "fig4_4": study_fig4_4, "fig4_6": study_fig4_6}[args.study](args)


if __name__ == "__main__":
  main()
