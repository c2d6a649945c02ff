"""The errors of `dpp_jax.checkpoint`: one base class, one subclass per thing to do about it."""

from __future__ import annotations

import errno


class CheckpointError(Exception):
  """Base class of the errors below; raised itself for a directory of the wrong layout (a
  file where `Checkpointer` keeps a folder, a folder where it keeps a file)."""


class CheckpointMismatchError(CheckpointError, ValueError):
  """The checkpoint was written by another configuration (the message says what differs)."""


class CheckpointFormatError(CheckpointError, ValueError):
  """The checkpoint is of another `FORMAT` (an earlier commit's): it is refused, not migrated."""


class CheckpointCorruptError(CheckpointError):
  """A checkpoint step is incomplete or damaged (unreadable, or an array fails its CRC)."""


class CheckpointLockedError(CheckpointError, RuntimeError):
  """Another process writes the directory (it holds its lock), or this writer lost the
  directory it locked (removed, moved or replaced while it ran)."""


class CheckpointDiskFullError(CheckpointError, OSError):
  """A save ran out of disk space (ENOSPC/EDQUOT): the step was not written, the partial
  one was removed, and the steps saved before are intact.

  Attributes:
    directory: the checkpoint directory.
    step: the step that was not saved.
    last_saved_step: the newest step on disk (intact), or None.
  """

  def __init__(self, message, *, directory=None, step=None, last_saved_step=None):
    super().__init__(message)
    self.errno = errno.ENOSPC
    self.directory = directory
    self.step = step
    self.last_saved_step = last_saved_step

  def __str__(self):
    return str(self.args[0]) if self.args else ""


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
