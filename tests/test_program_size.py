"""The main programs' size, held to a record (quick tier: lowering only, no compile).

A change that makes one of `scripts.bench.compile_budget.SIZE_PROGRAMS` lower to a StableHLO
text longer than its recorded size by more than the recorded margin fails here: a second
copy of the iteration, of a rollout or of an env step shows up as tens of per cent, while
a new metric or check costs a few. The record, tests/data/program_sizes.json, is written by
``python -m scripts.bench.compile_budget --record-sizes`` with the jax, jaxlib and MuJoCo
versions and the backend it lowered on; other versions lower to other text, so the test
skips there (re-record on the new version, from a checkout whose sizes passed on the old
one). The sizes are the same in every process (checked with two PYTHONHASHSEEDs).
"""

import json

import jax
import jax.numpy as jnp
import pytest

from scripts.bench import compile_budget

with open(compile_budget.SIZES_PATH) as f:
  RECORD = json.load(f)


def _other_versions() -> str | None:
  here = compile_budget.versions()
  for key in ("jax", "jaxlib", "mujoco", "platform"):
    if here[key] != RECORD[key]:
      return (f"program sizes were recorded with {key} {RECORD[key]}, this is {here[key]}: "
              "re-record with python -m scripts.bench.compile_budget --record-sizes")
  return None


def test_the_record_covers_every_size_program():
  assert sorted(RECORD["stablehlo_chars"]) == sorted(compile_budget.SIZE_PROGRAMS)


@pytest.mark.parametrize("name", sorted(compile_budget.SIZE_PROGRAMS))
def test_program_size_within_margin(name):
  reason = _other_versions()
  if reason:
    pytest.skip(reason)
  recorded, margin = RECORD["stablehlo_chars"][name], RECORD["margin"]
  size = compile_budget.program_sizes([name])[name]
  growth = size / recorded - 1
  assert size <= recorded * (1 + margin), (
    f"{name}: StableHLO {size:,} characters, {growth:+.1%} against the recorded {recorded:,} (margin "
    f"{margin:.0%}). Find what grew: python -m scripts.bench.compile_budget --rows ... --breakdown "
    "(HLO instructions per step of the iteration); if the growth is meant, re-record the sizes.")


def _inner(x):
  return jnp.sin(x)


def _outer(x):
  return _inner(x) * 2.0


def test_hlo_instructions_carry_their_python_stack():
  """The stack tables of an optimized HLO text read back innermost frame first (the
  breakdown's `phase_of` depends on it), and a fusion's instructions inherit its frame."""
  text = jax.jit(_outer).lower(jnp.ones(3)).compile().as_text()
  instructions = compile_budget.hlo_instructions(text)
  frames = compile_budget.stack_tables(text)
  stacks = [compile_budget.frame_stack(frames, f) for f in compile_budget.instruction_frames(instructions)]
  sines = [s for i, s in zip(instructions, stacks) if i.opcode == "sine"]
  assert sines, "no sine instruction in the optimized HLO"
  functions = [fn for _, fn, _ in sines[0]]
  assert functions[:2] == ["_inner", "_outer"]
  fused_parameters = [s for i, s in zip(instructions, stacks) if i.opcode == "parameter" and i.computation.startswith("fused")]
  assert fused_parameters and all(fused_parameters)
