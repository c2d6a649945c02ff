"""Checkpoints: bit-identical resume, crash safety under SIGKILL, clear errors, NaN guard."""

import asyncio
import dataclasses
import functools
import glob
import os
import pathlib
import random
import shutil
import signal
import subprocess
import sys
import textwrap
import time
import types

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest

from dpp_jax import checkpoint as ck
from dpp_jax.chunked import train_with_checkpoints
from dpp_jax.hparams import HParams
from dpp_jax.learners import kdpp
from dpp_jax.learners.base import ExecutionOptions
from dpp_jax.progress import LinePrinter, ProgressBar
from dpp_jax.sweep import make_sweep
from dpp_jax.train import TrainConfig, make_trainer
from toy_env import LineWorld

TESTS = os.path.dirname(os.path.abspath(__file__))
HP = HParams(eta=1.0, eta_explore=1.0, gamma=0.9, sigma=0.1, tol=0.05)
CFG = TrainConfig(iterations=10, rollouts=2, steps=8)
ENV = LineWorld()
LEARNER = kdpp(ENV.spec, capacity=16)
TRAINER = make_trainer(ENV, LEARNER, CFG)
SWEEP = make_sweep(HP, seeds=[0, 1])
META = ck.run_meta(ENV, LEARNER, CFG, SWEEP.host_hparams, seeds=[0, 1])


@functools.lru_cache(maxsize=None)
def _jitted_init(trainer):
  return jax.jit(jax.vmap(trainer.init))


def _init(trainer=TRAINER, sweep=SWEEP):
  return _jitted_init(trainer)(sweep.keys, sweep.hparams)


def _target(trainer=TRAINER, sweep=SWEEP):
  return ck.abstract_state(trainer, sweep.keys, sweep.hparams, batched=True)


def _assert_trees_equal(a, b):
  la, lb = jax.tree_util.tree_flatten_with_path(a)[0], jax.tree.leaves(b)
  assert len(la) == len(lb)
  for (path, x), y in zip(la, lb):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=jax.tree_util.keystr(path))


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
  """A sweep of 2 runs taken to 10 iterations in chunks of 5: steps 5 and 10 on disk."""
  directory = tmp_path_factory.mktemp("ckpt") / "run"
  seen = []
  # The tests' promotion rules (conftest) are part of jit's cache key: compile under them once.
  with jax.numpy_dtype_promotion("strict"), jax.numpy_rank_promotion("raise"):
    result = train_with_checkpoints(TRAINER, _init(), SWEEP.hparams, 10, 5, ck.Checkpointer(directory, max_to_keep=3),
                                       callback=seen.append, meta=META)
  return directory, result, seen


def _copy(saved_dir, tmp_path):
  dest = tmp_path / "copy"
  shutil.copytree(saved_dir, dest)
  return dest


def test_ten_straight_equals_five_save_restore_five(saved, tmp_path):
  _, _, seen = saved
  straight_state, straight_metrics = jax.jit(jax.vmap(lambda s, h: TRAINER.run(s, h, 10)))(_init(), SWEEP.hparams)
  directory = tmp_path / "ckpt"
  train_with_checkpoints(TRAINER, _init(), SWEEP.hparams, 5, 5, ck.Checkpointer(directory), meta=META)
  # Fresh objects: a new Checkpointer, a new abstract target, a freshly built meta.
  fresh = ck.Checkpointer(directory)
  meta = ck.run_meta(LineWorld(), kdpp(LineWorld().spec, capacity=16), TrainConfig(iterations=10, rollouts=2, steps=8),
                     make_sweep(HP, seeds=[0, 1]).host_hparams, seeds=[0, 1])
  restored = fresh.restore(_target(), meta)
  assert restored.step == 5 and restored.skipped == ()
  assert all(v.shape == (2, 5) for v in restored.metrics.values())
  result = train_with_checkpoints(TRAINER, restored.state, SWEEP.hparams, 10, 5, fresh, meta=meta,
                                     metrics=restored.metrics, seconds=restored.seconds)
  # Exact: the library's promise on the CPU (docs/checkpoints.md, "Resume is exact").
  _assert_trees_equal(straight_state, result.state)
  assert set(result.metrics) == set(straight_metrics)
  for name, value in straight_metrics.items():
    np.testing.assert_array_equal(result.metrics[name], np.asarray(value), err_msg=name)
  assert fresh.all_steps() == [5, 10]
  # ... and the final checkpoint itself restores to the same arrays.
  again = ck.Checkpointer(directory).restore(_target(), meta)
  _assert_trees_equal(straight_state, again.state)
  assert len(again.seconds) == 10 and np.all(np.diff(again.seconds) >= 0)
  assert [info.iteration for info in seen] == [5, 10] and seen[-1].saved_step == 10


