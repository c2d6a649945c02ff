"""The package's edges: importing it changes nothing; envs_mjx uses public names only."""

import ast
import os
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_import_dpp_jax_leaves_the_environment_alone():
  code = ("import os; before = dict(os.environ); import dpp_jax; "
          "changed = {k for k in set(before) | set(os.environ) if before.get(k) != os.environ.get(k)}; "
          "assert not changed, changed")
  env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "OPENBLAS_NUM_THREADS")}
  subprocess.run([sys.executable, "-c", code], check=True, env=env, cwd=ROOT)


def test_configure_cpu_sets_the_openblas_threads_and_is_idempotent():
  code = ("import os; import dpp_jax; dpp_jax.configure_cpu(); first = dict(os.environ); dpp_jax.configure_cpu(); "
          "assert os.environ['OPENBLAS_NUM_THREADS'] == '1' and dict(os.environ) == first")
  env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "OPENBLAS_NUM_THREADS")}
  subprocess.run([sys.executable, "-c", code], check=True, env=env, cwd=ROOT)


def test_envs_mjx_imports_only_public_dpp_jax_names():
  for path in (ROOT / "envs_mjx").rglob("*.py"):
    for node in ast.walk(ast.parse(path.read_text())):
      if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("dpp_jax"):
        assert not any(part.startswith("_") for part in node.module.split(".")), (path, node.module)
        assert not any(alias.name.startswith("_") for alias in node.names), (path, node.module)


def test_a_batch_of_the_wrong_shape_is_refused_at_the_buffer():
  import jax.numpy as jnp
  import pytest

  from dpp_jax.buffer import Transitions, buffer_add, buffer_init

  buffer = buffer_init(10, 3)
  good = Transitions(jnp.zeros((2, 3)), jnp.zeros(2, jnp.int32), jnp.zeros(2), jnp.zeros((2, 3)))
  assert int(buffer_add(buffer, good).size) == 2
  with pytest.raises(AssertionError, match="rank"):  # a vector reward per step
    buffer_add(buffer, good._replace(reward=jnp.zeros((2, 1))))
  with pytest.raises(AssertionError, match="shape"):  # another env's observation size
    buffer_add(buffer, good._replace(obs=jnp.zeros((2, 4)), next_obs=jnp.zeros((2, 4))))


def test_compilation_cache_is_written_and_read_back(tmp_path):
  """`enable_compilation_cache`: a compiled program lands in the directory, and a second
  process compiling the same program loads it (JAX reports a cache hit)."""
  import subprocess
  import sys

  script = (
    "import jax, jax.numpy as jnp, logging\n"
    "from dpp_jax.xla_flags import enable_compilation_cache\n"
    f"enable_compilation_cache({str(tmp_path)!r})\n"
    "jax.config.update('jax_explain_cache_misses', True)\n"
    "f = jax.jit(lambda x: jnp.sin(x) @ x)\n"
    "f(jnp.ones((8, 8))).block_until_ready()\n"
  )
  env = dict(__import__("os").environ, JAX_LOGGING_LEVEL="DEBUG")
  first = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=300)
  assert first.returncode == 0, first.stderr
  entries = list(tmp_path.iterdir())
  assert any("jit__lambda" in p.name for p in entries), entries
  second = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=300)
  assert second.returncode == 0, second.stderr
  assert "Persistent compilation cache hit" in second.stderr
