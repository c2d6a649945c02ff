"""KDPP on the two-finger bottle cap (thesis §5.3.1, Figs. 5.10–5.11): the study's pieces.

`scripts/studies/cap_study.py` builds the variants' environments (`scripts.studies.hand_tasks`) and
calls these; `scripts/studies/cap_tune.py` uses `tune_rows` and the rotation helpers.

  Variant / make_variant     one arm of the study: env, params, learner, trainer, seeds' sweep
  study_programs             every program of the study, compiled ahead of time and timed
  run_variant                one variant's sweep, rep 0's fit replay, its saved policy, its t-SNE map
  variant_row, fit_summary   the JSON rows (curves mean ± std over repetitions)
  plot_curves, plot_tsne     Figs. 5.10 and 5.11
  greedy_rollout             the greedy rollout of a restored policy, with the cap's rotation
  tune_rows                  the per-configuration summary of a hyperparameter search

The cap's rotation is read from the rewards: r_t = reward_scale·Δφ, so Σ_t r_t =
reward_scale·(φ_J − φ_0) (`rotation_degrees`, `cumulative_rotation`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import time
from typing import Any, Callable, NamedTuple

import jax
import numpy as np

from dpp_jax.checkpoint import Policy, save_policy
from scripts.studies.evaluation import make_policy_rollouts, make_replay_fits, state_values
from dpp_jax.hparams import HParams
from scripts.studies.presets import get_preset
from scripts.studies.tables import mean_std, pyplot
from dpp_jax.sweep import Program, compile_programs, make_sweep, select_run
from dpp_jax.train import TrainConfig, make_trainer

THESIS = dict(
  seconds_total=62.8, iterations=10, dictionary_size_final=2493.8, reps=5, rollouts=10, steps=50,
  success_rotation_deg=120.0, success_test_reward=18.0, converged_within_iterations=10,
  touch_better=True, machine="Intel Xeon E5-2697 v2, 250 GB memory, real Shadow hand (§5.3.1)")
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


# ----------------------------------------------------------------------------- setup


def study_hparams(preset: str, **overrides) -> HParams:
  """The preset's values in the n ≥ 20 row (thesis: §5.2.1's, TOL 0.05, as I = 10), with
  the `overrides` that are not None.

  The `thesis` reading's ρ_a = 1/0.0875 is ρ = 1 rad on the reacher's joint increments
  (`presets.RAW_RADIAN_ACTION_BANDWIDTH`); the cap's actions are valve commands, on which
  it has no meaning, so here `thesis` keeps the literal ρ_a = 1 on their encoding and
  differs from `thesis-literal` in the ridge λ = σ² only (eqs. 5.1–5.3)."""
  hp = get_preset(preset, 20).hparams
  if preset == "thesis":
    hp = hp._replace(action_bandwidth=get_preset("thesis-literal", 20).hparams.action_bandwidth)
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


def make_variant(name: str, env, env_params, learner, config: TrainConfig, hparams: HParams, seeds, extra: dict) -> Variant:
  """A `Variant`: the trainer of (env, learner, config, env_params) and the seeds' sweep of `hparams`."""
  sweep = make_sweep(hparams, seeds=seeds)
  return Variant(name, env, env_params, learner, config, make_trainer(env, learner, config, env_params), sweep, extra)


# ----------------------------------------------------------------------------- programs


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


def lower_replay(variant: Variant):
  state, hparams = abstract_run(variant)
  return jax.jit(make_replay_fits(variant.learner, variant.config)).lower(state.buffer, hparams)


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


def study_programs(variants: list, tsne_variant, report: Callable[[str], None] | None = None) -> dict:
  """Every program of the study, compiled ahead of time (`dpp_jax.sweep.compile_programs`):
  each variant's vmapped training (``<name>/train``) and fit replay (``<name>/fits``), and
  the greedy rollouts of `tsne_variant`'s per-iteration policies (``<name>/rollouts``)."""
  lowerings = {f"{v.name}/train": functools.partial(lower_sweep, v) for v in variants}
  lowerings.update({f"{v.name}/fits": functools.partial(lower_replay, v) for v in variants})
  if tsne_variant is not None:
    lowerings[f"{tsne_variant.name}/rollouts"] = functools.partial(lower_policy_rollouts, tsne_variant)
  return compile_programs(lowerings, report)


