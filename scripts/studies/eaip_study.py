"""Thesis §A.3: IPs vs EaIPs on the 2-D toy task (Figs. A-2, A-3, A-4).

  python -m scripts.studies.eaip_study --out docs/results/eaip

Prints the mean DTW error per observed length (Fig. A-4) and writes fig_a2.png, fig_a3.png,
fig_a4.png and results.json under --out. Data: `dpp_jax.eaip.toy` (stand-ins for the
thesis's hand-drawn trajectories); evaluation: `scripts.studies.eaip.study`.
"""

import argparse
import json
import pathlib
import time


import dpp_jax.eaip as eaip
from dpp_jax.eaip import toy
from scripts.studies.eaip import plots, study


def main():
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--out", default="docs/results/eaip")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--noise-var", type=float, default=study.Settings().noise_var, help="σ² of A.10")
  p.add_argument("--env-noise-var", type=float, default=study.Settings().env_noise_var)
  p.add_argument("--lengths", default=",".join(map(str, study.Settings().lengths)))
  p.add_argument("--fig-a3-length", type=int, default=100)
  p.add_argument("--fig-a3-test", type=int, default=0, help="index of the test trajectory of Fig. A-3")
  args = p.parse_args()
  out = pathlib.Path(args.out)
  out.mkdir(parents=True, exist_ok=True)

  t0 = time.time()
  train, test = toy.train_test(args.seed)
  cfg = eaip.dmp_config(toy.N_STEPS)
  settings = study.Settings(args.noise_var, args.env_noise_var, tuple(int(x) for x in args.lengths.split(",")))
  res = study.fig_a4(train, test, cfg, settings)
  heights = toy.HEIGHTS + toy.NEW_HEIGHTS
  query = test.trajectories[args.fig_a3_test]
  sets = study.fig_a3(train, query, heights, cfg, settings, length=args.fig_a3_length)

  cols = ("ip_full", "eaip_full", "ip_x_only", "eaip_x_only")
  print("Fig. A-4: mean (std) over 15 test trajectories of DTW distance / T (px)")
  print(f"{'length':>6} " + " ".join(f"{c:>17}" for c in cols))
  for i, length in enumerate(settings.lengths):
    print(f"{length:>6} " + " ".join(f"{res[c][i].mean():9.1f} ({res[c][i].std():5.1f})" for c in cols))
  print(f"Fig. A-3: t* = {sets[0].t_star} for {args.fig_a3_length} observed X steps; "
        "mean-trajectory peak Y per object: " + ", ".join(f"e={s.height:.0f}: {s.mean[:, 1].max():.0f}" for s in sets)
        + "; clears its object: " + ", ".join(str(toy.clears(s.mean, s.height)) for s in sets))

  plots.fig_a2(train, test, out / "fig_a2.png")
  plots.fig_a3(sets, query, args.fig_a3_length, out / "fig_a3.png")
  plots.fig_a4(res, settings.lengths, out / "fig_a4.png")
  summary = {"settings": settings._asdict(), "seed": args.seed, "lengths": list(settings.lengths),
             "mean": {c: res[c].mean(1).tolist() for c in cols}, "std": {c: res[c].std(1).tolist() for c in cols},
             "fig_a3": {"t_star": sets[0].t_star, "peak_y": {f"{s.height:.0f}": float(s.mean[:, 1].max()) for s in sets},
                        "clears": {f"{s.height:.0f}": toy.clears(s.mean, s.height) for s in sets}}}
  (out / "results.json").write_text(json.dumps(summary, indent=1))
  print(f"wrote {out}/fig_a2.png fig_a3.png fig_a4.png results.json in {time.time() - t0:.0f} s")


if __name__ == "__main__":
  main()
