"""Kernel Dynamic Policy Programming (thesis §5.1, Algorithm 6).

KDPP is the ("dpp", "one_shot") cell of the kernel learners' 2×2 (Table 5.1: KL term,
one-shot update); the core it shares with KLSPI and KLSPE is `dpp_jax.learners.kernel`,
whose module docstring has the equations. In short: Ψ is represented on a fixed-capacity
kernel dictionary D (online ALD selection, eq. 5.8) as Ψ(x) = Σ_c α_c k(x, x_c) + b, and
one iteration (`fit`), given the sample-reuse buffer and the iteration's new samples:
  1. grows D with the new samples (x* = [s*, a*]) whose ALD score δ* exceeds TOL; new
     entries start with α = 0 (§5.1.4), so Ψ_k is unchanged by the growth;
  2. forms the targets over all reused samples, y_n = OΨ_k(s_n, a_n) (eq. 3.17, Alg. 4
     line 12);
  3. refits α_{k+1} one-shot by ridge (Alg. 4 lines 13–15 with the dictionary's kernel
     functions as the basis, eqs. 5.3–5.7); see `KernelConfig.ridge` for the two forms.

Algorithm 6's pseudocode is not in the thesis text; what is written (§5.1.3–5.1.4) fixes
the dictionary growth and the exploration, and "SADPP with kernel function
approximation" fixes the rest. The choices it leaves open are options here and are
discussed in docs/reference/algorithms.md.

`KDPPConfig` and `KDPPState` are the shared `KernelConfig` and `KernelState` (KLSPI and
KLSPE use the same ones), kept under these names for existing code.
"""

from __future__ import annotations

from dpp_jax.env import EnvSpec
from dpp_jax.learners.base import Learner
from dpp_jax.learners.kernel import KernelConfig, KernelState, kernel_learner, make_config

KDPPConfig = KernelConfig
KDPPState = KernelState


def kdpp(spec: EnvSpec, config: KernelConfig | None = None, **overrides) -> Learner:
  """Builds the KDPP learner for an environment spec.

  Args:
    spec: the environment's static spec (action table, observation scale).
    config: static configuration; keyword overrides build one (``kdpp(spec, capacity=512)``; how the fit
      is computed: ``execution=KernelExecution(...)``, `dpp_jax.learners.kernel_exec`).

  Returns:
    A `Learner` named ``"kdpp"`` whose state is a `KDPPState`. It reads η, γ, σ, TOL and
    the bandwidths from the hyperparameters (β is unused: the update is one-shot).
  """
  return kernel_learner(spec, make_config(config, overrides), target="dpp", update="one_shot", name="kdpp")
