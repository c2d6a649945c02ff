"""Tables and figures of the thesis studies: summaries over runs, retention, markdown rows,
band plots (host side, NumPy + matplotlib). The library's own run outputs (metrics.csv,
summary.json, the learning curve) are `dpp_jax.outputs`."""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from dpp_jax.outputs import pyplot  # noqa: F401  (the study scripts import it from here)
from dpp_jax.outputs import device_name, metrics_rows, plot_learning_curves, summarise_runs, write_csv, write_json  # noqa: F401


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
