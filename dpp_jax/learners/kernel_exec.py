"""How the kernel learners compute: `KernelExecution` and the machinery it configures.

`dpp_jax.learners.kernel` says what a kernel learner computes (its four steps); this module
says how, and nothing here changes a result beyond float rounding (tests/test_kdpp.py,
tests/test_klspi.py and tests/test_buckets.py check each setting against another):

  - column blocks: the kernel rows and the sums over them are computed in blocks of
    dictionary slots, over the blocks that hold entries only (a dynamic trip count);
  - sample chunks: the sums over the reused samples run over chunks of whole batches;
  - successor rows: the next state of a stored step is the next row's state, so its kernel
    row and preferences are that row's, not computed again;
  - the Gram ΦᵀΦ kept in the state and updated (its new columns gathered in windows), or
    recomputed;
  - the prefix solve: only the leading block of the system that holds the dictionary is
    factored (`solvers.prefix_masked_solve`);
  - capacity buckets: the training loop runs the iterations at a smaller capacity while the
    dictionary fits (`train.bucketed_run`).

`plan` resolves a `KernelExecution` for one backend and one capacity (`backend_defaults`
fills what it leaves to the backend) into the static `Plan` the functions below read. They
take the representation's row functions as arguments, so this module does not import the
algorithm's.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dpp_jax.batching import uniform_cond
from dpp_jax.buffer import Buffer, Transitions, buffer_valid_mask
from dpp_jax.hparams import check_positive_int
from dpp_jax.learners.base import ExecutionOptions
from dpp_jax.solvers import HIGHEST, Solution, prefix_masked_solve

SUCCESSOR_GATHER = 8  # successor_rows: at most 1/8 of a chunk's next states are computed by a gather
BUCKET_GROWTH = 4  # capacity buckets b, 4b, 16b, …: each is one more copy of the iteration to compile


@dataclasses.dataclass(frozen=True)
class KernelExecution(ExecutionOptions):
  """How a kernel learner computes its fit: every setting gives the same result up to float
  rounding, so checkpoints record them and a run may resume under others.

  Attributes:
    gram: how ΦᵀΦ over all reused samples is formed. ``"incremental"`` (default): kept in
      the state and updated, exactly: a kernel value between two fixed points never
      changes, so only the new samples (all columns) and the new dictionary entries (all
      old samples) add terms, O(B·C² + N·C·n_new) instead of O(N·C²). Assumes the
      bandwidths stay fixed during a run (they are a run's hyperparameters) and the buffer
      only grows (`train_sampled` without reuse refuses it). ``"full"``: recomputed every
      iteration. LSTD-Q's cross term ΦᵀΦ'_π depends on the greedy policy at s', which
      changes every iteration, so it is recomputed every iteration either way.
    gram_window: new dictionary columns are gathered in windows of this static width; the
      first window is summed inside the sums over the samples at no extra read of them,
      each further one with one more pass over the old samples. Every chunk pays the
      window's width whether one entry arrived or many, so a narrow window is cheaper late
      in a run (few new entries) and a wide one early in high dimensions (hundreds of new
      entries, each further window a pass); 32 (default) balances the two on the reacher's
      presets (docs/reference/performance.md, "Why the kernel learner's execution defaults
      are what they are").
    column_block: the kernel rows and the sample sums over them (Ψ at the reused samples,
      the Gram's new rows and columns, LSTD-Q's cross term) are computed in blocks of this
      many dictionary slots, and only over the blocks that hold entries (a dynamic trip
      count; under `jax.vmap`, the batch's largest), so their cost follows the
      dictionary's size in steps of a block rather than its capacity: the in-program half
      of what `buckets` does across programs, at no compile cost. The width used is the
      largest divisor of C not above it (`column_width`); 0, or a C without a divisor of
      at least a quarter of it, computes all C slots at once (the unused ones are zero
      either way). The solve follows it (`prefix_solve`). None (default): the backend's
      (`backend_defaults`).
    chunk_batches: the sums over the reused samples (and the Gram's new columns) run in
      chunks of this many iterations' batches (0 or 1: one batch per chunk), the buffer
      padded with zero-weight rows to a multiple. Fewer, larger chunks give XLA larger
      products and fewer loop steps; each chunk's [rows, C] features are temporaries,
      which under `vmap` multiply by the batch of runs, and a chunk past the filled rows
      computes on padding. The chunk depends on the batch alone, not on the buffer's
      length, so a run continued to more iterations sums in the same chunks as one run of
      that length. None (default): the backend's (`backend_defaults`).
    successor_rows: a rollout's steps are stored in order, so the next state s'_n of a
      sample is the state s_{n+1} of the next row for all but a rollout's last step.
      True (default): the kernel rows and preferences at s'_n are those of the next row
      where its state equals s'_n bit for bit, and only the others are computed, gathered
      (at most 1/`SUCCESSOR_GATHER` of a chunk's rows; all of them otherwise, for the whole
      batch under `vmap`, `batching.uniform_cond`); samples in any other order are
      computed as they are. It nearly halves the sums' kernel evaluations, on every
      backend. False computes every next state's row.
    buckets: the smallest capacity bucket (0: none). The training loop (`train.loop_run`)
      runs the iterations at capacity c = buckets·4^k (`capacity_ladder`) while every
      run's dictionary fits in c (under `jax.vmap`, the batch's largest); an iteration
      that would add an entry beyond c is repeated at the next bucket (the same key, so
      the same samples), so an iteration costs what the dictionary's size needs (kernel
      rows, Gram, factor and solve on c slots, the rollouts' Ψ too), not what its
      capacity would. The state goes in and comes out at [C, …] shapes and a sweep stays
      one program; the unused slots are exactly zero (the identity in the factor), so the
      iteration at c is the one at C on the used block (`resize_state`). Each bucket is
      one more copy of the iteration in the compiled program, so the default (1024)
      buckets only the capacity-4096 presets (ladder 1024, 4096), where an unbucketed
      iteration costs many times a bucketed one; at C = 1024 a smaller bucket saves less
      per iteration than its copy costs to compile for a run of the presets' length, and
      pays for long runs or wide sweeps (``buckets=256``). `fit` itself always works at
      the capacity it was built for.
  """

  gram: Literal["incremental", "full"] = "incremental"
  gram_window: int = 32
  column_block: int | None = None
  chunk_batches: int | None = None
  successor_rows: bool = True
  buckets: int = 1024

  def __post_init__(self):
    if self.gram not in ("incremental", "full"):
      raise ValueError(f"gram must be 'incremental' or 'full', got {self.gram!r}")
    check_positive_int("gram_window", self.gram_window)
    if self.column_block is not None:
      check_positive_int("column_block", self.column_block, minimum=0)
    if self.chunk_batches is not None:
      check_positive_int("chunk_batches", self.chunk_batches, minimum=0)
    if not isinstance(self.successor_rows, bool):
      raise ValueError(f"successor_rows must be True or False, got {self.successor_rows!r}")
    if isinstance(self.buckets, bool) or not isinstance(self.buckets, (int, np.integer)) or self.buckets < 0:
      raise ValueError(f"buckets must be an integer >= 0 (0: no capacity buckets), got {self.buckets!r}")


EXECUTION_FIELDS = frozenset(f.name for f in dataclasses.fields(KernelExecution))


def backend_defaults(backend: str) -> dict:
  """The `KernelExecution` settings left None (`column_block`, `chunk_batches`) on `backend`.

  ``"cpu"``: blocks of 128 slots and chunks of 2 batches. A CPU's product costs what its
  operands hold, so skipping the unused blocks saves their whole cost, and a 128-slot
  block is wide enough for XLA's matrix kernels; a chunk of two batches halves the loop
  steps while its [rows, C] temporaries still stay in cache, which larger chunks leave.

  Any other backend (GPU, TPU): one block of all C slots and one batch per chunk. There one
  wide product costs little more than a narrow one while a loop of narrow ones pays a
  launch per step (and under `vmap` waits for the batch's largest trip count); and a
  chunk's temporaries multiply by the vmapped batch of runs, which one batch keeps small.

  The measurements behind the choice: docs/reference/performance.md, "Why the kernel learner's
  execution defaults are what they are".
  """
  if backend == "cpu":
    return {"column_block": 128, "chunk_batches": 2}
  return {"column_block": 0, "chunk_batches": 1}


def resolve(execution: KernelExecution, backend: str | None = None) -> KernelExecution:
  """`execution` with the settings it leaves None set to `backend_defaults(backend)`
  (default: `jax.default_backend()`)."""
  defaults = backend_defaults(jax.default_backend() if backend is None else backend)
  return dataclasses.replace(execution, **{k: v for k, v in defaults.items() if getattr(execution, k) is None})


class Plan(NamedTuple):
  """A `KernelExecution` resolved for one backend and one capacity: the static numbers the
  functions below read.

  Attributes:
    capacity: C.
    block: the width of a column block (`column_width`; C: one block).
    chunk_batches: iterations' batches per chunk of the sums (≥ 1).
    window: W, the width of a window of new Gram columns (at most C).
    successor_rows: `KernelExecution.successor_rows`.
    incremental: the Gram is kept in the state (`KernelExecution.gram`).
  """

  capacity: int
  block: int
  chunk_batches: int
  window: int
  successor_rows: bool
  incremental: bool


def column_width(capacity: int, setting: int) -> int:
  """The static width of a block of dictionary slots for `KernelExecution.column_block` =
  `setting`: the largest divisor of C not above it, or C (one block) if that divisor is under
  a quarter of the setting or the setting is 0."""
  if setting == 0 or setting >= capacity:
    return capacity
  divisor = max(d for d in range(1, setting + 1) if capacity % d == 0)
  return divisor if 4 * divisor >= setting else capacity


def plan(execution: KernelExecution, capacity: int, backend: str | None = None) -> Plan:
  """The `Plan` of `execution` at `capacity` on `backend` (default: the default backend)."""
  e = resolve(execution, backend)
  return Plan(capacity=capacity, block=column_width(capacity, e.column_block), chunk_batches=max(1, e.chunk_batches),
              window=min(e.gram_window, capacity), successor_rows=e.successor_rows, incremental=e.gram == "incremental")


def float_dtype():
  """The float dtype of the run (float32, or float64 under x64)."""
  return jnp.result_type(float)


# Column blocks --------------------------------------------------------------------------


def blocked(p: Plan) -> bool:
  """Whether the dictionary's slots are computed in more than one block."""
  return p.block != p.capacity


def filled_blocks(p: Plan, size):
  """The number of column blocks that hold the first `size` slots (a dynamic trip count)."""
  return (size + p.block - 1) // p.block


def filled_columns(p: Plan, rows: Callable, points, mask, size, n: int):
  """[n, C] ``rows(points, mask)`` (the kernel rows of n queries against dictionary slots,
  0 where `mask` is False), computed block by block over the slots that hold the first
  `size` entries only; the rest is 0, as the mask makes it."""
  if not blocked(p):
    return rows(points, mask)
  width = p.block

  def block(j, out):
    start = j * width
    k = rows(jax.lax.dynamic_slice_in_dim(points, start, width, 0), jax.lax.dynamic_slice_in_dim(mask, start, width, 0))
    return jax.lax.dynamic_update_slice_in_dim(out, k, start, 1)

  return jax.lax.fori_loop(0, filled_blocks(p, size), block, jnp.zeros((n, p.capacity), float_dtype()))


def filled_product(p: Plan, rows, weights, size):
  """[N, A] rows [N, C] @ weights [C, A], over the column blocks holding the first `size`
  slots (rows are 0 beyond them)."""
  if not blocked(p):
    return jnp.matmul(rows, weights, precision=HIGHEST)
  width = p.block

  def block(j, f):
    r = jax.lax.dynamic_slice_in_dim(rows, j * width, width, 1)
    w = jax.lax.dynamic_slice_in_dim(weights, j * width, width, 0)
    return f + jnp.matmul(r, w, precision=HIGHEST)

  zero = jnp.zeros((rows.shape[0], weights.shape[1]), float_dtype())
  return jax.lax.fori_loop(0, filled_blocks(p, size), block, zero)


def filled_left_product(p: Plan, lhs, phi, size):
  """[M, C] lhs [M, N] @ phi [N, C] over the column blocks holding the first `size` slots
  (phi is 0 beyond them, and so is the product). A window of new Gram columns is written
  subᵀΦ this way, not Φᵀsub: XLA's CPU backend does not run a product with a transposed
  operand at its matrix kernels' speed."""
  if not blocked(p):
    return jnp.matmul(lhs, phi, precision=HIGHEST)
  width = p.block

  def block(j, out):
    cols = jax.lax.dynamic_slice_in_dim(phi, j * width, width, 1)
    return jax.lax.dynamic_update_slice_in_dim(out, jnp.matmul(lhs, cols, precision=HIGHEST), j * width, 1)

  return jax.lax.fori_loop(0, filled_blocks(p, size), block, jnp.zeros((lhs.shape[0], p.capacity), float_dtype()))


def filled_gram(p: Plan, a, b, size):
  """[C, C] aᵀb of two [N, C] feature matrices that are 0 beyond the first `size` slots,
  over the filled blocks × filled blocks only, at `HIGHEST` precision (the systems solved
  with it are nearly singular). aᵀ is formed once, so each block product reads contiguous
  rows (a transposed operand is slow on XLA's CPU backend)."""
  if not blocked(p):
    return jnp.matmul(a.T, b, precision=HIGHEST)
  width = p.block
  a_t, count = a.T, filled_blocks(p, size)

  def row_block(i, out):
    rows = jax.lax.dynamic_slice_in_dim(a_t, i * width, width, 0)  # [w, N]

    def col_block(j, out):
      cols = jax.lax.dynamic_slice_in_dim(b, j * width, width, 1)  # [N, w]
      return jax.lax.dynamic_update_slice(out, jnp.matmul(rows, cols, precision=HIGHEST), (i * width, j * width))

    return jax.lax.fori_loop(0, count, col_block, out)

  return jax.lax.fori_loop(0, count, row_block, jnp.zeros((p.capacity, p.capacity), float_dtype()))


def prefix_solve(p: Plan, matrix, rhs, size, reg, *, penalty=None, symmetric: bool = True) -> Solution:
  """`solvers.masked_solve` of the system on the dictionary's used slots, the prefix
  [0, size): only the smallest leading block of C/4, C/2 or C slots that holds it is
  factored where the kernel rows are blocked (`solvers.prefix_masked_solve`); with one
  block, the whole system."""
  return prefix_masked_solve(matrix, rhs, size, reg, block=p.block, penalty=penalty, symmetric=symmetric)


# Chunks of the reused samples -----------------------------------------------------------


def sample_chunk(p: Plan, batch: int) -> int:
  """The static rows per step of the sums over the reused samples: `chunk_batches`·batch."""
  return p.chunk_batches * batch


def chunked_rows(buffer: Buffer, mask, chunk: int):
  """(the buffer's samples, `mask`) padded with zero rows of weight 0 to a multiple of
  `chunk` (a copy only when the buffer is not one already): `dynamic_slice` would clamp
  a last chunk that runs past the end and count its rows twice."""
  pad = -mask.shape[0] % chunk
  if not pad:
    return buffer.data, mask
  grow = lambda x: jnp.pad(x, [(0, pad)] + [(0, 0)] * (x.ndim - 1))  # noqa: E731
  return jax.tree.map(grow, buffer.data), grow(mask)


def buffer_rows(data: Transitions, i, chunk: int):
  """Rows [i·chunk, (i+1)·chunk) of a buffer's samples (`Buffer.data`)."""
  return jax.tree.map(lambda x: jax.lax.dynamic_slice_in_dim(x, i * chunk, chunk, 0), data)


def next_state_rows(p: Plan, compute: Callable, operands: tuple, rows: Transitions, k_tm1, f_tm1):
  """([B, C] k_s(s'_n, D_s), [B, A] f_k(s'_n, ·)) for a chunk of samples, given the same at
  its states s_n (`k_tm1`, `f_tm1`); ``compute(*operands, obs)`` gives them at any states.
  With `successor_rows` the rows whose next state is the next row's state (equal bit for
  bit) are that row's, and only the others (a rollout's last step) are computed, by a
  gather of at most B / `SUCCESSOR_GATHER` rows; more than that, and the whole chunk is
  computed."""
  def computed(next_obs, k_tm1, f_tm1, chained, *operands):
    return compute(*operands, next_obs)

  if not p.successor_rows:
    return compute(*operands, rows.next_obs)
  b = rows.obs.shape[0]
  gather = max(1, b // SUCCESSOR_GATHER)
  chained = jnp.concatenate([jnp.all(rows.next_obs[:-1] == rows.obs[1:], axis=1), jnp.zeros((1,), bool)])

  def gathered(next_obs, k_tm1, f_tm1, chained, *operands):
    # The last row is never chained, so it pads the gather: repeated indices write one value.
    idx = jnp.nonzero(~chained, size=gather, fill_value=b - 1)[0]
    k_t, f_t = compute(*operands, next_obs[idx])
    shift = lambda x: jnp.concatenate([x[1:], jnp.zeros_like(x[:1])])  # noqa: E731
    return shift(k_tm1).at[idx].set(k_t), shift(f_tm1).at[idx].set(f_t)

  return uniform_cond(jnp.sum(~chained) <= gather, gathered, computed, rows.next_obs, k_tm1, f_tm1, chained,
                      *operands)


# The Gram ΦᵀΦ: recomputed, or updated with its new columns in windows ----------------------


class GramSums(NamedTuple):
  """The Gram's share of the sums over the reused samples (placeholders [1] or [1, 1]
  where the plan does not need a term)."""

  gram: jax.Array  # [C, C] Σ φ φᵀ (gram="full")
  phi_sum: jax.Array  # [C] Σ φ (gram="full")
  new_cols: jax.Array  # [W, C] Σ_old φ[new] φᵀ: the Gram's first window of new columns (gram="incremental")
  new_col_sum: jax.Array  # [W] Σ_old φ[new]


def empty_gram_sums(p: Plan) -> GramSums:
  def zeros(shape, needed):
    return jnp.zeros(shape if needed else (1,) * len(shape), float_dtype())

  c, w = p.capacity, p.window
  return GramSums(gram=zeros((c, c), not p.incremental), phi_sum=zeros((c,), not p.incremental),
                  new_cols=zeros((w, c), p.incremental), new_col_sum=zeros((w,), p.incremental))


def window_slots(p: Plan, start, end):
  """([W] slot indices start, start + 1, … clamped to the capacity, [W] 1.0 where < end)."""
  idx = start + jnp.arange(p.window, dtype=jnp.int32)
  return jnp.minimum(idx, p.capacity - 1), (idx < end).astype(float_dtype())


def window_columns(p: Plan, phi, idx, in_range, size):
  """One chunk's share of a window of new Gram columns: ([W, C] Σ_n φ_n[idx] φ_nᵀ,
  [W] Σ_n φ_n[idx]) for [B, C] φ (rows that must not count already zeroed) and the
  window's slots (`window_slots`); `size` bounds the filled column blocks."""
  sub = phi[:, idx] * in_range[None, :]  # [B, W]
  return filled_left_product(p, sub.T, phi, size), jnp.sum(sub, axis=0)


def old_rows_window(p: Plan, phi, old, idx, in_range, size):
  """`window_columns` of the earlier iterations' rows (`old` [B] 0/1 weights), skipped
  when the window holds no new slot (most late iterations): its columns are then 0."""
  def empty(*_):
    return jnp.zeros((p.window, p.capacity), float_dtype()), jnp.zeros((p.window,), float_dtype())

  def product(phi, old, idx, in_range, size):
    return window_columns(p, phi * old[:, None], idx, in_range, size)

  return uniform_cond(jnp.all(in_range == 0), empty, product, phi, old, idx, in_range, size)


def gram_chunk(p: Plan, sums: GramSums, phi, valid, size, window=None) -> GramSums:
  """The Gram's terms of one chunk of reused samples, from its features φ [B, C] and 0/1
  weights `valid` [B]: ΦᵀΦ and Φᵀ1 when the Gram is recomputed; with the incremental Gram
  and `window` = (idx [W], in_range [W], old [B] 0/1 weights of the earlier iterations'
  valid rows), those rows' first window of new columns, from the same φ, so that
  `incremental_gram` need not compute the old rows' features again."""
  if not p.incremental:
    phi_w = phi * valid[:, None]
    return sums._replace(gram=sums.gram + filled_gram(p, phi_w, phi, size), phi_sum=sums.phi_sum + jnp.sum(phi_w, axis=0))
  if window is None:
    return sums
  idx, in_range, old = window
  cols, col_sum = old_rows_window(p, phi, old, idx, in_range, size)
  return sums._replace(new_cols=sums.new_cols + cols, new_col_sum=sums.new_col_sum + col_sum)


def accumulate(p: Plan, chunk_sums: Callable, init, buffer: Buffer, batch: int, size, old_size=None):
  """The sums over the reused samples, chunk by chunk: ``chunk_sums(rows, valid, filled,
  sums) -> (sums, φ)`` (the algorithm's terms of one chunk of rows, their [B] 0/1 weights
  `valid` and those of the filled rows, quarantined ones included, `filled`, and the
  chunk's [B, C] features) folded from `init` over chunks of `sample_chunk` rows, whole
  batches of `batch` rows (only the filled chunks run: a dynamic trip count), with the
  Gram's terms (`gram_chunk`) beside. Rows weigh `buffer_valid_mask` (filled and not
  quarantined). `size`: the dictionary's (grown) size. `old_size` (its size before the
  growth; the incremental Gram only) also sums the first window of new Gram columns over
  the rows before the newest batch (`GramSums.new_cols`).

  Returns:
    (the algorithm's sums, `GramSums`).
  """
  mask = buffer_valid_mask(buffer).astype(float_dtype())
  fused = p.incremental and old_size is not None
  if fused:
    idx, in_range = window_slots(p, old_size, size)

  newest, chunk = batch, sample_chunk(p, batch)
  data, mask = chunked_rows(buffer, mask, chunk)

  def body(i, carry):
    sums, gram = carry
    valid = jax.lax.dynamic_slice_in_dim(mask, i * chunk, chunk, 0)
    index = i * chunk + jnp.arange(chunk, dtype=jnp.int32)
    filled = (index < buffer.size).astype(float_dtype())
    window = (idx, in_range, valid * (index < buffer.size - newest).astype(float_dtype())) if fused else None
    sums, phi = chunk_sums(buffer_rows(data, i, chunk), valid, filled, sums)
    return sums, gram_chunk(p, gram, phi, valid, size, window)

  return jax.lax.fori_loop(0, (buffer.size + chunk - 1) // chunk, body, (init, empty_gram_sums(p)))


def new_columns(p: Plan, features: Callable, buffer: Buffer, old_rows, new_size, batch: int, start):
  """Σ over the earlier iterations' samples (the first `old_rows`) of φ_n φ_n[new]ᵀ and
  φ_n[new] for the new slots [start, new_size): the Gram's new columns, in windows of
  `Plan.window` new slots (outer loop) × chunks of rows (inner loop); quarantined rows
  (`buffer_valid_mask`) weigh 0. ``features(obs, action)`` is φ [n, C] of n samples.

  Returns:
    ([C, C] with the new columns filled, [C] Σ φ_n on the new slots).
  """
  c, width = p.capacity, p.window
  chunk = sample_chunk(p, batch)
  data, mask = chunked_rows(buffer, buffer_valid_mask(buffer), chunk)

  def window(w, acc):
    cols, sums = acc
    idx, in_range = window_slots(p, start + w * width, new_size)

    def rows_block(i, block_acc):
      block, block_sum = block_acc
      rows = buffer_rows(data, i, chunk)
      old = ((i * chunk + jnp.arange(chunk, dtype=jnp.int32)) < old_rows) & jax.lax.dynamic_slice_in_dim(
        mask, i * chunk, chunk, 0)
      old = old.astype(float_dtype())
      phi = features(rows.obs, rows.action) * old[:, None]
      cols, col_sum = window_columns(p, phi, idx, in_range, new_size)
      return block + cols, block_sum + col_sum

    zero = (jnp.zeros((width, c), float_dtype()), jnp.zeros((width,), float_dtype()))
    block, block_sum = jax.lax.fori_loop(0, (old_rows + chunk - 1) // chunk, rows_block, zero)
    return cols.at[:, idx].add(block.T), sums.at[idx].add(block_sum)

  zero = (jnp.zeros((c, c), float_dtype()), jnp.zeros((c,), float_dtype()))
  return jax.lax.fori_loop(0, jnp.maximum(new_size - start + width - 1, 0) // width, window, zero)


def incremental_gram(p: Plan, features: Callable, gram, feature_sum, old_size, new_size, buffer: Buffer,
                     batch: Transitions, valid=None, sums: GramSums | None = None):
  """ΦᵀΦ and Φᵀ1 over all reused samples from the previous iteration's (`gram`,
  `feature_sum`, on a dictionary of `old_size` entries, now `new_size`), exactly.

  A kernel value between two fixed points never changes: old samples × old slots are
  kept, the new columns (old samples × new slots, `new_columns`) are mirrored into the new
  rows, and the new samples are added against every slot. O(B·C² + N·C·n_new). The new
  samples where `valid` [B] is False (quarantined; their values must be finite, e.g. the
  zeros the buffer stores, `buffer.newest_rows`) add nothing. `sums`: `accumulate`'s,
  with the first window of new columns; then only the entries beyond it (more than W new
  in one iteration) read the old rows again. ``features(obs, action)`` is φ [n, C].
  """
  chunk = batch.action.shape[0]
  start = old_size if sums is None else old_size + p.window
  cols, col_sums = new_columns(p, features, buffer, buffer.size - chunk, new_size, chunk, start)
  if sums is not None:
    idx, _ = window_slots(p, old_size, new_size)  # out-of-range slots hold zeros (`old_rows_window`)
    cols, col_sums = cols.at[:, idx].add(sums.new_cols.T), col_sums.at[idx].add(sums.new_col_sum)
  slots = jnp.arange(p.capacity, dtype=jnp.int32)
  is_new = (slots >= old_size) & (slots < new_size)
  gram = gram + cols
  gram = jnp.where(is_new[:, None], gram.T, gram)
  phi_batch = features(batch.obs, batch.action)
  if valid is not None:
    phi_batch = phi_batch * valid.astype(float_dtype())[:, None]
  gram = gram + filled_gram(p, phi_batch, phi_batch, new_size)
  return gram, feature_sum + col_sums + jnp.sum(phi_batch, axis=0)


def gram_and_sum(p: Plan, features: Callable, gram, feature_sum, old_size, new_size, buffer: Buffer,
                 batch: Transitions, valid, sums: GramSums):
  """(ΦᵀΦ [C, C], Φᵀ1 [C]) over all reused samples: updated from the previous iteration's
  (`incremental_gram`) or the recomputed sums of `accumulate`."""
  if p.incremental:
    return incremental_gram(p, features, gram, feature_sum, old_size, new_size, buffer, batch, valid, sums)
  return sums.gram, sums.phi_sum


# Capacity buckets: cost that follows the dictionary's size (KernelExecution.buckets) ------


def capacity_ladder(capacity: int, bucket: int) -> tuple[int, ...]:
  """The capacities a run may work at: bucket·4^k below the capacity, then the capacity."""
  sizes = []
  while 0 < bucket < capacity:
    sizes.append(bucket)
    bucket *= BUCKET_GROWTH
  return tuple(sizes) + (capacity,)


def _resize_slots(x, capacity: int, axes: int, identity: bool = False):
  """x [C, …] ([C, C] for axes=2) cut or padded to `capacity` slots; padding is 0, or
  the identity's for a factor (whose unused block is the identity already)."""
  c = x.shape[0]
  if capacity <= c:
    return x[:capacity, :capacity] if axes == 2 else x[:capacity]
  if identity:
    return jnp.eye(capacity, dtype=x.dtype).at[:c, :c].set(x)
  return jnp.zeros((capacity,) * axes + x.shape[axes:], x.dtype).at[(slice(0, c),) * axes].set(x)


def resize_state(state, capacity: int):
  """A `kernel.KernelState` (or its `policy_part`) at `capacity` slots: exact while the
  dictionary fits (its used slots are the prefix; unused slots hold α = 0, zero Gram rows
  and columns and the factor's identity), so the learner at that capacity continues it.
  The [1]-shaped placeholders of a `policy_part` stay as they are."""
  c = state.alpha.shape[0]

  def slots(x, axes, identity=False):
    return _resize_slots(x, capacity, axes, identity) if x.shape[0] == c else x

  d = state.dictionary
  dictionary = d._replace(points=slots(d.points, 1), mask=slots(d.mask, 1), chol=slots(d.chol, 2, identity=True))
  return state._replace(dictionary=dictionary, alpha=slots(state.alpha, 1), action_weights=slots(state.action_weights, 1),
                        gram=slots(state.gram, 2), feature_sum=slots(state.feature_sum, 1))


def embed_state(full, part):
  """`full` with its first slots overwritten by `part`'s (a `resize_state` of it that
  may have grown within its capacity): exact while `full`'s other slots are unused, and
  written in place where `full` is not needed after (no new [C, C] buffers)."""
  c = part.alpha.shape[0]

  def put(x, y, axes):
    if x.shape == y.shape:
      return y
    return x.at[:c, :c].set(y) if axes == 2 else x.at[:c].set(y)

  d, q = full.dictionary, part.dictionary
  dictionary = q._replace(points=put(d.points, q.points, 1), mask=put(d.mask, q.mask, 1), chol=put(d.chol, q.chol, 2))
  return part._replace(dictionary=dictionary, alpha=put(full.alpha, part.alpha, 1),
                       action_weights=put(full.action_weights, part.action_weights, 1),
                       gram=put(full.gram, part.gram, 2), feature_sum=put(full.feature_sum, part.feature_sum, 1))


def slots_used(state):
  """int32 [] the dictionary's size."""
  return state.dictionary.size


def overflowed(state, new_state):
  """bool []: the fit refused an entry for want of a slot (`KernelDictionary.full` was set)."""
  return new_state.dictionary.full & ~state.dictionary.full
