"""The library's shape, measured (issue 34): lines, CLI flags, config fields, measurement
markers in library docstrings, README words, and the import rule.

  python -m scripts.probes.library_shape            # this tree
  python -m scripts.probes.library_shape --json F   # also as JSON

Markers are sentences of measurement history in library code (`MARKER`): a session, a date,
a timing, a speed-up, a card. Each hit is printed so a reader can judge it; a number that
states a choice's parameter ("2×2", "3 × 39 GB") is not history, so the count is an upper
bound read together with the list.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[2]
MARKER = re.compile(r"session \d|\b20\d\d-\d\d-\d\d\b|\d+(\.\d+)? ?ms\b|\d(\.\d+)?× (faster|slower)|"
                    r"\bH100\b|\bH200\b|measured (at|on)|on this (project's )?CPU|before session")


def lines(package: str) -> int:
  return sum(len(p.read_text().splitlines()) for p in (ROOT / package).rglob("*.py"))


def markers(packages=("dpp_jax", "envs_mjx")) -> list[str]:
  hits = []
  for package in packages:
    for path in sorted((ROOT / package).rglob("*.py")):
      for number, line in enumerate(path.read_text().splitlines(), 1):
        if MARKER.search(line):
          hits.append(f"{path.relative_to(ROOT)}:{number}: {line.strip()}")
  return hits


def cli_flags() -> int:
  from dpp_jax.cli import build_parser

  return sum(len([o for o in a.option_strings if o.startswith("--")]) > 0
             for a in build_parser()._actions if "--help" not in a.option_strings)


def shape() -> dict:
  from dpp_jax.learners import KernelConfig

  readme = (ROOT / "README.md").read_text()
  return {
    "dpp_jax_lines": lines("dpp_jax"),
    "envs_mjx_lines": lines("envs_mjx"),
    "scripts_lines": lines("scripts"),
    "cli_flags": cli_flags(),
    "kernel_config_fields": len(dataclasses.fields(KernelConfig)),
    "readme_words": len(readme.split()),
    "marker_lines": len(markers()),
  }


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--json", help="write the numbers here too")
  args = p.parse_args(argv)
  numbers = shape()
  for name, value in numbers.items():
    print(f"{name:>22}: {value}")
  for hit in markers():
    print("  marker:", hit)
  if args.json:
    pathlib.Path(args.json).write_text(json.dumps(numbers, indent=1) + "\n")
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
