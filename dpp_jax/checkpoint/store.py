"""`Checkpointer`: a learning run's steps in one orbax `CheckpointManager` directory.

Step N holds the run after N iterations (N = `TrainState.iteration`):

  DIR/N/state      the TrainState arrays (a sweep's keep their leading [B] axis)
  DIR/N/history    the stacked per-iteration metrics so far, name -> [N] (or [B, N])
  DIR/N/meta       JSON: what must agree to resume (`manifest.run_meta`)
  DIR/N/manifest   JSON: format, shapes, dtypes and CRC-32s (`manifest.build_manifest`)
  DIR/.lock        the writer's name; the writer's lock is on DIR itself (`lock`: on this
                   file where a filesystem cannot lock a directory)
  DIR/.trash       old steps on their way out (orbax's `todelete_subdir`)
  DIR/.corrupt     damaged steps moved aside by ``restore(..., fallback=True)``

orbax (0.12, through its public API only) writes a step into a temporary directory,
renames it into place when complete, and lists finished steps only. This module adds what
orbax does not give (docs/guide/checkpoints.md states each guarantee and its test): the CRC-32s
checked on every restore (a damaged step raises `CheckpointCorruptError`; ``fallback=True``
moves it to DIR/.corrupt and tries the next older one); the meta comparison before any
array is read (`CheckpointMismatchError` names each differing field; only
`train_config.iterations` may change, padding or cutting the sample buffer); the refusal
of other formats (`CheckpointFormatError`); the writer lock, verified before each save;
the synchronous removal of a killed save's temporaries when a writer opens the directory;
old steps renamed into DIR/.trash and deleted only after the new step is in place; a full
disk reported as such with the partial step removed (`CheckpointDiskFullError`); and the
refusal to save non-finite learner weights (`NonFiniteError`).
"""

from __future__ import annotations

import errno
import gc
import logging
import os
import shutil
import sys
import threading
import time
import warnings
from typing import Any, Mapping, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import dpp_jax.checkpoint.manifest as mf
from dpp_jax.checkpoint.errors import (
  CheckpointCorruptError,
  CheckpointDiskFullError,
  CheckpointError,
  CheckpointMismatchError,
  NonFiniteError,
)
from dpp_jax.checkpoint.lock import DirectoryLock
from dpp_jax.hparams import HParams
from dpp_jax.train import Trainer, TrainState

_TRASH = ".trash"
_CORRUPT = ".corrupt"
_VALID_PATH = "state.buffer.valid"  # Buffer.valid, the quarantine mask (dpp_jax.buffer)
_DISK_FULL = (errno.ENOSPC, errno.EDQUOT)
_DISK_FULL_TEXT = ("No space left on device", "Disk quota exceeded")


class Restored(NamedTuple):
  """What `Checkpointer.restore` returns.

  Attributes:
    state: the TrainState, shaped like the target (a sweep's with its [B] axis).
    metrics: name -> NumPy [step] (or [B, step]) metrics of the iterations done.
    step: iterations done.
    meta: the saved meta (JSON).
    seconds: [step] wall-clock seconds at the end of each iteration, as saved.
    skipped: (step, reason) of newer steps passed over by ``fallback=True``.
  """

  state: TrainState
  metrics: dict
  step: int
  meta: dict
  seconds: np.ndarray
  skipped: tuple


# ----------------------------------------------------------------------------- states


def batch_size(state: TrainState) -> int | None:
  """B for a vmapped state ([B] iteration counters), None for a single run."""
  shape = np.shape(state.iteration)
  if len(shape) == 0:
    return None
  if len(shape) == 1:
    return int(shape[0])
  raise ValueError(f"state.iteration must be [] or [B], got shape {tuple(shape)}")


def state_step(state: TrainState) -> int:
  """Iterations done by a (possibly vmapped) state; every run of a sweep must agree."""
  it = np.asarray(jax.device_get(state.iteration)).reshape(-1)
  if it.size == 0 or np.any(it != it[0]):
    raise ValueError(f"the runs of the batch are at different iterations: {it.tolist()}")
  return int(it[0])


