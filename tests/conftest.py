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

# The suite is compile-bound: it compiles with XLA's CPU backend at LLVM -O0 (~40 % less
# compile time per test, measured on tests/test_buckets.py), which changes how fast the
# code runs, not what it computes (no fast-math at any level). Subprocesses (dpp-train,
# the notebooks' kernels) inherit it. DPP_JAX_TEST_XLA_OPT=3 tests at the default level.
_OPT = os.environ.get("DPP_JAX_TEST_XLA_OPT", "0")
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
  os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_backend_optimization_level={_OPT}".strip()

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
