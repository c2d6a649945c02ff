"""Hyperparameter grids × seeds as one vmapped call.

A sweep is a flat batch of B = (number of grid points) × (number of seeds) runs; run r
has seed `seeds[r % S]` and grid point `r // S`. Seeds are uint32 PRNG seeds (0 <= seed <
2**32); grid values must be distinct in the run's dtype, and every value is validated
after the cast to it (`dpp_jax.hparams`). Every `HParams` leaf gets a leading
batch axis [B] and `jax.vmap(train)` runs them all in one program; `run_sweep(...,
shard=True)` splits that batch over all devices (dpp_jax/sharding.py).
"""

from __future__ import annotations

import itertools
import time
from typing import Any, Callable, Iterable, Mapping, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from dpp_jax.hparams import HParams, check_hparams_shapes, run_dtype, validate_hparams
from dpp_jax.learners.base import check_swept_fields
from dpp_jax.sharding import run_sharded_sweep


class Sweep(NamedTuple):
  """A flat batch of runs.

  Attributes:
    keys: [B] PRNG keys (one per run).
    hparams: HParams with [B]-leading leaves.
    seeds: [B] int seeds.
    grid: list of B dicts, the swept hyperparameter values of each run.
    host_hparams: the same hyperparameters as float64 NumPy arrays (exact values, for
      reports; `hparams` holds them in JAX's default float type).
  """

  keys: jax.Array
  hparams: HParams
  seeds: np.ndarray
  grid: list
  host_hparams: HParams

  @property
  def size(self) -> int:
    return len(self.seeds)


SEED_LIMIT = 2**32  # jax.random.PRNGKey seeds are uint32 here


def check_seeds(seeds: Iterable[int], name: str = "seeds") -> list[int]:
  """The seeds as Python ints; ValueError unless each is an integer in [0, 2**32)."""
  out = []
  for s in seeds:
    if isinstance(s, bool) or not isinstance(s, (int, np.integer)):
      raise ValueError(f"{name}: {s!r} is not an integer: allowed integers 0 <= seed < 2**32")
    if not 0 <= int(s) < SEED_LIMIT:
      raise ValueError(f"{name}: seed {int(s)} is out of range: allowed 0 <= seed < 2**32 (uint32 PRNG seeds)")
    out.append(int(s))
  if not out:
    raise ValueError(f"{name} must not be empty")
  return out


def _check_scalar_shapes(hparams: HParams, where: str) -> None:
  """Without an env spec: bandwidths scalar or 1-D, every other field a scalar."""
  for name, value in zip(HParams._fields, hparams):
    ndim = np.ndim(value)
    limit = 1 if name.endswith("bandwidth") else 0
    if ndim > limit:
      what = "a scalar or a 1-D vector" if limit else "a scalar (sweep it with a grid)"
      raise ValueError(f"{name} in {where} has shape {list(np.shape(value))}: allowed {what}")


def _check_distinct(name: str, values: np.ndarray, dtype) -> None:
  """ValueError if two grid values of `name` are equal after the cast to `dtype`."""
  cast = values.astype(dtype).reshape(len(values), -1)
  seen = {}
  for i, row in enumerate(cast):
    k = row.tobytes()
    if k in seen:
      j = seen[k]
      same = "" if np.array_equal(values[i], values[j]) else f" (equal after rounding to {np.dtype(dtype).name})"
      raise ValueError(f"hyperparameter {name!r} lists {values[j].tolist()} and {values[i].tolist()}{same}: "
                       "allowed distinct grid values")
    seen[k] = i


def _grid_rows(grid: dict, seeds: list[int]) -> tuple[list[dict], list[int]]:
  """Run r: grid point r // S (Cartesian product, first field slowest), seed r % S."""
  names = list(grid)
  points = list(itertools.product(*(grid[n] for n in names))) or [()]
  rows = [dict(zip(names, point)) for point in points for _ in seeds]
  return rows, [seed for _ in points for seed in seeds]


def _columns(base: HParams, grid: dict, rows: list[dict]) -> HParams:
  """float64 [B, ...] columns: the grid's values per run, `base` broadcast elsewhere."""
  columns = {}
  for field in HParams._fields:
    if field in grid:
      try:
        columns[field] = np.asarray([row[field] for row in rows], dtype=np.float64)
      except (TypeError, ValueError) as e:
        raise ValueError(f"hyperparameter {field!r}: grid values must be numbers of one shape ({e})") from e
    else:
      value = np.asarray(getattr(base, field), dtype=np.float64)
      columns[field] = np.broadcast_to(value, (len(rows),) + value.shape)
  return HParams(**columns)


