"""`dpp-train`: learning runs and vmapped sweeps from the command line.

A comma-separated value (``--eta 0.001,0.01,0.1``) makes the Cartesian grid of all given
lists; every grid point runs with every seed, all in one vmapped program. The run is
executed in chunks of ``--checkpoint-every`` iterations, each a call of the same compiled
program; between chunks a progress bar (on a terminal; one printed line per iteration
otherwise, or with ``--no-progress``) shows iterations done, the mean test reward and the
ETA, and with ``--checkpoint-dir`` the state is saved (orbax; ``--resume`` continues from
the newest good checkpoint, see docs/guide/checkpoints.md). Writes ``OUT/metrics.csv`` (one row
per run × iteration), ``OUT/learning_curve.png``, and ``OUT/summary.json``. Exits with
status 3 (and says so) if any run produced NaN/Inf, 2 on bad input or a checkpoint that
does not match the settings, 4 when a checkpoint or the results cannot be written (a full
disk, a checkpoint directory removed while the run saves into it; the steps saved before
stand). One ``dpp-train`` at a time writes an ``--out`` directory: a second one started on
the same ``--out`` is refused (exit 2) while the first runs.

Everything that can be checked is checked before anything compiles (exit 2, one line
``dpp-train: error: ...``): hyperparameters in the run's dtype (float32 unless x64),
their shapes against the environment, seeds (uint32), empty or duplicate list items,
flags that do not apply to the chosen environment, hyperparameter flags the chosen learner
does not read, the estimated memory (`resources.learner_run_bytes`) against what is
available, that ``--out`` and ``--checkpoint-dir`` are writable directories, and that
``--out`` holds no earlier run's metrics.csv (``--overwrite`` replaces it).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import importlib
import os
import sys
import tempfile
import warnings
from typing import Any, NamedTuple

from dpp_jax.xla_flags import configure_cpu, enable_compilation_cache

configure_cpu()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from dpp_jax import checkpoint as ckpt  # noqa: E402
from dpp_jax import learners as learner_registry  # noqa: E402
from dpp_jax.chunked import train_with_checkpoints  # noqa: E402
from dpp_jax.hparams import HParams, check_hparams_shapes  # noqa: E402
from dpp_jax.learners.base import LOOP_FIELDS, check_swept_fields  # noqa: E402
from dpp_jax.recipe import build_learner, learner_options as recipe_learner_options, recipe_names, recipe_of  # noqa: E402
from dpp_jax.progress import LinePrinter, ProgressBar, wants_bar  # noqa: E402
from dpp_jax.resources import check_learner_run_fits  # noqa: E402
from dpp_jax.outputs import metrics_rows, plot_learning_curves, write_csv, write_json  # noqa: E402
from dpp_jax.success import first_success, success_ever, success_summary  # noqa: E402
from dpp_jax.sweep import SEED_LIMIT, make_sweep  # noqa: E402
from dpp_jax.train import DIVERGENCE_FACTOR, TrainConfig, make_trainer  # noqa: E402

HPARAM_FLAGS = {
  "eta": "eta",
  "eta-explore": "eta_explore",
  "gamma": "gamma",
  "sigma": "sigma",
  "tol": "tol",
  "state-bandwidth": "state_bandwidth",
  "action-bandwidth": "action_bandwidth",
  "beta": "beta",
  "learning-rate": "learning_rate",
}


# Flags that configure one environment only (build_env passes them to no other).
ENV_FLAGS = {"dof": "reacher", "angles": "reacher", "kinematics": "reacher", "actions": "reacher", "torques": "pendulum"}


def _float_list(text: str) -> list[float]:
  """Comma-separated numbers; an empty item (``0.1,,0.2``, a trailing comma) is an error."""
  items = text.split(",")
  if any(not v.strip() for v in items):
    raise argparse.ArgumentTypeError(f"empty item in the comma-separated list {text!r}")
  try:
    return [float(v) for v in items]
  except ValueError as e:
    raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from e


def _given_flags(argv) -> set:
  """The dests of the options given on the command line (not left at their defaults)."""
  parser = build_parser()
  for action in parser._actions:
    action.default = argparse.SUPPRESS
  return set(vars(parser.parse_args(argv)))


def _check_env_flags(env: str, given: set) -> None:
  """ValueError for a flag of another environment (it would be ignored silently)."""
  for flag, owner in ENV_FLAGS.items():
    if flag in given and env != owner:
      raise ValueError(f"--{flag} applies to --env {owner}, not to --env {env}")


def _check_seeds(offset: int, count: int) -> None:
  """ValueError unless the seeds offset .. offset + count - 1 are uint32."""
  if count < 1:
    raise ValueError(f"seeds={count} is out of range: allowed >= 1")
  if not 0 <= offset or offset + count > SEED_LIMIT:
    raise ValueError(f"seed-offset={offset} with seeds={count} is out of range: allowed 0 <= seed-offset and "
                     f"seed-offset + seeds <= 2**32 (uint32 PRNG seeds)")


def _probe_directory(flag: str, path: str) -> None:
  """Creates `path` if needed and writes and deletes a file in it; ValueError if it cannot."""
  if os.path.exists(path) and not os.path.isdir(path):
    raise ValueError(f"--{flag} {path} is a file, not a directory")
  try:
    os.makedirs(path, exist_ok=True)
    fd, probe = tempfile.mkstemp(prefix=".dpp-train-probe-", dir=path)
    os.close(fd)
    os.remove(probe)
  except OSError as e:
    raise ValueError(f"--{flag} {path} is not a writable directory: {e.strerror or e}") from e


def _check_outputs(args) -> None:
  """--out and --checkpoint-dir are writable directories; --out holds no earlier metrics.csv."""
  _probe_directory("out", args.out)
  if os.path.exists(os.path.join(args.out, "metrics.csv")) and not args.overwrite:
    raise ValueError(f"--out {args.out} already holds a run's metrics.csv: pass --overwrite to replace it, "
                     "or choose another --out")
  if args.checkpoint_dir:
    if args.resume and not os.path.isdir(args.checkpoint_dir):
      raise ValueError(f"--resume: no checkpoint in {os.path.abspath(args.checkpoint_dir)} (no such directory)")
    _probe_directory("checkpoint-dir", args.checkpoint_dir)


def _recipe_line(env_name: str, env, name: str) -> str:
  recipe = recipe_of(env, name)
  hp = " ".join(f"{k}={v:g}" for k, v in recipe.hparams.items())
  learner = " ".join(f"{k}={v}" for k, v in recipe.learner.items())
  flags = "".join(f" {flag}" for flag, on in (("keep_best", recipe.keep_best), ("x64", recipe.x64)) if on)
  return (f"  {env_name} {name}: {recipe.algo} T={recipe.iterations} I={recipe.rollouts} J={recipe.steps or env.spec.horizon} "
          f"{hp} {learner}{flags}")


def help_epilog() -> str:
  """The algorithms, environments and recipes (with their values) for ``--help``."""
  families = {
    "kernel dictionary (--capacity, --ridge, --prior, --regularizer; how it runs: --buckets, --column-block, --chunk-batches)": learner_registry.KERNEL_ALGOS,
    "RBF grid (--rbf-per-dim, --solver; ludpp/lulspi: --nearest, --active-capacity)": learner_registry.GRID_ALGOS,
    "neural (--learning-rate)": tuple(a for a in learner_registry.LEARNERS
                                      if a not in learner_registry.KERNEL_ALGOS + learner_registry.GRID_ALGOS),
  }
  lines = ["algorithms (--algo):"] + [f"  {', '.join(names)}: {what}" for what, names in families.items()]
  try:  # envs_mjx is the MuJoCo package; it is only named here, never required by dpp_jax
    envs_mjx = importlib.import_module("envs_mjx")
  except ImportError:
    return "\n".join(lines + ["", "environments: (envs_mjx is not installed)"])
  lines += ["", f"environments (--env): {', '.join(envs_mjx.registered_envs())}; reacher: --dof, --angles, "
            "--kinematics, --actions; pendulum: --torques", "",
            "recipes (--recipe, each environment's own: env.recipe(name); flags override them; the reacher's at "
            "--dof 5, relative angles):"]
  for env_name in envs_mjx.registered_envs():
    env = envs_mjx.make_env(env_name)
    for name in recipe_names(env):
      lines.append(_recipe_line(env_name, env, name))
  lines.append("  (the reacher's recommended row changes with --dof and --angles: envs_mjx/recipes.py; an env "
               "without recipes runs HParams() and TrainConfig() with J = its horizon)")
  return "\n".join(lines)


class _Parser(argparse.ArgumentParser):
  """Builds the epilog only when help is printed: it names envs_mjx's environments, and
  importing MuJoCo is not worth it for a run that fails on a bad flag."""

  def format_help(self) -> str:
    self.epilog = help_epilog()
    return super().format_help()


def _add_kernel_flags(p: argparse.ArgumentParser) -> None:
  """The kernel learners' static options: what they compute (`KERNEL_OPTIONS`) and how the
  fit runs (`KERNEL_EXECUTION_OPTIONS`, a `KernelExecution`: the same result up to rounding)."""
  p.add_argument("--capacity", type=int, help="kernel dictionary capacity C")
  p.add_argument("--ridge", choices=["feature", "sor"], help="KDPP ridge form")
  p.add_argument("--prior", choices=["zero", "mean", "min"], help="kernel learners: the value of Ψ away from data")
  p.add_argument("--regularizer", choices=["sigma2_n", "sigma2"],
                 help="kernel learners: ridge scale σ²·N (Alg. 4 line 13) or σ² (eqs. 5.1-5.3)")
  run = p.add_argument_group("kernel learners, how the fit runs (KernelExecution; the same result up to rounding)")
  run.add_argument("--buckets", type=int, help="smallest capacity bucket (default 1024; 0 runs every iteration at "
                   "C): the loop works at B, 4B, … slots while the dictionary fits; each bucket is one more copy "
                   "of the iteration to compile")
  run.add_argument("--column-block", type=int, help="kernel rows in blocks of this many slots, over the filled ones "
                   "only (default: 128 on the CPU, one block on a GPU; 0: one block)")
  run.add_argument("--chunk-batches", type=int, help="sum the reused samples in chunks of this many iterations' "
                   "batches (default: 2 on the CPU, 1 on a GPU)")


def build_parser() -> argparse.ArgumentParser:
  p = _Parser(prog="dpp-train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--env", default="reacher", help="environment (default: reacher)")
  p.add_argument("--dof", type=int, default=5, help="reacher degrees of freedom, 1..40 (default: 5)")
  p.add_argument("--angles", choices=["relative", "absolute"], default="relative", help="reacher angle convention")
  p.add_argument("--kinematics", choices=["mjx", "analytic"], default="mjx", help="reacher end-effector backend")
  p.add_argument("--actions", choices=["single_joint", "all_joints"], default="single_joint",
                 help="reacher action set: 4n+1 single-joint moves (§5.2.1) or 3^n all-joint moves (§4.2.2)")
  p.add_argument("--torques", choices=["three", "nine"], default="three",
                 help="pendulum torque set: {-1,0,1} (§3.3) or {-2,-1.5,...,2} (§4.2.1)")
  p.add_argument("--algo", default=None,
                 help=f"learner: {', '.join(learner_registry.LEARNERS)} (default: the recipe's)")
  p.add_argument("--recipe", default="recommended",
                 help="the environment's settings to start from (env.recipe(name); flags override; the list below)")
  p.add_argument("--iterations", "-T", type=int, help="T, learning iterations")
  p.add_argument("--rollouts", "-I", type=int, help="I, rollouts per iteration")
  p.add_argument("--steps", "-J", type=int, help="J, steps per rollout")
  p.add_argument("--seeds", type=int, default=4, help="number of seeds per grid point (seeds 0..S-1 + --seed-offset; default 4)")
  p.add_argument("--seed-offset", type=int, default=0,
                 help="first seed (default 0): choose settings on some seeds, report them on others")
  for flag, field in HPARAM_FLAGS.items():
    p.add_argument(f"--{flag}", type=_float_list, help=f"{field} (comma-separated list sweeps)")
  _add_kernel_flags(p)
  p.add_argument("--stop-at-success", action="store_true",
                 help="the thesis's protocol: a run keeps its state from its first successful test on")
  p.add_argument("--keep-best", action=argparse.BooleanOptionalAction, default=None,
                 help="keep the policy of the best test so far in the state and checkpoints (default: the recipe's)")
  p.add_argument("--rbf-per-dim", type=int, default=9, help="RBF-grid learners: centres per state dimension (default 9)")
  p.add_argument("--solver", choices=["primal", "dual"], default="primal",
                 help="sadpp/lspi/lspe: primal (M x M) or exact dual (N x N, any grid size, eq. 5.2); "
                      "ludpp/lulspi: the active block's solve, primal (cap x cap) or dual (N x N)")
  p.add_argument("--nearest", type=int, default=10, help="ludpp/lulspi: P_NNS nearest RBFs per new sample (eq. 4.5)")
  p.add_argument("--active-capacity", type=int, default=4096, help="ludpp/lulspi: active-set capacity")
  p.add_argument("--out", default="runs/latest", help="output directory (default: runs/latest)")
  p.add_argument("--overwrite", action="store_true", help="replace the metrics.csv of an earlier run in --out")
  p.add_argument("--quiet", action="store_true", help="print only the summary")
  p.add_argument("--no-progress", action="store_true",
                 help="print one line per iteration instead of the progress bar (also the default off a terminal)")
  p.add_argument("--checkpoint-dir", help="save a checkpoint after every chunk into this directory (docs/guide/checkpoints.md)")
  p.add_argument("--checkpoint-every", type=int,
                 help="iterations per compiled chunk and per checkpoint (default: 10 with --checkpoint-dir, else 1)")
  p.add_argument("--keep-checkpoints", type=int, default=3, help="newest checkpoints kept (default: 3)")
  p.add_argument("--resume", action="store_true",
                 help="continue from the newest good checkpoint in --checkpoint-dir (same settings; --iterations may grow)")
  p.add_argument("--compile-cache", metavar="DIR",
                 help="persistent XLA compilation cache (default: $DPP_JAX_COMPILATION_CACHE or ~/.cache/dpp_jax/xla): "
                      "a second run of the same shapes skips compilation")
  p.add_argument("--no-compile-cache", action="store_true", help="compile every program afresh")
  p.add_argument("--x64", action=argparse.BooleanOptionalAction, default=None,
                 help="run in float64 for this call (default: the recipe's; the reacher's from 10 DOF, where the "
                      "kernel solves are nearly singular in float32)")
  p.add_argument("--on-nan", choices=["continue", "stop"], default="continue",
                 help="when a run flags NaN/Inf: finish all runs (default) or stop at once, keeping the last good checkpoint")
  return p


def build_env(args):
  envs_mjx = importlib.import_module("envs_mjx")  # the only MuJoCo-importing package
  if args.env == "reacher":
    return envs_mjx.make_env("reacher", dof=args.dof, angles=args.angles, kinematics=args.kinematics,
                             actions=args.actions)
  if args.env == "pendulum":
    return envs_mjx.make_env("pendulum", torques=args.torques)
  return envs_mjx.make_env(args.env)


# The kernel learners' static options that flags of the same names (dashed) override: the
# algorithm's (KernelConfig) and how it runs (KernelConfig.execution, a KernelExecution).
KERNEL_OPTIONS = ("capacity", "ridge", "prior", "regularizer")
KERNEL_EXECUTION_OPTIONS = ("buckets", "column_block", "chunk_batches")


def learner_options(args, env, recipe, train_cfg) -> dict:
  """The static learner configuration: the recipe's, then the flags of the algorithm's family."""
  if args.algo not in learner_registry.KERNEL_ALGOS:
    for flag in KERNEL_OPTIONS + KERNEL_EXECUTION_OPTIONS:
      if getattr(args, flag) is not None:
        raise ValueError(f"--{flag.replace('_', '-')} applies to the kernel learners ({', '.join(learner_registry.KERNEL_ALGOS)}), "
                         f"not to {args.algo}")
  if args.algo in learner_registry.GRID_ALGOS:
    options = dict(rbf_per_dim=args.rbf_per_dim)
    if args.algo in ("ludpp", "lulspi"):
      options.update(num_nearest=args.nearest, capacity=args.active_capacity, solver=args.solver)
    else:
      options["solver"] = args.solver
      if args.solver == "dual":
        options["capacity"] = train_cfg.buffer_capacity
    return options
  options = recipe_learner_options(recipe, args.algo)
  for name in KERNEL_OPTIONS:
    if getattr(args, name) is not None:
      options[name] = getattr(args, name)
  execution = {name: getattr(args, name) for name in KERNEL_EXECUTION_OPTIONS if getattr(args, name) is not None}
  if execution:
    base = options.get("execution", learner_registry.KernelExecution())
    options["execution"] = dataclasses.replace(base, **execution)
  return options


MEMORY_HINT = ("lower --iterations/--rollouts/--steps, --capacity (the grid learners: --rbf-per-dim, "
               "--active-capacity) or the number of runs")


def _check_read_flags(learner, args) -> None:
  """ValueError for a hyperparameter flag the learner never reads (its value would be
  ignored silently); a grid over one is refused by `check_swept_fields` before this."""
  if learner.hparam_fields is None:
    return
  used = set(learner.hparam_fields) | set(LOOP_FIELDS)
  for flag, field in HPARAM_FLAGS.items():
    values = getattr(args, field)
    if values is not None and field not in used:
      raise ValueError(f"--{flag} {','.join(f'{v:g}' for v in values)}: {learner.name} does not read {field} "
                       f"(it reads {', '.join(sorted(used))}); the flag would be ignored")


class _Run(NamedTuple):
  """What one `dpp-train` call trains, built and checked before anything compiles."""

  recipe: Any
  train_cfg: TrainConfig
  sweep: Any
  env: Any
  learner: Any


def _hparam_grid(args, base: HParams) -> tuple[HParams, dict]:
  """(base, grid): a flag with one value replaces the recipe's; a comma list is swept."""
  grid = {}
  for field in HPARAM_FLAGS.values():
    values = getattr(args, field)
    if values is None:
      continue
    if len(values) == 1:
      base = base._replace(**{field: values[0]})
    else:
      grid[field] = values
  return base, grid


