"""Checkpoints of learning runs: orbax save/restore of a `TrainState` and its metrics.

A checkpoint directory is one orbax `CheckpointManager`; step N holds the run after N
iterations (N = `TrainState.iteration`):

  DIR/N/state      the TrainState arrays (a sweep's keep their leading [B] axis)
  DIR/N/history    the stacked per-iteration metrics so far, name -> [N] (or [B, N])
  DIR/N/meta       JSON: the static configuration, the hyperparameters and caller extras:
                   what must agree to resume (`run_meta`)
  DIR/N/manifest   JSON: format, step, batch size, shape, dtype and CRC-32 of every array,
                   seconds per iteration, versions, CRC-32 of the meta and of itself
  DIR/.lock        held (fcntl.flock) by the one process writing the directory

docs/guide/checkpoints.md states the guarantees and how each is kept. In short: orbax (0.12,
through its public API only) writes a step into a temporary directory, renames it into
place when complete, and lists finished steps only. This module adds what orbax does not
give: the manifest's CRC-32s, checked on every restore (a damaged step raises
`CheckpointCorruptError`; `fallback=True` moves it to `DIR/.corrupt/` and tries the next
older one); the meta comparison before any array is read (`CheckpointMismatchError` names
each differing field; only `train_config.iterations` may change, padding or cutting the
sample buffer); the writer lock; the synchronous removal of a killed save's temporaries
when a writer opens the directory; old steps renamed into `DIR/.trash` (orbax's
`todelete_subdir`) and deleted only after the new step is in place; the refusal to
save non-finite learner weights (`NonFiniteError`); and the restore of checkpoints
written before a field existed (`_ADDED_META_FIELDS` and the tables beside it: the
field reads as the value that reproduces the older code, e.g. `HParams.learning_rate`'s
default, and `Buffer.valid` is rebuilt from `size`, any non-finite row quarantined).
"""

from __future__ import annotations

import dataclasses
import fcntl
import functools
import json
import os
import socket
import shutil
import time
import warnings
import zlib
from typing import Any, Callable, Mapping, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dpp_jax.hparams import HParams, raise_for_violations
from dpp_jax.train import Trainer, TrainState

FORMAT = "dpp_jax.checkpoint/1"
_TRASH = ".trash"
_CORRUPT = ".corrupt"
_LOCK = ".lock"
# The one meta field allowed to differ on resume (it only sizes the sample buffer).
_ITERATIONS_FIELD = "train_config.iterations"

# Checkpoints written before a field existed. Every field added to what is saved since the
# format was first written is listed here with the value that reproduces what the code did
# before it (a field without such a value must not be listed: its old checkpoints are
# then refused, naming it). A saved meta that lacks a listed field reads as if it held
# this value, so `restore` compares the current value against it; a state or history
# without a listed array gets it filled in (`_fill_added`). Add new fields here.
_ADDED_META_FIELDS = {
  "train_config.stop_at_success": False,  # TrainConfig, with the best-policy keeping below
  "train_config.keep_best": False,
  "hparams.learning_rate": HParams._field_defaults["learning_rate"],  # one per run in a sweep
}
_ADDED_LEARNER_FIELDS = {  # learner_config.type -> {field: value before it existed}
  "KernelConfig": {"regularizer": "sigma2_n", "ridge_centre": "zero", "min_pivot_ratio": 0.0,
                   "cross_precision": "highest"},
  "LUDPPConfig": {"solver": "primal", "block": 2048},
}
# Fields that change how a fit is computed, not what it computes (the state's shapes are the
# same): the compare skips them, so a run resumes under another value, continuing equal up
# to float rounding (KernelConfig.buckets runs the same fit at a smaller capacity,
# KernelConfig.column_block computes its kernel rows in blocks of slots, gram_window
# gathers the Gram's new columns in windows of another width, chunk_batches sums the samples
# in chunks of another size, successor_rows reuses a next row's kernel rows).
_EXECUTION_FIELDS = frozenset({"learner_config.buckets", "learner_config.column_block", "learner_config.gram_window",
                               "learner_config.chunk_batches", "learner_config.successor_rows", "learner_config.gram"})