def test_max_to_keep_and_no_leftovers(tmp_path):
  directory = tmp_path / "ckpt"
  train_with_checkpoints(TRAINER, _init(), SWEEP.hparams, 10, 5, ck.Checkpointer(directory, max_to_keep=1), meta=META)
  assert ck.Checkpointer(directory).all_steps() == [10]
  assert sorted(p for p in os.listdir(directory) if not p.startswith("_") and p != ".lock") == ["10"]  # no .trash, no tmp


def test_a_different_static_config_or_algorithm_is_refused_naming_the_field(saved, tmp_path):
  directory = _copy(saved[0], tmp_path)
  c = ck.Checkpointer(directory)
  other = ck.run_meta(ENV, kdpp(ENV.spec, capacity=32), CFG, SWEEP.host_hparams, seeds=[0, 1])
  with pytest.raises(ck.CheckpointMismatchError, match=r"learner_config.capacity: saved 16, now 32"):
    c.restore(_target(), other)
  other = ck.run_meta(ENV, LEARNER._replace(name="klspi"), CFG, SWEEP.host_hparams, seeds=[0, 1])
  with pytest.raises(ck.CheckpointMismatchError, match=r'algo: saved "kdpp", now "klspi"'):
    c.restore(_target(), other)
  other = ck.run_meta(ENV, LEARNER, TrainConfig(iterations=10, rollouts=3, steps=8),
                      SWEEP.host_hparams, seeds=[0, 1])
  with pytest.raises(ck.CheckpointMismatchError, match=r"train_config.rollouts: saved 2, now 3") as err:
    c.restore(_target(), other, fallback=True)  # a mismatch never falls back
  assert "eta" not in str(err.value)
  other = ck.run_meta(ENV, LEARNER, CFG, make_sweep(HP._replace(eta=2.0), seeds=[0, 1]).host_hparams, seeds=[0, 1])
  with pytest.raises(ck.CheckpointMismatchError, match=r"hparams.eta: saved \[1.0, 1.0\], now \[2.0, 2.0\]"):
    c.restore(_target(), other)
  with pytest.raises(ck.CheckpointMismatchError, match=r"past the requested 4"):
    c.restore(_target(), ck.run_meta(ENV, LEARNER, TrainConfig(iterations=4, rollouts=2, steps=8),
                                     SWEEP.host_hparams, seeds=[0, 1]))
  assert c.all_steps() == [5, 10]  # nothing was moved or deleted


@dataclasses.dataclass(frozen=True)
class _ToyExecution(ExecutionOptions):
  block: int = 8
  window: int = 32


@dataclasses.dataclass(frozen=True)
class _ToyPlain:  # the same fields, but not an ExecutionOptions: compared
  block: int = 8


@dataclasses.dataclass(frozen=True)
class _ToyInner:
  ridge: float = 0.1
  schedule: _ToyExecution = _ToyExecution()


@dataclasses.dataclass(frozen=True)
class _ToyConfig:
  capacity: int = 16
  run: _ToyExecution = _ToyExecution()
  inner: _ToyInner = _ToyInner()
  plain: _ToyPlain = _ToyPlain()


def _toy_meta(config):
  return ck.run_meta(ENV, types.SimpleNamespace(name="toy", config=config), CFG, HP.as_arrays())


def test_execution_options_are_recorded_and_skipped_by_type():
  """A learner-config field whose value is an ExecutionOptions (at any depth) is saved in
  the meta and listed in ``execution``, and the resume comparison skips it; a field of the
  same shape that is not one, and every algorithm field, is still compared."""
  meta = _toy_meta(_ToyConfig())
  assert meta["execution"] == ["learner_config.inner.schedule", "learner_config.run"]
  assert meta["learner_config"]["run"] == {"block": 8, "window": 32}  # recorded as it ran
  other = _ToyConfig(run=_ToyExecution(block=4, window=16), inner=_ToyInner(schedule=_ToyExecution(window=1)))
  assert ck.meta_differences(meta, _toy_meta(other)) == []
  assert ck.meta_differences(meta, _toy_meta(_ToyConfig(capacity=32))) == ["learner_config.capacity: saved 16, now 32"]
  assert ck.meta_differences(meta, _toy_meta(_ToyConfig(inner=_ToyInner(ridge=0.2)))) == [
    "learner_config.inner.ridge: saved 0.1, now 0.2"]
  assert ck.meta_differences(meta, _toy_meta(_ToyConfig(plain=_ToyPlain(block=4)))) == [
    "learner_config.plain.block: saved 8, now 4"]
  # Either side's list counts: a checkpoint whose execution settings the current config
  # has since gathered in an ExecutionOptions value (or the other way round) still resumes.
  assert ck.meta_differences({**meta, "execution": []}, _toy_meta(other)) == []
  assert ck.meta_differences(_toy_meta(other), {**meta, "execution": []}) == []


