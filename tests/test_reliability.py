"""Nothing lost, nothing silent: every class of bad input is refused before compiling,
naming the parameter (float32 casts, traced checks, shapes, seeds, outputs, memory,
silent no-op flags)."""

import json
import os
import re
import tempfile
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpp_jax import checkpoint as ck
from dpp_jax import cli
from dpp_jax.chunked import train_with_checkpoints
from dpp_jax.hparams import (
  HParams, check_hparams_shapes, hparams_violations, raise_if_invalid, validate_hparams, violation_fields)
from dpp_jax.learners import kdpp
from dpp_jax.resources import check_run_fits, estimate_run_bytes
from dpp_jax.sweep import make_sweep
from dpp_jax.train import TrainConfig, make_trainer
from toy_env import LineWorld

TINY = ["--kinematics", "analytic", "--dof", "2", "-T", "1", "-I", "1", "-J", "5", "--seeds", "1", "--capacity", "8"]


@pytest.fixture
def no_compile(monkeypatch):
  """Makes building the trainer fail: a check that passes this ran before compiling."""
  def refuse(*a, **k):
    raise AssertionError("the trainer was built: the check came too late")
  monkeypatch.setattr(cli, "make_trainer", refuse)


def _cli_error(capsys, argv):
  """(exit code, stderr) of `dpp-train argv`; argparse errors exit through SystemExit."""
  try:
    code = cli.main(argv)
  except SystemExit as e:
    code = e.code
  return code, capsys.readouterr().err


# ----------------------------------------------------------------------------- 1. float32 casts


@pytest.mark.parametrize(
  "field,value,needle",
  [
    ("eta", 1e-50, "eta=1e-50 rounds to 0.0 in float32"),
    ("eta", 1e-40, "eta=1e-40 is subnormal in float32"),
    ("eta_explore", 1e39, "eta_explore=1e+39 overflows to inf in float32"),
    ("sigma", 1e39, "sigma=1e+39 overflows to inf in float32"),
    ("sigma", 1e20, "sigma**2 overflows float32"),
    ("sigma", 1e-20, "sigma**2 underflows float32"),
    ("gamma", 0.999999999, "gamma=0.999999999 rounds to 1.0 in float32"),
    ("tol", 1e-46, "tol=1e-46 rounds to 0.0 in float32"),
    ("beta", 1e-45, "beta=1e-45"),
    ("state_bandwidth", 1e-20, "state_bandwidth**2 (the kernels divide by it) underflows float32"),
    ("action_bandwidth", 1e39, "action_bandwidth=1e+39 overflows"),
    ("learning_rate", 1e-50, "learning_rate=1e-50 rounds to 0.0"),
  ],
)
def test_values_valid_in_float64_but_broken_in_float32_are_refused(field, value, needle):
  with pytest.raises(ValueError, match=re.escape(needle)) as err:
    validate_hparams(HParams()._replace(**{field: value}))
  assert str(err.value).startswith(field) and "allowed" in str(err.value)
  with pytest.raises(ValueError, match=field):
    make_sweep(HParams(), seeds=[0], grid={field: [HParams()._field_defaults[field], value]})


def test_float64_runs_accept_what_float32_refuses(x64):
  validate_hparams(HParams(gamma=0.999999999, eta=1e-50))
  assert make_sweep(HParams(gamma=0.999999999), seeds=[0]).hparams.gamma.dtype == jnp.float64


def test_the_cli_refuses_an_eta_that_is_zero_in_float32(capsys, tmp_path, no_compile):
  code, err = _cli_error(capsys, [*TINY, "--eta", "1e-50", "--out", str(tmp_path / "o")])
  assert code == 2 and "dpp-train: error: eta=1e-50 rounds to 0.0 in float32" in err


# ----------------------------------------------------------------------------- 2. traced checks


@pytest.mark.parametrize("field,value,allowed", [("eta", -1.0, "eta > 0"), ("gamma", 1.5, "0 < gamma < 1"),
                                                 ("tol", 0.0, "tol > 0"), ("eta", 1e-40, "eta > 0")])
