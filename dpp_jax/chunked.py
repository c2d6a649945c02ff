"""The chunked driver: a learning run continued in compiled chunks, saved after each.

`train_with_checkpoints(trainer, state, hparams, total, chunk, checkpointer, callback)`
runs `trainer.run` (the loop of `dpp_jax.train`) `chunk` iterations at a time as one
compiled program (vmapped over a sweep's runs), then on the host saves the state and all
metrics so far with a `dpp_jax.checkpoint.Checkpointer` and calls a progress callback
(`dpp_jax.progress`). It stops before saving a chunk whose learner weights are non-finite
or (``on_nan="stop"``) whose metrics raised ``nan``. Nothing here runs inside jit.
"""

from __future__ import annotations

import functools
import time
from typing import Any, Callable, Mapping, NamedTuple

import jax
import numpy as np

from dpp_jax.checkpoint import Checkpointer, NonFiniteError, nonfinite_runs, state_step
from dpp_jax.checkpoint.store import batch_size
from dpp_jax.hparams import HParams, check_positive_int, raise_if_invalid
from dpp_jax.train import Trainer, TrainState, check_state


class ProgressInfo(NamedTuple):
  """What a progress callback sees between chunks.

  Attributes:
    iteration: iterations done.
    total: iterations the run is going to.
    start: iterations done when this call started (a resumed run's step).
    elapsed: wall-clock seconds of the run so far (a resumed run's earlier time included).
    chunk_metrics: name -> NumPy [n] (or [B, n]) metrics of the chunk just run.
    metrics: name -> NumPy [iteration] (or [B, iteration]) metrics of all iterations.
    saved_step: the newest step on disk after this chunk (None without a checkpointer).
    state: the TrainState after the chunk.
  """

  iteration: int
  total: int
  start: int
  elapsed: float
  chunk_metrics: dict
  metrics: dict
  saved_step: int | None
  state: TrainState


class RunResult(NamedTuple):
  """What `train_with_checkpoints` returns (metrics and seconds cover every iteration)."""

  state: TrainState
  metrics: dict
  seconds: np.ndarray
  saved_step: int | None


@functools.lru_cache(maxsize=32)
def _compiled_chunk(run: Callable, num_iterations: int, batched: bool, donate: bool):
  """One jitted program running `num_iterations` iterations (vmapped over runs if batched)."""
  fn = lambda s, h: run(s, h, num_iterations)  # noqa: E731
  if batched:
    fn = jax.vmap(fn)
  return jax.jit(fn, donate_argnums=(0,) if donate else ())


def _concat(metrics: dict | None, chunk: dict, axis: int) -> dict:
  if not metrics:
    return dict(chunk)
  if set(metrics) != set(chunk):
    raise ValueError(f"metric names changed between chunks: {sorted(metrics)} vs {sorted(chunk)}")
  return {k: np.concatenate([metrics[k], chunk[k]], axis=axis) for k in chunk}


def _first_nan(chunk: dict, start: int, batched: bool):
  """(runs, first iteration) where the chunk's `nan` flag is up, or ([], None)."""
  if "nan" not in chunk:
    return [], None
  flag = np.asarray(chunk["nan"], bool)
  flag = flag.reshape(flag.shape[0], -1) if batched else flag.reshape(1, -1)
  runs = [int(r) for r in np.flatnonzero(flag.any(axis=1))]
  if not runs:
    return [], None
  return runs, start + int(np.flatnonzero(flag.any(axis=0))[0])


# Over 60 lines only by its docstring (the public reference of the driver); the code is ~25.
def train_with_checkpoints(
  trainer: Trainer,
  state: TrainState,
  hparams: HParams,
  total_iterations: int,
  chunk: int,
  checkpointer: Checkpointer | None = None,
  callback: Callable[[ProgressInfo], Any] | None = None,
  *,
  meta: Mapping | None = None,
  metrics: Mapping | None = None,
  seconds=None,
  on_nan: str = "stop",
  donate: bool = False,
) -> RunResult:
  """Runs a (possibly vmapped) state on to `total_iterations` in chunks, saving each.

  Every chunk of `chunk` iterations is the same compiled program (`trainer.run` jitted
  with the static length `chunk`, vmapped when the state has a [B] axis); a shorter final
  chunk, if `total_iterations - start` is not a multiple, compiles once more. After each
  chunk the state and all metrics so far are saved as step = iterations done, then
  `callback(ProgressInfo)` is called. On the CPU, chunks of any sizes give bit for bit the
  arrays of one `trainer.run(state, hparams, total)` from the same state, and so does a
  run restored from a checkpoint and continued (`jax.jit(trainer.train)`, which compiles
  `init` into the same program, can differ from both in the last bits of some floats).

  Args:
    trainer: `make_trainer(...)`.
    state: the state to continue: `trainer.init(...)` (vmapped for a sweep) or a
      `Restored.state`.
    hparams: the run's HParams (with [B]-leading leaves for a sweep).
    total_iterations: iterations to reach (counted from 0, not from `state`).
    chunk: iterations per compiled chunk and per save.
    checkpointer: where to save (None: no saving, e.g. for progress alone).
    callback: called with a `ProgressInfo` after every chunk (after its save).
    meta: `run_meta(...)`, required with a checkpointer.
    metrics, seconds: the metrics and per-iteration seconds of the iterations already
      done (`Restored.metrics`, `Restored.seconds`), so saves and the result cover all.
    on_nan: ``"stop"`` (default): a chunk whose metrics raise `nan` in any run is not
      saved and `NonFiniteError` is raised (the newest checkpoint is the last good one;
      the error carries the state and metrics). ``"continue"``: keep going and keep
      saving; the learners keep their last finite weights when a fit goes non-finite and
      the saved metrics carry the flag. Either way a state whose learner weights are
      non-finite is never saved (`NonFiniteError`).
    donate: donate the state's buffers to each chunk (saves memory; earlier states
      handed to the callback become invalid).

  Raises:
    ValueError: metrics carry a nonzero ``invalid_hparams`` mask (`hparams_violations`
      inside the run): raised after the first such chunk, before it is saved.
    NonFiniteError: as `on_nan` says.
    CheckpointDiskFullError, CheckpointLockedError: from `Checkpointer.save` (the disk
      filled up; the directory was removed or replaced): the steps saved before stand.

  Returns:
    RunResult(state, metrics [total] (or [B, total]), seconds [total], saved_step).
  """
  chunk, total, start, batched = _check_run_args(trainer, state, total_iterations, chunk, checkpointer, meta, on_nan)
  check_state(trainer, state, hparams)  # a state of B runs needs hyperparameters of B runs, one line
  axis = 1 if batched else 0
  history, times = _prior_history(metrics, seconds, start, axis, need_metrics=checkpointer is not None)
  offset = times[-1] if times and np.isfinite(times[-1]) else 0.0
  saved_step = checkpointer.latest_step() if checkpointer is not None else None
  clock = time.perf_counter()
  done = start
  while done < total:
    n = min(chunk, total - done)
    state, chunk_metrics = _run_chunk(trainer, state, hparams, n, batched, donate)
    elapsed = offset + time.perf_counter() - clock
    history = _concat(history, chunk_metrics, axis)
    times += [elapsed] * n
    _raise_if_nonfinite(state, chunk_metrics, done, n, batched=batched, on_nan=on_nan, saved_step=saved_step,
                        history=history, times=times)
    done += n
    if checkpointer is not None:
      checkpointer.save(done, state, history, meta, seconds=times)
      saved_step = done
    if callback is not None:
      callback(ProgressInfo(iteration=done, total=total, start=start, elapsed=elapsed, chunk_metrics=chunk_metrics,
                            metrics=history, saved_step=saved_step, state=state))
  return RunResult(state=state, metrics=history, seconds=np.asarray(times, np.float64), saved_step=saved_step)