_EXECUTION_PREFIX = "learner_config.execution."  # KernelConfig.execution, a learners.base.ExecutionOptions
_VALID_PATH = "state.buffer.valid"  # Buffer.valid, the quarantine mask (dpp_jax.buffer)
_ADDED_METRICS = {  # metric -> its value in the iterations saved before it existed
  "quarantined": 0,  # dpp_jax.buffer's quarantine: no sample was left out then
  "invalid_hparams": 0,  # the traced check: the values were validated before the run
  "solve_jitter": float("nan"),  # the kernel learners' jitter: not recorded then
  "target_min": float("nan"),  # the targets' range (train.target_divergence): not recorded then
  "target_max": float("nan"),
  "diverged": False,
}


class CheckpointError(Exception):
  """Base class of the errors below."""


class CheckpointMismatchError(CheckpointError, ValueError):
  """The checkpoint was written by another configuration (the message says what differs)."""


class CheckpointCorruptError(CheckpointError):
  """A checkpoint step is incomplete or damaged (unreadable, or an array fails its CRC)."""


class CheckpointLockedError(CheckpointError, RuntimeError):
  """Another process is writing the checkpoint directory (it holds DIR/.lock)."""


class NonFiniteError(CheckpointError, FloatingPointError):
  """NaN/Inf in a run: the state was not saved.

  Attributes:
    runs: indices of the affected runs (``[0]`` for an unbatched run).
    iteration: the first iteration (0-based) whose metrics raised `nan`, or None.
    last_saved_step: the newest step on disk (the last good checkpoint), or None.
    state, metrics, seconds: the run as it stood when it stopped (metrics include the
      chunk that raised the flag), for inspection.
  """

  def __init__(self, message, *, runs=(), iteration=None, last_saved_step=None, state=None, metrics=None, seconds=None):
    super().__init__(message)
    self.runs = list(runs)
    self.iteration = iteration
    self.last_saved_step = last_saved_step
    self.state = state
    self.metrics = metrics
    self.seconds = seconds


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


# ----------------------------------------------------------------------------- meta


def with_added_fields(saved: Mapping, current: Mapping) -> dict:
  """The saved meta with each field of `_ADDED_META_FIELDS` / `_ADDED_LEARNER_FIELDS` that
  it lacks (a checkpoint written before the field existed) and the current meta has, set
  to the value that reproduces the code before the field (per run for a sweep's
  hyperparameters)."""
  return _fill_added_fields(saved, current)[0]


def _fill_added_fields(saved: Mapping, current: Mapping) -> tuple[dict, set]:
  """`with_added_fields` and the dotted names of the fields it filled in."""
  out, filled = json.loads(json.dumps(_jsonable(dict(saved)))), set()
  for dotted, value in _ADDED_META_FIELDS.items():
    section, name = dotted.split(".")
    have, now = out.get(section), current.get(section)
    if not isinstance(have, dict) or not isinstance(now, dict) or name in have or name not in now:
      continue
    if section == "hparams":
      value = float(np.asarray(value, np.float64))
      runs = next((v for v in have.values() if isinstance(v, list)), None)
      value = [value] * len(runs) if runs is not None else value
    have[name] = value
    filled.add(dotted)
  learner, now = out.get("learner_config"), current.get("learner_config")
  if isinstance(learner, dict) and isinstance(now, dict) and learner.get("type") == now.get("type"):
    for name, value in _ADDED_LEARNER_FIELDS.get(learner.get("type"), {}).items():
      if name not in learner and name in now:
        learner[name] = value
        filled.add(f"learner_config.{name}")
  return out, filled


def _jsonable(obj):
  """`obj` as it reads back from JSON (tuples -> lists, NumPy -> Python)."""
  return json.loads(json.dumps(obj, default=_json_default))


def _json_default(obj):
  if isinstance(obj, np.generic):
    return obj.item()
  if isinstance(obj, (np.ndarray, jax.Array)):
    return np.asarray(obj).tolist()
  raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def _spec_json(spec) -> dict:
  return {
    "name": spec.name,
    "obs_size": int(spec.obs_size),
    "num_actions": int(spec.num_actions),
    "action_table": np.asarray(spec.action_table, np.float64).tolist(),
    "obs_scale": np.asarray(spec.obs_scale, np.float64).tolist(),
    "horizon": int(spec.horizon),
    "success_threshold": float(spec.success_threshold),
    "test_metric": spec.test_metric,
  }