def test_hparams_violations_under_jit_name_the_field(field, value, allowed):
  hp = HParams()._replace(**{field: value}).as_arrays()
  mask = jax.jit(hparams_violations)(hp)
  assert mask.dtype == jnp.int32 and mask.shape == ()
  assert violation_fields(mask) == [field]
  with pytest.raises(ValueError, match=rf"invalid hyperparameter\(s\) {field} .*{field}: allowed {allowed}"):
    raise_if_invalid(mask)
  assert int(jax.jit(hparams_violations)(HParams().as_arrays())) == 0
  raise_if_invalid(jax.jit(hparams_violations)(HParams().as_arrays()))  # no error


def test_a_jitted_train_with_a_bad_eta_is_caught_by_the_traced_mask():
  """`jax.jit(train)` skips validate_hparams (tracers) and runs; the mask computed in the
  same program flags it, per run under vmap, and raise_if_invalid names eta and the run."""
  env = LineWorld()
  trainer = make_trainer(env, kdpp(env.spec, capacity=8), TrainConfig(iterations=2, rollouts=1, steps=4))

  def train_checked(key, hp):
    _, metrics = trainer.train(key, hp)
    return dict(metrics, invalid_hparams=jnp.broadcast_to(hparams_violations(hp), metrics["test_reward"].shape))

  bad = HParams(eta=-1.0).as_arrays()
  metrics = jax.jit(train_checked)(jax.random.PRNGKey(0), bad)  # runs silently ...
  with pytest.raises(ValueError, match=r"eta .*eta: allowed eta > 0"):  # ... unless the mask is read
    raise_if_invalid(metrics)
  hp = jax.tree.map(lambda v: jnp.stack([v, v]), HParams().as_arrays())._replace(
    gamma=jnp.asarray([0.9, 1.5], jnp.result_type(float)))
  keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(2, dtype=jnp.uint32))
  metrics = jax.jit(jax.vmap(train_checked))(keys, hp)
  assert metrics["invalid_hparams"].shape == (2, 2)
  with pytest.raises(ValueError, match=r"gamma in run\(s\) \[1\].*0 < gamma < 1"):
    raise_if_invalid(metrics)
  assert hparams_violations(hp, batch_ndim=1).tolist() == [0, 1 << HParams._fields.index("gamma")]
  with pytest.raises(KeyError, match="invalid_hparams"):
    raise_if_invalid({"test_reward": metrics["test_reward"]})


def test_train_with_checkpoints_stops_on_the_mask_before_saving(tmp_path):
  env = LineWorld()
  learner = kdpp(env.spec, capacity=8)
  cfg = TrainConfig(iterations=2, rollouts=1, steps=4)
  trainer = make_trainer(env, learner, cfg)

  def run(state, hp, n):
    state, metrics = trainer.run(state, hp, n)
    return state, dict(metrics, invalid_hparams=jnp.broadcast_to(hparams_violations(hp), (n,)))

  checked = trainer._replace(run=run)
  hp = HParams(tol=0.0).as_arrays()  # concrete: the host check would refuse it, so init it under jit
  state = jax.jit(trainer.init)(jax.random.PRNGKey(0), hp)
  c = ck.Checkpointer(tmp_path / "ckpt")
  with pytest.raises(ValueError, match=r"tol .*tol: allowed tol > 0"):
    train_with_checkpoints(checked, state, hp, 2, 1, c, meta=ck.run_meta(env, learner, cfg))
  assert c.all_steps() == []
  c.close()


# ----------------------------------------------------------------------------- 3. shapes and seeds

SPEC = types.SimpleNamespace(name="fake", obs_size=3, action_table=np.zeros((5, 2)))


def test_shapes_are_checked_against_the_env_spec():
  check_hparams_shapes(HParams(state_bandwidth=np.ones(3), action_bandwidth=np.ones(2)), SPEC)
  with pytest.raises(ValueError, match=r"state_bandwidth has shape \[4\] per run: allowed a scalar or \[3\]"):
    check_hparams_shapes(HParams(state_bandwidth=np.ones(4)), SPEC)
  with pytest.raises(ValueError, match=r"action_bandwidth has shape \[3\] per run: allowed a scalar or \[2\]"):
    check_hparams_shapes(HParams(action_bandwidth=np.ones(3)), SPEC)
  with pytest.raises(ValueError, match=r"eta has shape \[2\] per run: allowed a scalar"):
    check_hparams_shapes(HParams(eta=np.ones(2)), SPEC)
  sweep = make_sweep(HParams(state_bandwidth=np.ones(3)), seeds=[0, 1], spec=SPEC)
  check_hparams_shapes(sweep.hparams, SPEC, batch_shape=(2,))
  with pytest.raises(ValueError, match=r"eta has shape \[2\]: its leading axes must be the batch shape \[3\]"):
    check_hparams_shapes(sweep.hparams, SPEC, batch_shape=(3,))
  with pytest.raises(ValueError, match=r"state_bandwidth has shape \[2\] per run"):
    make_sweep(HParams(state_bandwidth=np.ones(2)), seeds=[0], spec=SPEC)
  with pytest.raises(ValueError, match=r"eta in base has shape \[2\]: allowed a scalar"):
    make_sweep(HParams(eta=np.array([0.1, 0.2])), seeds=[0])  # a vector eta in a single run


