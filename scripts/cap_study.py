"""KDPP unscrewing a bottle cap with two PAM fingers (thesis §5.3.1, Figs. 5.10–5.11).

The task (`envs_mjx.BottleCap`, ``make_env("bottle_cap", touch=...)``): two PAM-driven
Shadow hand fingers, three joints each, turn a cap on a hinge; 625 actions (one joint of
each finger changes its valves per step), steps of 0.25 s, J = 50; the state is 32-D
with the four touch zones of each fingertip (``touch=True``) or 24-D without
(``touch=False``); r_t = reward_scale·Δφ, the cap's rotation during the step (rad), and
an episode stops once the cap has turned 120° (the thesis's stopping criterion
R_test ≥ 18, "when the cap has rotated more than 120°").

The study (§5.3.1): KDPP (`dpp_jax.learners.kdpp`, Alg. 6) with "the same parameters for
KDPP as used in the simulation experiment", i.e. the `thesis` preset of §5.2.1 in its
high-dimensional row (n ≥ 20: I = 10 rollouts, TOL = 0.05; γ = 0.95, σ = 0.1,
η = η_explore = 0.01, ρ_s = ρ_a = 1, zero prior, feature ridge), 10 rollouts × 50 steps
per iteration ("10×50 samples"), 10 iterations, 5 repetitions with touch and 5 without.
Each variant's repetitions are ONE ``jax.jit(jax.vmap(train))`` call over seeds
(`dpp_jax.sweep.make_sweep`), compiled ahead of time so that compilation and the run are
timed apart.

Dictionary capacity: by default C = T·I·J (5000), the number of samples a run collects,
so the dictionary can never fill (the ALD test admits at most one entry per sample) and
its size is comparable with the thesis's 2493.8 at iteration 10. [C, C] float32 is
100 MB per matrix per repetition; the Gram matrix and the Cholesky factor of K_DD are
carried, so 5 vmapped repetitions hold ~2 GB, and the C³ Cholesky is a few seconds per
iteration on two CPU cores. ``--capacity 4096`` (the thesis preset's 20/40-DOF value)
is 1.5× cheaper but may fill at iteration 9.

Reported per variant (`<out>/cap_study.json`, a table on stdout):
  - the learning curve of Fig. 5.10: the greedy test rollout's reward per iteration
    (mean ± std over repetitions) and the cap rotation it reached, in degrees:
    rotation = test reward / reward_scale (the rewards telescope to φ_J − φ_0, and the
    state freezes once the cap passed 120°), success = rotation ≥ 120°;
  - the dictionary size per iteration (thesis 2493.8 at iteration 10);
  - compile and run seconds of the vmapped call, seconds per iteration, and the
    learning computation alone: the T fits of repetition 0 replayed on its final sample
    buffer (`make_replay_fits`), unbatched, without the simulation — the analogue of the
    thesis's "entire computation time was 62.8 seconds" (the real hand's rollouts are not
    computation);
  - Fig. 5.11: a t-SNE map (scikit-learn) of the 32-D states of repetition 0's learning
    samples (all iterations) and its greedy test rollouts, coloured by the learned value
    V = L_ηΨ (eq. 3.14, `dpp_jax.operators.scaled_log_sum_exp`) of the final Ψ, with the
    test rollouts of iterations 1, 5, 7 and 9 drawn as arrows as in the thesis's figure.
    The per-iteration policies come from the replay (the dictionary only grows by
    appending, so Ψ_k lives on the final dictionary with α_k, b_k).
Figures: `fig5_10_learning.png`, `fig5_10_dictionary.png`, `fig5_11_tsne.png`.

Saved policies. Repetition 0's final `TrainState` of each variant is a
`dpp_jax.checkpoint` checkpoint in `<out>/policy_touch` and `<out>/policy_notouch`
(step = T; its meta is `run_meta(env, learner, config, hparams, **extra)` with extra =
variant, touch, seed, reward_scale, touch_scale). To replay the learned policy:

    import sys; sys.path.insert(0, "scripts")
    from cap_study import restore_policy, greedy_rollout
    policy = restore_policy("docs/results/hand/cap/policy_touch")
    traj = greedy_rollout(policy)          # obs [J+1, d_s], action [J], reward [J], rotation_deg [J+1]

or, by hand (what `restore_policy` does):

    import jax, jax.numpy as jnp
    import envs_mjx
    from dpp_jax import HParams
    from dpp_jax.checkpoint import Checkpointer, abstract_state, run_meta
    from dpp_jax.learners import kdpp
    from dpp_jax.train import TrainConfig, make_trainer
    ckpt = Checkpointer("docs/results/hand/cap/policy_touch", max_to_keep=None, read_only=True)
    meta = ckpt.read_meta()
    x = meta["extra"]
    env = envs_mjx.make_env("bottle_cap", touch=x["touch"])
    params = env.default_params()._replace(reward_scale=jnp.float32(x["reward_scale"]),
                                           touch_scale=jnp.float32(x["touch_scale"]))
    lc = {k: v for k, v in meta["learner_config"].items() if k != "type"}
    learner = kdpp(env.spec, **lc)
    config = TrainConfig(**meta["train_config"])
    hparams = HParams(**meta["hparams"])
    trainer = make_trainer(env, learner, config, params)
    target = abstract_state(trainer, jax.random.PRNGKey(0), hparams.as_arrays())
    restored = ckpt.restore(target, run_meta(env, learner, config, hparams, **x))
    obs = env.observe(params, env.reset(params, jax.random.PRNGKey(0)))               # the start state
    psi = learner.preferences(restored.state.learner_state, hparams.as_arrays(), obs)  # [625]
    action = jnp.argmax(psi)                                                          # greedy

The checkpoint holds the whole TrainState (the sample buffer, the [C, C] Gram matrix and
Cholesky factor included: 0.14 GB on disk at C = 5000), so a run can also be continued.

  python scripts/cap_study.py --small                         # CI size: ~70 s on 2 CPU cores
  python scripts/cap_study.py --out docs/results/hand/cap     # thesis size (5 + 5 reps): 20 min on 2 CPU cores
  python scripts/cap_study.py --reps 20 --out runs/cap_gpu    # GPU-sized: more seeds per vmapped call
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import math
import os
import shutil
import time
from typing import Any, NamedTuple

from dpp_jax.xla_flags import configure_cpu

configure_cpu()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import envs_mjx  # noqa: E402
from dpp_jax import operators  # noqa: E402
from dpp_jax.buffer import Buffer, Transitions  # noqa: E402
from dpp_jax.checkpoint import Checkpointer, abstract_state, run_meta  # noqa: E402
from dpp_jax.hparams import HParams  # noqa: E402
from dpp_jax.learners import kdpp  # noqa: E402
from dpp_jax.presets import get_preset  # noqa: E402
from dpp_jax.results import device_name, pyplot, write_json  # noqa: E402
from dpp_jax.sweep import make_sweep, select_run  # noqa: E402
from dpp_jax.train import TrainConfig, make_trainer, rollout  # noqa: E402

VARIANTS = {"touch": True, "notouch": False}
THESIS = dict(
  seconds_total=62.8, iterations=10, dictionary_size_final=2493.8, reps=5, rollouts=10, steps=50,
  success_rotation_deg=120.0, success_test_reward=18.0, converged_within_iterations=10,
  touch_better=True, machine="Intel Xeon E5-2697 v2, 250 GB memory, real Shadow hand (§5.3.1)")
DEFAULTS = dict(reps=5, iterations=10, rollouts=10, steps=50, capacity=None, tsne_points=2000)
SMALL = dict(reps=2, iterations=2, rollouts=2, steps=8, capacity=None, tsne_points=60)
ARROW_ITERATIONS = (1, 5, 7, 9)  # the test rollouts drawn in the thesis's Fig. 5.11


class Variant(NamedTuple):
  """One arm of the study: env (touch or not), its params, learner, trainer, sweep."""

  name: str
  env: Any
  env_params: Any
  learner: Any
  config: TrainConfig
  trainer: Any
  sweep: Any
  extra: dict


class Policy(NamedTuple):
  """A restored policy (`restore_policy`): what a greedy rollout needs."""

  env: Any
  env_params: Any
  learner: Any
  hparams: HParams  # jnp arrays
  learner_state: Any
  restored: Any  # the `Restored` of dpp_jax.checkpoint (metrics, step, meta)


# ----------------------------------------------------------------------------- setup


def thesis_hparams(args) -> HParams:
  """The preset's values in the n ≥ 20 row (thesis: §5.2.1's, TOL 0.05, as I = 10), with
  any flag overrides."""
  hp = get_preset(args.preset, 20).hparams
  overrides = dict(eta=args.eta, eta_explore=args.eta_explore, sigma=args.sigma, tol=args.tol,
                   state_bandwidth=args.state_bandwidth)
  return hp._replace(**{k: v for k, v in overrides.items() if v is not None})


def learner_settings(preset: str, config: TrainConfig, capacity: int | None = None,
                     prior: str | None = None) -> dict:
  """The preset's KDPP options (thesis: zero prior, feature ridge) with capacity C
  (default T·I·J, so the dictionary never fills) and, if given, another prior."""
  settings = dict(get_preset(preset, 20).learner)
  settings["capacity"] = capacity or config.iterations * config.samples_per_iteration
  if prior is not None:
    settings["prior"] = prior
  return settings


def env_params_for(env, reward_scale: float, touch_scale: float):
  params = env.default_params()
  dtype = params.reward_scale.dtype
  return params._replace(reward_scale=jnp.asarray(reward_scale, dtype), touch_scale=jnp.asarray(touch_scale, dtype))


@functools.partial(jax.jit, static_argnums=0)
def _step(env, params, state, action):
  return env.step(params, state, action)


@dataclasses.dataclass(frozen=True)
class StepOnce:
  """`env` with its `step` under one `jax.jit` (a nested call, the same computation): a
  program with several rollouts (exploration and greedy test; the t-SNE rollouts) then
  traces MJX's step once instead of once per rollout, ~10 s of tracing each on this CPU.
  Measured on the --small study: tracing 21 → 10 s and XLA compilation 37 → 20 s per
  variant, the same run time."""

  env: Any

  @property
  def spec(self):
    return self.env.spec

  def default_params(self):
    return self.env.default_params()

  def reset(self, params, key):
    return self.env.reset(params, key)

  def step(self, params, state, action):
    return _step(self.env, params, state, action)

  def observe(self, params, state):
    return self.env.observe(params, state)


def build_variant(name: str, args) -> Variant:
  """Env, learner, `TrainConfig`, trainer and the seeds' sweep of one variant."""
  env = StepOnce(envs_mjx.make_env("bottle_cap", touch=VARIANTS[name]))
  config = TrainConfig(iterations=args.iterations, rollouts=args.rollouts, steps=args.steps)
  learner = kdpp(env.spec, **learner_settings(args.preset, config, args.capacity, args.prior))
  params = env_params_for(env, args.reward_scale, args.touch_scale)
  sweep = make_sweep(thesis_hparams(args), seeds=range(args.seed_offset, args.seed_offset + args.reps))
  extra = dict(variant=name, touch=VARIANTS[name], reward_scale=args.reward_scale, touch_scale=args.touch_scale)
  return Variant(name, env, params, learner, config, make_trainer(env, learner, config, params), sweep, extra)


