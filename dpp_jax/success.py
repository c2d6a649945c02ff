"""Success statistics of a batch of runs: the thesis's curve and 10-run rates beside ours.

The thesis reports success over 10 repetitions (§5.2.2: "the success rate over 10
repetitions ... shown in Fig. 5.3") and stops a run at its first successful test (§5.2.1:
"Learning is deemed finished when the reward from a test rollout of the last state is
more than −1"); our studies pool 20–100 runs. These host-side functions (NumPy, float64,
exact integer arithmetic where it matters) turn per-run results into both statistics, so
a comparison with the thesis states its uncertainty.

Conventions:
  - ``success``: bool [runs, T], ``metrics["success"]`` of a vmapped run (`dpp_jax.train`,
    `iteration_metrics`): run r's greedy test at iteration k (0-based) succeeded.
  - "ever" (a run succeeded at some iteration) is the thesis's statistic: under its
    stopping protocol (`TrainConfig.stop_at_success`) a run that succeeded once counts as
    a success from then on, and its success at the last iteration is its success ever.
    Learning before the first success is the same with or without the protocol, so the
    curve can be read from runs made without it. "final" (the test at the last iteration)
    is ours, reported apart.
  - First-success iterations are 0-based indices into T (as ``metrics["iteration"]``);
    −1 marks a run that never succeeded.
  - Quantiles of a discrete distribution are lower quantiles: q(p) = min{x : P(X ≤ x) ≥ p}.
    So the 10–90 % band [q(0.1), q(0.9)] holds at least 80 % of the probability.

Bad input (wrong rank, a non-bool array, no runs, a group larger than the pool, a
confidence outside (0, 1)) raises a one-line ValueError naming the argument.
"""

from __future__ import annotations

import math
import statistics
from typing import Mapping, NamedTuple

import numpy as np

BAND = (0.1, 0.9)  # the 10–90 % band of the group rates
GROUP = 10  # the thesis's repetitions per success rate (§5.2.2, Fig. 5.3)


def _bool_array(x, name: str, ndim: int) -> np.ndarray:
  """`x` as a NumPy bool array of rank `ndim` with at least one run; ValueError otherwise."""
  a = np.asarray(x)
  if a.dtype != np.bool_:
    raise ValueError(f"{name} must be a bool array (e.g. metrics['success']), got dtype {a.dtype}")
  if a.ndim != ndim or a.shape[0] == 0 or (ndim == 2 and a.shape[1] == 0):
    shape = "[runs, T]" if ndim == 2 else "[runs]"
    raise ValueError(f"{name} must be {shape} with runs ≥ 1{' and T ≥ 1' if ndim == 2 else ''}, got shape {a.shape}")
  return a


def first_success(success) -> np.ndarray:
  """int64 [runs]: each run's first successful iteration (0-based), −1 where none.

  Args:
    success: bool [runs, T].
  """
  s = _bool_array(success, "success", 2)
  return np.where(s.any(axis=1), s.argmax(axis=1), -1).astype(np.int64)


def success_ever(success) -> np.ndarray:
  """bool [runs]: the run succeeded at some iteration (the thesis's statistic).

  Args:
    success: bool [runs, T].
  """
  return _bool_array(success, "success", 2).any(axis=1)


def cumulative_success(success) -> np.ndarray:
  """float64 [T]: the fraction of runs that have succeeded by iteration k.

  The thesis's success curve under its stopping protocol: a run that stopped at its first
  success counts as a success at every later iteration. Non-decreasing; its last value is
  the rate of success ever.

  Args:
    success: bool [runs, T].
  """
  s = _bool_array(success, "success", 2)
  return np.logical_or.accumulate(s, axis=1).mean(axis=0, dtype=np.float64)


class GroupDistribution(NamedTuple):
  """The distribution of the success rate of `group` runs drawn from a pool.

  Attributes:
    group: runs per group.
    pool_runs: N, the runs of the pool. pool_successes: K, those that succeeded.
    rates: float64 [group + 1], k / group for k = 0 … group.
    pmf: float64 [group + 1], P(k successes in the group).
    median: the rate's median (lower quantile, module docstring).
    band: (q(0.1), q(0.9)) of the rate.
    p_at_least: P(rate ≥ threshold), or None without a threshold.
    threshold: the threshold asked for, or None.
  """

  group: int
  pool_runs: int
  pool_successes: int
  rates: np.ndarray
  pmf: np.ndarray
  median: float
  band: tuple[float, float]
  p_at_least: float | None
  threshold: float | None