V0 = os.path.join(TESTS, "data", "checkpoint_v0")  # format dpp_jax.checkpoint/1 (tests/data/make_checkpoint_v0.py)
V0_ERROR = (r"checkpoint .*/2 is of format dpp_jax\.checkpoint/1, expected dpp_jax\.checkpoint/2: checkpoints written "
            r"by dpp_jax 0\.1 before this format are not read \(retrain, or resume with the commit that wrote it\)$")


def test_a_checkpoint_of_an_earlier_format_is_refused_in_one_line(tmp_path):
  """tests/data/checkpoint_v0, a real checkpoint of format 1 (written by the code of commit
  7851580^): `restore` and `read_meta` refuse it with one line saying what was found and
  what is expected, never as damage (fallback does not pass over it or move it), and a
  writer leaves it as it is."""
  directory = tmp_path / "v0"
  shutil.copytree(V0, directory)
  cfg = TrainConfig(iterations=4, rollouts=2, steps=8)
  trainer = make_trainer(ENV, LEARNER, cfg)
  meta = ck.run_meta(ENV, LEARNER, cfg, SWEEP.host_hparams, seeds=[0, 1])
  target = ck.abstract_state(trainer, SWEEP.keys, SWEEP.hparams, batched=True)
  with ck.Checkpointer(directory) as c:
    assert c.all_steps() == [2]
    for fallback in (False, True):
      with pytest.raises(ck.CheckpointFormatError, match=V0_ERROR) as err:
        c.restore(target, meta, fallback=fallback)
      assert "\n" not in str(err.value) and not isinstance(err.value, ck.CheckpointCorruptError)
    with pytest.raises(ck.CheckpointFormatError, match=V0_ERROR):
      c.read_meta()
    assert c.all_steps() == [2] and not (directory / ".corrupt").exists()


def test_the_format_is_checked_after_the_manifest_crc(saved, tmp_path):
  """Format 2 is written; a manifest naming format 1 under a matching CRC-32 (format 1's
  later steps had one) is an earlier format, one naming it under a CRC-32 that no longer
  matches is damage, and a format-2 manifest without its CRC-32 is damage too."""
  import json

  from dpp_jax.checkpoint.manifest import json_crc

  directory = _copy(saved[0], tmp_path)
  manifest_file = directory / "10" / "manifest" / "metadata"
  manifest = json.loads(manifest_file.read_text())
  assert manifest["format"] == ck.FORMAT == "dpp_jax.checkpoint/2" and META["format"] == ck.FORMAT
  rest = {k: v for k, v in manifest.items() if k != "manifest_crc32"}
  with ck.Checkpointer(directory) as c:
    manifest_file.write_text(json.dumps({**rest, "format": "dpp_jax.checkpoint/1",
                                         "manifest_crc32": json_crc({**rest, "format": "dpp_jax.checkpoint/1"})}))
    with pytest.raises(ck.CheckpointFormatError, match="is of format dpp_jax.checkpoint/1, expected"):
      c.read_meta(10)
    manifest_file.write_text(json.dumps({**manifest, "format": "dpp_jax.checkpoint/1"}))
    with pytest.raises(ck.CheckpointCorruptError, match="10: manifest does not match its CRC-32"):
      c.read_meta(10)
    manifest_file.write_text(json.dumps(rest))
    with pytest.raises(ck.CheckpointCorruptError, match="10: manifest does not match its CRC-32"):
      c.read_meta(10)


def test_more_iterations_pads_the_buffer(saved, tmp_path):
  directory, result, _ = saved
  longer = TrainConfig(iterations=14, rollouts=2, steps=8)
  trainer = make_trainer(ENV, LEARNER, longer)
  restored = ck.Checkpointer(_copy(directory, tmp_path)).restore(
    _target(trainer), ck.run_meta(ENV, LEARNER, longer, SWEEP.host_hparams, seeds=[0, 1]))
  obs = np.asarray(restored.state.buffer.data.obs)
  assert obs.shape == (2, longer.buffer_capacity, 1)
  np.testing.assert_array_equal(obs[:, :CFG.buffer_capacity], np.asarray(result.state.buffer.data.obs))
  assert not obs[:, CFG.buffer_capacity:].any()
  _assert_trees_equal(result.state.learner_state, restored.state.learner_state)