# ----------------------------------------------------------------------------- the cap's rotation


def rotation_degrees(test_reward, reward_scale: float) -> np.ndarray:
  """The cap's rotation (°) at the end of a test rollout: Σ_t r_t = reward_scale·(φ_J − φ_0)."""
  return np.degrees(np.asarray(test_reward, np.float64) / reward_scale)


def cumulative_rotation(reward, reward_scale: float) -> np.ndarray:
  """[..., J+1] the cap angle φ_t − φ_0 (°) along a rollout from its rewards [..., J]."""
  phi = np.degrees(np.cumsum(np.asarray(reward, np.float64), axis=-1) / reward_scale)
  return np.concatenate([np.zeros(phi.shape[:-1] + (1,)), phi], axis=-1)


def greedy_rollout(policy: Policy, steps: int | None = None) -> dict:
  """The greedy rollout of a restored cap policy (`dpp_jax.checkpoint.restore_policy`):
  obs [J+1, d_s], action [J], reward [J], rotation_deg [J+1] (the cap angle from the
  start, from the telescoping rewards)."""
  steps = steps or policy.env.spec.horizon
  s = policy.learner_state
  fn = jax.jit(make_policy_rollouts(policy.env, policy.env_params, policy.learner, steps))
  traj = as_numpy(fn(s, policy.hparams, s.alpha[None], s.offset[None], s.action_weights[None]))
  traj = {k: v[0] for k, v in traj.items()}
  traj["rotation_deg"] = cumulative_rotation(traj["reward"], float(policy.env_params.reward_scale))
  return traj


# ----------------------------------------------------------------------------- saved policies


def policy_dir(out: str, name: str) -> str:
  return os.path.join(out, f"policy_{name}")


def save_variant_policy(out: str, variant: Variant, states, metrics: dict) -> str:
  """Repetition 0's final TrainState and metrics as a `dpp_jax.checkpoint` policy (step T)
  in ``<out>/policy_<name>`` (replacing this study's own earlier output there); its meta's
  extra is the variant's extra with rep 0's seed."""
  path = policy_dir(out, variant.name)
  hparams = select_run(variant.sweep.host_hparams, 0)
  extra = dict(variant.extra, seed=int(variant.sweep.seeds[0]))
  save_policy(path, variant.env, variant.learner, variant.config, select_run(states, 0),
              {k: v[0] for k, v in metrics.items()}, hparams, step=variant.config.iterations, replace=True, **extra)
  return path


# ----------------------------------------------------------------------------- summaries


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


def tsne_points(per_iteration: int, buffer_obs: np.ndarray, paths: np.ndarray, count: int, seed: int):
  """The states to embed: a random subset of the learning samples (with their iteration)
  plus every state of the test rollouts [K, J+1, d_s]; sample row r is of iteration
  r // per_iteration + 1. Returns (points, iteration, is_path)."""
  per = per_iteration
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


