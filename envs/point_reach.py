"""A 2-D point mass that must reach a random goal, as a pure-JAX Brax environment."""

from typing import NamedTuple

import jax
import jax.numpy as jnp
from brax.envs.base import State

from .base import PureJaxEnv

STEP_SCALE = 0.1
ARENA_HALF_WIDTH = 1.5


class PointReachState(NamedTuple):
    """Physical state: ``position`` and ``goal``, each shape ``(2,)``."""

    position: jax.Array
    goal: jax.Array


class PointReach(PureJaxEnv):
    """Drive a point to a goal with velocity commands.

    State ``pipeline_state``: a :class:`PointReachState`. Observation, shape
    ``(4,)``: ``[position, goal - position]``. Action, shape ``(2,)``: a velocity
    command clipped to ``[-1, 1]^2``. One step::

        position' = clip(position + 0.1 * action, -1.5, 1.5)
        reward    = -||goal - position'||

    Reset draws position and goal independently from U[-1, 1]^2. The task never
    terminates; the default time limit is 50 steps.
    """

    obs_dim = 4
    act_dim = 2

    default_episode_length: int = 50

    def reset(self, rng: jax.Array) -> State:
        """Draws a start position and a goal; ``rng`` is one PRNG key."""
        position_key, goal_key = jax.random.split(rng)
        physics = PointReachState(
            position=jax.random.uniform(position_key, (2,), jnp.float32, -1.0, 1.0),
            goal=jax.random.uniform(goal_key, (2,), jnp.float32, -1.0, 1.0),
        )
        zero = jnp.zeros((), jnp.float32)
        return State(pipeline_state=physics, obs=_observe(physics), reward=zero, done=zero)

    def step(self, state: State, action: jax.Array) -> State:
        """Moves the point by ``0.1 * action`` (``action`` shape ``(2,)``)."""
        velocity = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
        position = jnp.clip(
            state.pipeline_state.position + STEP_SCALE * velocity,
            -ARENA_HALF_WIDTH,
            ARENA_HALF_WIDTH,
        )
        physics = state.pipeline_state._replace(position=position)
        return state.replace(
            pipeline_state=physics,
            obs=_observe(physics),
            reward=-jnp.linalg.norm(physics.goal - position),
            done=jnp.zeros((), jnp.float32),
        )


def _observe(physics: PointReachState) -> jax.Array:
    return jnp.concatenate([physics.position, physics.goal - physics.position])
