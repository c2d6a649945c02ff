"""Test configuration.

Tests run under strict dtype promotion and rank promotion errors (as equinox's suite
does), so an accidental float64/float32 mix or a silent broadcast fails loudly.
Reference tests that need float64 use the `x64` fixture (jax.enable_x64 context).
"""

import os

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
# dpp-train's persistent compilation cache (tests call cli.main): one fresh directory per
# test process, never the user's ~/.cache, so no run depends on an earlier one.
if "DPP_JAX_COMPILATION_CACHE" not in os.environ:
  import tempfile

  os.environ["DPP_JAX_COMPILATION_CACHE"] = tempfile.mkdtemp(prefix="dpp-jax-xla-cache-")

from dpp_jax.xla_flags import configure_cpu  # noqa: E402

configure_cpu()

import jax  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture(autouse=True)
def _strict_promotion():
  with jax.numpy_dtype_promotion("strict"), jax.numpy_rank_promotion("raise"):
    yield


@pytest.fixture
def x64():
  with jax.enable_x64(True):
    yield


def pytest_sessionfinish(session, exitstatus):
  """On an xdist worker, free the compiled programs and arrays before it reports back.

  After a worker's last report the controller gives its execution 5 s, then sends it
  SIGINT (execnet's `_terminate_execution`). Freeing hundreds of executables and their
  buffers at exit could take longer, and the interrupt then landed in a weakref or JAX gc
  callback and printed a KeyboardInterrupt traceback after the green summary. This hook
  runs inside xdist's wrapper, before the worker's "workerfinished" is sent."""
  del exitstatus
  if hasattr(session.config, "workerinput"):
    import gc

    jax.clear_caches()
    gc.collect()