def make_sweep(base: HParams, seeds: Iterable[int], grid: Mapping[str, Sequence[float]] | None = None, *,
               spec=None, learner=None) -> Sweep:
  """The Cartesian product of `grid` values × seeds, on top of `base`.

  Args:
    base: HParams for every field not in `grid` (scalars; bandwidths may be vectors).
    seeds: run seeds, integers in [0, 2**32); each grid point runs with each seed.
    grid: field name -> list of distinct values, e.g. ``{"eta": [1e-3, 1e-2], "tol": [0.025]}``.
    spec: the environment's `EnvSpec`, if known: bandwidth lengths are checked against
      it (`check_hparams_shapes`).
    learner: the `Learner` the sweep is for, if known: a grid over a field it does not
      read (`Learner.hparam_fields`, `learners.base.check_swept_fields`) is refused, and
      with `spec` too, a learner built for another environment (`train.check_bound_spec`).

  Raises:
    ValueError: unknown field, a field `learner` does not read, empty list, duplicate
      values, a seed outside uint32, a shape that does not fit, or any value out of range
      in float64 or in the run's dtype (before tracing).
  """
  grid = dict(grid or {})
  for name, values in grid.items():
    if name not in HParams._fields:
      raise ValueError(f"unknown hyperparameter {name!r}; known: {', '.join(HParams._fields)}")
    if len(values) == 0:
      raise ValueError(f"hyperparameter {name!r} has an empty list of values")
  if learner is not None:
    check_swept_fields(learner, grid)
    if spec is not None:
      from dpp_jax.train import check_bound_spec

      check_bound_spec(learner, spec)
  seeds = check_seeds(seeds)
  if not isinstance(base, HParams):
    raise TypeError(f"base must be dpp_jax.HParams, got {type(base).__name__}")
  validate_hparams(base)
  _check_scalar_shapes(base, "base")
  rows, run_seeds = _grid_rows(grid, seeds)
  hp_np = _columns(base, grid, rows)
  validate_hparams(hp_np)
  dtype = run_dtype()
  for name in grid:
    values = np.asarray(grid[name], np.float64)
    if values.ndim > (1 if name.endswith("bandwidth") else 0) + 1:
      raise ValueError(f"hyperparameter {name!r}: grid values have shape {list(values.shape[1:])}: allowed scalars"
                       + (" or 1-D vectors" if name.endswith("bandwidth") else ""))
    _check_distinct(name, values, dtype)
  _check_scalar_shapes(HParams(*(v[0] for v in hp_np)), "the grid")
  if spec is not None:
    check_hparams_shapes(hp_np, spec, batch_shape=(len(rows),))
  hparams = HParams(*(jnp.asarray(v, dtype) for v in hp_np))
  keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(run_seeds, jnp.uint32))
  return Sweep(keys=keys, hparams=hparams, seeds=np.asarray(run_seeds), grid=rows, host_hparams=hp_np)


def run_sweep(train, sweep: Sweep, *, shard: bool = False, devices=None, check_memory: bool = True,
              memory_limit: int | None = None):
  """`jax.jit(jax.vmap(train))` over the sweep's runs. Returns (states, metrics [B, T]).

  With ``shard=True`` (or a list of `devices`), the batch axis is split over the devices
  (default: all of them) by `dpp_jax.sharding.run_sharded_sweep`; the results are the same.
  The sweep was validated by `make_sweep` (values, seeds, and shapes when it had the
  env's spec). For a `train` of `make_train`, before anything compiles: every leaf of
  the hyperparameters needs the sweep's leading [B] and a shape that fits the environment
  (`check_hparams_shapes`), and the B runs' estimated memory must fit
  (`resources.check_learner_run_fits`, per device when sharded; ``check_memory=False``
  skips it, ``memory_limit`` sets the bytes available, as in `make_trainer`).
  """
  if not isinstance(sweep, Sweep):
    raise TypeError(f"sweep must be a dpp_jax.Sweep (make_sweep's), got {type(sweep).__name__}")
  _check_sweep_for(train, sweep, shard or devices is not None, devices, check_memory, memory_limit)
  if shard or devices is not None:
    return run_sharded_sweep(train, sweep, devices)
  return jax.jit(jax.vmap(train))(sweep.keys, sweep.hparams)


