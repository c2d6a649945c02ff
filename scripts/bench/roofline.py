"""Roofline table of the kernel learners' iteration (KDPP, KLSPI, KLSPE) on the n-DOF reacher.

For each learner, reacher DOF n and dictionary capacity C, the main operations of one
`learners.kernel.fit` (thesis settings: the `thesis` preset's learner and hyperparameters,
B = I·J new samples per iteration, N reused samples) are timed with the library's own
functions and set against a model of their FLOPs and bytes, as a fraction of this
machine's matrix-multiply and copy ceilings, measured in the same process (again before
every (n, C) group, so the ratios hold on a noisy shared machine).

Shapes: d_s = n (joint angles), d = 2n (a dictionary point [s, action encoding]),
A = 4n + 1 actions, B = 500 (n < 20) or 1000 (n ≥ 20), N = B·T with T = 50 by default.

Scenario. The steady state of a thesis run at iteration T: the dictionary is full (size C)
before the iteration, so ALD adds nothing (it still projects the B candidates, L⁻¹K_DX)
and the incremental Gram only adds the new samples' rows. Two growth rows per (n, C),
learner-independent: "ALD insert" and "Gram update, new columns", with the dictionary at
C − B before the iteration and a novel batch (B uniformly random states of the joint box,
far from the dictionary) of which ALD admits k (k is in the row's name).
Inputs are synthetic: random walks of the reacher's single-joint actions from θ = 0
(the kinematic task's states, uniformly random actions); dictionary points are states of
such walks; its factor is the Cholesky factor of K_DD + 1e-3·I; the old Gram is that of a
subsample of the old rows, scaled to N − B rows.

Rows marked "(per chunk ×m)" run one chunk of B reused samples (the unit of
`kernel.accumulate`'s loop) and report m = N/B times its FLOPs, bytes and measured time.
Whole-iteration rows (accumulate, fit, Gram new columns) run at the thesis N unless their
loop over the reused samples is estimated (from the per-chunk rows) to exceed
--max-seconds; N is then cut to the largest multiple of B that fits (at least 2B) and
marked '*' in the N column. Each row: compiled ahead of time, one warm-up run (a run over
3 s counts as the first repeat instead), the median of --repeats runs.

Model (per op, in the function `model_*` below): FLOPs executed by the code (a matmul
[m,k]×[k,n] = 2mkn; element-wise ops 1 each; exp counted as 1 FLOP and, separately, as an
exp); bytes = what an ideal implementation of the same algorithm must stream: inputs
read once, outputs written once, and every matmul operand that must exist in memory
written once and read once (the ALD loop's Z [C, B] once per accepted point only when it
exceeds the last-level cache). floor = max(FLOP / matmul peak, bytes / copy bandwidth). The
extra column "exp floor s" is the exp count at the measured exp rate.

  python -m scripts.bench.roofline --json /tmp/roofline.json
  python -m scripts.bench.roofline --dofs 5 --capacity 1024 --samples 5000
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

from dpp_jax.xla_flags import configure_cpu

configure_cpu()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import envs_mjx  # noqa: E402
from envs_mjx.reacher import ACTION_UNIT, REWARD_SCALE, TARGET, THETA_LIMIT  # noqa: E402
from dpp_jax import solvers  # noqa: E402
from dpp_jax.buffer import Buffer, Transitions  # noqa: E402
from dpp_jax.dictionary import KernelDictionary, dictionary_gram  # noqa: E402
from dpp_jax.learners import kernel  # noqa: E402
from dpp_jax.learners import kernel_exec  # noqa: E402
from scripts.studies.presets import thesis_preset  # noqa: E402
from scripts.studies.tables import device_name  # noqa: E402

F32 = 4
LEARNERS = {"KDPP": ("dpp", "one_shot"), "KLSPI": ("greedy", "one_shot"), "KLSPE": ("greedy", "iterative")}
HIGHEST = jax.lax.Precision.HIGHEST
LONG_S = 3.0


def _llc_bytes() -> int:
  """The last-level cache's size (sysfs; 8 MiB if unknown)."""
  try:
    with open("/sys/devices/system/cpu/cpu0/cache/index3/size") as f:
      text = f.read().strip()
    return int(text[:-1]) * {"K": 2**10, "M": 2**20}[text[-1]] if text[-1] in "KM" else int(text)
  except (OSError, ValueError, KeyError):
    return 8 * 2**20


