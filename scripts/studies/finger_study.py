"""LUDPP (or exact SADPP) on the PAM-driven Shadow hand finger (thesis §4.3.3, Figs. 4.11–4.13) as one vmapped call.

Thesis setting: state s = [θ_a, θ̇_a, P_a1, P_a2, θ_b, θ̇_b, P_b1, P_b2], 81 valve actions,
3 RBFs per state–action dimension (3^12 = 531441 RBFs, `features.default_grid(spec,
per_state_dim=3)`, ξ = 0.5 on the scaled state and 0.2 on the valve commands), P_NNS = 500,
5 rollouts × 50 steps per iteration, 20 iterations, 5 repetitions; "other parameters as
same as the simulation tasks' in Section 4", i.e. §4.2.1's γ = 0.95, η = 1e-4,
η_explore ("β") = 0.01 and σ ("α") = 0.01. Our choices: θ_0 = 0 with a uniformly random
first iteration (`TrainConfig.random_first_iteration`; --theta0-scale s > 0 draws
θ_0 ~ N(0, s²) instead, the thesis's "RBFs with random weights"), the active set of each
iteration only (`LUDPPConfig.active_set="iteration"`), ``targets="residual"``, and the
greedy test rollout of `dpp_jax.train`: J = 50 steps, last-step reward, success > −100
(the thesis's Fig. 4.12 shows 15-step test rollouts; its criterion is ≥ −100).

All repetitions are one ``jax.jit(jax.vmap(train))`` call over seeds (`dpp_jax.sweep`).
What the study computes and draws is `scripts.studies.finger`; this script builds the
learner, runs the repetitions and prints.

Sizes. The active set's capacity must hold the distinct NNS centres of one iteration's
250 samples, up to 250·P_NNS = 125000 at P_NNS = 500 (the thesis averaged 51606; on our
samples 70000–92500, docs/results/hand.md), and `dpp_jax.learners.ludpp` solves the active
block in primal form: a [cap, cap] Gram, its masked copy and its Cholesky factor (3 × 39 GB
and ~3e14 flop per fit at cap = 98304), which is GPU work, one repetition at a time
(``--sequential``). ``--small`` (the CPU version) keeps every thesis setting but
P_NNS = 10 (capacity 2500). Either way the script also counts, for each iteration's 250
samples, the distinct centres that P_NNS = 500 would activate (``--proxy-nearest``): the
thesis's "fraction of RBFs updated" measured on our samples without the big solve.

Reported: the learning curve (test reward of the greedy rollout per iteration, mean ± std
over repetitions), success per iteration, the iteration of convergence (first success,
and first iteration from which every later test succeeds), the fraction of RBFs updated
(active_fraction; thesis 9.71 %), seconds per iteration (wall clock of the vmapped call
after compilation, divided by T), and a Fig. 4.13-style plot of one learned policy's
valve commands, pressures and joint angles.

``--algo sadpp-dual`` runs full SADPP on the same 3^12 grid instead (the global update
of every one of the 531441 weights that §4.3 calls intractable): the exact dual form of
`dpp_jax.learners.linear` (an N × N separable sample Gram, N ≤ T·I·J = 5000), so every
RBF is updated every iteration (active fraction 1). It is what LUDPP approximates.

  python -m scripts.studies.finger_study --small                        # CPU: 18 min on 2 shared cores
  python -m scripts.studies.finger_study --algo sadpp-dual              # full SADPP, 3^12 RBFs (CPU: minutes)
  python -m scripts.studies.finger_study --merge a/finger_p500.json,b/finger_p500.json --out c   # reps run apart
  python -m scripts.studies.finger_study --sequential --capacity 98304   # thesis P_NNS = 500: H200
"""

from __future__ import annotations

import argparse
import json
import os

from dpp_jax.xla_flags import configure_cpu

configure_cpu()

import jax  # noqa: E402
import numpy as np  # noqa: E402

from dpp_jax import features  # noqa: E402
from dpp_jax.checkpoint import save_policy  # noqa: E402
from dpp_jax.hparams import HParams  # noqa: E402
from dpp_jax.learners.linear import sadpp  # noqa: E402
from dpp_jax.learners.ludpp import ludpp  # noqa: E402
from scripts.studies.rbf_learners import with_random_init  # noqa: E402
from scripts.studies.tables import device_name  # noqa: E402
from scripts.studies import finger  # noqa: E402
from dpp_jax.sweep import compile_chunked, make_sweep, select_run  # noqa: E402
from dpp_jax.train import TrainConfig, make_train  # noqa: E402
from scripts.studies.hand_tasks import task_env  # noqa: E402


