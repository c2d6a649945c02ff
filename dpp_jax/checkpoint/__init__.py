"""Checkpoints of learning runs: orbax save/restore of a `TrainState` and its metrics.

  store     `Checkpointer`: save / restore against an `abstract_state` target, the CRC
            checks, ``fallback=True`` past damaged steps (moved to DIR/.corrupt)
  manifest  the meta JSON compared on resume (`run_meta`, `meta_differences`), the
            manifest's CRC-32s, `FORMAT`
  lock      `DirectoryLock`: one writer per directory (a flock on the directory itself)
  policy    a learned policy on disk (`save_policy`, `restore_policy`)

The chunked driver that saves as it trains is `dpp_jax.chunked.train_with_checkpoints`
(also `dpp_jax.train_with_checkpoints`), beside the training loop. docs/guide/checkpoints.md
states the guarantees and how each is kept.
"""

from dpp_jax.checkpoint.errors import (
  CheckpointCorruptError,
  CheckpointDiskFullError,
  CheckpointError,
  CheckpointFormatError,
  CheckpointLockedError,
  CheckpointMismatchError,
  NonFiniteError,
)
from dpp_jax.checkpoint.lock import DirectoryLock
from dpp_jax.checkpoint.manifest import FORMAT, execution_paths, hparams_json, meta_differences, run_meta
from dpp_jax.checkpoint.policy import Policy, learner_from_meta, restore_policy, runs_in_meta, save_policy
from dpp_jax.checkpoint.store import Checkpointer, Restored, abstract_state, nonfinite_runs, state_step

__all__ = [
  "abstract_state",
  "CheckpointCorruptError",
  "CheckpointDiskFullError",
  "CheckpointError",
  "Checkpointer",
  "CheckpointFormatError",
  "CheckpointLockedError",
  "CheckpointMismatchError",
  "DirectoryLock",
  "execution_paths",
  "FORMAT",
  "hparams_json",
  "learner_from_meta",
  "meta_differences",
  "NonFiniteError",
  "nonfinite_runs",
  "Policy",
  "restore_policy",
  "Restored",
  "run_meta",
  "runs_in_meta",
  "save_policy",
  "state_step",
]