def _prepare(args, argv) -> _Run:
  """Every check of the arguments, the environment, the learner and the run's memory.

  Raises ValueError / TypeError with the message `main` prints; nothing is compiled yet."""
  _check_env_flags(args.env, _given_flags(argv))
  env = build_env(args)
  recipe = recipe_of(env, args.recipe)
  if args.algo is None:
    args.algo = recipe.algo
  given = dict(iterations=args.iterations, rollouts=args.rollouts, steps=args.steps)
  sizes = dict(iterations=recipe.iterations, rollouts=recipe.rollouts, steps=recipe.steps or env.spec.horizon)
  sizes.update({k: v for k, v in given.items() if v is not None})
  train_cfg = TrainConfig(**sizes, stop_at_success=args.stop_at_success or recipe.stop_at_success,
                          keep_best=recipe.keep_best if args.keep_best is None else args.keep_best)
  base, grid = _hparam_grid(args, HParams(**recipe.hparams))
  _check_seeds(args.seed_offset, args.seeds)
  sweep = make_sweep(base, range(args.seed_offset, args.seed_offset + args.seeds), grid)
  check_hparams_shapes(sweep.hparams, env.spec, batch_shape=(sweep.size,))
  if args.algo not in learner_registry.LEARNERS:
    raise ValueError(f"unknown algo {args.algo!r}; available: {', '.join(learner_registry.LEARNERS)}")
  learner = build_learner(env, args.algo, learner_options(args, env, recipe, train_cfg))
  check_swept_fields(learner, grid)
  _check_read_flags(learner, args)
  check_learner_run_fits(env.spec, learner, train_cfg, runs=sweep.size, hint=MEMORY_HINT)
  _check_outputs(args)
  return _Run(recipe, train_cfg, sweep, env, learner)


