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

Sizes. The active set's capacity must hold the distinct NNS centres of one iteration's
250 samples, up to 250·P_NNS = 125000 at P_NNS = 500 (the thesis averaged 51606; on our
samples 70000–92500, docs/results_hand.md), and `dpp_jax.learners.ludpp` solves the active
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

  python scripts/finger_study.py --small                        # CPU: 18 min on 2 shared cores
  python scripts/finger_study.py --algo sadpp-dual              # full SADPP, 3^12 RBFs (CPU: minutes)
  python scripts/finger_study.py --merge a/finger_p500.json,b/finger_p500.json --out c   # reps run apart
  python scripts/finger_study.py --sequential --capacity 98304   # thesis P_NNS = 500: H200
"""

from __future__ import annotations

import argparse
import json
import os
import time

from dpp_jax.xla_flags import configure_cpu

configure_cpu()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import envs_mjx  # noqa: E402
from dpp_jax import features  # noqa: E402
from dpp_jax.hparams import HParams  # noqa: E402
from dpp_jax.learners.linear import sadpp  # noqa: E402
from dpp_jax.learners.ludpp import ludpp  # noqa: E402
from dpp_jax.sweep import make_sweep, select_run  # noqa: E402
from dpp_jax.train import TrainConfig, make_train, rollout  # noqa: E402
from dpp_jax.results import device_name  # noqa: E402
from linear_study import with_random_init  # noqa: E402  (scripts/ is on sys.path)

THESIS = dict(active_percent=9.71, active_count=51606.17, converged_iteration=15,
              seconds_per_iteration=600.0, note="Xeon E5-2697 v2, Matlab, real hand (§4.3.3)")


def convergence(success: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Per run [R]: first successful iteration (1-based; 0 = never) and the first
  iteration from which every later test succeeds (0 = never)."""
  runs, iters = success.shape
  first = np.where(success.any(1), success.argmax(1) + 1, 0)
  stable = np.zeros(runs, int)
  for r in range(runs):
    for k in range(iters):
      if success[r, k:].all():
        stable[r] = k + 1
        break
  return first, stable


def proxy_active_counts(grid, buffer, iterations: int, per_iteration: int, num: int) -> np.ndarray:
  """[R, T] distinct centres that P_NNS = `num` activates on each iteration's samples."""
  nearest = jax.jit(jax.vmap(lambda o, a: features.nearest_centers(grid, o, a, num)[0]))
  obs, act = np.asarray(buffer.data.obs), np.asarray(buffer.data.action)
  counts = np.zeros((obs.shape[0], iterations), int)
  for r in range(obs.shape[0]):
    for k in range(iterations):
      rows = slice(k * per_iteration, (k + 1) * per_iteration)
      idx = nearest(jnp.asarray(obs[r, rows]), jnp.asarray(act[r, rows]))
      counts[r, k] = np.unique(np.asarray(idx)).size
  return counts


def greedy_trajectory(env, learner, learner_state, hparams, steps: int) -> dict:
  params = env.default_params()
  logits = lambda obs: learner.preferences(learner_state, hparams, obs)  # noqa: E731
  traj, _ = jax.jit(lambda k: rollout(env, params, logits, k, steps, greedy=True))(jax.random.key(0))
  obs = np.concatenate([np.asarray(traj.obs[:1]), np.asarray(traj.next_obs)])
  return dict(obs=obs, action=np.asarray(traj.action), reward=np.asarray(traj.reward),
              valves=env.spec.action_table[np.asarray(traj.action)])