def _array_files(step_dir):
  files = [f for f in glob.glob(os.path.join(step_dir, "state", "**", "*"), recursive=True)
           if os.path.isfile(f) and f"{os.sep}d{os.sep}" in f]
  return [pathlib.Path(f) for f in sorted(files, key=os.path.getsize)]


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_truncated_array_file_fails_clearly_and_fallback_uses_the_previous_step(saved, tmp_path):
  directory, result, seen = saved
  directory = _copy(directory, tmp_path)
  for f in _array_files(directory / "10"):  # cut every array data file to a third
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 3])
  c = ck.Checkpointer(directory)
  with pytest.raises(ck.CheckpointCorruptError, match=r"(?s)10: arrays cannot be read.*fallback=True"):
    c.restore(_target(), META)
  with pytest.warns(RuntimeWarning, match="skipping damaged checkpoint step 10"):
    restored = c.restore(_target(), META, fallback=True)
  assert restored.step == 5 and [s for s, _ in restored.skipped] == [10]
  _assert_trees_equal(seen[0].state, restored.state)
  assert c.all_steps() == [5] and len(os.listdir(directory / ".corrupt")) == 1
  # The run goes on from step 5 and writes a good step 10 again, equal to the original.
  again = train_with_checkpoints(TRAINER, restored.state, SWEEP.hparams, 10, 5, c, meta=META,
                                    metrics=restored.metrics, seconds=restored.seconds)
  _assert_trees_equal(result.state, again.state)
  assert c.all_steps() == [5, 10]


# A failed tensorstore read can leave a callback for orbax's closed event loop (harmless).
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_flipped_bit_and_truncated_json_fail_clearly(saved, tmp_path):
  directory = _copy(saved[0], tmp_path)
  c = ck.Checkpointer(directory)
  for f in _array_files(directory / "10"):  # flip one bit in the middle of every array file
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0x10
    f.write_bytes(bytes(data))
  with pytest.raises(ck.CheckpointCorruptError, match=r"checkpoint .*10"):
    c.restore(_target(), META, step=10)
  manifest = directory / "5" / "manifest" / "metadata"
  manifest.write_text(manifest.read_text()[:40])
  with pytest.raises(ck.CheckpointCorruptError, match=r"5.*cannot read meta/manifest"):
    c.restore(_target(), META, step=5)
  with pytest.warns(RuntimeWarning), pytest.raises(ck.CheckpointCorruptError, match="no good checkpoint"):
    c.restore(_target(), META, fallback=True)
  with pytest.raises(FileNotFoundError, match="no checkpoint"):
    ck.Checkpointer(tmp_path / "empty").restore(_target(), META)


def test_save_refuses_nonfinite_weights_and_bad_arguments(saved, tmp_path):
  _, result, _ = saved
  c = ck.Checkpointer(tmp_path / "ckpt")
  state = result.state
  alpha = state.learner_state.alpha.at[1, 0].set(jnp.nan)
  bad = state._replace(learner_state=state.learner_state._replace(alpha=alpha))
  with pytest.raises(ck.NonFiniteError, match=r"run\(s\) \[1\]") as err:
    c.save(10, bad, result.metrics, META)
  assert err.value.runs == [1] and c.all_steps() == []
  with pytest.raises(ValueError, match="disagrees with the state"):
    c.save(9, state, result.metrics, META)
  with pytest.raises(ValueError, match=r"metrics\['bellman_error'\] has shape \[2, 10\], expected \[2, 9\]"):
    c.save(9, state._replace(iteration=state.iteration - 1), result.metrics, META)
  c.save(10, state, result.metrics, META)
  with pytest.raises(ValueError, match="not after the newest checkpoint 10"):
    c.save(10, state, result.metrics, META)


class NaNLineWorld(LineWorld):
  """A NaN reward once the point passes x > 0. Exploration samples with it are quarantined
  (dpp_jax/buffer.py: they raise no flag); the flag rises once a greedy test rollout ends
  at x > 0, its test reward NaN (first at iteration 2 with seed 0)."""

  def step(self, params, state, action):
    state, r = super().step(params, state, action)
    return state, jnp.where(state.x > 0.0, jnp.nan, r)


