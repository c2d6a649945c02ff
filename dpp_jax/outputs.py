"""Writing and plotting run metrics (host side, NumPy + matplotlib)."""

from __future__ import annotations

import csv
import json
import os
import platform
from typing import Mapping, Sequence

import numpy as np

# Columns written first, in this order; any further metric follows alphabetically.
LEADING_COLUMNS = (
  "test_reward",
  "success",
  "dictionary_size",
  "dictionary_full",
  "bellman_error",
  "seconds",
)


def device_name() -> str:
  """The device results are recorded on: ``"gpu:NVIDIA H100 80GB HBM3 x1"`` (kind, device
  count) or ``"cpu:x86_64 x2"`` (processor, cores)."""
  import jax  # host-side module: jax only when asked

  device = jax.devices()[0]
  if device.platform == "cpu":
    return f"cpu:{platform.processor() or platform.machine()} x{os.cpu_count()}"
  return f"{device.platform}:{getattr(device, 'device_kind', '')} x{jax.device_count()}"


def metrics_rows(metrics: Mapping[str, np.ndarray], seeds: Sequence[int], hparams: Mapping[str, np.ndarray], seconds: np.ndarray):
  """One row per run × iteration.

  Args:
    metrics: name -> [B, T] arrays.
    seeds: [B] seed of each run.
    hparams: name -> [B] value of each hyperparameter.
    seconds: [T] wall-clock seconds elapsed at the end of each iteration.
  """
  names = [n for n in LEADING_COLUMNS if n in metrics or n == "seconds"]
  names += sorted(n for n in metrics if n not in LEADING_COLUMNS and n != "iteration")
  num_runs, num_iters = np.asarray(metrics["test_reward"]).shape
  header = ["run", "seed", *hparams.keys(), "iteration", *names]
  rows = []
  for r in range(num_runs):
    for t in range(num_iters):
      row = [r, int(seeds[r]), *(float(np.asarray(v)[r]) for v in hparams.values()), t]
      for n in names:
        value = seconds[t] if n == "seconds" else np.asarray(metrics[n])[r, t]
        row.append(_cell(value))
      rows.append(row)
  return header, rows


def summarise_runs(metrics: Mapping[str, np.ndarray]) -> dict:
  """Per-group summary of [B, T] metrics: success ever / at the final iteration, first
  successful iteration, final dictionary size, NaN runs, diverged runs (`train.target_divergence`), median rewards.

  "Ever" is what the thesis reports (it stops a run at its first success); "final" is
  whether the policy still succeeds at the last iteration.
  """
  success = np.asarray(metrics["success"], bool)
  reward = np.asarray(metrics["test_reward"], np.float64)
  ever = success.any(axis=1)
  first = np.argmax(success, axis=1)[ever]
  out = dict(
    runs=int(success.shape[0]),
    success_ever=float(ever.mean()),
    success_final=float(success[:, -1].mean()),
    first_success_mean=float(first.mean()) if first.size else None,
    first_success_median=float(np.median(first)) if first.size else None,
    test_reward_final_median=float(np.median(reward[:, -1])),
    best_test_reward_median=float(np.median(np.nanmax(reward, axis=1))) if np.isfinite(reward).any() else None,
    nan_runs=int(np.asarray(metrics.get("nan", np.zeros_like(success)), bool).any(axis=1).sum()),
    diverged_runs=int(np.asarray(metrics.get("diverged", np.zeros_like(success)), bool).any(axis=1).sum()),
    dict_final_mean=None,
    dict_final_max=None,
    dictionary_full_runs=0,
  )
  if "dictionary_size" in metrics:
    size = np.asarray(metrics["dictionary_size"])
    out.update(dict_final_mean=float(size[:, -1].mean()), dict_final_max=int(size[:, -1].max()))
  if "dictionary_full" in metrics:
    out["dictionary_full_runs"] = int(np.asarray(metrics["dictionary_full"], bool).any(axis=1).sum())
  return out


def retention_diagnostics(metrics: Mapping[str, np.ndarray], success_threshold: float = -1.0) -> dict:
  """How runs that succeeded keep (or lose) it: over the iterations after each run's first
  success, the share that succeed again, the share of losses that are near misses (test
  reward within 5× the threshold) rather than gross failures, and, for the iterations that
  lose it against those that keep it, the mean number of dictionary entries added and the
  share that needed solve jitter.

  Args:
    metrics: name -> [B, T] arrays (``success``, ``test_reward``; ``dictionary_added`` and
      ``solve_jitter`` where present).
    success_threshold: the env's success threshold (a near miss: threshold·5 < r ≤ threshold).

  Returns:
    dict of floats (None where no run succeeded or nothing was lost).
  """
  success = np.asarray(metrics["success"], bool)
  reward = np.asarray(metrics["test_reward"], np.float64)
  ever = success.any(axis=1)
  first = np.argmax(success, axis=1)
  after = (np.arange(success.shape[1])[None, :] > first[:, None]) & ever[:, None]
  kept, lost = after & success, after & ~success
  out = dict(after_iterations=int(after.sum()), retention=float(kept.sum() / after.sum()) if after.any() else None)
  near = lost & (reward > 5 * success_threshold)
  out["lost_near_miss_share"] = float(near.sum() / lost.sum()) if lost.any() else None
  out["lost_reward_median"] = float(np.median(reward[lost])) if lost.any() else None
  for name, key in (("added", "dictionary_added"), ("jitter", "solve_jitter")):
    if key in metrics:
      x = np.asarray(metrics[key], np.float64)
      x = x > 0 if name == "jitter" else x
      out[f"{name}_when_lost"] = float(x[lost].mean()) if lost.any() else None
      out[f"{name}_when_kept"] = float(x[kept].mean()) if kept.any() else None
  return out


