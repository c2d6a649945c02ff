"""docs/reference/algorithms.md points every equation at code that exists: each `a.b` name in its
tables' code column resolves to an attribute of dpp_jax, dpp_jax.learners or envs_mjx."""

import importlib
import pathlib
import re

import pytest

DOC = pathlib.Path(__file__).resolve().parent.parent / "docs" / "reference" / "algorithms.md"
ROOTS = ("dpp_jax", "dpp_jax.learners", "")


def _code_refs():
  refs = set()
  for line in DOC.read_text().splitlines():
    cells = line.split("|")
    if line.startswith("| ") and len(cells) >= 4:
      refs.update(re.findall(r"`([A-Za-z_]\w*(?:\.[A-Za-z_]\w*)+)`", cells[3]))
  return sorted(refs)


def _resolves(name: str) -> bool:
  for root in ROOTS:
    parts = (f"{root}.{name}" if root else name).split(".")
    for i in range(len(parts), 0, -1):
      try:
        obj = importlib.import_module(".".join(parts[:i]))
      except ImportError:
        continue
      try:
        for part in parts[i:]:
          obj = getattr(obj, part)
        return True
      except AttributeError:
        break
  # dataclass fields without defaults are not class attributes
  owner, _, field = name.rpartition(".")
  try:
    cls = _lookup(owner)
    return field in getattr(cls, "__dataclass_fields__", {})
  except (ImportError, AttributeError):
    return False


def _lookup(name):
  for root in ROOTS:
    try:
      module, _, attr = (f"{root}.{name}" if root else name).rpartition(".")
      return getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError, ValueError):
      continue
  raise AttributeError(name)


def test_algorithms_md_has_code_refs():
  assert len(_code_refs()) > 40


@pytest.mark.parametrize("name", _code_refs())
def test_algorithms_md_code_ref_exists(name):
  assert _resolves(name), f"docs/reference/algorithms.md names {name}, which does not exist"