def test_nan_flag_stops_the_run_and_the_last_good_checkpoint_stays(tmp_path):
  """A single (unvmapped) run: its state has no batch axis, metrics are [T]."""
  env = NaNLineWorld()
  learner = kdpp(env.spec, capacity=16, prior="zero")
  trainer = make_trainer(env, learner, CFG)
  key, hp = jax.random.PRNGKey(0), HP.as_arrays()
  meta = ck.run_meta(env, learner, CFG, hp)
  init = jax.jit(trainer.init)
  c = ck.Checkpointer(tmp_path / "stop")
  with pytest.raises(ck.NonFiniteError, match="nan flag rose in run") as err:
    train_with_checkpoints(trainer, init(key, hp), hp, 10, 1, c, meta=meta)
  e = err.value
  assert e.iteration >= 1, "the toy must stay finite for a while for this test to mean something"
  assert e.last_saved_step == e.iteration == c.latest_step()  # the flagged chunk was not saved
  assert e.metrics["nan"].shape == (e.iteration + 1,) and e.metrics["nan"][-1] and not e.metrics["nan"][:-1].any()
  restored = c.restore(ck.abstract_state(trainer, key, hp), meta)
  assert restored.step == e.iteration and not restored.metrics["nan"].any()
  assert np.shape(restored.state.iteration) == ()
  # on_nan="continue": the learner kept finite weights, so saving goes on and the flag is in the saved metrics.
  c2 = ck.Checkpointer(tmp_path / "continue")
  train_with_checkpoints(trainer, init(key, hp), hp, 10, 1, c2, meta=meta, on_nan="continue")
  restored = c2.restore(ck.abstract_state(trainer, key, hp), meta)
  assert restored.step == 10 and restored.metrics["nan"].any()
  assert np.isfinite(np.asarray(restored.state.learner_state.alpha)).all()


def test_progress_callbacks(saved):
  import io

  _, _, seen = saved
  out = io.StringIO()
  for info in seen:
    LinePrinter(out)(info)
  lines = out.getvalue().splitlines()
  assert lines[0].startswith("compiled and ran the first chunk in")  # the fresh run's first chunk says so
  lines = lines[1:]
  assert len(lines) == 10 and lines[-1].startswith("iter   9 (10/10)  test reward mean") and "success" in lines[-1]
  err = io.StringIO()
  bar = ProgressBar(total=10, initial=0, file=err)
  for info in seen:
    bar(info)
  bar.close()
  text = err.getvalue()
  assert "10/10" in text and "reward=" in text


WORKER = textwrap.dedent("""
  import os, signal, sys
  sys.path.insert(0, {tests!r})
  import jax
  from dpp_jax import checkpoint as ck
  from dpp_jax.chunked import train_with_checkpoints
  from dpp_jax.hparams import HParams
  from dpp_jax.learners import kdpp
  from dpp_jax.sweep import make_sweep
  from dpp_jax.train import TrainConfig, make_trainer
  from toy_env import LineWorld

  directory, mode = sys.argv[1], sys.argv[2]
  env = LineWorld()
  learner = kdpp(env.spec, capacity=16)
  cfg = TrainConfig(iterations={total}, rollouts=2, steps=5)
  trainer = make_trainer(env, learner, cfg)
  sweep = make_sweep(HParams(eta=1.0, eta_explore=1.0, gamma=0.9, sigma=0.1, tol=0.05), seeds=[0, 1])
  meta = ck.run_meta(env, learner, cfg, sweep.host_hparams)
  c = ck.Checkpointer(directory, max_to_keep=2)
  target = ck.abstract_state(trainer, sweep.keys, sweep.hparams, batched=True)
  if mode == "verify":  # every kept step equals an uninterrupted run from scratch, bit for bit
    import numpy as np
    steps = c.all_steps()
    reference = {{}}
    train_with_checkpoints(trainer, jax.jit(jax.vmap(trainer.init))(sweep.keys, sweep.hparams), sweep.hparams,
                              steps[-1], 1, callback=lambda info: reference.__setitem__(info.iteration, info))
    for step in steps:
      r = c.restore(target, meta, step=step)
      for a, b in zip(jax.tree.leaves(reference[step].state), jax.tree.leaves(r.state)):
        assert np.array_equal(np.asarray(a), np.asarray(b)), step
      for name, value in reference[step].metrics.items():
        assert np.array_equal(r.metrics[name], value), (step, name)
    print("verified", *steps, flush=True)
    sys.exit(0)
  start = c.latest_step()
  if start is None:
    state, metrics, seconds = jax.jit(jax.vmap(trainer.init))(sweep.keys, sweep.hparams), None, None
    start = 0
  else:
    r = c.restore(target, meta, fallback=True)
    state, metrics, seconds, start = r.state, r.metrics, r.seconds, r.step
  print("start", start, flush=True)
  die_at = start + 2

  if mode == "before-rename":  # killed after a step is fully written, just before orbax finalizes (renames) it
    import orbax.checkpoint as ocp
    temporary = ocp.path.atomicity.AtomicRenameTemporaryPath  # public: orbax's default on a local filesystem
    finalize = temporary.finalize
    async def dying_finalize(self, *a, **k):
      if self.get_final().name == str(die_at):
        os.kill(os.getpid(), signal.SIGKILL)
      return await finalize(self, *a, **k)
    temporary.finalize = dying_finalize
  elif mode == "in-trash":  # killed half-way through deleting an old step (renamed into .trash)
    empty_trash = ck.Checkpointer._empty_trash
    def dying_empty_trash(self):
      files = [os.path.join(d, f) for d, _, fs in os.walk(os.path.join(self.directory, ".trash")) for f in fs]
      if files:
        for f in files[: len(files) // 2]:
          os.remove(f)
        os.kill(os.getpid(), signal.SIGKILL)
      return empty_trash(self)
    ck.Checkpointer._empty_trash = dying_empty_trash
  elif mode == "after-commit":  # killed after a step is renamed into place, before the oldest step is deleted
    import orbax.checkpoint as ocp
    deleter = ocp.path.deleter  # public: the deleter of a CheckpointManager without background deletion
    delete = deleter.StandardCheckpointDeleter.delete
    def dying_delete(self, step):  # step start-1 goes at the save of start+1, step start at that of start+2
      if step >= start:
        os.kill(os.getpid(), signal.SIGKILL)
      return delete(self, step)
    deleter.StandardCheckpointDeleter.delete = dying_delete

  train_with_checkpoints(trainer, state, sweep.hparams, {total}, 1, c, meta=meta, metrics=metrics, seconds=seconds,
                            callback=lambda info: print("saved", info.iteration, flush=True))
""")