@pytest.mark.parametrize("seeds,needle", [([-1], "seed -1 is out of range"), ([2**32], "seed 4294967296 is out"),
                                          ([0.5], "0.5 is not an integer"), ([], "seeds must not be empty")])
def test_seeds_outside_uint32_are_refused(seeds, needle):
  with pytest.raises(ValueError, match=needle):
    make_sweep(HParams(), seeds=seeds)
  assert make_sweep(HParams(), seeds=[2**32 - 1]).seeds.tolist() == [2**32 - 1]


@pytest.mark.parametrize("args", [["--seed-offset", "-1"], ["--seed-offset", str(2**32 - 1), "--seeds", "2"],
                                  ["--seed-offset", str(2**40)]])
def test_the_cli_refuses_seed_offsets_outside_uint32(capsys, tmp_path, no_compile, args):
  code, err = _cli_error(capsys, [*TINY, *args, "--out", str(tmp_path / "o")])
  assert code == 2 and "dpp-train: error: seed-offset=" in err and "2**32" in err and "Traceback" not in err


# ----------------------------------------------------------------------------- 4. outputs


def _writable(path) -> bool:
  try:
    fd, name = tempfile.mkstemp(dir=path)
  except OSError:
    return False
  os.close(fd)
  os.remove(name)
  return True


def test_unwritable_outputs_are_refused_before_compiling(capsys, tmp_path, no_compile):
  a_file = tmp_path / "file"
  a_file.write_text("x")
  code, err = _cli_error(capsys, [*TINY, "--out", str(a_file)])
  assert code == 2 and f"--out {a_file} is a file" in err
  code, err = _cli_error(capsys, [*TINY, "--out", str(tmp_path / "o"), "--checkpoint-dir", str(a_file)])
  assert code == 2 and f"--checkpoint-dir {a_file} is a file" in err
  read_only = tmp_path / "ro"
  read_only.mkdir()
  read_only.chmod(0o555)
  try:
    if _writable(read_only):  # root writes anywhere: use a read-only filesystem instead
      read_only = "/sys/kernel"
      if not os.path.isdir(read_only) or _writable(read_only):
        pytest.skip("no read-only directory to test with")
    code, err = _cli_error(capsys, [*TINY, "--out", str(read_only)])
    assert code == 2 and f"--out {read_only} is not a writable directory" in err
    code, err = _cli_error(capsys, [*TINY, "--out", str(tmp_path / "o2"), "--checkpoint-dir", str(read_only)])
    assert code == 2 and f"--checkpoint-dir {read_only} is not a writable directory" in err
  finally:
    (tmp_path / "ro").chmod(0o755)


def test_an_earlier_runs_metrics_need_overwrite(capsys, tmp_path, monkeypatch):
  out = tmp_path / "o"
  out.mkdir()
  (out / "metrics.csv").write_text("run,seed\n0,0\n")
  with monkeypatch.context() as m:
    m.setattr(cli, "make_trainer", lambda *a, **k: (_ for _ in ()).throw(AssertionError("compiled")))
    code, err = _cli_error(capsys, [*TINY, "--out", str(out)])
  assert code == 2 and "already holds a run's metrics.csv: pass --overwrite" in err
  assert (out / "metrics.csv").read_text() == "run,seed\n0,0\n"
  assert cli.main([*TINY, "--out", str(out), "--overwrite", "--quiet"]) == 0
  assert (out / "metrics.csv").read_text().count("\n") == 2  # header + 1 run × 1 iteration