def hparams_json(hparams: HParams) -> dict:
  """The exact hyperparameter values (float64, per run for a sweep) as JSON."""
  if not isinstance(hparams, HParams):
    raise TypeError(f"hparams must be dpp_jax.HParams, got {type(hparams).__name__}")
  return {f: np.asarray(v, np.float64).tolist() for f, v in zip(HParams._fields, hparams)}


def run_meta(env_or_spec, learner, config, hparams: HParams | None = None, **extra) -> dict:
  """The JSON meta saved beside a checkpoint and compared on resume.

  Args:
    env_or_spec: the environment (its `spec` is used) or its `EnvSpec`.
    learner: the `Learner` (its `name` and static `config` dataclass).
    config: the `TrainConfig`.
    hparams: the run's (or sweep's) hyperparameters; compared on resume, so a run is not
      continued with other values by accident.
    **extra: any further JSON-able settings that must agree (seeds, grid, env options).
  """
  spec = getattr(env_or_spec, "spec", env_or_spec)
  if not dataclasses.is_dataclass(config):
    raise TypeError(f"config must be a TrainConfig, got {type(config).__name__}")
  learner_config = learner.config
  meta = {
    "format": FORMAT,
    "algo": learner.name,
    "env": _spec_json(spec),
    "train_config": dataclasses.asdict(config),
    "learner_config": {
      "type": type(learner_config).__name__,
      **(dataclasses.asdict(learner_config) if dataclasses.is_dataclass(learner_config) else {"repr": repr(learner_config)}),
    },
    "hparams": None if hparams is None else hparams_json(hparams),
    "extra": extra,
  }
  return _jsonable(meta)


def _flatten(obj, prefix=""):
  if isinstance(obj, dict):
    out = {}
    for k, v in obj.items():
      out.update(_flatten(v, f"{prefix}{k}."))
    if not obj and prefix:
      out[prefix[:-1]] = {}
    return out
  return {prefix[:-1]: obj}


def _short(value, limit=80) -> str:
  text = json.dumps(value)
  return text if len(text) <= limit else text[: limit - 3] + "..."


def meta_differences(saved: Mapping, current: Mapping, *, step: int | None = None) -> list[str]:
  """Human-readable differences `field: saved X, now Y` (the algorithm first).

  `train_config.iterations` may differ as long as the current value is >= `step`; the
  fields of `_EXECUTION_FIELDS` (how, not what, a fit computes) may differ freely.
  """
  a, b = _flatten(_jsonable(dict(saved))), _flatten(_jsonable(dict(current)))
  keys = sorted(set(a) | set(b), key=lambda k: (k != "algo", k))
  out = []
  for key in keys:
    if key in _EXECUTION_FIELDS or key.startswith(_EXECUTION_PREFIX):
      continue
    if key == _ITERATIONS_FIELD and key in a and key in b:
      if step is not None and b[key] < step:
        out.append(f"{key}: the checkpoint is at iteration {step}, past the requested {b[key]}")
      continue
    if key not in a:
      out.append(f"{key}: not in the checkpoint, now {_short(b[key])}")
    elif key not in b:
      out.append(f"{key}: saved {_short(a[key])}, not set now")
    elif a[key] != b[key]:
      out.append(f"{key}: saved {_short(a[key])}, now {_short(b[key])}")
  return out


# ----------------------------------------------------------------------------- arrays


def _is_key(x) -> bool:
  return hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def _host(x) -> np.ndarray:
  return np.asarray(jax.random.key_data(x) if _is_key(x) else x)


def _crc(x) -> int:
  return zlib.crc32(np.ascontiguousarray(_host(x)).tobytes()) & 0xFFFFFFFF


def _leaves(prefix: str, tree) -> dict:
  return {prefix + jax.tree_util.keystr(p): x for p, x in jax.tree_util.tree_flatten_with_path(tree)[0]}


def _describe(prefix, tree, with_crc=True) -> dict:
  out = {}
  for path, x in _leaves(prefix, tree).items():
    entry = {"shape": list(np.shape(x)), "dtype": str(x.dtype)}
    if with_crc:
      entry["crc32"] = _crc(x)
    out[path] = entry
  return out


