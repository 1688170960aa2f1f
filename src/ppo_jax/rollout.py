"""Acting in a batch of environments: the policy's action and the `lax.scan` rollout."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State

from ppo_jax import distributions, normalization


class Transition(NamedTuple):
    """A batch of trajectories, time-major: every field is `[T, B, ...]`.

    This is what `ppo_update` consumes; research code can fill it from any collector.
    """

    obs: jax.Array           # [T, B, obs_dim] raw observation s_t the action was taken in
    raw_actions: jax.Array   # [T, B, action_dim] the Gaussian sample (before squash / clip)
    log_probs: jax.Array     # [T, B] log pi_old of raw_actions
    rewards: jax.Array       # [T, B]
    terminations: jax.Array  # [T, B] 1 where s'_t is terminal
    truncations: jax.Array   # [T, B] 1 where the episode was cut at t by the time limit
    next_obs: jax.Array      # [T, B, obs_dim] the TRUE next observation s'_t (final obs at ends)


class PolicyOutput(NamedTuple):
    action: jax.Array      # [..., action_dim] what the env receives, inside its range
    raw_action: jax.Array  # [..., action_dim] the Gaussian sample
    log_prob: jax.Array    # [...]


def policy_action(policy: Any, params: Any, obs_stats: normalization.RunningStats,
                  obs: jax.Array, key: jax.Array | None, *, normalize: bool, obs_clip: float,
                  squash: bool, action_low: float, action_high: float) -> PolicyOutput:
    """Samples (or, with `key=None`, takes the mode of) the policy at raw observations.

    A squashed action in [-1, 1] is rescaled to [action_low, action_high]; an unsquashed one
    is clipped to that range, while the unclipped sample is kept for the log-probability.
    """
    if normalize:
        obs = normalization.normalize(obs_stats, obs, obs_clip)
    mean, log_std = policy.apply(params, obs)
    log_std = jnp.broadcast_to(log_std, mean.shape)
    raw = mean if key is None else distributions.sample(key, mean, log_std)
    log_prob = distributions.log_prob(raw, mean, log_std, squash)
    if squash:
        action = action_low + (jnp.tanh(raw) + 1.0) * 0.5 * (action_high - action_low)
    else:
        action = jnp.clip(raw, action_low, action_high)
    return PolicyOutput(action, raw, log_prob)


class EpisodeSums(NamedTuple):
    """Sums over the episodes that ended during a rollout (scalars)."""

    count: jax.Array
    return_sum: jax.Array
    length_sum: jax.Array
    nan_count: jax.Array


class PassengerSteps(NamedTuple):
    """What the passenger slots of a rollout saw, time-major `[T, E]`."""

    done: jax.Array          # 1 where an episode ended at step t
    ended_return: jax.Array  # the return of the episode that ended there
    ended_length: jax.Array  # its length


def rollout(env: Env, env_state: State, act: Callable[[jax.Array, jax.Array], PolicyOutput],
            key: jax.Array, unroll_length: int,
            passengers: tuple[State, Callable[[jax.Array], jax.Array]] | None = None
            ) -> tuple[State, Transition, EpisodeSums,
                       tuple[State, PassengerSteps] | None]:
    """Runs `unroll_length` steps of `act` in the batched `env_state`.

    Args:
      env: an env wrapped by `environments.make_env` (unbatched; vmapped here).
      env_state: the batched state, leading axis B.
      act: `(obs [B, obs_dim], key) -> PolicyOutput`.
      key: PRNG key.
      unroll_length: T.
      passengers: optional `(state [E], act)`: E more env slots, stepped in the same vmapped
        `env.step` call as the B (their states are joined once per rollout, not per step),
        acting by `act(obs [E, obs_dim]) -> action [E, action_dim]`. They add nothing to the
        batch or the sums (the inline evaluation rides here).

    Returns:
      The env state after T steps, the `Transition` batch, the episode sums and, with
      passengers, their state after T steps and their `PassengerSteps` (else None).
    """
    step = jax.vmap(env.step)
    num_envs = env_state.obs.shape[0]
    ours, rest = slice(None, num_envs), slice(num_envs, None)  # training slots, passengers
    if passengers is not None:
        env_state = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), env_state,
                                 passengers[0])
    # reset="rollout": fresh start states for this rollout, one env.reset per slot.
    refresh_starts = getattr(env, "refresh_starts", None)
    if refresh_starts is not None:
        env_state = jax.vmap(refresh_starts)(env_state)

    def one_step(carry, step_key):
        state = carry
        with jax.named_scope("policy"):
            out = act(state.obs[ours], step_key)
            action = out.action
            if passengers is not None:
                action = jnp.concatenate([action, passengers[1](state.obs[rest])])
        with jax.named_scope("env_step"):  # our wrappers around the "physics" scope
            next_state = step(state, action)
        info = next_state.info
        truncation = info["truncation"][ours]
        termination = next_state.done[ours] * (1.0 - truncation)
        transition = Transition(state.obs[ours], out.raw_action, out.log_prob,
                                next_state.reward[ours], termination, truncation,
                                info["final_obs"][ours])
        ended = next_state.done[ours]
        sums = EpisodeSums(jnp.sum(ended), jnp.sum(ended * info["ended_return"][ours]),
                           jnp.sum(ended * info["ended_length"][ours]),
                           jnp.sum(info["nan"][ours]))
        seen = None if passengers is None else PassengerSteps(
            next_state.done[rest], info["ended_return"][rest], info["ended_length"][rest])
        return next_state, (transition, sums, seen)

    keys = jax.random.split(key, unroll_length)
    env_state, (transitions, sums, seen) = jax.lax.scan(one_step, env_state, keys)
    riders = None
    if passengers is not None:
        riders = (jax.tree.map(lambda a: a[rest], env_state), seen)
        env_state = jax.tree.map(lambda a: a[ours], env_state)
    return env_state, transitions, jax.tree.map(jnp.sum, sums), riders
