"""Evaluation: run the (deterministic or stochastic) policy for whole episodes in parallel."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env

from ppo_jax import environments
from ppo_jax.config import PPOConfig
from ppo_jax.networks import make_networks
from ppo_jax.rollout import policy_action

# `(obs [E, obs_dim], key) -> action [E, action_dim]`, the action inside the env's range.
ActFn = Callable[[jax.Array, jax.Array], jax.Array]


def run_episodes(env: Env, act: ActFn, key: jax.Array, num_episodes: int,
                 episode_length: int) -> dict[str, jax.Array]:
    """One episode in each of `num_episodes` parallel envs (pure; jit it).

    Args:
      env: an env wrapped by `environments.make_env` (unbatched; vmapped here), whose time
        limit is at most `episode_length`, so every slot finishes an episode.
      act: the policy, `(obs [E, obs_dim], key) -> action [E, action_dim]`; a deterministic
        policy ignores the key.
      key: PRNG key (resets and action sampling).
      num_episodes: E.
      episode_length: steps to run.

    Returns:
      `{"returns": [E], "lengths": [E]}` of the first episode of every slot.
    """
    reset_key, act_key = jax.random.split(key)
    state = jax.vmap(env.reset)(jax.random.split(reset_key, num_episodes))

    def one_step(carry, step_key):
        state, returns, lengths, finished = carry
        state = jax.vmap(env.step)(state, act(state.obs, step_key))
        ended = (state.done > 0) & ~finished
        returns = jnp.where(ended, state.info["ended_return"], returns)
        lengths = jnp.where(ended, state.info["ended_length"], lengths)
        return (state, returns, lengths, finished | ended), None

    zeros = jnp.zeros((num_episodes,), jnp.float32)
    carry = (state, zeros, zeros, jnp.zeros((num_episodes,), bool))
    (_, returns, lengths, _), _ = jax.lax.scan(
        one_step, carry, jax.random.split(act_key, episode_length))
    return {"returns": returns, "lengths": lengths}


def episode_length_of(config: PPOConfig, env: Env) -> int:
    """The run's time limit: the config's, else the env's default."""
    return config.episode_length or environments.default_episode_length(env.unwrapped)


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
    episode_length = episode_length_of(config, env)

    def evaluate(params, obs_stats, key):
        def act(obs, step_key):
            return policy_action(networks.policy, params.policy, obs_stats, obs,
                                 None if deterministic else step_key,
                                 normalize=config.normalize_observations,
                                 obs_clip=config.obs_clip, squash=config.squash,
                                 action_low=low, action_high=high).action

        return run_episodes(env, act, key, num_episodes, episode_length)

    return jax.jit(evaluate)


def make_policy_evaluator(config: PPOConfig, policy: Callable[..., jax.Array],
                          num_episodes: int, *, deterministic: bool = True,
                          episode_length: int | None = None) -> Callable[[jax.Array], Any]:
    """A jitted `key -> {"returns": [E], "lengths": [E]}` for a policy from `load_policy`.

    Args:
      config: the run's config (which env, its wrappers and time limit).
      policy: `policy(obs)` when `deterministic`, else `policy(obs, key)` (as
        `ppo_jax.load_policy(OUT, deterministic=...)` returns).
      num_episodes: episodes, run in parallel.
      deterministic: how `policy` is called.
      episode_length: override of the time limit.
    """
    if episode_length is not None:
        config = config.replace(episode_length=episode_length)
    env = environments.make_env_from_config(config)
    length = episode_length_of(config, env)

    def act(obs, step_key):
        return policy(obs) if deterministic else policy(obs, step_key)

    return jax.jit(lambda key: run_episodes(env, act, key, num_episodes, length))


def summarize(returns: Any, lengths: Any) -> dict[str, float | int]:
    """Mean, std, min and max of episode returns and lengths, as Python numbers."""
    returns, lengths = np.asarray(returns, np.float64), np.asarray(lengths, np.float64)
    summary: dict[str, float | int] = {"episodes": int(returns.size)}
    for name, values in (("return", returns), ("length", lengths)):
        summary.update({f"{name}_mean": float(values.mean()), f"{name}_std": float(values.std()),
                        f"{name}_min": float(values.min()), f"{name}_max": float(values.max())})
    return summary