def test_sigkill_at_random_moments_leaves_a_checkpoint_that_restores(tmp_path):
  """Kill the training process (SIGKILL) at chosen and random moments, over and over; every
  restart resumes from where the last finished save left it, and every kept step restores
  to exactly the arrays of an uninterrupted run."""
  total = 300
  script = tmp_path / "worker.py"
  script.write_text(WORKER.format(tests=TESTS, total=total))
  directory = tmp_path / "ckpt"
  env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=str(tmp_path / "jax_cache"),
             JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0", JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
  rng = random.Random(0)
  last_saved, reported, leftovers, on_disk, temporaries = 0, [], [], [], []
  for mode in ["before-rename", "in-trash", "after-commit", "random", "random"]:
    proc = subprocess.Popen([sys.executable, str(script), str(directory), mode], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True, env=env)
    start = int(proc.stdout.readline().split()[1])
    # Nothing that was reported saved was lost; at most the one step whose save finished
    # just before the kill (its "saved" line never printed) is newer.
    assert last_saved <= start <= last_saved + 1, (mode, start, last_saved)
    first = proc.stdout.readline()
    assert first.startswith("saved"), first  # compiled and saving
    if mode == "random":
      time.sleep(rng.uniform(0.0, 0.4))
      proc.send_signal(signal.SIGKILL)
    saved_lines = [line for line in proc.stdout.read().splitlines() if line.startswith("saved")]
    assert proc.wait(timeout=60) == -signal.SIGKILL
    proc.stdout.close()
    last_saved = int((saved_lines or [first])[-1].split()[1])
    reported.append(last_saved)
    leftovers.append(sorted(p for p in os.listdir(directory) if not p.isdigit() and not p.startswith("_") and p != ".lock"))
    on_disk.append(sorted(int(p) for p in os.listdir(directory) if p.isdigit()))
    temporaries.append([t.get_final().name for t in ocp.path.step.all_temporary_paths(directory)])
  # The deterministic kills did leave a half-finished save, a half-emptied trash and one
  # step too many (committed, the oldest not yet deleted) behind.
  assert temporaries[0] == [str(reported[0] + 1)], (temporaries, reported)
  assert ".trash" in leftovers[1], leftovers
  assert len(on_disk[2]) == 3 and on_disk[2][-1] == reported[2] + 1, (on_disk, reported)

  c = ck.Checkpointer(directory, max_to_keep=2)
  assert sorted(p for p in os.listdir(directory)
                if not p.isdigit() and not p.startswith("_") and p != ".lock") == []  # cleaned
  steps = c.all_steps()
  # The newest steps, consecutive: max_to_keep of them, or one more when the kill fell between
  # a step's commit and the deletion of the oldest (the next save deletes it).
  assert steps == list(range(steps[0], steps[-1] + 1)), steps
  assert last_saved <= steps[-1] <= last_saved + 1, (steps, last_saved)
  assert len(steps) == 2 or (len(steps) == 3 and steps[-1] == last_saved + 1), (steps, last_saved)
  c.close()  # release DIR/.lock: the verifying process opens the directory as a writer
  verify = subprocess.run([sys.executable, str(script), str(directory), "verify"], capture_output=True, text=True,
                          env=env, timeout=300)
  assert verify.returncode == 0, verify.stderr[-3000:]
  assert verify.stdout.split() == ["verified", *map(str, steps)]


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # as above
def test_read_only_reader_never_touches_a_run_in_progress(saved, tmp_path):
  """A reader (plot / render script) opened while a run is saving must not delete the
  run's unfinished step, its trash or a damaged step; it restores and refuses to save."""
  directory, result, seen = saved
  directory = _copy(directory, tmp_path)
  unfinished = _unfinished_save(directory, 15)
  (unfinished / "partial").write_bytes(b"x")
  before = sorted(os.listdir(directory))
  reader = ck.Checkpointer(directory, read_only=True)
  assert reader.all_steps() == [5, 10]
  restored = reader.restore(_target(), META)
  _assert_trees_equal(result.state, restored.state)
  with pytest.raises(PermissionError, match="read_only"):
    reader.save(15, result.state, result.metrics, META)
  for f in _array_files(directory / "10"):  # damage step 10: fallback skips it, moves nothing
    open(f, "wb").close()
  with pytest.warns(RuntimeWarning, match="left in place: read_only"):
    assert reader.restore(_target(), META, fallback=True).step == 5
  reader.close()
  assert sorted(os.listdir(directory)) == before and (unfinished / "partial").exists()
  with pytest.raises(FileNotFoundError, match="no checkpoint directory"):
    ck.Checkpointer(tmp_path / "missing", read_only=True)
  writer = ck.Checkpointer(directory)  # a writer does remove the unfinished save, and only that
  assert not unfinished.exists() and writer.all_steps() == [5, 10]
  assert ocp.path.step.all_temporary_paths(directory) == []
  writer.close()