def _check_run_args(trainer, state, total_iterations, chunk, checkpointer, meta, on_nan) -> tuple[int, int, int, bool]:
  """`train_with_checkpoints`' arguments checked: (chunk, total, start, batched)."""
  if on_nan not in ("stop", "continue"):
    raise ValueError(f"on_nan must be 'stop' or 'continue', got {on_nan!r}")
  chunk = check_positive_int("chunk", chunk)
  total = check_positive_int("total_iterations", total_iterations)
  if checkpointer is not None and meta is None:
    raise ValueError("meta is required with a checkpointer (build it with run_meta(env, learner, config, hparams))")
  batched = batch_size(state) is not None
  start = state_step(state)
  if start > total:
    raise ValueError(f"the state has done {start} iterations, past total_iterations={total}")
  if total > trainer.config.iterations:
    raise ValueError(f"total_iterations={total} exceeds the trainer's TrainConfig.iterations="
                     f"{trainer.config.iterations}, which sizes the sample buffer")
  return chunk, total, start, batched


def _prior_history(metrics, seconds, start: int, axis: int, *, need_metrics: bool) -> tuple[dict, list]:
  """The metrics and per-iteration seconds of the `start` iterations already done, checked."""
  history = {k: np.asarray(v) for k, v in (metrics or {}).items()}
  for k, v in history.items():
    if v.ndim <= axis or v.shape[axis] != start:
      raise ValueError(f"metrics[{k!r}] covers {v.shape[axis] if v.ndim > axis else 0} iterations, the state {start}")
  if start > 0 and not history and need_metrics:
    raise ValueError(f"the state has done {start} iterations: pass their metrics (Restored.metrics) so saves cover all")
  times = [float(s) for s in np.asarray(seconds if seconds is not None else [np.nan] * start, np.float64).reshape(-1)]
  if len(times) != start:
    raise ValueError(f"seconds has {len(times)} entries, the state has done {start} iterations")
  return history, times


def _run_chunk(trainer: Trainer, state: TrainState, hparams: HParams, n: int, batched: bool, donate: bool):
  """`n` iterations as one compiled program: (state, NumPy metrics); raises on the
  `invalid_hparams` mask (the loop's traced `hparams_violations` check)."""
  state, out = _compiled_chunk(trainer.run, n, batched, donate)(state, hparams)
  chunk_metrics = {k: np.asarray(v) for k, v in jax.device_get(out).items()}
  if "invalid_hparams" in chunk_metrics:
    raise_if_invalid(chunk_metrics)
  return state, chunk_metrics


def _raise_if_nonfinite(state, chunk_metrics, done: int, n: int, *, batched, on_nan, saved_step, history, times):
  """NonFiniteError if the learner weights are non-finite, or (on_nan="stop") the chunk of
  iterations done..done+n-1 raised the `nan` flag; the error carries the run so far."""
  runs, first = _first_nan(chunk_metrics, done, batched)
  bad_weights = nonfinite_runs(state)
  if bad_weights or (runs and on_nan == "stop"):
    what = (f"NaN/Inf in the learner weights of run(s) {bad_weights}" if bad_weights
            else f"the nan flag rose in run(s) {runs} at iteration {first}")
    raise NonFiniteError(
      f"stopped after iteration {done + n}: {what}; not saved, the newest checkpoint is step {saved_step}",
      runs=bad_weights or runs, iteration=first, last_saved_step=saved_step,
      state=state, metrics=history, seconds=np.asarray(times))