# ----------------------------------------------------------------------------- running


class Program(NamedTuple):
  """An ahead-of-time compiled program and its cost in seconds."""

  executable: Any
  lower_s: float  # tracing + lowering (Python: holds the GIL)
  xla_s: float  # XLA compilation (releases the GIL)

  @property
  def compile_s(self) -> float:
    return self.lower_s + self.xla_s


def _timed_compile(lowered):
  start = time.perf_counter()
  executable = lowered.compile()
  return executable, time.perf_counter() - start


def compile_programs(lowerings: dict) -> dict:
  """name -> `Program` for name -> (a function returning a `jax.stages.Lowered`).

  One after the other (compiling on a second thread while the next one lowers gained
  nothing: tracing then ran twice as slow). Nothing runs until all are built.
  """
  programs = {}
  for name, lower in lowerings.items():
    start = time.perf_counter()
    lowered = lower()
    lower_s = time.perf_counter() - start
    executable, xla_s = _timed_compile(lowered)
    programs[name] = Program(executable, lower_s, xla_s)
    print(f"[{name}] traced + lowered in {lower_s:.1f} s, XLA compiled in {xla_s:.1f} s", flush=True)
  return programs


def abstract_run(variant: Variant):
  """(abstract TrainState of one run, rep 0's hyperparameters) for lowering."""
  hparams = select_run(variant.sweep.hparams, 0)
  return jax.eval_shape(variant.trainer.init, variant.sweep.keys[0], hparams), hparams


