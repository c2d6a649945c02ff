"""The edges of a checkpoint directory: one writer (a lock on the directory itself, which
no path inside it can release), the CLI's --out, paths of the wrong kind, a full disk."""

import errno
import json
import os
import socket
import subprocess
import sys
import textwrap

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest

from dpp_jax import checkpoint as ck
from dpp_jax import cli
from dpp_jax.chunked import train_with_checkpoints
from dpp_jax.hparams import HParams
from dpp_jax.learners import kdpp
from dpp_jax.train import TrainConfig, make_trainer
from toy_env import LineWorld

TESTS = os.path.dirname(os.path.abspath(__file__))
ENV = LineWorld()
LEARNER = kdpp(ENV.spec, capacity=16)
CFG = TrainConfig(iterations=4, rollouts=2, steps=5)
TRAINER = make_trainer(ENV, LEARNER, CFG)
HP = HParams(eta=1.0, eta_explore=1.0, gamma=0.9, sigma=0.1, tol=0.05).as_arrays()
KEY = jax.random.PRNGKey(0)
META = ck.run_meta(ENV, LEARNER, CFG, HP)
TINY = ["--kinematics", "analytic", "--dof", "2", "-T", "1", "-I", "1", "-J", "5", "--seeds", "1", "--capacity", "8"]

# In a child process with NO_DIRECTORY_FLOCK set: flock refuses directories as NFS does (an
# exclusive flock needs a descriptor open for writing, which a directory cannot have).
NFS_LIKE = textwrap.dedent("""
  import errno, fcntl, os, stat
  def nfs_like(flock=fcntl.flock):
    def nfs_like_flock(fd, operation):
      if stat.S_ISDIR(os.fstat(fd).st_mode):
        raise OSError(errno.EBADF, os.strerror(errno.EBADF))
      return flock(fd, operation)
    return nfs_like_flock
  if os.environ.get("NO_DIRECTORY_FLOCK"):
    fcntl.flock = nfs_like()
""")

# A process that holds DIR as a writer: it prints "holding <pid>", then on each line of
# stdin saves the next step of a single run ("save"), or exits ("exit"; "kill" exits
# without closing anything, as a crash would).
HOLDER = NFS_LIKE + textwrap.dedent("""
  import os, sys
  sys.path.insert(0, {tests!r})
  import jax
  from dpp_jax import checkpoint as ck
  from dpp_jax.chunked import train_with_checkpoints
  from dpp_jax.hparams import HParams
  from dpp_jax.learners import kdpp
  from dpp_jax.train import TrainConfig, make_trainer
  from toy_env import LineWorld

  env = LineWorld()
  learner = kdpp(env.spec, capacity=16)
  cfg = TrainConfig(iterations=4, rollouts=2, steps=5)
  trainer = make_trainer(env, learner, cfg)
  hp = HParams(eta=1.0, eta_explore=1.0, gamma=0.9, sigma=0.1, tol=0.05).as_arrays()
  meta = ck.run_meta(env, learner, cfg, hp)
  c = ck.Checkpointer(sys.argv[1], max_to_keep=2)
  state, metrics = jax.jit(trainer.init)(jax.random.PRNGKey(0), hp), None
  print("holding", os.getpid(), flush=True)
  for line in sys.stdin:
    if line.strip() == "save":
      try:
        r = train_with_checkpoints(trainer, state, hp, ck.state_step(state) + 1, 1, c, meta=meta, metrics=metrics)
        state, metrics = r.state, r.metrics
        print("saved", r.saved_step, flush=True)
      except ck.CheckpointError as e:
        print("error", type(e).__name__, str(e).replace(chr(10), " | "), flush=True)
    elif line.strip() == "kill":
      os._exit(9)
    else:
      break
  c.close()
  print("closed", flush=True)
""")

# Opens DIR as a writer: exits 0 ("opened"), or 7 printing a CheckpointLockedError.
SECOND = NFS_LIKE + textwrap.dedent("""
  import sys
  from dpp_jax import checkpoint as ck
  try:
    ck.Checkpointer(sys.argv[1]).close()
  except ck.CheckpointLockedError as e:
    print(e)
    sys.exit(7)
  print("opened")
""")


