"""KDPP unscrewing a bottle cap with two PAM fingers (thesis §5.3.1, Figs. 5.10–5.11).

The task (`envs_mjx.BottleCap`, ``make_env("bottle_cap", touch=...)``): two PAM-driven
Shadow hand fingers, three joints each, turn a cap on a hinge; 625 actions (one joint of
each finger changes its valves per step), steps of 0.25 s, J = 50; the state is 32-D
with the four touch zones of each fingertip (``touch=True``) or 24-D without
(``touch=False``); r_t = reward_scale·Δφ, the cap's rotation during the step (rad), and
an episode stops once the cap has turned 120° (the thesis's stopping criterion
R_test ≥ 18, "when the cap has rotated more than 120°").

The study (§5.3.1): KDPP (`dpp_jax.learners.kdpp`, Alg. 6) with "the same parameters for
KDPP as used in the simulation experiment", i.e. the `thesis` preset of §5.2.1 in its
high-dimensional row (n ≥ 20: I = 10 rollouts, TOL = 0.05; γ = 0.95, σ = 0.1,
η = η_explore = 0.01, ρ_s = ρ_a = 1, zero prior, feature ridge), 10 rollouts × 50 steps
per iteration ("10×50 samples"), 10 iterations, 5 repetitions with touch and 5 without.
Each variant's repetitions are ONE ``jax.jit(jax.vmap(train))`` call over seeds
(`dpp_jax.sweep.make_sweep`), compiled ahead of time so that compilation and the run are
timed apart. The study's pieces are `scripts.studies.cap`; this script builds the
variants' envs (`scripts.studies.hand_tasks`), runs them and prints.

Dictionary capacity: by default C = T·I·J (5000), the number of samples a run collects,
so the dictionary can never fill (the ALD test admits at most one entry per sample) and
its size is comparable with the thesis's 2493.8 at iteration 10. [C, C] float32 is
100 MB per matrix per repetition; the Gram matrix and the Cholesky factor of K_DD are
carried, so 5 vmapped repetitions hold ~2 GB, and the C³ Cholesky is a few seconds per
iteration on two CPU cores. ``--capacity 4096`` (the thesis preset's 20/40-DOF value)
is 1.5× cheaper but may fill at iteration 9.

Reported per variant (`<out>/cap_study.json`, a table on stdout):
  - the learning curve of Fig. 5.10: the greedy test rollout's reward per iteration
    (mean ± std over repetitions) and the cap rotation it reached, in degrees:
    rotation = test reward / reward_scale (the rewards telescope to φ_J − φ_0, and the
    state freezes once the cap passed 120°), success = rotation ≥ 120°;
  - the dictionary size per iteration (thesis 2493.8 at iteration 10);
  - compile and run seconds of the vmapped call, seconds per iteration, and the
    learning computation alone: the T fits of repetition 0 replayed on its final sample
    buffer (`scripts.studies.evaluation.make_replay_fits`), unbatched, without the simulation — the analogue of the
    thesis's "entire computation time was 62.8 seconds" (the real hand's rollouts are not
    computation);
  - Fig. 5.11: a t-SNE map (scikit-learn) of the 32-D states of repetition 0's learning
    samples (all iterations) and its greedy test rollouts, coloured by the learned value
    V = L_ηΨ (eq. 3.14, `dpp_jax.operators.scaled_log_sum_exp`) of the final Ψ, with the
    test rollouts of iterations 1, 5, 7 and 9 drawn as arrows as in the thesis's figure.
    The per-iteration policies come from the replay (the dictionary only grows by
    appending, so Ψ_k lives on the final dictionary with α_k, b_k).
Figures: `fig5_10_learning.png`, `fig5_10_dictionary.png`, `fig5_11_tsne.png`.

Saved policies. Repetition 0's final `TrainState` of each variant is a
`dpp_jax.checkpoint` policy (a `Checkpointer` directory) in `<out>/policy_touch` and
`<out>/policy_notouch` (step = T; its meta is `run_meta(env, learner, config, hparams,
**extra)` with extra = variant, touch, seed, reward_scale, touch_scale). To replay the
learned policy:

    from dpp_jax.checkpoint import restore_policy
    from scripts.studies.cap import greedy_rollout
    from scripts.studies.hand_tasks import env_from_meta
    policy = restore_policy("docs/results/hand/cap/policy_touch", env_from_meta)
    traj = greedy_rollout(policy)          # obs [J+1, d_s], action [J], reward [J], rotation_deg [J+1]
    # or one action by hand:
    import jax, jax.numpy as jnp
    obs = policy.env.observe(policy.env_params, policy.env.reset(policy.env_params, jax.random.PRNGKey(0)))
    action = jnp.argmax(policy.learner.preferences(policy.learner_state, policy.hparams, obs))   # of 625

`restore_policy` rebuilds the learner, `TrainConfig` and hyperparameters from the saved
meta and checks them against it before reading any array (`scripts.studies.hand_tasks.env_from_meta`
rebuilds the cap env with the saved touch variant and scales).

The checkpoint holds the whole TrainState (the sample buffer, the [C, C] Gram matrix and
Cholesky factor included: 0.14 GB on disk at C = 5000), so a run can also be continued.

  python -m scripts.studies.cap_study --small                         # CI size: ~70 s on 2 CPU cores
  python -m scripts.studies.cap_study --out docs/results/hand/cap     # thesis size (5 + 5 reps): 20 min on 2 CPU cores
  python -m scripts.studies.cap_study --reps 20 --out runs/cap_gpu    # GPU-sized: more seeds per vmapped call
"""

