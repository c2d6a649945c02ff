"""Compile time per program: the size of each main program and what it costs to compile.

Each row is one program as the project runs it, ``jax.jit(jax.vmap(train)).lower(keys,
hparams)`` over a few runs, then ``.compile()``, with JAX's persistent compilation cache
off. Reported: the StableHLO text (characters of ``lowered.as_text()``, and its op
count), the optimized HLO's instruction count (``compiled.as_text()``), lower and compile
seconds (median of ``--repeat``), and where asked (``--run``) the seconds of one call of the
same program built for ``--run-iterations`` iterations (early iterations: the reuse buffer
is still small). The program's size does not depend on T, so the size rows use the
recipe's T.

  python -m scripts.bench.compile_budget                                  # every row, this machine
  python -m scripts.bench.compile_budget --rows readme,reacher-5 --repeat 3 --json runs/compile_budget.json
  python -m scripts.bench.compile_budget --rows readme --variants step_inline,base,buckets=0 --breakdown --repeat 3
  python -m scripts.bench.compile_budget --record-sizes                   # tests/data/program_sizes.json

Rows (`ROWS`): the README main job (``dpp-train --dof 2``: the 2-DOF recipe, MJX
kinematics, 4 runs), the reacher's recommended recipes at 5/10/20/40 DOF (relative angles,
analytic kinematics, 4 runs, float64 where the recipe was chosen in it), KLSPI and KLSPE
on the 10-DOF recipe, the bottle cap and the finger (their recipes, 4 runs) and the η×TOL
sweep of notebooks/sweep_eta_tol.ipynb (the 5-DOF recipe, 3×3 grid × 2 seeds).

`--breakdown` attributes the optimized HLO's instructions to the step of the iteration
that emitted them (`phase_of`: exploration rollouts, fit, greedy test, ... from the stack
frames XLA keeps in the HLO's metadata); `--variants` builds each row again with one
change (`VARIANTS`: without capacity buckets, ...; `LOOP_VARIANTS`: the loop's code as it
was before a change, ``step_inline``), and ``--repeat`` interleaves the rows' compiles.

`--record-sizes` writes the StableHLO sizes of `SIZE_PROGRAMS` (small programs that lower
in seconds) that tests/test_program_size.py holds the code to.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import dataclasses
import json
import linecache
import os
import re
import statistics
import time
from importlib import metadata
from typing import Any, Callable, NamedTuple

from dpp_jax.xla_flags import configure_cpu

configure_cpu()

import jax  # noqa: E402

import dpp_jax  # noqa: E402
import envs_mjx  # noqa: E402
from dpp_jax.learners import KernelExecution  # noqa: E402
from dpp_jax.outputs import device_name, write_json  # noqa: E402
from dpp_jax.recipe import recipe_of  # noqa: E402
from dpp_jax.sweep import make_sweep  # noqa: E402
from dpp_jax.train import make_train  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SIZES_PATH = os.path.join(ROOT, "tests", "data", "program_sizes.json")
SIZE_MARGIN = 0.10  # tests/test_program_size.py fails above recorded × (1 + margin)
RUNS = 4


class Program(NamedTuple):
  """One row: ``build(iterations)`` makes its ``train`` (T = the recipe's for None);
  `sweep` holds its runs' keys and hyperparameters; `x64` the dtype it runs in; `context`
  the context it is traced in (a variant of the loop's code, `LOOP_VARIANTS`)."""

  name: str
  build: Callable[[int | None], Callable]
  sweep: Any
  x64: bool
  info: dict
  context: Callable[[], Any] = contextlib.nullcontext


# ----------------------------------------------------------------------------- the programs


def recipe_program(name: str, env, *, algo: str | None = None, recipe=None, seeds=range(RUNS), grid=None,
                   variant: str = "base") -> Program:
  """The program of `env`'s recommended recipe (or `recipe`), learner `algo`, `variant`."""
  recipe = recipe_of(env) if recipe is None else recipe
  env, recipe, context = apply_variant(variant, env, recipe)
  x64 = bool(recipe.x64)
  with jax.enable_x64(x64):
    learner, config, hparams = dpp_jax.from_recipe(env, recipe, algo=algo)
    sweep = make_sweep(hparams, seeds=seeds, grid=grid)

  def build(iterations=None):
    cfg = config if iterations is None else dataclasses.replace(config, iterations=iterations)
    return make_train(env, learner, cfg)

  plan = learner.capacity
  info = dict(env=env.spec.name, algo=algo or recipe.algo, runs=sweep.size, iterations=config.iterations,
              rollouts=config.rollouts, steps=config.steps, dtype="float64" if x64 else "float32",
              capacity=getattr(getattr(learner, "config", None), "capacity", None),
              ladder=list(plan.ladder) if plan is not None else None, keep_best=config.keep_best,
              stop_at_success=config.stop_at_success, variant=variant)
  return Program(name if variant == "base" else f"{name}+{variant}", build, sweep, x64, info, context)


def reacher(dof: int, **kwargs):
  return envs_mjx.make_env("reacher", dof=dof, kinematics="analytic", **kwargs)


ROWS: dict[str, Callable[[str], Program]] = {
  # README's main job, `dpp-train --dof 2`: the CLI's defaults (MJX kinematics), 4 seeds.
  "readme": lambda v: recipe_program("readme", envs_mjx.make_env("reacher", dof=2), variant=v),
  **{f"reacher-{n}": (lambda n: lambda v: recipe_program(f"reacher-{n}", reacher(n), variant=v))(n)
     for n in (5, 10, 20, 40)},
  "klspi-10": lambda v: recipe_program("klspi-10", reacher(10), algo="klspi", variant=v),
  "klspe-10": lambda v: recipe_program("klspe-10", reacher(10), algo="klspe", variant=v),
  "cap": lambda v: recipe_program("cap", envs_mjx.make_env("bottle_cap"), variant=v),
  "finger": lambda v: recipe_program("finger", envs_mjx.make_env("finger"), variant=v),
  # notebooks/sweep_eta_tol.ipynb's grid on the 5-DOF recipe (the notebook shortens T).
  "sweep-5": lambda v: recipe_program("sweep-5", reacher(5), seeds=range(2), variant=v,
                                      grid={"eta": [0.001, 0.01, 0.1], "tol": [0.05, 0.2, 1.0]}),
}
CHEAP_ROWS = ("readme", "reacher-5", "finger", "sweep-5")  # `--run` default on the CPU


def apply_variant(variant: str, env, recipe):
  """(env, recipe, context) of `variant` (`VARIANTS`, `LOOP_VARIANTS`)."""
  if variant in LOOP_VARIANTS:
    return env, recipe, LOOP_VARIANTS[variant]
  if variant not in VARIANTS:
    raise ValueError(f"unknown variant {variant!r}; known: {', '.join(VARIANTS)}, {', '.join(LOOP_VARIANTS)}")
  return (*VARIANTS[variant](env, recipe), contextlib.nullcontext)


# One change to the recipe or the env: (env, recipe) -> (env, recipe).
VARIANTS: dict[str, Callable] = {
  "base": lambda env, r: (env, r),
  "buckets=0": lambda env, r: (env, dataclasses.replace(r, learner=dict(r.learner, execution=KernelExecution(buckets=0)))),
  "buckets=256": lambda env, r: (env, dataclasses.replace(r, learner=dict(r.learner, execution=KernelExecution(buckets=256)))),
  "keep_best=0": lambda env, r: (env, dataclasses.replace(r, keep_best=False)),
  "stop_at_success=1": lambda env, r: (env, dataclasses.replace(r, stop_at_success=True)),
  "successor_rows=0": lambda env, r: (env, dataclasses.replace(r, learner=dict(r.learner, execution=KernelExecution(successor_rows=False)))),
  "kinematics=analytic": lambda env, r: (dataclasses.replace(env, kinematics="analytic"), r),  # the reacher only
}


@contextlib.contextmanager
def _step_inline():
  """The loop as before `train.step_traced_once`: the env's step traced at every rollout."""
  from dpp_jax import train

  saved = train.step_traced_once
  train.step_traced_once = lambda env: env
  try:
    yield
  finally:
    train.step_traced_once = saved


# One change to the loop's code, as a context the program is traced in.
LOOP_VARIANTS: dict[str, Callable] = {"step_inline": _step_inline}


def tiny(recipe, capacity: int = 64, **learner):
  """`recipe` at T = 2, I = 2, J = 8, capacity C and the `learner` options (a program of
  the same structure as the recipe's, other shapes)."""
  options = dict(recipe.learner, **learner)
  if "capacity" in options:
    options["capacity"] = capacity
  return dataclasses.replace(recipe, iterations=2, rollouts=2, steps=8, learner=options)


def _tiny_program(name: str, env, algo=None, **tiny_options):
  return recipe_program(name, env, algo=algo, recipe=tiny(recipe_of(env), **tiny_options))


# Programs whose StableHLO size tests/test_program_size.py pins: they lower in seconds. The
# README job at its own size (the program users run first); the others at tiny sizes (the
# structure, not the shapes, sets the size).
SIZE_PROGRAMS: dict[str, Callable[[], Program]] = {
  "readme": lambda: ROWS["readme"]("base"),
  "klspi-2": lambda: _tiny_program("klspi-2", envs_mjx.make_env("reacher", dof=2), "klspi"),
  "lspi-pendulum": lambda: _tiny_program("lspi-pendulum", envs_mjx.make_env("pendulum"), "lspi"),
  # two capacity buckets (16, 64): the bucketed loop of the 10-DOF-and-up recipes
  "kdpp-5-buckets": lambda: _tiny_program("kdpp-5-buckets", reacher(5), capacity=64,
                                              execution=KernelExecution(buckets=16)),
}


# ----------------------------------------------------------------------------- measuring


def lower(program: Program, iterations: int | None = None):
  """(lowered, trace seconds, lower seconds): ``jax.jit(jax.vmap(train))`` of a freshly built
  train, traced (Python, jaxpr) and lowered (StableHLO) apart."""
  with jax.enable_x64(program.x64), program.context():
    train = program.build(iterations)
    start = time.perf_counter()
    traced = jax.jit(jax.vmap(train)).trace(program.sweep.keys, program.sweep.hparams)
    middle = time.perf_counter()
    lowered = traced.lower()
    return lowered, middle - start, time.perf_counter() - middle


def stablehlo_size(lowered) -> dict:
  """Characters and op count of the StableHLO text (no debug locations: what
  tests/test_program_size.py pins)."""
  text = lowered.as_text()
  return dict(stablehlo_chars=len(text), stablehlo_ops=len(STABLEHLO_OP.findall(text)))


STABLEHLO_OP = re.compile(r"^\s*(?:%[\w#:, ]+ = )?\"?(?:stablehlo|chlo|func|mhlo)\.[a-z_]+", re.M)
HLO_COMPUTATION = re.compile(r"^(?:ENTRY )?%?([\w.\-]+) \(.*\{$")
HLO_INSTRUCTION = re.compile(r"^\s*(?:ROOT )?%?([\w.\-]+) = (.*)$")
HLO_OPCODE = re.compile(r"(?:^|[\]\}\)] )([a-z][a-z0-9\-]*)\(")
HLO_CALLED = re.compile(r"(?:calls|body|condition|to_apply|true_computation|false_computation)=%?([\w.\-]+)"
                        r"|branch_computations=\{([^}]*)\}")


class HloInstruction(NamedTuple):
  opcode: str
  frame: int | None  # stack frame id of its metadata (None: none)
  computation: str
  called: tuple  # the computations it calls (fusion, while, conditional, call, reduce, ...)


def hlo_instructions(text: str) -> list[HloInstruction]:
  """Every instruction of an optimized HLO module's text, fused computations included."""
  out, computation = [], None
  for line in text.splitlines():
    head = HLO_COMPUTATION.match(line)
    if head:
      computation = head.group(1)
      continue
    m = HLO_INSTRUCTION.match(line)
    if not m or computation is None:
      continue
    op = HLO_OPCODE.search(m.group(2))
    frame = re.search(r"stack_frame_id=(\d+)", line)
    called = []
    for single, several in HLO_CALLED.findall(line):
      called += [single] if single else [c.strip().lstrip("%") for c in several.split(",")]
    out.append(HloInstruction(op.group(1) if op else "?", int(frame.group(1)) if frame else None, computation,
                              tuple(called)))
  return out


def instruction_frames(instructions: list[HloInstruction]) -> list[int | None]:
  """Each instruction's stack frame: its own, else that of the first instruction that calls
  its computation (a fused computation's parameters and ops inherit the fusion's)."""
  caller = {}
  for ins in instructions:
    for c in ins.called:
      caller.setdefault(c, ins)
  memo: dict[str, int | None] = {}

  def computation_frame(name, depth=0):
    if name not in memo:
      memo[name] = None
      ins = caller.get(name)
      if ins is not None and depth < 64:
        memo[name] = ins.frame if ins.frame is not None else computation_frame(ins.computation, depth + 1)
    return memo[name]

  return [ins.frame if ins.frame is not None else computation_frame(ins.computation) for ins in instructions]


def stack_tables(text: str):
  """The HLO text's FileNames/FunctionNames/FileLocations/StackFrames tables:
  frame id -> ((file, function, line), parent frame id or 0)."""
  section, names, locations, frames = None, {"FileNames": {}, "FunctionNames": {}}, {}, {}
  for line in text.splitlines():
    s = line.strip()
    if s in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"):
      section = s
      continue
    if not s or section is None:
      section = None
      continue
    index, rest = s.split(" ", 1)
    if section in names:
      names[section][int(index)] = rest.strip('"')
      continue
    fields = dict(kv.split("=") for kv in rest.strip("{}").split())
    if section == "FileLocations":
      locations[int(index)] = (names["FileNames"][int(fields["file_name_id"])],
                               names["FunctionNames"][int(fields["function_name_id"])], int(fields["line"]))
    else:  # the printed parent is one more than the parent's id (0: none)
      frames[int(index)] = (locations[int(fields["file_location_id"])], int(fields["parent_frame_id"]) - 1)
  return frames


def frame_stack(frames, frame_id):
  """[(file, function, line)], innermost first."""
  out = []
  while frame_id and frame_id in frames:
    location, frame_id = frames[frame_id]
    out.append(location)
  return out


# The steps of `train.learn`, by the text of the line that calls them.
LEARN_PHASES = (("loop.collect(", "explore"), ("learner.fit(", "fit"), ("loop.evaluate(", "test"),
                ("add_to_buffer(", "buffer"), ("update_best(", "best"), ("hparams_violations(", "hparams check"),
                ("random.split(", "keys"), ("target_divergence(", "metrics"), ("iteration_metrics(", "metrics"),
                ("newest_rows(", "metrics"))
TRAIN_PHASES = {"hold_after_success": "hold", "loop_init": "init", "initial_state": "init", "initial_best": "init",
                "bucketed_run": "buckets", "_bucket_phase": "buckets", "_resize_run": "buckets", "_embed_run": "buckets"}


def phase_of(stack) -> str:
  """The step of the loop an instruction belongs to: the innermost `train.learn` call in
  its stack (`LEARN_PHASES`), else the innermost other function of train.py it runs in."""
  train_frames = [(fn, line, file) for file, fn, line in stack if file.endswith(os.path.join("dpp_jax", "train.py"))]
  for fn, line, file in train_frames:
    if fn == "learn":
      source = linecache.getline(file, line)
      return next((name for key, name in LEARN_PHASES if key in source), "learn (other)")
  for fn, _, _ in train_frames:
    if fn in TRAIN_PHASES:
      return TRAIN_PHASES[fn]
  return "loop" if train_frames else "(no frame)"


def bucket_of(stack) -> str:
  """Which copy of the iteration: a bucket phase of `train.bucketed_run`, or the full capacity."""
  return "bucket" if any(fn == "_bucket_phase" for _, fn, _ in stack) else "full"


def hlo_summary(text: str, breakdown: bool = False) -> dict:
  """Instruction count of an optimized HLO module; with `breakdown` also per opcode, per
  phase (`phase_of`) and per copy (`bucket_of`) of the iteration."""
  instructions = hlo_instructions(text)
  out = dict(hlo_instructions=len(instructions), hlo_while=sum(i.opcode == "while" for i in instructions),
             hlo_fusion=sum(i.opcode == "fusion" for i in instructions))
  if breakdown:
    frames = stack_tables(text)
    stacks = [frame_stack(frames, f) for f in instruction_frames(instructions)]
    out["hlo_by_opcode"] = dict(collections.Counter(i.opcode for i in instructions).most_common(25))
    out["hlo_by_phase"] = dict(collections.Counter(phase_of(s) for s in stacks).most_common())
    out["hlo_by_copy"] = dict(collections.Counter(bucket_of(s) for s in stacks if s))
    out["hlo_by_function"] = function_counts(stacks)
  return out


def function_counts(stacks, top: int = 80) -> dict:
  """The `top` library functions (dpp_jax/, envs_mjx/) by the instructions that ran in them,
  callees included (an instruction counts once per function on its stack)."""
  counts = collections.Counter()
  for stack in stacks:
    seen = {f"{fn} ({os.path.basename(file)})" for file, fn, _ in stack
            if f"{os.sep}dpp_jax{os.sep}" in file or f"{os.sep}envs_mjx{os.sep}" in file}
    counts.update(seen)
  return dict(counts.most_common(top))


def measure_once(program: Program, row: dict, *, first: bool, breakdown: bool = False, compile: bool = True,
                 dump: str | None = None) -> None:
  """One fresh trace, lowering and compile of `program`, its seconds appended to `row`'s
  lists; on the `first` also its sizes (and, with `dump`, its StableHLO with debug locations
  and its optimized HLO written into that folder)."""
  jax.clear_caches()
  lowered, seconds_trace, seconds_lower = lower(program)
  row.setdefault("trace_s_all", []).append(seconds_trace)
  row.setdefault("lower_s_all", []).append(seconds_lower)
  if first:
    row.update(stablehlo_size(lowered))
    if dump:
      _write(dump, program.name, "stablehlo.mlir", lowered.as_text(debug_info=True))
  if not compile:
    return
  start = time.perf_counter()
  compiled = lowered.compile()
  row.setdefault("compile_s_all", []).append(time.perf_counter() - start)
  if first:
    text = compiled.as_text()
    row.update(hlo_summary(text, breakdown))
    if dump:
      _write(dump, program.name, "hlo.txt", text)


def medians(row: dict) -> dict:
  """`row` with the median of each ``*_s_all`` list as ``*_s``."""
  for key in [k for k in row if k.endswith("_s_all")]:
    row[key[:-len("_all")]] = statistics.median(row[key])
  return row


def measure(program: Program, *, repeat: int = 1, breakdown: bool = False, run_iterations: int = 0,
            compile: bool = True, dump: str | None = None) -> dict:
  """One row: sizes, median trace, lower and compile seconds over `repeat` fresh lowerings,
  and the run seconds of `run_iterations` iterations (0: not run)."""
  row = dict(name=program.name, **program.info)
  for i in range(repeat):
    measure_once(program, row, first=i == 0, breakdown=breakdown, compile=compile, dump=dump)
  if run_iterations:
    row.update(run_program(program, run_iterations))
  return medians(row)


def _write(folder: str, name: str, suffix: str, text: str) -> None:
  os.makedirs(folder, exist_ok=True)
  with open(os.path.join(folder, f"{name.replace('=', '-').replace('+', '_')}.{suffix}"), "w") as f:
    f.write(text)


def run_program(program: Program, iterations: int) -> dict:
  """Seconds of one call of the program built for `iterations` iterations (the second
  call, after a first that also allocates), and its compile seconds."""
  lowered, _, _ = lower(program, iterations)
  start = time.perf_counter()
  compiled = lowered.compile()
  compile_s = time.perf_counter() - start
  with jax.enable_x64(program.x64):
    args = (program.sweep.keys, program.sweep.hparams)
    jax.block_until_ready(compiled(*args))
    start = time.perf_counter()
    jax.block_until_ready(compiled(*args))
  return dict(run_iterations=iterations, run_s=time.perf_counter() - start, run_compile_s=compile_s)


# ----------------------------------------------------------------------------- recorded sizes


def versions() -> dict:
  """What the StableHLO text depends on besides the code: jax, jaxlib, MuJoCo (MJX's
  lowering) and the backend."""
  return dict(jax=jax.__version__, jaxlib=metadata.version("jaxlib"), mujoco=metadata.version("mujoco"),
              platform=jax.default_backend())


def program_sizes(names=None) -> dict:
  """name -> StableHLO characters of `SIZE_PROGRAMS` (lowered only)."""
  out = {}
  for name in names or SIZE_PROGRAMS:
    lowered, _, _ = lower(SIZE_PROGRAMS[name]())
    out[name] = len(lowered.as_text())
  return out


def record_sizes(path: str = SIZES_PATH) -> dict:
  record = dict(versions(), margin=SIZE_MARGIN, stablehlo_chars=program_sizes(),
                note="StableHLO characters of scripts.bench.compile_budget.SIZE_PROGRAMS "
                     "(python -m scripts.bench.compile_budget --record-sizes); tests/test_program_size.py")
  os.makedirs(os.path.dirname(path), exist_ok=True)
  with open(path, "w") as f:
    json.dump(record, f, indent=2, sort_keys=True)
    f.write("\n")
  return record


# ----------------------------------------------------------------------------- the table


def print_table(rows: list[dict], device: str) -> None:
  print(f"\n{device}, jax {jax.__version__}")
  head = (f"{'program':<26} {'dtype':>7} {'B':>3} {'C':>5} {'ladder':>11} {'StableHLO chars':>15} {'ops':>6} "
          f"{'HLO instr':>9} {'trace s':>7} {'lower s':>7} {'compile s':>9} {'run s':>6}")
  print(head)
  for r in rows:
    ladder = "/".join(str(c) for c in r["ladder"]) if r.get("ladder") else "-"
    run = f"{r['run_s']:.2f}" if "run_s" in r else "-"
    compile_s = f"{r['compile_s']:.1f}" if "compile_s" in r else "-"
    print(f"{r['name']:<26} {r['dtype']:>7} {r['runs']:>3} {r.get('capacity') or '-':>5} {ladder:>11} "
          f"{r['stablehlo_chars']:>15,} {r['stablehlo_ops']:>6} {r.get('hlo_instructions', '-'):>9} "
          f"{r['trace_s']:>7.1f} {r['lower_s']:>7.1f} {compile_s:>9} {run:>6}")
  for r in rows:
    if "hlo_by_phase" in r:
      parts = ", ".join(f"{k} {v}" for k, v in r["hlo_by_phase"].items())
      print(f"  {r['name']}: HLO instructions by phase: {parts}; by copy: {r['hlo_by_copy']}")


def _names(text: str, known, what: str) -> list[str]:
  names = [n for n in text.split(",") if n]
  unknown = [n for n in names if n not in known]
  if unknown:
    raise SystemExit(f"--{what}: unknown {unknown}; known: {', '.join(known)}")
  return names


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--rows", default=",".join(ROWS), help=f"comma-separated rows (default all: {', '.join(ROWS)})")
  p.add_argument("--variants", default="base",
                 help=f"comma-separated variants of each row ({', '.join(list(VARIANTS) + list(LOOP_VARIANTS))})")
  p.add_argument("--repeat", type=int, default=1, help="fresh lowerings and compiles per row (median reported)")
  p.add_argument("--run", default=None,
                 help="rows to run for --run-iterations ('all', '' for none; default: "
                      f"{','.join(CHEAP_ROWS)} on the CPU, all on an accelerator)")
  p.add_argument("--run-iterations", type=int, default=3, help="iterations of the timed run (default 3; 0: no run)")
  p.add_argument("--lower-only", action="store_true", help="StableHLO sizes and lower seconds only")
  p.add_argument("--breakdown", action="store_true", help="HLO instructions per phase of the iteration and per opcode")
  p.add_argument("--json", help="write the rows to this JSON file")
  p.add_argument("--dump", help="write each program's StableHLO and optimized HLO texts into this folder")
  p.add_argument("--record-sizes", action="store_true",
                 help=f"write the sizes tests/test_program_size.py checks to {os.path.relpath(SIZES_PATH, ROOT)}")
  args = p.parse_args(argv)
  jax.config.update("jax_enable_compilation_cache", False)
  if args.record_sizes:
    record = record_sizes()
    print(json.dumps(record, indent=2, sort_keys=True))
    return 0
  if args.repeat < 1:
    raise SystemExit("--repeat must be >= 1")
  rows = _names(args.rows, ROWS, "rows")
  variants = _names(args.variants, {**VARIANTS, **LOOP_VARIANTS}, "variants")
  device = device_name()
  if args.run is None:
    run_rows = set(CHEAP_ROWS) if jax.default_backend() == "cpu" else set(ROWS)
  else:
    run_rows = set(ROWS) if args.run == "all" else set(_names(args.run, ROWS, "run"))
  programs = [ROWS[name](variant) for name in rows for variant in variants]
  results = [dict(name=p.name, **p.info) for p in programs]

  def save():
    if args.json:
      write_json(args.json, dict(device=device, **versions(), cpu_count=os.cpu_count(), load_average=os.getloadavg(),
                                 repeat=args.repeat, rows=results))

  # Repeats outermost: the rows' (and variants') compiles interleave, so a change in the
  # machine's load falls on all of them alike.
  for i in range(args.repeat):
    for program, row in zip(programs, results):
      measure_once(program, row, first=i == 0, breakdown=args.breakdown, compile=not args.lower_only, dump=args.dump)
      medians(row)
      print(json.dumps({k: v for k, v in row.items() if not k.startswith("hlo_by")}), flush=True)
      save()
  for program, row in zip(programs, results):
    if args.run_iterations and program.name.split("+")[0] in run_rows and not args.lower_only:
      row.update(run_program(program, args.run_iterations))
      print(json.dumps({k: row[k] for k in ("name", "run_iterations", "run_s", "run_compile_s")}), flush=True)
      save()
  print_table(results, device)
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
