"""Every notebook in notebooks/ executes top to bottom without a cell error.

Each notebook runs in a fresh kernel of the Python running the tests (a temporary
kernelspec pointing at `sys.executable`, so a `python3` kernel from another environment
is never picked up), with the notebooks folder as its working directory,
``DPP_NOTEBOOK_SMOKE=1`` (the notebook's parameters cell switches to a tiny size),
``MPLBACKEND=Agg``, and JAX's strict dtype promotion and rank-promotion errors (the
policy of conftest.py, through JAX's environment variables). The notebooks' own final cells assert on their results. Notebooks
are committed without outputs; that is checked too.
"""

import json
import os
import pathlib
import sys

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")
from jupyter_client.kernelspec import KernelSpecManager  # noqa: E402
from jupyter_client.manager import KernelManager  # noqa: E402

NOTEBOOK_DIR = pathlib.Path(__file__).resolve().parent.parent / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))
CELL_TIMEOUT_S = 600
KERNEL_NAME = "python3"
_PROBE = "import json, os, sys; print(json.dumps({'executable': sys.executable, 'cwd': os.getcwd()}))"


def test_there_are_notebooks():
  assert any(p.name == "quickstart.ipynb" for p in NOTEBOOKS), NOTEBOOK_DIR


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_committed_without_outputs(path):
  nb = nbformat.read(path, as_version=4)
  nbformat.validate(nb)
  dirty = [i for i, c in enumerate(nb.cells) if c.cell_type == "code" and (c.outputs or c.execution_count)]
  assert not dirty, f"{path.name}: clear the outputs of cells {dirty} before committing"


@pytest.fixture
def kernel_manager(tmp_path, monkeypatch):
  """A kernel manager whose only `python3` kernelspec runs this interpreter."""
  spec_dir = tmp_path / "kernels" / KERNEL_NAME
  spec_dir.mkdir(parents=True)
  spec = {
    "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
    "display_name": "dpp_jax test kernel",
    "language": "python",
  }
  (spec_dir / "kernel.json").write_text(json.dumps(spec))
  # The kernel inherits the environment at launch.
  monkeypatch.setenv("DPP_NOTEBOOK_SMOKE", "1")
  monkeypatch.setenv("MPLBACKEND", "Agg")
  monkeypatch.setenv("JAX_NUMPY_DTYPE_PROMOTION", "strict")
  monkeypatch.setenv("JAX_NUMPY_RANK_PROMOTION", "raise")
  monkeypatch.setenv("PYDEVD_DISABLE_FILE_VALIDATION", "1")  # quiets an ipykernel warning
  ksm = KernelSpecManager(kernel_dirs=[str(tmp_path / "kernels")])
  ksm.ensure_native_kernel = False
  assert ksm.get_kernel_spec(KERNEL_NAME).argv[0] == sys.executable
  return KernelManager(kernel_name=KERNEL_NAME, kernel_spec_manager=ksm)


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_executes(path, kernel_manager):
  nb = nbformat.read(path, as_version=4)
  assert nb.metadata.get("kernelspec", {}).get("name") == KERNEL_NAME
  code = [c for c in nb.cells if c.cell_type == "code"]
  assert any("assert" in c.source for c in code[-1:]), f"{path.name}: the last code cell should assert on results"
  nb.cells.append(nbformat.v4.new_code_cell(_PROBE))  # where did it run?

  client = nbclient.NotebookClient(
    nb,
    km=kernel_manager,
    kernel_name=KERNEL_NAME,
    timeout=CELL_TIMEOUT_S,
    startup_timeout=120,
    allow_errors=False,
    resources={"metadata": {"path": str(NOTEBOOK_DIR)}},
  )
  try:
    client.execute()
  except nbclient.exceptions.CellExecutionError as err:
    pytest.fail(f"{path.name}: a cell failed:\n{err}")
  finally:  # the client does not own the kernel manager, so it leaves the kernel running
    if kernel_manager.has_kernel:
      kernel_manager.shutdown_kernel(now=True)

  probe = json.loads("".join(o.get("text", "") for o in nb.cells[-1].outputs if o.output_type == "stream"))
  assert os.path.samefile(probe["executable"], sys.executable), probe
  assert os.path.samefile(probe["cwd"], NOTEBOOK_DIR), probe
  outputs = "".join(o.get("text", "") for o in nb.cells[-2].outputs if o.output_type == "stream")
  if path.name == "quickstart.ipynb":
    assert "all checks passed" in outputs
  if path.name == "eaip.ipynb":  # and close its kernel: nbclient leaves a kernel it was handed running
    assert "eaip checks passed" in outputs
    kernel_manager.shutdown_kernel(now=True)
  if path.name == "deep_dpp.ipynb":
    assert "all checks passed" in outputs