def final_cycle(obs, max_period: int = 4, atol: float = 1e-5) -> int:
  """The period p <= `max_period` of the cycle a deterministic greedy rollout ends in (its
  last observation equals the one p steps before, and so on over 2p steps), 0 if none.

  A greedy policy on deterministic dynamics that revisits a state repeats itself from
  there: period 1 is standing still, 2 a dither between two states (a move and its
  reverse). `obs` [J, d] (or [..., J, d]: the leading axes are runs)."""
  obs = np.asarray(obs, np.float64)
  if obs.ndim > 2:
    return np.array([final_cycle(o, max_period, atol) for o in obs.reshape((-1,) + obs.shape[-2:])]
                    ).reshape(obs.shape[:-2])
  for p in range(1, max_period + 1):
    if obs.shape[0] >= 2 * p + 1 and np.allclose(obs[-1 - p:], obs[-1 - 2 * p:-p], atol=atol, rtol=0):
      return p
  return 0


def summarise_grid(metrics: Mapping[str, np.ndarray], sweep) -> list[dict]:
  """`summarise_runs` per grid point of a `Sweep` (runs r // S), each row with its
  ``grid`` values, the runs that needed solve jitter and the success at the last
  iteration of the best-policy snapshot where the run kept one."""
  points: dict[tuple, list[int]] = {}
  for r, point in enumerate(sweep.grid):
    points.setdefault(tuple(sorted(point.items())), []).append(r)
  rows = []
  for point, idx in points.items():
    group = {k: np.asarray(v)[idx] for k, v in metrics.items()}
    row = dict(grid=dict(point), **summarise_runs(group))
    jitter = np.asarray(group.get("solve_jitter", np.zeros(1)))
    row["jitter_runs"] = int((jitter > 0).reshape(len(idx), -1).any(axis=1).sum()) if jitter.ndim == 2 else 0
    row.update(retention_diagnostics(group))
    if "best_success" in group:
      row["best_success_final"] = float(np.asarray(group["best_success"], bool)[:, -1].mean())
    rows.append(row)
  return rows


def markdown_table(rows: Sequence[Mapping], columns: Sequence[tuple[str, str]]) -> str:
  """A Markdown table of `rows` (dicts); `columns` are (header, key) pairs, where a key
  may be ``"grid.NAME"`` for a swept value. Floats print with 3 significant digits."""

  def cell(row, key):
    value = row.get("grid", {}).get(key[5:]) if key.startswith("grid.") else row.get(key)
    if value is None:
      return "–"
    if isinstance(value, float):
      text = f"{value:.0f}" if abs(value) >= 100 else f"{value:.3g}"
      return text.replace("-", "−")
    return str(value)

  lines = ["| " + " | ".join(h for h, _ in columns) + " |", "|" + "---|" * len(columns)]
  lines += ["| " + " | ".join(cell(r, k) for _, k in columns) + " |" for r in rows]
  return "\n".join(lines)


def _cell(value):
  value = np.asarray(value)
  if value.dtype == bool:
    return int(value)
  if np.issubdtype(value.dtype, np.integer):
    return int(value)
  return float(value)


def write_csv(path: str, header, rows) -> None:
  tmp = path + ".tmp"
  with open(tmp, "w", newline="") as f:
    writer = csv.writer(f)
    writer.writerow(header)
    writer.writerows(rows)
  os.replace(tmp, path)  # never leave a half-written metrics file behind


def write_json(path: str, obj) -> None:
  tmp = path + ".tmp"
  with open(tmp, "w") as f:
    json.dump(obj, f, indent=2, sort_keys=True, default=_json_default)
  os.replace(tmp, path)


def _json_default(obj):
  if isinstance(obj, np.generic):
    return obj.item()
  if isinstance(obj, np.ndarray):
    return obj.tolist()
  raise TypeError(type(obj))


