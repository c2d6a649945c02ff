"""Figures A-2, A-3 and A-4 of the thesis for `scripts.studies.eaip.study` results (matplotlib imported on call)."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from dpp_jax.eaip import toy


def _rectangles(ax, heights: Sequence[float], labels: Sequence[str]):
  from matplotlib.patches import Rectangle

  for h, lab in zip(heights, labels):
    ax.add_patch(Rectangle((toy.OBJECT_X - toy.OBJECT_WIDTH / 2, 0), toy.OBJECT_WIDTH, h, fill=False, lw=1.2))
    ax.text(toy.OBJECT_X, h - 14, lab, ha="center", fontsize=8)


def fig_a2(train, test, path):
  """Training (blue) and test (orange) trajectories over the three objects."""
  import matplotlib.pyplot as plt

  fig, ax = plt.subplots(figsize=(6, 4))
  for t in train.trajectories:
    ax.plot(t[:, 0], t[:, 1], color="C0", lw=0.8, alpha=0.7)
  for t in test.trajectories:
    ax.plot(t[:, 0], t[:, 1], color="C1", lw=0.8, alpha=0.9)
  _rectangles(ax, toy.HEIGHTS, "ABC")
  ax.set(xlabel="X (px)", ylabel="Y (px)", title="Fig. A-2 stand-in: 30 training (blue), 15 test (orange)")
  fig.tight_layout()
  fig.savefig(path, dpi=120)
  plt.close(fig)


def fig_a3(sets, query: np.ndarray, length: int, path):
  """Posterior samples (thin) and means (thick) per object for one X-only observation."""
  import matplotlib.pyplot as plt

  labels = "ABCDE"
  fig, ax = plt.subplots(figsize=(6, 4.5))
  for i, s in enumerate(sets):
    for y in s.samples:
      ax.plot(y[:, 0], y[:, 1], color=f"C{i}", lw=0.5, alpha=0.08)
    ax.plot(s.mean[:, 0], s.mean[:, 1], color=f"C{i}", lw=2, label=f"{labels[i]}: e = {s.height:.0f} px")
  _rectangles(ax, [s.height for s in sets], labels[: len(sets)])
  ax.plot(query[:length, 0], np.zeros(length), "k", lw=3, label=f"observed X ({length} steps)")
  ax.set(xlabel="X (px)", ylabel="Y (px)", title=f"Fig. A-3: EaIP, X only, t* = {sets[0].t_star}")
  ax.legend(fontsize=7, loc="upper right")
  fig.tight_layout()
  fig.savefig(path, dpi=120)
  plt.close(fig)


def fig_a4(results: dict, lengths: Sequence[int], path):
  """Mean DTW error vs observed length: (a) full observation, (b) X only; IPs vs EaIPs."""
  import matplotlib.pyplot as plt

  fig, axes = plt.subplots(1, 2, figsize=(9, 3.5), sharey=True)
  for ax, obs, title in zip(axes, ("full", "x_only"), ("(a) full observation", "(b) X only")):
    for name, label in (("ip", "IPs"), ("eaip", "EaIPs")):
      err = results[f"{name}_{obs}"]
      ax.errorbar(lengths, err.mean(1), yerr=err.std(1) / np.sqrt(err.shape[1]), marker="o", capsize=2, label=label)
    ax.set(xlabel="observed length (steps)", title=title, yscale="log")
    ax.legend()
  axes[0].set_ylabel("DTW distance / T (px), mean ± s.e.m.")
  fig.tight_layout()
  fig.savefig(path, dpi=120)
  plt.close(fig)
