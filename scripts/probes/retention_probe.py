"""Where the greedy test of a trained KDPP run ends: the cycle it falls into and where.

Trains `--seeds` runs of the reacher under a reading (one vmapped program, the options of
scripts/studies/reading_study.py), replays each run's final greedy test and prints, per run,
success ever and at the last iteration, the period of the cycle the test ends in
(`results.final_cycle`: 1 standing still, 2 a move and its reverse), its last reward and
the actions it uses; then the share of final tests, succeeding or not, that end in each
period (docs/lab/chapter5_reading_study.md, "Why the greedy policy loses a success").

  python -m scripts.probes.retention_probe --dof 2 --angles absolute --seeds 20
"""

from __future__ import annotations

import argparse
import collections

from dpp_jax.xla_flags import configure_cpu

configure_cpu()

import jax  # noqa: E402
import numpy as np  # noqa: E402

import envs_mjx  # noqa: E402
from dpp_jax.learners import make_learner  # noqa: E402
from scripts.studies.presets import get_preset  # noqa: E402
from scripts.studies.tables import final_cycle  # noqa: E402
from dpp_jax.sweep import make_sweep, run_sweep  # noqa: E402
from dpp_jax.train import make_loop, make_train, rollout, test_score  # noqa: E402


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--dof", type=int, default=2)
  p.add_argument("--angles", default="absolute")
  p.add_argument("--preset", default="thesis")
  p.add_argument("--regularizer", default="sigma2")
  p.add_argument("--prior", default="zero")
  p.add_argument("--action-bandwidth", type=float, default=None, help="ρ_a (default: the preset's)")
  p.add_argument("--seeds", type=int, default=8)
  p.add_argument("--seed-offset", type=int, default=0)
  args = p.parse_args(argv)

  preset = get_preset(args.preset, args.dof)
  env = envs_mjx.make_env("reacher", dof=args.dof, angles=args.angles, kinematics="analytic")
  learner = make_learner("kdpp", env.spec, **dict(preset.learner, regularizer=args.regularizer, prior=args.prior))
  grid = {} if args.action_bandwidth is None else {"action_bandwidth": [args.action_bandwidth]}
  sweep = make_sweep(preset.hparams, seeds=range(args.seed_offset, args.seed_offset + args.seeds), grid=grid)
  states, metrics = run_sweep(make_train(env, learner, preset.train), sweep)
  loop = make_loop(env, learner, preset.train)

  def final_test(learner_state, hparams):
    traj, _ = rollout(loop.env, loop.eval_params, lambda obs: learner.preferences(learner_state, hparams, obs),
                      jax.random.PRNGKey(0), loop.config.steps, greedy=True)
    return traj, test_score(traj.reward, loop.env.spec.test_metric)  # greedy_test's score, one rollout

  traj, score = jax.device_get(jax.jit(jax.vmap(final_test))(states.learner_state, sweep.hparams))
  success = np.asarray(metrics["success"], bool)
  recorded = np.asarray(metrics["test_reward"])[:, -1]
  periods = final_cycle(np.concatenate([traj.obs, traj.next_obs[:, -1:]], axis=1))
  stop = env.spec.num_actions - 1
  table = collections.Counter()
  for r in range(sweep.size):
    final = bool(success[r, -1])
    table[(final, int(periods[r]))] += 1
    used = collections.Counter(np.asarray(traj.action[r]).tolist()).most_common(3)
    print(f"seed {sweep.seeds[r]:>3}: success ever {int(success[r].any())} final {int(final)} "
          f"ends in period {periods[r]} last reward {score[r]:8.3f} (recorded {recorded[r]:8.3f}) "
          f"actions {used} stop used {int(np.any(traj.action[r] == stop))}")
  print(f"\n{sweep.size} runs, n = {args.dof} {args.angles}: final tests by outcome and the cycle they end in")
  for final in (True, False):
    row = {p: table[(final, p)] for p in range(5) if table[(final, p)]}
    print(f"  {'succeeding' if final else 'failing':>10}: {row} (period: runs; 0 = no cycle)")


if __name__ == "__main__":
  main()