def _check_group(group, runs: int | None) -> int:
  """`group` as an int in [1, runs] (any int ≥ 1 when runs is None)."""
  if isinstance(group, bool) or not isinstance(group, (int, np.integer)) or group < 1 or (runs is not None and group > runs):
    raise ValueError(f"group must be an int in [1, runs = {runs}], got {group!r}" if runs is not None
                     else f"group must be an int ≥ 1, got {group!r}")
  return int(group)


def _check_probability(name: str, p, closed: bool) -> float:
  ok = isinstance(p, (int, float, np.integer, np.floating)) and not isinstance(p, bool) and math.isfinite(p)
  if not ok or not ((0 <= p <= 1) if closed else (0 < p < 1)):
    raise ValueError(f"{name} must be a number in {'[0, 1]' if closed else '(0, 1)'}, got {p!r}")
  return float(p)


def hypergeometric_pmf(pool_runs: int, pool_successes: int, group: int) -> np.ndarray:
  """float64 [group + 1]: P(k) = C(K, k)·C(N − K, g − k) / C(N, g), k = 0 … g.

  Exact in integers (`math.comb`), then one rounding to float64 per entry.
  """
  n, k_pool, g = int(pool_runs), int(pool_successes), int(group)
  total = math.comb(n, g)
  return np.array([math.comb(k_pool, k) * math.comb(n - k_pool, g - k) / total for k in range(g + 1)], np.float64)


def _lower_quantile(values: np.ndarray, pmf: np.ndarray, p: float) -> float:
  """min{x : P(X ≤ x) ≥ p}; the comparison allows float64 rounding of the cdf (1e-12)."""
  cdf = np.cumsum(pmf)
  return float(values[np.argmax(cdf >= p - 1e-12)])


def group_success_distribution(ever, group: int = GROUP, threshold: float | None = None) -> GroupDistribution:
  """The success rate of a group of `group` runs drawn without replacement from N runs.

  Why hypergeometric: the N runs at hand are a finite pool, and the question is what a
  thesis-sized experiment (10 repetitions) would have reported had it been 10 of *these*
  runs. Drawing `group` of N distinct runs (no run counted twice, as 10 repetitions are 10
  different seeds) gives k successes with the hypergeometric law of `hypergeometric_pmf`.
  What it assumes: the runs are exchangeable (the seeds are a random sample of one
  setting; every group of `group` distinct runs is equally likely), and it describes the
  pool, not the population: as N grows it tends to the binomial law of the pool's rate,
  whose own uncertainty is `binomial_interval`'s.

  Args:
    ever: bool [runs], each run's success (e.g. `success_ever(metrics["success"])`).
    group: runs per group, in [1, runs]; default 10 (the thesis's repetitions).
    threshold: a rate in [0, 1]; when given, P(rate ≥ threshold) is computed.

  Returns:
    `GroupDistribution`.
  """
  e = _bool_array(ever, "ever", 1)
  n = int(e.shape[0])
  g = _check_group(group, n)
  t = None if threshold is None else _check_probability("threshold", threshold, closed=True)
  k_pool = int(e.sum())
  pmf = hypergeometric_pmf(n, k_pool, g)
  rates = np.arange(g + 1, dtype=np.float64) / g
  # k / g ≥ t in exact arithmetic: k ≥ t·g, with float rounding of t·g allowed (1e-9).
  p_at_least = None if t is None else float(pmf[np.arange(g + 1) >= t * g - 1e-9].sum())
  return GroupDistribution(
    group=g, pool_runs=n, pool_successes=k_pool, rates=rates, pmf=pmf,
    median=_lower_quantile(rates, pmf, 0.5),
    band=(_lower_quantile(rates, pmf, BAND[0]), _lower_quantile(rates, pmf, BAND[1])),
    p_at_least=p_at_least, threshold=t)


def _binomial_cdf(k: int, n: int, p: float) -> float:
  """P(X ≤ k) for X ~ Binomial(n, p), 0 ≤ k ≤ n, its terms in log space (no overflow at large n)."""
  if p <= 0.0:
    return 1.0
  if p >= 1.0:
    return 1.0 if k >= n else 0.0
  log_p, log_q = math.log(p), math.log1p(-p)
  log_comb = lambda i: math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1)  # noqa: E731
  return math.fsum(math.exp(log_comb(i) + i * log_p + (n - i) * log_q) for i in range(k + 1))


def _bisect(f, lo: float, hi: float) -> float:
  """The root of a monotone f on [lo, hi] whose ends have opposite signs, to 1e-15."""
  lo_positive = f(lo) > 0
  while hi - lo > 1e-15:
    mid = 0.5 * (lo + hi)
    if (f(mid) > 0) == lo_positive:
      lo = mid
    else:
      hi = mid
  return 0.5 * (lo + hi)