def _precision_note(args, run: _Run) -> str | None:
  """A note when the recipe was chosen in float64 and this call runs in float32, else None."""
  if not run.recipe.x64 or jnp.result_type(float) == jnp.float64:
    return None
  return (f"float32, while the {args.recipe} recipe of {run.env.spec.name} was chosen in float64: its nearly "
          f"singular kernel solves round differently in float32 and learn less ({run.recipe.source}); "
          "drop --no-x64 to run it in float64")


def _announce(args, run: _Run, checkpointer, resumed) -> None:
  if args.quiet:
    return
  cfg = run.train_cfg
  print(f"dpp-train: {run.learner.name} on {run.env.spec.name}, recipe {args.recipe}, {run.sweep.size} run(s) "
        f"(T={cfg.iterations}, I={cfg.rollouts}, J={cfg.steps}), devices: {jax.devices()}")
  if resumed is not None:
    print(f"dpp-train: resuming from iteration {resumed.step} in {checkpointer.directory}")
  note = _precision_note(args, run)
  if note:
    print(f"dpp-train: note: {note}", file=sys.stderr)
  print("dpp-train: compiling the training program (XLA); the first progress comes after it", flush=True)


def _train(args, run: _Run, trainer, chunk, checkpointer, meta, resumed):
  """(metrics, seconds, NonFiniteError or None): the whole run, resumed where it stopped."""
  T, start = run.train_cfg.iterations, 0 if resumed is None else resumed.step
  progress = None
  if not args.quiet:
    bar = not args.no_progress and wants_bar(sys.stderr)
    progress = ProgressBar(T, initial=start, desc="dpp-train") if bar else LinePrinter()
  if resumed is None:
    state, history, seconds = jax.jit(jax.vmap(trainer.init))(run.sweep.keys, run.sweep.hparams), None, None
  else:
    state, history, seconds = resumed.state, resumed.metrics, resumed.seconds
  try:
    result = train_with_checkpoints(
      trainer, state, run.sweep.hparams, T, chunk, checkpointer, progress, meta=meta, metrics=history,
      seconds=seconds, on_nan=args.on_nan, donate=True)
    return result.metrics, result.seconds, None
  except ckpt.NonFiniteError as e:
    if e.metrics is None:
      raise
    return e.metrics, e.seconds, e
  finally:
    if progress is not None:
      progress.close()
    if checkpointer is not None:
      checkpointer.close()