@jax.jit
def _finite_per_run(learner_state, iteration):
  """[B] (or [1]) bool: every inexact leaf of the run's learner state is finite."""
  batch = iteration.shape[0] if iteration.ndim else 1
  ok = jnp.ones((batch,), bool)
  for x in jax.tree.leaves(learner_state):
    if jnp.issubdtype(x.dtype, jnp.inexact) and not mf.is_key(x):
      ok = ok & jnp.all(jnp.isfinite(x).reshape(batch, -1), axis=1)
  return ok


def nonfinite_runs(state: TrainState) -> list[int]:
  """Runs whose learner weights hold a NaN or Inf (the buffer may: rewards are data)."""
  ok = np.asarray(jax.device_get(_finite_per_run(state.learner_state, jnp.asarray(state.iteration))))
  return [int(i) for i in np.flatnonzero(~ok)]


def _abstract(x):
  if isinstance(x, jax.ShapeDtypeStruct):
    return x
  return jax.ShapeDtypeStruct(np.shape(x), x.dtype, sharding=getattr(x, "sharding", None))


def abstract_state(trainer: Trainer, key, hparams: HParams, *, batched: bool = False):
  """The restore target: `jax.eval_shape(trainer.init)` (vmapped when `batched`).

  Args:
    key: a PRNG key, or [B] keys when `batched` (e.g. `Sweep.keys`).
    hparams: HParams (with [B]-leading leaves when `batched`).
  """
  init = jax.vmap(trainer.init) if batched else trainer.init
  return jax.eval_shape(init, key, hparams)


def _resize_rows(x: np.ndarray, rows: int, axis: int) -> np.ndarray:
  have = x.shape[axis]
  if rows >= have:
    pad = [(0, 0)] * x.ndim
    pad[axis] = (0, rows - have)
    return np.pad(x, pad)
  return np.take(x, np.arange(rows), axis=axis)


def _place(host: np.ndarray, restored, target, changed: bool):
  """The restored array placed like a fresh `init` would place it.

  A target without a sharding, or on the default device alone, gets an uncommitted array
  (as `init` makes), so the run continues with the very program it was compiled into;
  other shardings keep orbax's placement (or get the target's, after a resize).
  """
  sharding = getattr(target, "sharding", None)
  single = sharding is None or (isinstance(sharding, jax.sharding.SingleDeviceSharding)
                                and sharding.device_set == {jax.devices()[0]})
  if not single and not changed:
    return restored
  array = jnp.asarray(host) if single else jax.device_put(host, sharding)
  return jax.random.wrap_key_data(array, impl=jax.random.key_impl(restored)) if mf.is_key(restored) else array


def _host_metrics(metrics: Mapping, step: int, batch: int | None) -> dict:
  """name -> NumPy metrics, each checked to cover `step` iterations ([step] or [B, step])."""
  history = {str(k): np.asarray(jax.device_get(v)) for k, v in dict(metrics).items()}
  axis = 0 if batch is None else 1
  for name, v in history.items():
    if v.ndim <= axis or v.shape[axis] != step or (batch is not None and v.shape[0] != batch):
      want = f"[{step}]" if batch is None else f"[{batch}, {step}]"
      raise ValueError(f"metrics[{name!r}] has shape {list(v.shape)}, expected {want}(+...) for step {step}")
  return history


def _seconds_list(seconds, step: int) -> list[float] | None:
  if seconds is None:
    return None
  out = [float(s) for s in np.asarray(seconds, np.float64).reshape(-1)]
  if len(out) != step:
    raise ValueError(f"seconds has {len(out)} entries, expected {step}")
  return out


def _runs(batch):
  return "a single run" if batch is None else f"a batch of {batch} runs"


def _entry(e):
  return f"{e['dtype']}{e['shape']} crc32={e.get('crc32')}"


def _first_line(e: BaseException) -> str:
  text = str(e).strip().splitlines()
  line = text[0] if text else ""
  return f"{type(e).__name__}: {line if len(line) <= 300 else line[:300] + '...'}"


def _disk_full(e: BaseException) -> str | None:
  """The reason, if `e` (or an exception it came from) is a full disk or quota: an OSError
  with ENOSPC/EDQUOT, or tensorstore's error text for them."""
  seen = set()
  while e is not None and id(e) not in seen:
    seen.add(id(e))
    if isinstance(e, OSError) and e.errno in _DISK_FULL:
      return os.strerror(e.errno)
    for text in _DISK_FULL_TEXT:
      if text in str(e):
        return text
    e = e.__cause__ or e.__context__
  return None


