"""KDPP's fit against a float64 NumPy reference, and the incremental Gram against the full one."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpp_jax.buffer import Transitions, buffer_add, buffer_init
from dpp_jax.hparams import HParams
from dpp_jax.learners import kdpp
from dpp_jax.learners import kernel_exec as ex
from dpp_jax.learners.kernel_exec import KernelExecution
from dpp_jax.train import TrainConfig, make_train
from toy_env import LineWorld


def _np_kernel(x, y, rho):
  return np.exp(-(((x[:, None, :] - y[None, :, :]) / rho) ** 2).sum(-1))


def _np_softmax_mean(psi, eta):
  z = eta * (psi - psi.max(axis=1, keepdims=True))
  p = np.exp(z) / np.exp(z).sum(axis=1, keepdims=True)
  return (p * psi).sum(axis=1)


@pytest.mark.parametrize("prior,ridge,column_block", [("zero", "feature", 0), ("mean", "feature", 0), ("min", "feature", 0),
                                                     ("zero", "sor", 0), ("mean", "sor", 0), ("min", "sor", 0),
                                                     ("mean", "feature", 8), ("min", "sor", 5)])
def test_one_fit_equals_numpy_reference(x64, prior, ridge, column_block):
  """Two fits on random transitions; the second (non-zero Ψ_k) is checked in float64,
  with the kernel rows in one block and in blocks of 8 and 5 of the 40 slots."""
  env = LineWorld()
  spec = env.spec
  learner = kdpp(spec, capacity=40, prior=prior, ridge=ridge, execution=KernelExecution(column_block=column_block))
  hp = HParams(eta=0.7, gamma=0.9, sigma=0.2, tol=0.1, state_bandwidth=0.8, action_bandwidth=1.3).as_arrays()
  rng = np.random.default_rng(0)
  buffer = buffer_init(60, 1)
  state = learner.init(jax.random.PRNGKey(0), hp)
  batches = []
  for _ in range(2):
    obs = rng.uniform(-1, 1, size=(30, 1))
    batch = Transitions(jnp.asarray(obs), jnp.asarray(rng.integers(0, 3, 30), jnp.int32),
                        jnp.asarray(rng.normal(size=30)), jnp.asarray(obs + rng.normal(scale=0.1, size=(30, 1))))
    batches.append(batch)
    buffer = buffer_add(buffer, batch)
    prev = state
    state, _ = learner.fit(state, buffer, batch, hp)

  # Reference for the second fit, from the previous state's weights and the new dictionary.
  d = state.dictionary
  size = int(d.size)
  pts = np.asarray(d.points)[:size]
  table = spec.action_table
  scale = spec.obs_scale
  obs = np.concatenate([np.asarray(b.obs) for b in batches]) / scale
  nxt = np.concatenate([np.asarray(b.next_obs) for b in batches]) / scale
  act = np.concatenate([np.asarray(b.action) for b in batches])
  rew = np.concatenate([np.asarray(b.reward) for b in batches])
  alpha_prev = np.asarray(prev.alpha)[:size]
  b_prev = float(prev.offset)
  ka = _np_kernel(pts[:, 1:], table, 1.3)  # [C, A]

  def psi_all(s):
    return (_np_kernel(s, pts[:, :1], 0.8) * alpha_prev) @ ka + b_prev

  p_s, p_n = psi_all(obs), psi_all(nxt)
  y = p_s[np.arange(len(act)), act] + rew + 0.9 * _np_softmax_mean(p_n, 0.7) - _np_softmax_mean(p_s, 0.7)
  phi = _np_kernel(obs, pts[:, :1], 0.8) * ka[:, act].T
  offset = {"zero": 0.0, "mean": y.mean(), "min": y.min()}[prior]
  reg = 0.2**2 * len(y)
  k_dd = _np_kernel(np.concatenate([pts[:, :1], pts[:, 1:]], 1), np.concatenate([pts[:, :1], pts[:, 1:]], 1), np.array([0.8, 1.3]))
  penalty = reg * (np.eye(size) if ridge == "feature" else k_dd)
  alpha_ref = np.linalg.solve(phi.T @ phi + penalty, phi.T @ (y - offset))
  np.testing.assert_allclose(np.asarray(state.alpha)[:size], alpha_ref, rtol=1e-7, atol=1e-8)
  assert np.all(np.asarray(state.alpha)[size:] == 0)
  np.testing.assert_allclose(float(state.offset), offset, rtol=1e-10)


@pytest.mark.parametrize("window,column_block", [(1, 0), (3, 0), (64, 0), (3, 8), (64, 16)])
def test_incremental_gram_equals_full_recomputation(x64, window, column_block):
  env = LineWorld()
  cfg = TrainConfig(iterations=6, rollouts=3, steps=20)
  hp = HParams(eta=1.0, eta_explore=1.0, gamma=0.9, sigma=0.1, tol=0.05).as_arrays()
  key = jax.random.PRNGKey(1)
  out = {}
  for gram in ("incremental", "full"):
    learner = kdpp(env.spec, capacity=48,
                   execution=KernelExecution(gram=gram, gram_window=window, column_block=column_block))
    out[gram] = jax.jit(make_train(env, learner, cfg))(key, hp)
  (s_inc, m_inc), (s_full, m_full) = out["incremental"], out["full"]
  np.testing.assert_array_equal(m_inc["dictionary_size"], m_full["dictionary_size"])
  assert int(m_inc["dictionary_size"][-1]) > int(m_inc["dictionary_size"][0])  # it did grow
  np.testing.assert_allclose(s_inc.learner_state.gram, s_full.learner_state.gram, rtol=1e-10, atol=1e-10)
  np.testing.assert_allclose(s_inc.learner_state.alpha, s_full.learner_state.alpha, rtol=1e-7, atol=1e-7)
  np.testing.assert_allclose(m_inc["test_reward"], m_full["test_reward"], rtol=1e-9)


@pytest.mark.parametrize("capacity,setting,width", [(1024, 128, 128), (5000, 128, 125), (48, 128, 48), (4099, 128, 4099),
                                                    (1024, 0, 1024), (40, 8, 8), (40, 7, 5), (96, 64, 48),
                                                    (1024, None, 128)])  # None: 128 on the CPU, where the tests run
def test_column_block_is_a_divisor_of_the_capacity_or_the_capacity(capacity, setting, width):
  from dpp_jax.learners.kernel import kernel_spec

  config = kdpp(LineWorld().spec, capacity=capacity, execution=KernelExecution(column_block=setting)).config
  assert kernel_spec(LineWorld().spec, config, "dpp", "one_shot").plan.block == width


@pytest.mark.parametrize("batch,setting,chunk", [(500, 2, 1000), (500, 0, 500), (500, 1, 500), (500, 50, 25000),
                                                 (500, None, 1000), (60, None, 120), (8, 3, 24)])
def test_sample_chunk_is_whole_batches(batch, setting, chunk):
  plan = ex.plan(KernelExecution(chunk_batches=setting), 40)
  assert ex.sample_chunk(plan, batch) == chunk  # None: 2 on the CPU, where the tests run


def test_the_backend_defaults_fill_only_what_is_left_open():
  """None takes the backend's value (128-slot blocks and 2-batch chunks on the CPU, one
  block and one batch elsewhere); a given value is kept on every backend."""
  assert ex.plan(KernelExecution(), 1024, backend="cpu")[1:3] == (128, 2)
  assert ex.plan(KernelExecution(), 1024, backend="gpu")[1:3] == (1024, 1)
  assert ex.plan(KernelExecution(), 1024, backend="tpu")[1:3] == (1024, 1)
  assert ex.plan(KernelExecution(column_block=64, chunk_batches=3), 1024, backend="gpu")[1:3] == (64, 3)
  assert ex.resolve(KernelExecution(), "gpu") == KernelExecution(column_block=0, chunk_batches=1)


@pytest.mark.parametrize("learner_name", ["kdpp", "klspi"])
def test_chunks_of_several_batches_equal_one_batch_per_chunk(x64, learner_name):
  """The sums over the reused samples in chunks of 1, 2, 4 (the last one padded past the
  buffer's 6) and 6 batches: the same run (sizes, Gram, α, test rewards) to float64
  rounding, for the regression and LSTD-Q, with dictionary growth in every iteration's new
  columns."""
  from dpp_jax import learners

  env = LineWorld()
  cfg = TrainConfig(iterations=6, rollouts=3, steps=20)  # batches of 60, buffer of 360
  hp = HParams(eta=1.0, eta_explore=1.0, gamma=0.9, sigma=0.1, tol=0.05).as_arrays()
  make = getattr(learners, learner_name)
  out = {g: jax.jit(make_train(env, make(env.spec, capacity=48,
                                          execution=KernelExecution(gram_window=3, chunk_batches=g)), cfg))(
    jax.random.PRNGKey(2), hp) for g in (1, 2, 4, 6)}
  (s0, m0) = out[1]
  assert int(m0["dictionary_size"][-1]) > int(m0["dictionary_size"][0])
  for g in (2, 4, 6):
    s, m = out[g]
    np.testing.assert_array_equal(m["dictionary_size"], m0["dictionary_size"])
    np.testing.assert_allclose(s.learner_state.gram, s0.learner_state.gram, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(s.learner_state.alpha, s0.learner_state.alpha, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(m["test_reward"], m0["test_reward"], rtol=1e-9)


def test_checkpoints_do_not_compare_the_execution_fields():
  """The execution (`KernelConfig.execution`, an `ExecutionOptions`) changes how a fit is
  computed, not its state: a run resumes under another one; the algorithm's fields are
  compared."""
  from dpp_jax import checkpoint as ck
  from dpp_jax.learners.base import ExecutionOptions

  env = LineWorld()
  config = TrainConfig(iterations=2, rollouts=1, steps=4)
  hp = HParams().as_arrays()

  def meta(execution=KernelExecution(), **kw):
    return ck.run_meta(env, kdpp(env.spec, capacity=64, execution=execution, **kw), config, hp, seeds=[0])

  assert isinstance(kdpp(env.spec).config.execution, ExecutionOptions)
  one = KernelExecution(column_block=0, gram_window=64, chunk_batches=1, successor_rows=False, gram="full", buckets=0)
  other = KernelExecution(column_block=8, gram_window=32, chunk_batches=4, buckets=16)
  assert ck.meta_differences(meta(one), meta(other)) == []
  assert ck.meta_differences(meta(), meta(prior="zero")) != []


def test_execution_options_are_refused_as_algorithm_options():
  """An execution setting passed beside the algorithm's options is refused, naming where it
  goes; so is an execution that is not a `KernelExecution`."""
  with pytest.raises(TypeError, match=r"column_block: an execution option .* execution=KernelExecution\(column_block"):
    kdpp(LineWorld().spec, capacity=16, column_block=0)
  with pytest.raises(TypeError, match="execution must be a KernelExecution, got dict"):
    kdpp(LineWorld().spec, execution={"column_block": 0})


def test_blocked_fit_skips_the_empty_blocks_and_matches_one_block():
  """A dictionary of a few dozen entries in 64 slots: blocks of 8 compute only the blocks
  that hold entries (the trip count follows the size), and the fit equals the one-block fit
  in float32 to rounding."""
  from dpp_jax.learners import kernel as K

  def ks_of(env, block):
    return K.kernel_spec(env.spec, kdpp(env.spec, capacity=64, execution=KernelExecution(column_block=block)).config,
                         "dpp", "one_shot")

  env = LineWorld()
  hp = HParams(eta=0.7, gamma=0.9, sigma=0.2, tol=0.1, state_bandwidth=0.8, action_bandwidth=1.3).as_arrays()
  rng = np.random.default_rng(3)
  obs = rng.uniform(-1, 1, size=(30, 1))
  batch = Transitions(jnp.asarray(obs, jnp.float32), jnp.asarray(rng.integers(0, 3, 30), jnp.int32),
                      jnp.asarray(rng.normal(size=30), jnp.float32),
                      jnp.asarray(obs + rng.normal(scale=0.1, size=(30, 1)), jnp.float32))
  out = {}
  for block in (0, 8):
    learner = kdpp(env.spec, capacity=64, execution=KernelExecution(column_block=block))
    buffer = buffer_add(buffer_init(60, 1), batch)
    state, _ = learner.fit(learner.init(jax.random.PRNGKey(0), hp), buffer, batch, hp)
    state, metrics = learner.fit(state, buffer_add(buffer, batch), batch, hp)
    out[block] = (state, metrics)
  size = int(out[8][0].dictionary.size)
  assert 0 < size <= 40 and int(ex.filled_blocks(ks_of(env, 8).plan, size)) == -(-size // 8)  # blocks left out
  np.testing.assert_allclose(out[8][0].alpha, out[0][0].alpha, rtol=1e-4, atol=1e-4)
  np.testing.assert_allclose(out[8][0].gram, out[0][0].gram, rtol=1e-5, atol=1e-5)
  obs32, rho = jnp.asarray(obs, jnp.float32), jnp.full((1,), 0.8)
  rows = np.asarray(K.filled_state_kernel(ks_of(env, 8), out[8][0].dictionary, obs32, rho))
  np.testing.assert_allclose(rows, K.state_kernel(ks_of(env, 0), out[8][0].dictionary, obs32, rho), rtol=1e-6)
  assert np.all(rows[:, size:] == 0) and np.any(rows[:, size - 1] > 0)


@pytest.mark.parametrize("field,value", [("regularizer", "sigma"), ("prior", "max"), ("ridge", "full"),
                                         ("capacity", 0), ("capacity", 1.5)])
def test_unknown_kernel_options_are_refused_naming_the_field(field, value):
  from dpp_jax.learners.kernel import KernelConfig

  with pytest.raises(ValueError, match=f"{field}( must be|=.* out of range)"):
    KernelConfig(**{field: value})


@pytest.mark.parametrize("field,value", [("column_block", -1), ("column_block", 1.5), ("chunk_batches", -1),
                                         ("gram", "none"), ("gram_window", 0), ("successor_rows", 1),
                                         ("buckets", -1)])
def test_unknown_execution_options_are_refused_naming_the_field(field, value):
  with pytest.raises(ValueError, match=f"{field}( must be|=.* out of range)"):
    KernelExecution(**{field: value})


def _chained_transitions(rng, rollouts, steps, broken=()):
  """Rollouts stored step by step (next_obs[t] = obs[t + 1] within a rollout), with the
  chain broken after the rows in `broken`."""
  obs = rng.uniform(-1, 1, size=(rollouts, steps + 1, 1))
  o, n = obs[:, :-1].reshape(-1, 1).copy(), obs[:, 1:].reshape(-1, 1).copy()
  for r in broken:
    n[r] = rng.uniform(-1, 1, size=1)
  return Transitions(obs=jnp.asarray(o), action=jnp.asarray(rng.integers(0, 3, size=o.shape[0]), jnp.int32),
                     reward=jnp.asarray(rng.uniform(-1, 0, size=o.shape[0])), next_obs=jnp.asarray(n))


def test_next_state_rows_reuse_the_next_row_exactly_where_it_is_the_next_state(x64):
  """Given marker rows for k_s and f at s_n, `next_state_rows` returns the next row's
  markers where s'_n is that row's state and the computed kernel rows elsewhere; with more
  unchained rows than a gather holds, every row is computed."""
  from dpp_jax.learners import kernel

  env = LineWorld()
  learner = kdpp(env.spec, capacity=16, execution=KernelExecution(successor_rows=True))
  ks = kernel.kernel_spec(env.spec, learner.config, "dpp", "one_shot")
  hp = HParams(tol=0.01).as_arrays()
  rng = np.random.default_rng(3)
  state = learner.init(jax.random.PRNGKey(0), hp)
  state, _ = learner.fit(state, buffer_add(buffer_init(40, 1), _chained_transitions(rng, 4, 10)),
                         _chained_transitions(rng, 4, 10), hp)
  rho_s, _ = kernel.bandwidths(ks, hp)
  for broken, gathered in (((), True), ((3, 17), True), ((3, 17, 25), False)):
    rows = _chained_transitions(rng, 8, 10, broken)  # 80 rows, 8 rollout ends: a gather of 10
    k_mark = jnp.arange(80.0)[:, None] * jnp.ones((1, 16))
    f_mark = -jnp.arange(80.0)[:, None] * jnp.ones((1, env.spec.num_actions))
    compute = functools.partial(kernel.rows_and_values, ks)
    k_t, f_t = jax.jit(lambda r: ex.next_state_rows(ks.plan, compute, (state, rho_s), r, k_mark, f_mark))(rows)
    k_ref = kernel.filled_state_kernel(ks, state.dictionary, rows.next_obs, rho_s)
    f_ref = kernel.filled_values(ks, state, k_ref)
    chained = np.r_[np.all(np.asarray(rows.next_obs[:-1]) == np.asarray(rows.obs[1:]), axis=1), False]
    assert 80 - chained.sum() == 8 + len(broken)
    for r in range(80):
      if gathered and chained[r]:  # bit-equal by construction: a gathered copy of the marker row
        np.testing.assert_array_equal(k_t[r], k_mark[r + 1])
        np.testing.assert_array_equal(f_t[r], f_mark[r + 1])
      else:
        np.testing.assert_allclose(k_t[r], k_ref[r], rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(f_t[r], f_ref[r], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("learner_name", ["kdpp", "klspi"])
def test_successor_rows_give_the_same_run(x64, learner_name):
  """A run with the next states' kernel rows reused equals one that computes them all, to
  float64 rounding, for the regression and LSTD-Q (whose Φ'_π reads them too); and so do
  two vmapped runs, one of whose buffers holds its samples in shuffled order (no chain)."""
  from dpp_jax import learners

  env = LineWorld()
  cfg = TrainConfig(iterations=5, rollouts=3, steps=20)
  hp = HParams(eta=1.0, eta_explore=1.0, gamma=0.9, sigma=0.1, tol=0.05).as_arrays()
  make = getattr(learners, learner_name)
  out = {s: jax.jit(make_train(env, make(env.spec, capacity=48, execution=KernelExecution(successor_rows=s)), cfg))(
    jax.random.PRNGKey(4), hp) for s in (False, True)}
  (s0, m0), (s1, m1) = out[False], out[True]
  np.testing.assert_array_equal(m1["dictionary_size"], m0["dictionary_size"])
  np.testing.assert_allclose(s1.learner_state.alpha, s0.learner_state.alpha, rtol=1e-7, atol=1e-7)
  np.testing.assert_allclose(m1["test_reward"], m0["test_reward"], rtol=1e-9)
  np.testing.assert_allclose(m1["bellman_error"], m0["bellman_error"], rtol=1e-7)

  # one fit, vmapped over a chained buffer and a shuffled one
  learner = {s: make(env.spec, capacity=48, execution=KernelExecution(successor_rows=s)) for s in (False, True)}
  buffer, state = s0.buffer, s0.learner_state
  order = np.random.default_rng(0).permutation(int(buffer.size))
  shuffled = buffer._replace(data=jax.tree.map(lambda x: x.at[: order.size].set(x[order]), buffer.data))
  batch = Transitions(*(x[int(buffer.size) - 60: int(buffer.size)] for x in buffer.data))
  both = jax.tree.map(lambda a, b: jnp.stack([a, b]), buffer, shuffled)
  fits = {s: jax.jit(jax.vmap(learner[s].fit, in_axes=(None, 0, None, None)))(state, both, batch, hp)
          for s in (False, True)}
  np.testing.assert_allclose(fits[True][0].alpha, fits[False][0].alpha, rtol=1e-7, atol=1e-7)


@pytest.mark.parametrize("name", ["kdpp", "klspi", "klspe"])
@pytest.mark.parametrize("column_block", [0, 8])
def test_every_product_of_a_fit_runs_at_the_highest_precision(name, column_block):
  """Every dot product of a kernel learner's fit (the Gram, LSTD-Q's cross term, Φᵀy, the
  preferences) is lowered at HIGHEST: the systems the fit solves are nearly singular, and a
  GPU's default TF32 (or bf16×3) error in one of them moves the solution far."""
  import re

  from dpp_jax import learners

  env = LineWorld()
  hp = HParams(tol=0.1).as_arrays()
  batch = _chained_transitions(np.random.default_rng(1), 2, 10)
  buffer = buffer_add(buffer_init(40, 1), batch)
  learner = getattr(learners, name)(env.spec, capacity=16, execution=KernelExecution(column_block=column_block))
  hlo = jax.jit(learner.fit).lower(learner.init(jax.random.PRNGKey(0), hp), buffer, batch, hp).as_text()
  dots = [line for line in hlo.splitlines() if "stablehlo.dot_general" in line]
  precisions = [m.group(1) if (m := re.search(r"precision = \[(\w+),", d)) else "DEFAULT" for d in dots]
  assert len(precisions) >= 5 and set(precisions) == {"HIGHEST"}