def binomial_interval(successes: int, runs: int, confidence: float = 0.95,
                      method: str = "clopper-pearson") -> tuple[float, float]:
  """A `confidence` interval for a success probability from `successes` of `runs` runs.

  ``"clopper-pearson"`` (default): the exact interval, [p_L, p_U] with
  P(X ≥ k; p_L) = α/2 and P(X ≤ k; p_U) = α/2 for X ~ Binomial(runs, p), α = 1 −
  confidence (p_L = 0 at k = 0, p_U = 1 at k = runs); it covers with probability ≥
  `confidence` at every p, so it is conservative. ``"wilson"``: the score interval
  (p̂ + z²/2n ± z·sqrt(p̂(1 − p̂)/n + z²/4n²)) / (1 + z²/n), z the normal quantile of
  1 − α/2; shorter, coverage near `confidence` on average. Both assume independent runs
  of one success probability.

  Returns:
    (low, high), floats in [0, 1].
  """
  if isinstance(runs, bool) or not isinstance(runs, (int, np.integer)) or runs < 1:
    raise ValueError(f"runs must be an int ≥ 1, got {runs!r}")
  if isinstance(successes, bool) or not isinstance(successes, (int, np.integer)) or not 0 <= successes <= runs:
    raise ValueError(f"successes must be an int in [0, runs = {runs}], got {successes!r}")
  conf = _check_probability("confidence", confidence, closed=False)
  k, n, alpha = int(successes), int(runs), 1.0 - conf
  if method == "clopper-pearson":
    low = 0.0 if k == 0 else _bisect(lambda p: (1.0 - _binomial_cdf(k - 1, n, p)) - alpha / 2, 0.0, 1.0)
    high = 1.0 if k == n else _bisect(lambda p: _binomial_cdf(k, n, p) - alpha / 2, 0.0, 1.0)
    return low, high
  if method == "wilson":
    z = statistics.NormalDist().inv_cdf(1.0 - alpha / 2)
    p_hat = k / n
    centre = (p_hat + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p_hat * (1 - p_hat) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)
  raise ValueError(f"method must be 'clopper-pearson' or 'wilson', got {method!r}")


def success_summary(metrics: Mapping[str, np.ndarray], threshold: float | None = None, group: int = GROUP,
                    confidence: float = 0.95) -> dict:
  """The success statistics of a batch of runs, ours and the thesis's, as a JSON-ready dict.

  Args:
    metrics: name → [runs, T] arrays with ``success`` (bool), e.g. the metrics of a
      vmapped `train` gathered to the host.
    threshold: a 10-run rate in [0, 1]; when given, P(rate ≥ threshold) is included.
    group: runs per group (default 10, the thesis's); with fewer runs than `group` the
      group fields are None.
    confidence: of the pooled rate's Clopper–Pearson interval.

  Returns:
    dict: ``runs``, ``iterations``; ``ever`` (rate of success at some iteration), its
    ``ever_interval`` (Clopper–Pearson) and ``ever_count``; ``final`` (rate at the last
    iteration); ``first_success_median`` (0-based iteration, over the runs that succeeded;
    None if none did); ``curve`` (`cumulative_success`, [T] as a list); ``group``,
    ``group_median``, ``group_band`` (10–90 %), ``group_p_at_least`` and ``threshold``.
  """
  if "success" not in metrics:
    raise ValueError(f"metrics must hold 'success' [runs, T], got keys {sorted(metrics)}")
  s = _bool_array(metrics["success"], "metrics['success']", 2)
  group = _check_group(group, None)
  if threshold is not None:
    threshold = _check_probability("threshold", threshold, closed=True)
  ever = s.any(axis=1)
  first = first_success(s)
  runs, k = int(s.shape[0]), int(ever.sum())
  out = dict(
    runs=runs, iterations=int(s.shape[1]), ever=k / runs, ever_count=k,
    ever_interval=list(binomial_interval(k, runs, confidence)), final=float(s[:, -1].mean()),
    first_success_median=float(np.median(first[ever])) if k else None,
    curve=cumulative_success(s).tolist(), group=group, group_median=None, group_band=None,
    group_p_at_least=None, threshold=threshold)
  if runs >= group:
    dist = group_success_distribution(ever, group, threshold)
    out.update(group_median=dist.median, group_band=list(dist.band), group_p_at_least=dist.p_at_least)
  return out
