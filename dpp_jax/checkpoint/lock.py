"""One writer per directory: an advisory `flock` on the directory's own file descriptor.

`DirectoryLock(DIR)` opens DIR itself and holds an exclusive ``fcntl.flock`` on that
descriptor for as long as it is held (a `Checkpointer`'s life, a `dpp-train` run's
``--out``). The lock belongs to the directory's inode, not to a path inside it, so
nothing that can be deleted or replaced in DIR releases it: a second writer is refused
(`CheckpointLockedError`, one line naming DIR and the holder) for as long as the holder
lives, and the kernel drops the lock when the holder's process dies, so a killed run
leaves nothing to clean up and the next writer just takes it.

``DIR/.lock`` names the holder (pid, host, start time, role) for that refusal message
only. It is written atomically (a temporary file renamed onto it), so an unreadable or
stale one is simply replaced; removing it loses the name, not the lock, and the holder
writes it again at its next `verify`.

Before each save the holder calls `verify`: DIR must still be the directory it locked.
If DIR was removed, moved or replaced, the writer stops (`CheckpointLockedError`) rather
than re-locking: the steps it has written are in the directory it locked, and a directory
now at that path may be another run's, so writing on could only mix two runs.

Where a directory cannot be flock'ed exclusively (NFS emulates flock with byte-range locks,
which need a descriptor open for writing, and a directory cannot be opened for writing),
the lock falls back to ``DIR/.lock`` itself, opened for writing and flock'ed, as a lock
file; the holder's name is written into it. That file can be deleted under a live holder,
so there `verify` also checks that ``DIR/.lock`` is still the file it locked, and stops the
writer if not: another writer may have got in meanwhile, and re-locking could not undo that.

Holders in one process share the lock (a count), as a `Checkpointer` and the CLI's
``--out`` on the same directory do; a child made by ``fork`` does not inherit it (its
copies of the descriptors are closed), so a stray child cannot keep a dead writer's lock.
flock is advisory: it binds only writers that take it.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import socket
import stat
import time

from dpp_jax.checkpoint.errors import CheckpointError, CheckpointLockedError

HOLDER_FILE = ".lock"
_BUSY = (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES)
# flock's answers where a filesystem cannot lock a directory exclusively (NFS: EBADF).
_NO_DIRECTORY_LOCK = (errno.EBADF, errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EINVAL)


class _Held:
  """One process's lock on one directory: the locked descriptor, what it is, how many hold it."""

  def __init__(self, fd: int, pid: int, info: dict, lock_file: tuple[int, int] | None):
    self.fd, self.pid, self.info, self.count = fd, pid, info, 1
    self.lock_file = lock_file  # (st_dev, st_ino) of DIR/.lock when the lock is on that file


_HELD: dict[tuple[int, int], _Held] = {}  # (st_dev, st_ino) of the directory -> its lock


def _forget_in_child() -> None:
  """After fork: the child is no writer; closing its copies keeps the parent's lock the
  parent's (a flock lives until every descriptor of it is closed)."""
  for held in _HELD.values():
    try:
      os.close(held.fd)
    except OSError:
      pass
  _HELD.clear()


os.register_at_fork(after_in_child=_forget_in_child)


def _key(st: os.stat_result) -> tuple[int, int]:
  return st.st_dev, st.st_ino


def _holder_text(directory: str) -> str:
  """Who holds the lock, from DIR/.lock (never blocks: a fifo or a folder there is reported)."""
  path = os.path.join(directory, HOLDER_FILE)
  try:
    if not stat.S_ISREG(os.lstat(path).st_mode):
      return f"holder not recorded: {path} is not a regular file"
    with open(path, encoding="utf-8", errors="replace") as f:
      text = f.read(1000).strip()
  except FileNotFoundError:
    return "holder not recorded"
  except OSError as e:
    return f"holder not recorded: {path} is unreadable ({e.strerror or e})"
  try:
    info = json.loads(text)
    started = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(float(info["started"])))
    return f"process {info['pid']} on {info['host']}, started {started}, {info.get('role', 'a writer')}"
  except (ValueError, KeyError, TypeError):
    return f"holder: {text.splitlines()[0][:200]}" if text else "holder not recorded"


def _write_error(what: str, directory: str, path: str, e: OSError) -> CheckpointError:
  full = " (the disk is full)" if e.errno in (errno.ENOSPC, errno.EDQUOT) else ""
  return CheckpointError(f"{what} {directory}: cannot write {path}{full}: {e.strerror or e}")


def _check_not_a_folder(what: str, directory: str) -> None:
  path = os.path.join(directory, HOLDER_FILE)
  if os.path.isdir(path) and not os.path.islink(path):
    raise CheckpointError(f"{what} {directory}: {path} is a directory; the writer records its name in a file "
                          "there: remove that directory")


def _write_holder(directory: str, info: dict, what: str) -> None:
  """Writes DIR/.lock atomically (temporary file, then rename onto it)."""
  _check_not_a_folder(what, directory)
  path = os.path.join(directory, HOLDER_FILE)
  tmp = f"{path}.{os.getpid()}.tmp"
  try:
    with open(tmp, "w", encoding="utf-8") as f:
      f.write(json.dumps(info) + "\n")
    os.replace(tmp, path)
  except OSError as e:
    try:
      os.remove(tmp)
    except OSError:
      pass
    raise _write_error(what, directory, path, e) from e


def _write_into(fd: int, info: dict, what: str, directory: str) -> None:
  """Writes the holder's name into the locked lock file itself (the fallback: renaming
  another file onto it would leave the lock on an unlinked inode)."""
  try:
    os.ftruncate(fd, 0)
    os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
  except OSError as e:
    raise _write_error(what, directory, os.path.join(directory, HOLDER_FILE), e) from e


