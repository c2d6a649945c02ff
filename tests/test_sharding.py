"""Sharded sweeps (dpp_jax/sharding.py) against the unsharded vmapped sweep.

Four CPU devices need ``XLA_FLAGS=--xla_force_host_platform_device_count=4`` before JAX
starts its backend, so the multi-device checks run this file as a script in a
subprocess (`_child`), which prints a JSON report the test asserts on. KDPP on the toy
line world in batches of 4 (no padding) and 6 (padded to 8) is compared run by run with
`run_sweep`: integer metrics exactly, float metrics and states to float rounding
(per-device programs differ from the one batched program in their batch size). A cheap
stand-in run (`_toy_train`: a LAPACK solve and a run-dependent while loop, compiled in a
fraction of a second) checks the layout, a device subset (4 runs on 3 devices, padded to
6) in both per-device modes, and the docs/guide/sweeps_and_scaling.md recipe for several hosts: two
processes of two CPU devices each, joined by `jax.distributed.initialize`, gather the
same results.
"""

import functools
import json
import os
import socket
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpp_jax.hparams import HParams
from dpp_jax.sharding import batch_mesh, default_per_device, pad_batch, padded_size
from dpp_jax.sweep import make_sweep

NUM_DEVICES = 4
EXACT = ("dictionary_size", "dictionary_added", "dictionary_full", "iteration", "success", "nan", "diverged", "trips")


def _problem():
  """(train, {batch size: sweep}) of the tiny line-world KDPP run the children use: a
  6-run sweep (2 seeds × 3 TOL values) and its first 4 runs, so one unsharded reference
  (of the 6) serves both."""
  from dpp_jax.learners import kdpp
  from dpp_jax.sweep import Sweep
  from dpp_jax.train import TrainConfig, make_train
  from toy_env import LineWorld

  env = LineWorld()
  train = make_train(env, kdpp(env.spec, capacity=48), TrainConfig(iterations=5, rollouts=2, steps=25))
  hp = HParams(eta=1.0, eta_explore=1.0, gamma=0.9, sigma=0.1, tol=0.05)
  six = make_sweep(hp, seeds=[0, 1], grid={"tol": [0.02, 0.1, 0.3]})
  four = Sweep(*(jax.tree.map(lambda x: x[:4], field) for field in six[:2]), six.seeds[:4], six.grid[:4],
               jax.tree.map(lambda x: x[:4], six.host_hparams))
  return train, {4: four, 6: six}


def _compare(states, metrics, ref_states, ref_metrics) -> dict:
  """Shapes, exact integer metrics, largest relative float differences."""
  case = {"shapes_ok": True, "exact_ok": True, "float_diff": 0.0, "state_diff": 0.0}
  for key, ref in ref_metrics.items():
    got, ref = np.asarray(metrics[key]), np.asarray(ref)
    case["shapes_ok"] &= got.shape == ref.shape
    if key in EXACT or ref.dtype == bool:
      case["exact_ok"] &= bool(np.array_equal(got, ref))
    else:
      scale = np.maximum(np.abs(ref.astype(np.float64)), 1.0)
      case["float_diff"] = max(case["float_diff"], float(np.max(np.abs(got - ref) / scale)))
  for got, ref in zip(jax.tree.leaves(states), jax.tree.leaves(ref_states)):
    got, ref = np.asarray(got, np.float64), np.asarray(ref, np.float64)
    case["shapes_ok"] &= got.shape == ref.shape
    case["state_diff"] = max(case["state_diff"], float(np.max(np.abs(got - ref) / np.maximum(np.abs(ref), 1.0))))
  first = next(iter(metrics.values()))
  case["rows"] = int(np.shape(first)[0])
  return case


def _toy_train(key, hparams):
  """A stand-in for a learning run that compiles in a fraction of a second, with what
  matters to sharding: a LAPACK solve (batched under vmap) and a while loop whose trip
  count differs between runs."""
  x = jax.random.normal(key, (6, 6))
  chol = jnp.linalg.cholesky(x @ x.T + hparams.eta * jnp.eye(6))
  alpha = jax.scipy.linalg.cho_solve((chol, True), jnp.ones(6))
  limit = 3 + (10 * hparams.tol).astype(jnp.int32)
  trips, value = jax.lax.while_loop(
    lambda c: c[0] < limit, lambda c: (c[0] + 1, 0.5 * c[1] + jnp.sum(alpha)), (jnp.int32(0), jnp.float32(0))
  )
  return {"chol": chol, "alpha": alpha}, {"trips": trips, "value": value}