def tsne_study(out: str, variant: Variant, program: Program, states, metrics: dict, replay: dict, count: int,
               seed: int) -> dict:
  """Fig. 5.11 for repetition 0 of `variant`: embed `count` states (t-SNE seed `seed`),
  colour them by V, draw the test rollouts; writes ``<out>/fig5_11_tsne.png``."""
  state0 = select_run(states, 0)
  hparams = select_run(variant.sweep.hparams, 0)
  final = state0.learner_state
  start = time.perf_counter()
  paths = as_numpy(program.executable(final, hparams, replay["alpha"], replay["offset"], replay["action_weights"]))
  rollouts_s = time.perf_counter() - start
  buffer_obs = np.asarray(state0.buffer.data.obs)[: int(state0.buffer.size)]
  points, iteration, is_path = tsne_points(variant.config.samples_per_iteration, buffer_obs, paths["obs"], count,
                                            seed)
  value = state_values(variant.learner, final, hparams, points)
  # L_ηΨ ≥ max_a Ψ and = log|A|/η at Ψ ≡ 0 (eq. 3.14): plotted relative to that constant.
  shift = math.log(variant.env.spec.num_actions) / float(hparams.eta)
  scaled = points / np.asarray(variant.env.spec.obs_scale)[None, :]  # the kernel's units
  start = time.perf_counter()
  xy = tsne_embedding(scaled, seed)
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


# ----------------------------------------------------------------------------- running


def run_variant(variant: Variant, programs: dict, *, out: str, save_policies: bool, tsne_points: int | None,
                seed: int, report: Callable[[str], None] = print) -> tuple[dict, dict | None]:
  """Runs one variant's sweep, replays rep 0's fits, saves its policy (`save_policies`),
  maps `tsne_points` of its states (None: no map; t-SNE seed `seed`).

  Returns:
    (the variant's row, the t-SNE summary or None); `report` gets progress lines.
  """
  iterations = variant.config.iterations
  name = variant.name
  train = programs[f"{name}/train"]
  states, metrics, run_s = run_sweep_program(train, variant)
  report(f"[{name}] {variant.sweep.size} reps ran in {run_s:.1f} s ({run_s / iterations:.2f} s/iteration)")
  state0 = select_run(states, 0)
  start = time.perf_counter()
  _, replay = jax.block_until_ready(programs[f"{name}/fits"].executable(state0.buffer,
                                                                         select_run(variant.sweep.hparams, 0)))
  fit_s = time.perf_counter() - start
  report(f"[{name}] rep 0's {iterations} fits alone: {fit_s:.2f} s")
  row = variant_row(variant, metrics, train, run_s, fit_summary(metrics, replay, programs[f"{name}/fits"], fit_s))
  if save_policies:
    row["policy_dir"] = save_variant_policy(out, variant, states, metrics)
  tsne = None
  if tsne_points is not None:
    tsne = tsne_study(out, variant, programs[f"{name}/rollouts"], states, metrics, replay, tsne_points, seed)
    report(f"[{name}] greedy test rollouts of rep 0's {iterations} policies in {tsne['rollouts_s']:.1f} s; "
           f"t-SNE of {tsne['points']} states in {tsne['tsne_s']:.1f} s")
  return row, tsne


# ----------------------------------------------------------------------------- the search (cap_tune)


def tune_rows(configs: list[dict], seeds: list[int], metrics: dict, threshold_deg: float) -> list[dict]:
  """Per configuration of a config-major sweep (`dpp_jax.sweep.config_sweep`, reward_scale
  1): rotation curves per seed and the best / final / success figures."""
  rotation = rotation_degrees(metrics["test_reward"], 1.0).reshape(len(configs), len(seeds), -1)
  shape = rotation.shape
  field = lambda name: np.asarray(metrics[name]).reshape(shape)  # noqa: E731
  rows = []
  for i, cfg in enumerate(configs):
    rot = rotation[i]
    success = rot >= threshold_deg
    rows.append(dict(
      config=cfg, seeds=seeds, rotation_deg=rot.tolist(),
      best_deg=float(rot.max(1).mean()), final_deg=float(rot[:, -1].mean()),
      mean_over_iterations_deg=float(rot.mean()),
      success_ever=float(success.any(1).mean()), success_final=float(success[:, -1].mean()),
      success_rate=float(success.mean()),
      explore_reward=field("explore_reward")[i].mean(0).tolist(),
      dictionary_final=float(field("dictionary_size")[i][:, -1].mean()),
      dictionary_full=bool(field("dictionary_full")[i].any()), nan=bool(field("nan")[i].any())))
  return rows
