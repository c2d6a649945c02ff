"""A run's outputs: metrics.csv rows, summary.json, the learning-curve plot (host side, NumPy + matplotlib)."""

from __future__ import annotations

import csv
import json
import os
import platform
from typing import Mapping, Sequence

import numpy as np

from dpp_jax.success import first_success, success_ever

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
  ever = success_ever(success)
  first = first_success(success)[ever]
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


def pyplot():
  """matplotlib.pyplot on the Agg backend (no display needed)."""
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  return plt
