"""What a checkpoint step says about itself: the meta (what must agree to resume) and the
manifest (format, shapes, dtypes and CRC-32s of everything saved).

  DIR/N/meta       JSON: the static configuration, the hyperparameters and caller extras
                   (`run_meta`), compared field by field on resume (`meta_differences`)
  DIR/N/manifest   JSON: format, step, batch size, shape, dtype and CRC-32 of every array,
                   seconds per iteration, versions, CRC-32 of the meta and of itself

The manifest's CRC-32s cover the meta and the manifest itself, so a flipped bit that leaves
the JSON readable is damage (`CheckpointCorruptError`, which `fallback=True` passes over),
not "a different configuration". A step of another `FORMAT` is refused with one line
(`CheckpointFormatError`): checkpoints of earlier formats are not migrated.

The comparison leaves out how a learner computes, not what: a learner-config field whose
value is an `ExecutionOptions` (found by type while the config is flattened, and listed in
the meta's ``execution``) may differ on resume.
"""

from __future__ import annotations

import dataclasses
import json
import time
import zlib
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from dpp_jax.checkpoint.errors import CheckpointCorruptError, CheckpointFormatError
from dpp_jax.hparams import HParams
from dpp_jax.learners.base import ExecutionOptions

FORMAT = "dpp_jax.checkpoint/2"
_FORMAT_FAMILY = "dpp_jax.checkpoint/"
# The one meta field allowed to differ on resume (it only sizes the sample buffer).
ITERATIONS_FIELD = "train_config.iterations"


# ----------------------------------------------------------------------------- meta


def jsonable(obj):
  """`obj` as it reads back from JSON (tuples -> lists, NumPy -> Python)."""
  return json.loads(json.dumps(obj, default=_json_default))


def _json_default(obj):
  if isinstance(obj, np.generic):
    return obj.item()
  if isinstance(obj, (np.ndarray, jax.Array)):
    return np.asarray(obj).tolist()
  raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def json_crc(obj) -> int:
  """CRC-32 of `obj`'s canonical JSON (sorted keys): equal for equal parsed JSON."""
  text = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=_json_default)
  return zlib.crc32(text.encode()) & 0xFFFFFFFF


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


def execution_paths(config, prefix: str = "learner_config") -> list[str]:
  """Dotted paths of the fields of a (nested) config dataclass whose value is an
  `ExecutionOptions`: what the resume comparison skips."""
  if not dataclasses.is_dataclass(config) or isinstance(config, type):
    return []
  out = []
  for field in dataclasses.fields(config):
    value, path = getattr(config, field.name), f"{prefix}.{field.name}"
    if isinstance(value, ExecutionOptions):
      out.append(path)
    else:
      out.extend(execution_paths(value, path))
  return sorted(out)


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
    "execution": execution_paths(learner_config),
    "hparams": None if hparams is None else hparams_json(hparams),
    "extra": extra,
  }
  return jsonable(meta)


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


def _skipped(saved: Mapping, current: Mapping) -> tuple[str, ...]:
  """The dotted prefixes the comparison leaves out: the execution settings of either meta."""
  listed = [p for m in (saved, current) for p in (m.get("execution") or []) if isinstance(p, str)]
  return tuple(sorted(set(listed)))


def meta_differences(saved: Mapping, current: Mapping, *, step: int | None = None) -> list[str]:
  """Human-readable differences `field: saved X, now Y` (the algorithm first).

  `train_config.iterations` may differ as long as the current value is >= `step`; a
  learner's execution settings (an `ExecutionOptions` value, listed in ``execution``)
  may differ freely.
  """
  a, b = _flatten(jsonable(dict(saved))), _flatten(jsonable(dict(current)))
  skipped = _skipped(saved, current)
  keys = sorted(set(a) | set(b), key=lambda k: (k != "algo", k))
  out = []
  for key in keys:
    if key == "execution" or any(key == p or key.startswith(p + ".") for p in skipped):
      continue
    if key == ITERATIONS_FIELD and key in a and key in b:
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


def is_key(x) -> bool:
  return hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def host(x) -> np.ndarray:
  """`x` as a NumPy array (a PRNG key as its key data)."""
  return np.asarray(jax.random.key_data(x) if is_key(x) else x)


def crc(x) -> int:
  return zlib.crc32(np.ascontiguousarray(host(x)).tobytes()) & 0xFFFFFFFF


def describe(prefix: str, tree, with_crc: bool = True) -> dict:
  """path -> {shape, dtype[, crc32]} of every leaf of `tree` (paths start with `prefix`)."""
  out = {}
  for p, x in jax.tree_util.tree_flatten_with_path(tree)[0]:
    entry = {"shape": list(np.shape(x)), "dtype": str(x.dtype)}
    if with_crc:
      entry["crc32"] = crc(x)
    out[prefix + jax.tree_util.keystr(p)] = entry
  return out


def _versions() -> dict:
  import orbax.checkpoint as ocp

  import dpp_jax

  return {"dpp_jax": getattr(dpp_jax, "__version__", "?"), "jax": jax.__version__, "orbax": getattr(ocp, "__version__", "?")}


def build_manifest(step: int, batch: int | None, host_state, history: dict, seconds, meta_json: dict) -> dict:
  """The manifest JSON of a step: shapes, dtypes and CRC-32s, covering the meta and itself."""
  manifest = jsonable({
    "format": FORMAT,
    "step": step,
    "batch": batch,
    "arrays": {**describe("state", host_state), **describe("history", history)},
    "seconds": seconds,
    "versions": _versions(),
    "time": time.time(),
    "meta_crc32": json_crc(meta_json),
  })
  manifest["manifest_crc32"] = json_crc(manifest)
  return manifest


def _manifest_intact(manifest: dict) -> bool:
  rest = {k: v for k, v in manifest.items() if k != "manifest_crc32"}
  return "manifest_crc32" in manifest and json_crc(rest) == manifest["manifest_crc32"]


def check_step(where: str, step: int, meta: dict, manifest: dict) -> None:
  """Raises unless the step's manifest is intact, of this `FORMAT` and of `step`, and the
  meta matches the CRC-32 the manifest holds for it.

  Raises:
    CheckpointFormatError: an earlier (or later) dpp_jax checkpoint format.
    CheckpointCorruptError: the manifest or the meta fails its CRC-32, or the manifest is
      not a dpp_jax one or names another step.
  """
  found = manifest.get("format")
  intact = _manifest_intact(manifest)
  if isinstance(found, str) and found.startswith(_FORMAT_FAMILY) and found != FORMAT:
    if "manifest_crc32" not in manifest or intact:  # an earlier format's own manifest, not a damaged one
      raise CheckpointFormatError(
        f"checkpoint {where} is of format {found}, expected {FORMAT}: checkpoints written by dpp_jax 0.1 "
        "before this format are not read (retrain, or resume with the commit that wrote it)")
  if not intact:
    raise CheckpointCorruptError(f"checkpoint {where}: manifest does not match its CRC-32 (damaged)")
  if found != FORMAT or manifest.get("step") != step:
    raise CheckpointCorruptError(f"checkpoint {where} is not a {FORMAT} checkpoint of step {step}")
  if json_crc(meta) != manifest.get("meta_crc32"):
    raise CheckpointCorruptError(f"checkpoint {where}: meta does not match the CRC-32 in its manifest (damaged)")