def lower_sweep(variant: Variant):
  """The study's program: ``jax.jit(jax.vmap(train))`` over the variant's seeds."""
  sweep = variant.sweep
  return jax.jit(jax.vmap(variant.trainer.train)).lower(sweep.keys, sweep.hparams)


def run_sweep_program(program: Program, variant: Variant):
  """ONE call of the compiled vmapped program over the repetitions.

  Returns:
    (states [R, ...], host metrics name -> [R, T], run seconds).
  """
  start = time.perf_counter()
  states, metrics = jax.block_until_ready(program.executable(variant.sweep.keys, variant.sweep.hparams))
  run_s = time.perf_counter() - start
  return states, {k: np.asarray(v) for k, v in jax.device_get(metrics).items()}, run_s


def make_replay_fits(learner, config: TrainConfig):
  """`replay(buffer, hparams)`: the T fits of one run, replayed on its final sample buffer.

  Iteration k of `dpp_jax.train` fits on the buffer's first (k+1)·I·J rows with rows
  [k·I·J, (k+1)·I·J) as the new batch; the later rows are masked by `Buffer.size`, so the
  replay repeats the run's fits without the simulation (up to the float rounding of the
  vmapped program). Each iteration's Ψ_k is kept as (α_k, b_k, action weights W_k) on the
  final dictionary, which holds iteration k's as its prefix (the ALD dictionary only
  appends, §5.1.3).

  Returns:
    replay(buffer, hparams) -> (final learner state, dict alpha [T, C], offset [T],
    action_weights [T, C, A], dictionary_size [T]).
  """
  per = config.samples_per_iteration

  def replay(buf: Buffer, hp: HParams):
    def body(state, k):
      rows = jax.tree.map(lambda x: jax.lax.dynamic_slice_in_dim(x, k * per, per, 0), buf.data)
      prefix = Buffer(data=buf.data, size=(k + 1) * jnp.int32(per))
      state, metrics = learner.fit(state, prefix, Transitions(*rows), hp)
      return state, dict(alpha=state.alpha, offset=state.offset, action_weights=state.action_weights,
                         dictionary_size=metrics["dictionary_size"])

    state0 = learner.init(jax.random.PRNGKey(0), hp)
    return jax.lax.scan(body, state0, jnp.arange(config.iterations, dtype=jnp.int32))

  return replay