def plot(out: str, metrics: dict, traj: dict, spec, tag: str, algo: str = "LUDPP") -> list[str]:
  """Fig. 4.11 (learning curve ± std, fraction of RBFs updated) and Fig. 4.13."""
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  paths = []
  reward = np.asarray(metrics["test_reward"])
  its = np.arange(1, reward.shape[1] + 1)
  fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
  mean, std = reward.mean(0), reward.std(0)
  axes[0].plot(its, mean, "o-", label="mean test reward")
  axes[0].fill_between(its, mean - std, mean + std, alpha=0.25, label="± std")
  axes[0].axhline(spec.success_threshold, color="k", ls="--", lw=1, label="success −100")
  axes[0].set(xlabel="iteration", ylabel="reward of the last test state", title=f"{algo}, finger ({tag})")
  axes[0].legend(fontsize=8)
  frac = 100 * np.asarray(metrics["active_fraction"])
  axes[1].plot(its, frac.mean(0), "o-", label="active (this run)")
  axes[1].fill_between(its, frac.mean(0) - frac.std(0), frac.mean(0) + frac.std(0), alpha=0.25)
  if "proxy_fraction" in metrics:
    pf = 100 * np.asarray(metrics["proxy_fraction"])
    axes[1].plot(its, pf.mean(0), "s-", label="P_NNS = 500 on these samples")
  axes[1].axhline(THESIS["active_percent"], color="k", ls="--", lw=1, label="thesis 9.71 %")
  axes[1].set(xlabel="iteration", ylabel="% of 531441 RBFs updated", title="fraction of RBFs updated")
  axes[1].legend(fontsize=8)
  fig.tight_layout()
  paths.append(os.path.join(out, f"fig4_11_learning_{tag}.png"))
  fig.savefig(paths[-1], dpi=110)
  plt.close(fig)
  return paths + [plot_policy(out, traj, tag)]


def plot_policy(out: str, traj: dict, tag: str) -> str:
  """Fig. 4.13: valve commands, pressures and joint angles of one greedy rollout."""
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  obs, valves = np.asarray(traj["obs"]), np.asarray(traj["valves"])
  t = 0.25 * np.arange(obs.shape[0])
  names = ["a1 (flexor a)", "a2 (extensor a)", "b1 (flexor b)", "b2 (extensor b)"]
  fig, axes = plt.subplots(4, 3, figsize=(12, 8), sharex=True)
  for i in range(4):
    axes[i, 0].step(t, np.append(valves[:, i], valves[-1, i]), where="post")
    axes[i, 0].set(ylim=(-1.3, 1.3), yticks=[-1, 0, 1], ylabel=names[i])
    axes[i, 1].plot(t, obs[:, [2, 3, 6, 7][i]])
    axes[i, 1].set(ylim=(90, 310), ylabel="P (kPa)")
  for j, (col, target, label) in enumerate(((0, 1.5, "θ_a"), (4, 1.0, "θ_b"))):
    axes[j, 2].plot(t, obs[:, col])
    axes[j, 2].axhline(target, color="k", ls="--", lw=1)
    axes[j, 2].set(ylabel=f"{label} (rad)")
    axes[j + 2, 2].plot(t, obs[:, col + 1])
    axes[j + 2, 2].set(ylabel=f"d{label}/dt (rad/s)")
  axes[0, 0].set_title("valve command (−1 deflate, 0 hold, +1 inflate)")
  axes[0, 1].set_title("pressure")
  axes[0, 2].set_title("joint angle / velocity")
  for ax in axes[-1]:
    ax.set_xlabel("time (s)")
  fig.suptitle(f"greedy test rollout of the learned policy, repetition 0 ({tag}); "
               f"last reward {traj['reward'][-1]:.1f}")
  fig.tight_layout()
  path = os.path.join(out, f"fig4_13_policy_{tag}.png")
  fig.savefig(path, dpi=110)
  plt.close(fig)
  return path


SETTINGS = ("grid_size", "num_nearest", "capacity", "solver", "iterations", "rollouts", "steps", "hparams")


