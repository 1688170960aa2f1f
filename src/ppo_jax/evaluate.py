"""Evaluation: run the (deterministic or stochastic) policy for whole episodes in parallel."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from ppo_jax import environments
from ppo_jax.config import PPOConfig
from ppo_jax.networks import make_networks
from ppo_jax.rollout import policy_action


def make_evaluator(config: PPOConfig, num_episodes: int | None = None,
                   deterministic: bool = True) -> Any:
    """A jitted `(params, obs_stats, key) -> {"returns": [E], "lengths": [E]}`.

    Runs `num_episodes` envs in parallel for one episode each (up to the time limit) and
    reports the return and length of the first episode of every slot.
    """
    num_episodes = num_episodes or config.eval_episodes
    env = environments.make_env_from_config(config)
    networks = make_networks(config, env.action_size)
    low, high = environments.action_range(env)
    episode_length = config.episode_length or environments.default_episode_length(
        env.unwrapped)

    def evaluate(params, obs_stats, key):
        reset_key, act_key = jax.random.split(key)
        state = jax.vmap(env.reset)(jax.random.split(reset_key, num_episodes))

        def one_step(carry, step_key):
            state, returns, lengths, finished = carry
            out = policy_action(networks.policy, params.policy, obs_stats, state.obs,
                                None if deterministic else step_key,
                                normalize=config.normalize_observations,
                                obs_clip=config.obs_clip, squash=config.squash,
                                action_low=low, action_high=high)
            state = jax.vmap(env.step)(state, out.action)
            ended = (state.done > 0) & ~finished
            returns = jnp.where(ended, state.info["ended_return"], returns)
            lengths = jnp.where(ended, state.info["ended_length"], lengths)
            return (state, returns, lengths, finished | ended), None

        zeros = jnp.zeros((num_episodes,), jnp.float32)
        carry = (state, zeros, zeros, jnp.zeros((num_episodes,), bool))
        (_, returns, lengths, _), _ = jax.lax.scan(
            one_step, carry, jax.random.split(act_key, episode_length))
        return {"returns": returns, "lengths": lengths}

    return jax.jit(evaluate)