def merge_main(args):
  """--merge: writes the merged JSON and redraws Figs. 4.11 and 4.13 from it."""
  paths = args.merge.split(",")
  summaries = []
  for path in paths:
    with open(path) as f:
      summaries.append(json.load(f))
  first_seeds = [int(s) for s in args.merge_first_seeds.split(",")] if args.merge_first_seeds else None
  merged = finger.merge_summaries(summaries, first_seeds)
  tag = os.path.splitext(os.path.basename(paths[0]))[0].removeprefix("finger_")
  os.makedirs(args.out, exist_ok=True)
  path = os.path.join(args.out, f"finger_{tag}.json")
  with open(path, "w") as f:
    json.dump(merged, f, indent=1)
  figures = finger.summary_figures(args.out, merged, task_env("finger").spec, tag)
  print(f"merged {len(paths)} parts: {merged['reps']} reps (seeds {merged['seeds']}); success per iteration "
        f"{np.round(merged['success_rate'], 2).tolist()}; first success {merged['first_success']}, stable from "
        f"{merged['converged_from']}; RBFs updated {100 * merged['active_fraction_mean']:.2f} %; wrote {path}"
        + (f" and {', '.join(figures)}" if figures else ""))
  return merged


def print_table(summary: dict, metrics: dict, proxy_nearest: int, num_nearest, sequential: bool) -> None:
  """The per-iteration table, the convergence and the RBFs updated (after the last reps)."""
  reward, success = metrics["test_reward"], metrics["success"].astype(bool)
  proxy = "proxy_count" in metrics
  print(f"\n{'iter':>4} {'test reward mean ± std':>24} {'success':>8} {'active %':>9}"
        + (f" {f'P{proxy_nearest} %':>7}" if proxy else ""))
  for k in range(reward.shape[1]):
    line = (f"{k + 1:>4} {reward[:, k].mean():>12.1f} ± {reward[:, k].std():<9.1f} "
            f"{success[:, k].mean():>8.2f} {100 * metrics['active_fraction'][:, k].mean():>9.3f}")
    if proxy:
      line += f" {100 * metrics['proxy_fraction'][:, k].mean():>7.2f}"
    print(line)
  print(f"\nfirst success per rep {summary['first_success']}, every later test succeeds from "
        f"{summary['converged_from']} (0 = never; thesis: converged by iteration 15)")
  rule = f"P_NNS {num_nearest}" if num_nearest else "global update"
  print(f"RBFs updated: {100 * summary['active_fraction_mean']:.3f} % on average ({rule})"
        + (f"; P_NNS {proxy_nearest} on the same samples: {100 * summary['proxy_fraction_mean']:.2f} %"
           if proxy else "") + " (thesis 9.71 %)")
  per = "per rep, one at a time" if sequential else f"for {summary['reps']} vmapped reps"
  print(f"seconds per iteration: {summary['seconds_per_iteration']:.2f} {per} (compile {summary['compile_s']:.1f} s); "
        f"thesis ~600 s per iteration for one run")


