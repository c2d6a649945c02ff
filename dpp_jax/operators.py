"""Dynamic Policy Programming operators on one state's action preferences.

Conventions (as in rlax):

- Every operator acts on ONE state: `psi` is the vector [A] of action preferences
  Ψ(s, ·) of that state. Batches over states, samples, seeds or hyperparameters are
  the caller's `jax.vmap`.
- Time-indexed names make the DPP recursion readable from the signature: `psi_tm1`
  holds Ψ(s, ·) at the sampled state s, `a_tm1` the action taken there, `r_t` the
  reward and `discount_t` the discount γ of the transition, `psi_t` holds Ψ(s', ·)
  at the next state s'.
- `eta` (the inverse temperature η > 0 of thesis eq. 3.2) and `discount_t` are
  ArrayLike and may be traced: they are never used in Python control flow, so
  `jax.vmap` over η and a new η value under `jax.jit` do not retrace.
- Dtype-polymorphic: outputs have `psi`'s dtype (float32 or float64). Pass `eta` as a
  Python float or as an array of `psi`'s dtype (under strict dtype promotion a
  float32/float64 mix raises).
- Numerically stable: the maximum of Ψ is subtracted before exponentiating, so the
  operators stay finite for |η·Ψ| up to (and far beyond) 1e4 in float32 and reach the
  hard-max limits exactly. The subtracted maximum goes through `lax.stop_gradient`
  (exact, since the results do not depend on it), so gradients are the analytic ones,
  e.g. ∇_Ψ L_ηΨ = softmax(ηΨ).

The thesis's equation numbers are cited in each docstring.

Reference: Azar, Gómez & Kappen (2012), "Dynamic Policy Programming", JMLR 13,
3207-3245.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax import lax
from jax.typing import ArrayLike

Array = jax.Array


def _check_rank(x: Array, rank: int, name: str) -> None:
  if x.ndim != rank:
    raise ValueError(
        f"{name} must have rank {rank} (one state; vmap for batches), "
        f"got shape {x.shape}")


def _shifted(psi: ArrayLike, eta: ArrayLike) -> tuple[Array, Array, Array]:
  """Returns (psi, m, z) with m = max_a Ψ (gradient stopped) and z = η(Ψ − m) ≤ 0."""
  psi = jnp.asarray(psi)
  _check_rank(psi, 1, "psi")
  m = lax.stop_gradient(jnp.max(psi))
  return psi, m, eta * (psi - m)


def scaled_log_sum_exp(psi: ArrayLike, eta: ArrayLike) -> Array:
  """The log-sum-exp operator L_η of thesis eq. (3.14).

      L_η Ψ(s) = (1/η) log Σ_a exp(η Ψ(s, a))
               = m + (1/η) log Σ_a exp(η (Ψ(s, a) − m)),   m = max_a Ψ(s, a).

  It is the value of the KL-regularised Bellman equation (eqs. 3.5, 3.11) and lies in
  [max_a Ψ, max_a Ψ + log|A|/η]: it tends to max_a Ψ as η → ∞.

  Args:
    psi: [A] action preferences Ψ(s, ·) of one state.
    eta: scalar inverse temperature η > 0.

  Returns:
    Scalar L_η Ψ(s), of `psi`'s dtype.
  """
  psi, m, z = _shifted(psi, eta)
  return m + jnp.log(jnp.sum(jnp.exp(z))) / eta


def softmax_policy(psi: ArrayLike, eta: ArrayLike) -> Array:
  """The Boltzmann (soft-max) policy of thesis eqs. (3.12), (3.26) and (5.9).

      π(a | s) = exp(η Ψ(s, a)) / Σ_a' exp(η Ψ(s, a')).

  With η = η_explore this is the exploration policy of eqs. (3.26)/(5.9).

  Args:
    psi: [A] action preferences Ψ(s, ·) of one state.
    eta: scalar inverse temperature η > 0.

  Returns:
    [A] action probabilities (non-negative, summing to one).
  """
  _, _, z = _shifted(psi, eta)
  return jax.nn.softmax(z)


def boltzmann_softmax(psi: ArrayLike, eta: ArrayLike) -> Array:
  """The Boltzmann soft-max operator M_η of thesis eq. (3.15).

      M_η Ψ(s) = Σ_a π(a | s) Ψ(s, a),   π = softmax(η Ψ(s, ·)),

  the expected preference under the policy of eq. (3.12), computed as
  m + Σ_a π(a|s) (Ψ(s, a) − m) with m = max_a Ψ. It satisfies
  mean_a Ψ ≤ M_η Ψ ≤ max_a Ψ ≤ L_η Ψ and L_η Ψ − M_η Ψ = H(π)/η ≤ log|A|/η
  (eq. 3.16); it tends to max_a Ψ as η → ∞.

  Args:
    psi: [A] action preferences Ψ(s, ·) of one state.
    eta: scalar inverse temperature η > 0.

  Returns:
    Scalar M_η Ψ(s), of `psi`'s dtype.
  """
  psi, m, z = _shifted(psi, eta)
  return m + jnp.sum(jax.nn.softmax(z) * (psi - m))


def dpp_target(
    psi_tm1: ArrayLike,
    a_tm1: ArrayLike,
    r_t: ArrayLike,
    discount_t: ArrayLike,
    psi_t: ArrayLike,
    eta: ArrayLike,
) -> Array:
  """The sampled DPP operator OΨ(s, a) of thesis eq. (3.17) (Algorithm 3, line 10).

      OΨ(s, a) = Ψ(s, a) + r + γ M_η Ψ(s') − M_η Ψ(s)

  for one transition (s, a, r, s'). Its expectation over s' ~ P(s, a, ·) with
  E[r] = R(s, a) is the exact DPP recursion Ψ_{k+1} = OΨ_k of eq. (3.17)
  (see `dpp_jax.tabular.dpp_step`). A terminal transition is `discount_t = 0`.

  Args:
    psi_tm1: [A] preferences Ψ(s, ·) at the sampled state s.
    a_tm1: scalar int, the action a taken at s.
    r_t: scalar reward R(s, a, s') of the transition.
    discount_t: scalar discount γ of the transition.
    psi_t: [A] preferences Ψ(s', ·) at the next state s'.
    eta: scalar inverse temperature η > 0.

  Returns:
    Scalar regression target OΨ(s, a), of `psi_tm1`'s dtype.
  """
  psi_tm1 = jnp.asarray(psi_tm1)
  psi_t = jnp.asarray(psi_t)
  _check_rank(psi_tm1, 1, "psi_tm1")
  _check_rank(psi_t, 1, "psi_t")
  _check_rank(jnp.asarray(a_tm1), 0, "a_tm1")
  return (psi_tm1[a_tm1] + r_t + discount_t * boltzmann_softmax(psi_t, eta)
          - boltzmann_softmax(psi_tm1, eta))


def greedy_action(psi: ArrayLike) -> Array:
  """The greedy action argmax_a Ψ(s, a) (thesis §2.2, π(s) = argmax_a π(a|s)).

  Ties go to the lowest index.

  Args:
    psi: [A] action preferences (or action values) of one state.

  Returns:
    Scalar int index of the greedy action.
  """
  psi = jnp.asarray(psi)
  _check_rank(psi, 1, "psi")
  return jnp.argmax(psi)


def bellman_error(
    v_new_tm1: ArrayLike,
    r_t: ArrayLike,
    discount_t: ArrayLike,
    v_old_t: ArrayLike,
) -> Array:
  """The Bellman error of one sample (s, a, s'), thesis eq. (5.10).

      BN(V_{k+1}(s)) = | V_{k+1}(s) − (R(s, a, s') + γ V_k(s')) |

  (the thesis writes ‖·‖_2 of a scalar).

  Args:
    v_new_tm1: scalar V_{k+1}(s) of the new iterate at s.
    r_t: scalar reward R(s, a, s').
    discount_t: scalar discount γ.
    v_old_t: scalar V_k(s') of the previous iterate at s'.

  Returns:
    Scalar non-negative Bellman error.
  """
  return jnp.abs(v_new_tm1 - (r_t + discount_t * v_old_t))


def dpp_preference_bounds(
    iteration: ArrayLike,
    reward_bound: ArrayLike,
    discount: ArrayLike,
    eta: ArrayLike,
    num_actions: int,
) -> tuple[Array, Array]:
  """The range [lower, upper] that exact DPP's iterate Ψ_k (eq. 3.17, from Ψ_0 = 0) stays in.

  With |r| ≤ R, h = log|A|/η and M_η Ψ ∈ [max_a Ψ − h, max_a Ψ] (`boltzmann_softmax`):
    - max_a Ψ_{k+1}(s, ·) ≤ h + R + γ·sup max Ψ_k, so every preference is ≤ B = (R + h)/(1 − γ);
    - max_a Ψ_{k+1}(s, ·) ≥ −R + γ(inf max Ψ_k − h), so every state's best preference and
      M_ηΨ_k are ≥ −B − h;
    - hence Ψ_{k+1}(s, a) ≥ Ψ_k(s, a) − c with c = (1 + γ)B + R + γh: the preferences of
      suboptimal actions fall at most linearly in k (Ψ_k ≈ k·(Q* − V*) for them; Azar et al.
      2012, the action gaps of `dpp_jax.tabular.dpp`).
  So Ψ_k ∈ [−k·c, B]. Each step of the derivation holds sample by sample, so the sampled
  targets OΨ_k of an iterate inside this range lie in [−(k + 1)·c, B] too. An approximate
  iterate far outside it has diverged (`dpp_jax.train.target_divergence`).

  Args:
    iteration: k (may be traced).
    reward_bound: R ≥ sup |r|.
    discount: γ in [0, 1).
    eta: η > 0.
    num_actions: |A|.

  Returns:
    (lower, upper) = (−k·c, B).
  """
  h = math.log(num_actions) / jnp.asarray(eta)
  upper = (reward_bound + h) / (1 - discount)
  step = (1 + discount) * upper + reward_bound + discount * h
  return -jnp.asarray(iteration).astype(step.dtype) * step, upper