def _check_sweep_for(train, sweep: Sweep, sharded: bool, devices, check_memory: bool, memory_limit) -> None:
  """`run_sweep`'s checks of a `make_train` train (a train built otherwise is not checked)."""
  from dpp_jax.train import loop_of

  loop = loop_of(train)
  if loop is None:
    return
  check_hparams_shapes(sweep.hparams, loop.env.spec, batch_shape=(sweep.size,))
  if not check_memory:
    return
  from dpp_jax.resources import check_learner_run_fits

  runs = sweep.size
  used = list(devices) if devices is not None else jax.devices()
  if sharded and used[0].platform != "cpu":  # CPU devices of one process share the host's memory
    runs = -(-runs // len(used))
  check_learner_run_fits(loop.env.spec, loop.learner, loop.config, runs=runs, buffer_capacity=loop.buffer_capacity,
                         available=memory_limit,
                         hint="lower T, I, J, the learner's sizes or the sweep's runs, or pass "
                              "run_sweep(..., check_memory=False) to skip this check")


def timed_sweep(train, sweep: Sweep, *, on_compiled: Callable[[float], None] | None = None):
  """`run_sweep` with compilation and the run timed apart (benchmarks and studies).

  Args:
    on_compiled: called with the compile seconds before the run starts (a progress line).

  Returns:
    (states, metrics [B, T] on the host, {"compile_s": ..., "run_s": ...}).
  """
  fn = jax.jit(jax.vmap(train))
  start = time.perf_counter()
  compiled = fn.lower(sweep.keys, sweep.hparams).compile()
  compile_s = time.perf_counter() - start
  if on_compiled is not None:
    on_compiled(compile_s)
  start = time.perf_counter()
  states, metrics = jax.block_until_ready(compiled(sweep.keys, sweep.hparams))
  run_s = time.perf_counter() - start
  return states, jax.device_get(metrics), dict(compile_s=compile_s, run_s=run_s)


def compile_chunked(train, sweep: Sweep, chunk: int):
  """`jax.jit(jax.vmap(train))` compiled once for `chunk` runs of `sweep`, to run its runs
  `chunk` at a time (bounded memory: one repetition at a time with ``chunk=1``).

  Returns:
    (run, compile seconds): ``run(i)`` calls the program on runs i .. i + chunk − 1 and
    returns (states, metrics [chunk, T] as NumPy, seconds of the call).
  """
  fn = jax.jit(jax.vmap(train))
  part = lambda tree, i: jax.tree.map(lambda x: x[i:i + chunk], tree)  # noqa: E731
  start = time.perf_counter()
  compiled = fn.lower(part(sweep.keys, 0), part(sweep.hparams, 0)).compile()
  compile_s = time.perf_counter() - start

  def run(i: int):
    start = time.perf_counter()
    states, metrics = jax.block_until_ready(compiled(part(sweep.keys, i), part(sweep.hparams, i)))
    seconds = time.perf_counter() - start
    return states, {k: np.asarray(v) for k, v in metrics.items()}, seconds

  return run, compile_s


class SweepPlan(NamedTuple):
  """How `planned_sweep` split a sweep so that each call fits the device's memory."""

  runs: int  # the sweep's B
  chunk: int  # runs per call (the last call is padded with copies of the last run)
  calls: int
  bytes_per_call: int | None  # XLA's peak estimate (argument + output + temp) of one call
  available: int | None  # bytes free where it runs (`resources.available_bytes`)
  where: str
  compiles: int  # programs compiled to find `chunk` (1 when the whole sweep fits)

  @property
  def bytes_per_run(self) -> float | None:
    return None if self.bytes_per_call is None else self.bytes_per_call / self.chunk


def _rows(tree, start: int, size: int, total: int):
  """Rows start .. start + size − 1 of a batched pytree, indices past the end clamped to
  the last row (padding a final chunk with copies of the last run)."""
  index = np.minimum(np.arange(start, start + size), total - 1)
  return jax.tree.map(lambda x: x[index], tree)


def planned_sweep(train, sweep: Sweep, *, available: int | None = None, where: str | None = None,
                  headroom: float = 0.9, keep_runs: int | None = None,
                  report: Callable[[str], None] | None = None):
  """`timed_sweep`, split into calls of `chunk` runs when the whole batch would not fit.

  The program is compiled for all B runs first and XLA's memory analysis read
  (`resources.compiled_memory_bytes`, before anything is allocated). If its peak estimate
  exceeds ``headroom × available``, the chunk shrinks in proportion (memory is nearly
  linear in the batch, the rest is fixed) and is compiled again, until it fits; the
  chunk's one program then runs ceil(B / chunk) times. Padding the last call with copies
  of the last run keeps one shape, and copies change nothing that depends on the batch
  (the capacity bucket is the batch's largest dictionary). Results equal `run_sweep`'s to
  float rounding (XLA may vectorise a reduction differently at another batch size; a
  chaotic learning run can then diverge from it, docs/results/chapter5.md "The same cell in two
  programs").

  Args:
    available, where: bytes free and where (default: `resources.available_bytes()`).
    headroom: the share of `available` one call may plan to use (XLA's estimate is a
      lower bound of what the allocator needs).
    keep_runs: keep the final states of the first `keep_runs` runs only (None: all), so a
      study of 100 big states does not copy them all to the host.
    report: called with one line per compile (the plan as it is found).

  Returns:
    (states of the kept runs on the host, metrics [B, T] on the host,
    {"compile_s", "run_s", "plan": SweepPlan}).

  Raises:
    ValueError: one run alone does not fit (before anything runs).
  """
  if not 0.0 < headroom <= 1.0:
    raise ValueError(f"headroom must be in (0, 1], got {headroom}")
  if available is not None and available <= 0:
    raise ValueError(f"available must be a positive number of bytes, got {available}")
  if available is None:
    from dpp_jax.resources import available_bytes

    available, found = available_bytes()
    where = where or found
  compiled, plan, compile_s = _compile_to_fit(train, sweep, available, where or "", headroom, report)
  total, chunk = plan.runs, plan.chunk
  keep = total if keep_runs is None else max(0, min(int(keep_runs), total))
  kept, parts, run_s = [], [], 0.0
  for first in range(0, total, chunk):
    start = time.perf_counter()
    states, metrics = jax.block_until_ready(compiled(_rows(sweep.keys, first, chunk, total),
                                                     _rows(sweep.hparams, first, chunk, total)))
    run_s += time.perf_counter() - start
    real = min(chunk, total - first)
    parts.append({k: np.asarray(v)[:real] for k, v in metrics.items()})
    if first < keep:
      kept.append(jax.device_get(jax.tree.map(lambda x: x[:min(real, keep - first)], states)))
    del states
  metrics = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
  states = jax.tree.map(lambda *xs: np.concatenate(xs), *kept) if kept else None
  return states, metrics, dict(compile_s=compile_s, run_s=run_s, plan=plan)


def _compile_to_fit(train, sweep: Sweep, available: int | None, where: str, headroom: float, report):
  """(compiled program, `SweepPlan`, compile seconds): `planned_sweep`'s search for the
  largest chunk whose program XLA estimates within ``headroom × available``."""
  from dpp_jax.resources import compiled_memory_bytes

  fn, total, chunk, compiles, compile_s = jax.jit(jax.vmap(train)), sweep.size, sweep.size, 0, 0.0
  budget = None if available is None else headroom * available
  while True:
    start = time.perf_counter()
    compiled = fn.lower(_rows(sweep.keys, 0, chunk, total), _rows(sweep.hparams, 0, chunk, total)).compile()
    compile_s += time.perf_counter() - start
    compiles += 1
    peak = compiled_memory_bytes(compiled).get("peak_estimate")
    if report is not None:
      report(f"compiled for {chunk} runs in {time.perf_counter() - start:.1f}s: XLA's estimate "
             f"{'unknown' if peak is None else f'{peak / 2**30:.3g} GiB'}"
             + ("" if budget is None else f" of {budget / 2**30:.3g} GiB planned ({where})"))
    if budget is None or peak is None or peak <= budget:
      break
    if chunk == 1:
      raise ValueError(f"one run needs {peak / 2**30:.3g} GiB by XLA's estimate, more than {headroom:g} × "
                       f"{available / 2**30:.3g} GiB of {where or 'memory'}: lower the capacity, T, I or J")
    chunk = max(1, min(chunk - 1, int(chunk * budget / peak)))
  plan = SweepPlan(runs=total, chunk=chunk, calls=-(-total // chunk), bytes_per_call=peak, available=available,
                   where=where, compiles=compiles)
  return compiled, plan, compile_s


def select_run(tree, index: int):
  """The `index`-th run of a batched pytree (sweep states, metrics or hparams)."""
  return jax.tree.map(lambda x: x[index], tree)


class Program(NamedTuple):
  """An ahead-of-time compiled program and its cost in seconds (`compile_programs`)."""

  executable: Any
  lower_s: float  # tracing + lowering (Python: holds the GIL)
  xla_s: float  # XLA compilation (releases the GIL)

  @property
  def compile_s(self) -> float:
    return self.lower_s + self.xla_s


def compile_programs(lowerings: Mapping[str, Callable[[], Any]], report: Callable[[str], None] | None = None) -> dict:
  """name -> `Program` for name -> (a function returning a `jax.stages.Lowered`).

  One after the other (compiling on a second thread while the next one lowers gained
  nothing: tracing then ran twice as slow). Nothing runs until all are built. `report`
  gets one line per program with its seconds (None: silent).
  """
  programs = {}
  for name, lower in lowerings.items():
    start = time.perf_counter()
    lowered = lower()
    lower_s = time.perf_counter() - start
    start = time.perf_counter()
    executable = lowered.compile()
    xla_s = time.perf_counter() - start
    programs[name] = Program(executable, lower_s, xla_s)
    if report is not None:
      report(f"[{name}] traced + lowered in {lower_s:.1f} s, XLA compiled in {xla_s:.1f} s")
  return programs


def parse_grid(entries: Sequence[str]) -> list[dict]:
  """The configurations of grid entries ``name=v1,v2,...`` (an HParams field) or
  ``name1,name2=v1,v2,...`` (fields tied to the same value): a list of {field: value},
  the product of the entries (``[{}]`` for none).

  Raises:
    ValueError: a malformed entry, an unknown field, values that are not numbers.
  """
  axes = []
  for entry in entries:
    names, sep, values = entry.partition("=")
    names = [n.strip() for n in names.split(",") if n.strip()]
    if not sep or not names:
      raise ValueError(f"--grid {entry!r}: expected name=v1,v2 or name1,name2=v1,v2")
    unknown = [n for n in names if n not in HParams._fields]
    if unknown:
      raise ValueError(f"--grid {entry!r}: unknown hyperparameter {unknown[0]!r}; known: {', '.join(HParams._fields)}")
    try:
      points = [float(v) for v in values.split(",") if v.strip()]
    except ValueError:
      raise ValueError(f"--grid {entry!r}: values must be numbers") from None
    if not points:
      raise ValueError(f"--grid {entry!r}: no values")
    axes.append([{n: v for n in names} for v in points])
  return [dict(kv for part in combo for kv in part.items()) for combo in itertools.product(*axes)] or [{}]


def config_sweep(base: HParams, configs: Sequence[Mapping[str, float]], seeds: Sequence[int]) -> Sweep:
  """One flat `Sweep` over configs × seeds (config-major: run r has config r // S and
  seed r % S), each config replacing fields of `base`; validates every value first."""
  parts = [make_sweep(base._replace(**cfg), seeds) for cfg in configs]
  cat = lambda *xs: np.concatenate([np.asarray(x) for x in xs])  # noqa: E731
  return Sweep(keys=jnp.concatenate([p.keys for p in parts]),
               hparams=jax.tree.map(lambda *xs: jnp.concatenate(xs), *[p.hparams for p in parts]),
               seeds=cat(*[p.seeds for p in parts]),
               grid=[cfg for cfg in configs for _ in seeds],
               host_hparams=jax.tree.map(cat, *[p.host_hparams for p in parts]))


def split_by_grid(metrics, sweep: Sweep, grid: Mapping[str, Sequence[float]] | None):
  """The runs of each value of a one-field `grid`: [(label suffix, {name: value}, metrics
  of that value's runs)]; one item with every run (and an empty suffix) without a grid."""
  if not grid:
    return [("", {}, metrics)]
  (name, values), = grid.items()
  field = np.asarray(getattr(sweep.host_hparams, name))
  out = []
  for value in values:
    index = np.flatnonzero(np.isclose(field, value))
    out.append((f" {name}={value:g}", {name: value}, jax.tree.map(lambda x: np.asarray(x)[index], metrics)))
  return out
