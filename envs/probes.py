"""Tiny probe environments with known optimal returns, for testing learners.

Each has a 1-D observation and a 1-D action in ``[-1, 1]``; every array is float32.
"""

import jax
import jax.numpy as jnp
from brax.envs.base import State

from .base import PureJaxEnv


class _ProbeEnv(PureJaxEnv):
    """Shared sizes and bounds of the probe environments."""

    obs_dim = 1


def _clipped_scalar(action: jax.Array) -> jax.Array:
    return jnp.clip(jnp.reshape(action, ()).astype(jnp.float32), -1.0, 1.0)


def _start(observation: jax.Array) -> State:
    zero = jnp.zeros((), jnp.float32)
    return State(pipeline_state=observation, obs=observation, reward=zero, done=zero)


class ProbeBandit(_ProbeEnv):
    """A one-step continuous bandit: checks that the policy mean moves to the best action.

    Observation ``[1.0]`` always. The first step pays ``-(a - 0.5)**2`` for the
    clipped action ``a`` and terminates (``done`` = 1). Optimal return: 0, with
    ``a = 0.5``. ``pipeline_state`` holds the constant observation.
    """

    default_episode_length: int = 1

    def reset(self, rng: jax.Array) -> State:
        """Returns the only state; ``rng`` is unused."""
        del rng
        return _start(jnp.ones((1,), jnp.float32))

    def step(self, state: State, action: jax.Array) -> State:
        """Pays ``-(action - 0.5)**2`` and terminates."""
        return state.replace(
            reward=-((_clipped_scalar(action) - 0.5) ** 2),
            done=jnp.ones((), jnp.float32),
        )


class ProbeTarget(_ProbeEnv):
    """Match a target seen in the observation: checks that the policy conditions on it.

    Reset draws ``c ~ U[-1, 1]``; the observation is ``[c]`` for the whole episode
    and ``pipeline_state`` holds it. Each step pays ``-(a - c)**2`` for the clipped
    action ``a``; never terminates; default time limit 10 steps. Optimal return:
    0, with ``a = c`` at every step. A policy that ignores the observation can do
    no better than ``a = 0``, expected return ``-10 * E[c**2] = -10/3``.
    """

    default_episode_length: int = 10

    def reset(self, rng: jax.Array) -> State:
        """Draws the target ``c``; ``rng`` is one PRNG key."""
        return _start(jax.random.uniform(rng, (1,), jnp.float32, -1.0, 1.0))

    def step(self, state: State, action: jax.Array) -> State:
        """Pays ``-(action - c)**2``; the target stays fixed."""
        target = state.pipeline_state[0]
        return state.replace(
            reward=-((_clipped_scalar(action) - target) ** 2),
            done=jnp.zeros((), jnp.float32),
        )


class ProbeValue(_ProbeEnv):
    """Constant reward forever: checks value learning and bootstrapping at truncation.

    Observation ``[1.0]`` always (``pipeline_state`` holds it); every step pays
    1.0 whatever the action; never terminates; default time limit 20 steps, so
    every return is 20 and no action is better than another. Because the time
    limit is a truncation, not a terminal state, the true value of the (only)
    state is ``sum_t gamma**t = 1 / (1 - gamma)``; a learner that wrongly treats
    truncation as termination instead fits something below that (at most
    ``(1 - gamma**20) / (1 - gamma)``).
    """

    default_episode_length: int = 20

    def reset(self, rng: jax.Array) -> State:
        """Returns the only state; ``rng`` is unused."""
        del rng
        return _start(jnp.ones((1,), jnp.float32))

    def step(self, state: State, action: jax.Array) -> State:
        """Pays 1.0; ``action`` is ignored."""
        del action
        return state.replace(reward=jnp.ones((), jnp.float32), done=jnp.zeros((), jnp.float32))