LLC_BYTES = _llc_bytes()


# Timing ----------------------------------------------------------------------------------


def timed(fn, *args, repeats=3, best=False):
  """(median (or, with `best`, the smallest) seconds of `repeats` runs after a warm-up,
  compile seconds, the output)."""
  t0 = time.perf_counter()
  compiled = jax.jit(fn).lower(*args).compile()
  compile_s = time.perf_counter() - t0
  t0 = time.perf_counter()
  out = jax.block_until_ready(compiled(*args))  # warm-up
  first = time.perf_counter() - t0
  # Compiled ahead of time, a run longer than LONG_S pays no compilation; its first-touch
  # costs (page faults of fresh output buffers, ~ms) are then noise, so it counts as a repeat.
  times = [first] if first > LONG_S else []
  while len(times) < repeats:
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    times.append(time.perf_counter() - t0)
  return float(np.min(times) if best else np.median(times)), compile_s, out


def ceilings(repeats=3):
  """This machine's ceilings, the best of `repeats` runs each: matmul GFLOP/s (jitted
  float32 2048³), copy GB/s (read + write; a 256 MiB array streamed in place 4 times,
  y ← y·(1 + 1e-7) in a fori_loop, so no page faults of fresh buffers) and the exp rate
  (G exp/s, jnp.exp of a 4096² array)."""
  n = 2048
  a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
  s_mm, _, _ = timed(lambda x, y: jnp.matmul(x, y, precision=HIGHEST), a, a, repeats=repeats, best=True)
  x = jnp.ones((64 * 2**20,), jnp.float32)
  passes = 4
  s_cp, _, _ = timed(lambda x: jax.lax.fori_loop(0, passes, lambda i, y: y * 1.0000001, x), x, repeats=repeats,
                     best=True)
  e = jnp.linspace(0.0, 3.0, 2**24, dtype=jnp.float32)
  s_ex, _, _ = timed(lambda x: jnp.exp(-x), e, repeats=repeats, best=True)
  return dict(matmul_gflops=2 * n**3 / s_mm / 1e9, copy_gbs=2 * passes * x.nbytes / s_cp / 1e9,
              exp_gps=e.size / s_ex / 1e9)


# Inputs ----------------------------------------------------------------------------------