def _child() -> dict:
  """Runs in the 4-device subprocess: sharded vs unsharded sweeps, as a JSON report."""
  from dpp_jax.sharding import batch_sharding, run_sharded_sweep, shard_batch, shard_runs
  from dpp_jax.sweep import run_sweep

  select_rows = lambda tree, n: jax.tree.map(lambda x: x[:n], tree)  # noqa: E731
  train, sweeps = _problem()
  devices = jax.devices()
  report = {"num_devices": len(devices), "per_device": default_per_device(batch_mesh()), "cases": []}

  # Where the rows live: a padded batch of 6 is 8 rows, 2 on each of the 4 devices.
  mesh = batch_mesh()
  padded = pad_batch((np.asarray(sweeps[6].keys), sweeps[6].hparams), padded_size(6, len(devices)))
  _, metrics = shard_runs(_toy_train, mesh)(*shard_batch(padded, batch_sharding(mesh)))
  shards = metrics["value"].addressable_shards
  report["layout"] = {
    "shape": list(metrics["value"].shape),
    "shard_rows": sorted(s.data.shape[0] for s in shards),
    "shard_devices": len({s.device for s in shards}),
  }

  # KDPP on the line world: no padding (B = 4 on 4) and padding (B = 6 on 4, 8 rows).
  ref_states, ref_metrics = run_sweep(train, sweeps[6])
  reference = {size: (select_rows(ref_states, size), select_rows(ref_metrics, size)) for size in sweeps}
  cases = [
    ("kdpp: run_sweep(shard=True), B=4 on 4 devices", 4, lambda s: run_sweep(train, s, shard=True), reference),
    ("kdpp: B=6 on 4 devices (padded to 8)", 6, lambda s: run_sharded_sweep(train, s), reference),
  ]
  # The toy run on a subset of the devices: B = 4 on 3 (6 rows). (Not per_device="vmap":
  # batched LAPACK calls on several CPU devices at once can hang, see sharding.py.)
  run = functools.partial(run_sharded_sweep, _toy_train, devices=devices[:3])
  cases.append(("toy: B=4 on 3 devices (padded to 6)", 4, run, {4: run_sweep(_toy_train, sweeps[4])}))
  for name, size, run, ref in cases:
    report["cases"].append({"name": name, "size": size, **_compare(*run(sweeps[size]), *ref[size])})
  return report


def test_sharded_sweeps_equal_the_unsharded_sweep_on_four_cpu_devices():
  env = dict(os.environ)
  env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={NUM_DEVICES}".strip()
  env.update(JAX_NUMPY_DTYPE_PROMOTION="strict", JAX_NUMPY_RANK_PROMOTION="raise", JAX_PLATFORMS="cpu")
  proc = subprocess.run(
    [sys.executable, __file__], env=env, capture_output=True, text=True, timeout=240,
    cwd=os.path.dirname(os.path.abspath(__file__)),
  )
  assert proc.returncode == 0, proc.stderr[-4000:]
  report = json.loads(proc.stdout.strip().splitlines()[-1])
  assert report["num_devices"] == NUM_DEVICES
  assert report["per_device"] == "map"  # several CPU devices in one process (see sharding.py)
  assert report["layout"] == {"shape": [8], "shard_rows": [2, 2, 2, 2], "shard_devices": NUM_DEVICES}
  assert len(report["cases"]) == 3
  for case in report["cases"]:
    assert case["shapes_ok"], case
    assert case["exact_ok"], case
    assert case["float_diff"] < 1e-3, case  # float32 rounding of two programs (1.1e-4 seen)
    assert case["state_diff"] < 1e-3, case
  assert [case["rows"] for case in report["cases"]] == [4, 6, 4]  # the padding rows were dropped


def _process_child(process_id: int, port: int) -> dict:
  """One of two processes (2 CPU devices each) of docs/guide/sweeps_and_scaling.md's multi-host recipe."""
  jax.config.update("jax_num_cpu_devices", 2)
  jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU cross-process gathers
  jax.distributed.initialize(coordinator_address=f"127.0.0.1:{port}", num_processes=2, process_id=process_id)
  from dpp_jax.sweep import run_sweep

  _, sweeps = _problem()
  states, metrics = run_sweep(_toy_train, sweeps[6], shard=True)  # the mesh spans both processes
  report = {"process_count": jax.process_count(), "device_count": jax.device_count(),
            "local_device_count": jax.local_device_count(), "gathered": type(metrics["value"]).__name__}
  with jax.default_device(jax.local_devices()[0]):  # the reference: this process alone
    report.update(_compare(states, metrics, *run_sweep(_toy_train, sweeps[6])))
  return report