def _batch_size(state: TrainState) -> int | None:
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
    if jnp.issubdtype(x.dtype, jnp.inexact) and not _is_key(x):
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
  return jax.random.wrap_key_data(array, impl=jax.random.key_impl(restored)) if _is_key(restored) else array


def _json_crc(obj) -> int:
  """CRC-32 of `obj`'s canonical JSON (sorted keys): equal for equal parsed JSON."""
  text = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=_json_default)
  return zlib.crc32(text.encode()) & 0xFFFFFFFF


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


def _manifest(step: int, batch: int | None, host_state, history: dict, seconds, meta_json: dict) -> dict:
  """The manifest JSON of a step: shapes, dtypes and CRC-32s, covering the meta and itself."""
  manifest = _jsonable({
    "format": FORMAT,
    "step": step,
    "batch": batch,
    "arrays": {**_describe("state", host_state), **_describe("history", history)},
    "seconds": seconds,
    "versions": _versions(),
    "time": time.time(),
    "meta_crc32": _json_crc(meta_json),
  })
  manifest["manifest_crc32"] = _json_crc(manifest)
  return manifest


# ----------------------------------------------------------------------------- lock

# realpath of DIR/.lock -> [open lock file, number of Checkpointers using it, pid]
_HELD: dict = {}


def _acquire_lock(directory: str) -> str:
  """Takes DIR/.lock for this process (shared by its Checkpointers); returns its key.

  The file is removed again by the last release, so the lock is taken on an inode that
  must still be the one at DIR/.lock once locked (else another writer removed it
  meanwhile, and the attempt is repeated on the new file).

  Raises:
    CheckpointLockedError: another process holds it (nothing in DIR was changed).
  """
  path = os.path.join(directory, _LOCK)
  key = os.path.realpath(path)
  held = _HELD.get(key)
  if held is not None and held[2] == os.getpid():
    held[1] += 1
    return key
  for _ in range(100):
    f = open(path, "a+")  # noqa: SIM115 -- held open for the Checkpointer's life
    try:
      fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as e:
      f.seek(0)
      holder = f.read().strip() or "unknown"
      f.close()
      raise CheckpointLockedError(
        f"checkpoint directory {directory} is in use by another writer (process {holder} holds {path}); "
        "wait for that run to finish, use another directory, or open it with read_only=True to read") from e
    try:
      same = os.stat(path).st_ino == os.fstat(f.fileno()).st_ino
    except FileNotFoundError:
      same = False
    if same:
      break
    f.close()  # locked a file its holder had just removed: lock the new one
  else:
    raise CheckpointLockedError(f"could not lock {path}: it keeps being replaced")
  f.seek(0)
  f.truncate()
  f.write(f"{os.getpid()}@{socket.gethostname()}\n")
  f.flush()
  _HELD[key] = [f, 1, os.getpid()]
  return key


