"""Throughput of EaIP phase estimation (A.5) and prediction (A.14) for many partial observations.

  python -m scripts.bench.bench_eaip --queries 1000

One jitted call handles all queries (random observed lengths of the toy task's X, 500-step
reference); the baseline is dtw-python's open-end DTW (symmetric2, the same alignment),
one query at a time on the same CPU, timed on --baseline-queries of them. Prints a table
with queries/s and the ratio, all measured in this run.
"""

import argparse
import os
import time

import jax
import numpy as np

import dpp_jax.eaip as eaip
from dpp_jax.eaip import toy


def _best(fn, reps):
  best = np.inf
  for _ in range(reps):
    t = time.perf_counter()
    jax.block_until_ready(fn())
    best = min(best, time.perf_counter() - t)
  return best


def main():
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--queries", type=int, default=1000)
  p.add_argument("--baseline-queries", type=int, default=100)
  p.add_argument("--reps", type=int, default=3)
  args = p.parse_args()
  try:
    from dtw import dtw  # the test extra; absent on the GPU image unless carried
  except ImportError:
    dtw = None

  train, test = toy.train_test(0)
  cfg = eaip.dmp_config(toy.N_STEPS)
  model = eaip.fit(train.trajectories, cfg, env=train.heights)
  rng = np.random.default_rng(0)
  b, t = args.queries, toy.N_STEPS
  src = rng.integers(0, len(test.trajectories), b)
  lengths = rng.integers(20, t + 1, b).astype(np.int32)
  queries = np.zeros((b, t, 1), np.float32)
  for i in range(b):
    queries[i, : lengths[i], 0] = test.trajectories[src[i], : lengths[i], 0]
  env = test.heights[src][:, None].astype(np.float32)
  ref = np.asarray(model.reference)[:, :1]

  phase = lambda: eaip.estimate_phase(ref, queries, lengths, config=cfg)
  pred = lambda: eaip.predict(model, queries, lengths, observed=(0,), config=cfg, env=env, noise_var=1e8,
                              env_noise_var=1.0).posterior.mean
  t0 = time.perf_counter(); jax.block_until_ready(phase()); c_phase = time.perf_counter() - t0
  t0 = time.perf_counter(); jax.block_until_ready(pred()); c_pred = time.perf_counter() - t0
  s_phase, s_pred = _best(phase, args.reps), _best(pred, args.reps)

  nb = min(args.baseline_queries, b) if dtw is not None else 0
  s_base, agree = float("nan"), float("nan")
  if nb:
    t0 = time.perf_counter()
    t_base = [dtw(queries[i, : lengths[i]], ref, open_end=True).index2[-1] for i in range(nb)]
    s_base = (time.perf_counter() - t0) / nb
    agree = float(np.mean(np.asarray(phase()[0][:nb]) == np.asarray(t_base)))

  rows = [("ours: phase (A.5), one call", b / s_phase, s_phase, c_phase),
          ("ours: phase + posterior (A.14), one call", b / s_pred, s_pred, c_pred),
          (f"dtw-python open_end, loop of {nb}", 1 / s_base, s_base * b, float("nan"))][: 3 if nb else 2]
  print(f"device: {jax.devices()[0].device_kind}, CPU cores: {os.cpu_count()}, queries: {b}, reference: {t} steps")
  print(f"{'method':<44} {'queries/s':>10} {'s per 1000':>11} {'first call s':>13} {'× dtw-python':>13}")
  for name, qps, sec, first in rows:
    print(f"{name:<44} {qps:>10.0f} {sec * 1000 / b:>11.3f} {first:>13.2f} {qps * s_base:>13.1f}")
  print(f"t* agreement with dtw-python on {nb} queries: {agree:.3f}")


if __name__ == "__main__":
  main()