def _summary(args, run: _Run, metrics, seconds, checkpointer, resumed) -> dict:
  """summary.json's content: the run's configuration and its success rates."""
  learner, success = run.learner, np.asarray(metrics["success"], bool)
  ever, first = success_ever(success), first_success(success)
  summary = {
    "algo": learner.name, "env": run.env.spec.name, "recipe": args.recipe,
    "train_config": dataclasses.asdict(run.train_cfg), "learner_config": dataclasses.asdict(learner.config),
    "runs": run.sweep.size, "seconds": seconds[-1], "dtype": str(jnp.result_type(float)),
    "success_ever_rate": float(ever.mean()), "success_final_rate": float(success[:, -1].mean()),
    "first_success_iteration_mean": float(first[ever].mean()) if ever.any() else None,
    "final_test_reward_mean": float(np.asarray(metrics["test_reward"])[:, -1].mean()),
    "nan_runs": int(np.asarray(metrics["nan"], bool).any(axis=1).sum()),
    "diverged_runs": int(np.asarray(metrics["diverged"], bool).any(axis=1).sum()) if "diverged" in metrics else 0,
    "iterations_done": int(seconds.shape[0]),
    "checkpoint_dir": None if checkpointer is None else checkpointer.directory,
    "resumed_from": None if resumed is None else resumed.step,
    # The thesis's statistic beside ours: its curve under the stopping protocol, the pooled
    # rate's interval and the band of 10-run rates (dpp_jax.success).
    "success_statistics": success_summary(metrics),
  }
  if "best_success" in metrics:
    summary["best_policy_success_final_rate"] = float(np.asarray(metrics["best_success"], bool)[:, -1].mean())
  if "dictionary_size" in metrics:
    summary["final_dictionary_size_mean"] = float(np.asarray(metrics["dictionary_size"])[:, -1].mean())
    summary["dictionary_full_runs"] = int(np.asarray(metrics["dictionary_full"], bool).any(axis=1).sum())
  if "active_full" in metrics:  # LUDPP / LU-LSPI: the active set's capacity
    summary["active_set_full_runs"] = int(np.asarray(metrics["active_full"], bool).any(axis=1).sum())
  return summary