def _release_lock(key: str | None) -> None:
  """Drops one hold; the last one removes DIR/.lock, then unlocks it."""
  held = _HELD.get(key) if key is not None else None
  if held is None or held[2] != os.getpid():
    return
  held[1] -= 1
  if held[1] <= 0:
    del _HELD[key]
    try:
      try:
        os.remove(key)
      except OSError:
        pass
      fcntl.flock(held[0].fileno(), fcntl.LOCK_UN)
    finally:
      held[0].close()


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
    CheckpointLockedError: (writers) another process holds ``DIR/.lock``; checked
      before anything in the directory is touched.
  """

  def __init__(self, directory, max_to_keep: int | None = 3, *, read_only: bool = False):
    import orbax.checkpoint as ocp

    if max_to_keep is not None and (isinstance(max_to_keep, bool) or not isinstance(max_to_keep, int) or max_to_keep < 1):
      raise ValueError(f"max_to_keep={max_to_keep!r} is out of range: allowed an integer >= 1 or None")
    self._ocp = ocp
    self._lock_key = None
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
    os.makedirs(self._directory, exist_ok=True)
    self._lock_key = _acquire_lock(self._directory)  # before anything is touched
    try:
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
    """Closes the manager and releases this Checkpointer's hold on ``DIR/.lock``."""
    try:
      self._manager.close()
    finally:
      self._release()

  def _release(self) -> None:
    key, self._lock_key = getattr(self, "_lock_key", None), None
    _release_lock(key)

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
    """
    if self.read_only:
      raise PermissionError(f"this Checkpointer of {self._directory} is read_only: it does not save")
    step = int(step)
    batch = _batch_size(state)
    self._check_new_step(step, state)
    history = _host_metrics(metrics, step, batch)
    seconds = _seconds_list(seconds, step)
    meta_json = _jsonable(dict(meta))
    self._write(step, state, history, meta_json, _manifest(step, batch, jax.device_get(state), history, seconds, meta_json))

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
    past `max_to_keep` are in the trash, when it returns), then empties the trash."""
    ocp = self._ocp
    items = dict(
      state=ocp.args.StandardSave(state),
      meta=ocp.args.JsonSave(meta_json),
      manifest=ocp.args.JsonSave(manifest),
    )
    if history:
      items["history"] = ocp.args.StandardSave(history)
    if not self._manager.save(step, args=ocp.args.Composite(**items)):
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

  def _check_integrity(self, step: int, meta: dict, manifest: dict) -> None:
    """CheckpointCorruptError unless the manifest and the meta match their CRC-32s
    (steps saved before the checksums existed have none and pass)."""
    where = self._step_dir(step)
    if "manifest_crc32" in manifest:
      rest = {k: v for k, v in manifest.items() if k != "manifest_crc32"}
      if _json_crc(rest) != manifest["manifest_crc32"]:
        raise CheckpointCorruptError(f"checkpoint {where}: manifest does not match its CRC-32 (damaged)")
    if manifest.get("format") != FORMAT or manifest.get("step") != step:
      raise CheckpointCorruptError(f"checkpoint {where} is not a {FORMAT} checkpoint of step {step}")
    if "meta_crc32" in manifest and _json_crc(meta) != manifest["meta_crc32"]:
      raise CheckpointCorruptError(f"checkpoint {where}: meta does not match the CRC-32 in its manifest (damaged)")

  def read_meta(self, step: int | None = None) -> dict:
    """The saved meta of `step` (default: the newest), checked against its manifest."""
    step = self._resolve(step)
    meta, manifest = self._read_json(step, "meta", "manifest")
    self._check_integrity(step, meta, manifest)
    return meta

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
        `train_config.iterations`, see the module docstring).
      step: a step to restore; None restores the newest.
      fallback: if the step cannot be read (incomplete or damaged), move it to
        ``DIR/.corrupt/``, warn, and try the next older one.

    Raises:
      FileNotFoundError: no checkpoint (or no such step) in the directory.
      CheckpointMismatchError: the saved meta or array shapes differ from the current
        ones (never falls back: an older step has the same configuration).
      CheckpointCorruptError: the step is damaged: an array, the manifest or the meta
        fails its CRC-32 or cannot be read (and `fallback` is off, or no step is good).
    """
    first = self._resolve(step)
    candidates = [s for s in reversed(self.all_steps()) if s <= first] if fallback else [first]
    current = _jsonable(dict(meta))
    skipped = []
    for s in candidates:
      try:
        saved_meta, manifest = self._read_json(s, "meta", "manifest")
        self._check_integrity(s, saved_meta, manifest)  # damage falls back, unlike a mismatch
        with_added, added = _fill_added_fields(saved_meta, current)
        diffs = [d + (" (not in this older checkpoint: read as the value the code had before the field)"
                      if d.split(":")[0] in added else "")
                 for d in meta_differences(with_added, current, step=s)]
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
    batch = _batch_size(target)
    if manifest.get("batch") != batch:
      raise CheckpointMismatchError(
        f"checkpoint {where} holds {_runs(manifest.get('batch'))}, the target {_runs(batch)}")
    wanted = _describe("state", target, with_crc=False)
    added = _added_paths(saved, wanted)  # arrays the checkpoint predates (filled below)
    legacy = _without_added(target, added, self._saved_keys(step))  # the target in the checkpoint's structure
    resized = self._check_shapes(where, saved, {p: e for p, e in wanted.items() if p not in added}, saved_meta,
                                 current_meta, batch)
    read_target = legacy
    if resized:
      read_target = jax.tree_util.tree_map_with_path(
        lambda p, x: jax.ShapeDtypeStruct(tuple(saved["state" + jax.tree_util.keystr(p)]["shape"]), x.dtype, sharding=x.sharding)
        if "state" + jax.tree_util.keystr(p) in resized else x,
        legacy,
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
    hosts = [_host(x) for _, x in paths_leaves]  # one device-to-host copy per array
    got = {path: {"shape": list(np.shape(x)), "dtype": str(x.dtype), "crc32": _crc(h)}
           for path, (_, x), h in zip(paths, paths_leaves, hosts)}
    got.update(_describe("history", history))
    for path, entry in saved.items():
      if path not in got:
        raise CheckpointCorruptError(f"checkpoint {where}: {path} is missing")
      if got[path] != entry:
        raise CheckpointCorruptError(
          f"checkpoint {where}: {path} does not match its manifest (saved {_entry(entry)}, read {_entry(got[path])})")
    axis = 0 if batch is None else 1
    host_by_path, read_by_path = {}, {}
    for path, (_, x), h, t in zip(paths, paths_leaves, hosts, jax.tree.leaves(legacy)):
      host_by_path[path] = _resize_rows(h, t.shape[axis], axis) if path in resized else h
      read_by_path[path] = x
    changed = set(resized) | _fill_added(host_by_path, added, wanted, axis)
    leaves = []
    target_leaves, treedef = jax.tree_util.tree_flatten_with_path(target)
    for p, t in target_leaves:
      path = "state" + jax.tree_util.keystr(p)
      leaves.append(_place(host_by_path[path], read_by_path.get(path), t, path in changed))
    return jax.tree_util.tree_unflatten(treedef, leaves), history

  def _saved_keys(self, step: int) -> set | None:
    """The top-level field names of the saved `TrainState` (orbax's tree metadata of the
    state item), or None when they cannot be read (the restore then reports the damage)."""
    from etils import epath

    try:
      handler = self._ocp.StandardCheckpointHandler()
      try:
        tree = handler.metadata(epath.Path(self._step_dir(step)) / "state")
      finally:
        handler.close()
      tree = getattr(tree, "tree", tree)
      return set(tree) if isinstance(tree, dict) else None
    except Exception:  # noqa: BLE001 -- orbax raises many types; the restore itself reports it
      return None

  def _check_shapes(self, where, saved, wanted, saved_meta, current_meta, batch) -> set:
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


class _TrainStateBeforeKeeping(NamedTuple):
  """`dpp_jax.train.TrainState` as checkpoints saved it before ``best`` and ``held`` (the
  keeping options of `TrainConfig`) existed (a read target)."""

  learner_state: Any
  buffer: Any
  key: Any
  iteration: Any


class _BufferWithoutValid(NamedTuple):
  """`dpp_jax.buffer.Buffer` as checkpoints saved it before `Buffer.valid` (a read target)."""

  data: Any
  size: Any


def _added_paths(saved: Mapping, wanted: Mapping) -> set:
  """The target's arrays that the checkpoint lacks and `_fill_added` can supply: the
  buffer's quarantine mask and the held metrics of `_ADDED_METRICS`."""
  held = {f"state.held.metrics['{name}']" for name in _ADDED_METRICS}
  return {p for p in wanted if p not in saved and (p == _VALID_PATH or p in held)}


