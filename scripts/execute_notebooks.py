"""Execute the notebooks top to bottom and store their outputs, or check that they are current.

  python scripts/execute_notebooks.py                        # every notebooks/*.ipynb, outputs written in place
  python scripts/execute_notebooks.py notebooks/eaip.ipynb   # only these
  python scripts/execute_notebooks.py --smoke --check        # what tests/test_notebooks.py runs
  python scripts/execute_notebooks.py --check                # full size: the stored numbers reproduce

Each notebook runs in a fresh kernel of the Python running this script (a temporary
kernelspec whose argv is sys.executable, so another environment's `python3` kernel is never
picked up), with notebooks/ as its working directory, matplotlib's inline backend (headless:
figures become PNG outputs) and JAX's strict dtype promotion and rank-promotion errors (the
policy of tests/conftest.py; set the two variables to override). --smoke sets
DPP_NOTEBOOK_SMOKE=1: each notebook's parameters cell switches to a tiny size.

Without --check the outputs are written into the notebook, with metadata["dpp_jax"] =
{source_sha256 (of all code cells' sources), executed (UTC), machine, jax, seconds, smoke}.
With --check a copy is executed (the file is never written) and the committed outputs are
checked to be current: every code cell executed, at the full size, from the sources they were
recorded with (editing a cell without re-executing fails); at the full size the fresh run's
printed numbers must also equal the stored ones within `RTOL` (seconds excluded: they are the
machine's), so a library change that moves a notebook's results fails the check instead of
leaving stale numbers in it. Exits non-zero on a cell error,
a kernel that is not this interpreter, or stale outputs. The outputs are those of the dpp_jax
the kernel imports: with the editable install, this working tree, uncommitted edits included.

The kernel is always stopped: a shutdown request, then a kill if it is still there (no SIGINT
first, which is what jupyter_client's shutdown_kernel sends and which surfaces as a
KeyboardInterrupt traceback from whatever the kernel was running, e.g. JAX's gc callback).
"""

import argparse
import copy
import datetime
import hashlib
import json
import os
import pathlib
import platform
import re
import sys
import tempfile
import time

import nbclient
import nbformat
from jupyter_client.kernelspec import KernelSpecManager
from jupyter_client.manager import KernelManager

NOTEBOOK_DIR = pathlib.Path(__file__).resolve().parent.parent / "notebooks"
RTOL = 1e-3  # printed numbers of a fresh full-size run against the stored ones
_NUMBER = re.compile(r"-?\d+(?:\.\d+)?(?:e[-+]?\d+)?")
_SECONDS = re.compile(r"-?\d+(?:\.\d+)? ?s\b")
KERNEL_NAME = "python3"  # the notebooks' kernelspec name; resolved to this interpreter only
META_KEY = "dpp_jax"
_PROBE = (
  "import json, os, sys\n"
  "print(json.dumps({'executable': sys.executable, 'cwd': os.getcwd(),\n"
  "                  'jax': getattr(sys.modules.get('jax'), '__version__', None)}))"
)


def source_sha256(nb):
  """The hash of all code cells' sources, in order (markdown edits do not stale outputs)."""
  sources = [c.source for c in nb.cells if c.cell_type == "code"]
  return hashlib.sha256(json.dumps(sources).encode()).hexdigest()


def stale_reasons(nb):
  """Why the notebook's stored outputs are not those of its current sources ([] if they are)."""
  meta = nb.metadata.get(META_KEY)
  if not meta:
    return [f"no metadata[{META_KEY!r}]: never executed by this script"]
  reasons = []
  unrun = [i for i, c in enumerate(nb.cells) if c.cell_type == "code" and c.execution_count is None]
  if unrun:
    reasons.append(f"code cells {unrun} have no outputs")
  if meta.get("source_sha256") != source_sha256(nb):
    reasons.append("code cells changed since the outputs were recorded")
  if meta.get("smoke"):
    reasons.append("the outputs are the tiny smoke size")
  return reasons


def printed_numbers(nb) -> list[list[float]]:
  """Per code cell, the numbers its stream outputs print, without the seconds."""
  cells = []
  for cell in nb.cells:
    if cell.cell_type == "code":
      text = "".join(o.get("text", "") for o in cell.get("outputs", []) if o.get("output_type") == "stream")
      cells.append([float(x) for x in _NUMBER.findall(_SECONDS.sub("", text))])
  return cells


def number_differences(stored, fresh) -> list[str]:
  """Cells whose printed numbers differ beyond `RTOL` between two executions."""
  out = []
  for i, (a, b) in enumerate(zip(printed_numbers(stored), printed_numbers(fresh))):
    if len(a) != len(b) or any(abs(x - y) > RTOL * max(abs(x), abs(y), 1.0) for x, y in zip(a, b)):
      out.append(f"code cell {i} prints other numbers than stored")
  return out