def test_a_checkpoint_dir_another_process_writes_is_refused(capsys, tmp_path):
  """The CLI side of the lock: a writer held by another process (a child that opened the
  directory) makes dpp-train exit 2 naming the directory; nothing in it was removed."""
  import subprocess
  import sys
  import textwrap

  directory = tmp_path / "ckpt"
  unfinished = directory / "7.orbax-checkpoint-tmp-1"
  unfinished.mkdir(parents=True)
  holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
    import sys, time
    from dpp_jax import checkpoint as ck
    c = ck.Checkpointer({str(directory)!r})
    print("holding", flush=True)
    sys.stdin.read()
  """)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
  try:
    assert holder.stdout.readline().strip() == "holding"
    unfinished.mkdir()  # the holder's cleanup ran before; this one stands for its live save
    code, err = _cli_error(capsys, [*TINY, "--out", str(tmp_path / "o"), "--checkpoint-dir", str(directory)])
    assert code == 2 and f"checkpoint directory {directory} is in use by another writer" in err
    assert unfinished.is_dir()
  finally:
    holder.stdin.close()
    holder.wait(timeout=60)
    holder.stdout.close()


# ----------------------------------------------------------------------------- 5. resources


def test_estimate_run_bytes_counts_buffer_gram_factor_and_batch():
  got = estimate_run_bytes(10, 5, 100, 4, capacity=64, runs=3, dtype=np.float32)
  assert got == 3 * 4 * (10 * 5 * 100 * 10 + 2 * 64 * 64 + 5 * 100 * 10)
  assert estimate_run_bytes(10, 5, 100, 4, dtype=np.float64) == 8 * (10 * 5 * 100 * 10 + 5 * 100 * 10)
  with pytest.raises(ValueError, match=r"needs at least .* GiB .*2·64².* only .* GiB of test memory is available.*--capacity"):
    check_run_fits(10, 5, 100, 4, capacity=64, runs=3, available=1000, where="test memory")
  check_run_fits(10, 5, 100, 4, capacity=64, runs=3, available=10**9, where="test memory")


@pytest.mark.parametrize("args,needle", [(["--capacity", "100000000"], "2·100000000²"),
                                         (["-T", "1000000000"], "1000000000·1·5·")])
def test_the_cli_refuses_runs_that_cannot_fit(capsys, tmp_path, no_compile, args, needle):
  code, err = _cli_error(capsys, [*TINY, *args, "--out", str(tmp_path / "o")])
  assert code == 2 and needle in err and "available" in err and ("--capacity" in err and "--iterations" in err)


# ----------------------------------------------------------------------------- 7. silent no-ops


@pytest.mark.parametrize("args,needle", [
  (["--eta", "0.1,,0.2"], "argument --eta: empty item"),
  (["--tol", "0.1,"], "argument --tol: empty item"),
  (["--eta", "0.1,0.1"], "hyperparameter 'eta' lists 0.1 and 0.1"),
  (["--gamma", "0.9,0.9000000001"], "hyperparameter 'gamma' lists"),
  (["--env", "pendulum", "--dof", "3"], "--dof applies to --env reacher, not to --env pendulum"),
  (["--env", "finger", "--kinematics", "mjx"], "--kinematics applies to --env reacher"),
  (["--env", "pendulum", "--actions", "all_joints"], "--actions applies to --env reacher"),
  (["--env", "pendulum", "--angles", "absolute"], "--angles applies to --env reacher"),
  (["--torques", "nine"], "--torques applies to --env pendulum, not to --env reacher"),
])
def test_silent_no_ops_are_errors(capsys, tmp_path, no_compile, args, needle):
  argv = [a for a in TINY if a not in ("--kinematics", "analytic", "--dof", "2")] if "--env" in args else TINY
  code, err = _cli_error(capsys, [*argv, *args, "--out", str(tmp_path / "o")])
  assert code == 2 and needle in err


def test_a_full_ludpp_active_set_is_reported(capsys, tmp_path):
  out = tmp_path / "o"
  code = cli.main(["--kinematics", "analytic", "--dof", "2", "-T", "1", "-I", "2", "-J", "10", "--seeds", "1",
                   "--algo", "ludpp", "--rbf-per-dim", "3", "--nearest", "2", "--active-capacity", "2",
                   "--out", str(out), "--quiet"])
  assert code == 0
  err = capsys.readouterr().err
  assert "warning: the active set filled up (--active-capacity 2) in 1 run(s)" in err
  assert json.loads((out / "summary.json").read_text())["active_set_full_runs"] == 1