def lower_replay(variant: Variant):
  state, hparams = abstract_run(variant)
  return jax.jit(make_replay_fits(variant.learner, variant.config)).lower(state.buffer, hparams)


def make_policy_rollouts(env, env_params, learner, steps: int):
  """`rollouts(base_state, hparams, alpha, offset, weights)`: greedy rollouts of the
  policies Ψ_k = base dictionary with (α_k, b_k, W_k), one per k (vmapped).

  Args (of the returned function):
    base_state: a KernelState whose dictionary holds every Ψ_k's entries as a prefix.
    alpha, offset, weights: [K, C], [K], [K, C, A].

  Returns (of the returned function):
    obs [K, J+1, d_s], action [K, J], reward [K, J].
  """

  def one(state, hparams, a, b, w):
    state = state._replace(alpha=a, offset=b, action_weights=w)
    logits = lambda obs: learner.preferences(state, hparams, obs)  # noqa: E731
    traj, _ = rollout(env, env_params, logits, jax.random.PRNGKey(0), steps, greedy=True)
    return jnp.concatenate([traj.obs[:1], traj.next_obs], axis=0), traj.action, traj.reward

  return jax.vmap(one, in_axes=(None, None, 0, 0, 0))


def lower_policy_rollouts(variant: Variant):
  state, hparams = abstract_run(variant)
  ls = state.learner_state
  iterations = variant.config.iterations

  def stacked(x):
    return jax.ShapeDtypeStruct((iterations,) + x.shape, x.dtype)

  fn = make_policy_rollouts(variant.env, variant.env_params, variant.learner, variant.config.steps)
  return jax.jit(fn).lower(ls, hparams, stacked(ls.alpha), stacked(ls.offset), stacked(ls.action_weights))


def as_numpy(traj) -> dict:
  obs, action, reward = jax.device_get(traj)
  return dict(obs=np.asarray(obs), action=np.asarray(action), reward=np.asarray(reward))


def state_values(learner, learner_state, hparams: HParams, obs) -> np.ndarray:
  """[N] V(s) = L_ηΨ(s, ·) (eq. 3.14) of the learned preferences at states obs [N, d_s]."""

  def one(o):
    return operators.scaled_log_sum_exp(learner.preferences(learner_state, hparams, o), hparams.eta)

  return np.asarray(jax.jit(jax.vmap(one))(jnp.asarray(obs)))


def rotation_degrees(test_reward, reward_scale: float) -> np.ndarray:
  """The cap's rotation (°) at the end of a test rollout: Σ_t r_t = reward_scale·(φ_J − φ_0)."""
  return np.degrees(np.asarray(test_reward, np.float64) / reward_scale)


# ----------------------------------------------------------------------------- checkpoints


def policy_dir(out: str, name: str) -> str:
  return os.path.join(out, f"policy_{name}")


def save_policy(out: str, variant: Variant, states, metrics: dict) -> str:
  """Repetition 0's final TrainState and metrics as a dpp_jax.checkpoint (step T)."""
  path = policy_dir(out, variant.name)
  if os.path.isdir(path):
    shutil.rmtree(path)  # this script's own output of an earlier run
  hparams = select_run(variant.sweep.host_hparams, 0)
  extra = dict(variant.extra, seed=int(variant.sweep.seeds[0]))
  meta = run_meta(variant.env, variant.learner, variant.config, hparams, **extra)
  with Checkpointer(path, max_to_keep=1) as ckpt:
    ckpt.save(variant.config.iterations, select_run(states, 0), {k: v[0] for k, v in metrics.items()}, meta)
  return path


def restore_policy(directory: str) -> Policy:
  """Rebuilds env, learner and hyperparameters from a saved policy's meta and restores it.

  The meta is rebuilt from its parts with `run_meta` and must equal the saved one, so a
  changed library default fails loudly (`CheckpointMismatchError`) instead of replaying
  another policy.
  """
  ckpt = Checkpointer(directory, max_to_keep=None, read_only=True)
  try:
    meta = ckpt.read_meta()
    extra = meta["extra"]
    env = envs_mjx.make_env("bottle_cap", touch=extra["touch"])
    params = env_params_for(env, extra["reward_scale"], extra["touch_scale"])
    learner = kdpp(env.spec, **{k: v for k, v in meta["learner_config"].items() if k != "type"})
    config = TrainConfig(**meta["train_config"])
    hparams = HParams(**meta["hparams"])
    trainer = make_trainer(env, learner, config, params)
    target = abstract_state(trainer, jax.random.PRNGKey(0), hparams.as_arrays())
    restored = ckpt.restore(target, run_meta(env, learner, config, hparams, **extra))
  finally:
    ckpt.close()
  return Policy(env, params, learner, hparams.as_arrays(), restored.state.learner_state, restored)