def machine():
  cpu = platform.processor() or platform.machine()
  try:
    names = [ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")]
    cpu = names[0] if names else cpu
  except OSError:
    pass
  return f"{cpu}, {os.cpu_count()} CPUs, {platform.system()} {platform.machine()}, Python {platform.python_version()}"


def kernel_environment(smoke):
  env = dict(os.environ)
  env.setdefault("JAX_NUMPY_DTYPE_PROMOTION", "strict")
  env.setdefault("JAX_NUMPY_RANK_PROMOTION", "raise")
  env["MPLBACKEND"] = "module://matplotlib_inline.backend_inline"  # headless; figures as outputs
  env["PYDEVD_DISABLE_FILE_VALIDATION"] = "1"  # quiets an ipykernel warning
  env.pop("DPP_NOTEBOOK_SMOKE", None)
  if smoke:
    env["DPP_NOTEBOOK_SMOKE"] = "1"
  return env


def stop_kernel(km, kc):
  """A shutdown request, then a kill if the kernel has not exited; no kernel is left."""
  try:
    if km.is_alive():
      km.request_shutdown()
      km.finish_shutdown(waittime=10.0)  # waits, then SIGTERM, then SIGKILL
  finally:
    if kc is not None:
      kc.stop_channels()
    if km.has_kernel:
      km.shutdown_kernel(now=True)
    km.cleanup_resources()


def execute(nb, smoke, timeout):
  """Run a copy of `nb` in a fresh kernel; returns (executed copy, seconds, probe dict)."""
  nb = copy.deepcopy(nb)
  nb.cells.append(nbformat.v4.new_code_cell(_PROBE))  # where did it run?
  with tempfile.TemporaryDirectory() as tmp:
    spec_dir = pathlib.Path(tmp, "kernels", KERNEL_NAME)
    spec_dir.mkdir(parents=True)
    spec = {"argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
            "display_name": "dpp_jax notebook kernel", "language": "python"}
    (spec_dir / "kernel.json").write_text(json.dumps(spec))
    ksm = KernelSpecManager(kernel_dirs=[str(spec_dir.parent)])
    ksm.ensure_native_kernel = False
    km = KernelManager(kernel_name=KERNEL_NAME, kernel_spec_manager=ksm, transport="ipc",  # sockets in tmp
                       ip=str(pathlib.Path(tmp, "kernel")), connection_file=str(pathlib.Path(tmp, "kernel.json")))
    client = nbclient.NotebookClient(nb, km=km, kernel_name=KERNEL_NAME, timeout=timeout,
                                     startup_timeout=120, allow_errors=False, record_timing=False,
                                     resources={"metadata": {"path": str(NOTEBOOK_DIR)}})
    start = time.perf_counter()
    try:
      km.start_kernel(cwd=str(NOTEBOOK_DIR), env=kernel_environment(smoke))
      client.execute()
    finally:
      stop_kernel(km, client.kc)
    seconds = time.perf_counter() - start
  probe = nb.cells.pop()
  return nb, seconds, json.loads("".join(o.get("text", "") for o in probe.outputs if o.output_type == "stream"))


def run(path, smoke, check, timeout):
  """Execute one notebook (and write it, or check it); returns the list of its problems."""
  committed = nbformat.read(path, as_version=4)
  problems = [f"outputs not current ({r}): run python scripts/execute_notebooks.py {path}"
              for r in stale_reasons(committed)] if check else []
  try:
    nb, seconds, probe = execute(committed, smoke, timeout)
  except (nbclient.exceptions.CellExecutionError, nbclient.exceptions.CellTimeoutError,
          nbclient.exceptions.DeadKernelError) as err:
    return problems + ["a cell failed:\n" + re.sub(r"\x1b\[[0-9;]*m", "", str(err))]  # without colour codes
  if not os.path.samefile(probe["executable"], sys.executable):
    problems.append(f"the kernel ran {probe['executable']}, not {sys.executable}")
  if not os.path.samefile(probe["cwd"], NOTEBOOK_DIR):
    problems.append(f"the kernel ran in {probe['cwd']}, not {NOTEBOOK_DIR}")
  if check and not smoke:
    problems += [f"{d}: the stored outputs do not reproduce; run python scripts/execute_notebooks.py {path}"
                 for d in number_differences(committed, nb)]
  size = "smoke size" if smoke else "full size"
  print(f"{path}: executed at the {size} in {seconds:.1f} s (kernel {probe['executable']}, jax {probe['jax']})")
  if not check and not problems:
    nb.metadata[META_KEY] = {
      "source_sha256": source_sha256(nb),
      "executed": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
      "machine": machine(),
      "jax": probe["jax"],
      "seconds": round(seconds, 1),
      "smoke": smoke,
    }
    nbformat.validate(nb)
    nbformat.write(nb, path)
    print(f"{path}: outputs written")
  return problems


def main():
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("paths", nargs="*", type=pathlib.Path, help="notebooks (default: every notebooks/*.ipynb)")
  p.add_argument("--smoke", action="store_true", help="DPP_NOTEBOOK_SMOKE=1: the notebooks' tiny size")
  p.add_argument("--check", action="store_true",
                 help="execute a copy (nothing written) and check the committed outputs are current")
  p.add_argument("--timeout", type=int, default=1800, help="seconds per cell (default 1800)")
  args = p.parse_args()
  failed = 0
  for path in args.paths or sorted(NOTEBOOK_DIR.glob("*.ipynb")):
    problems = run(path, args.smoke, args.check, args.timeout)
    for problem in problems:
      print(f"{path}: {problem}", file=sys.stderr)
    failed += bool(problems)
    if args.check and not problems:
      print(f"{path}: ok")
  sys.exit(1 if failed else 0)


if __name__ == "__main__":
  main()
