"""How many greedy actions change per iteration: the share of KLSPI's cross term that is new.

LSTD-Q's cross term ΦᵀΦ'_π sums φ(s_n, a_n) φ(s'_n, π_k(s'_n))ᵀ over every reused sample.
A sample whose greedy action π_k(s'_n) equals π_{k−1}(s'_n) contributes what it did at the
previous iteration (kernel values between fixed points never change), so the share of
samples whose greedy action changed bounds what an incremental cross term would save
(docs/reference/performance.md, "KLSPI's cross term"). One run, iteration by iteration:

  python -m scripts.probes.klspi_churn --dof 5 --iterations 15
"""

from __future__ import annotations

import argparse
import dataclasses

from dpp_jax.xla_flags import configure_cpu

configure_cpu()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import envs_mjx  # noqa: E402
from dpp_jax.learners import make_learner  # noqa: E402
from scripts.studies.presets import get_preset  # noqa: E402
from dpp_jax.train import loop_init, loop_iteration, make_loop  # noqa: E402


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--dof", type=int, default=5)
  p.add_argument("--iterations", type=int, default=15)
  p.add_argument("--algo", default="klspi", help="any kernel learner (klspi, klspe, kdpp)")
  p.add_argument("--preset", default="reading")
  p.add_argument("--angles", default=None, help="default: absolute below 10 DOF, relative from 10")
  p.add_argument("--seed", type=int, default=100)
  args = p.parse_args(argv)
  preset = get_preset(args.preset, args.dof)
  cfg = dataclasses.replace(preset.train, iterations=args.iterations)
  angles = args.angles or ("relative" if args.dof >= 10 else "absolute")
  env = envs_mjx.make_env("reacher", dof=args.dof, angles=angles, kinematics="analytic")
  options = dict(preset.learner)
  if args.algo != "kdpp":
    options.pop("prior", None)
  learner = make_learner(args.algo, env.spec, **options)
  loop, hp = make_loop(env, learner, cfg), preset.hparams
  step = jax.jit(lambda state: loop_iteration(loop, hp, state)[0])
  greedy = jax.jit(lambda ls, obs: jnp.argmax(jax.vmap(lambda o: learner.preferences(ls, hp, o))(obs), axis=1))
  state = loop_init(loop, jax.random.PRNGKey(args.seed), hp)
  print(f"{args.algo}, {args.dof} DOF ({angles}), preset {args.preset}, seed {args.seed}")
  print("iteration  samples  dictionary  changed share of the earlier samples")
  for k in range(args.iterations):
    new = step(state)
    old_rows = int(state.buffer.size)
    next_obs = new.buffer.data.next_obs[:old_rows]
    share = float("nan")
    if old_rows:
      share = float(np.mean(np.asarray(greedy(state.learner_state, next_obs))
                            != np.asarray(greedy(new.learner_state, next_obs))))
    print(f"{k:>9} {int(new.buffer.size):>8} {int(new.learner_state.dictionary.size):>11}  {share:.3f}", flush=True)
    state = new


if __name__ == "__main__":
  main()