def test_two_processes_joined_by_jax_distributed_gather_the_same_results():
  with socket.socket() as sock:
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
  env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_NUMPY_DTYPE_PROMOTION="strict", JAX_NUMPY_RANK_PROMOTION="raise")
  env["XLA_FLAGS"] = " ".join(f for f in env.get("XLA_FLAGS", "").split() if "device_count" not in f)
  procs = [
    subprocess.Popen(
      [sys.executable, __file__, "--process", str(i), str(port)], env=env, stdout=subprocess.PIPE,
      stderr=subprocess.PIPE, text=True, cwd=os.path.dirname(os.path.abspath(__file__)),
    )
    for i in range(2)
  ]
  try:
    outputs = [p.communicate(timeout=240) for p in procs]
  finally:
    for p in procs:
      if p.poll() is None:
        p.kill()
  for p, (out, err) in zip(procs, outputs):
    assert p.returncode == 0, err[-4000:]
  for out, _ in outputs:
    report = json.loads(out.strip().splitlines()[-1])
    assert (report["process_count"], report["device_count"], report["local_device_count"]) == (2, 4, 2)
    assert report["gathered"] == "ndarray"  # process_allgather: full results on every process
    assert report["shapes_ok"] and report["exact_ok"], report
    assert report["float_diff"] < 1e-5 and report["state_diff"] < 1e-5, report
    assert report["rows"] == 6


def test_pad_batch_repeats_the_last_run():
  sweep = make_sweep(HParams(), seeds=[3, 4, 5])
  keys, hparams = pad_batch((np.asarray(sweep.keys), sweep.hparams), 4)
  assert keys.shape == (4, 2)
  np.testing.assert_array_equal(keys[3], keys[2])
  np.testing.assert_array_equal(keys[:3], np.asarray(sweep.keys))
  assert hparams.eta.shape == (4,)
  assert [padded_size(b, 4) for b in (1, 4, 5, 8, 9)] == [4, 4, 8, 8, 12]
  with pytest.raises(ValueError, match="size=2"):
    pad_batch(np.zeros((3, 2)), 2)
  with pytest.raises(ValueError, match="leading batch axis"):
    pad_batch((np.zeros((3,)), np.zeros((4,))), 4)


@pytest.mark.parametrize("per_device", ["vmap", "map"])
def test_run_sharded_sweep_equals_run_sweep_in_this_process(per_device):
  from dpp_jax.sharding import run_sharded_sweep
  from dpp_jax.sweep import run_sweep

  sweep = make_sweep(HParams(), seeds=range(3), grid={"tol": [0.1, 0.5]})
  states, metrics = run_sharded_sweep(_toy_train, sweep, per_device=per_device)
  case = _compare(states, metrics, *run_sweep(_toy_train, sweep))
  assert case["shapes_ok"] and case["exact_ok"] and case["rows"] == 6, case
  assert case["float_diff"] < 1e-5 and case["state_diff"] < 1e-5, case
  assert len(set(np.asarray(metrics["trips"]).tolist())) == 2  # the runs' loops differ
  with pytest.raises(ValueError, match="per_device"):
    run_sharded_sweep(_toy_train, sweep, per_device="pmap")
  if per_device == "map":  # typed keys travel as their bits and are wrapped back per device
    typed = sweep._replace(keys=jax.random.wrap_key_data(sweep.keys))
    _, typed_metrics = run_sharded_sweep(_toy_train, typed, per_device=per_device)
    np.testing.assert_array_equal(typed_metrics["value"], metrics["value"])


def test_batch_mesh_and_per_device_default_on_one_device():
  mesh = batch_mesh()
  assert mesh.axis_names == ("batch",) and mesh.size == len(jax.devices())
  assert default_per_device(mesh) == ("vmap" if len(jax.devices()) == 1 else "map")
  with pytest.raises(ValueError, match="devices must not be empty"):
    batch_mesh([])
  with pytest.raises(ValueError, match="distinct"):
    batch_mesh([jax.devices()[0]] * 2)


if __name__ == "__main__":
  if sys.argv[1:2] == ["--process"]:
    print(json.dumps(_process_child(int(sys.argv[2]), int(sys.argv[3]))))
  else:
    print(json.dumps(_child()))