def _write_outputs(args, run: _Run, metrics, seconds) -> None:
  """metrics.csv and learning_curve.png in --out."""
  hp_columns = {f: np.asarray(getattr(run.sweep.host_hparams, f)) for f in HParams._fields}
  hp_columns = {f: v if v.ndim == 1 else v.reshape(v.shape[0], -1)[:, 0] for f, v in hp_columns.items()}
  header, rows = metrics_rows(metrics, run.sweep.seeds, hp_columns, np.asarray(seconds))
  write_csv(os.path.join(args.out, "metrics.csv"), header, rows)
  labels = [", ".join(f"{k}={v:g}" for k, v in row.items()) or f"recipe {args.recipe}" for row in run.sweep.grid]
  plot_learning_curves(os.path.join(args.out, "learning_curve.png"), metrics, labels,
                       title=f"{run.learner.name} on {run.env.spec.name}",
                       success_threshold=run.env.spec.success_threshold)


def _report(args, run: _Run, summary: dict, stopped) -> int:
  """The closing lines (stdout; warnings and errors on stderr) and the exit code."""
  print(f"dpp-train: success ever {summary['success_ever_rate']:.0%}, at the final iteration "
        f"{summary['success_final_rate']:.0%}; wrote {args.out}/metrics.csv, learning_curve.png and "
        f"summary.json ({summary['seconds']:.1f}s)")
  stats = summary["success_statistics"]
  if stats["group_band"] is not None:
    low, high = stats["group_band"]
    print(f"dpp-train: a group of {stats['group']} of these runs (the thesis's repetitions) succeeds "
          f"in {stats['group_median']:.0%} (median; 10-90 % band {low:.0%}-{high:.0%})")
  if "best_policy_success_final_rate" in summary:
    print(f"dpp-train: the best-policy snapshot (--keep-best, TrainState.best) succeeds in "
          f"{summary['best_policy_success_final_rate']:.0%} of runs at the last iteration")
  capacity = getattr(run.learner.config, "capacity", None)
  if summary.get("dictionary_full_runs"):
    print(f"dpp-train: warning: the dictionary filled up (capacity {capacity}) in "
          f"{summary['dictionary_full_runs']} run(s); later candidates were not added", file=sys.stderr)
  if summary.get("active_set_full_runs"):
    print(f"dpp-train: warning: the active set filled up (--active-capacity {capacity}) in "
          f"{summary['active_set_full_runs']} run(s); later RBFs were not activated", file=sys.stderr)
  if summary.get("diverged_runs"):
    print(f"dpp-train: warning: the regression targets diverged in {summary['diverged_runs']} run(s): they left "
          f"{DIVERGENCE_FACTOR:g}× the range the recursion can produce (the 'diverged' column of metrics.csv; "
          f"dpp_jax.train.target_divergence)", file=sys.stderr)
  if stopped is not None:
    print(f"dpp-train: error: {stopped}", file=sys.stderr)
  if summary["nan_runs"]:
    print(f"dpp-train: error: NaN/Inf appeared in {summary['nan_runs']} run(s) "
          f"(see the 'nan' column of metrics.csv); their results are not valid", file=sys.stderr)
  return 3 if (summary["nan_runs"] or stopped is not None) else 0