def _without_added(target, added: set, saved_keys: set | None):
  """`target` without the `added` arrays: the structure the checkpoint was saved in. A
  state saved before `TrainState` had ``best`` and ``held`` (`saved_keys` lacks them)
  is read without them when the target's are None (no keeping option asked for; the
  meta comparison has refused a resume that asks for one)."""
  if (saved_keys is not None and not {"best", "held"} & saved_keys and target.best is None and target.held is None
      and set(_TrainStateBeforeKeeping._fields) <= saved_keys):
    target = _TrainStateBeforeKeeping(target.learner_state, target.buffer, target.key, target.iteration)
  if _VALID_PATH in added:
    target = target._replace(buffer=_BufferWithoutValid(target.buffer.data, target.buffer.size))
  names = {name for name in _ADDED_METRICS if f"state.held.metrics['{name}']" in added}
  if names:
    held = target.held
    target = target._replace(held=held._replace(metrics={k: v for k, v in held.metrics.items() if k not in names}))
  return target


def _fill_added(hosts: dict, added: set, wanted: Mapping, axis: int) -> set:
  """Fills `hosts` (path -> NumPy array, in place) with the `added` arrays and returns the
  paths whose arrays were made or changed here.

  `Buffer.valid` of a checkpoint saved before the quarantine is ``row < size``, and a
  filled row holding a non-finite value (the older code stored NaN rewards as they came)
  is quarantined as `buffer.buffer_add` would have: valid False, its values zeroed, so
  the resumed run learns on as a new one would. A held metric gets its `_ADDED_METRICS` value."""
  changed = set()
  for path in added:
    if path != _VALID_PATH:
      entry, name = wanted[path], path.split("'")[1]
      hosts[path] = np.full(entry["shape"], _ADDED_METRICS[name], np.dtype(entry["dtype"]))
      changed.add(path)
  if _VALID_PATH not in added:
    return changed
  prefix = "state.buffer.data"
  obs, reward, next_obs = (hosts[f"{prefix}.{name}"] for name in ("obs", "reward", "next_obs"))
  size = np.asarray(hosts["state.buffer.size"])
  capacity = reward.shape[axis]
  finite = np.isfinite(reward) & np.isfinite(obs).all(axis=-1) & np.isfinite(next_obs).all(axis=-1)
  valid = (np.arange(capacity) < size[..., None]) & finite
  hosts[_VALID_PATH] = valid
  changed.add(_VALID_PATH)
  if not finite.all():
    for name, x in (("obs", obs), ("reward", reward), ("next_obs", next_obs)):
      keep = finite if x.ndim == finite.ndim else finite[..., None]
      hosts[f"{prefix}.{name}"] = np.where(keep, x, np.zeros((), x.dtype))
      changed.add(f"{prefix}.{name}")
  return changed


