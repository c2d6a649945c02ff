"""Every notebook in notebooks/ executes top to bottom, and its committed outputs are current.

`scripts/execute_notebooks.py --smoke --check NOTEBOOK` runs each notebook in a fresh kernel of
the Python running the tests (a temporary kernelspec pointing at `sys.executable`; the script
fails if the kernel ran another interpreter or directory), with the notebooks folder as its
working directory, ``DPP_NOTEBOOK_SMOKE=1`` (the notebook's parameters cell switches to a tiny
size), matplotlib's headless inline backend, and JAX's strict dtype promotion and
rank-promotion errors (the policy of conftest.py, through JAX's environment variables). The
notebooks' own final cells assert on their results. The notebooks are committed with the
outputs of a full-size run of the same script; the check fails when a code cell changed
since (re-run `python scripts/execute_notebooks.py NOTEBOOK`). No kernel outlives a test.
"""

import os
import pathlib
import runpy
import subprocess
import sys
import time
import uuid

import pytest

nbformat = pytest.importorskip("nbformat")
pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

ROOT = pathlib.Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "scripts" / "execute_notebooks.py"
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
RUN_TIMEOUT_S = 1800
MARKER = "DPP_NOTEBOOK_TEST_RUN"  # inherited by the script's kernel: finds what outlives it


def processes_with(marker):
  """Pids of live processes whose environment holds `marker` (Linux /proc; [] elsewhere)."""
  pids = []
  for proc in pathlib.Path("/proc").glob("[0-9]*"):
    try:
      if marker.encode() in (proc / "environ").read_bytes().split(b"\0"):
        pids.append(int(proc.name))
    except OSError:  # gone, or not ours
      pass
  return pids


def test_there_are_notebooks():
  assert any(p.name == "quickstart.ipynb" for p in NOTEBOOKS), NOTEBOOKS


@pytest.mark.skipif(not pathlib.Path("/proc/self/environ").exists(), reason="needs Linux /proc")
def test_processes_with_finds_a_marked_process():
  marker = f"{MARKER}={uuid.uuid4().hex}"
  child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"],
                           env={**os.environ, MARKER: marker.split("=", 1)[1]})
  try:
    deadline = time.monotonic() + 10  # the child's /proc environ can read empty just after exec
    while processes_with(marker) != [child.pid] and time.monotonic() < deadline:
      time.sleep(0.05)
    assert processes_with(marker) == [child.pid]
  finally:
    child.kill()
    child.wait()
  assert processes_with(marker) == []


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_outputs_are_current(path):
  nb = nbformat.read(path, as_version=4)
  nbformat.validate(nb)
  assert nb.metadata.get("kernelspec", {}).get("name") == "python3"
  code = [c for c in nb.cells if c.cell_type == "code"]
  assert "assert" in code[-1].source, f"{path.name}: the last code cell should assert on results"
  stale = runpy.run_path(str(SCRIPT), run_name="execute_notebooks")["stale_reasons"](nb)
  assert not stale, f"{path.name}: {stale}; run python scripts/execute_notebooks.py notebooks/{path.name}"
  errors = [i for i, c in enumerate(code) for o in c.outputs if o.output_type == "error"]
  assert not errors, f"{path.name}: code cells {errors} hold errors"
  last = "".join(o.get("text", "") for o in code[-1].outputs if o.output_type == "stream")
  assert "checks passed" in last, f"{path.name}: the last cell's stored output: {last!r}"


@pytest.mark.slow  # 25-120 s each; the staleness check above is in the quick tier
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_executes(path):
  run_id = uuid.uuid4().hex
  env = {**os.environ, MARKER: run_id, "JAX_NUMPY_DTYPE_PROMOTION": "strict",
         "JAX_NUMPY_RANK_PROMOTION": "raise"}
  proc = subprocess.run([sys.executable, str(SCRIPT), "--smoke", "--check", str(path)], cwd=ROOT, env=env,
                        capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
  log = f"stdout:\n{proc.stdout}\nstderr:\n{proc.stderr[-20000:]}"
  left = processes_with(f"{MARKER}={run_id}")
  assert not left, f"{path.name}: processes {left} outlived the run"
  assert proc.returncode == 0, f"{path.name}: {log}"
  assert f"{path}: executed at the smoke size" in proc.stdout and f"{path}: ok" in proc.stdout, log
  assert "KeyboardInterrupt" not in proc.stderr, f"{path.name}: the kernel was interrupted: {log}"


def test_number_differences_ignore_seconds_and_catch_a_moved_result():
  """The full-size check's comparison: the same numbers with other timings pass, a success
  rate that moved fails."""
  check = runpy.run_path(str(SCRIPT), run_name="execute_notebooks")

  def nb(text):
    cell = nbformat.v4.new_code_cell("print()")
    cell.outputs = [nbformat.v4.new_output("stream", name="stdout", text=text)]
    return nbformat.v4.new_notebook(cells=[cell])

  stored = nb("compiled and ran 50 iterations in 16.5 s\nsuccess ever 50% -4.10\n")
  assert check["number_differences"](stored, nb("compiled and ran 50 iterations in 31.0 s\nsuccess ever 50% -4.10\n")) == []
  assert check["number_differences"](stored, nb("compiled and ran 50 iterations in 16.5 s\nsuccess ever 75% -4.10\n"))


@pytest.mark.slow  # the notebooks at their full size, 1-3 min each
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_numbers_reproduce(path):
  proc = subprocess.run([sys.executable, str(SCRIPT), "--check", str(path)], cwd=ROOT, capture_output=True, text=True,
                        timeout=RUN_TIMEOUT_S)
  assert proc.returncode == 0, f"{path.name}: {proc.stdout}\n{proc.stderr[-5000:]}"
