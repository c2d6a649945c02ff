"""XLA flags the library needs on the CPU: `configure_cpu()`, called before JAX creates
its backend. `import dpp_jax` does not call it (no environment changes at import); the
`dpp-train` CLI, the scripts, the tests and `import envs_mjx` (whose MJX kinematics need
it, below) do. A program that builds MJX environments itself calls it first.

`--xla_cpu_use_fusion_emitters=false`: with the fusion emitters on (jax 0.10 CPU), deep
kinematic chains compiled to code whose run time grew roughly exponentially with the
chain length (docs/reference/design_notes.md). The flag is
appended to any user-given ``XLA_FLAGS``; set ``DPP_JAX_KEEP_XLA_FLAGS=1`` to opt out.
It only takes effect if imported before the first JAX computation. jaxlib 0.11 no
longer knows the flag (and aborts on unknown XLA flags), so it is set for older jaxlibs only.
Also `OPENBLAS_NUM_THREADS=1` (unless set): LAPACK calls on the CPU then do not fight XLA's threads.
"""

import os
from importlib import metadata

_CPU_FLAGS = ("--xla_cpu_use_fusion_emitters=false",)


def configure_cpu() -> None:
  """Sets the environment variables below (idempotent; a no-op once set or opted out)."""
  # jaxlib's CPU Cholesky/LU run on OpenBLAS, whose threads fight XLA's own on small
  # machines (docs/reference/design_notes.md).
  os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
  if os.environ.get("DPP_JAX_KEEP_XLA_FLAGS") or not _jaxlib_before(0, 11):
    return
  flags = os.environ.get("XLA_FLAGS", "")
  for flag in _CPU_FLAGS:
    name = flag.split("=")[0]
    if name not in flags:
      flags = f"{flags} {flag}".strip()
  os.environ["XLA_FLAGS"] = flags


def _jaxlib_before(major: int, minor: int) -> bool:
  try:
    version = metadata.version("jaxlib")
  except metadata.PackageNotFoundError:
    return False
  parts = [int(p) for p in version.split(".")[:2] if p.isdigit()]
  return tuple(parts) < (major, minor)


DEFAULT_CACHE_DIR = os.path.join(os.path.expanduser("~"), ".cache", "dpp_jax", "xla")


def enable_compilation_cache(path: str | None = None) -> str:
  """Turns on JAX's persistent compilation cache in `path` (default: the environment
  variable ``DPP_JAX_COMPILATION_CACHE``, else ``~/.cache/dpp_jax/xla``) and returns it.

  A program compiled once (same shapes, static config, jax/jaxlib and XLA flags) is then
  loaded from disk by later processes instead of compiled again: `dpp-train` calls this
  unless ``--no-compile-cache`` is given (docs/reference/performance.md measures what it saves).
  Every program is cached, however quickly it compiled. Call before the first
  compilation; later calls only change the directory.
  """
  import jax

  path = path or os.environ.get("DPP_JAX_COMPILATION_CACHE") or DEFAULT_CACHE_DIR
  os.makedirs(path, exist_ok=True)
  jax.config.update("jax_compilation_cache_dir", path)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
  jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
  return path