class _SaveNoise(logging.Filter):
  """What a failing orbax save prints besides raising, held back while it runs: orbax's
  ERROR log records (each writer thread logs the traceback of the exception `save` then
  raises), asyncio's "Future exception was never retrieved" for the other writes' futures,
  and the unraisable "Event loop is closed" errors of tensorstore writes that end after
  orbax closed its event loop. `release` passes on what is held; `drop` first
  forgets it, for a failure reported in one line instead (a full disk)."""

  def __init__(self):
    super().__init__()
    self.records, self.unraisable = [], []
    self._hook = sys.unraisablehook
    for logger in _NOISY_LOGGERS:
      logger.addFilter(self)
    sys.unraisablehook = self.unraisable.append

  def filter(self, record):
    if record.levelno >= logging.ERROR:
      self.records.append(record)
      return False
    return True

  def drop(self) -> None:
    self.records.clear()
    self.unraisable.clear()

  def release(self) -> None:
    for logger in _NOISY_LOGGERS:
      logger.removeFilter(self)
    if sys.unraisablehook == self.unraisable.append:
      sys.unraisablehook = self._hook
    for record in self.records:
      logging.getLogger(record.name).handle(record)
    for unraisable in self.unraisable:
      self._hook(unraisable)
    self.drop()


_NOISY_LOGGERS = (logging.getLogger("absl"), logging.getLogger("asyncio"))  # orbax logs through absl's logger


class _DiskFullEchoes(logging.Filter):
  """Drops asyncio's "exception was never retrieved" records of a full disk: a failed
  save's other writes leave tasks that are collected later, at the latest at exit, after
  `CheckpointDiskFullError` has said it in one line. Installed on the first full disk;
  records of any other exception pass."""

  def filter(self, record):
    exc = record.exc_info[1] if record.exc_info else None
    return exc is None or _disk_full(exc) is None


_ECHOES = _DiskFullEchoes()


def _check_folder(directory: str, name: str, purpose: str) -> None:
  """CheckpointError unless DIR/name is absent or a directory."""
  path = os.path.join(directory, name)
  if os.path.lexists(path) and not (os.path.isdir(path) and not os.path.islink(path)):
    raise CheckpointError(f"checkpoint directory {directory}: {path} is not a directory ({purpose}): "
                          "move it away")


# ----------------------------------------------------------------------------- Checkpointer