def merge_summaries(summaries: list[dict], first_seeds: list[int] | None = None) -> dict:
  """One summary from runs of the same study made apart (other seeds, other sessions).

  Args:
    summaries: the parts' JSON summaries (as `report` writes them).
    first_seeds: each part's first seed, for parts written before summaries recorded
      ``seeds`` (their reps then ran seeds first_seed, first_seed + 1, ...).

  Returns:
    The summary over all reps, sorted by seed: curves, success, convergence and active
    fractions recomputed from the per-rep curves; ``parts`` keeps each part's device,
    seeds and timings; seconds per iteration is per rep (total run time / reps / T) when
    every part ran one rep at a time, else None. Rep 0's greedy rollout is the first part's.

  Raises:
    ValueError: the parts' settings differ, or two parts share a seed.
  """
  base = summaries[0]
  for other in summaries[1:]:
    differs = [k for k in (*SETTINGS, "algo") if other.get(k, "ludpp" if k == "algo" else None)
               != base.get(k, "ludpp" if k == "algo" else None)]
    if differs:
      raise ValueError(f"cannot merge finger studies whose settings differ in {differs}")
  seeds = []
  for i, part in enumerate(summaries):
    if "seeds" in part:
      seeds.append(list(part["seeds"]))
    elif first_seeds is not None:
      seeds.append(list(range(first_seeds[i], first_seeds[i] + part["reps"])))
    else:
      raise ValueError("a part records no seeds: pass first_seeds (--merge-first-seeds)")
  flat = [s for part in seeds for s in part]
  if len(set(flat)) != len(flat):
    raise ValueError(f"cannot merge: the parts share seeds {sorted(flat)}")
  order = np.argsort(flat)
  curves = {k: np.concatenate([np.asarray(part["curves"][k]) for part in summaries])[order]
            for k in base["curves"] if all(k in part["curves"] for part in summaries)}
  reward, success = curves["test_reward"], curves["success"].astype(bool)
  first, stable = convergence(success)
  active_fraction = curves["active_count"] / base["grid_size"]
  reps, iterations = reward.shape
  run_s = float(sum(part["run_s"] for part in summaries))
  merged = {k: base[k] for k in ("jax", *SETTINGS, "thesis") if k in base}
  merged.update(
    algo=base.get("algo", "ludpp"), device=sorted({part["device"] for part in summaries}), reps=reps,
    seeds=sorted(flat), sequential=all(part.get("sequential") for part in summaries),
    parts=[dict(device=part["device"], seeds=sd, compile_s=part["compile_s"], run_s=part["run_s"],
                seconds_per_iteration=part["seconds_per_iteration"]) for part, sd in zip(summaries, seeds)],
    run_s=run_s,
    seconds_per_iteration=run_s / reps / iterations if all(part.get("sequential") for part in summaries) else None,
    test_reward_mean=reward.mean(0).tolist(), test_reward_std=reward.std(0).tolist(),
    success_rate=success.mean(0).tolist(), final_success_rate=float(success[:, -1].mean()),
    first_success=first.tolist(), converged_from=stable.tolist(),
    active_count_mean=curves["active_count"].mean(0).tolist(), active_fraction_mean=float(active_fraction.mean()),
    active_full=any(part["active_full"] for part in summaries), nan=any(part["nan"] for part in summaries),
    curves={k: v.tolist() for k, v in curves.items()},
  )
  if "proxy_count" in curves:
    merged["proxy_fraction_mean"] = float((curves["proxy_count"] / base["grid_size"]).mean())
  first_part = summaries[int(np.argmin([min(sd) for sd in seeds]))]
  if "policy_rollout" in first_part:
    merged["policy_rollout"] = first_part["policy_rollout"]
  return merged


def merge_main(args):
  """--merge: writes the merged JSON and redraws Figs. 4.11 and 4.13 from it."""
  paths = args.merge.split(",")
  summaries = []
  for path in paths:
    with open(path) as f:
      summaries.append(json.load(f))
  first_seeds = [int(s) for s in args.merge_first_seeds.split(",")] if args.merge_first_seeds else None
  merged = merge_summaries(summaries, first_seeds)
  tag = os.path.splitext(os.path.basename(paths[0]))[0].removeprefix("finger_")
  os.makedirs(args.out, exist_ok=True)
  path = os.path.join(args.out, f"finger_{tag}.json")
  with open(path, "w") as f:
    json.dump(merged, f, indent=1)
  spec = envs_mjx.make_env("finger").spec
  metrics = {k: np.asarray(v) for k, v in merged["curves"].items()}
  metrics["active_fraction"] = metrics["active_count"] / merged["grid_size"]
  if "proxy_count" in metrics:
    metrics["proxy_fraction"] = metrics["proxy_count"] / merged["grid_size"]
  figures = []
  if "policy_rollout" in merged:
    traj = {k: np.asarray(v) for k, v in merged["policy_rollout"].items()}
    traj["valves"] = np.asarray(spec.action_table)[traj["action"]]
    figures = plot(args.out, metrics, traj, spec, tag, "SADPP (dual)" if merged["algo"] == "sadpp-dual" else "LUDPP")
  print(f"merged {len(paths)} parts: {merged['reps']} reps (seeds {merged['seeds']}); success per iteration "
        f"{np.round(merged['success_rate'], 2).tolist()}; first success {merged['first_success']}, stable from "
        f"{merged['converged_from']}; RBFs updated {100 * merged['active_fraction_mean']:.2f} %; wrote {path}"
        + (f" and {', '.join(figures)}" if figures else ""))
  return merged


