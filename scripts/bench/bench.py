"""KDPP benchmark on the n-DOF reacher: compile time, seconds per iteration, samples/s.

Thesis settings (§5.2.1): γ = 0.95, σ = 0.1, T = 50, I = 5, J = 100, η = 0.01,
TOL = 0.025; I = 10 and TOL = 0.05 for n ≥ 20. Each row is one jitted, vmapped
`train` over B runs (seeds); the time covers all T iterations (the cost per iteration
grows with the reused sample count, so seconds/iteration is the run's average).
A second table compares Ψ(s, every action) by the state×action factorisation
(k_s(S, D_s)·(α ⊙ k_a(D_a, A))) against the naive evaluation on all (s, a) pairs.

  python -m scripts.bench.bench --dofs 2,5,10 --batch 1,100 --iterations 50
  python -m scripts.bench.bench --dofs 20,40 --batch 1,100 --json docs/bench_gpu.json   # on a GPU
"""

from __future__ import annotations

import argparse
import itertools
import json
import time

from dpp_jax.xla_flags import configure_cpu

configure_cpu()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import envs_mjx  # noqa: E402
from dpp_jax.kernels import HIGHEST, gaussian_kernel_matrix  # noqa: E402
from dpp_jax.learners import KernelExecution, kdpp  # noqa: E402
from scripts.studies.presets import thesis_preset  # noqa: E402
from dpp_jax.sweep import make_sweep, timed_sweep  # noqa: E402
from dpp_jax.train import make_train  # noqa: E402
from scripts.studies.tables import device_name  # noqa: E402
import dataclasses  # noqa: E402


def bench_train(dof: int, batch: int, iterations: int | None, kinematics: str, capacity: int | None,
                buckets: int | None = None, column_block: int | None = None, successor_rows: int | None = None):
  preset = thesis_preset(dof)
  cfg = preset.train if iterations is None else dataclasses.replace(preset.train, iterations=iterations)
  env = envs_mjx.make_env("reacher", dof=dof, kinematics=kinematics)
  learner_kw = dict(preset.learner)
  if capacity:
    learner_kw["capacity"] = capacity
  execution = {}
  if buckets is not None:
    execution["buckets"] = buckets
  if column_block is not None:
    execution["column_block"] = column_block
  if successor_rows is not None:
    execution["successor_rows"] = bool(successor_rows)
  learner = kdpp(env.spec, **learner_kw, execution=KernelExecution(**execution))
  run = learner.config.execution
  sweep = make_sweep(preset.hparams, seeds=range(batch))
  _, metrics, seconds = timed_sweep(make_train(env, learner, cfg), sweep)
  compile_s, run_s = seconds["compile_s"], seconds["run_s"]
  samples = batch * cfg.iterations * cfg.samples_per_iteration
  size = np.asarray(metrics["dictionary_size"])[:, -1]
  return dict(
    dof=dof, batch=batch, iterations=cfg.iterations, rollouts=cfg.rollouts, steps=cfg.steps,
    capacity=learner.config.capacity, buckets=run.buckets, column_block=run.column_block,
    successor_rows=run.successor_rows, kinematics=kinematics, compile_s=compile_s, run_s=run_s,
    s_per_iteration=run_s / cfg.iterations, samples_per_s=samples / run_s,
    dict_size_mean=float(size.mean()), dict_full=int(np.asarray(metrics["dictionary_full"]).any(axis=1).sum()),
    success_ever=float(np.asarray(metrics["success"]).any(axis=1).mean()),
  )


def bench_preferences(num_states: int, capacity: int, dof: int, repeats: int = 5):
  """Ψ(s, every action) for `num_states` states: factorised vs naive."""
  key = jax.random.PRNGKey(0)
  table = jnp.asarray(envs_mjx.Reacher(dof, kinematics="analytic").spec.action_table, jnp.float32)
  a = table.shape[0]
  k1, k2, k3, k4 = jax.random.split(key, 4)
  d_s = jax.random.normal(k2, (capacity, dof))
  # States near the entries (as visited states are near the dictionary), so the kernel
  # values are not all underflowed to 0 at n = 40 and the max |diff| means something.
  near = jax.random.randint(k1, (num_states,), 0, capacity)
  states = d_s[near] + 0.1 * jax.random.normal(jax.random.fold_in(k1, 1), (num_states, dof))
  d_a = table[jax.random.randint(k3, (capacity,), 0, a)]
  alpha = jax.random.normal(k4, (capacity,))

  @jax.jit
  def factorised(states):
    w = alpha[:, None] * gaussian_kernel_matrix(d_a, table, 1.0)  # [C, A]
    return jnp.matmul(gaussian_kernel_matrix(states, d_s, 1.0), w, precision=HIGHEST)

  @jax.jit
  def naive(states):
    # Every (s, a) pair against every entry; states in blocks of 256 so the [256·A, C]
    # kernel block fits (all 50 000 × 161 pairs at C = 4096 would be 132 GB).
    d = jnp.concatenate([d_s, d_a], axis=1)

    def block(s):
      x = jnp.concatenate([jnp.repeat(s, a, axis=0), jnp.tile(table, (s.shape[0], 1))], axis=1)
      return jnp.matmul(gaussian_kernel_matrix(x, d, 1.0), alpha, precision=HIGHEST).reshape(s.shape[0], a)

    size = min(256, num_states)
    blocks = states[: num_states - num_states % size].reshape(-1, size, dof)
    head = jax.lax.map(block, blocks).reshape(-1, a)
    if num_states % size:
      head = jnp.concatenate([head, block(states[num_states - num_states % size:])])
    return head

  out = {}
  for name, fn in (("factorised", factorised), ("naive", naive)):
    jax.block_until_ready(fn(states))
    times = []
    for _ in range(repeats):
      t0 = time.perf_counter()
      jax.block_until_ready(fn(states))
      times.append(time.perf_counter() - t0)
    out[name] = float(np.median(times))
  ref = factorised(states)
  err = float(jnp.max(jnp.abs(ref - naive(states))))
  scale = float(jnp.max(jnp.abs(ref)))
  return dict(num_states=num_states, capacity=capacity, dof=dof, actions=a, **{f"{k}_s": v for k, v in out.items()},
              speedup=out["naive"] / out["factorised"], max_abs_diff=err, max_abs_value=scale)


