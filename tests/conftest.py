"""Test configuration.

Tests run under strict dtype promotion and rank promotion errors (as equinox's suite
does), so an accidental float64/float32 mix or a silent broadcast fails loudly.
Reference tests that need float64 use the `x64` fixture (jax.enable_x64 context).
"""

import os

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
# One persistent compilation cache for the whole test session, shared by the xdist workers
# (they inherit this environment) and never the user's ~/.cache, so no run depends on an
# earlier one. Tests build the same programs from fresh closures (make_train per test), so
# JAX's in-memory cache misses; the on-disk one keys on the program's HLO and hits: 15-20 %
# less test time (docs/reference/performance.md, "The test suite's time"). Loading an executable gives
# the same machine code as compiling it, so the bit-exactness tests are unaffected.
_OWN_CACHE = "DPP_JAX_COMPILATION_CACHE" not in os.environ
if _OWN_CACHE:
  import tempfile

  os.environ["DPP_JAX_COMPILATION_CACHE"] = tempfile.mkdtemp(prefix="dpp-jax-xla-cache-")

# The tests compile at LLVM -O1 (`DPP_JAX_TEST_OPT_LEVEL`, default 1; 2 is XLA's default,
# what users run): half the compile time, which is most of the suite's time, at the same run
# time on these small programs (docs/reference/performance.md, "The test suite's time"). Every
# numerical test holds at both levels; three that compared *different* programs to the bit
# or to float32 noise compare them to rounding instead (at -O2 the bucketed chunked run is
# bit-identical to one call). -O0 breaks more.
_OPT_LEVEL = os.environ.get("DPP_JAX_TEST_OPT_LEVEL", "1")
if _OPT_LEVEL != "2" and "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
  os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_backend_optimization_level={_OPT_LEVEL}".strip()

from dpp_jax.xla_flags import configure_cpu, enable_compilation_cache  # noqa: E402

configure_cpu()
enable_compilation_cache(os.environ["DPP_JAX_COMPILATION_CACHE"])

import jax  # noqa: E402
import pytest  # noqa: E402


SLOW = os.environ.get("DPP_JAX_SLOW_TESTS") == "1"

# The integration tier: files whose tests train whole runs, drive the command line,
# checkpoint and resume, compile MJX models or run the study scripts end to end. The rest is
# the quick tier (`pytest -m "not integration"`): the numerics and checks on tiny shapes,
# every operator against its reference. CI runs both (README, "Tests").
INTEGRATION_FILES = frozenset({
  "test_bench_numpy.py", "test_bottle_cap.py", "test_boundary.py", "test_buckets.py", "test_cap_study.py",
  "test_cap_tune.py", "test_checkpoint.py", "test_checkpoint_lock.py", "test_checkpoint_policy.py", "test_cli.py",
  "test_deep_dpp.py", "test_deep_dpp_study.py", "test_finger.py", "test_finger_study.py", "test_host.py",
  "test_keep_learned.py", "test_kdpp.py", "test_klspi.py", "test_linear.py", "test_linear_study.py", "test_ludpp.py",
  "test_notebooks.py", "test_pam.py", "test_pendulum.py", "test_primitives.py", "test_quarantine.py", "test_reacher.py",
  "test_recipes.py", "test_reliability.py", "test_render_hand.py", "test_roofline.py", "test_sharding.py",
  "test_studies.py", "test_success.py", "test_train.py", "test_train_program.py", "test_loop_meaning.py",
})


def pytest_collection_modifyitems(config, items):
  """Marks the integration tier (`INTEGRATION_FILES`), and skips tests marked `slow` (the
  study scripts' end-to-end runs, the notebooks' executions, rendering) unless
  ``DPP_JAX_SLOW_TESTS=1``."""
  del config
  integration = pytest.mark.integration
  skip = pytest.mark.skip(reason="slow tier: DPP_JAX_SLOW_TESTS=1 runs it")
  for item in items:
    if item.path.name in INTEGRATION_FILES:
      item.add_marker(integration)
    if "slow" in item.keywords and not SLOW:
      item.add_marker(skip)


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


def pytest_unconfigure(config):
  """The controller (or a run without xdist) removes the session's compilation cache."""
  if _OWN_CACHE and not hasattr(config, "workerinput"):
    import shutil

    shutil.rmtree(os.environ["DPP_JAX_COMPILATION_CACHE"], ignore_errors=True)


# `DPP_JAX_COMPILE_REPORT=FILE`: append one line per test, "<compiles> <compile s> <test id>",
# to find tests whose time is many small (eager) compilations rather than one program.
_REPORT = os.environ.get("DPP_JAX_COMPILE_REPORT")
if _REPORT:
  from jax import monitoring as _monitoring

  _compiles = [0, 0.0]

  def _on_duration(event, duration, **kwargs):
    if event == "/jax/core/compile/backend_compile_duration":
      _compiles[0] += 1
      _compiles[1] += duration

  _monitoring.register_event_duration_secs_listener(_on_duration)

  @pytest.fixture(autouse=True)
  def _compile_report(request):
    _compiles[:] = [0, 0.0]
    yield
    with open(_REPORT, "a") as f:
      f.write(f"{_compiles[0]} {_compiles[1]:.1f} {request.node.nodeid}\n")