def greedy_rollout(policy: Policy, steps: int | None = None) -> dict:
  """The greedy rollout of a restored policy: obs [J+1, d_s], action [J], reward [J],
  rotation_deg [J+1] (the cap angle from the start, from the telescoping rewards)."""
  steps = steps or policy.env.spec.horizon
  s = policy.learner_state
  fn = jax.jit(make_policy_rollouts(policy.env, policy.env_params, policy.learner, steps))
  traj = as_numpy(fn(s, policy.hparams, s.alpha[None], s.offset[None], s.action_weights[None]))
  traj = {k: v[0] for k, v in traj.items()}
  traj["rotation_deg"] = cumulative_rotation(traj["reward"], float(policy.env_params.reward_scale))
  return traj


def cumulative_rotation(reward, reward_scale: float) -> np.ndarray:
  """[..., J+1] the cap angle φ_t − φ_0 (°) along a rollout from its rewards [..., J]."""
  phi = np.degrees(np.cumsum(np.asarray(reward, np.float64), axis=-1) / reward_scale)
  return np.concatenate([np.zeros(phi.shape[:-1] + (1,)), phi], axis=-1)


# ----------------------------------------------------------------------------- summaries


def mean_std(x) -> dict:
  x = np.asarray(x, np.float64)
  return dict(mean=x.mean(0).tolist(), std=x.std(0).tolist(), per_rep=x.tolist())


def variant_row(variant: Variant, metrics: dict, program: Program, run_s: float, fit: dict) -> dict:
  """The JSON row of one variant: settings, timings, curves [T] (mean, std, per rep)."""
  cfg, spec = variant.config, variant.env.spec
  rotation = rotation_degrees(metrics["test_reward"], variant.extra["reward_scale"])
  success = np.radians(rotation) > spec.success_threshold
  first = np.where(success.any(1), success.argmax(1) + 1, 0)
  dict_size = metrics["dictionary_size"]
  return dict(
    variant=variant.name, touch=variant.extra["touch"], obs_size=spec.obs_size, num_actions=spec.num_actions,
    reps=int(variant.sweep.size), seeds=variant.sweep.seeds.tolist(), iterations=cfg.iterations,
    rollouts=cfg.rollouts, steps=cfg.steps, capacity=variant.learner.config.capacity,
    learner_config=dataclasses.asdict(variant.learner.config),
    hparams={k: float(np.asarray(v).reshape(-1)[0]) for k, v in variant.sweep.host_hparams._asdict().items()},
    reward_scale=variant.extra["reward_scale"], touch_scale=variant.extra["touch_scale"],
    compile_s=program.compile_s, lower_s=program.lower_s, xla_compile_s=program.xla_s, run_s=run_s,
    seconds_per_iteration=run_s / cfg.iterations,
    fit_replay=fit,
    curves=dict(
      test_reward=mean_std(metrics["test_reward"]),
      rotation_deg=mean_std(rotation),
      success=dict(rate=success.mean(0).tolist(), per_rep=success.tolist()),
      dictionary_size=mean_std(dict_size),
      dictionary_added=mean_std(metrics["dictionary_added"]),
      explore_reward=mean_std(metrics["explore_reward"]),
      bellman_error=mean_std(metrics["bellman_error"]),
    ),
    final_rotation_deg=dict(mean=float(rotation[:, -1].mean()), std=float(rotation[:, -1].std()),
                            per_rep=rotation[:, -1].tolist()),
    best_rotation_deg=dict(mean=float(rotation.max(1).mean()), per_rep=rotation.max(1).tolist()),
    success_ever_rate=float(success.any(1).mean()), success_final_rate=float(success[:, -1].mean()),
    first_success=first.tolist(),
    dictionary_final=dict(mean=float(dict_size[:, -1].mean()), std=float(dict_size[:, -1].std())),
    dictionary_full=bool(np.asarray(metrics["dictionary_full"]).any()),
    dictionary_non_decreasing=bool(np.all(np.diff(dict_size, axis=1) >= 0)),
    nan=bool(np.asarray(metrics["nan"]).any()),
  )


def fit_summary(metrics: dict, replay: dict, program: Program, run_s: float) -> dict:
  """The replayed fits of rep 0: seconds and whether they grew the run's dictionary."""
  sizes = np.asarray(replay["dictionary_size"])
  return dict(compile_s=program.compile_s, run_s=run_s, seconds_per_iteration=run_s / sizes.size,
              dictionary_size=sizes.tolist(),
              matches_run_dictionary=bool(np.array_equal(sizes, metrics["dictionary_size"][0])))


