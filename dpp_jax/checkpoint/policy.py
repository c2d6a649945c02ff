"""A learned policy on disk: save a run's final `TrainState`, restore it with what it needs.

One home for writing and reading a learned policy (the studies save their runs here, the
renderer and the docs' recipes read them back):

  save_policy(directory, env, learner, config, state, metrics, hparams, **extra)
  policy = restore_policy(directory, env_from_meta)     # env_from_meta: meta -> (env, params)
  psi = policy.learner.preferences(policy.learner_state, policy.hparams, obs)

A saved policy is a `Checkpointer` directory with one step (the iterations done),
whose meta is `run_meta(env, learner, config, hparams, **extra)`. `restore_policy`
rebuilds the learner (`learner_from_meta`), the `TrainConfig` and the hyperparameters
from that meta, rebuilds the meta from them and lets `Checkpointer.restore` compare it
with the saved one before it reads any array, so a changed library default fails loudly
(`CheckpointMismatchError`) instead of replaying another policy. The environment is the
caller's (`env_from_meta`, e.g. `scripts.studies.hand_tasks.env_from_meta`): this package
imports no MuJoCo.

A checkpoint of a sweep (a batched state, [B] runs) restores too: `run` picks one.
"""

from __future__ import annotations

import os
import shutil
from typing import Any, Callable, NamedTuple

import jax
import numpy as np

from dpp_jax import features
from dpp_jax.checkpoint.lock import HOLDER_FILE, DirectoryLock
from dpp_jax.checkpoint.manifest import run_meta
from dpp_jax.checkpoint.store import Checkpointer, Restored, abstract_state, state_step
from dpp_jax.hparams import HParams
from dpp_jax.learners import make_learner
from dpp_jax.sweep import make_sweep, select_run
from dpp_jax.train import TrainConfig, make_trainer


class Policy(NamedTuple):
  """A restored policy: what a greedy rollout needs, and where it came from.

  Attributes:
    env, env_params: from the caller's ``env_from_meta(meta)``.
    learner: rebuilt from the meta (`learner_from_meta`).
    hparams: the run's HParams as jnp arrays (one run's, also from a sweep).
    learner_state: the run's learner state.
    step: iterations done (the checkpoint step).
    metrics: name -> NumPy [step] metrics of the run's iterations.
    meta: the saved meta (JSON).
    run: the run picked from a sweep checkpoint (0 for a single run).
    runs: B of a sweep checkpoint, None for a single run.
    restored: the `Restored` (the whole state, a sweep's with its [B] axis).
  """

  env: Any
  env_params: Any
  learner: Any
  hparams: HParams
  learner_state: Any
  step: int
  metrics: dict
  meta: dict
  run: int
  runs: int | None
  restored: Restored


def _tuples(x):
  """JSON lists back into the nested tuples of a frozen config."""
  return tuple(_tuples(v) for v in x) if isinstance(x, list) else x


def learner_from_meta(spec, meta: dict):
  """Rebuilds the learner a checkpoint was written with from its saved meta."""
  # The execution settings (`ExecutionOptions` fields) do not change what the policy computes,
  # so the restored learner runs with this machine's defaults.
  execution = set(meta.get("execution") or [])
  options = {k: v for k, v in meta["learner_config"].items()
             if k != "type" and f"learner_config.{k}" not in execution}
  if isinstance(options.get("grid"), dict):
    options["grid"] = features.RBFGrid(**{k: _tuples(v) for k, v in options["grid"].items()})
  return make_learner(meta["algo"], spec, **options)


def runs_in_meta(meta: dict) -> int | None:
  """B of a batched (sweep) checkpoint, None for a single run: η is one number per run."""
  eta = (meta.get("hparams") or {}).get("eta")
  return len(eta) if isinstance(eta, list) else None