from __future__ import annotations

import argparse
import os
import time

from dpp_jax.xla_flags import configure_cpu

configure_cpu()

import jax  # noqa: E402

from dpp_jax.env import StepOnce  # noqa: E402
from dpp_jax.learners import kdpp  # noqa: E402
from scripts.studies.tables import device_name, write_json  # noqa: E402
from scripts.studies import cap  # noqa: E402
from dpp_jax.train import TrainConfig  # noqa: E402
from scripts.studies.hand_tasks import CAP_VARIANTS, cap_params, task_env  # noqa: E402

DEFAULTS = dict(reps=5, iterations=10, rollouts=10, steps=50, capacity=None, tsne_points=2000)
SMALL = dict(reps=2, iterations=2, rollouts=2, steps=8, capacity=None, tsne_points=60)


def report(line: str) -> None:
  print(line, flush=True)


def build_variant(name: str, args) -> cap.Variant:
  """Env, learner, `TrainConfig`, trainer and the seeds' sweep of one variant."""
  env = StepOnce(task_env("cap", touch=CAP_VARIANTS[name]))
  config = TrainConfig(iterations=args.iterations, rollouts=args.rollouts, steps=args.steps)
  learner = kdpp(env.spec, **cap.learner_settings(args.preset, config, args.capacity, args.prior))
  params = cap_params(env, args.reward_scale, args.touch_scale)
  hparams = cap.study_hparams(args.preset, eta=args.eta, eta_explore=args.eta_explore, sigma=args.sigma, tol=args.tol,
                              state_bandwidth=args.state_bandwidth)
  extra = dict(variant=name, touch=CAP_VARIANTS[name], reward_scale=args.reward_scale, touch_scale=args.touch_scale)
  return cap.make_variant(name, env, params, learner, config, hparams,
                          range(args.seed_offset, args.seed_offset + args.reps), extra)


def print_table(rows: list[dict]) -> None:
  print(f"\n{'variant':>8} {'iter':>4} {'rotation ° mean ± std':>22} {'success':>7} {'dictionary':>17}")
  for row in rows:
    c = row["curves"]
    for k in range(row["iterations"]):
      rot, dic = c["rotation_deg"], c["dictionary_size"]
      print(f"{row['variant']:>8} {k + 1:>4} {rot['mean'][k]:>11.1f} ± {rot['std'][k]:<8.1f} "
            f"{c['success']['rate'][k]:>7.2f} {dic['mean'][k]:>9.1f} ± {dic['std'][k]:<6.1f}")
  print(f"\n{'variant':>8} {'reps':>4} {'final °':>14} {'ever':>5} {'dict T':>8} {'compile s':>9} {'run s':>8} "
        f"{'s/iter':>7} {'fit s':>6}   (thesis: 120° within 10 its, dict 2493.8, 62.8 s)")
  for row in rows:
    f = row["final_rotation_deg"]
    print(f"{row['variant']:>8} {row['reps']:>4} {f['mean']:>6.1f} ± {f['std']:<5.1f} "
          f"{row['success_ever_rate']:>5.2f} {row['dictionary_final']['mean']:>8.1f} {row['compile_s']:>9.1f} {row['run_s']:>8.1f} "
          f"{row['seconds_per_iteration']:>7.2f} {row['fit_replay']['run_s']:>6.2f}")


