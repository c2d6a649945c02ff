"""The README's printed numbers, re-run: its Python example and its main job.

  python -m scripts.readme_numbers --write    # run both, write their lines into README.md
  python -m scripts.readme_numbers --check    # run both, fail if README.md's lines differ

The README holds the lines between ``<!-- readme_numbers:NAME -->`` and
``<!-- /readme_numbers:NAME -->`` markers; this script is the only writer of them. The Python
example is the README's first ```python block, executed as it stands; the main job is the
README's first command's `dpp-train` call, with ``--no-compile-cache`` and a fresh output
folder. `--check` compares the numbers in each line, except seconds, within `RTOL`: the
same code on another x86 machine may round a float32 fit differently, and a success rate of
4 runs moves in steps of 25 %, so a check is only meaningful on the machine that wrote them.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import pathlib
import re
import shlex
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
RTOL = 1e-3
_SECONDS = re.compile(r"\d+(\.\d+)? ?(s|min)\b")


def python_block(text: str) -> str:
  return re.search(r"```python\n(.*?)```", text, re.S).group(1)


def main_job_argv(text: str) -> list[str]:
  first = re.search(r"```bash\n(.*?)\n", text).group(1)
  call = first.split("&&")[-1].strip()
  argv = shlex.split(call)
  assert argv[0] == "dpp-train", argv
  return argv[1:]


def run_snippet(text: str) -> list[str]:
  out = io.StringIO()
  start = time.perf_counter()
  with contextlib.redirect_stdout(out):
    exec(compile(python_block(text), "README.md", "exec"), {"__name__": "__readme__"})
  lines = [f"    {line}" for line in out.getvalue().strip().splitlines()]
  return lines + [f"(this project's 2-core CPU: {time.perf_counter() - start:.0f} s)"]


def run_main_job(text: str) -> list[str]:
  with tempfile.TemporaryDirectory() as out:
    argv = [a if a != "runs/quickstart" else out for a in main_job_argv(text)]
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "dpp_jax", *argv, "--no-compile-cache", "--no-progress"],
                          capture_output=True, text=True, cwd=ROOT, check=True)
    seconds = time.perf_counter() - start
  closing = [line for line in proc.stdout.splitlines() if "success ever" in line or "snapshot" in line]
  closing = [re.sub(r"wrote \S+/metrics.csv", "wrote runs/quickstart/metrics.csv", line) for line in closing]
  return [f"    {line}" for line in closing] + [f"(this project's 2-core CPU, compilation cache off: {seconds:.0f} s)"]


def blocks(text: str) -> dict[str, list[str]]:
  found = re.findall(r"<!-- readme_numbers:(\w+) -->\n(.*?)<!-- /readme_numbers:\1 -->", text, re.S)
  return {name: body.strip("\n").splitlines() for name, body in found}


def replace(text: str, name: str, lines: list[str]) -> str:
  pattern = re.compile(rf"(<!-- readme_numbers:{name} -->\n).*?(<!-- /readme_numbers:{name} -->)", re.S)
  if not pattern.search(text):
    raise ValueError(f"README.md has no readme_numbers:{name} block")
  return pattern.sub(lambda m: m.group(1) + "\n".join(lines) + "\n" + m.group(2), text)


def numbers(line: str) -> list[float]:
  return [float(x) for x in re.findall(r"-?\d+(?:\.\d+)?(?:e-?\d+)?", _SECONDS.sub("", line))]


def differences(stored: list[str], fresh: list[str]) -> list[str]:
  if len(stored) != len(fresh):
    return [f"{len(stored)} lines stored, {len(fresh)} now"]
  out = []
  for a, b in zip(stored, fresh):
    x, y = numbers(a), numbers(b)
    if len(x) != len(y) or any(abs(p - q) > RTOL * max(abs(p), abs(q), 1.0) for p, q in zip(x, y)):
      out.append(f"stored {a.strip()!r}, now {b.strip()!r}")
  return out


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  mode = p.add_mutually_exclusive_group(required=True)
  mode.add_argument("--write", action="store_true")
  mode.add_argument("--check", action="store_true")
  p.add_argument("--only", choices=["snippet", "main_job"], help="one of the two")
  args = p.parse_args(argv)
  text = README.read_text()
  runs = {"snippet": run_snippet, "main_job": run_main_job}
  fresh = {name: fn(text) for name, fn in runs.items() if args.only in (None, name)}
  if args.write:
    for name, lines in fresh.items():
      text = replace(text, name, lines)
    README.write_text(text)
    print("\n".join(f"{name}:\n" + "\n".join(lines) for name, lines in fresh.items()))
    return 0
  stored = blocks(text)
  problems = [f"{name}: {d}" for name, lines in fresh.items() for d in differences(stored.get(name, []), lines)]
  print("\n".join(problems) or "README numbers are current")
  return 1 if problems else 0


if __name__ == "__main__":
  raise SystemExit(main())