class DirectoryLock:
  """The exclusive writer lock of `directory` (which must exist), held until `release`.

  Args:
    directory: the directory to hold.
    what: how messages name it ("checkpoint directory", "--out").
    role: what the holder is, recorded for the refusal message of others.
    hint: what the refusal message advises.

  Raises:
    CheckpointLockedError: another process holds it (nothing in `directory` was changed).
    CheckpointError: `directory` cannot be opened or locked, or ``DIR/.lock`` is a directory.
  """

  def __init__(self, directory, *, what: str = "checkpoint directory", role: str = "a Checkpointer",
               hint: str = "wait for that run to finish, or use another directory"):
    self.directory = os.path.abspath(os.fspath(directory))
    self.what, self._hint, self._key = what, hint, None
    try:
      fd = os.open(self.directory, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    except OSError as e:
      raise CheckpointError(f"{what} {self.directory} cannot be opened to lock it: {e.strerror or e}") from e
    key = _key(os.fstat(fd))
    held = _HELD.get(key)
    if held is not None and held.pid == os.getpid():
      os.close(fd)
      held.count += 1
      self._key = key
      return
    info = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.time(), "role": role}
    try:
      fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as e:
      os.close(fd)
      if e.errno in _BUSY:
        raise self._refusal() from e
      if e.errno not in _NO_DIRECTORY_LOCK:
        raise CheckpointError(f"{what} {self.directory} cannot be locked ({e.strerror or e})") from e
      fd, lock_file = self._lock_the_file(info)
    else:
      lock_file = None
      try:
        _write_holder(self.directory, info, what)
      except BaseException:
        os.close(fd)  # closing the only descriptor drops the lock
        raise
    _HELD[key] = _Held(fd, os.getpid(), info, lock_file)
    self._key = key

  def _refusal(self) -> CheckpointLockedError:
    return CheckpointLockedError(f"{self.what} {self.directory} is in use by another writer "
                                 f"({_holder_text(self.directory)}); {self._hint}")

  def _lock_the_file(self, info: dict) -> tuple[int, tuple[int, int]]:
    """The fallback: (fd, its (dev, ino)) of DIR/.lock opened for writing and flock'ed. A
    file its holder removed just before we locked it is not the lock any more: then the
    new file at the path is locked instead."""
    _check_not_a_folder(self.what, self.directory)
    path = os.path.join(self.directory, HOLDER_FILE)
    for _ in range(100):
      try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
      except OSError as e:
        raise CheckpointError(f"{self.what} {self.directory}: cannot open {path} to lock it: {e.strerror or e}") from e
      try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
      except OSError as e:
        os.close(fd)
        if e.errno in _BUSY:
          raise self._refusal() from e
        raise CheckpointError(f"{self.what} {self.directory} cannot be locked ({e.strerror or e}): "
                              "flock is not supported on this filesystem?") from e
      try:
        same = _key(os.stat(path)) == _key(os.fstat(fd))
      except OSError:
        same = False
      if same:
        try:
          _write_into(fd, info, self.what, self.directory)
        except BaseException:
          os.close(fd)
          raise
        return fd, _key(os.fstat(fd))
      os.close(fd)
    raise CheckpointLockedError(f"{self.what} {self.directory}: could not lock {path}: it keeps being replaced")

  @property
  def held(self) -> bool:
    return self._key is not None

  def verify(self, doing: str = "going on") -> None:
    """Raises unless the path still names the directory this lock holds (and, for the
    fallback lock file, DIR/.lock is still that file); writes DIR/.lock again if it was
    removed (a lock on the directory).

    Raises:
      CheckpointLockedError: the directory (or the fallback's lock file) was removed,
        moved or replaced: this writer stops.
    """
    held = _HELD.get(self._key) if self._key is not None else None
    if held is None:
      raise CheckpointLockedError(f"{self.what} {self.directory}: this writer's lock was released; not {doing}")
    try:
      same = _key(os.stat(self.directory)) == self._key
    except OSError:
      same = False
    if not same:
      raise CheckpointLockedError(
        f"{self.what} {self.directory} was removed or replaced while this process held it; not {doing} "
        "(the path no longer names the directory this writer locked)")
    path = os.path.join(self.directory, HOLDER_FILE)
    if held.lock_file is not None:
      try:
        same = _key(os.stat(path)) == held.lock_file
      except OSError:
        same = False
      if not same:
        raise CheckpointLockedError(
          f"{self.what} {self.directory}: its lock file {path} was removed or replaced while this process held it "
          f"(this filesystem cannot lock the directory itself), so another writer may have got in; not {doing}")
    elif not os.path.lexists(path):
      _write_holder(self.directory, held.info, self.what)

  def release(self) -> None:
    """Drops this hold; the last one in the process removes DIR/.lock and unlocks."""
    key, self._key = self._key, None
    held = _HELD.get(key) if key is not None else None
    if held is None or held.pid != os.getpid():
      return
    held.count -= 1
    if held.count > 0:
      return
    del _HELD[key]
    path = os.path.join(self.directory, HOLDER_FILE)
    try:
      try:
        ours = (_key(os.stat(path)) == held.lock_file if held.lock_file is not None
                else _key(os.stat(self.directory)) == key)  # not another directory now at this path
        if ours:
          os.remove(path)
      except OSError:
        pass
    finally:
      os.close(held.fd)  # the only descriptor: the lock goes with it

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.release()

  def __del__(self):
    try:
      self.release()
    except Exception:  # noqa: BLE001 -- interpreter shutdown; the kernel drops the lock anyway
      pass