def parse_args(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--small", action="store_true", help="CPU/CI size: 2 reps, 2 iterations, 2 rollouts × 8 steps")
  p.add_argument("--reps", type=int, default=None, help="repetitions per variant (5)")
  p.add_argument("--iterations", type=int, default=None, help="T (10)")
  p.add_argument("--rollouts", type=int, default=None, help="I (10)")
  p.add_argument("--steps", type=int, default=None, help="J (50)")
  p.add_argument("--capacity", type=int, default=None, help="dictionary capacity (default T·I·J: never full)")
  p.add_argument("--variants", default="touch,notouch", help="comma list of touch, notouch")
  p.add_argument("--tsne-points", type=int, default=None, help="states in the t-SNE map (2000; 0 skips it)")
  p.add_argument("--seed-offset", type=int, default=0, help="seeds are seed_offset + range(reps)")
  p.add_argument("--preset", default="thesis-literal", choices=["thesis-literal", "thesis", "default"],
                 help="base settings (scripts.studies.presets, the n >= 20 row; `thesis`: lambda = sigma^2 with the cap's own "
                      "rho_a = 1, scripts.studies.cap.study_hparams); the flags below override them")
  p.add_argument("--prior", default=None, choices=["zero", "mean"], help="KDPP prior (thesis preset: zero)")
  p.add_argument("--eta", type=float, default=None, help="η (thesis 0.01)")
  p.add_argument("--eta-explore", type=float, default=None, help="η_explore (0.01)")
  p.add_argument("--sigma", type=float, default=None, help="σ (0.1)")
  p.add_argument("--tol", type=float, default=None, help="ALD TOL (0.05, the n >= 20 row of §5.2.1)")
  p.add_argument("--state-bandwidth", type=float, default=None, help="ρ_s (1)")
  p.add_argument("--reward-scale", type=float, default=1.0, help="r = scale·Δφ (rad); scaling r by c ≡ η·c")
  p.add_argument("--touch-scale", type=float, default=1.0, help="T = tanh(f / scale), f in N")
  p.add_argument("--no-policies", action="store_true", help="do not save the policy checkpoints")
  p.add_argument("--out", default="docs/results/hand")
  args = p.parse_args(argv)
  for name, value in (SMALL if args.small else DEFAULTS).items():
    if getattr(args, name) is None:
      setattr(args, name, value)
  args.variants = [v.strip() for v in args.variants.split(",") if v.strip()]
  unknown = [v for v in args.variants if v not in CAP_VARIANTS]
  if unknown or not args.variants:
    p.error(f"--variants must be a comma list of {', '.join(CAP_VARIANTS)}, got {unknown or args.variants}")
  return args


def main(argv=None) -> dict:
  args = parse_args(argv)
  os.makedirs(args.out, exist_ok=True)
  print(f"device {device_name()}, jax {jax.__version__}, load {os.getloadavg()[0]:.1f}", flush=True)
  start = time.perf_counter()
  variants = [build_variant(name, args) for name in args.variants]
  for v in variants:
    print(f"[{v.name}] {v.env.spec.obs_size}-D state, {v.env.spec.num_actions} actions, {v.sweep.size} reps × "
          f"{args.iterations} iterations × {args.rollouts}×{args.steps} samples, capacity "
          f"{v.learner.config.capacity}", flush=True)
  # Fig. 5.11 maps the 32-D states: the touch variant's (else the first variant's).
  by_name = {v.name: v for v in variants}
  tsne_variant = (by_name.get("touch", variants[0])) if args.tsne_points > 0 else None
  programs = cap.study_programs(variants, tsne_variant, report)
  rows, tsne = [], None
  for v in variants:
    row, mapped = cap.run_variant(v, programs, out=args.out, save_policies=not args.no_policies,
                                  tsne_points=args.tsne_points if v is tsne_variant else None, seed=args.seed_offset,
                                  report=report)
    rows.append(row)
    tsne = mapped or tsne
  figures = [
    cap.plot_curves(os.path.join(args.out, "fig5_10_learning.png"), rows, "rotation_deg",
                    "cap rotation of the greedy test (°)", "KDPP, bottle cap: test rollout per iteration",
                    hline=120.0, hlabel="stop: 120°"),
    cap.plot_curves(os.path.join(args.out, "fig5_10_dictionary.png"), rows, "dictionary_size",
                    "dictionary size", "KDPP dictionary per iteration",
                    hline=cap.THESIS["dictionary_size_final"], hlabel="thesis 2493.8 at iteration 10"),
  ]
  summary = dict(device=device_name(), jax=jax.__version__, load_end=os.getloadavg()[0], small=args.small,
                 argv=list(argv) if argv is not None else None, wall_s=time.perf_counter() - start,
                 thesis=cap.THESIS, rows=rows, tsne=tsne, figures=figures + ([tsne["figure"]] if tsne else []))
  write_json(os.path.join(args.out, "cap_study.json"), summary)
  print_table(rows)
  print(f"\nwrote {os.path.join(args.out, 'cap_study.json')} and {', '.join(summary['figures'])} "
        f"({summary['wall_s']:.0f} s)")
  return summary


if __name__ == "__main__":
  main()
