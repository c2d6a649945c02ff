"""Learners (one module per algorithm) and a name registry for the CLI.

The kernel learners share one core (`kernel.py`); Table 5.1's 2×2 is its two static
switches: KL term (`target="dpp"` vs `"greedy"`) × update (`"one_shot"` vs `"iterative"`).
"""

from dpp_jax.learners.base import Learner
from dpp_jax.learners.deep import DeepConfig, DeepState, deep_dpp, deep_fqi
from dpp_jax.learners.kdpp import KDPPConfig, KDPPState, kdpp
from dpp_jax.learners.kernel import KernelConfig, KernelState, kernel_learner
from dpp_jax.learners.kernel_exec import KernelExecution
from dpp_jax.learners.klspe import klspe
from dpp_jax.learners.klspi import klspi
from dpp_jax.learners.linear import DualState, LinearConfig, PrimalState, linear_learner, lspe, lspi, sadpp
from dpp_jax.learners.ludpp import LUDPPConfig, LUDPPState, local_learner, ludpp, lulspi

LEARNERS = {
  "kdpp": kdpp, "klspi": klspi, "klspe": klspe,  # kernel dictionary (chapter 5)
  "sadpp": sadpp, "lspi": lspi, "lspe": lspe,  # RBF grid, global update (chapter 3)
  "ludpp": ludpp, "lulspi": lulspi,  # RBF grid, local update (chapter 4)
  "deep_dpp": deep_dpp, "deep_fqi": deep_fqi,  # MLP trained with optax (learners/deep.py)
}
KERNEL_ALGOS = ("kdpp", "klspi", "klspe")
GRID_ALGOS = ("sadpp", "lspi", "lspe", "ludpp", "lulspi")


def make_learner(name: str, spec, **config):
  if name not in LEARNERS:
    raise ValueError(f"unknown algo {name!r}; available: {', '.join(LEARNERS)}")
  return LEARNERS[name](spec, **config)


__all__ = [
  "DeepConfig", "DeepState", "DualState", "GRID_ALGOS", "KDPPConfig", "KDPPState", "KERNEL_ALGOS", "KernelConfig", "KernelExecution", "KernelState", "LEARNERS",
  "LUDPPConfig", "LUDPPState", "Learner", "LinearConfig", "PrimalState", "deep_dpp", "deep_fqi", "kdpp", "kernel_learner", "klspe", "klspi",
  "linear_learner", "local_learner", "lspe", "lspi", "ludpp", "lulspi", "make_learner", "sadpp",
]