def save_policy(directory: str, env, learner, config: TrainConfig, state, metrics: dict, hparams: HParams, *,
                step: int | None = None, replace: bool = False, **extra) -> int:
  """Saves `state` (one run's, or a sweep's batched state) and its metrics as one step.

  Args:
    env: the env (or its spec) the run learned on; with `learner`, `config`, `hparams`
      (host values, per run for a sweep) and `extra` it makes the meta (`run_meta`).
    step: the checkpoint step; default the iterations the state has done.
    replace: empty `directory` first (a script's own output of an earlier run), under its
      writer lock; without it a directory that already holds a checkpoint is refused.

  Returns:
    The step saved.

  Raises:
    ValueError: `directory` already holds a checkpoint (and not `replace`).
    dpp_jax.checkpoint.CheckpointLockedError: another process writes `directory`.
  """
  meta = run_meta(env, learner, config, hparams, **extra)
  if os.path.lexists(directory) and not os.path.isdir(directory):
    raise ValueError(f"{directory} is a file, not a directory")
  os.makedirs(directory, exist_ok=True)
  with DirectoryLock(directory, role="save_policy"):  # held from before anything is removed to the save
    if replace:
      _empty(directory)
    with Checkpointer(directory, max_to_keep=1) as checkpointer:  # shares the lock
      if checkpointer.latest_step() is not None:
        raise ValueError(f"{directory} already holds a checkpoint: choose an empty directory")
      step = state_step(state) if step is None else step
      checkpointer.save(step, state, metrics, meta)
  return step


def _empty(directory: str) -> None:
  """Removes everything in `directory` but its lock's holder file (the caller holds the lock)."""
  for name in os.listdir(directory):
    path = os.path.join(directory, name)
    if name == HOLDER_FILE:
      continue
    if os.path.isdir(path) and not os.path.islink(path):
      shutil.rmtree(path)
    else:
      os.remove(path)


def restore_policy(directory: str, env_from_meta: Callable[[dict], tuple[Any, Any]], *, step: int | None = None,
                   run: int = 0) -> Policy:
  """The policy of run `run` of the checkpoint in `directory` (newest step by default).

  Args:
    env_from_meta: saved meta -> (env, env_params) of the run's environment.
    step: the checkpoint step (default: the newest).
    run: which run of a sweep checkpoint (ignored for a single run).

  The checkpointer is opened ``read_only``: the directory of a run that is still saving
  can be read (its newest finished step) without disturbing the step in progress.

  Raises:
    FileNotFoundError: no directory `directory`.
    ValueError: `run` is out of range, or what `env_from_meta` raises.
    dpp_jax.checkpoint.CheckpointError: as `Checkpointer.restore` (a meta that differs
      from the rebuilt one, damaged arrays, ...).
  """
  if not os.path.isdir(directory):  # a Checkpointer would create it
    raise FileNotFoundError(f"no checkpoint directory {directory}")
  with Checkpointer(directory, max_to_keep=None, read_only=True) as checkpointer:
    saved = checkpointer.read_meta(step)
    env, env_params = env_from_meta(saved)
    learner = learner_from_meta(env.spec, saved)
    config = TrainConfig(**saved["train_config"])
    host_hp = HParams(**{f: np.asarray(v, np.float64) for f, v in saved["hparams"].items()})
    meta = run_meta(env.spec, learner, config, host_hp, **saved["extra"])
    batch = runs_in_meta(saved)
    trainer = make_trainer(env, learner, config, env_params)
    hp = host_hp.as_arrays()
    if batch is None:
      keys = jax.random.PRNGKey(0)
    else:
      if not 0 <= run < batch:
        raise ValueError(f"run {run} is out of range: the checkpoint holds {batch} runs")
      keys = make_sweep(HParams(), seeds=range(batch)).keys
    target = abstract_state(trainer, keys, hp, batched=batch is not None)
    restored = checkpointer.restore(target, meta, step=step)
  if batch is None:
    state, metrics, run = restored.state, restored.metrics, 0
  else:
    state, hp = select_run(restored.state, run), select_run(hp, run)
    metrics = {k: v[run] for k, v in restored.metrics.items()}
  return Policy(env, env_params, learner, hp, state.learner_state, restored.step, metrics, saved, run, batch,
                restored)