def _unfinished_save(directory, step) -> pathlib.Path:
  """The temporary directory of a save of `step` that never finished, made by orbax's own
  (public) temporary-path class, as a killed save leaves it."""
  temporary = ocp.path.atomicity.AtomicRenameTemporaryPath.from_final(ocp.path.step.build_step_path(
    directory, ocp.path.step.standard_name_format(), step))
  path = pathlib.Path(asyncio.run(temporary.create()))
  assert ocp.path.step.is_path_temporary(path) and not (directory / str(step)).exists()
  return path


def _flip_digit(path: pathlib.Path, after: bytes) -> None:
  """Flips the lowest bit of the last digit of the first number after `after` (the JSON
  stays valid: 16 -> 17)."""
  data = bytearray(path.read_bytes())
  i = data.index(after) + len(after)
  while not chr(data[i]).isdigit():
    i += 1
  while chr(data[i + 1]).isdigit():
    i += 1
  data[i] ^= 0x01
  path.write_bytes(bytes(data))


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # as above
def test_flipped_bit_in_the_newest_meta_is_damage_and_falls_back(saved, tmp_path):
  """One bit of step 10's meta (capacity 16 -> 17) reads as damage, not as "a different
  configuration": fallback restores step 5, as it does for damaged arrays."""
  directory, _, seen = saved
  directory = _copy(directory, tmp_path)
  _flip_digit(directory / "10" / "meta" / "metadata", b'"capacity"')
  c = ck.Checkpointer(directory)
  with pytest.raises(ck.CheckpointCorruptError, match=r"10: meta does not match the CRC-32 in its manifest") as err:
    c.restore(_target(), META)
  assert not isinstance(err.value, ck.CheckpointMismatchError)
  with pytest.warns(RuntimeWarning, match="skipping damaged checkpoint step 10"):
    restored = c.restore(_target(), META, fallback=True)
  assert restored.step == 5 and [s for s, _ in restored.skipped] == [10]
  _assert_trees_equal(seen[0].state, restored.state)
  assert c.all_steps() == [5] and len(os.listdir(directory / ".corrupt")) == 1
  # The manifest covers itself: one bit of its save time is damage too.
  _flip_digit(directory / "5" / "manifest" / "metadata", b'"time"')
  with pytest.raises(ck.CheckpointCorruptError, match=r"5: manifest does not match its CRC-32"):
    c.read_meta(5)
  c.close()


