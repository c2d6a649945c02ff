"""KDPP on the reacher's 4n+1 increments vs on DMP primitives as its action set (thesis ch. 6, App. A).

  python -m scripts.studies.primitives_study --dofs 2 --seeds 10 --out docs/results/eaip/primitives.json

Both arms: the `thesis` preset (§5.2.1 values, get_preset("thesis", n)), absolute angles,
analytic kinematics, the same T and I and the same base control steps per iteration
(I·J = I·100): the plain arm runs J = 100 steps of the base reacher, the primitive arm
J = 100 // K macro steps of K base steps each (`envs_mjx.primitives`). Prints one table
row per (n, action set) and writes the summaries as JSON to --out.
"""

import argparse
import json
import pathlib
import time

from dpp_jax.xla_flags import configure_cpu

configure_cpu()

import envs_mjx  # noqa: E402
import jax  # noqa: E402
from dpp_jax.learners import kdpp  # noqa: E402
from scripts.studies.presets import get_preset  # noqa: E402
from scripts.studies.tables import summarise_runs  # noqa: E402
from dpp_jax.sweep import make_sweep, run_sweep  # noqa: E402
from dpp_jax.train import TrainConfig, make_train  # noqa: E402
from envs_mjx.primitives import reacher_primitive_env  # noqa: E402


def run_arm(env, dof: int, seeds: int, iterations: int | None):
  """10-seed vmapped sweep of KDPP with the thesis preset on ``env``: (summary, seconds)."""
  preset = get_preset("thesis", dof)
  cfg = TrainConfig(iterations=iterations or preset.train.iterations, rollouts=preset.train.rollouts,
                    steps=env.spec.horizon)
  learner = kdpp(env.spec, **preset.learner)
  sweep = make_sweep(preset.hparams, seeds=range(seeds), spec=env.spec)
  t0 = time.time()
  _, metrics = run_sweep(make_train(env, learner, cfg), sweep)
  metrics = jax.tree.map(lambda x: jax.device_get(x), metrics)
  seconds = time.time() - t0
  out = summarise_runs(metrics)
  out.update(seconds=seconds, actions=env.spec.num_actions, steps=cfg.steps, rollouts=cfg.rollouts,
             iterations=cfg.iterations, base_steps_per_iteration=cfg.rollouts * cfg.steps * getattr(env, "steps_per_action", 1),
             env=env.spec.name)
  return out


def main():
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--dofs", default="2", help="comma-separated n")
  p.add_argument("--seeds", type=int, default=10)
  p.add_argument("--iterations", type=int, default=None, help="T (default: the preset's 50)")
  p.add_argument("--steps-per-action", type=int, default=10, help="K base steps per primitive")
  p.add_argument("--mode", default="grid", help="primitive set: grid (all joints at once) or single_joint")
  p.add_argument("--arms", default="plain,primitives")
  p.add_argument("--out", default="docs/results/eaip/primitives.json")
  args = p.parse_args()
  rows = []
  for dof in (int(d) for d in args.dofs.split(",")):
    for arm in args.arms.split(","):
      if arm == "plain":
        env = envs_mjx.make_env("reacher", dof=dof, angles="absolute", kinematics="analytic")
      else:
        env = reacher_primitive_env(dof, "absolute", "analytic", args.steps_per_action, mode=args.mode)
      row = dict(dof=dof, arm=arm, **run_arm(env, dof, args.seeds, args.iterations))
      rows.append(row)
      print(json.dumps({k: row[k] for k in ("dof", "arm", "actions", "success_ever", "success_final",
                                            "first_success_mean", "dict_final_mean", "seconds")}), flush=True)
  print("\n| n | action set | A | J | success ever | success at T | first success (mean it.) | dictionary | wall s |")
  print("|---:|---|---:|---:|---:|---:|---:|---:|---:|")
  for r in rows:
    first = "–" if r["first_success_mean"] is None else f"{r['first_success_mean']:.1f}"
    print(f"| {r['dof']} | {r['arm']} | {r['actions']} | {r['steps']} | {r['success_ever']:.0%} | "
          f"{r['success_final']:.0%} | {first} | {r['dict_final_mean']:.0f} (max {r['dict_final_max']}) | {r['seconds']:.0f} |")
  out = pathlib.Path(args.out)
  out.parent.mkdir(parents=True, exist_ok=True)
  out.write_text(json.dumps({"args": vars(args), "rows": rows}, indent=1))
  print(f"wrote {out}")


if __name__ == "__main__":
  main()