class Checkpointer:
  """Saves and restores learning runs in one directory (an orbax CheckpointManager).

  Example::

    ckpt = Checkpointer("runs/ckpt", max_to_keep=3)
    meta = run_meta(env, learner, config, hparams)
    ckpt.save(state_step(state), state, metrics, meta)
    restored = ckpt.restore(abstract_state(trainer, key, hparams), meta)

  Args:
    directory: the checkpoint directory (created if missing, unless ``read_only``).
    max_to_keep: keep the newest k steps (None keeps all).
    read_only: only list and restore: nothing in the directory is created, cleaned or
      deleted and no lock is taken, so a reader (a plotting or rendering script) never
      removes the unfinished step of a run that is still saving there; `save` raises.

  Raises:
    CheckpointLockedError: (writers) another process holds the directory's lock; checked
      before anything in the directory is touched.
    CheckpointError: (writers) ``DIR/.lock`` is a directory, or ``DIR/.trash`` or
      ``DIR/.corrupt`` is not one.
  """

  def __init__(self, directory, max_to_keep: int | None = 3, *, read_only: bool = False):
    import orbax.checkpoint as ocp

    if max_to_keep is not None and (isinstance(max_to_keep, bool) or not isinstance(max_to_keep, int) or max_to_keep < 1):
      raise ValueError(f"max_to_keep={max_to_keep!r} is out of range: allowed an integer >= 1 or None")
    self._ocp = ocp
    self._lock = None
    self._directory = os.path.abspath(os.fspath(directory))
    self.max_to_keep = max_to_keep
    self.read_only = bool(read_only)
    if self.read_only and not os.path.isdir(self._directory):
      raise FileNotFoundError(f"no checkpoint directory {self._directory}")
    self._name_format = ocp.path.step.standard_name_format()  # DIR/<step>, orbax's default
    options = ocp.CheckpointManagerOptions(
      preservation_policy=ocp.checkpoint_managers.LatestN(max_to_keep),
      enable_async_checkpointing=False,  # save() returns once the step is renamed into place
      todelete_subdir=_TRASH,  # old steps leave the listing by one rename
      step_name_format=self._name_format,
      create=not self.read_only,
      read_only=self.read_only,
    )
    if self.read_only:
      self._manager = ocp.CheckpointManager(self._directory, options=options)
      return
    if os.path.lexists(self._directory) and not os.path.isdir(self._directory):
      raise CheckpointError(f"checkpoint directory {self._directory} is a file, not a directory")
    try:
      os.makedirs(self._directory, exist_ok=True)
    except OSError as e:
      raise CheckpointError(f"checkpoint directory {self._directory} cannot be created: {e.strerror or e}") from e
    self._lock = DirectoryLock(self._directory, hint="wait for that run to finish, use another directory, or open "
                               "it with read_only=True to read")  # before anything is touched
    try:
      _check_folder(self._directory, _TRASH, "old steps are moved there before they are deleted")
      _check_folder(self._directory, _CORRUPT, "damaged steps are moved there")
      self._remove_temporaries()  # leftovers of a killed process (see the module docstring)
      self._empty_trash()
      self._manager = ocp.CheckpointManager(self._directory, options=options)
    except BaseException:
      self._release()
      raise

  @property
  def directory(self) -> str:
    return self._directory

  def all_steps(self) -> list[int]:
    """Finished steps on disk, oldest first."""
    self._manager.reload()
    return sorted(int(s) for s in self._manager.all_steps())

  def latest_step(self) -> int | None:
    steps = self.all_steps()
    return steps[-1] if steps else None

  def close(self) -> None:
    """Closes the manager and releases this Checkpointer's hold on the directory's lock."""
    try:
      manager = getattr(self, "_manager", None)
      if manager is not None:
        manager.close()
    finally:
      self._release()

  def _release(self) -> None:
    lock, self._lock = getattr(self, "_lock", None), None
    if lock is not None:
      lock.release()

  def __del__(self):
    try:
      self._release()
    except Exception:  # noqa: BLE001 -- interpreter shutdown; the kernel drops the lock anyway
      pass

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.close()

  def _remove_temporaries(self):
    """Deletes the steps whose save never finished (orbax's temporary directories)."""
    for tmp in self._ocp.path.step.all_temporary_paths(self._directory):
      shutil.rmtree(os.fspath(tmp.get()), ignore_errors=True)

  def _settle_failed_save(self, threads_before: set, timeout: float = 5.0) -> None:
    """Removes a failed save's temporaries once its writes have stopped. orbax raises at
    the first failing write while other writes (its threads, tensorstore's) are still in
    flight and may recreate files, so the removal repeats until nothing is left and the
    save's threads are done, three checks in a row (at most `timeout` seconds)."""
    deadline, quiet = time.monotonic() + timeout, 0
    while quiet < 3 and time.monotonic() < deadline:
      temporaries = list(self._ocp.path.step.all_temporary_paths(self._directory))
      self._remove_temporaries()
      busy = temporaries or any(t.is_alive() for t in set(threading.enumerate()) - threads_before)
      quiet = 0 if busy else quiet + 1
      time.sleep(0.05)
    gc.collect()  # the failed writes' futures go now, while their complaints are held back
    self._manager.reload()

  def _empty_trash(self):
    shutil.rmtree(os.path.join(self._directory, _TRASH), ignore_errors=True)

  def _step_dir(self, step: int) -> str:
    return os.fspath(self._ocp.path.step.build_step_path(self._directory, self._name_format, step))

  # --------------------------------------------------------------------------- save

  def save(self, step: int, state: TrainState, metrics: Mapping[str, Any], meta: Mapping, *, seconds=None) -> None:
    """Writes step `step` (= iterations done) and drops steps beyond `max_to_keep`.

    Args:
      state: the TrainState after `step` iterations (a sweep's with its [B] axis).
      metrics: name -> [step] (or [B, step]) metrics of all iterations so far.
      meta: `run_meta(...)`; restore compares against it.
      seconds: optional [step] wall-clock seconds at the end of each iteration.

    Raises:
      PermissionError: the checkpointer is ``read_only``.
      NonFiniteError: a run's learner weights hold NaN/Inf (nothing is written).
      ValueError: `step` disagrees with the state or the metrics, or is not after the
        newest step on disk.
      CheckpointLockedError: the directory was removed or replaced since it was locked.
      CheckpointDiskFullError: the disk (or quota) is full: the step is not written, its
        partial files are removed, the steps saved before are intact.
    """
    if self.read_only:
      raise PermissionError(f"this Checkpointer of {self._directory} is read_only: it does not save")
    if self._lock is None:
      raise CheckpointError(f"this Checkpointer of {self._directory} is closed: it does not save")
    step = int(step)
    batch = batch_size(state)
    self._check_new_step(step, state)
    history = _host_metrics(metrics, step, batch)
    seconds = _seconds_list(seconds, step)
    meta_json = mf.jsonable(dict(meta))
    manifest = mf.build_manifest(step, batch, jax.device_get(state), history, seconds, meta_json)
    self._lock.verify(f"saving step {step}")
    self._write(step, state, history, meta_json, manifest)

  def _check_new_step(self, step: int, state: TrainState) -> None:
    """Raises unless `state` has done `step` iterations, `step` is after the newest step on
    disk, and the learner weights are finite."""
    done = state_step(state)
    if done != step:
      raise ValueError(f"step={step} disagrees with the state, which has done {done} iterations")
    latest = self.latest_step()
    if latest is not None and step <= latest:
      raise ValueError(f"step={step} is not after the newest checkpoint {latest} in {self._directory}")
    bad = nonfinite_runs(state)
    if bad:
      raise NonFiniteError(
        f"not saving step {step}: NaN/Inf in the learner weights of run(s) {bad}; "
        f"the newest checkpoint stays step {latest}", runs=bad, last_saved_step=latest)

  def _write(self, step: int, state, history: dict, meta_json: dict, manifest: dict) -> None:
    """One orbax save of the four items (synchronous: the step is in place, and the steps
    past `max_to_keep` are in the trash, when it returns), then empties the trash. orbax
    deletes old steps only after the new one is in place, so a save that fails (a full
    disk) leaves them as they were."""
    ocp = self._ocp
    items = dict(
      state=ocp.args.StandardSave(state),
      meta=ocp.args.JsonSave(meta_json),
      manifest=ocp.args.JsonSave(manifest),
    )
    if history:
      items["history"] = ocp.args.StandardSave(history)
    threads, noise = set(threading.enumerate()), _SaveNoise()
    try:
      saved = self._manager.save(step, args=ocp.args.Composite(**items))
    except Exception as e:  # noqa: BLE001 -- orbax/tensorstore raise many types; only a full disk is translated
      reason = _disk_full(e)
      if reason is None:
        raise
      self._settle_failed_save(threads)  # the partial step removed: its space back, nothing half-written
      noise.drop()
      logging.getLogger("asyncio").addFilter(_ECHOES)  # once: a filter is added to a logger at most once
      latest = self.latest_step()
      raise CheckpointDiskFullError(
        f"the disk is full ({reason}): step {step} was not saved in checkpoint directory {self._directory}; "
        f"the newest checkpoint is still step {latest}, intact: free space, then resume from it",
        directory=self._directory, step=step, last_saved_step=latest) from e
    finally:
      noise.release()
    if not saved:
      raise RuntimeError(f"orbax declined to save step {step} in {self._directory}")
    self._empty_trash()

  # --------------------------------------------------------------------------- restore

  def _read_json(self, step: int, *names) -> list:
    ocp = self._ocp
    try:
      out = self._manager.restore(step, args=ocp.args.Composite(**{n: ocp.args.JsonRestore() for n in names}))
      values = [out[n] for n in names]
    except Exception as e:  # noqa: BLE001 -- orbax/tensorstore raise many types
      raise CheckpointCorruptError(f"checkpoint {self._step_dir(step)}: cannot read {'/'.join(names)}: {_first_line(e)}") from e
    for n, v in zip(names, values):
      if not isinstance(v, dict):
        raise CheckpointCorruptError(f"checkpoint {self._step_dir(step)}: {n} is not a JSON object")
    return values

  def _read_checked(self, step: int) -> tuple[dict, dict]:
    """(meta, manifest) of `step`, checked (`manifest.check_step`)."""
    meta, manifest = self._read_json(step, "meta", "manifest")
    mf.check_step(self._step_dir(step), step, meta, manifest)
    return meta, manifest

  def read_meta(self, step: int | None = None) -> dict:
    """The saved meta of `step` (default: the newest), checked against its manifest."""
    return self._read_checked(self._resolve(step))[0]

  def _resolve(self, step):
    steps = self.all_steps()
    if not steps:
      raise FileNotFoundError(f"no checkpoint in {self._directory}")
    if step is None:
      return steps[-1]
    if int(step) not in steps:
      raise FileNotFoundError(f"no step {step} in {self._directory}; steps on disk: {steps}")
    return int(step)

  def restore(self, target_state, meta: Mapping, step: int | None = None, *, fallback: bool = False) -> Restored:
    """Restores `step` (default: the newest) into the shapes of `target_state`.

    Args:
      target_state: `abstract_state(...)` (ShapeDtypeStructs, with shardings if wanted)
        or any TrainState of the right shapes.
      meta: the current `run_meta(...)`; it must equal the saved one (up to a change of
        `train_config.iterations` and of the learner's execution settings).
      step: a step to restore; None restores the newest.
      fallback: if the step cannot be read (incomplete or damaged), move it to
        ``DIR/.corrupt/``, warn, and try the next older one.

    Raises:
      FileNotFoundError: no checkpoint (or no such step) in the directory.
      CheckpointFormatError: the step is of another format (never falls back).
      CheckpointMismatchError: the saved meta or array shapes differ from the current
        ones (never falls back: an older step has the same configuration).
      CheckpointCorruptError: the step is damaged: an array, the manifest or the meta
        fails its CRC-32 or cannot be read (and `fallback` is off, or no step is good).
    """
    first = self._resolve(step)
    candidates = [s for s in reversed(self.all_steps()) if s <= first] if fallback else [first]
    current = mf.jsonable(dict(meta))
    skipped = []
    for s in candidates:
      try:
        saved_meta, manifest = self._read_checked(s)  # damage falls back, unlike a mismatch
        diffs = mf.meta_differences(saved_meta, current, step=s)
        if diffs:
          raise CheckpointMismatchError(
            f"checkpoint {self._step_dir(s)} was written with a different configuration:\n  "
            + "\n  ".join(diffs) + "\nrun with the same settings to resume, or use another checkpoint directory")
        state, history = self._restore_arrays(s, target_state, saved_meta, current, manifest)
      except CheckpointCorruptError as e:
        if not fallback:
          raise CheckpointCorruptError(f"{e}\n(restore(..., fallback=True) uses the newest good step instead)") from e
        skipped.append((s, str(e)))
        where = "left in place: read_only" if self.read_only else f"moved to {self._quarantine(s)}"
        warnings.warn(f"skipping damaged checkpoint step {s} ({where}): {e}", RuntimeWarning, stacklevel=2)
        continue
      seconds = manifest.get("seconds")
      seconds = np.asarray(seconds if seconds is not None else [np.nan] * s, np.float64)
      return Restored(state=state, metrics=history, step=s, meta=saved_meta, seconds=seconds, skipped=tuple(skipped))
    reasons = "\n  ".join(f"step {s}: {r}" for s, r in skipped)
    raise CheckpointCorruptError(f"no good checkpoint in {self._directory}:\n  {reasons}")

  def _quarantine(self, step: int) -> str:
    _check_folder(self._directory, _CORRUPT, "damaged steps are moved there")
    dest_dir = os.path.join(self._directory, _CORRUPT)
    os.makedirs(dest_dir, exist_ok=True)
    dest = os.path.join(dest_dir, f"{step}-{time.time_ns()}")
    os.replace(self._step_dir(step), dest)
    self._manager.reload()
    return dest

  def _restore_arrays(self, step, target_state, saved_meta, current_meta, manifest):
    ocp = self._ocp
    where = self._step_dir(step)
    saved = manifest.get("arrays", {})
    target = jax.tree.map(_abstract, target_state)
    batch = batch_size(target)
    if manifest.get("batch") != batch:
      raise CheckpointMismatchError(
        f"checkpoint {where} holds {_runs(manifest.get('batch'))}, the target {_runs(batch)}")
    wanted = mf.describe("state", target, with_crc=False)
    resized = _check_shapes(where, saved, wanted, saved_meta, current_meta, batch)
    read_target = target
    if resized:
      read_target = jax.tree_util.tree_map_with_path(
        lambda p, x: jax.ShapeDtypeStruct(tuple(saved["state" + jax.tree_util.keystr(p)]["shape"]), x.dtype, sharding=x.sharding)
        if "state" + jax.tree_util.keystr(p) in resized else x,
        target,
      )
    history_paths = [p for p in saved if p.startswith("history")]
    items = dict(state=ocp.args.StandardRestore(read_target))
    if history_paths:
      items["history"] = ocp.args.StandardRestore()
    try:
      out = self._manager.restore(step, args=ocp.args.Composite(**items))
      state = out["state"]
      history = {str(k): np.asarray(v) for k, v in (out["history"] if history_paths else {}).items()}
    except Exception as e:  # noqa: BLE001 -- orbax/tensorstore raise many types
      raise CheckpointCorruptError(f"checkpoint {where}: arrays cannot be read (damaged or incomplete?): {_first_line(e)}") from e
    paths_leaves, _ = jax.tree_util.tree_flatten_with_path(state)
    paths = ["state" + jax.tree_util.keystr(p) for p, _ in paths_leaves]
    hosts = [mf.host(x) for _, x in paths_leaves]  # one device-to-host copy per array
    got = {path: {"shape": list(np.shape(x)), "dtype": str(x.dtype), "crc32": mf.crc(h)}
           for path, (_, x), h in zip(paths, paths_leaves, hosts)}
    got.update(mf.describe("history", history))
    for path, entry in saved.items():
      if path not in got:
        raise CheckpointCorruptError(f"checkpoint {where}: {path} is missing")
      if got[path] != entry:
        raise CheckpointCorruptError(
          f"checkpoint {where}: {path} does not match its manifest (saved {_entry(entry)}, read {_entry(got[path])})")
    axis = 0 if batch is None else 1
    host_by_path = dict(zip(paths, hosts))
    read_by_path = {path: x for path, (_, x) in zip(paths, paths_leaves)}
    leaves = []
    target_leaves, treedef = jax.tree_util.tree_flatten_with_path(target)
    for p, t in target_leaves:
      path = "state" + jax.tree_util.keystr(p)
      h = _resize_rows(host_by_path[path], t.shape[axis], axis) if path in resized else host_by_path[path]
      leaves.append(_place(h, read_by_path[path], t, path in resized))
    return jax.tree_util.tree_unflatten(treedef, leaves), history


