"""LUDPP (or exact SADPP) on the PAM finger (thesis §4.3.3, Figs. 4.11–4.13): the study's pieces.

`scripts/studies/finger_study.py` builds the env and the learner, runs the repetitions and
prints; these compute what it reports and writes.

  convergence           first successful iteration, and the first one from which every later test succeeds
  proxy_active_counts   the distinct RBF centres P_NNS = 500 would activate on each iteration's samples
  study_summary         the JSON summary of the repetitions done so far
  merge_summaries       one summary from parts of the same study run apart (other seeds, sessions)
  policy_rollout        rep 0's greedy test rollout with its valve commands
  plot, plot_policy     Fig. 4.11 (learning curve, fraction of RBFs updated), Fig. 4.13 (one rollout)
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np

from dpp_jax import features
from scripts.studies.evaluation import greedy_trajectory
from scripts.studies.tables import device_name

THESIS = dict(active_percent=9.71, active_count=51606.17, converged_iteration=15,
              seconds_per_iteration=600.0, note="Xeon E5-2697 v2, Matlab, real hand (§4.3.3)")
SETTINGS = ("grid_size", "num_nearest", "capacity", "solver", "iterations", "rollouts", "steps", "hparams")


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


def policy_rollout(env, learner, learner_state, hparams, steps: int) -> dict:
  """The greedy test rollout (`scripts.studies.evaluation.greedy_trajectory`, key ``jax.random.key(0)``,
  the env's default params): obs [J+1, 8], action [J], reward [J] and valves [J, 4]."""
  traj = greedy_trajectory(env, env.default_params(), learner, learner_state, hparams, steps, jax.random.key(0))
  return dict(traj, valves=env.spec.action_table[traj["action"]])


def study_summary(metrics: dict, *, algo: str, grid_size: int, num_nearest: int | None, capacity: int, solver: str,
                  config, sequential: bool, seeds: list[int], hparams: dict, compile_s: float, run_s: float,
                  proxy_nearest: int | None) -> dict:
  """The JSON summary of the repetitions in `metrics` (name -> [R, T]; ``active_count``,
  ``active_fraction``, ``active_full`` included, ``proxy_count`` where counted): settings,
  timings, curves and convergence. Adds ``proxy_fraction`` to `metrics` where counted.

  Seconds per iteration are the vmapped call's over T, or per rep when `sequential`.
  """
  reps = metrics["test_reward"].shape[0]
  if "proxy_count" in metrics:
    metrics["proxy_fraction"] = metrics["proxy_count"] / grid_size
  seconds_per_iteration = run_s / config.iterations / (1 if not sequential else reps)
  success = metrics["success"].astype(bool)
  first, stable = convergence(success)
  reward = metrics["test_reward"]
  summary = dict(
    device=device_name(), jax=jax.__version__, algo=algo, grid_size=grid_size, num_nearest=num_nearest,
    capacity=capacity, solver=solver, reps=reps, iterations=config.iterations, rollouts=config.rollouts,
    steps=config.steps, sequential=sequential, seeds=list(seeds),
    hparams=dict(hparams),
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
    summary["proxy_nearest"] = proxy_nearest
    summary["proxy_count_mean"] = metrics["proxy_count"].mean(0).tolist()
    summary["proxy_fraction_mean"] = float(metrics["proxy_fraction"].mean())
  summary["curves"] = {k: np.asarray(v).tolist() for k, v in metrics.items()
                       if k in ("test_reward", "success", "active_count", "proxy_count")}
  return summary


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


def summary_figures(out: str, summary: dict, spec, tag: str) -> list[str]:
  """Figs. 4.11 and 4.13 redrawn from a (merged) summary's curves and its rep-0 rollout
  (none without a rollout)."""
  metrics = {k: np.asarray(v) for k, v in summary["curves"].items()}
  metrics["active_fraction"] = metrics["active_count"] / summary["grid_size"]
  if "proxy_count" in metrics:
    metrics["proxy_fraction"] = metrics["proxy_count"] / summary["grid_size"]
  if "policy_rollout" not in summary:
    return []
  traj = {k: np.asarray(v) for k, v in summary["policy_rollout"].items()}
  traj["valves"] = np.asarray(spec.action_table)[traj["action"]]
  return plot(out, metrics, traj, spec, tag, "SADPP (dual)" if summary.get("algo") == "sadpp-dual" else "LUDPP")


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