def print_table(rows: list[dict]) -> None:
  print(f"\n{'variant':>8} {'iter':>4} {'rotation ° mean ± std':>22} {'success':>7} {'dictionary':>17}")
  for row in rows:
    c = row["curves"]
    for k in range(row["iterations"]):
      rot, dic = c["rotation_deg"], c["dictionary_size"]
      print(f"{row['variant']:>8} {k + 1:>4} {rot['mean'][k]:>11.1f} ± {rot['std'][k]:<8.1f} "
            f"{c['success']['rate'][k]:>7.2f} {dic['mean'][k]:>9.1f} ± {dic['std'][k]:<6.1f}")
  print(f"\n{'variant':>8} {'reps':>4} {'final °':>14} {'ever':>5} {'dict T':>8} {'compile s':>9} {'run s':>8} "
        f"{'s/iter':>7} {'fit s':>6}   (thesis: 120° within 10 its, dict 2493.8, 62.8 s)")
  for row in rows:
    f = row["final_rotation_deg"]
    print(f"{row['variant']:>8} {row['reps']:>4} {f['mean']:>6.1f} ± {f['std']:<5.1f} "
          f"{row['success_ever_rate']:>5.2f} {row['dictionary_final']['mean']:>8.1f} {row['compile_s']:>9.1f} {row['run_s']:>8.1f} "
          f"{row['seconds_per_iteration']:>7.2f} {row['fit_replay']['run_s']:>6.2f}")


# ----------------------------------------------------------------------------- figures


def plot_curves(path: str, rows: list[dict], curve: str, ylabel: str, title: str, hline=None, hlabel=None):
  """Fig. 5.10-style: mean ± std over repetitions per iteration, one line per variant."""
  plt = pyplot()
  fig, ax = plt.subplots(figsize=(5.4, 3.6))
  for row in rows:
    c = row["curves"][curve]
    mean, std = np.asarray(c["mean"]), np.asarray(c["std"])
    its = np.arange(1, mean.size + 1)
    ax.errorbar(its, mean, yerr=std, marker="o", capsize=3,
                label=f"{row['variant']} ({row['obs_size']}-D, {row['reps']} reps)")
  if hline is not None:
    ax.axhline(hline, color="k", ls="--", lw=1, label=hlabel)
  ax.set(xlabel="iteration", ylabel=ylabel, title=title)
  ax.legend(fontsize=8)
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)
  return path


def tsne_embedding(points: np.ndarray, seed: int) -> np.ndarray:
  """[N, 2] t-SNE (scikit-learn, PCA start) of points [N, d] (van der Maaten & Hinton 2008)."""
  from sklearn.manifold import TSNE

  perplexity = float(min(30.0, max(2.0, (points.shape[0] - 1) / 3.0)))
  tsne = TSNE(n_components=2, perplexity=perplexity, init="pca", random_state=seed)
  return tsne.fit_transform(np.asarray(points, np.float64))


