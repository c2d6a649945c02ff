"""Sweeps sharded over devices: the batch axis of runs split across a 1-D device mesh.

A sweep (`dpp_jax.sweep.Sweep`) is a flat batch of B independent runs (seeds × grid
points). They never talk to each other, so the batch axis is simply split over D devices:

  mesh = Mesh(devices, ("batch",))                          # 1-D, every visible device
  sharding = NamedSharding(mesh, PartitionSpec("batch"))    # leading axis split D ways
  program = jit(shard_map(local_runs, mesh, in_specs=P("batch"), out_specs=P("batch")))

where `local_runs` runs one device's rows (`vmap`, or `lax.map` for several CPU devices
in one process: `default_per_device`). `shard_map` rather than `jit(vmap(train))` over
sharded inputs: a vmapped `while_loop` with run-dependent trip counts (the learners'
loops over the filled buffer) would otherwise become one loop whose condition is an
all-reduce across devices on every trip; here no device ever waits for another.

Conventions:
  - Padding: when D does not divide B, the batch is padded to the next multiple of D by
    repeating the last run (its key and hyperparameters); the padded runs are computed
    and dropped, so the results have exactly B rows, in the sweep's order.
  - Results equal `run_sweep`'s up to float rounding (the same program per run, with a
    different batch size; tests/test_sharding.py).
  - Inputs are placed with `jax.make_array_from_callback`: every process builds the same
    `Sweep` (make_sweep is deterministic) and contributes the rows of its own devices, so
    the same code runs on one host or on many after `jax.distributed.initialize()`
    (docs/guide/sweeps_and_scaling.md).
  - Outputs: on one process, jax Arrays (padding dropped); with several processes, the
    global arrays are gathered onto every process with
    `multihost_utils.process_allgather(..., tiled=True)` and returned as NumPy arrays.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Callable, Literal, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec

if TYPE_CHECKING:  # sweep builds on this module; the type is only named here
  from dpp_jax.sweep import Sweep


BATCH_AXIS = "batch"


def batch_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
  """A 1-D mesh with axis ``"batch"`` over `devices` (default: `jax.devices()`, which
  after `jax.distributed.initialize()` lists the devices of every process).

  Raises:
    ValueError: `devices` is empty or names a device twice.
  """
  devices = list(jax.devices() if devices is None else devices)
  if not devices:
    raise ValueError("devices must not be empty")
  if len(set(devices)) != len(devices):
    raise ValueError(f"devices must be distinct, got {devices}")
  return Mesh(np.asarray(devices, dtype=object), (BATCH_AXIS,))


def batch_sharding(mesh: Mesh) -> NamedSharding:
  """NamedSharding splitting an array's leading axis over the mesh's ``"batch"`` axis."""
  return NamedSharding(mesh, PartitionSpec(BATCH_AXIS))


def padded_size(size: int, num_devices: int) -> int:
  """The smallest multiple of `num_devices` that is >= `size`."""
  return -(-size // num_devices) * num_devices


def pad_batch(tree: Any, size: int) -> Any:
  """Pads every leaf's leading axis to `size` rows by repeating its last row.

  Args:
    tree: pytree of arrays with a common leading axis B >= 1.
    size: target rows, >= B.

  Returns:
    The same pytree as NumPy arrays with leading axis `size`.
  """
  leaves = [np.asarray(x) for x in jax.tree.leaves(tree)]
  rows = {x.shape[0] if x.ndim else None for x in leaves}
  if len(rows) != 1 or None in rows:
    raise ValueError(f"every leaf needs the same leading batch axis, got leading sizes {rows}")
  (batch,) = rows
  if not 1 <= batch <= size:
    raise ValueError(f"size={size} must be >= the batch size {batch} (and the batch non-empty)")

  def pad(x):
    x = np.asarray(x)
    return np.concatenate([x, np.repeat(x[-1:], size - batch, axis=0)], axis=0)

  return jax.tree.map(pad, tree)


def shard_batch(tree: Any, sharding: NamedSharding) -> Any:
  """Places host arrays (identical on every process) as global arrays split along their
  leading axis; each process supplies the rows of its own devices."""

  def place(x):
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])

  return jax.tree.map(place, tree)


def gather_to_host(tree: Any) -> Any:
  """NumPy copies of a pytree of (possibly global) arrays on every process.

  One process: `jax.device_get`. Several: `multihost_utils.process_allgather`, which
  assembles a global (not fully addressable) array on every process.
  """
  if jax.process_count() == 1:
    return jax.device_get(tree)
  return multihost_utils.process_allgather(tree, tiled=True)


def _key_data(keys: jax.Array):
  """(raw key bits as NumPy, a function turning bits back into `keys`' kind of key)."""
  if jnp.issubdtype(keys.dtype, jax.dtypes.prng_key):
    impl = jax.random.key_impl(keys)
    return np.asarray(jax.random.key_data(keys)), lambda bits: jax.random.wrap_key_data(bits, impl=impl)
  return np.asarray(keys), lambda bits: bits


def default_per_device(mesh: Mesh) -> str:
  """``"map"`` when this process drives several CPU devices of the mesh, else ``"vmap"``.

  jaxlib 0.10's CPU LAPACK kernels (triangular solve, Cholesky) split a batched call over
  the intra-op thread pool and block until the pieces are done; when as many devices as
  the pool has threads each run such a call at once, every thread waits and the program
  hangs (seen here with 4 forced host devices on 2 cores; jax 0.11 builds without that
  path). Running each device's runs one after another (`lax.map`) keeps every LAPACK call
  unbatched. Accelerators, and CPUs with one device per process, vmap.
  """
  local = [d for d in mesh.devices.flat if d.process_index == jax.process_index()]
  return "map" if len(local) > 1 and all(d.platform == "cpu" for d in local) else "vmap"


def shard_runs(
  train: Callable[[jax.Array, Any], tuple[Any, dict]],
  mesh: Mesh,
  *,
  per_device: Literal["auto", "vmap", "map"] = "auto",
  wrap_keys: Callable[[jax.Array], jax.Array] | None = None,
) -> Callable:
  """The jitted batched program: ``(key_bits [P, ...], hparams [P]) -> (states, metrics)``
  for P a multiple of the mesh size, inputs and outputs split along the ``"batch"`` axis.

  Each device runs its P / D rows on its own (`shard_map`; no collectives, so runs never
  wait for each other), with ``per_device="vmap"`` (one batched program), ``"map"``
  (`lax.map`, one run after another) or ``"auto"`` (`default_per_device`).
  `wrap_keys` turns the raw key bits back into typed keys (default: keys are raw).
  """
  if per_device not in ("auto", "vmap", "map"):
    raise ValueError(f"per_device must be 'auto', 'vmap' or 'map', got {per_device!r}")
  if per_device == "auto":
    per_device = default_per_device(mesh)
  wrap_keys = wrap_keys or (lambda bits: bits)

  def local_runs(key_bits, hparams):
    """This device's rows, with no cross-device traffic."""
    keys = wrap_keys(key_bits)
    if per_device == "vmap":
      return jax.vmap(train)(keys, hparams)
    return jax.lax.map(lambda run: train(*run), (keys, hparams))

  spec = PartitionSpec(BATCH_AXIS)
  # check_vma=False: the runs use no collectives, and user code (a constant reset state
  # in a scan carry, say) need not be written for shard_map's varying-axis type checks.
  return jax.jit(jax.shard_map(local_runs, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False))


def sharded_sweep_program(
  train: Callable[[jax.Array, Any], tuple[Any, dict]],
  sweep: "Sweep",
  devices: Sequence[jax.Device] | None = None,
  *,
  per_device: Literal["auto", "vmap", "map"] = "auto",
) -> tuple[Callable, tuple]:
  """The jitted sharded program and its padded, placed inputs: ``program(*inputs)`` runs
  the sweep (with the padding rows at the end). Build once, call as often as wanted (for
  timing, or to rerun without recompiling); `run_sharded_sweep` is the one-shot form."""
  if not all(hasattr(sweep, field) for field in ("keys", "hparams", "size")):
    raise TypeError(f"sweep must be a dpp_jax.Sweep, got {type(sweep).__name__}")
  mesh = batch_mesh(devices)
  key_bits, wrap_keys = _key_data(sweep.keys)
  program = shard_runs(train, mesh, per_device=per_device, wrap_keys=wrap_keys)
  padded = pad_batch((key_bits, sweep.hparams), padded_size(sweep.size, mesh.size))
  return program, shard_batch(padded, batch_sharding(mesh))


def run_sharded_sweep(
  train: Callable[[jax.Array, Any], tuple[Any, dict]],
  sweep: "Sweep",
  devices: Sequence[jax.Device] | None = None,
  *,
  per_device: Literal["auto", "vmap", "map"] = "auto",
):
  """The sweep's runs, the batch axis sharded over `devices`, as `run_sweep` returns them.

  The batch is padded to a multiple of the device count (the last run repeated), placed
  with `shard_batch`, run by `shard_runs` and the padding dropped.

  Args:
    train: ``train(key, hparams) -> (state, metrics)`` of one run (`make_train`).
    sweep: the runs (`make_sweep`), built identically on every process.
    devices: the devices to split the batch over; default `jax.devices()` (all devices
      of all processes).
    per_device: how a device runs its rows: ``"vmap"``, ``"map"`` or ``"auto"`` (map for
      several CPU devices in one process, vmap otherwise; `default_per_device`).

  Returns:
    (states, metrics) with a leading axis of `sweep.size` rows in the sweep's order; jax
    Arrays on one process, NumPy arrays gathered onto every process when there are
    several.

  Raises:
    TypeError: `sweep` is not a `Sweep`. ValueError: bad `devices` or `per_device`.
  """
  program, inputs = sharded_sweep_program(train, sweep, devices, per_device=per_device)
  out = program(*inputs)
  if jax.process_count() > 1:
    out = gather_to_host(out)
  return jax.tree.map(lambda x: x[: sweep.size], out)
