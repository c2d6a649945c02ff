"""Dynamic Movement Primitives for one degree of freedom (thesis eqs. A.1–A.4).

Conventions:
  - Time is sampled on a uniform grid t_k = k·dt, k = 0..T−1. The canonical system
    ẋ = −α_x τ x with x(0) = 1 gives the exact phase x_k = exp(−α_x τ k dt) (`phase`);
    A.5's exp(−α_x (t*/T) τ) is the same with t*/T read as t*·dt, and `dmp_config(T)`
    picks dt = 1/(T−1) so a T-sample demonstration spans unit time and ends at phase
    exp(−α_x τ).
  - The forcing term of A.2 is f(x) = x Σ_i ψ_i(x) w_i / Σ_j ψ_j(x) = φ(x)ᵀw with
    ψ_i(x) = exp(−h_i (x − c_i)²). It carries no (g − y_0) scaling: the appendix writes
    none. Centres default to the phases of M equally spaced times on [0, 1/τ], widths to
    h_i = −ln(overlap)/(c_{i+1} − c_i)² (the last repeats the one before), so neighbouring
    bases cross at ``overlap`` — the choice of the `movement-primitives` package.
  - A DMP's parameters for one DoF are θ_d = [w (M), g] ([M+1]), the block of A.6's θ.
  - The appendix leaves α_y, β_y, α_x, τ, M, centres, widths and dt open; `DMPConfig`
    holds them (static, hashable) with the defaults of `movement-primitives`:
    α_y = 25, β_y = α_y/4 (critical damping), α_x = ln 100 (phase 0.01 at t = 1/τ).
  - Functions take ONE trajectory of ONE DoF ([T]); callers vmap over DoFs and demos.
  - Finite differences (`finite_differences`) are NumPy's ``np.gradient`` (central inside,
    one-sided at both ends) on the first ``length`` samples, so they also apply to a
    padded, partially observed trajectory. Fitting (A.3) treats the demonstration as ending
    at rest (ẏ_T = ÿ_T = 0): the goal is the last sample and an equilibrium of A.1.
  - Integration (`rollout`) is semi-implicit Euler with step dt: the phase advances
    exactly, then ẏ ← ẏ + dt·ÿ(y, ẏ, x_{k+1}), y ← y + dt·ẏ (the order of
    `movement_primitives.dmp.dmp_step_euler`), from any phase x_0 and state (y_0, ẏ_0).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

_HI = jax.lax.Precision.HIGHEST


class DMPConfig(NamedTuple):
  """Static DMP constants (hashable: pass as a static argument).

  Fields:
    n_basis: M, the number of Gaussian bases of A.2.
    alpha_y, beta_y: the transformation system's gains of A.1.
    alpha_x: the canonical system's decay ẋ = −α_x τ x.
    tau: τ, the time constant (1/τ is the movement's duration in time units).
    dt: the sampling step of trajectories and of the integration.
    overlap: value at which neighbouring default bases cross (used when ``widths`` is None).
    centers, widths: optional explicit basis centres c_i and widths h_i (tuples of length M).
  """

  n_basis: int = 25
  alpha_y: float = 25.0
  beta_y: float = 6.25
  alpha_x: float = math.log(100.0)
  tau: float = 1.0
  dt: float = 1.0 / 499.0
  overlap: float = 0.5
  centers: tuple[float, ...] | None = None
  widths: tuple[float, ...] | None = None


def dmp_config(n_steps: int, **kwargs) -> DMPConfig:
  """A `DMPConfig` whose dt = 1/(τ (n_steps − 1)): a demonstration of ``n_steps`` samples spans 1/τ."""
  tau = float(kwargs.get("tau", 1.0))
  return DMPConfig(dt=1.0 / (tau * (n_steps - 1)), **kwargs)


def validate_config(config: DMPConfig) -> None:
  """ValueError naming the first non-positive or inconsistent constant of ``config``."""
  if not isinstance(config, DMPConfig):
    raise ValueError(f"config must be a DMPConfig, got {type(config).__name__}")
  if int(config.n_basis) != config.n_basis or config.n_basis < 2:
    raise ValueError(f"config.n_basis must be an integer >= 2, got {config.n_basis!r}")
  for name in ("alpha_y", "beta_y", "alpha_x", "tau", "dt"):
    value = getattr(config, name)
    if not (np.isfinite(value) and value > 0):
      raise ValueError(f"config.{name} must be a finite positive number, got {value!r}")
  if not 0.0 < config.overlap < 1.0:
    raise ValueError(f"config.overlap must lie in (0, 1), got {config.overlap!r}")
  for name in ("centers", "widths"):
    value = getattr(config, name)
    if value is not None:
      arr = np.asarray(value, dtype=np.float64)
      if arr.shape != (config.n_basis,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"config.{name} must hold n_basis={config.n_basis} finite numbers, got {value!r}")
      if name == "widths" and np.any(arr <= 0):
        raise ValueError(f"config.widths must be positive, got {value!r}")


def basis_centers_widths(config: DMPConfig) -> tuple[np.ndarray, np.ndarray]:
  """Centres c_i and widths h_i of A.2's bases, NumPy float64 [M] each (static)."""
  m = config.n_basis
  default_c = np.exp(-config.alpha_x * np.linspace(0.0, 1.0, m))
  c = default_c if config.centers is None else np.asarray(config.centers, np.float64)
  if config.widths is not None:
    return c, np.asarray(config.widths, np.float64)
  h = -math.log(config.overlap) / np.diff(c) ** 2
  return c, np.append(h, h[-1])


def phase(step: jax.Array, config: DMPConfig) -> jax.Array:
  """Phase x = exp(−α_x τ step·dt) of the canonical system at (fractional) ``step``, any shape (A.5)."""
  step = jnp.asarray(step)
  dtype = step.dtype if jnp.issubdtype(step.dtype, jnp.floating) else jnp.float32
  return jnp.exp(-config.alpha_x * config.tau * config.dt * step.astype(dtype))


def basis(x: jax.Array, config: DMPConfig) -> jax.Array:
  """φ(x) of A.2: x ψ_i(x)/Σ_j ψ_j(x). x scalar → [M]."""
  c, h = basis_centers_widths(config)
  c, h = jnp.asarray(c, x.dtype), jnp.asarray(h, x.dtype)
  # Softmax of the log-activations: the normalisation of A.2 without 0/0 far from all centres.
  return x * jax.nn.softmax(-h * (x - c) ** 2)


def design_matrix(n_steps: int, config: DMPConfig, dtype=jnp.float32) -> jax.Array:
  """Φ = [φ(x_0), …, φ(x_{T−1})]ᵀ of A.4 on the sampling grid, [T, M]."""
  x = phase(jnp.arange(n_steps, dtype=dtype), config)
  return jax.vmap(basis, in_axes=(0, None))(x, config)


def forcing(theta: jax.Array, x: jax.Array, config: DMPConfig) -> jax.Array:
  """f(x) = φ(x)ᵀw of A.2 for θ_d = [w, g] ([M+1]) at scalar phase x."""
  return jnp.dot(basis(x, config), theta[:-1], precision=_HI)


def finite_differences(y: jax.Array, length: jax.Array, dt: float) -> jax.Array:
  """np.gradient of y[:length] with spacing dt (central inside, one-sided at the ends), [T] → [T].

  Entries at and beyond ``length`` are 0. ``length`` may be traced (≥ 2).
  """
  t = jnp.arange(y.shape[0])
  nxt, prv = jnp.roll(y, -1), jnp.roll(y, 1)
  central = (nxt - prv) / (2.0 * dt)
  first = (y[1] - y[0]) / dt
  last_i = length - 1
  last = (y[last_i] - y[last_i - 1]) / dt
  out = jnp.where(t == 0, first, jnp.where(t == last_i, last, central))
  return jnp.where(t < length, out, jnp.zeros_like(out))


def forcing_targets(y: jax.Array, config: DMPConfig) -> tuple[jax.Array, jax.Array]:
  """A.3's target f(x_t) = ÿ/τ² − α_y(β_y(g − y) − ẏ/τ) along a demonstration y [T], and g = y_{T−1}.

  ẏ, ÿ are finite differences with the last sample at rest (see module notes). Returns ([T], scalar).
  """
  n = y.shape[0]
  t = jnp.arange(n)
  yd = finite_differences(y, jnp.asarray(n), config.dt)
  yd = jnp.where(t == n - 1, jnp.zeros_like(yd), yd)
  ydd = finite_differences(yd, jnp.asarray(n), config.dt)
  ydd = jnp.where(t == n - 1, jnp.zeros_like(ydd), ydd)
  g = y[-1]
  tau = config.tau
  f = ydd / tau**2 - config.alpha_y * (config.beta_y * (g - y) - yd / tau)
  return f, g


def fit_weights(y: jax.Array, config: DMPConfig) -> jax.Array:
  """θ_d = [w, g] ([M+1]) of one demonstrated DoF y [T]: A.4's least squares w = (ΦᵀΦ)⁻¹Φᵀf.

  Solved by `jnp.linalg.lstsq` (the minimum-norm solution, equal to A.4 when Φ has full
  column rank), so bases no sample reaches do not make the system singular.
  """
  f, g = forcing_targets(y, config)
  phi = design_matrix(y.shape[0], config, y.dtype)
  w = jnp.linalg.lstsq(phi, f)[0]
  return jnp.concatenate([w, g[None]])


def rollout(theta: jax.Array, y0: jax.Array, yd0: jax.Array, x0: jax.Array, n_steps: int,
            config: DMPConfig) -> jax.Array:
  """Integrate A.1 for one DoF from state (y0, ẏ0) at phase x0: ``n_steps`` samples [n_steps], the first y0.

  θ_d = [w, g] ([M+1]). A `lax.scan` of semi-implicit Euler steps (module notes).
  """
  g = theta[-1]
  decay = jnp.exp(jnp.asarray(-config.alpha_x * config.tau * config.dt, theta.dtype))
  tau = config.tau

  def step(carry, _):
    y, yd, x = carry
    x = x * decay
    ydd = (config.alpha_y * (config.beta_y * (g - y) - yd / tau) + forcing(theta, x, config)) * tau**2
    yd = yd + config.dt * ydd
    y = y + config.dt * yd
    return (y, yd, x), y

  carry = (jnp.asarray(y0, theta.dtype), jnp.asarray(yd0, theta.dtype), jnp.asarray(x0, theta.dtype))
  _, ys = jax.lax.scan(step, carry, None, length=n_steps - 1)
  return jnp.concatenate([carry[0][None], ys])
