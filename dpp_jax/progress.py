"""Progress reporting between the compiled chunks of a run (host side).

`train_with_checkpoints(..., callback=...)` calls a callback with a
`chunked.ProgressInfo` after every chunk; nothing here runs inside jit. Two ready-made
callbacks:

  ProgressBar(total, initial)   a tqdm bar: iterations done, elapsed / ETA, and the
                                current mean (and best) test reward and successes
  LinePrinter(total)            one printed line per iteration (the CLI's plain output,
                                for logs and non-terminals)

Metrics arrive as NumPy [n] (one run) or [B, n] (a sweep) per chunk.
"""

from __future__ import annotations

import sys
import time
from typing import Any, Mapping

import numpy as np


def _runs_by_iteration(values) -> np.ndarray:
  """[B, n] from [n] (one run) or [B, n] (a sweep)."""
  values = np.asarray(values)
  return values[None] if values.ndim == 1 else values.reshape(values.shape[0], values.shape[1])


def iteration_summary(chunk_metrics: Mapping[str, Any], index: int = -1) -> dict:
  """Mean / best test reward, successes and mean dictionary size at one iteration of a chunk."""
  reward = _runs_by_iteration(chunk_metrics["test_reward"])[:, index]
  out = {"reward_mean": float(np.mean(reward)), "reward_best": float(np.max(reward)), "runs": int(reward.size)}
  if "success" in chunk_metrics:
    out["successes"] = int(_runs_by_iteration(chunk_metrics["success"])[:, index].sum())
  if "dictionary_size" in chunk_metrics:
    out["dictionary_mean"] = float(_runs_by_iteration(chunk_metrics["dictionary_size"])[:, index].mean())
  return out


def format_iteration_line(iteration: int, total: int, summary: Mapping, seconds: float) -> str:
  """``iter   2 (3/10)  test reward mean ...  best ...  success k/B  dict ...  1.2s``.

  `iteration` is 0-based, the ``iteration`` column of metrics.csv, the plot's x-axis and
  summary.json's indices; the bracket counts iterations done out of `total`."""
  line = (f"iter {iteration:3d} ({iteration + 1}/{total})  test reward mean {summary['reward_mean']:10.3f}  "
          f"best {summary['reward_best']:10.3f}  success {summary.get('successes', 0)}/{summary['runs']}")
  if "dictionary_mean" in summary:
    line += f"  dict {summary['dictionary_mean']:7.1f}"
  return line + f"  {seconds:6.1f}s"


class LinePrinter:
  """Prints one line per iteration of every chunk (seconds: at the end of its chunk), and
  a line saying the first chunk compiles (no output comes for that long otherwise)."""

  def __init__(self, file=None):
    self.file = file
    self._announced = False

  def __call__(self, info) -> None:
    file = self.file or sys.stdout
    n = np.asarray(info.chunk_metrics["test_reward"]).shape[-1]
    if not self._announced and info.iteration == n:  # a fresh run's first chunk
      self._announced = True
      print(f"compiled and ran the first chunk in {info.elapsed:.1f}s (XLA compilation included)", file=file,
            flush=True)
    first = info.iteration - n
    for j in range(n):
      line = format_iteration_line(first + j, info.total, iteration_summary(info.chunk_metrics, j), info.elapsed)
      print(line, file=file, flush=True)

  def close(self) -> None:
    pass


class ProgressBar:
  """A tqdm bar over iterations, updated between chunks.

  Args:
    total: iterations the run goes to.
    initial: iterations already done (a resumed run); ETA counts from here.
    desc: the bar's label.
    file: the stream (default: stderr).
  """

  def __init__(self, total: int, initial: int = 0, desc: str = "train", file=None, **tqdm_kwargs):
    import shutil
    import threading

    from tqdm.auto import tqdm

    stream = file or sys.stderr
    # A terminal that reports 0 columns would get an empty bar: fall back to 80.
    sized = shutil.get_terminal_size((80, 24)).columns > 0
    self.desc = desc
    self.bar = tqdm(total=total, initial=initial, desc=f"{desc} (compiling…)", unit="it", file=stream,
                    dynamic_ncols=sized, ncols=None if sized else 80, **tqdm_kwargs)
    self._started = time.monotonic()
    self._first = threading.Event()
    self._ticker = threading.Thread(target=self._tick, daemon=True)
    self._ticker.start()

  def _tick(self) -> None:
    """Until the first chunk is back: 'compiling… Ns' once a second (the call is in XLA)."""
    while not self._first.wait(1.0):
      self.bar.set_description_str(f"{self.desc} (compiling… {time.monotonic() - self._started:.0f}s)")

  def __call__(self, info) -> None:
    if not self._first.is_set():
      self._first.set()
      self.bar.set_description_str(f"{self.desc} (compiled in {time.monotonic() - self._started:.0f}s)")
      # The ETA is computed from the iterations after the first chunk, which held compilation.
      self.bar.update(info.iteration - self.bar.n)
      self.bar.initial, self.bar.start_t = self.bar.n, self.bar._time()
      self.bar.last_print_n, self.bar.last_print_t = self.bar.n, self.bar.start_t
      self._postfix(info)
      return
    self._postfix(info)
    self.bar.update(info.iteration - self.bar.n)

  def _postfix(self, info) -> None:
    s = iteration_summary(info.chunk_metrics)
    postfix = {"reward": f"{s['reward_mean']:.3g}", "best": f"{s['reward_best']:.3g}"}
    if "successes" in s:
      postfix["success"] = f"{s['successes']}/{s['runs']}"
    self.bar.set_postfix(postfix, refresh=False)

  def close(self) -> None:
    self._first.set()
    self.bar.close()


def wants_bar(stream=None) -> bool:
  """Whether `stream` (default stderr) is an interactive terminal."""
  stream = stream or sys.stderr
  try:
    return bool(stream.isatty())
  except (AttributeError, ValueError):
    return False