LIVE = textwrap.dedent("""
  import os, sys, time
  sys.path.insert(0, {tests!r})
  import jax
  from dpp_jax import checkpoint as ck
  from dpp_jax.chunked import train_with_checkpoints
  from dpp_jax.hparams import HParams
  from dpp_jax.learners import kdpp
  from dpp_jax.sweep import make_sweep
  from dpp_jax.train import TrainConfig, make_trainer
  from toy_env import LineWorld
  import orbax.checkpoint as ocp

  directory, go = sys.argv[1], sys.argv[2]
  env = LineWorld()
  learner = kdpp(env.spec, capacity=16)
  cfg = TrainConfig(iterations=4, rollouts=2, steps=5)
  trainer = make_trainer(env, learner, cfg)
  sweep = make_sweep(HParams(eta=1.0, eta_explore=1.0, gamma=0.9, sigma=0.1, tol=0.05), seeds=[0, 1])
  meta = ck.run_meta(env, learner, cfg, sweep.host_hparams)
  temporary = ocp.path.atomicity.AtomicRenameTemporaryPath  # public: orbax's default on a local filesystem
  finalize = temporary.finalize
  async def paused_finalize(self, *a, **k):  # step 3 is fully written but not finalized (renamed) yet
    if self.get_final().name == "3":
      print("paused", flush=True)
      while not os.path.exists(go):
        time.sleep(0.05)
    return await finalize(self, *a, **k)
  temporary.finalize = paused_finalize
  c = ck.Checkpointer(directory, max_to_keep=5)
  state = jax.jit(jax.vmap(trainer.init))(sweep.keys, sweep.hparams)
  train_with_checkpoints(trainer, state, sweep.hparams, 4, 1, c, meta=meta,
                            callback=lambda info: print("saved", info.iteration, flush=True))
  c.close()
  print("done", flush=True)
""")

SECOND = textwrap.dedent("""
  import sys
  from dpp_jax import checkpoint as ck
  try:
    ck.Checkpointer(sys.argv[1])
  except ck.CheckpointLockedError as e:
    print(e)
    sys.exit(7)
  print("opened")
""")


def test_a_second_writer_process_is_refused_and_the_live_run_survives(tmp_path):
  """Two processes, one directory: while the live run is in the middle of a save (its step
  3 written into a temporary directory, not yet renamed), a second writer is refused with
  a clear error before it touches anything; the live run then finishes and every step restores."""
  live_py, second_py = tmp_path / "live.py", tmp_path / "second.py"
  live_py.write_text(LIVE.format(tests=TESTS))
  second_py.write_text(SECOND)
  directory, go = tmp_path / "ckpt", tmp_path / "go"
  proc = subprocess.Popen([sys.executable, str(live_py), str(directory), str(go)], stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True)
  try:
    lines = []
    while not lines or lines[-1] != "paused":
      line = proc.stdout.readline()
      assert line, proc.stderr.read()[-3000:]
      lines.append(line.strip())
    assert lines == ["saved 1", "saved 2", "paused"]
    unfinished = [t.get().name for t in ocp.path.step.all_temporary_paths(directory) if t.get_final().name == "3"]
    assert len(unfinished) == 1
    second = subprocess.run([sys.executable, str(second_py), str(directory)], capture_output=True, text=True, timeout=120)
    assert second.returncode == 7, second.stdout + second.stderr[-2000:]
    assert "is in use by another writer" in second.stdout and str(directory) in second.stdout
    with pytest.raises(ck.CheckpointLockedError, match="in use by another writer"):  # this process too
      ck.Checkpointer(directory)
    reader = ck.Checkpointer(directory, read_only=True)  # readers are let in and change nothing
    assert reader.all_steps() == [1, 2]
    reader.close()
    assert os.listdir(directory).count(unfinished[0]) == 1  # the live run's save is untouched
    go.touch()
    out, err = proc.communicate(timeout=120)
  finally:
    if proc.poll() is None:
      proc.kill()
      proc.communicate()
  assert proc.returncode == 0, err[-3000:]
  assert out.split() == ["saved", "3", "saved", "4", "done"]
  c = ck.Checkpointer(directory)  # the lock went with the live process
  assert c.all_steps() == [1, 2, 3, 4]
  env = LineWorld()
  learner = kdpp(env.spec, capacity=16)
  cfg = TrainConfig(iterations=4, rollouts=2, steps=5)
  trainer = make_trainer(env, learner, cfg)
  sweep = make_sweep(HParams(eta=1.0, eta_explore=1.0, gamma=0.9, sigma=0.1, tol=0.05), seeds=[0, 1])
  meta = ck.run_meta(env, learner, cfg, sweep.host_hparams)
  for step in (3, 4):
    restored = c.restore(ck.abstract_state(trainer, sweep.keys, sweep.hparams, batched=True), meta, step=step)
    assert restored.step == step and restored.skipped == ()
  c.close()
