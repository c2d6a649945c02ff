"""Our headline rows beside the thesis's 10-repetition statistic (docs/results/thesis_figures.md).

For each row with per-run results in docs/results/ (the metrics ``.npz`` files that
``scripts/reading_study.py --save-metrics`` and ``scripts/ch5_study.py`` write, with
``success`` [runs, T]; the cap study's ``cap_study.json``, whose rows carry the per-rep
success curve), the success rates and the distribution of the success rate of a group of
10 of these runs (5 for the cap, the thesis's Fig. 5.10 repetitions), computed with
`dpp_jax.success`; then the rows of which only the counts are stored (``rows.jsonl``):
their band needs only runs and successes.

Run from the repository root (NumPy only, no JAX computation, about a second):

  python -m scripts.studies.success_band            # markdown tables on stdout
  python -m scripts.studies.success_band --json OUT # and the numbers as JSON
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import NamedTuple

import numpy as np

from dpp_jax.success import binomial_interval, group_success_distribution, success_summary

RESULTS = "docs/results"
REACHER_GROUP, CAP_GROUP = 10, 5  # the thesis's repetitions: Fig. 5.3 (§5.2.2), Fig. 5.10 (§5.3.1)
REACHER_THRESHOLDS = (0.8, 0.9)  # ≥ 8 and ≥ 9 of 10
CAP_THRESHOLD = 0.8  # ≥ 4 of 5 (the Fig. 5.10 goal)
EARLY = 50  # the thesis's T: for T = 100 rows, success by iteration 50 too


class Source(NamedTuple):
  """Per-run metrics: a file and, for files holding several grid points, the grid values
  of the runs to keep (``{"state_bandwidth": 0.7}``), matched against the file's per-run
  ``grid`` record."""

  path: str
  grid: dict | None = None


class Row(NamedTuple):
  label: str
  setting: str  # device, dtype and what distinguishes the row
  sources: tuple[Source, ...]


# The rows of docs/lab/chapter5_reading_study.md ("Beside the thesis", "Per n", "Float64 on the `reading` rows",
# the C = 2048 and pivot-floor rows) and docs/reference/performance.md (the session-17 Fig. 5.2 grid)
# whose per-run metrics are stored.
READING = "reading preset (λ = σ², zero prior)"
NPZ_ROWS = (
  Row("KDPP 2 DOF", f"{READING}, absolute, ρ_s 0.7, TOL 0.025; CPU float32; seeds 120–199",
      (Source("reading_cpu18/npz/kdpp_2_absolute_sigma2_zero_s120.npz"),)),
  Row("KDPP 2 DOF", "`default` preset, absolute; CPU float32; seeds 100–119",
      (Source("reading_cpu16/kdpp_2_absolute_sigma2_n_mean_s100.npz"),)),
  Row("KDPP 5 DOF", f"{READING}, absolute, ρ_s 0.7, TOL 0.1; H100 float64; seeds 100–199",
      (Source("reading_gpu18/npz/kdpp_5_absolute_sigma2_zero_s100_x64.npz", {"state_bandwidth": 0.7}),
       Source("reading_gpu18/npz/kdpp_5_absolute_sigma2_zero_s150_x64.npz"))),
  Row("KDPP 5 DOF", f"{READING}, absolute, ρ_s 1, TOL 0.1; H100 float64; seeds 100–149",
      (Source("reading_gpu18/npz/kdpp_5_absolute_sigma2_zero_s100_x64.npz", {"state_bandwidth": 1.0}),)),
  Row("KDPP 5 DOF", "`reading` preset, absolute; CPU float32; seeds 100–119",
      (Source("reading_cpu16/kdpp_5_absolute_sigma2_zero_s100.npz"),)),
  Row("KDPP 5 DOF", "`default` preset, absolute; CPU float32; seeds 100–119",
      (Source("reading_cpu16/kdpp_5_absolute_sigma2_n_mean_s100.npz"),)),
  Row("KDPP 10 DOF", f"{READING}, relative, ρ_s 0.7, ρ_a 3, TOL 0.1, C 4096, T 100; H100 float32; seeds 100–149",
      (Source("reading_gpu14/npz/kdpp_10_relative_T100_s100.npz"),)),
  Row("KDPP 10 DOF", f"{READING}, relative, same, T 100; H100 float64; seeds 100–149",
      (Source("reading_gpu18/npz/kdpp_10_relative_sigma2_zero_s100_x64.npz"),)),
  Row("KDPP 10 DOF", f"{READING}, relative, same, C 2048, T 100; H100 float32; seeds 100–149",
      (Source("reading_gpu16/kdpp_10_relative_T100_C2048_s100.npz"),)),
  Row("KDPP 10 DOF", "same, C 2048, T 100, `--min-pivot-ratio 1e-6`; H100 float32; seeds 100–124",
      (Source("reading_gpu17/npz/kdpp_10_relative_sigma2_zero_s100_mp1e-06.npz"),)),
  Row("KDPP 10 DOF", "same, C 2048, T 100, `--min-pivot-ratio 1e-5`; H100 float32; seeds 100–124",
      (Source("reading_gpu17/npz/kdpp_10_relative_sigma2_zero_s100_mp1e-05.npz"),)),
  Row("KDPP 10 DOF", "same, C 2048, T 100; H100 float64; seeds 100–124",
      (Source("reading_gpu17/npz/kdpp_10_relative_sigma2_zero_s100_x64.npz"),)),
  Row("KDPP 20 DOF", f"{READING}, relative, ρ_s 1.5, ρ_a 3, TOL 0.05; H100 float64; seeds 100–149",
      (Source("reading_gpu18/npz/kdpp_20_relative_sigma2_zero_s100_x64.npz"),
       Source("reading_gpu18/npz/kdpp_20_relative_sigma2_zero_s120_x64.npz"))),
  Row("KDPP 40 DOF", f"{READING}, relative, ρ_s 2, ρ_a 3, TOL 0.05; H100 float64; seeds 100–119",
      (Source("reading_gpu18/npz/kdpp_40_relative_sigma2_zero_s100_x64.npz"),)),
) + tuple(
  Row(f"{algo.upper()} {n} DOF", "`thesis` preset of session 17 (ρ_a 11.43, ρ_s 1), relative; H100 float32; 100 seeds",
      (Source(f"fig5_2_gpu17/{'klspe20/' if (n, algo) == (20, 'klspe') else ''}runs_{algo}_{n}dof.npz"),))
  for n, algos in ((2, ("kdpp", "klspi", "klspe")), (5, ("kdpp", "klspi", "klspe")), (10, ("kdpp", "klspi", "klspe")),
                   (20, ("kdpp", "klspe")))
  for algo in algos)

# The cap: per-rep success curves (rotation ≥ 120° at the test of each of the 10 iterations).
CAP_ROWS = (
  ("cap, touch", "`thesis` reading, ρ_s 1; CPU float32; seeds 100–109", "hand/cap_thesis/cap_study.json", "touch"),
  ("cap, no touch", "`thesis` reading, ρ_s 1; CPU float32; seeds 100–109", "hand/cap_thesis/cap_study.json", "notouch"),
  ("cap, touch", "`thesis` reading, ρ_s 2; CPU float32; seeds 100–109", "hand/cap_thesis_rho2/cap_study.json", "touch"),
  ("cap, no touch", "`thesis` reading, ρ_s 2; CPU float32; seeds 100–109", "hand/cap_thesis_rho2/cap_study.json",
   "notouch"),
  ("cap, touch", "tuned (docs/results/hand.md); CPU float32; seeds 0–4", "hand/cap_tuned/cap_study.json", "touch"),
  ("cap, no touch", "tuned; CPU float32; seeds 0–4", "hand/cap_tuned/cap_study.json", "notouch"),
)

# Rows stored as counts only (rows.jsonl: runs and success_ever), by 1-based line number,
# with the fields the line must have (checked, so an edited file fails loudly).
GPU14 = "reading_gpu14/rows.jsonl"
COUNT_ROWS = (
  ("KDPP 5 DOF", f"{READING}, absolute, ρ_s 0.7, TOL 0.1; H100 float32; seeds 100–149", GPU14, 59,
   dict(algo="kdpp", dof=5, seed_offset=100, runs=50)),
  ("KDPP 5 DOF", "`thesis` preset, ρ_s 1, TOL 0.025; H100 float32; seeds 100–149", GPU14, 58,
   dict(algo="kdpp", dof=5, seed_offset=100, runs=50)),
  ("KDPP 10 DOF", f"{READING}, relative, ρ_s 0.7, ρ_a 3, TOL 0.1; H100 float32; seeds 100–149", GPU14, 35,
   dict(algo="kdpp", dof=10, seed_offset=100, runs=50, iterations=50)),
  ("KDPP 10 DOF", "same; H100 float32; seeds 200–249", GPU14, 65, dict(algo="kdpp", dof=10, seed_offset=200, runs=50)),
  ("KLSPI 10 DOF", "same settings; H100 float32; seeds 100–119", GPU14, 56, dict(algo="klspi", dof=10, runs=20)),
  ("KLSPE 10 DOF", "same settings; H100 float32; seeds 100–119", GPU14, 55, dict(algo="klspe", dof=10, runs=20)),
  ("KDPP 20 DOF", f"{READING}, relative, ρ_s 1.5, ρ_a 3, TOL 0.05; H100 float32; seeds 100–149", GPU14, 47,
   dict(algo="kdpp", dof=20, runs=50)),
  ("KLSPI 20 DOF", "same settings; H100 float32; seeds 100–119", GPU14, 54, dict(algo="klspi", dof=20, runs=20)),
  ("KLSPE 20 DOF", "same settings; H100 float32; seeds 100–119", GPU14, 53, dict(algo="klspe", dof=20, runs=20)),
  ("KDPP 40 DOF", f"{READING}, relative, ρ_s 2, ρ_a 3, TOL 0.05; H100 float32; seeds 100–129", GPU14, 50,
   dict(algo="kdpp", dof=40, runs=30)),
  ("KLSPI 40 DOF", "same settings; H100 float32; seeds 100–119", GPU14, 52, dict(algo="klspi", dof=40, runs=20)),
  ("KLSPE 40 DOF", "same settings; H100 float32; seeds 100–119", GPU14, 51, dict(algo="klspe", dof=40, runs=20)),
)
# 2 DOF, 100 runs: the 80 of reading_cpu18 (per run) and the 20 of session 13 (seeds
# 100–119), stored only as docs/results/chapter5.md's row "| 2 | absolute | ... | 20 | 0.95 |".
TWO_DOF_SESSION13 = (19, 20)


def load_npz(source: Source) -> np.ndarray:
  """success [runs, T] of a metrics file, the runs of `source.grid` only when given."""
  z = np.load(os.path.join(RESULTS, source.path))
  success = np.asarray(z["success"], bool)
  if source.grid is None:
    return success
  grid = json.loads(str(z["grid"]))
  keep = np.array([all(g.get(k) == v for k, v in source.grid.items()) for g in grid])
  if not keep.any():
    raise ValueError(f"{source.path}: no run with grid {source.grid}")
  return success[keep]


def load_cap(path: str, variant: str) -> np.ndarray:
  """success [reps, T] of one variant of a cap study."""
  rows = json.load(open(os.path.join(RESULTS, path)))["rows"]
  row = next(r for r in rows if r["variant"] == variant)
  return np.asarray(row["curves"]["success"]["per_rep"], bool)


def count_row(path: str, line: int, expect: dict) -> tuple[int, int, dict]:
  """(successes, runs, the row) of line `line` (1-based) of a rows.jsonl, which must have
  the fields of `expect`."""
  with open(os.path.join(RESULTS, path)) as f:
    row = json.loads(f.readlines()[line - 1])
  wrong = {k: row.get(k) for k, v in expect.items() if row.get(k) != v}
  if wrong:
    raise ValueError(f"{path} line {line}: expected {expect}, got {wrong}")
  runs = int(row["runs"])
  return int(round(row["success_ever"] * runs)), runs, row


def pct(x) -> str:
  return "–" if x is None else f"{100 * x:.0f} %"


def band(dist) -> str:
  return f"{pct(dist.band[0])} – {pct(dist.band[1])}"


def interval(k: int, n: int) -> str:
  low, high = binomial_interval(k, n)
  return f"[{pct(low)}, {pct(high)}]"


def per_run_table(rows, group: int, thresholds) -> tuple[list[str], list[dict]]:
  head = (f"| row | setting | file(s) | runs | success ever (count) [95 % CP] | final | "
          f"first success (median it., 0-based) | {group}-run median | 10–90 % band | "
          + " | ".join(f"P(≥ {round(t * group)} of {group})" for t in thresholds) + " |")
  lines = [head, "|" + "---|" * (head.count("|") - 1)]
  records = []
  for label, setting, files, success in rows:
    s = success_summary({"success": success}, group=group)
    ever = s["ever_count"]
    dists = [group_success_distribution(success.any(axis=1), group, t) for t in thresholds]
    first = "–" if s["first_success_median"] is None else f"{s['first_success_median']:g}"
    lines.append(
      f"| {label} | {setting} | {files} | {s['runs']} | {pct(s['ever'])} ({ever}) {interval(ever, s['runs'])} | "
      f"{pct(s['final'])} | {first} | {pct(dists[0].median)} | {band(dists[0])} | "
      + " | ".join(f"{d.p_at_least:.2f}" for d in dists) + " |")
    records.append(dict(label=label, setting=setting, files=files, **s,
                        p_at_least={f"{t:g}": d.p_at_least for t, d in zip(thresholds, dists)}))
  return lines, records


def counts_table(rows) -> tuple[list[str], list[dict]]:
  g = REACHER_GROUP
  head = (f"| row | setting | source | runs | success ever (count) [95 % CP] | {g}-run median | 10–90 % band | "
          + " | ".join(f"P(≥ {round(t * g)} of {g})" for t in REACHER_THRESHOLDS) + " |")
  lines = [head, "|" + "---|" * (head.count("|") - 1)]
  records = []
  for label, setting, source, k, n in rows:
    ever = np.arange(n) < k
    dists = [group_success_distribution(ever, g, t) for t in REACHER_THRESHOLDS]
    lines.append(f"| {label} | {setting} | {source} | {n} | {pct(k / n)} ({k}) {interval(k, n)} | "
                 f"{pct(dists[0].median)} | {band(dists[0])} | " + " | ".join(f"{d.p_at_least:.2f}" for d in dists) + " |")
    records.append(dict(label=label, setting=setting, source=source, runs=n, ever_count=k,
                        group_median=dists[0].median, group_band=list(dists[0].band),
                        p_at_least={f"{t:g}": d.p_at_least for t, d in zip(REACHER_THRESHOLDS, dists)}))
  return lines, records


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--json", help="also write the numbers to this JSON file")
  args = parser.parse_args(argv)

  reacher = []
  for row in NPZ_ROWS:
    success = np.concatenate([load_npz(s) for s in row.sources])
    files = ", ".join(f"`{s.path}`" + (f" ({', '.join(f'{k} {v:g}' for k, v in s.grid.items())})" if s.grid else "")
                      for s in row.sources)
    reacher.append((row.label, row.setting, files, success))
    if success.shape[1] > EARLY:  # the thesis's T = 50: the same runs cut at iteration 50
      reacher.append((row.label, f"{row.setting}; **iterations 0–{EARLY - 1} only**", files, success[:, :EARLY]))
  cap = [(label, setting, f"`{path}` ({variant})", load_cap(path, variant)) for label, setting, path, variant in CAP_ROWS]

  counts = []
  two_dof = load_npz(NPZ_ROWS[0].sources[0]).any(axis=1)
  k13, n13 = TWO_DOF_SESSION13
  counts.append(("KDPP 2 DOF", f"{READING}, absolute, ρ_s 0.7, TOL 0.025; CPU float32; seeds 100–199",
                 f"`{NPZ_ROWS[0].sources[0].path}` + docs/results/chapter5.md's 20-run row (19 of 20)",
                 int(two_dof.sum()) + k13, two_dof.size + n13))
  for label, setting, path, line, expect in COUNT_ROWS:
    k, n, _ = count_row(path, line, expect)
    counts.append((label, setting, f"`{path}` line {line}", k, n))

  out = []
  lines, reacher_records = per_run_table(reacher, REACHER_GROUP, REACHER_THRESHOLDS)
  out += ["Per-run files (reacher; groups of 10, the thesis's Fig. 5.3). A T = 100 row is followed by the same "
          f"runs cut at the thesis's T = {EARLY} (\"iterations 0–{EARLY - 1} only\"; its \"final\" is then iteration "
          f"{EARLY - 1}). [95 % CP]: the Clopper–Pearson interval of the pooled rate.", "", *lines, ""]
  lines, cap_records = per_run_table(cap, CAP_GROUP, (CAP_THRESHOLD,))
  out += ["Per-run files (bottle cap, T = 10; groups of 5, the thesis's Fig. 5.10):", "", *lines, ""]
  lines, count_records = counts_table(counts)
  out += ["Rows stored as counts (the band needs only runs and successes):", "", *lines]
  print("\n".join(out))
  if args.json:
    with open(args.json, "w") as f:
      json.dump(dict(reacher=reacher_records, cap=cap_records, counts=count_records), f, indent=1)
  return 0


if __name__ == "__main__":
  sys.exit(main())