def plot_learning_curves(path: str, metrics: Mapping[str, np.ndarray], labels: Sequence[str], title: str = "", success_threshold: float | None = None) -> None:
  """Mean test reward per iteration with the 10–90% spread over seeds, per grid point.

  Args:
    metrics: name -> [B, T]; runs with the same label are pooled.
    labels: [B] label (grid point) of each run.
  """
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  reward = np.asarray(metrics["test_reward"], dtype=np.float64)
  success = np.asarray(metrics["success"], dtype=np.float64)
  iterations = np.arange(reward.shape[1])
  fig, (ax_r, ax_s) = plt.subplots(1, 2, figsize=(11, 4))
  for label in dict.fromkeys(labels):
    idx = [i for i, l in enumerate(labels) if l == label]
    r = reward[idx]
    mean = r.mean(axis=0)
    lo, hi = np.percentile(r, [10, 90], axis=0)
    line, = ax_r.plot(iterations, mean, label=f"{label} (n={len(idx)})")
    ax_r.fill_between(iterations, lo, hi, alpha=0.2, color=line.get_color())
    ax_s.plot(iterations, success[idx].mean(axis=0), color=line.get_color(), label=f"{label}: this iteration's policy")
    if "best_success" in metrics:  # TrainConfig.keep_best: what the best-policy snapshot holds
      best = np.asarray(metrics["best_test_reward"], np.float64)[idx]
      ax_r.plot(iterations, np.median(best, axis=0), color=line.get_color(), ls=":", label=f"{label}: best so far (median)")
      ax_s.plot(iterations, np.asarray(metrics["best_success"], np.float64)[idx].mean(axis=0), color=line.get_color(),
                ls=":", label=f"{label}: best-policy snapshot")
  ax_r.set_yscale("symlog", linthresh=1.0)
  if success_threshold is not None:
    ax_r.axhline(success_threshold, color="k", lw=0.8, ls="--", label="success threshold")
  ax_r.set_xlabel("iteration")
  ax_r.set_ylabel("test reward (mean, 10–90% band)")
  ax_s.set_xlabel("iteration")
  ax_s.set_ylabel("success rate")
  ax_s.set_ylim(-0.02, 1.02)
  ax_r.legend(fontsize=7)
  if "best_success" in metrics:
    ax_s.legend(fontsize=7)
  if title:
    fig.suptitle(title)
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)


def band_curves(metrics: Mapping[str, np.ndarray], names: Sequence[str], index=None) -> dict:
  """Mean, 10% and 90% per iteration over runs of each [B, T] metric in `names` present
  (NaN-aware), over the runs `index` (all when None): what `plot_band_panels` draws."""
  out = {}
  for name in names:
    if name not in metrics:
      continue
    x = np.asarray(metrics[name], np.float64)
    if index is not None:
      x = x[index]
    lo, hi = np.nanpercentile(x, [10, 90], axis=0)
    out[name] = dict(mean=np.nanmean(x, axis=0).tolist(), p10=lo.tolist(), p90=hi.tolist())
  return out


def pyplot():
  """matplotlib.pyplot on the Agg backend (no display needed)."""
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  return plt


def plot_band_panels(path: str, panels: Mapping[str, Mapping[str, dict]], metric: str, ylabel: str, title: str,
                     log: bool = False, hline: float | None = None, scale: float = 1.0, first_iteration: int = 0,
                     panel_width: float = 3.6) -> None:
  """One panel per key of `panels` (key -> {line label -> `band_curves` dict}): the mean
  line and the 10–90% band of `metric`, scaled by `scale`, iterations numbered from
  `first_iteration`; symlog y when `log`, a dashed line at `hline`."""
  plt = pyplot()
  # panels with no line of `metric` are dropped (a study that ran one family only)
  keys = [k for k in panels if any(metric in c for c in panels[k].values())] or list(panels)[:1]
  fig, axes = plt.subplots(1, len(keys), figsize=(panel_width * len(keys), 3.2), squeeze=False)
  for ax, key in zip(axes[0], keys):
    for label, c in panels[key].items():
      if metric not in c:
        continue
      mean, lo, hi = (scale * np.asarray(c[metric][k]) for k in ("mean", "p10", "p90"))
      it = np.arange(first_iteration, first_iteration + len(mean))
      line, = ax.plot(it, mean, label=label)
      ax.fill_between(it, lo, hi, alpha=0.2, color=line.get_color())
    if log:
      ax.set_yscale("symlog", linthresh=1.0)
    if hline is not None:
      ax.axhline(hline, color="k", lw=0.8, ls="--")
    ax.set_title(str(key), fontsize=9)
    ax.set_xlabel("iteration")
    if ax.get_legend_handles_labels()[0]:
      ax.legend(fontsize=7)
  axes[0][0].set_ylabel(ylabel)
  fig.suptitle(title, fontsize=10)
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)


def mean_std(x) -> dict:
  """Mean and standard deviation over runs (axis 0) of [R, ...] values, and the values
  per run, as JSON lists (float64)."""
  x = np.asarray(x, np.float64)
  return dict(mean=x.mean(0).tolist(), std=x.std(0).tolist(), per_rep=x.tolist())
