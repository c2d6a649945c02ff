"""The RBF-grid learners of thesis chapters 3–4 by name, as the studies pick them.

Names: ``sadpp``, ``lspi`` (primal, `dpp_jax.learners.linear`), ``sadpp-dual`` (SADPP in
its exact dual form), ``ludpp@P`` and ``lulspi@P`` (`dpp_jax.learners.ludpp`, P = P_NNS).
`parse_algos` reads a comma list of them into `AlgoSpec`s, `build_learner` builds one on a
grid (every check before anything is traced) and `with_random_init` gives a learner random
initial weights (§3.3).
"""

from __future__ import annotations

import dataclasses

import jax

from dpp_jax.hparams import check_positive_int
from dpp_jax.learners.base import Learner
from dpp_jax.learners.linear import lspi, sadpp
from dpp_jax.learners.ludpp import ludpp, lulspi
from dpp_jax.train import TrainConfig

# The largest grid the primal (θ ∈ R^M, A ∈ R^{M×M}) solvers are built for: 4 bytes·M²
# per run is 1.6 GB at M = 20000; beyond it use sadpp-dual or the local learners.
MAX_PRIMAL_RBFS = 20000


@dataclasses.dataclass(frozen=True)
class AlgoSpec:
  """One algorithm of a study: ``name`` ∈ {sadpp, lspi, sadpp-dual, ludpp, lulspi}, P_NNS."""

  name: str
  num_nearest: int | None = None

  @property
  def label(self) -> str:
    return self.name if self.num_nearest is None else f"{self.name}@{self.num_nearest}"

  @property
  def local(self) -> bool:
    return self.name in ("ludpp", "lulspi")

  @property
  def family(self) -> str:
    """``"dpp"`` (KL-regularised: SADPP, LUDPP) or ``"pi"`` (greedy: LSPI, LULSPI)."""
    return "dpp" if self.name in ("sadpp", "sadpp-dual", "ludpp") else "pi"


def parse_algos(text: str) -> list[AlgoSpec]:
  """``"sadpp,lspi,ludpp@10"`` -> AlgoSpecs. Raises ValueError on unknown names or bad P_NNS."""
  out = []
  for item in filter(None, (s.strip() for s in text.split(","))):
    name, _, p = item.partition("@")
    if name not in ("sadpp", "lspi", "sadpp-dual", "ludpp", "lulspi"):
      raise ValueError(f"unknown algorithm {name!r}: use sadpp, lspi, sadpp-dual, ludpp@P or lulspi@P")
    if (name in ("ludpp", "lulspi")) != bool(p):
      raise ValueError(f"{item!r}: P_NNS is given as ludpp@P / lulspi@P, and only for those")
    num = None
    if p:
      try:
        num = int(p)
      except ValueError:
        raise ValueError(f"P_NNS must be an integer, got {p!r} in {item!r}") from None
      check_positive_int("P_NNS", num)
    out.append(AlgoSpec(name, num))
  if not out:
    raise ValueError("no algorithm given")
  return out


def active_capacity(grid_size: int, samples: int, num_nearest: int, max_active: int) -> int:
  """Static active-set capacity: min(M, samples·P_NNS, max_active) (with "iteration" the
  set never holds more than samples·P distinct RBFs)."""
  return max(1, min(grid_size, samples * num_nearest, max_active))


def build_learner(algo: AlgoSpec, spec, grid, cfg: TrainConfig, max_active: int, **local_options) -> Learner:
  """The learner of `algo` on `grid`. Every check runs here, before anything is traced.

  ``local_options`` (``targets``, ``active_set``, ``solver``) go to `LUDPPConfig`;
  ``solver="auto"`` (the default) solves the active block in dual form when its capacity
  exceeds the buffer's (`dpp_jax.learners.ludpp`), in primal form otherwise.

  Raises:
    ValueError: P_NNS > M (LUDPPConfig), a primal grid over MAX_PRIMAL_RBFS.
  """
  if algo.local:
    if algo.num_nearest > grid.size:
      raise ValueError(f"P_NNS={algo.num_nearest} is out of range: allowed 1 <= P_NNS <= M = {grid.size} RBFs")
    make = ludpp if algo.name == "ludpp" else lulspi
    cap = active_capacity(grid.size, cfg.samples_per_iteration, algo.num_nearest, max_active)
    options = dict(local_options)
    if options.get("solver", "auto") == "auto":
      options["solver"] = "dual" if cap > cfg.buffer_capacity else "primal"
    return make(spec, grid=grid, num_nearest=algo.num_nearest, capacity=cap, **options)
  if algo.name == "sadpp-dual":
    return sadpp(spec, grid=grid, solver="dual", capacity=cfg.buffer_capacity)
  if grid.size > MAX_PRIMAL_RBFS:
    raise ValueError(f"{algo.name} (primal) on M = {grid.size} RBFs needs an M×M system per run: allowed "
                     f"M <= {MAX_PRIMAL_RBFS}; use sadpp-dual or ludpp@P")
  return (sadpp if algo.name == "sadpp" else lspi)(spec, grid=grid)


def with_random_init(learner: Learner, scale: float) -> Learner:
  """θ_0 ~ N(0, scale²) on every RBF (§3.3: "Initialized by RBFs with random weights").
  ``scale = 0`` returns the learner unchanged (θ_0 = 0)."""
  if scale == 0:
    return learner


  def init(key, hparams):
    state = learner.init(key, hparams)
    return state._replace(theta=scale * jax.random.normal(key, state.theta.shape, state.theta.dtype))

  return learner._replace(init=init)
