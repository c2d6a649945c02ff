"""Interaction Primitives and their environment-adaptive extension (thesis eqs. A.5–A.14).

Conventions:
  - θ stacks the DMP parameters of every DoF, human DoFs and robot DoFs alike, in the order
    of A.6: θ = [w_1, g_1, …, w_N, g_N] ([N(M+1)]); an EaIP appends the environmental
    parameters, θ = [w_1, g_1, …, w_N, g_N, e] ([N(M+1)+E]).
  - The prior (A.7–A.8) is stored factored, Σ_θ = D Dᵀ with D = [θ^[j] − μ_θ]_j / √S
    ([P, S], `ParamGaussian.dev`); with S demonstrations Σ_θ has rank ≤ S − 1 < P and is
    never formed. θ = μ_θ + D z with z ~ N(0, I_S) is the same Gaussian, so sampling is
    exact for a singular covariance and conditioning is an S × S problem.
  - Observations (A.10–A.12) are rows of a linear model F = Ωθ + ε, ε_k ~ N(0, 1/p_k), given
    with their precisions p_k ≥ 0: a row with p_k = 0 is unobserved, exactly as if removed
    from Ω. So the robot's rows of A.12 (zero in the thesis) and the samples after t* are
    rows of precision 0, and one Ω of fixed size serves every query (one compiled program).
  - Where e enters (the appendix does not write it; this is the reading implemented): e is a
    block of θ, jointly Gaussian with the DMP parameters under A.8 (its mean and its
    covariance with w and g estimated from the same S demonstrations), and it is observed
    at prediction time through identity rows of Ω, F_e = e + ε_e with variance
    ``env_noise_var``. Conditioning on e therefore regresses the DMP parameters on the
    environment inside the span of the demonstrations (the robot's goal and shape scale
    with e, also for an e outside the training values: objects D and E of Fig. A-3).
  - A.13 as printed has typos; implemented is the standard Gaussian conditioning
      [F; θ] ~ N([Ωμ_θ; μ_θ], [[A, ΩΣ_θ], [Σ_θΩᵀ, Σ_θ]]),  A = σ²I + ΩΣ_θΩᵀ,
    (the thesis writes ΩΣΩ for ΩΣΩᵀ, Ωθ for Ωμ_θ in the mean, and calls p(θ|Y*) the
    likelihood p(Y*|θ)), whose conditional is A.14. `condition` evaluates A.14 through the
    push-through identity Σ_θΩᵀA⁻¹ = D(I + DᵀΩᵀRΩD)⁻¹DᵀΩᵀR (R = diag p): the posterior is
    θ = μ + D z, z ~ N(Λ⁻¹DᵀΩᵀR(F − Ωμ_θ), Λ⁻¹), Λ = I_S + DᵀΩᵀRΩD ⪰ I_S, well posed for
    any rank of Σ_θ and any number of observed rows (its eigenvalues are ≥ 1). Λ is
    factored by a QR of [R^½ΩD; I_S] (Householder), so float32 copes with precisions whose
    Λ would be too ill-conditioned for a Cholesky factorisation.
  - Phase estimation (A.5) aligns the observed DoFs of the query with the same DoFs of a
    reference movement: by default the mean of the training demonstrations.
  - The observed human part is resampled (linear interpolation) from its n samples onto the
    t* + 1 reference frames 0..t* the DTW matched ("resampled from the observed movement"),
    and its forcing function (A.11) uses the reference's dt; at least 3 frames are kept.
  - Functions on one query; `dpp_jax.eaip.api` vmaps and validates.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np

from dpp_jax.eaip import dmp, dtw
from dpp_jax.eaip.dmp import DMPConfig

_HI = jax.lax.Precision.HIGHEST


class ParamGaussian(NamedTuple):
  """N(mean, dev devᵀ): mean [P], dev [P, S] (A.7–A.8 and A.14 alike)."""

  mean: jax.Array
  dev: jax.Array


def fit_gaussian(thetas: jax.Array) -> ParamGaussian:
  """A.7–A.8: μ = Σ_j θ^[j]/S and Σ = Σ_j (θ^[j] − μ)(θ^[j] − μ)ᵀ/S from thetas [S, P], factored."""
  s = thetas.shape[0]
  mean = jnp.mean(thetas, axis=0)
  return ParamGaussian(mean, (thetas - mean[None]).T / jnp.sqrt(jnp.asarray(s, thetas.dtype)))


def covariance(g: ParamGaussian) -> jax.Array:
  """Σ = dev devᵀ, [P, P]."""
  return jnp.matmul(g.dev, g.dev.T, precision=_HI)


def sample(g: ParamGaussian, key: jax.Array, n: int) -> jax.Array:
  """n draws θ = mean + dev z, z ~ N(0, I_S): exact for a rank-deficient Σ. → [n, P]."""
  z = jax.random.normal(key, (n, g.dev.shape[1]), g.dev.dtype)
  return g.mean[None] + jnp.matmul(z, g.dev.T, precision=_HI)


def householder_r(m: jax.Array, n_cols: int) -> jax.Array:
  """Triangularise the first ``n_cols`` columns of m [K, C] by Householder reflections: Qᵀm.

  Returns Qᵀm [K, C]: its leading [n_cols, n_cols] block is R (upper triangular) of m's
  first n_cols columns, the rest of its first n_cols rows is Qᵀ applied to the other
  columns. Pure XLA (a `lax.fori_loop` over columns) on purpose: jaxlib's CPU LAPACK calls
  (OpenBLAS, pinned to one thread by `dpp_jax.xla_flags`) were seen to hang inside
  vmapped programs here.
  """
  rows = jnp.arange(m.shape[0])

  def reflect(j, a):
    x = jnp.where(rows >= j, a[:, j], jnp.zeros_like(a[:, j]))
    norm = jnp.sqrt(jnp.sum(x * x))
    sign = jnp.where(x[j] >= 0, 1.0, -1.0).astype(a.dtype)
    v = x.at[j].add(sign * norm)
    v = v / jnp.sqrt(jnp.sum(v * v))
    return a - 2.0 * jnp.outer(v, jnp.matmul(v, a, precision=_HI))

  return jax.lax.fori_loop(0, n_cols, reflect, m)


def solve_lower(l: jax.Array, b: jax.Array) -> jax.Array:
  """x with l x = b by forward substitution; l [S, S] lower, b [S] or [S, R]."""
  def row(i, x):
    xi = (b[i] - jnp.matmul(l[i], x, precision=_HI)) / l[i, i]
    return x.at[i].set(xi)

  return jax.lax.fori_loop(0, l.shape[0], row, jnp.zeros_like(b))


def solve_upper(u: jax.Array, b: jax.Array) -> jax.Array:
  """x with u x = b by back substitution; u [S, S] upper, b [S] or [S, R]."""
  n = u.shape[0]

  def row(k, x):
    i = n - 1 - k
    xi = (b[i] - jnp.matmul(u[i], x, precision=_HI)) / u[i, i]
    return x.at[i].set(xi)

  return jax.lax.fori_loop(0, n, row, jnp.zeros_like(b))


def condition(g: ParamGaussian, omega: jax.Array, f_obs: jax.Array, precision: jax.Array) -> ParamGaussian:
  """Posterior p(θ | F) of A.14 for F = Ωθ + ε, ε ~ N(0, diag(1/precision)).

  omega [K, P], f_obs [K], precision [K] (≥ 0; 0 marks an unobserved row). Evaluated in the
  S-dimensional coordinates z of θ = μ + Dz (module notes): with B = R^½ΩD and
  r = R^½(F − Ωμ), z̄ = argmin ‖Bz − r‖² + ‖z‖² = Λ⁻¹Bᵀr, Λ = I + BᵀB = 𝐑ᵀ𝐑 from a QR of
  [B; I] (never forming Λ, whose condition number is the square of 𝐑's), and the
  posterior factor is D𝐑⁻¹ (D Λ⁻¹ Dᵀ = (D𝐑⁻¹)(D𝐑⁻¹)ᵀ).
  """
  s = g.dev.shape[1]
  sqrt_p = jnp.sqrt(precision)
  b = sqrt_p[:, None] * jnp.matmul(omega, g.dev, precision=_HI)  # [K, S]
  resid = sqrt_p * (f_obs - jnp.matmul(omega, g.mean, precision=_HI))
  stacked = jnp.concatenate([
    jnp.concatenate([b, resid[:, None]], axis=1),
    jnp.concatenate([jnp.eye(s, dtype=b.dtype), jnp.zeros((s, 1), b.dtype)], axis=1)])
  qtm = householder_r(stacked, s)
  r = jnp.triu(qtm[:s, :s])
  z = solve_upper(r, qtm[:s, s])
  dev = solve_lower(r.T, g.dev.T).T  # D𝐑⁻¹
  return ParamGaussian(g.mean + jnp.matmul(g.dev, z, precision=_HI), dev)


def observation_matrix(n_steps: int, n_dofs: int, n_env: int, config: DMPConfig, dtype=jnp.float32) -> jax.Array:
  """Ω of A.12 over all rows: block-diagonal Φ̃ = [Φ, α_yβ_y] per DoF, then I_E for e.

  Rows are DoF-major (row d·T + t is DoF d at frame t), then the E environment rows.
  → [N·T + E, N(M+1) + E].
  """
  phi = dmp.design_matrix(n_steps, config, dtype)
  phi_t = jnp.concatenate([phi, jnp.full((n_steps, 1), config.alpha_y * config.beta_y, dtype)], axis=1)
  blocks = [phi_t] * n_dofs + [jnp.eye(n_env, dtype=dtype)]
  return jsl.block_diag(*blocks)


def observed_forcing(y: jax.Array, length: jax.Array, t_star: jax.Array, n_steps: int,
                     config: DMPConfig) -> tuple[jax.Array, jax.Array]:
  """A.11's f*(x_t) = ÿ*/τ² − α_y(−β_y y* − ẏ*/τ) of one observed DoF, on the reference grid.

  y [Tq] (first ``length`` samples real) is resampled onto frames 0..t* (at least 3);
  returns (f* [n_steps], valid [n_steps] bool, True on those frames).
  """
  m = jnp.maximum(t_star + 1, 3)
  t = jnp.arange(n_steps, dtype=y.dtype)
  src = jnp.clip(t * (length - 1).astype(y.dtype) / (m - 1).astype(y.dtype), 0.0, (length - 1).astype(y.dtype))
  lo = jnp.floor(src).astype(jnp.int32)
  hi = jnp.minimum(lo + 1, length - 1)
  frac = src - lo.astype(y.dtype)
  y_res = (1.0 - frac) * y[lo] + frac * y[hi]
  yd = dmp.finite_differences(y_res, m, config.dt)
  ydd = dmp.finite_differences(yd, m, config.dt)
  f = ydd / config.tau**2 - config.alpha_y * (-config.beta_y * y_res - yd / config.tau)
  valid = jnp.arange(n_steps) < m
  return jnp.where(valid, f, jnp.zeros_like(f)), valid


class Prediction(NamedTuple):
  """A prediction for one query: posterior over θ (A.14), t* and x* (A.5)."""

  posterior: ParamGaussian
  t_star: jax.Array
  x_star: jax.Array


def predict_one(prior: ParamGaussian, reference: jax.Array, query: jax.Array, length: jax.Array,
                env: jax.Array, noise_var: jax.Array, env_noise_var: jax.Array,
                observed: tuple[int, ...], config: DMPConfig) -> Prediction:
  """Phase (A.5) then posterior (A.14) for one partial observation.

  prior over [N(M+1)+E]; reference [T, N]; query [Tq, len(observed)], the observed DoFs
  (static indices ``observed`` into the N DoFs; the others are the robot's); env [E]
  (E = 0 for plain IPs); noise_var σ² of A.10; env_noise_var the variance of e's rows.
  """
  n_steps, n_dofs = reference.shape
  n_env = env.shape[0]
  obs_idx = np.asarray(observed, dtype=np.int32)
  t_star, _ = dtw.open_end_dtw(query, reference[:, obs_idx], length)
  f, valid = jax.vmap(observed_forcing, in_axes=(1, None, None, None, None))(query, length, t_star, n_steps, config)
  # The robot's rows of A.12 have precision 0 for every query: drop them statically.
  rows = np.concatenate([np.arange(d * n_steps, (d + 1) * n_steps) for d in observed]
                        + [n_dofs * n_steps + np.arange(n_env)])
  omega = observation_matrix(n_steps, n_dofs, n_env, config, f.dtype)[rows]
  f_obs = jnp.concatenate([f.reshape(-1), env])
  precision = jnp.concatenate([(valid.astype(f.dtype) / noise_var).reshape(-1),
                               jnp.full((n_env,), 1.0, f.dtype) / env_noise_var])
  post = condition(prior, omega, f_obs, precision)
  return Prediction(post, t_star, dmp.phase(t_star, config))


def trajectory(theta: jax.Array, y0: jax.Array, n_steps: int, n_dofs: int, config: DMPConfig) -> jax.Array:
  """Roll out every DoF of θ ([N(M+1)(+E)]) from rest at y0 [N] and phase 1: → [n_steps, N]."""
  blocks = theta[: n_dofs * (config.n_basis + 1)].reshape(n_dofs, config.n_basis + 1)
  one = jnp.ones((), theta.dtype)
  ys = jax.vmap(dmp.rollout, in_axes=(0, 0, None, None, None, None))(blocks, y0, 0.0 * one, one, n_steps, config)
  return ys.T
