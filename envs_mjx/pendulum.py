"""Pendulum swing-up (thesis §3.3 and §4.2.1) in pure JAX.

Conventions:
  - State [θ, θ̇]: θ (rad) is the angle from the upright ("12 o'clock") position, the
    swing-up target θ = 0; the hanging ("6 o'clock") position is θ = ±π. θ is kept in
    [−π, π) (so the hanging position reads −π) and θ̇ (rad/s) in [−3π, 3π] (thesis §3.3,
    §4.2.1). A positive torque u accelerates θ in the positive direction.
  - Dynamics. The thesis gives the constants (m = 0.8 kg, l = 1.5 m, g = 9.8 m/s²,
    dissipation d = 0.3, Δt = 0.1 s) but not the equation of motion; we use the point-mass
    pendulum with viscous loss of Doya (2000, "Reinforcement learning in continuous time
    and space", Neural Computation 12(1)), whose θ = 0 is also the upright position:

      m l² θ̈ = −d θ̇ + m g l sin θ + u                                         (P.1)

    integrated over one control step Δt by one classical Runge–Kutta (RK4) step with the
    torque held constant (zero-order hold); then θ is wrapped and θ̇ clipped:

      (θ̃, θ̃̇) = RK4_Δt(θ, θ̇; u),  θ' = wrap(θ̃) ∈ [−π, π),  θ̇' = clip(θ̃̇, ±3π)    (P.2)

    RK4 at Δt = 0.1 s is within 1e-4 rad and 4e-4 rad/s of the exact flow of (P.1) over one
    step (test),
    and it is the scheme of MuJoCo's ``integrator="RK4"``, which the tests match on a hinge
    model of the same pendulum.
  - Reward r = −θ'², evaluated after the move at the new (wrapped) state (§3.3: "R = −(θ −
    0)²"; §4.2.1: "R = −θ²").
  - Reset: θ_0 = π (wrapped to −π), θ̇_0 = 0 (§4.2.1: "initialized to 6 o'clock position,
    θ = π rad with 0 angle velocity"). §3.3 instead starts "a randomly perturbed state very
    close to [−π, 0]": set ``params.init_noise`` = (δθ, δθ̇) > 0 to add uniform noise in
    [−δ, δ] to each (default 0: deterministic).
  - Actions (``torques=``): ``"three"`` (default), u ∈ {−1, 0, 1} N·m (§3.3); ``"nine"``,
    u ∈ {−2, −1.5, …, 2} N·m (§4.2.1). Indices outside [0, A) apply u = 0.
    ``spec.action_table`` [A, 1] is u / max|u|, i.e. rows in [−1, 1].
  - Observation [θ, θ̇]; ``spec.obs_scale`` = (1 rad, 3 rad/s), so that both scaled
    dimensions span [−π, π] and a kernel bandwidth means the same on each (and the same
    as on the reacher's joint angles in radians).
  - Test: ``spec.test_metric = "sum"`` (§3.3: "We define the reward as the accumulated R
    from the initial state to the final state in one rollout following the current greedy
    policy"; §4.2.1: "the accumulative reward in the last 400 steps in test roll-out").
    Horizon and success threshold per torque set:

      ``"three"``: J = 200 (§3.3 trains on 200-step rollouts, "5×200 samples"), success
        when the summed reward > −300 (§3.3: "The stop criteria is reward ≥ −300").
        NOTE: with (P.1) and |u| ≤ 1 the swing-up is impossible: the loss d·θ̇² balances
        the pumped energy about 0.98 rad short of the top (bang-bang pumping never gets
        closer), and the best 200-step sum from θ = π is about −1330 (value iteration on a
        301² grid), so this threshold is never met. Kept as the thesis states it.
      ``"nine"``: J = 500 (§4.2.1: "A test roll-out with a greedy control policy was
        operated 500 steps"), success when the summed reward > −650. The thesis's
        criterion ("the accumulative reward in the last 400 steps ... was more than 0.5",
        read as > −0.5: the pendulum swings up within 100 steps and stays there) is not a
        sum over the whole rollout. With (P.1) the fastest swing-up (value iteration)
        reaches |θ| < 0.1 after about 116 steps (so the thesis's "within 100 steps" is
        out of reach) and sums to about −617 over 500 steps; energy pumping at |u| = 2
        with a two-step look-ahead stabiliser at the top sums to about −639 (a test).
        Slower pumping (|u| = 1.5, one more swing) sums to about −1017 and pumping
        without stabilising to about −1741, so −650 accepts a near-fastest swing-up that
        is then held, and nothing else.

Dtypes: float32 by default, float64 under ``jax_enable_x64``; arrays follow the params'
dtype (`default_params` creates them in the default float dtype at call time).

The env object is a frozen dataclass that compares and hashes by its construction
argument (``torques``), so equal instances share compiled code as a static argument.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from dpp_jax.env import EnvSpec
from envs_mjx import recipes

TorqueSet = Literal["three", "nine"]

MASS = 0.8  # kg
LENGTH = 1.5  # m
GRAVITY = 9.8  # m/s²
DAMPING = 0.3  # N·m·s/rad (the thesis's "dissipation d")
DT = 0.1  # s
MAX_SPEED = 3.0 * math.pi  # rad/s
START_ANGLE = math.pi  # rad, hanging down
TORQUES = {
  "three": (-1.0, 0.0, 1.0),  # §3.3
  "nine": (-2.0, -1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5, 2.0),  # §4.2.1
}
HORIZON = {"three": 200, "nine": 500}
SUCCESS_THRESHOLD = {"three": -300.0, "nine": -650.0}
OBS_SCALE = (1.0, 3.0)  # rad, rad/s


class PendulumParams(NamedTuple):
  """Physical constants of the pendulum (a pytree; vmap over it with ``in_axes``).

  Attributes:
    mass: [] m (kg), the point mass at the end of the bar.
    length: [] l (m), pivot to mass.
    gravity: [] g (m/s²).
    damping: [] d (N·m·s/rad), viscous loss −d·θ̇ in (P.1).
    dt: [] Δt (s), one control step (one RK4 step, torque held).
    max_speed: [] θ̇ is clipped to [−max_speed, max_speed] (rad/s) after each step.
    torques: [A] torque (N·m) of each discrete action. `Pendulum.spec.action_table`
      encodes the default torques.
    init_noise: [2] reset adds U(−δ, δ) noise to (θ_0, θ̇_0); 0 (default) is the
      deterministic §4.2.1 start.
  """

  mass: jax.Array
  length: jax.Array
  gravity: jax.Array
  damping: jax.Array
  dt: jax.Array
  max_speed: jax.Array
  torques: jax.Array
  init_noise: jax.Array


class PendulumState(NamedTuple):
  """State of one pendulum.

  Attributes:
    theta: [] angle from upright (rad), in [−π, π).
    theta_dot: [] angular velocity (rad/s), in [−max_speed, max_speed].
  """

  theta: jax.Array
  theta_dot: jax.Array


def _default_float() -> np.dtype:
  return jax.dtypes.canonicalize_dtype(np.float64)


def wrap_angle(theta: ArrayLike) -> jax.Array:
  """θ mapped to [−π, π) (elementwise), keeping its dtype.

  ``mod`` can round a tiny negative input up to exactly 2π; the final ``where`` maps that
  (and π itself) to −π, so the result is never ≥ π.
  """
  theta = jnp.asarray(theta)
  pi = jnp.asarray(math.pi, theta.dtype)
  wrapped = jnp.mod(theta + pi, 2.0 * pi) - pi
  return jnp.where(wrapped >= pi, wrapped - 2.0 * pi, wrapped)


def angular_acceleration(
  params: PendulumParams, theta: ArrayLike, theta_dot: ArrayLike, torque: ArrayLike
) -> jax.Array:
  """θ̈ = (−d θ̇ + m g l sin θ + u) / (m l²), eq. (P.1)."""
  m, l = params.mass, params.length
  return (-params.damping * theta_dot + m * params.gravity * l * jnp.sin(theta) + torque) / (
    m * l * l
  )


def integrate(
  params: PendulumParams, theta: ArrayLike, theta_dot: ArrayLike, torque: ArrayLike
) -> tuple[jax.Array, jax.Array]:
  """One RK4 step of (P.1) over ``params.dt`` with the torque held: (θ̃, θ̃̇), unwrapped."""
  h = params.dt

  def f(th, om):
    return om, angular_acceleration(params, th, om, torque)

  k1 = f(theta, theta_dot)
  k2 = f(theta + 0.5 * h * k1[0], theta_dot + 0.5 * h * k1[1])
  k3 = f(theta + 0.5 * h * k2[0], theta_dot + 0.5 * h * k2[1])
  k4 = f(theta + h * k3[0], theta_dot + h * k3[1])
  new_theta = theta + (h / 6.0) * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0])
  new_theta_dot = theta_dot + (h / 6.0) * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1])
  return new_theta, new_theta_dot


def _check_torques(torques) -> str:
  if torques not in TORQUES:
    raise ValueError(f"torques must be one of {tuple(TORQUES)}, got {torques!r}")
  return torques


@dataclasses.dataclass(frozen=True)
class Pendulum:
  """Pendulum swing-up of thesis §3.3 / §4.2.1 (see the module docstring).

  Args:
    torques: ``"three"`` (u ∈ {−1, 0, 1} N·m, §3.3; default) or ``"nine"`` (u ∈ {−2,
      −1.5, …, 2} N·m, §4.2.1). Also sets the spec's horizon and success threshold.

  Raises:
    ValueError: an unknown `torques`.
  """

  torques: TorqueSet = "three"
  spec: EnvSpec = dataclasses.field(init=False, compare=False, repr=False)

  def __post_init__(self):
    _check_torques(self.torques)
    values = np.asarray(TORQUES[self.torques], np.float64)
    spec = EnvSpec(
      name=f"pendulum-{self.torques}",
      obs_size=2,
      action_table=(values / np.max(np.abs(values)))[:, None],
      obs_scale=np.asarray(OBS_SCALE),
      horizon=HORIZON[self.torques],
      success_threshold=SUCCESS_THRESHOLD[self.torques],
      test_metric="sum",
      obs_low=np.asarray([-np.pi, -MAX_SPEED]),
      obs_high=np.asarray([np.pi, MAX_SPEED]),
    )
    object.__setattr__(self, "spec", spec)

  recipe_names = recipes.NAMES

  def recipe(self, name: str = recipes.RECOMMENDED):
    """The settings that learn the swing-up (`envs_mjx.recipes.pendulum`, §3.3)."""
    return recipes.pendulum(name)

  def default_params(self) -> PendulumParams:
    """The thesis's constants, in jax's default float dtype (float64 under x64)."""
    dtype = _default_float()
    return PendulumParams(
      mass=jnp.asarray(MASS, dtype),
      length=jnp.asarray(LENGTH, dtype),
      gravity=jnp.asarray(GRAVITY, dtype),
      damping=jnp.asarray(DAMPING, dtype),
      dt=jnp.asarray(DT, dtype),
      max_speed=jnp.asarray(MAX_SPEED, dtype),
      torques=jnp.asarray(TORQUES[self.torques], dtype),
      init_noise=jnp.zeros((2,), dtype),
    )

  def reset(self, params: PendulumParams, key: ArrayLike) -> PendulumState:
    """θ_0 = wrap(π + U(−δθ, δθ)) (= −π by default), θ̇_0 = U(−δθ̇, δθ̇) (= 0)."""
    dtype = params.dt.dtype
    noise = jax.random.uniform(key, (2,), dtype, -1.0, 1.0) * params.init_noise
    theta = wrap_angle(jnp.asarray(START_ANGLE, dtype) + noise[0])
    theta_dot = jnp.clip(noise[1], -params.max_speed, params.max_speed) + 0.0  # no −0.0
    return PendulumState(theta=theta, theta_dot=theta_dot)

  def torque(self, params: PendulumParams, action: ArrayLike) -> jax.Array:
    """u(a) (N·m) of discrete action a; 0 for an index outside [0, A)."""
    action = jnp.asarray(action)
    num = params.torques.shape[0]
    valid = (action >= 0) & (action < num)
    return jnp.where(valid, params.torques[jnp.clip(action, 0, num - 1)], 0.0)

  def reward(self, params: PendulumParams, state: PendulumState) -> jax.Array:
    """r = −θ² (thesis §3.3, §4.2.1), a scalar."""
    del params
    return -state.theta * state.theta

  def step(
    self, params: PendulumParams, state: PendulumState, action: ArrayLike
  ) -> tuple[PendulumState, jax.Array]:
    """One control step, eq. (P.2); r_t = −θ'² at the new state.

    Args:
      params: `PendulumParams`.
      state: `PendulumState`.
      action: int scalar in [0, A): the index of the torque in ``params.torques``.

    Returns:
      (next state, r_t []).
    """
    theta, theta_dot = integrate(
      params, state.theta, state.theta_dot, self.torque(params, action)
    )
    new = PendulumState(
      theta=wrap_angle(theta),
      theta_dot=jnp.clip(theta_dot, -params.max_speed, params.max_speed),
    )
    return new, self.reward(params, new)

  def observe(self, params: PendulumParams, state: PendulumState) -> jax.Array:
    """The observation [θ, θ̇] [2]."""
    del params
    return jnp.stack([state.theta, state.theta_dot])