def main():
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
                      "for scripts/render_hand.py --checkpoint")
  args = p.parse_args()
  if args.merge:
    merge_main(args)
    return

  env = envs_mjx.make_env("finger")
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
  fn = jax.jit(jax.vmap(make_train(env, learner, cfg)))
  part = lambda tree, i: jax.tree.map(lambda x: x[i:i + chunk], tree)  # noqa: E731
  t0 = time.perf_counter()
  compiled = fn.lower(part(sweep.keys, 0), part(sweep.hparams, 0)).compile()
  compile_s = time.perf_counter() - t0
  print(f"compiled in {compile_s:.1f} s", flush=True)
  done, run_s, first_state = [], 0.0, None
  for i in range(0, args.reps, chunk):
    t0 = time.perf_counter()
    states, metrics = jax.block_until_ready(compiled(part(sweep.keys, i), part(sweep.hparams, i)))
    run_s += time.perf_counter() - t0
    metrics = {k: np.asarray(v) for k, v in metrics.items()}
    if "active_count" not in metrics:  # a global update (SADPP) refits every weight
      shape = metrics["test_reward"].shape
      metrics.update(active_count=np.full(shape, grid.size), active_fraction=np.ones(shape),
                     active_full=np.zeros(shape, bool))
    if args.proxy_nearest:
      metrics["proxy_count"] = proxy_active_counts(grid, states.buffer, cfg.iterations,
                                                   cfg.samples_per_iteration,
                                                   min(args.proxy_nearest, grid.size))
    if first_state is None and args.save_checkpoint:
      save_runs(args.save_checkpoint, env, learner, cfg, states, metrics, part(sweep.host_hparams, i))
    first_state = select_run(states, 0).learner_state if first_state is None else first_state
    done.append(metrics)
    merged = {k: np.concatenate([m[k] for m in done]) for k in done[0]}
    print(f"reps {i + 1}–{i + chunk} ran; {run_s:.1f} s so far", flush=True)
    report(args, env, learner, grid, cfg, merged, first_state, select_run(sweep.hparams, 0),
           num_nearest, capacity, tag, compile_s, run_s, final=i + chunk >= args.reps)


def save_runs(directory, env, learner, cfg, states, metrics, host_hparams):
  """One checkpoint step (T) of a batch of finished runs, restorable by render_hand.py."""
  from dpp_jax import checkpoint as ckpt

  meta = ckpt.run_meta(env.spec, learner, cfg, host_hparams)
  with ckpt.Checkpointer(directory, max_to_keep=1) as checkpointer:
    step = ckpt.state_step(states)
    if checkpointer.latest_step() is not None:
      raise ValueError(f"--save-checkpoint {directory} already holds a checkpoint: choose an empty directory")
    checkpointer.save(step, states, {k: v for k, v in metrics.items() if k != "proxy_count"}, meta)
  print(f"saved the runs' step {step} to {directory}", flush=True)