def tsne_points(variant: Variant, buffer_obs: np.ndarray, paths: np.ndarray, count: int, seed: int):
  """The states to embed: a random subset of the learning samples (with their iteration)
  plus every state of the test rollouts [K, J+1, d_s]. Returns (points, iteration, is_path)."""
  per = variant.config.samples_per_iteration
  rng = np.random.default_rng(seed)
  n = buffer_obs.shape[0]
  take = np.sort(rng.choice(n, size=min(max(count - paths.shape[0] * paths.shape[1], 0), n), replace=False))
  path_points = paths.reshape(-1, paths.shape[-1])
  points = np.concatenate([buffer_obs[take], path_points])
  iteration = np.concatenate([take // per + 1, np.repeat(np.arange(1, paths.shape[0] + 1), paths.shape[1])])
  is_path = np.concatenate([np.zeros(take.size, bool), np.ones(path_points.shape[0], bool)])
  return points, iteration, is_path


def plot_tsne(path: str, xy: np.ndarray, value: np.ndarray, iteration: np.ndarray, is_path: np.ndarray,
              path_len: int, arrows: tuple, title: str) -> str:
  """Fig. 5.11: the embedded states coloured by V, test rollouts of `arrows` as arrows."""
  plt = pyplot()
  fig, axes = plt.subplots(1, 2, figsize=(11, 4.6))
  lo, hi = np.percentile(value, [2, 98])
  sc = axes[0].scatter(xy[:, 0], xy[:, 1], c=value, s=6, cmap="coolwarm", vmin=lo, vmax=hi)
  fig.colorbar(sc, ax=axes[0], label="V − log|A|/η  (V = L_ηΨ, final Ψ; 2–98 % range)")
  sc2 = axes[1].scatter(xy[:, 0], xy[:, 1], c=iteration, s=6, cmap="viridis")
  fig.colorbar(sc2, ax=axes[1], label="iteration of the sample")
  paths = xy[is_path].reshape(-1, path_len, 2)
  for k in arrows:
    if k > paths.shape[0]:
      continue
    p = paths[k - 1]
    for ax in axes:
      ax.quiver(p[:-1, 0], p[:-1, 1], np.diff(p[:, 0]), np.diff(p[:, 1]), angles="xy", scale_units="xy",
                scale=1, color="0.35", width=0.003, alpha=0.8)
      ax.annotate(f"it {k}", p[0], fontsize=7, color="0.2")
  axes[0].set_title("coloured by the learned value", fontsize=9)
  axes[1].set_title("coloured by iteration (grey arrows: greedy test rollouts)", fontsize=9)
  for ax in axes:
    ax.set_xticks([])
    ax.set_yticks([])
  fig.suptitle(title, fontsize=10)
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)
  return path


def tsne_study(out: str, variant: Variant, program: Program, states, metrics: dict, replay: dict, args) -> dict:
  """Fig. 5.11 for repetition 0 of `variant`: embed, colour by V, draw test rollouts."""
  state0 = select_run(states, 0)
  hparams = select_run(variant.sweep.hparams, 0)
  final = state0.learner_state
  start = time.perf_counter()
  paths = as_numpy(program.executable(final, hparams, replay["alpha"], replay["offset"], replay["action_weights"]))
  rollouts_s = time.perf_counter() - start
  buffer_obs = np.asarray(state0.buffer.data.obs)[: int(state0.buffer.size)]
  points, iteration, is_path = tsne_points(variant, buffer_obs, paths["obs"], args.tsne_points, args.seed_offset)
  value = state_values(variant.learner, final, hparams, points)
  # L_ηΨ ≥ max_a Ψ and = log|A|/η at Ψ ≡ 0 (eq. 3.14): plotted relative to that constant.
  shift = math.log(variant.env.spec.num_actions) / float(hparams.eta)
  scaled = points / np.asarray(variant.env.spec.obs_scale)[None, :]  # the kernel's units
  start = time.perf_counter()
  xy = tsne_embedding(scaled, args.seed_offset)
  tsne_s = time.perf_counter() - start
  title = (f"t-SNE of the {variant.env.spec.obs_size}-D states of repetition 0 ({variant.name}): "
           f"{int((~is_path).sum())} learning samples + {paths['obs'].shape[0]} test rollouts")
  figure = plot_tsne(os.path.join(out, "fig5_11_tsne.png"), xy, value - shift, iteration, is_path,
                     paths["obs"].shape[1], ARROW_ITERATIONS, title)
  scale = variant.extra["reward_scale"]
  replay_rotation = rotation_degrees(paths["reward"].sum(1), scale)
  run_rotation = rotation_degrees(metrics["test_reward"][0], scale)
  final_path = cumulative_rotation(paths["reward"][-1], scale)
  reached = np.flatnonzero(final_path >= np.degrees(variant.env.spec.success_threshold))
  return dict(
    figure=figure, variant=variant.name, points=int(points.shape[0]), samples=int((~is_path).sum()),
    rollouts_compile_s=program.compile_s, rollouts_s=rollouts_s, tsne_s=tsne_s,
    value_range=[float(value.min()), float(value.max())], value_shift=shift,
    replay_test_rotation_deg=replay_rotation.tolist(), run_test_rotation_deg=run_rotation.tolist(),
    replay_minus_run_max_abs_deg=float(np.max(np.abs(replay_rotation - run_rotation))),
    final_policy=dict(action=paths["action"][-1].tolist(), rotation_deg=final_path.tolist(),
                      max_rotation_deg=float(final_path.max()),
                      step_reaching_120=int(reached[0]) if reached.size else None),
  )


# ----------------------------------------------------------------------------- main


def parse_args(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--small", action="store_true", help="CPU/CI size: 2 reps, 2 iterations, 2 rollouts × 8 steps")
  p.add_argument("--reps", type=int, default=None, help="repetitions per variant (5)")
  p.add_argument("--iterations", type=int, default=None, help="T (10)")
  p.add_argument("--rollouts", type=int, default=None, help="I (10)")
  p.add_argument("--steps", type=int, default=None, help="J (50)")
  p.add_argument("--capacity", type=int, default=None, help="dictionary capacity (default T·I·J: never full)")
  p.add_argument("--variants", default="touch,notouch", help="comma list of touch, notouch")
  p.add_argument("--tsne-points", type=int, default=None, help="states in the t-SNE map (2000; 0 skips it)")
  p.add_argument("--seed-offset", type=int, default=0, help="seeds are seed_offset + range(reps)")
  p.add_argument("--preset", default="thesis-literal", choices=["thesis-literal", "thesis", "default"],
                 help="base settings (dpp_jax.presets, the n >= 20 row); the flags below override them")
  p.add_argument("--prior", default=None, choices=["zero", "mean"], help="KDPP prior (thesis preset: zero)")
  p.add_argument("--eta", type=float, default=None, help="η (thesis 0.01)")
  p.add_argument("--eta-explore", type=float, default=None, help="η_explore (0.01)")
  p.add_argument("--sigma", type=float, default=None, help="σ (0.1)")
  p.add_argument("--tol", type=float, default=None, help="ALD TOL (0.05, the n >= 20 row of §5.2.1)")
  p.add_argument("--state-bandwidth", type=float, default=None, help="ρ_s (1)")
  p.add_argument("--reward-scale", type=float, default=1.0, help="r = scale·Δφ (rad); scaling r by c ≡ η·c")
  p.add_argument("--touch-scale", type=float, default=1.0, help="T = tanh(f / scale), f in N")
  p.add_argument("--no-policies", action="store_true", help="do not save the policy checkpoints")
  p.add_argument("--out", default="docs/results/hand")
  args = p.parse_args(argv)
  for name, value in (SMALL if args.small else DEFAULTS).items():
    if getattr(args, name) is None:
      setattr(args, name, value)
  args.variants = [v.strip() for v in args.variants.split(",") if v.strip()]
  unknown = [v for v in args.variants if v not in VARIANTS]
  if unknown or not args.variants:
    p.error(f"--variants must be a comma list of {', '.join(VARIANTS)}, got {unknown or args.variants}")
  return args


def build_programs(variants: list, tsne_variant) -> dict:
  """Every program of the study, compiled ahead of time (`compile_programs`)."""
  lowerings = {f"{v.name}/train": functools.partial(lower_sweep, v) for v in variants}
  lowerings.update({f"{v.name}/fits": functools.partial(lower_replay, v) for v in variants})
  if tsne_variant is not None:
    lowerings[f"{tsne_variant.name}/rollouts"] = functools.partial(lower_policy_rollouts, tsne_variant)
  return compile_programs(lowerings)


def run_variant(args, variant: Variant, programs: dict, tsne_wanted: bool) -> tuple[dict, dict | None]:
  """Runs one variant's sweep, replays rep 0's fits, saves its policy, maps its states."""
  name = variant.name
  train = programs[f"{name}/train"]
  states, metrics, run_s = run_sweep_program(train, variant)
  print(f"[{name}] {variant.sweep.size} reps ran in {run_s:.1f} s ({run_s / args.iterations:.2f} s/iteration)",
        flush=True)
  state0 = select_run(states, 0)
  start = time.perf_counter()
  _, replay = jax.block_until_ready(programs[f"{name}/fits"].executable(state0.buffer,
                                                                         select_run(variant.sweep.hparams, 0)))
  fit_s = time.perf_counter() - start
  print(f"[{name}] rep 0's {args.iterations} fits alone: {fit_s:.2f} s", flush=True)
  row = variant_row(variant, metrics, train, run_s, fit_summary(metrics, replay, programs[f"{name}/fits"], fit_s))
  if not args.no_policies:
    row["policy_dir"] = save_policy(args.out, variant, states, metrics)
  tsne = None
  if tsne_wanted:
    tsne = tsne_study(args.out, variant, programs[f"{name}/rollouts"], states, metrics, replay, args)
    print(f"[{name}] greedy test rollouts of rep 0's {args.iterations} policies in {tsne['rollouts_s']:.1f} s; "
          f"t-SNE of {tsne['points']} states in {tsne['tsne_s']:.1f} s", flush=True)
  return row, tsne


def main(argv=None) -> dict:
  args = parse_args(argv)
  os.makedirs(args.out, exist_ok=True)
  print(f"device {device_name()}, jax {jax.__version__}, load {os.getloadavg()[0]:.1f}", flush=True)
  start = time.perf_counter()
  variants = [build_variant(name, args) for name in args.variants]
  for v in variants:
    print(f"[{v.name}] {v.env.spec.obs_size}-D state, {v.env.spec.num_actions} actions, {v.sweep.size} reps × "
          f"{args.iterations} iterations × {args.rollouts}×{args.steps} samples, capacity "
          f"{v.learner.config.capacity}", flush=True)
  # Fig. 5.11 maps the 32-D states: the touch variant's (else the first variant's).
  by_name = {v.name: v for v in variants}
  tsne_variant = (by_name.get("touch", variants[0])) if args.tsne_points > 0 else None
  programs = build_programs(variants, tsne_variant)
  rows, tsne = [], None
  for v in variants:
    row, mapped = run_variant(args, v, programs, v is tsne_variant)
    rows.append(row)
    tsne = mapped or tsne
  figures = [
    plot_curves(os.path.join(args.out, "fig5_10_learning.png"), rows, "rotation_deg",
                "cap rotation of the greedy test (°)", "KDPP, bottle cap: test rollout per iteration",
                hline=120.0, hlabel="stop: 120°"),
    plot_curves(os.path.join(args.out, "fig5_10_dictionary.png"), rows, "dictionary_size",
                "dictionary size", "KDPP dictionary per iteration",
                hline=THESIS["dictionary_size_final"], hlabel="thesis 2493.8 at iteration 10"),
  ]
  summary = dict(device=device_name(), jax=jax.__version__, load_end=os.getloadavg()[0], small=args.small,
                 argv=list(argv) if argv is not None else None, wall_s=time.perf_counter() - start,
                 thesis=THESIS, rows=rows, tsne=tsne, figures=figures + ([tsne["figure"]] if tsne else []))
  write_json(os.path.join(args.out, "cap_study.json"), summary)
  print_table(rows)
  print(f"\nwrote {os.path.join(args.out, 'cap_study.json')} and {', '.join(summary['figures'])} "
        f"({summary['wall_s']:.0f} s)")
  return summary


if __name__ == "__main__":
  main()
