"""The library's KDPP `fit` against a plain NumPy float64 implementation of the same iteration.

Issue 19, item 5: one KDPP run at the thesis preset on the n-DOF reacher (analytic
kinematics, the preset's relative angles, 1 run). The run is stopped before its last
iteration k; that iteration's batch is collected exactly as `dpp_jax.train.learn` would
(same key split), and one `fit` on (learner state, buffer, batch) is then timed twice on
the same data:

  (a) the library's jitted `learner.fit` (float32, after a warm-up call, `block_until_ready`)
      at the capacity bucket the run itself uses for that iteration (`KernelExecution.buckets`,
      `train.bucketed_run`), and at the full capacity C for comparison;
  (b) `numpy_fit` below, float64, written from the equations of
      `dpp_jax/learners/kernel.py`'s module docstring (no library function inside it):
      ALD admission candidate by candidate (eq. 5.8), Φ [N, C'] built from scratch, ΦᵀΦ
      and a Cholesky solve.
The timings are medians over `--repeats` rounds, each round timing (a), (a) at C, a whole
library iteration (rollouts + fit + greedy test, `loop_run` of 1 iteration) and (b) in
turn, so that load on the shared machine hits every column alike.

Agreement: the dictionary sizes, and Ψ(s, every action) of both new iterates on a few
hundred buffer states, as max |ΔΨ| / max |Ψ_numpy|; also against NumPy on the library's
own grown dictionary (the solve alone), and the library's fit run in float64 (x64, Gram
recomputed) on the same inputs, which separates float32 rounding from a difference in
what is computed. The loop's own iteration k from the same state is checked to be the
fit timed in (a). NumPy gets every core for its BLAS (`threadpoolctl`: `configure_cpu`
sets OPENBLAS_NUM_THREADS=1 for jaxlib's LAPACK, which would leave NumPy on one thread),
during its own calls only.

  nice -n 5 python -m scripts.bench.bench_numpy --dofs 5,10 --iterations 10 --json /tmp/bench_numpy.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

from dpp_jax.xla_flags import configure_cpu

configure_cpu()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy.linalg as sla  # noqa: E402
from scipy.spatial.distance import cdist  # noqa: E402

# ---------------------------------------------------------------------------------------
# The NumPy float64 reference of one KDPP iteration (dpp target, one-shot update,
# ridge = "feature"). Inputs are plain arrays; nothing here calls the library.
# ---------------------------------------------------------------------------------------


def gaussian_kernel(x, y, rho):
  """[N, M] k(x, y) = exp(−Σ_d (x_d − y_d)²/ρ_d²) (eq. 3.18), by direct squared distances."""
  rho = np.broadcast_to(np.asarray(rho, np.float64), (x.shape[1],))
  return np.exp(-cdist(x / rho, y / rho, "sqeuclidean"))


def kernel_inputs(obs, actions, obs_scale, table):
  """[N, d_s + d_a] x = [s / obs_scale, enc(a)] (the kernel's input, §5.1)."""
  return np.concatenate([obs / obs_scale, table[actions]], axis=1)


def ald_grow(points, candidates, tol, rho, capacity):
  """Dictionary growth by ALD (§5.1.3, eq. 5.8; Alg. 6 lines 7–15), one candidate at a time.

  δ(x) = k(x, x) − k_D(x)ᵀ K_DD⁻¹ k_D(x) = 1 − ‖L⁻¹ k_D(x)‖² with L the Cholesky factor
  of K_DD (computed from the points, then extended by a row per admitted point: appending x
  makes the new last row [L⁻¹k_D(x), √δ]). x enters iff D is empty or δ > TOL; once D holds
  `capacity` points nothing more enters (`full` records a refused candidate).

  Returns:
    (points [C', d], number added, full).
  """
  pts = np.array(points, np.float64).reshape(-1, candidates.shape[1])
  chol = np.linalg.cholesky(gaussian_kernel(pts, pts, rho)) if pts.shape[0] else np.zeros((0, 0))
  chol = np.asfortranarray(chol)  # LAPACK's layout: the triangular solve copies nothing
  added, full = 0, False
  for x in candidates:
    size = pts.shape[0]
    if size == 0:
      z, delta = np.zeros(0), 1.0
    else:
      k = gaussian_kernel(pts, x[None, :], rho)[:, 0]
      z = sla.solve_triangular(chol, k, lower=True, check_finite=False)
      delta = 1.0 - z @ z
      if delta <= tol:
        continue
    if size == capacity:
      full = True
      continue
    grown = np.zeros((size + 1, size + 1), order="F")
    grown[:size, :size] = chol
    grown[size, :size] = z
    grown[size, size] = np.sqrt(max(delta, 0.0))
    chol = grown
    pts = np.concatenate([pts, x[None, :]])
    added += 1
  return pts, added, full


def features(x, points, d_s, rho_s, rho_a):
  """[N, C] φ_n = k(x_n, D) = k_s(s_n, D_s)·k_a(a_n, D_a) (eq. 5.3, the state×action kernel)."""
  return gaussian_kernel(x[:, :d_s], points[:, :d_s], rho_s) * gaussian_kernel(x[:, d_s:], points[:, d_s:], rho_a)


def all_preferences(obs_scaled, points, alpha, offset, table, rho_s, rho_a):
  """[N, A] Ψ(s_n, a) = b + Σ_c α_c k_s(s_n, s̃_c) k_a(a, ã_c) for every action."""
  d_s = obs_scaled.shape[1]
  if points.shape[0] == 0:
    return np.full((obs_scaled.shape[0], table.shape[0]), float(offset))
  k_s = gaussian_kernel(obs_scaled, points[:, :d_s], rho_s)
  k_a = gaussian_kernel(points[:, d_s:], table, rho_a)  # [C, A]
  return k_s @ (alpha[:, None] * k_a) + offset


def boltzmann_softmax(psi, eta):
  """[N] M_ηΨ(s) = Σ_a softmax(ηΨ(s, ·))_a Ψ(s, a) (eq. 3.15), row by row."""
  z = eta * (psi - psi.max(axis=1, keepdims=True))
  p = np.exp(z)
  p /= p.sum(axis=1, keepdims=True)
  return (p * psi).sum(axis=1)


def dpp_targets(psi_s, psi_next, actions, rewards, gamma, eta):
  """[N] y_n = OΨ_k(s_n, a_n) = Ψ_k(s_n, a_n) + r_n + γ M_ηΨ_k(s'_n) − M_ηΨ_k(s_n) (eq. 3.17)."""
  return (psi_s[np.arange(actions.shape[0]), actions] + rewards + gamma * boltzmann_softmax(psi_next, eta)
          - boltzmann_softmax(psi_s, eta))


def fit_on_dictionary(points, prev_points, prev_alpha, prev_offset, obs, actions, rewards, next_obs, obs_scale,
                      table, hp, prior="zero", regularizer="sigma2"):
  """Steps 2–4 of one KDPP iteration on a given (grown) dictionary `points`.

  2. targets y = OΨ_k over all N reused samples, Ψ_k the previous iterate (its own
     dictionary `prev_points`: new entries start at α = 0, §5.1.4, so Ψ_k is unchanged);
     the prior b = 0, mean y or min y;
  3. α* = (ΦᵀΦ + λI)⁻¹ Φᵀ(y − b) (eqs. 3.23, 5.3–5.7, ridge = "feature"), Φ [N, C'] built
     from scratch, λ = σ² ("sigma2", eqs. 5.1–5.3) or σ²N ("sigma2_n", Alg. 4 line 13),
     solved by Cholesky;
  4. one-shot: α_{k+1} = α*, b_{k+1} = b.

  Returns:
    dict(alpha [C'], offset, y [N]).
  """
  s, s_next = obs / obs_scale, next_obs / obs_scale
  rho_s, rho_a = hp["state_bandwidth"], hp["action_bandwidth"]
  psi_s = all_preferences(s, prev_points, prev_alpha, prev_offset, table, rho_s, rho_a)
  psi_next = all_preferences(s_next, prev_points, prev_alpha, prev_offset, table, rho_s, rho_a)
  y = dpp_targets(psi_s, psi_next, actions, rewards, hp["gamma"], hp["eta"])
  b = {"zero": 0.0, "mean": float(np.mean(y)), "min": float(np.min(y))}[prior]
  n = y.shape[0]
  lam = hp["sigma"] ** 2 * (n if regularizer == "sigma2_n" else 1.0)
  phi = features(kernel_inputs(obs, actions, obs_scale, table), points, s.shape[1], rho_s, rho_a)
  a = phi.T @ phi
  a[np.diag_indices_from(a)] += lam
  rhs = phi.T @ (y - b)
  alpha = sla.cho_solve(sla.cho_factor(a, lower=True, check_finite=False), rhs, check_finite=False)
  return dict(alpha=alpha, offset=b, y=y)


def numpy_fit(prev_points, prev_alpha, prev_offset, obs, actions, rewards, next_obs, batch_size, obs_scale, table,
              hp, capacity, prior="zero", regularizer="sigma2"):
  """One KDPP iteration k (`dpp_jax.learners.kernel.fit`'s equations) in float64.

  `obs`, `actions`, `rewards`, `next_obs` are the N reused samples (valid rows only, in
  buffer order); their last `batch_size` rows are the iteration's new batch, the ALD
  candidates (step 1), in that order.

  Returns:
    dict(points [C', d], alpha [C'], offset, added, full, y [N], and the seconds of step 1
    (ald_s) and of steps 2–4 (solve_s)).
  """
  d_s = obs.shape[1]
  rho = np.concatenate([np.broadcast_to(np.float64(hp["state_bandwidth"]), (d_s,)),
                        np.broadcast_to(np.float64(hp["action_bandwidth"]), (table.shape[1],))])
  candidates = kernel_inputs(obs[-batch_size:], actions[-batch_size:], obs_scale, table)
  t0 = time.perf_counter()
  points, added, full = ald_grow(prev_points, candidates, hp["tol"], rho, capacity)
  t1 = time.perf_counter()
  out = fit_on_dictionary(points, prev_points, prev_alpha, prev_offset, obs, actions, rewards, next_obs, obs_scale,
                          table, hp, prior, regularizer)
  return dict(out, points=points, added=added, full=full, ald_s=t1 - t0, solve_s=time.perf_counter() - t1)


# ---------------------------------------------------------------------------------------
# From the library's arrays to the reference's, and the benchmark
# ---------------------------------------------------------------------------------------


def f64(x):
  return np.asarray(x, np.float64)


def reference_inputs(learner_state, buffer, spec, hparams):
  """The float64 arrays `numpy_fit` takes: the previous iterate (used dictionary slots,
  α, b), the buffer's valid rows, the spec's scale and action table, the hyperparameters."""
  d = learner_state.dictionary
  size = int(d.size)
  filled = int(buffer.size)
  valid = np.ones(filled, bool) if buffer.valid is None else np.asarray(buffer.valid)[:filled]
  data = buffer.data
  return dict(
    prev_points=f64(d.points)[:size], prev_alpha=f64(learner_state.alpha)[:size],
    prev_offset=float(learner_state.offset),
    obs=f64(data.obs)[:filled][valid], actions=np.asarray(data.action)[:filled][valid],
    rewards=f64(data.reward)[:filled][valid], next_obs=f64(data.next_obs)[:filled][valid],
    obs_scale=f64(spec.obs_scale), table=f64(spec.action_table),
    hp={k: float(np.asarray(v)) for k, v in hparams._asdict().items()},
  ), valid


def psi_difference(learner, new_state, hparams, ref, ref_inputs, obs_sample):
  """max |Ψ_lib − Ψ_np| / max |Ψ_np| over `obs_sample` [M, d_s] and every action."""
  psi_lib = f64(jax.jit(jax.vmap(lambda o: learner.preferences(new_state, hparams, o)))(jnp.asarray(obs_sample)))
  hp = ref_inputs["hp"]
  psi_np = all_preferences(f64(obs_sample) / ref_inputs["obs_scale"], ref["points"], ref["alpha"], ref["offset"],
                           ref_inputs["table"], hp["state_bandwidth"], hp["action_bandwidth"])
  return float(np.max(np.abs(psi_lib - psi_np)) / max(np.max(np.abs(psi_np)), 1e-300)), float(np.max(np.abs(psi_np)))


def bench_dof(dof: int, iterations: int, repeats: int, psi_states: int, kinematics: str,
              numpy_threads: int, seed: int = 0, light: bool = False, buckets: int | None = None,
              chunk_batches: int | None = None):
  import envs_mjx
  from threadpoolctl import threadpool_limits

  from dpp_jax.buffer import buffer_add
  from dpp_jax.learners import KernelExecution, kdpp
  from scripts.studies.presets import thesis_preset
  from dpp_jax.train import loop_init, loop_run, make_loop

  preset = thesis_preset(dof)
  cfg = dataclasses.replace(preset.train, iterations=iterations)
  env = envs_mjx.make_env("reacher", dof=dof, kinematics=kinematics)
  execution = {}
  if buckets is not None:
    execution["buckets"] = buckets
  if chunk_batches is not None:
    execution["chunk_batches"] = chunk_batches
  learner = kdpp(env.spec, **preset.learner, execution=KernelExecution(**execution))
  hp = preset.hparams.as_arrays()
  loop = make_loop(env, learner, cfg)

  # The run up to (not including) its last iteration, then that iteration's batch exactly
  # as `train.learn` draws it.
  t0 = time.perf_counter()
  state = jax.jit(lambda key: loop_init(loop, key, hp))(jax.random.PRNGKey(seed))
  run = jax.jit(lambda s, n: loop_run(loop, s, hp, n), static_argnums=1)
  if iterations > 1:
    state, _ = jax.block_until_ready(run(state, iterations - 1))
  prefix_s = time.perf_counter() - t0
  _, key_collect, _ = jax.random.split(state.key, 3)
  batch = jax.jit(lambda s: loop.collect(loop, s.learner_state, hp, key_collect, s.iteration))(state)
  buffer = buffer_add(state.buffer, batch)
  prev = state.learner_state

  # (a) the library's fit at the bucket the run itself uses (`train.bucketed_run`: the
  # smallest capacity of the ladder above the state's size whose fit does not overflow),
  # and at the full capacity C for comparison.
  plan = learner.capacity
  size_before = int(prev.dictionary.size)
  ladder = (learner.config.capacity,) if plan is None else tuple(c for c in plan.ladder if c > size_before)
  for bucket in ladder:
    if bucket == learner.config.capacity:
      part, fit_part = prev, jax.jit(learner.fit)
      new_run, metrics = jax.block_until_ready(fit_part(part, buffer, batch, hp))  # warm-up (compile)
      break
    part, fit_part = plan.resize(prev, bucket), jax.jit(plan.at_capacity(bucket).fit)
    new_part, metrics = jax.block_until_ready(fit_part(part, buffer, batch, hp))  # warm-up (compile)
    if not bool(plan.overflowed(part, new_part)):
      new_run = plan.embed(prev, new_part)  # the fit the run does, back at C slots
      break
  size_after = int(new_run.dictionary.size)
  fit_full = None
  if not light:
    fit_full = fit_part if bucket == learner.config.capacity else jax.jit(learner.fit)
    jax.block_until_ready(fit_full(prev, buffer, batch, hp))  # warm-up

  # A whole library iteration (rollouts + fit + greedy test, bucketed) from the same state;
  # its learner state checks the route above (the loop's own iteration k is this fit).
  one = jax.jit(lambda s: loop_run(loop, s, hp, 1))
  looped, _ = jax.block_until_ready(one(state))  # warm-up
  route_same_dictionary = bool(np.array_equal(np.asarray(looped.learner_state.dictionary.points),
                                              np.asarray(new_run.dictionary.points)))

  # (b) the NumPy float64 fit on the same inputs. The timings are interleaved round by
  # round (the machine is shared: a burst of load then hits every column alike).
  ref_inputs, valid = reference_inputs(prev, buffer, env.spec, hp)
  batch_size = int(np.sum(valid[-batch.action.shape[0]:]))
  times = {"lib": [], "lib_full": [], "iteration": [], "numpy": []}

  def clock(name, fn):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    times[name].append(time.perf_counter() - t0)
    return out

  def reference():
    # NumPy's BLAS threads raised for its own call only: the limit applies to every
    # OpenBLAS in the process, jaxlib's LAPACK included (configure_cpu keeps that at 1).
    with threadpool_limits(limits=numpy_threads, user_api="blas"):
      return numpy_fit(**ref_inputs, batch_size=batch_size, capacity=learner.config.capacity,
                       prior=learner.config.prior, regularizer=learner.config.regularizer)

  load = [os.getloadavg()[0]]
  for _ in range(repeats):
    clock("lib", lambda: fit_part(part, buffer, batch, hp))
    if fit_full is not None:
      clock("lib_full", lambda: fit_full(prev, buffer, batch, hp))
    clock("iteration", lambda: one(state))
    ref = clock("numpy", reference)
    time.sleep(1.0)  # OpenBLAS's workers spin a while after a call: let them park before XLA is timed
  load.append(os.getloadavg()[0])
  med = {k: float(np.median(v)) if v else float("nan") for k, v in times.items()}
  lib_s, lib_full_s, iteration_s, numpy_s = med["lib"], med["lib_full"], med["iteration"], med["numpy"]
  lib_all, lib_full_all, np_times = times["lib"], times["lib_full"], times["numpy"]

  # The library's fit once more in float64 (x64 on, the same inputs cast), with the Gram
  # recomputed (gram="full": the carried incremental Gram holds the run's float32 rounding):
  # separates the float32 rounding from any difference in what is computed.
  learner64 = kdpp(env.spec, **preset.learner, execution=KernelExecution(gram="full"))
  new64 = None
  if not light:
    with jax.enable_x64(True):
      cast = lambda tree: jax.tree.map(lambda x: jnp.asarray(x, jnp.float64) if jnp.issubdtype(x.dtype, jnp.floating)
                                       else jnp.asarray(x), tree)
      hp64 = preset.hparams.as_arrays(jnp.float64)
      new64, _ = jax.jit(learner64.fit)(cast(prev), cast(buffer), cast(batch), hp64)
      new64 = jax.tree.map(np.asarray, new64)

  # Agreement on a few hundred buffer states (evenly spaced over all iterations' samples).
  rows = np.linspace(0, ref_inputs["obs"].shape[0] - 1, min(psi_states, ref_inputs["obs"].shape[0])).astype(int)
  obs_sample = ref_inputs["obs"][rows].astype(np.float32)
  rel, psi_max = psi_difference(learner, new_run, hp, ref, ref_inputs, obs_sample)
  # The loop's iteration k against the fit timed in (a), on Ψ (α itself is ill-conditioned:
  # with λ = σ² two float32 programs may differ in α far more than in Ψ).
  preferences = jax.jit(jax.vmap(learner.preferences, in_axes=(None, None, 0)))
  psi_run = f64(preferences(new_run, hp, jnp.asarray(obs_sample)))
  psi_loop = f64(preferences(looped.learner_state, hp, jnp.asarray(obs_sample)))
  route_gap = float(np.max(np.abs(psi_loop - psi_run)) / max(np.max(np.abs(psi_run)), 1e-300))
  np_size = ref["points"].shape[0]
  same = min(np_size, size_after)
  points_gap = float(np.max(np.abs(f64(new_run.dictionary.points)[:same] - ref["points"][:same]))) if same else 0.0
  # The same comparison on the library's grown dictionary: the solve's difference alone.
  lib_points = f64(new_run.dictionary.points)[:size_after]
  ref_same_d = fit_on_dictionary(lib_points, ref_inputs["prev_points"], ref_inputs["prev_alpha"],
                                 ref_inputs["prev_offset"], ref_inputs["obs"], ref_inputs["actions"],
                                 ref_inputs["rewards"], ref_inputs["next_obs"], ref_inputs["obs_scale"],
                                 ref_inputs["table"], ref_inputs["hp"], learner.config.prior,
                                 learner.config.regularizer)
  rel_same_d, _ = psi_difference(learner, new_run, hp, dict(ref_same_d, points=lib_points), ref_inputs, obs_sample)
  rel64 = float("nan")
  if new64 is not None:
    with jax.enable_x64(True):
      rel64, _ = psi_difference(learner64, jax.tree.map(jnp.asarray, new64), hp64, ref, ref_inputs, f64(obs_sample))
  # cond(ΦᵀΦ + λI) of the NumPy system: float32 rounding in α grows with it (~eps·cond).
  hp_np = ref_inputs["hp"]
  phi = features(kernel_inputs(ref_inputs["obs"], ref_inputs["actions"], ref_inputs["obs_scale"], ref_inputs["table"]),
                 ref["points"], ref_inputs["obs"].shape[1], hp_np["state_bandwidth"], hp_np["action_bandwidth"])
  lam = hp_np["sigma"] ** 2 * (phi.shape[0] if learner.config.regularizer == "sigma2_n" else 1.0)
  eig = np.linalg.eigvalsh(phi.T @ phi)
  cond = float((eig[-1] + lam) / (max(eig[0], 0.0) + lam))
  return dict(
    dof=dof, iterations=iterations, reused_samples=int(ref_inputs["obs"].shape[0]), batch=batch_size,
    capacity=learner.config.capacity, bucket=bucket, kinematics=kinematics, angles=env.angles,
    dictionary_before=size_before, dictionary_lib=size_after, dictionary_numpy=np_size,
    library_fit_s=lib_s, library_fit_all_s=lib_all, library_fit_full_capacity_s=lib_full_s,
    library_fit_full_all_s=lib_full_all, library_iteration_s=iteration_s, numpy_fit_s=numpy_s,
    numpy_fit_all_s=np_times, numpy_threads=numpy_threads, ratio=numpy_s / lib_s,
    ratio_full_capacity=numpy_s / lib_full_s,
    ratio_of_minima=min(np_times) / min(lib_all),
    ratio_full_capacity_of_minima=min(np_times) / min(lib_full_all) if lib_full_all else float("nan"),
    library_iteration_all_s=times["iteration"], load_average_1min=load,
    max_rel_diff=rel, max_rel_diff_same_dictionary=rel_same_d, max_abs_psi=psi_max, psi_states=int(rows.size),
    points_max_abs_diff=points_gap,
    max_rel_diff_library_float64=rel64, cond_system=cond,
    dictionary_lib_float64=-1 if new64 is None else int(new64.dictionary.size),
    route_psi_rel_gap=route_gap, route_same_dictionary=route_same_dictionary,
    numpy_ald_s=float(ref["ald_s"]), numpy_solve_s=float(ref["solve_s"]),
    solve_jitter=float(metrics["solve_jitter"]), nan=bool(metrics["nan"]),
    dictionary_full=bool(metrics["dictionary_full"]),
    prefix_run_s=prefix_s,
    hparams={k: float(np.asarray(v)) for k, v in hp._asdict().items()}, learner=dict(preset.learner),
  )


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--dofs", default="5,10")
  p.add_argument("--iterations", type=int, default=10, help="k: the fit timed is iteration k's (N = k·I·J samples)")
  p.add_argument("--repeats", type=int, default=5, help="timed rounds (library fits, iteration, NumPy fit; medians)")
  p.add_argument("--psi-states", type=int, default=300)
  p.add_argument("--kinematics", default="analytic")
  p.add_argument("--numpy-threads", type=int, default=os.cpu_count() or 1, help="BLAS threads for NumPy")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--light", action="store_true", help="skip the full-capacity timing and the float64 library fit "
                 "(for large n)")
  p.add_argument("--buckets", type=int, help="KernelExecution.buckets for the run (default: the preset's; 256 "
                 "puts a 5-DOF run's few hundred entries in a 256- or 1024-slot bucket instead of C = 1024)")
  p.add_argument("--chunk-batches", type=int, help="KernelExecution.chunk_batches for the run (default: the preset's, "
                 "None: two batches per chunk on the CPU)")
  p.add_argument("--json", help="write the rows here")
  args = p.parse_args(argv)
  from scripts.studies.tables import device_name

  device = device_name()
  print(f"device: {device}; jax {jax.__version__}; numpy {np.__version__}; NumPy BLAS threads {args.numpy_threads}")
  rows = []
  header = ("| n | N reused samples | dictionary (lib / NumPy) | library fit s (float32, jit) | NumPy float64 fit s "
            "| ratio | max rel diff | bucket C | library fit s at full C | ratio at full C | rel diff, same D "
            "| rel diff, library float64 | library iteration s |")
  lines = [header, "|" + "---|" * (header.count("|") - 1)]
  for dof in [int(d) for d in args.dofs.split(",") if d]:
    r = bench_dof(dof, args.iterations, args.repeats, args.psi_states, args.kinematics,
                  args.numpy_threads, args.seed, args.light, args.buckets, args.chunk_batches)
    rows.append(r)
    lines.append(f"| {dof} | {r['reused_samples']} | {r['dictionary_lib']} / {r['dictionary_numpy']} | "
                 f"{r['library_fit_s']:.4f} | {r['numpy_fit_s']:.3f} | {r['ratio']:.1f} | {r['max_rel_diff']:.2e} | "
                 f"{r['bucket']} | {r['library_fit_full_capacity_s']:.4f} | {r['ratio_full_capacity']:.1f} | "
                 f"{r['max_rel_diff_same_dictionary']:.2e} | {r['max_rel_diff_library_float64']:.2e} | "
                 f"{r['library_iteration_s']:.4f} |")
    print(f"n={dof}: load average {r['load_average_1min'][0]:.1f} -> {r['load_average_1min'][1]:.1f}; "
          f"dictionary before {r['dictionary_before']}, float64 library {r['dictionary_lib_float64']}; "
          f"jitter {r['solve_jitter']}, nan {r['nan']}, full {r['dictionary_full']}; max|Psi| {r['max_abs_psi']:.3g}; "
          f"cond(A) {r['cond_system']:.2e}; points max|diff| {r['points_max_abs_diff']:.2e}; loop vs fit: Psi rel "
          f"gap {r['route_psi_rel_gap']:.1e}, same dictionary {r['route_same_dictionary']}; ratio of minima "
          f"{r['ratio_of_minima']:.1f} (at C {r['ratio_full_capacity_of_minima']:.1f}); NumPy ALD "
          f"{r['numpy_ald_s']:.3f} s + rest {r['numpy_solve_s']:.3f} s; library fit runs "
          f"{[round(t, 4) for t in r['library_fit_all_s']]}, NumPy runs {[round(t, 3) for t in r['numpy_fit_all_s']]}",
          flush=True)
  print("\n".join(lines))
  if args.json:
    with open(args.json, "w") as f:
      json.dump(dict(device=device, jax=jax.__version__, numpy=np.__version__, rows=rows), f, indent=2)
  return rows


if __name__ == "__main__":
  main()