def main(argv=None) -> int:
  """`dpp-train`: check everything, train (resuming from checkpoints), write and report.

  Exit codes: 0 success, 2 invalid arguments (nothing compiled), 3 NaN/Inf in a run, 4 a
  checkpoint or the results could not be written."""
  args = build_parser().parse_args(argv)
  # x64 for this call only (a scoped config, not a global switch), from before any array
  # exists: the hyperparameters are checked in the run's dtype.
  with jax.enable_x64(True) if _wants_x64(args) else contextlib.nullcontext():
    return _main(args, argv)


def _wants_x64(args) -> bool:
  """--x64 / --no-x64, else the recipe's `x64` (False where the environment cannot be
  built: `_prepare` then reports why)."""
  if args.x64 is not None:
    return args.x64
  try:
    return recipe_of(build_env(args), args.recipe).x64
  except (ValueError, TypeError):
    return False


def _main(args, argv) -> int:
  try:
    run = _prepare(args, argv)
  except (ValueError, TypeError) as e:
    print(f"dpp-train: error: {e}", file=sys.stderr)
    return 2
  try:
    out_lock = _lock_out(args)
  except (ValueError, ckpt.CheckpointError) as e:
    print(f"dpp-train: error: {e}", file=sys.stderr)
    return 2
  try:
    return _train_and_report(args, run)
  finally:
    out_lock.release()


