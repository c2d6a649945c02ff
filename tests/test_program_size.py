"""The main programs' size, held to a record (quick tier: lowering only, no compile).

A change that makes one of `scripts.bench.compile_budget.SIZE_PROGRAMS` lower to a StableHLO
text longer than its recorded size by more than the recorded margin fails here: a second
copy of the iteration, of a rollout or of an env step shows up as tens of per cent, while
a new metric or check costs a few. The record, tests/data/program_sizes.json, is written by
``python -m scripts.bench.compile_budget --record-sizes`` with the jax version, jaxlib version
and backend it lowered on; other versions lower to other text, so the test skips there
(re-record on the new version, from a checkout whose sizes passed on the old one).
"""

import json

import pytest

from scripts.bench import compile_budget

with open(compile_budget.SIZES_PATH) as f:
  RECORD = json.load(f)


def _other_versions() -> str | None:
  here = compile_budget.versions()
  for key in ("jax", "jaxlib", "platform"):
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