def _runs(batch):
  return "a single run" if batch is None else f"a batch of {batch} runs"


def _entry(e):
  return f"{e['dtype']}{e['shape']} crc32={e.get('crc32')}"


def _first_line(e: BaseException) -> str:
  text = str(e).strip().splitlines()
  line = text[0] if text else ""
  return f"{type(e).__name__}: {line if len(line) <= 300 else line[:300] + '...'}"


def _versions() -> dict:
  import orbax.checkpoint as ocp

  import dpp_jax

  return {"dpp_jax": getattr(dpp_jax, "__version__", "?"), "jax": jax.__version__, "orbax": getattr(ocp, "__version__", "?")}


# ----------------------------------------------------------------------------- driver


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


def _with_added_metrics(metrics: dict, chunk: dict, axis: int) -> dict:
  """The earlier iterations' `metrics` with each metric of `_ADDED_METRICS` that the new
  `chunk` has and they lack (they were saved before it existed), set to its table value."""
  missing = [k for k in chunk if k not in metrics and k in _ADDED_METRICS]
  if not missing or not metrics:
    return metrics
  rows = np.shape(next(iter(metrics.values())))[: axis + 1]
  filled = {k: np.full(rows + np.shape(chunk[k])[axis + 1:], _ADDED_METRICS[k], np.asarray(chunk[k]).dtype)
            for k in missing}
  return {**metrics, **filled}


def _concat(metrics: dict | None, chunk: dict, axis: int) -> dict:
  if not metrics:
    return dict(chunk)
  metrics = _with_added_metrics(metrics, chunk, axis)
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

  Returns:
    RunResult(state, metrics [total] (or [B, total]), seconds [total], saved_step).
  """
  chunk, total, start, batched = _check_run_args(trainer, state, total_iterations, chunk, checkpointer, meta, on_nan)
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
  chunk = _positive_int("chunk", chunk)
  total = _positive_int("total_iterations", total_iterations)
  if checkpointer is not None and meta is None:
    raise ValueError("meta is required with a checkpointer (build it with run_meta(env, learner, config, hparams))")
  batched = _batch_size(state) is not None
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
    raise_for_violations(chunk_metrics)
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


def _positive_int(name, value) -> int:
  if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
    raise ValueError(f"{name}={value!r} is out of range: allowed an integer >= 1")
  return int(value)
