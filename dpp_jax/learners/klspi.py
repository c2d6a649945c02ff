"""Kernel-based Least-Squares Policy Iteration, KLSPI (Xu, Hu & Lu 2007; thesis [90, 91]).

The ("greedy", "one_shot") cell of the kernel learners' 2×2 (Table 5.1: no KL term,
one-shot update); it shares everything but the target and the solve with KDPP
(`dpp_jax.learners.kernel`). One iteration:
  1. grows the same ALD dictionary (eq. 5.8) from the new samples;
  2. evaluates the greedy policy π_k(s) = argmax_a Q_k(s, a) of the previous iterate by
     LSTD-Q on the dictionary's kernel features over all reused samples:
       α_{k+1} = (Φᵀ(Φ − γΦ'_π) + σ²N·P)⁻¹ Φᵀ(r − (1 − γ)·b),
     Φ'_π the features of (s'_n, π_k(s'_n)), P = I (``ridge="feature"``, Alg. 4's σ²N·I)
     or K_DD (``"sor"``), b the prior (`KernelConfig.prior`, a statistic of the one-step
     targets r + γ max_a Q_k(s', a)), Q_{k+1}(x) = b + φ(x)ᵀα_{k+1}.
The learner's preferences are Q; the training loop explores with softmax(η_explore·Q)
(eq. 5.9) like KDPP's. The thesis gives no pseudocode for KLSPI: the off-policy
evaluation of the greedy policy and the prior are choices (kernel module docstring).
"""

from __future__ import annotations

from dpp_jax.env import EnvSpec
from dpp_jax.learners.base import Learner
from dpp_jax.learners.kernel import KernelConfig, kernel_learner, make_config


def klspi(spec: EnvSpec, config: KernelConfig | None = None, **overrides) -> Learner:
  """Builds the KLSPI learner for an environment spec.

  Args:
    spec: the environment's static spec (action table, observation scale).
    config: static configuration; keyword overrides build one (``klspi(spec, capacity=512)``; how the fit
      is computed: ``execution=KernelExecution(...)``, `dpp_jax.learners.kernel_exec`).

  Returns:
    A `Learner` named ``"klspi"`` whose state is a `KernelState` (α and b of Q). It reads
    γ, σ, TOL and the bandwidths from the hyperparameters (η and β are unused).
  """
  return kernel_learner(spec, make_config(config, overrides), target="greedy", update="one_shot", name="klspi")