def random_walks(rng, count: int, table: np.ndarray, steps: int = 100) -> Transitions:
  """`count` transitions of rollouts of `steps` uniformly random single-joint actions from θ = 0."""
  rollouts = -(-count // steps)
  n = table.shape[1]
  actions = rng.integers(0, table.shape[0], (rollouts, steps))
  theta = np.zeros((rollouts, n))
  obs, nxt, rew = [], [], []
  for t in range(steps):
    new = np.clip(theta + table[actions[:, t]] * ACTION_UNIT, -THETA_LIMIT, THETA_LIMIT)
    phi = np.cumsum(new, axis=1)
    tip = np.stack([np.cos(phi).sum(1), np.sin(phi).sum(1)], 1) / n
    obs.append(theta)
    nxt.append(new)
    rew.append(-REWARD_SCALE * np.sum((tip - np.asarray(TARGET)) ** 2, axis=1))
    theta = new
  flat = lambda xs: np.stack(xs, 1).reshape((rollouts * steps,) + np.shape(xs[0])[1:])[:count]
  return Transitions(obs=jnp.asarray(flat(obs), jnp.float32), action=jnp.asarray(actions.reshape(-1)[:count], jnp.int32),
                     reward=jnp.asarray(flat(rew), jnp.float32), next_obs=jnp.asarray(flat(nxt), jnp.float32))


def full_dictionary(rng, ks, table, capacity, rho, jitter=1e-3) -> KernelDictionary:
  """C points [s, enc(a)] of random-walk states, and the factor of K_DD + jitter·I."""
  pool = random_walks(rng, 8 * capacity, table)
  pick = rng.choice(8 * capacity, capacity, replace=False)
  pts = jnp.concatenate([kernel.scaled_states(ks, pool.obs[pick]), kernel.action_table(ks)[pool.action[pick]]], 1)
  d = KernelDictionary(points=pts, mask=jnp.ones((capacity,), bool), size=jnp.int32(capacity),
                       chol=jnp.eye(capacity, dtype=jnp.float32), full=jnp.zeros((), bool))
  k = dictionary_gram(d, rho)
  chol = jnp.linalg.cholesky(k + jitter * jnp.eye(capacity, dtype=jnp.float32))
  assert bool(jnp.all(jnp.isfinite(chol))), "Cholesky of K_DD failed; raise the jitter"
  return d._replace(chol=chol)


def truncated(d: KernelDictionary, size: int) -> KernelDictionary:
  """The dictionary's first `size` entries (the leading block of a Cholesky factor is the
  factor of the leading block)."""
  slots = jnp.arange(d.points.shape[0])
  mask = slots < size
  both = mask[:, None] & mask[None, :]
  return d._replace(mask=mask, size=jnp.int32(size), chol=jnp.where(both, d.chol, jnp.eye(d.points.shape[0])),
                    points=jnp.where(mask[:, None], d.points, 0.0))


def with_size(buffer: Buffer, size: int) -> Buffer:
  return buffer._replace(size=jnp.int32(size))


def newest(buffer: Buffer, size: int, b: int) -> Transitions:
  return jax.tree.map(lambda x: x[size - b:size], buffer.data)


# FLOP / byte / exp models ----------------------------------------------------------------


@dataclasses.dataclass
class Cost:
  flops: float = 0.0
  bytes: float = 0.0
  exps: float = 0.0

  def __add__(self, o):
    return Cost(self.flops + o.flops, self.bytes + o.bytes, self.exps + o.exps)

  def __mul__(self, k):
    return Cost(self.flops * k, self.bytes * k, self.exps * k)


def model_state_kernel(r, c, ds, dim):
  """k_s of r rows against c points of dim ds (centred, ‖x‖²+‖y‖²−2x·y, exp, mask)."""
  return Cost(flops=2 * r * c * ds + 6 * r * c + 3 * (r + c) * ds + 2 * c * dim,
              bytes=F32 * (r * ds + c * dim + 3 * r * c), exps=r * c)


def model_kernel_rows(s):
  """chunk_sums's k_s(s), k_s(s') and φ = k_s(s)·k_a(a) on one chunk."""
  one = model_state_kernel(s.b, s.c, s.n, s.d)
  return one * 2 + Cost(flops=s.b * s.c, bytes=F32 * 2 * s.b * s.c)


def model_values(s, target, lstd):
  """f(s', ·) [and f(s, ·) for dpp] = k_s @ (α·k_a) + b, the one-step targets and Φᵀy / Φᵀr."""
  products = 2 if target == "dpp" else 1
  cost = Cost(flops=products * (2 * s.b * s.c * s.a + s.b * s.a), bytes=F32 * (products * (s.b * s.c + s.b * s.a) + s.c * s.a))
  if target == "dpp":  # M_η of Ψ(s', ·) and Ψ(s, ·): a softmax-weighted mean each
    cost += Cost(flops=2 * 6 * s.b * s.a, exps=2 * s.b * s.a)
  else:
    cost += Cost(flops=2 * s.b * s.a)
  return cost + Cost(flops=2 * s.b * s.c + s.b * s.c, bytes=F32 * s.b * s.c)  # φ_w, Φᵀy


def model_cross(s):
  """KLSPI: π_k(s') = argmax, φ'_π = k_s(s')·k_a(π), cross += φ_wᵀ φ'_π ([C, C])."""
  return Cost(flops=2 * s.b * s.c**2 + s.c**2 + 2 * s.b * s.c + s.b * s.a,
              bytes=F32 * (3 * s.b * s.c + 2 * s.c**2))


def model_accumulate(s, target, lstd, rows):
  per = model_kernel_rows(s) + model_values(s, target, lstd) + (model_cross(s) if lstd else Cost())
  return per * (rows / s.b)


def model_ald(s, added):
  """grow: K(D, X) [C, B], Z = L⁻¹K (C²B), δ; then per accepted point one GEMV over Z
  [C, B], a kernel row and the δ update; k_a [C, A]."""
  proj = model_state_kernel(s.b, s.c, s.d, s.d) + Cost(flops=s.c**2 * s.b + 2 * s.c * s.b,
                                                       bytes=F32 * (s.c**2 + 2 * s.c * s.b))
  # Each accepted point reads all of Z [C, B]: from memory if Z exceeds the last-level
  # cache, else once.
  z_bytes = F32 * s.c * s.b
  per_step = F32 * s.b * s.d + (z_bytes if z_bytes > LLC_BYTES else 0)
  loop = Cost(flops=2 * s.c * s.b + s.b * (3 * s.d + 12), bytes=per_step, exps=s.b) * added
  loop += Cost(bytes=z_bytes if added and z_bytes <= LLC_BYTES else 0)
  factor = Cost(bytes=F32 * 2 * s.c**2) if added else Cost()
  k_a = Cost(flops=2 * s.c * s.a * s.n + 6 * s.c * s.a, bytes=F32 * s.c * s.a, exps=s.c * s.a)
  return proj + loop + factor + k_a


def model_features(s, r):
  return model_state_kernel(r, s.c, s.n, s.d) + Cost(flops=r * s.c, bytes=F32 * r * s.c)


def model_gram(s, rows, added, window):
  """kernel_exec.incremental_gram: the new samples' φ and Φ_newᵀΦ_new (+ the old Gram, read and
  written); with `added` new slots, ceil(added/W) windows, each over the old rows: φ
  recomputed, [B, W] gathered, Φᵀ·sub ([C, W])."""
  cost = model_features(s, s.b) + Cost(flops=2 * s.b * s.c**2 + s.c**2 + s.b * s.c,
                                       bytes=F32 * (2 * s.c**2 + s.b * s.c))
  windows = -(-added // window) if added else 0
  old_chunks = (rows - s.b) / s.b
  per = model_features(s, s.b) + Cost(flops=2 * s.b * s.c * window + s.b * window,
                                       bytes=F32 * (s.b * s.c + 2 * s.c * window))
  return cost + per * (windows * old_chunks) + Cost(bytes=F32 * 2 * s.c * window) * windows


def model_solve(s, lstd, attempts):
  """Masked system (A + λP on the mask); Cholesky C³/3 (LU 2C³/3 for LSTD-Q) and the
  two triangular solves, per attempt of the jitter ladder."""
  if lstd:
    return Cost(flops=attempts * (2 * s.c**3 / 3 + 2 * s.c**2) + 8 * s.c**2,
                bytes=F32 * s.c**2 * (2 + 2 * attempts))
  return Cost(flops=attempts * (s.c**3 / 3 + 2 * s.c**2) + 6 * s.c**2, bytes=F32 * s.c**2 * (1 + 2 * attempts))


def model_fit(s, target, lstd, rows, attempts):
  bellman = model_state_kernel(s.b, s.c, s.n, s.d) * 2 + Cost(flops=2 * 2 * s.b * s.c * s.a, bytes=F32 * 2 * s.c * s.a)
  if target == "dpp":
    bellman += Cost(flops=2 * 6 * s.b * s.a, exps=2 * s.b * s.a)
  return (model_ald(s, 0) + model_accumulate(s, target, lstd, rows) + model_gram(s, rows, 0, 1)
          + model_solve(s, lstd, attempts) + bellman + Cost(flops=s.c * s.a, bytes=F32 * 2 * s.c * s.a))


@dataclasses.dataclass
class Shape:
  n: int
  c: int
  b: int
  a: int

  @property
  def d(self):
    return 2 * self.n


# The table ---------------------------------------------------------------------------


def fit_rows(b, n_max, seconds_per_chunk, budget_s):
  """The largest N ≤ n_max, a multiple of b, ≥ 2b, whose estimated time (chunks of the
  loop over the reused samples × `seconds_per_chunk`) fits in `budget_s`."""
  chunks = int(budget_s / max(seconds_per_chunk, 1e-9))
  return int(min(n_max, max(2 * b, chunks * b)))


def novel_batch(rng, b, table):
  """B transitions at uniformly random states of the joint box (far from the dictionary's
  random-walk states): what the ALD test admits most of, the growth rows' worst case."""
  n = table.shape[1]
  obs = jnp.asarray(rng.uniform(-THETA_LIMIT, THETA_LIMIT, (b, n)), jnp.float32)
  return Transitions(obs=obs, action=jnp.asarray(rng.integers(0, table.shape[0], b), jnp.int32),
                     reward=jnp.zeros((b,), jnp.float32), next_obs=obs)


def group(n, c, n_samples, args, rows_out, ceil):
  preset = thesis_preset(n)
  env = envs_mjx.make_env("reacher", dof=n, kinematics="analytic")
  spec = env.spec
  b = preset.train.rollouts * preset.train.steps
  n_samples = n_samples or preset.train.iterations * b
  n_samples = max(2 * b, n_samples // b * b)
  s = Shape(n=n, c=c, b=b, a=spec.action_table.shape[0])
  chunks = n_samples // b
  hp = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), preset.hparams)
  config = kernel.KernelConfig(**dict(preset.learner, capacity=c), execution=kernel_exec.KernelExecution(buckets=0))
  kss = {name: kernel.kernel_spec(spec, config, *cell) for name, cell in LEARNERS.items()}
  ks0 = kss["KDPP"]
  rho_s, rho_a = kernel.bandwidths(ks0, hp)
  rho = jnp.concatenate([rho_s, rho_a])
  table = np.asarray(spec.action_table)
  rng = np.random.default_rng(n * 100003 + c)

  def add(learner, rows, op, cost, seconds, compile_s, note=None):
    flo = cost.flops / (ceil["matmul_gflops"] * 1e9)
    byt = cost.bytes / (ceil["copy_gbs"] * 1e9)
    floor = max(flo, byt)
    r = dict(learner=learner, n=n, C=c, B=b, N=rows, operation=op, gflop=cost.flops / 1e9, gb=cost.bytes / 1e9,
             mexp=cost.exps / 1e6, measured_s=seconds, floor_s=floor, bound="flop" if flo >= byt else "bytes",
             ratio=seconds / floor, exp_floor_s=cost.exps / (ceil["exp_gps"] * 1e9), compile_s=compile_s,
             ceilings=ceil)
    if note:
      r.update(note)
    rows_out.append(r)
    print_row(r)

  # Data: the buffer of N reused samples (the newest B rows are the iteration's batch).
  data = random_walks(rng, n_samples, table)
  buffer = Buffer(data=data, size=jnp.int32(n_samples), valid=jnp.ones((n_samples,), bool))
  d_full = full_dictionary(rng, ks0, table, c, rho)
  k_a = kernel.action_kernel(ks0, d_full, rho_a)
  alpha = 0.01 * jnp.asarray(rng.standard_normal(c), jnp.float32)
  offset = jnp.mean(data.reward)

  # The steady state before the iteration: full dictionary; its Gram of the N − B old rows
  # is that of the first r of them scaled by (N − B)/r (r ≤ 20 GFLOP's worth; PSD as the
  # exact one, its values only matter to the solve's jitter ladder).
  sub_chunks = int(min(n_samples // b - 1, max(1, 20e9 // (2 * b * c * c))))

  @jax.jit
  def old_gram(buf, d, ka):
    def body(i, acc):
      g, fs = acc
      rows = kernel_exec.buffer_rows(buf.data, i, b)
      phi = kernel.features(ks0, d, ka, rows.obs, rows.action, rho_s)
      return g + solvers.gram(phi), fs + jnp.sum(phi, 0)
    g, fs = jax.lax.fori_loop(0, sub_chunks, body, (jnp.zeros((c, c)), jnp.zeros((c,))))
    scale = (n_samples - b) / (sub_chunks * b)
    return g * scale, fs * scale

  g_old, fs_old = old_gram(buffer, d_full, k_a)
  state = kernel.KernelState(dictionary=d_full, alpha=alpha, offset=offset, action_weights=alpha[:, None] * k_a,
                             gram=g_old, feature_sum=fs_old)

  # Learner-independent rows ---------------------------------------------------------
  rows0 = kernel_exec.buffer_rows(buffer.data, 0, b)
  valid_b = jnp.ones((b,), bool)

  # Every array is an argument of the timed function (no closed-over constants to fold).
  def kernel_rows(d, ka, rows, rho_s):  # chunk_sums's kernel rows
    ks_tm1 = kernel.state_kernel(ks0, d, rows.obs, rho_s)
    ks_t = kernel.state_kernel(ks0, d, rows.next_obs, rho_s)
    return ks_tm1, ks_t, ks_tm1 * ka[:, rows.action].T

  t_rows, cs, (ks_tm1, ks_t, phi) = timed(kernel_rows, d_full, k_a, rows0, rho_s, repeats=args.repeats)
  add("all", n_samples, f"kernel rows k_s(s), k_s(s'), φ(s,a) (per chunk ×{chunks})", model_kernel_rows(s) * chunks,
      t_rows * chunks, cs)

  batch = newest(buffer, n_samples, b)
  grow = lambda st, bt, h, v: kernel.grow(ks0, st, bt, h, v)
  sec, cs, (grown, _, added0) = timed(grow, state, batch, hp, valid_b, repeats=args.repeats)
  add("all", None, f"ALD, dictionary full (+{int(added0)}): K_DX, L⁻¹K_DX", model_ald(s, int(added0)), sec, cs)

  novel = novel_batch(rng, b, table)
  state_grow = state._replace(dictionary=truncated(d_full, c - b if c > b else 1))
  sec, cs, (grown_g, k_a_g, added) = timed(grow, state_grow, novel, hp, valid_b, repeats=args.repeats)
  added = int(added)
  add("all", None, f"ALD insert, dictionary at C−B, novel batch (+{added} of {b})", model_ald(s, added), sec, cs)

  gram_update = lambda st, gr, ka, buf, bt, h, v: kernel.gram(ks0, st, gr, ka, buf, bt, h, v)
  t_gram, cs, (gram, phi_sum) = timed(gram_update, state, grown, k_a, buffer, batch, hp, valid_b,
                                      repeats=args.repeats)
  add("all", None, "Gram update, full dictionary: Φ_newᵀΦ_new", model_gram(s, n_samples, 0, config.execution.gram_window),
      t_gram, cs)

  if added:
    window = config.execution.gram_window
    per_old_chunk = -(-added // window) * (t_rows / 2 + 2 * b * c * window / (ceil["matmul_gflops"] * 1e9))
    g_rows = fit_rows(b, n_samples, per_old_chunk, args.max_seconds)
    g_rows = n_samples if g_rows >= n_samples else max(2 * b, g_rows - b)  # (N − B) old rows
    sec, cs, _ = timed(gram_update, state_grow, grown_g, k_a_g, with_size(buffer, g_rows), novel, hp, valid_b,
                       repeats=args.repeats)
    add("all", (g_rows, g_rows < n_samples), f"Gram update, +{added} new columns (windows of {window})",
        model_gram(s, g_rows, added, window), sec, cs)

  # Per-learner rows ---------------------------------------------------------------
  solved = set()
  for name, ks in kss.items():
    def values(gr, ks_tm1, ks_t, phi, rows, h, ks=ks):  # chunk_sums's targets
      f_t = kernel.all_values(gr, ks_t)
      y = kernel.one_step_targets(ks, kernel.all_values(gr, ks_tm1), rows.action, rows.reward, f_t, h)
      rhs = rows.reward if ks.lstd else y
      return f_t, y, jnp.matmul(phi.T, rhs, precision=HIGHEST)

    t_values, cs, (f_t, _, _) = timed(values, grown, ks_tm1, ks_t, phi, rows0, hp, repeats=args.repeats)
    what = "Q(s',·), targets, Φᵀr" if ks.lstd else ("Ψ(s,·), Ψ(s',·), targets, Φᵀy" if ks.target == "dpp"
                                                    else "Q(s',·), targets, Φᵀy")
    add(name, n_samples, f"{what} (per chunk ×{chunks})", model_values(s, ks.target, ks.lstd) * chunks,
        t_values * chunks, cs)

    t_cross = 0.0
    if ks.lstd:
      def cross(acc, ka, ks_t, f_t, phi):  # chunk_sums's LSTD-Q lines
        greedy = jnp.argmax(f_t, axis=1)
        return acc + jnp.matmul(phi.T, ks_t * ka[:, greedy].T, precision=HIGHEST)

      t_cross, cs, _ = timed(cross, jnp.zeros((c, c)), k_a, ks_t, f_t, phi, repeats=args.repeats)
      add(name, n_samples, f"cross term Φᵀ Φ'_π (per chunk ×{chunks})", model_cross(s) * chunks, t_cross * chunks, cs)
      precision_rows(add, name, s, chunks, n_samples, args, k_a, ks_t, f_t, phi)

    rows_w = fit_rows(b, n_samples, t_rows + t_values + t_cross, args.max_seconds)
    sec, cs, (sums, _) = timed(lambda gr, ka, buf, h, ks=ks: kernel.accumulate(ks, gr, ka, buf, b, h), grown, k_a,
                               with_size(buffer, rows_w), hp, repeats=args.repeats)
    add(name, (rows_w, rows_w < n_samples), "accumulate (whole loop over N)",
        model_accumulate(s, ks.target, ks.lstd, rows_w), sec, cs)

    key = "LU" if ks.lstd else "Cholesky"
    if key not in solved:
      solved.add(key)
      sec, cs, sol = timed(lambda g, ps, sm, off, d, h, ks=ks: kernel.solve(ks, g, ps, sm, off, d, h), gram, phi_sum,
                           sums, offset, grown.dictionary, hp, repeats=args.repeats)
      attempts = jitter_attempts(sol.jitter)
      add(name if ks.lstd else "KDPP, KLSPE", None,
          f"solve: {key} {'2C³/3' if ks.lstd else 'C³/3'} ({plural(attempts, 'attempt')})",
          model_solve(s, ks.lstd, attempts), sec, cs)

    sec, cs, (_, metrics) = timed(lambda st, buf, bt, h, ks=ks: kernel.fit(ks, st, buf, bt, h), state,
                                  with_size(buffer, rows_w), newest(buffer, rows_w, b), hp, repeats=args.repeats)
    attempts = jitter_attempts(metrics["solve_jitter"])
    add(name, (rows_w, rows_w < n_samples), f"fit (one whole iteration; solve {plural(attempts, 'attempt')})",
        model_fit(s, ks.target, ks.lstd, rows_w, attempts), sec, cs,
        note=dict(fit_nan=bool(metrics["nan"]), fit_jitter=float(metrics["solve_jitter"])))


def precision_rows(add, name, s, chunks, n_samples, args, k_a, ks_t, f_t, phi):
  """KLSPI's cross term of one chunk at each `jax.lax.Precision` of --cross-precisions
  (``highest``, ``high``: bf16×3 on a GPU, ``default``: TF32), and its largest error against
  the float64 product of the same float32 inputs (relative to its largest entry). The
  library computes it at ``highest`` only (docs/reference/performance.md: the lower ones moved
  LSTD-Q's Q by 94 % of its range), so the whole fit at another precision is no longer a
  row here."""
  if not args.cross_precisions:
    return
  greedy_next = ks_t * k_a[:, jnp.argmax(f_t, axis=1)].T
  ref = np.asarray(phi, np.float64).T @ np.asarray(greedy_next, np.float64)
  scale = np.max(np.abs(ref))
  for p in ["highest", *[v for v in args.cross_precisions.split(",") if v and v != "highest"]]:
    prec = jax.lax.Precision[p.upper()]
    product = lambda x, y, prec=prec: jnp.matmul(x.T, y, precision=prec)  # noqa: E731
    sec, cs, out = timed(product, phi, greedy_next, repeats=args.repeats)
    err = float(np.max(np.abs(np.asarray(out, np.float64) - ref)) / scale)
    add(name, n_samples, f"cross term at '{p}': max error {err:.1e} of its largest entry (per chunk ×{chunks})",
        model_cross(s) * chunks, sec * chunks, cs, note=dict(cross_precision=p, cross_max_rel_err=err))


def jitter_attempts(jitter) -> int:
  """How many factorisations `solvers.masked_solve` ran to reach this jitter level."""
  return int(np.searchsorted(np.asarray(solvers.JITTER_LEVELS, np.float32), np.float32(jitter))) + 1


def plural(k, word):
  return f"{k} {word}{'s' if k != 1 else ''}"


HEADER = ("| learner | n | C | N | operation | GFLOP | GB moved | measured s | floor s (max(flops/peak, bytes/bw)) "
          "| measured / floor | exp floor s |")


def fmt_n(rows):
  if rows is None:
    return "—"
  if isinstance(rows, tuple):
    return f"{rows[0]}*" if rows[1] else str(rows[0])
  return str(rows)


def print_row(r):
  print(f"| {r['learner']} | {r['n']} | {r['C']} | {fmt_n(r['N'])} | {r['operation']} | {r['gflop']:.3g} | "
        f"{r['gb']:.3g} | {r['measured_s']:.3g} | {r['floor_s']:.3g} ({r['bound']}) | {r['ratio']:.1f} | "
        f"{r['exp_floor_s']:.3g} |", flush=True)


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--dofs", default="5,20,40")
  p.add_argument("--capacity", default="1024,4096")
  p.add_argument("--samples", type=int, default=None,
                 help="N reused samples (default: T·I·J of the thesis preset, 25000 at n = 5, 50000 at n ≥ 20)")
  p.add_argument("--max-seconds", type=float, default=2.0,
                 help="whole-iteration rows (accumulate, fit, Gram new columns) run at the largest N whose loop over "
                      "the reused samples is estimated (from the per-chunk rows) to take at most this long; "
                      "a smaller N than the thesis's is marked * (default 2)")
  p.add_argument("--repeats", type=int, default=3)
  p.add_argument("--cross-precisions", default="",
                 help="KLSPI's cross term also at these jax.lax.Precision values, with its error (comma list of "
                      "highest, high, default; e.g. high,default on a GPU; empty: none)")
  p.add_argument("--json", help="write the rows and ceilings here")
  args = p.parse_args(argv)
  device = device_name()
  first = ceilings(args.repeats)
  print(f"device: {device}; jax {jax.__version__}; XLA_FLAGS={__import__('os').environ.get('XLA_FLAGS', '')}")
  print(f"ceilings at start: matmul {first['matmul_gflops']:.1f} GFLOP/s, copy {first['copy_gbs']:.2f} GB/s, "
        f"exp {first['exp_gps']:.3f} G/s", flush=True)
  rows, groups = [], []
  print(HEADER)
  print("|" + "---|" * 11, flush=True)
  t_start = time.perf_counter()
  for n in [int(v) for v in args.dofs.split(",") if v]:
    for c in [int(v) for v in args.capacity.split(",") if v]:
      ceil = ceilings(args.repeats)
      groups.append(dict(n=n, C=c, **ceil))
      print(f"| ceilings | {n} | {c} | | matmul {ceil['matmul_gflops']:.1f} GFLOP/s, copy {ceil['copy_gbs']:.2f} GB/s, "
            f"exp {ceil['exp_gps']:.3f} G/s | | | | | | |", flush=True)
      t0 = time.perf_counter()
      group(n, c, args.samples, args, rows, ceil)
      print(f"| (group n={n}, C={c}: {time.perf_counter() - t0:.0f} s) | | | | | | | | | | |", flush=True)
      write_json(args, device, first, None, groups, rows, time.perf_counter() - t_start)  # a cut run keeps its groups
  last = ceilings(args.repeats)
  total = time.perf_counter() - t_start
  print(f"\nceilings at end: matmul {last['matmul_gflops']:.1f} GFLOP/s, copy {last['copy_gbs']:.2f} GB/s, "
        f"exp {last['exp_gps']:.3f} G/s; table time {total:.0f} s")
  write_json(args, device, first, last, groups, rows, total)


def write_json(args, device, first, last, groups, rows, seconds):
  """The rows and ceilings so far to --json (if given), rewritten after every group."""
  if args.json:
    with open(args.json, "w") as f:
      json.dump(dict(device=device, jax=jax.__version__, args=vars(args), ceilings_start=first, ceilings_end=last,
                     groups=groups, rows=rows, seconds=seconds), f, indent=2, default=str)


if __name__ == "__main__":
  main()