def main():
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--algo", choices=("ludpp", "sadpp-dual"), default="ludpp",
                 help="LUDPP (the thesis's) or full SADPP in exact dual form on the same grid")
  p.add_argument("--small", action="store_true", help="CPU size: P_NNS = 10 (capacity 2500)")
  p.add_argument("--reps", type=int, default=5)
  p.add_argument("--iterations", type=int, default=20)
  p.add_argument("--rollouts", type=int, default=5)
  p.add_argument("--steps", type=int, default=50)
  p.add_argument("--per-dim", type=int, default=3, help="RBFs per state dimension")
  p.add_argument("--num-nearest", type=int, default=None, help="P_NNS (thesis 500; --small 10)")
  p.add_argument("--capacity", type=int, default=None,
                 help="active-set capacity (default min(M, I·J·P_NNS))")
  p.add_argument("--solver", choices=("auto", "primal", "dual"), default="auto",
                 help="active-block solve (dpp_jax.learners.ludpp): auto = dual when the capacity exceeds the buffer")
  p.add_argument("--block", type=int, default=2048, help="active slots per block of the dual Gram")
  p.add_argument("--eta", type=float, default=1e-4)
  p.add_argument("--eta-explore", type=float, default=0.01)
  p.add_argument("--sigma", type=float, default=0.01)
  p.add_argument("--gamma", type=float, default=0.95)
  p.add_argument("--theta0-scale", type=float, default=0.0)
  p.add_argument("--proxy-nearest", type=int, default=500, help="0: skip the P_NNS = 500 count")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--sequential", action="store_true",
                 help="one repetition at a time (bounded memory; the JSON is rewritten after each)")
  p.add_argument("--merge", default=None,
                 help="comma list of finger_*.json of the same study over other seeds: merge them (no run)")
  p.add_argument("--merge-first-seeds", default=None,
                 help="with --merge: each part's first seed, for parts that record no seeds")
  p.add_argument("--out", default="docs/results/hand")
  p.add_argument("--save-checkpoint", default=None,
                 help="save the first call's runs (rep 0 with --sequential) here with dpp_jax.checkpoint, "
                      "for scripts/studies/render_hand.py --checkpoint")
  args = p.parse_args()
  if args.merge:
    merge_main(args)
    return

  env = task_env("finger")
  spec = env.spec
  grid = features.default_grid(spec, per_state_dim=args.per_dim)
  cfg = TrainConfig(iterations=args.iterations, rollouts=args.rollouts, steps=args.steps)
  if args.algo == "sadpp-dual":
    if args.theta0_scale:
      p.error("--theta0-scale must be 0 with --algo sadpp-dual (θ = Φᵀα lives in the samples' span)")
    num_nearest, capacity, solver = None, cfg.buffer_capacity, "dual"
    tag = "sadpp_dual"
    learner = sadpp(spec, grid=grid, solver="dual", capacity=capacity)
    sizes = f"every RBF updated, dual capacity {capacity} samples"
  else:
    num_nearest = args.num_nearest or (10 if args.small else 500)
    tag = f"p{num_nearest}" + ("_small" if args.small else "")
    capacity = args.capacity or min(grid.size, cfg.samples_per_iteration * num_nearest)
    solver = args.solver
    if solver == "auto":
      solver = "dual" if capacity > cfg.buffer_capacity else "primal"
    learner = with_random_init(ludpp(spec, grid=grid, num_nearest=num_nearest, capacity=capacity, solver=solver,
                                     block=args.block), args.theta0_scale)
    sizes = f"P_NNS {num_nearest}, capacity {capacity} ({solver} solve)"
  hparams = HParams(eta=args.eta, eta_explore=args.eta_explore, gamma=args.gamma, sigma=args.sigma)
  sweep = make_sweep(hparams, seeds=range(args.seed, args.seed + args.reps))
  print(f"device {device_name()}, jax {jax.__version__}; {args.algo}; grid {grid.shape} = {grid.size} RBFs, "
        f"{sizes}, {args.reps} reps × {cfg.iterations} iterations × {cfg.rollouts}×{cfg.steps} samples", flush=True)

  chunk = 1 if args.sequential else args.reps
  run, compile_s = compile_chunked(make_train(env, learner, cfg), sweep, chunk)
  print(f"compiled in {compile_s:.1f} s", flush=True)
  done, run_s, first_state = [], 0.0, None
  hparams_run = dict(eta=args.eta, eta_explore=args.eta_explore, sigma=args.sigma, gamma=args.gamma,
                     theta0_scale=args.theta0_scale)
  for i in range(0, args.reps, chunk):
    states, metrics, seconds = run(i)
    run_s += seconds
    if "active_count" not in metrics:  # a global update (SADPP) refits every weight
      shape = metrics["test_reward"].shape
      metrics.update(active_count=np.full(shape, grid.size), active_fraction=np.ones(shape),
                     active_full=np.zeros(shape, bool))
    if args.proxy_nearest:
      metrics["proxy_count"] = finger.proxy_active_counts(grid, states.buffer, cfg.iterations,
                                                          cfg.samples_per_iteration,
                                                          min(args.proxy_nearest, grid.size))
    if first_state is None and args.save_checkpoint:  # restorable by render_hand.py --checkpoint
      host_hparams = jax.tree.map(lambda x: x[i:i + chunk], sweep.host_hparams)
      step = save_policy(args.save_checkpoint, env, learner, cfg, states,
                         {k: v for k, v in metrics.items() if k != "proxy_count"}, host_hparams)
      print(f"saved the runs' step {step} to {args.save_checkpoint}", flush=True)
    first_state = select_run(states, 0).learner_state if first_state is None else first_state
    done.append(metrics)
    merged = {k: np.concatenate([m[k] for m in done]) for k in done[0]}
    print(f"reps {i + 1}–{i + chunk} ran; {run_s:.1f} s so far", flush=True)
    final = i + chunk >= args.reps
    summary = finger.study_summary(
      merged, algo=args.algo, grid_size=grid.size, num_nearest=num_nearest, capacity=capacity,
      solver=learner.config.solver, config=cfg, sequential=args.sequential,
      seeds=range(args.seed, args.seed + merged["test_reward"].shape[0]), hparams=hparams_run, compile_s=compile_s,
      run_s=run_s, proxy_nearest=args.proxy_nearest)
    if final:
      print_table(summary, merged, args.proxy_nearest, num_nearest, args.sequential)
      traj = finger.policy_rollout(env, learner, first_state, select_run(sweep.hparams, 0), cfg.steps)
      summary["policy_rollout"] = dict(obs=traj["obs"].tolist(), action=traj["action"].tolist(),
                                       reward=traj["reward"].tolist())
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"finger_{tag}.json")
    with open(path, "w") as f:
      json.dump(summary, f, indent=1)
    if final:
      figures = finger.plot(args.out, merged, traj, spec, tag, "SADPP (dual)" if args.algo == "sadpp-dual" else "LUDPP")
      print(f"wrote {path} and {', '.join(figures)}")


if __name__ == "__main__":
  main()