def _ints(text: str) -> list:
  """'256,1024' -> [256, 1024]; '' -> [None] (the preset's value)."""
  return [int(v) for v in text.split(",") if v] or [None]


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--dofs", default="2,5,10")
  p.add_argument("--batch", default="1,100")
  p.add_argument("--iterations", type=int, default=None, help="override T (default: the thesis's 50)")
  p.add_argument("--capacity", default="", help="dictionary capacities C, e.g. 256,1024,4096 (default: the preset's)")
  p.add_argument("--buckets", default="", help="KernelExecution.buckets values, e.g. 0,256 (0: every fit at the "
                 "full capacity; default: the library's)")
  p.add_argument("--column-block", default="", help="KernelExecution.column_block values, e.g. 0,128 (0: the kernel "
                 "rows at all C slots at once; default: the library's)")
  p.add_argument("--successor-rows", default="", help="KernelExecution.successor_rows values, e.g. 0,1 (default: "
                 "the library's, on)")
  p.add_argument("--kinematics", default="mjx")
  p.add_argument("--pref-states", type=int, default=10000)
  p.add_argument("--pref-capacity", default="1024,4096")
  p.add_argument("--json", help="write the tables here")
  p.add_argument("--pref-dofs", default="5,40", help="n of the Ψ comparison")
  args = p.parse_args(argv)
  device = device_name()
  print(f"device: {device}; jax {jax.__version__}")
  rows = []
  header = f"{'dof':>4} {'B':>4} {'T':>3} {'C':>5} {'bkt':>4} {'blk':>4} {'srow':>4} {'compile s':>10} {'run s':>9} {'s/iter':>8} {'samples/s':>11} {'dict':>7} {'full':>4} {'succ':>5}"
  print(header, flush=True)
  for dof in [int(d) for d in args.dofs.split(",") if d]:  # --dofs '' skips the training rows
    for batch, capacity, buckets, block, succ in itertools.product(
        map(int, args.batch.split(",")), _ints(args.capacity), _ints(args.buckets), _ints(args.column_block),
        _ints(args.successor_rows)):
      r = bench_train(dof, batch, args.iterations, args.kinematics, capacity, buckets, block, succ)
      rows.append(r)
      print(f"{dof:>4} {batch:>4} {r['iterations']:>3} {r['capacity']:>5} {r['buckets']:>4} {str(r['column_block']):>4} {str(r['successor_rows']):>4} {r['compile_s']:>10.2f} {r['run_s']:>9.2f} "
            f"{r['s_per_iteration']:>8.3f} {r['samples_per_s']:>11.0f} {r['dict_size_mean']:>7.1f} {r['dict_full']:>4} {r['success_ever']:>5.2f}", flush=True)
  prefs = []
  print(f"\nPsi(s, all actions), {args.pref_states} states: factorised vs naive")
  print(f"{'dof':>4} {'A':>4} {'C':>5} {'factorised s':>13} {'naive s':>9} {'speed-up':>9} {'max|diff|':>10} {'max|Ψ|':>9}")
  for cap in [int(c) for c in args.pref_capacity.split(",") if c]:  # '' skips the comparison
    for dof in [int(d) for d in args.pref_dofs.split(",") if d]:  # --pref-dofs '' skips it too
      r = bench_preferences(args.pref_states, cap, dof)
      prefs.append(r)
      print(f"{dof:>4} {r['actions']:>4} {cap:>5} {r['factorised_s']:>13.5f} {r['naive_s']:>9.5f} {r['speedup']:>9.1f} {r['max_abs_diff']:>10.2e} {r['max_abs_value']:>9.2e}", flush=True)
  if args.json:
    with open(args.json, "w") as f:
      json.dump(dict(device=device, jax=jax.__version__, train=rows, preferences=prefs), f, indent=2)


if __name__ == "__main__":
  main()
