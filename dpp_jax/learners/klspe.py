"""Kernel-based Least-Squares Policy Evaluation, KLSPE (Jung & Polani 2007; thesis [92]).

The ("greedy", "iterative") cell of the kernel learners' 2×2 (Table 5.1: no KL term,
iterative update); it shares everything but the target and the update with KDPP
(`dpp_jax.learners.kernel`). One iteration:
  1. grows the same ALD dictionary (eq. 5.8) from the new samples;
  2. forms the one-step targets y_n = r_n + γ max_a Q_k(s'_n, a) over all reused samples
     (LSPE(0) of the greedy policy of the previous iterate) and their prior b;
  3. takes the damped step of §5.2.1, θ_new = θ_old + β·A⁻¹B with A = ΦᵀΦ + σ²N·P and
     B = Φᵀ(y − b − Φα_k) − σ²N·Pα_k, i.e.
       α_{k+1} = α_k + β(α* − α_k),  α* = (ΦᵀΦ + σ²N·P)⁻¹Φᵀ(y − b),
       b_{k+1} = b_k + β(b − b_k),
     P = I or K_DD (`KernelConfig.ridge`), β = `HParams.beta` ∈ (0, 1]. With β = 1 it is
     fitted Q-iteration: a ridge fit to the TD targets.
The learner's preferences are Q; exploration is softmax(η_explore·Q) (eq. 5.9) as for KDPP.
"""

from __future__ import annotations

from dpp_jax.env import EnvSpec
from dpp_jax.learners.base import Learner
from dpp_jax.learners.kernel import KernelConfig, kernel_learner, make_config


def klspe(spec: EnvSpec, config: KernelConfig | None = None, **overrides) -> Learner:
  """Builds the KLSPE learner for an environment spec.

  Args:
    spec: the environment's static spec (action table, observation scale).
    config: static configuration; keyword overrides build one (``klspe(spec, capacity=512)``; how the fit
      is computed: ``execution=KernelExecution(...)``, `dpp_jax.learners.kernel_exec`).

  Returns:
    A `Learner` named ``"klspe"`` whose state is a `KernelState` (α and b of Q). It reads
    γ, σ, TOL, β and the bandwidths from the hyperparameters (η is unused).
  """
  return kernel_learner(spec, make_config(config, overrides), target="greedy", update="iterative", name="klspe")
