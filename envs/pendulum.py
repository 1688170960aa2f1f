"""Gym's Pendulum-v1 swing-up task as a pure-JAX Brax environment."""

import jax
import jax.numpy as jnp
from brax.envs.base import State

from .base import PureJaxEnv

GRAVITY = 10.0
MASS = 1.0
LENGTH = 1.0
DT = 0.05
MAX_SPEED = 8.0
MAX_TORQUE = 2.0


def angle_normalize(angle: jax.Array) -> jax.Array:
    """Wraps an angle into [-pi, pi), exactly as Gym's ``angle_normalize``."""
    return jnp.mod(angle + jnp.pi, 2 * jnp.pi) - jnp.pi


class Pendulum(PureJaxEnv):
    """Swing a torque-limited pendulum up and hold it upright (Gym's Pendulum-v1).

    State ``pipeline_state``: ``[theta, theta_dot]``, shape ``(2,)``, with theta
    the angle from upright (not wrapped, as in Gym). Observation, shape ``(3,)``:
    ``[cos theta, sin theta, theta_dot]``. Action, shape ``(1,)``: the torque ``u``,
    clipped to ``[-2, 2]``.

    One step (g = 10, m = l = 1, dt = 0.05), with the reward computed from the
    state before the update::

        reward     = -(angle_normalize(theta)**2 + 0.1 * theta_dot**2 + 0.001 * u**2)
        theta_dot' = clip(theta_dot + (3 g / (2 l) sin(theta) + 3 / (m l**2) u) dt, -8, 8)
        theta'     = theta + theta_dot' dt

    Reset draws theta ~ U[-pi, pi] and theta_dot ~ U[-1, 1]. The task never
    terminates (``done`` is always 0); episodes end only by the library's time
    limit, 200 steps by default, as in Gym.
    """

    obs_dim = 3
    action_bounds = (-MAX_TORQUE, MAX_TORQUE)

    default_episode_length: int = 200

    def reset(self, rng: jax.Array) -> State:
        """Draws a start state; ``rng`` is one PRNG key."""
        high = jnp.array([jnp.pi, 1.0], dtype=jnp.float32)
        physics = jax.random.uniform(rng, (2,), jnp.float32, -high, high)
        zero = jnp.zeros((), jnp.float32)
        return State(pipeline_state=physics, obs=_observe(physics), reward=zero, done=zero)

    def step(self, state: State, action: jax.Array) -> State:
        """Applies torque ``action`` (shape ``(1,)``) for one step of 0.05 s."""
        theta, theta_dot = state.pipeline_state[0], state.pipeline_state[1]
        torque = jnp.clip(jnp.reshape(action, ()).astype(jnp.float32), -MAX_TORQUE, MAX_TORQUE)
        cost = angle_normalize(theta) ** 2 + 0.1 * theta_dot**2 + 0.001 * torque**2
        angular_acceleration = (
            3 * GRAVITY / (2 * LENGTH) * jnp.sin(theta) + 3.0 / (MASS * LENGTH**2) * torque
        )
        new_theta_dot = jnp.clip(theta_dot + angular_acceleration * DT, -MAX_SPEED, MAX_SPEED)
        new_theta = theta + new_theta_dot * DT
        physics = jnp.stack([new_theta, new_theta_dot])
        return state.replace(
            pipeline_state=physics,
            obs=_observe(physics),
            reward=-cost,
            done=jnp.zeros((), jnp.float32),
        )


def _observe(physics: jax.Array) -> jax.Array:
    theta, theta_dot = physics[0], physics[1]
    return jnp.stack([jnp.cos(theta), jnp.sin(theta), theta_dot])