class Holder:
  """The HOLDER script as a child process."""

  def __init__(self, tmp_path, directory, env=None):
    script = tmp_path / "holder.py"
    script.write_text(HOLDER.format(tests=TESTS))
    self.proc = subprocess.Popen([sys.executable, str(script), str(directory)], stdin=subprocess.PIPE,
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    line = self.proc.stdout.readline().split()
    assert line and line[0] == "holding", self.proc.stderr.read()[-3000:]
    self.pid = int(line[1])

  def tell(self, command: str) -> str:
    self.proc.stdin.write(command + "\n")
    self.proc.stdin.flush()
    return self.proc.stdout.readline().strip()

  def close(self):
    if self.proc.poll() is None:
      try:
        self.proc.stdin.write("exit\n")
        self.proc.stdin.close()
      except BrokenPipeError:
        pass
      self.proc.wait(timeout=60)
    self.proc.stdout.close()
    self.proc.stderr.close()


def _second(tmp_path, directory, env=None):
  script = tmp_path / "second.py"
  script.write_text(SECOND)
  return subprocess.run([sys.executable, str(script), str(directory)], capture_output=True, text=True, timeout=120,
                        env=env)


@pytest.fixture
def holder(tmp_path):
  h = Holder(tmp_path, tmp_path / "ckpt")
  yield h
  h.close()


# ----------------------------------------------------------------------------- the lock


def test_a_second_writer_process_is_refused_in_one_line_naming_the_holder(tmp_path, holder):
  directory = tmp_path / "ckpt"
  assert holder.tell("save") == "saved 1"
  second = _second(tmp_path, directory)
  assert second.returncode == 7, second.stdout + second.stderr[-2000:]
  line = second.stdout.strip()
  assert "\n" not in line and line.startswith(f"checkpoint directory {directory} is in use by another writer (process "
                                              f"{holder.pid} on {socket.gethostname()}, started ")
  assert "a Checkpointer)" in line and "read_only=True" in line
  with pytest.raises(ck.CheckpointLockedError, match=f"process {holder.pid} on"):  # this process too
    ck.Checkpointer(directory)
  assert holder.tell("save") == "saved 2"  # the holder never noticed
  holder.close()
  assert _second(tmp_path, directory).stdout.strip() == "opened"  # the lock went with it


def test_removing_the_lock_file_lets_no_second_writer_in(tmp_path, holder):
  """The lock is on the directory: deleting (or replacing) DIR/.lock while the holder runs
  changes nothing but the name in the refusal, and the holder writes its name again at its
  next save."""
  directory = tmp_path / "ckpt"
  assert holder.tell("save") == "saved 1"
  os.remove(directory / ".lock")
  second = _second(tmp_path, directory)
  assert second.returncode == 7 and "in use by another writer (holder not recorded)" in second.stdout
  (directory / ".lock").write_text("someone else's text\n")  # replaced by another file
  second = _second(tmp_path, directory)
  assert second.returncode == 7 and "(holder: someone else's text)" in second.stdout
  os.remove(directory / ".lock")
  assert holder.tell("save") == "saved 2"  # its save goes through, and writes .lock again
  assert json.loads((directory / ".lock").read_text())["pid"] == holder.pid
  second = _second(tmp_path, directory)
  assert second.returncode == 7 and f"process {holder.pid} on" in second.stdout
  assert holder.tell("save") == "saved 3"
  restored = ck.Checkpointer(directory, read_only=True).restore(ck.abstract_state(TRAINER, KEY, HP), META)
  assert restored.step == 3 and restored.skipped == ()


def test_a_directory_replaced_under_the_holder_stops_its_next_save(tmp_path, holder):
  """The holder's directory moved away and a new one made at the path: the holder does
  not write into that one (another writer may own it now); it stops with one line, and
  its steps are intact where the directory went."""
  directory = tmp_path / "ckpt"
  assert holder.tell("save") == "saved 1"
  os.rename(directory, tmp_path / "moved")
  directory.mkdir()
  with ck.Checkpointer(directory) as other:  # the new directory is nobody's: a writer gets in
    assert other.all_steps() == []
  answer = holder.tell("save")
  assert answer.startswith(f"error CheckpointLockedError checkpoint directory {directory} was removed or replaced "
                           "while this process held it; not saving step 2"), answer
  assert os.listdir(directory) == [] and ck.Checkpointer(tmp_path / "moved", read_only=True).all_steps() == [1]


def test_a_killed_holder_leaves_a_lock_the_next_writer_takes_and_a_forked_child_does_not_keep_it(tmp_path):
  """The kernel drops the lock with its process; a child forked by the holder (a
  multiprocessing worker, say) closes its copy, so it does not keep a dead writer's lock."""
  directory = tmp_path / "ckpt"
  script = tmp_path / "forker.py"
  script.write_text(textwrap.dedent(f"""
    import os, sys, time
    from dpp_jax import checkpoint as ck
    c = ck.Checkpointer({str(directory)!r})
    child = os.fork()
    if child == 0:
      quiet = os.open(os.devnull, os.O_RDWR)  # let go of the parent's stdout pipe
      os.dup2(quiet, 1)
      os.dup2(quiet, 2)
      time.sleep(60)
      os._exit(0)
    print(child, flush=True)
    os._exit(9)  # killed: nothing closed
  """))
  out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
  child = int(out.stdout.split()[0])
  try:
    os.kill(child, 0)  # the child is still alive
    assert (directory / ".lock").exists()  # the dead writer's name is left behind ...
    with ck.Checkpointer(directory) as c:  # ... and does not keep anyone out
      assert json.loads((directory / ".lock").read_text())["pid"] == os.getpid()
      assert c.all_steps() == []
    assert not (directory / ".lock").exists()
  finally:
    os.kill(child, 9)


def test_where_directories_cannot_be_locked_the_lock_file_is_the_lock(tmp_path, monkeypatch):
  """The fallback (NFS-like flock, simulated): DIR/.lock itself is opened for writing and
  locked. A second writer is refused naming the holder; deleting the lock file there can
  let a second writer in, so the holder's next save stops with one line saying so."""
  import fcntl

  env = dict(os.environ, NO_DIRECTORY_FLOCK="1")
  directory = tmp_path / "ckpt"
  holder = Holder(tmp_path, directory, env=env)
  try:
    assert holder.tell("save") == "saved 1"
    assert json.loads((directory / ".lock").read_text())["pid"] == holder.pid  # the name, in the locked file
    second = _second(tmp_path, directory, env=env)
    assert second.returncode == 7 and f"is in use by another writer (process {holder.pid} on " in second.stdout
    namespace = {}
    exec(NFS_LIKE, namespace)
    monkeypatch.setattr(fcntl, "flock", namespace["nfs_like"]())
    with pytest.raises(ck.CheckpointLockedError, match=f"process {holder.pid} on"):  # this process too
      ck.Checkpointer(directory)
    os.remove(directory / ".lock")
    answer = holder.tell("save")
    assert answer == (f"error CheckpointLockedError checkpoint directory {directory}: its lock file "
                      f"{directory}/.lock was removed or replaced while this process held it (this filesystem "
                      "cannot lock the directory itself), so another writer may have got in; not saving step 2")
    holder.close()
    with ck.Checkpointer(directory) as c:  # free again; the fallback's lock file is taken
      assert c.all_steps() == [1] and json.loads((directory / ".lock").read_text())["pid"] == os.getpid()
    assert not (directory / ".lock").exists()
  finally:
    holder.close()


def test_writers_in_one_process_share_the_lock_until_the_last_closes(tmp_path):
  directory = tmp_path / "ckpt"
  a = ck.Checkpointer(directory)
  b = ck.Checkpointer(directory)
  out_lock = ck.DirectoryLock(directory, what="--out")
  a.close()
  out_lock.release()
  assert _second(tmp_path, directory).returncode == 7  # b still holds it
  b.close()
  assert not (directory / ".lock").exists()
  assert _second(tmp_path, directory).stdout.strip() == "opened"


# ----------------------------------------------------------------------------- paths of the wrong kind


def test_a_lock_path_that_is_a_directory_is_one_clear_line(tmp_path):
  directory = tmp_path / "ckpt"
  (directory / ".lock").mkdir(parents=True)
  with pytest.raises(ck.CheckpointError, match=r"^checkpoint directory .*ckpt: .*ckpt/\.lock is a directory; the writer "
                                               r"records its name in a file there: remove that directory$") as err:
    ck.Checkpointer(directory)
  assert "\n" not in str(err.value)
  (directory / ".lock").rmdir()
  ck.Checkpointer(directory).close()  # and nothing was left locked


def test_an_unreadable_lock_file_is_replaced_by_a_writer_and_reported_by_a_refusal(tmp_path, holder):
  """DIR/.lock only names the holder: a writer replaces one it cannot read; a refused
  writer says it could not read it, and a fifo there never blocks it."""
  alone = tmp_path / "alone"
  alone.mkdir()
  os.mkfifo(alone / ".lock")  # unreadable without a writer at the other end
  with ck.Checkpointer(alone):
    assert json.loads((alone / ".lock").read_text())["pid"] == os.getpid()
  directory = tmp_path / "ckpt"
  os.remove(directory / ".lock")
  os.mkfifo(directory / ".lock")
  second = _second(tmp_path, directory)
  assert second.returncode == 7 and "(holder not recorded: " in second.stdout and "is not a regular file)" in second.stdout
  os.remove(directory / ".lock")
  (directory / ".lock").write_text("{}")
  (directory / ".lock").chmod(0)
  if os.geteuid() != 0:  # root reads it anyway
    second = _second(tmp_path, directory)
    assert second.returncode == 7 and "is unreadable (Permission denied)" in second.stdout


@pytest.mark.parametrize("name,purpose", [(".trash", "old steps are moved there before they are deleted"),
                                          (".corrupt", "damaged steps are moved there")])
def test_a_trash_or_corrupt_path_that_is_a_file_is_one_clear_line(tmp_path, capsys, name, purpose):
  directory = tmp_path / "ckpt"
  directory.mkdir()
  (directory / name).write_text("not ours")
  with pytest.raises(ck.CheckpointError, match=rf"^checkpoint directory .*ckpt: .*ckpt/\{name} is not a directory "
                                               rf"\({purpose}\): move it away$") as err:
    ck.Checkpointer(directory)
  assert "\n" not in str(err.value) and (directory / name).read_text() == "not ours"
  assert not (directory / ".lock").exists()  # the failed writer let go of its lock
  code = cli.main([*TINY, "--out", str(tmp_path / "o"), "--checkpoint-dir", str(directory), "--quiet"])
  err = capsys.readouterr().err
  assert code == 2 and err.count("\n") == 1 and err.startswith(f"dpp-train: error: checkpoint directory {directory}: ")


def test_a_corrupt_path_made_a_file_after_opening_is_one_clear_line_on_fallback(tmp_path):
  directory = tmp_path / "ckpt"
  with ck.Checkpointer(directory) as c:
    train_with_checkpoints(TRAINER, jax.jit(TRAINER.init)(KEY, HP), HP, 2, 1, c, meta=META)
    manifest = directory / "2" / "manifest" / "metadata"
    manifest.write_text(manifest.read_text()[:40])
    (directory / ".corrupt").write_text("not ours")
    with pytest.raises(ck.CheckpointError, match=r"\.corrupt is not a directory \(damaged steps are moved there\)"):
      c.restore(ck.abstract_state(TRAINER, KEY, HP), META, fallback=True)
    assert c.all_steps() == [1, 2]


# ----------------------------------------------------------------------------- --out


def test_two_cli_runs_on_one_out_the_second_is_refused(tmp_path, capsys):
  """A dpp-train that holds --out (paused after its checks, before compiling) keeps a
  second one on the same --out out (exit 2, one line); the first then finishes (exit 0),
  and a third run finds its metrics.csv."""
  out = tmp_path / "out"
  script = tmp_path / "first.py"
  script.write_text(textwrap.dedent(f"""
    import sys
    from dpp_jax import cli
    build = cli.make_trainer
    def paused(*a, **k):
      print("holding", flush=True)
      sys.stdin.readline()
      return build(*a, **k)
    cli.make_trainer = paused
    sys.exit(cli.main({[*TINY, "--out", str(out), "--quiet", "--no-compile-cache"]!r}))
  """))
  first = subprocess.Popen([sys.executable, str(script)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
  try:
    assert first.stdout.readline().strip() == "holding", first.stderr.read()[-3000:]
    code = cli.main([*TINY, "--out", str(out), "--overwrite", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1, err
    assert err.startswith(f"dpp-train: error: --out {out} is in use by another writer (process {first.pid} on ")
    assert "dpp-train --out)" in err
    first.stdin.write("go\n")
    first.stdin.close()
    assert first.wait(timeout=300) == 0, first.stderr.read()[-3000:]
  finally:
    if first.poll() is None:
      first.kill()
      first.wait()
    for stream in (first.stdin, first.stdout, first.stderr):
      stream.close()
  assert (out / "metrics.csv").exists() and not (out / ".lock").exists()
  code = cli.main([*TINY, "--out", str(out), "--quiet"])
  assert code == 2 and "already holds a run's metrics.csv" in capsys.readouterr().err


# ----------------------------------------------------------------------------- a full disk


def _disk_full_on_save(monkeypatch):
  """Makes orbax's JSON writes (the meta and the manifest of a step, written after its
  arrays) raise ENOSPC, as a full disk would."""
  async def full(self, x, directory):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
  monkeypatch.setattr(ocp.handlers.JsonCheckpointHandler, "_save_fn", full)


def test_a_full_disk_loses_no_step_and_says_so_in_one_line(tmp_path, monkeypatch, capfd):
  directory = tmp_path / "ckpt"
  c = ck.Checkpointer(directory, max_to_keep=1)
  done = train_with_checkpoints(TRAINER, jax.jit(TRAINER.init)(KEY, HP), HP, 2, 1, c, meta=META)
  capfd.readouterr()
  with monkeypatch.context() as m:
    _disk_full_on_save(m)
    with pytest.raises(ck.CheckpointDiskFullError) as err:
      train_with_checkpoints(TRAINER, done.state, HP, 3, 1, c, meta=META, metrics=done.metrics, seconds=done.seconds)
  e = err.value
  assert str(e) == (f"the disk is full (No space left on device): step 3 was not saved in checkpoint directory "
                    f"{directory}; the newest checkpoint is still step 2, intact: free space, then resume from it")
  assert isinstance(e, OSError) and e.errno == errno.ENOSPC and (e.step, e.last_saved_step) == (3, 2)
  assert capfd.readouterr().err == ""  # orbax's logged tracebacks of the failed save are held back
  assert c.all_steps() == [2] and ocp.path.step.all_temporary_paths(directory) == []  # partial step removed
  restored = ck.Checkpointer(directory, read_only=True).restore(ck.abstract_state(TRAINER, KEY, HP), META)
  assert restored.step == 2
  for a, b in zip(jax.tree.leaves(done.state), jax.tree.leaves(restored.state)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  # Space again: the same writer goes on from the step it kept.
  again = train_with_checkpoints(TRAINER, restored.state, HP, 3, 1, c, meta=META, metrics=restored.metrics,
                                 seconds=restored.seconds)
  assert again.saved_step == 3 and c.all_steps() == [3]
  c.close()


def test_the_cli_on_a_full_disk_exits_4_in_one_line_and_resumes(tmp_path, monkeypatch, capsys):
  directory, out = tmp_path / "ckpt", tmp_path / "out"
  argv = ["--kinematics", "analytic", "--dof", "2", "-T", "2", "-I", "1", "-J", "5", "--seeds", "1", "--capacity", "8",
          "--checkpoint-dir", str(directory), "--checkpoint-every", "1", "--out", str(out), "--quiet"]
  real = ck.Checkpointer.save
  with monkeypatch.context() as m:
    def full_at_step_2(self, step, *a, **k):
      if step == 2:
        _disk_full_on_save(m)
      return real(self, step, *a, **k)

    m.setattr(ck.Checkpointer, "save", full_at_step_2)
    code = cli.main(argv)
  err = capsys.readouterr().err
  assert code == 4, err
  assert err == (f"dpp-train: error: the disk is full (No space left on device): step 2 was not saved in checkpoint "
                 f"directory {directory}; the newest checkpoint is still step 1, intact: free space, then resume "
                 "from it\n")
  assert not (out / "metrics.csv").exists() and not (out / ".lock").exists() and not (directory / ".lock").exists()
  assert cli.main([*argv, "--resume"]) == 0
  assert ck.Checkpointer(directory, read_only=True).all_steps() == [1, 2]