def _lock_out(args) -> ckpt.DirectoryLock:
  """--out's writer lock, held for the run (one dpp-train per --out), and the output checks
  again under it: a run that held it until just now has left its metrics.csv."""
  lock = ckpt.DirectoryLock(args.out, what="--out", role="dpp-train --out")
  try:
    _check_outputs(args)
  except BaseException:
    lock.release()
    raise
  return lock


def _train_and_report(args, run: _Run) -> int:
  """Everything after the checks, with --out locked: train, write the outputs, report."""
  if not args.no_compile_cache:
    try:
      enable_compilation_cache(args.compile_cache)
    except OSError as e:  # an unwritable cache slows the run down, it does not stop it
      print(f"dpp-train: warning: no compilation cache ({e}); compiling afresh", file=sys.stderr)
  try:
    trainer = make_trainer(run.env, run.learner, run.train_cfg, check_memory=False)  # _prepare checked all runs
  except (ValueError, TypeError) as e:
    print(f"dpp-train: error: {e}", file=sys.stderr)
    return 2
  try:
    chunk, checkpointer, meta, resumed = _setup_checkpoints(args, run.env, run.learner, trainer, run.train_cfg,
                                                            run.sweep)
  except (ValueError, FileNotFoundError, ckpt.CheckpointError) as e:
    print(f"dpp-train: error: {e}", file=sys.stderr)
    return 2
  os.makedirs(args.out, exist_ok=True)
  _announce(args, run, checkpointer, resumed)
  for step, reason in () if resumed is None else resumed.skipped:
    print(f"dpp-train: warning: skipped damaged checkpoint step {step}: {reason}", file=sys.stderr)
  try:
    metrics, seconds, stopped = _train(args, run, trainer, chunk, checkpointer, meta, resumed)
  except ckpt.CheckpointError as e:  # a full disk, the directory removed: the steps saved before stand
    print(f"dpp-train: error: {e}", file=sys.stderr)
    return 4
  summary = _summary(args, run, metrics, seconds, checkpointer, resumed)
  try:
    _write_outputs(args, run, metrics, seconds)
    write_json(os.path.join(args.out, "summary.json"), summary)
  except OSError as e:
    print(f"dpp-train: error: cannot write the results in --out {args.out}: {e.strerror or e}", file=sys.stderr)
    return 4
  return _report(args, run, summary, stopped)