def report(args, env, learner, grid, cfg, metrics, learner_state, hparams0, num_nearest, capacity,
           tag, compile_s, run_s, final):
  """Prints the table and writes the JSON and figures for the reps done so far."""
  spec = env.spec
  reps = metrics["test_reward"].shape[0]
  if "proxy_count" in metrics:
    metrics["proxy_fraction"] = metrics["proxy_count"] / grid.size
  seconds_per_iteration = run_s / cfg.iterations / (1 if not args.sequential else reps)
  success = metrics["success"].astype(bool)
  first, stable = convergence(success)
  reward = metrics["test_reward"]
  summary = dict(
    device=device_name(), jax=jax.__version__, algo=args.algo, grid_size=grid.size, num_nearest=num_nearest,
    capacity=capacity, solver=learner.config.solver, reps=reps, iterations=cfg.iterations, rollouts=cfg.rollouts,
    steps=cfg.steps, sequential=args.sequential, seeds=list(range(args.seed, args.seed + reps)),
    hparams=dict(eta=args.eta, eta_explore=args.eta_explore, sigma=args.sigma,
                 gamma=args.gamma, theta0_scale=args.theta0_scale),
    compile_s=compile_s, run_s=run_s, seconds_per_iteration=seconds_per_iteration,
    test_reward_mean=reward.mean(0).tolist(), test_reward_std=reward.std(0).tolist(),
    success_rate=success.mean(0).tolist(), final_success_rate=float(success[:, -1].mean()),
    first_success=first.tolist(), converged_from=stable.tolist(),
    active_count_mean=metrics["active_count"].mean(0).tolist(),
    active_fraction_mean=float(metrics["active_fraction"].mean()),
    active_full=bool(metrics["active_full"].any()), nan=bool(metrics["nan"].any()),
    thesis=THESIS,
  )
  if "proxy_count" in metrics:
    summary["proxy_nearest"] = args.proxy_nearest
    summary["proxy_count_mean"] = metrics["proxy_count"].mean(0).tolist()
    summary["proxy_fraction_mean"] = float(metrics["proxy_fraction"].mean())
  per = "per rep, one at a time" if args.sequential else f"for {reps} vmapped reps"

  if final:
    print(f"\n{'iter':>4} {'test reward mean ± std':>24} {'success':>8} {'active %':>9}"
          + (f" {f'P{args.proxy_nearest} %':>7}" if "proxy_count" in metrics else ""))
    for k in range(cfg.iterations):
      line = (f"{k + 1:>4} {reward[:, k].mean():>12.1f} ± {reward[:, k].std():<9.1f} "
              f"{success[:, k].mean():>8.2f} {100 * metrics['active_fraction'][:, k].mean():>9.3f}")
      if "proxy_count" in metrics:
        line += f" {100 * metrics['proxy_fraction'][:, k].mean():>7.2f}"
      print(line)
    print(f"\nfirst success per rep {first.tolist()}, every later test succeeds from {stable.tolist()} "
          f"(0 = never; thesis: converged by iteration 15)")
    rule = f"P_NNS {num_nearest}" if num_nearest else "global update"
    print(f"RBFs updated: {100 * summary['active_fraction_mean']:.3f} % on average ({rule})"
          + (f"; P_NNS {args.proxy_nearest} on the same samples: {100 * summary['proxy_fraction_mean']:.2f} %"
             if "proxy_count" in metrics else "") + " (thesis 9.71 %)")
    print(f"seconds per iteration: {seconds_per_iteration:.2f} {per} (compile {compile_s:.1f} s); "
          f"thesis ~600 s per iteration for one run")

  os.makedirs(args.out, exist_ok=True)
  path = os.path.join(args.out, f"finger_{tag}.json")
  summary["curves"] = {k: np.asarray(v).tolist() for k, v in metrics.items()
                       if k in ("test_reward", "success", "active_count", "proxy_count")}
  if final:
    traj = greedy_trajectory(env, learner, learner_state, hparams0, cfg.steps)
    summary["policy_rollout"] = dict(obs=traj["obs"].tolist(), action=traj["action"].tolist(),
                                     reward=traj["reward"].tolist())
  with open(path, "w") as f:
    json.dump(summary, f, indent=1)
  if final:
    figures = plot(args.out, metrics, traj, spec, tag, "SADPP (dual)" if args.algo == "sadpp-dual" else "LUDPP")
    print(f"wrote {path} and {', '.join(figures)}")

if __name__ == "__main__":
  main()