def _check_shapes(where, saved, wanted, saved_meta, current_meta, batch) -> set:
  """Paths of buffer arrays to pad/cut (iterations changed); raises on any other mismatch."""
  saved_state = {p: e for p, e in saved.items() if p.startswith("state")}
  problems, resized = [], set()
  iterations_changed = (saved_meta.get("train_config", {}).get("iterations")
                        != current_meta.get("train_config", {}).get("iterations"))
  axis = 0 if batch is None else 1
  for path in sorted(set(saved_state) | set(wanted)):
    if path not in saved_state:
      problems.append(f"{path}: not in the checkpoint")
      continue
    if path not in wanted:
      problems.append(f"{path}: in the checkpoint, not in the target")
      continue
    s, w = saved_state[path], wanted[path]
    if s["dtype"] != w["dtype"]:
      problems.append(f"{path}: saved dtype {s['dtype']}, target {w['dtype']}")
    if s["shape"] != w["shape"]:
      same_but_rows = (len(s["shape"]) == len(w["shape"]) > axis
                       and [d for i, d in enumerate(s["shape"]) if i != axis] == [d for i, d in enumerate(w["shape"]) if i != axis])
      if iterations_changed and (path.startswith("state.buffer.data") or path == _VALID_PATH) and same_but_rows:
        resized.add(path)
      else:
        problems.append(f"{path}: saved shape {s['shape']}, target {w['shape']}")
  if problems:
    raise CheckpointMismatchError(f"checkpoint {where} does not fit the target state:\n  " + "\n  ".join(problems))
  return resized