def _setup_checkpoints(args, env, learner, trainer, train_cfg, sweep):
  """(chunk, Checkpointer or None, meta, Restored or None) from the checkpoint flags.

  Raises ValueError / FileNotFoundError / CheckpointError with a message for the user.
  """
  chunk = args.checkpoint_every
  if chunk is None:
    chunk = 10 if args.checkpoint_dir else 1
  if chunk < 1:
    raise ValueError(f"checkpoint-every={chunk} is out of range: allowed >= 1")
  if args.keep_checkpoints < 1:
    raise ValueError(f"keep-checkpoints={args.keep_checkpoints} is out of range: allowed >= 1")
  if args.resume and not args.checkpoint_dir:
    raise ValueError("--resume needs --checkpoint-dir")
  env_options = {"env": args.env}
  if args.env == "reacher":
    env_options.update(dof=args.dof, angles=args.angles, kinematics=args.kinematics)
  meta = ckpt.run_meta(env.spec, learner, train_cfg, sweep.host_hparams, seeds=sweep.seeds.tolist(), grid=sweep.grid,
                       env_options=env_options)
  if not args.checkpoint_dir:
    return chunk, None, meta, None
  checkpointer = ckpt.Checkpointer(args.checkpoint_dir, max_to_keep=args.keep_checkpoints)
  latest = checkpointer.latest_step()
  if not args.resume:
    if latest is not None:
      checkpointer.close()
      raise ValueError(f"{checkpointer.directory} already holds checkpoints (newest: iteration {latest}); "
                       "pass --resume to continue that run, or choose another --checkpoint-dir")
    return chunk, checkpointer, meta, None
  if latest is None:
    checkpointer.close()
    raise FileNotFoundError(f"--resume: no checkpoint in {checkpointer.directory}")
  target = ckpt.abstract_state(trainer, sweep.keys, sweep.hparams, batched=True)
  try:
    with warnings.catch_warnings():
      warnings.simplefilter("ignore", RuntimeWarning)  # skipped steps are reported by main()
      resumed = checkpointer.restore(target, meta, fallback=True)
  except BaseException:
    checkpointer.close()
    raise
  return chunk, checkpointer, meta, resumed


if __name__ == "__main__":
  sys.exit(main())
