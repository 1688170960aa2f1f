"""Cart-pole balancing with a continuous force, as a pure-JAX Brax environment."""

import math

import jax
import jax.numpy as jnp
from brax.envs.base import State

from .base import PureJaxEnv

GRAVITY = 9.8
CART_MASS = 1.0
POLE_MASS = 0.1
TOTAL_MASS = CART_MASS + POLE_MASS
POLE_HALF_LENGTH = 0.5
POLE_MASS_LENGTH = POLE_MASS * POLE_HALF_LENGTH
FORCE_SCALE = 10.0
DT = 0.02
X_LIMIT = 2.4
THETA_LIMIT = 12 * 2 * math.pi / 360


class CartPole(PureJaxEnv):
    """Keep a pole upright on a cart by pushing the cart (Barto et al. 1983; Gym CartPole).

    State ``pipeline_state`` and observation, shape ``(4,)``:
    ``[x, x_dot, theta, theta_dot]`` (theta from upright, radians). Action, shape
    ``(1,)``, clipped to ``[-1, 1]``; the force on the cart is ``10 * action``.

    Dynamics are Gym's CartPole with explicit Euler steps of dt = 0.02 (gravity
    9.8, cart mass 1, pole mass 0.1, pole half-length 0.5)::

        temp        = (F + m_p l theta_dot**2 sin(theta)) / (m_c + m_p)
        theta_acc   = (g sin(theta) - cos(theta) temp)
                      / (l (4/3 - m_p cos(theta)**2 / (m_c + m_p)))
        x_acc       = temp - m_p l theta_acc cos(theta) / (m_c + m_p)
        x' = x + dt x_dot;          x_dot'     = x_dot + dt x_acc
        theta' = theta + dt theta_dot;  theta_dot' = theta_dot + dt theta_acc

    The episode terminates (``done`` = 1) on the step whose new state has
    ``|x| > 2.4`` or ``|theta| > 12`` degrees. The reward is 1 for every step,
    the terminating one included (as in Gym), so the return is the number of
    steps survived. Reset draws every state component from U[-0.05, 0.05].
    Default time limit: 500 steps.
    """

    obs_dim = 4

    default_episode_length: int = 500

    def reset(self, rng: jax.Array) -> State:
        """Draws a start state; ``rng`` is one PRNG key."""
        physics = jax.random.uniform(rng, (4,), jnp.float32, -0.05, 0.05)
        zero = jnp.zeros((), jnp.float32)
        return State(pipeline_state=physics, obs=physics, reward=zero, done=zero)

    def step(self, state: State, action: jax.Array) -> State:
        """Pushes the cart with ``10 * action`` newtons (``action`` shape ``(1,)``)."""
        x, x_dot, theta, theta_dot = state.pipeline_state
        force = FORCE_SCALE * jnp.clip(jnp.reshape(action, ()).astype(jnp.float32), -1.0, 1.0)
        sin_theta, cos_theta = jnp.sin(theta), jnp.cos(theta)
        temp = (force + POLE_MASS_LENGTH * theta_dot**2 * sin_theta) / TOTAL_MASS
        theta_acc = (GRAVITY * sin_theta - cos_theta * temp) / (
            POLE_HALF_LENGTH * (4.0 / 3.0 - POLE_MASS * cos_theta**2 / TOTAL_MASS)
        )
        x_acc = temp - POLE_MASS_LENGTH * theta_acc * cos_theta / TOTAL_MASS
        physics = jnp.stack(
            [x + DT * x_dot, x_dot + DT * x_acc, theta + DT * theta_dot, theta_dot + DT * theta_acc]
        )
        fallen = (jnp.abs(physics[0]) > X_LIMIT) | (jnp.abs(physics[2]) > THETA_LIMIT)
        return state.replace(
            pipeline_state=physics,
            obs=physics,
            reward=jnp.ones((), jnp.float32),
            done=fallen.astype(jnp.float32),
        )


