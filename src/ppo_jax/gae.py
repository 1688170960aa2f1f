"""Advantage estimation: generalized advantage estimation and Monte-Carlo returns.

All functions are time-major: inputs are `[T, ...]` (any batch shape after time), pure, and
jit/vmap-able. They are written as reverse `lax.scan`s.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def gae(rewards: jax.Array, values: jax.Array, bootstrap_values: jax.Array,
        terminations: jax.Array, truncations: jax.Array, *, gamma: float | jax.Array,
        lam: float | jax.Array, unroll: int | bool = 1) -> tuple[jax.Array, jax.Array]:
    """GAE(gamma, lambda) advantages and value targets.

    Truncation is kept apart from termination: a truncated step still bootstraps from the
    value of its true final observation, but the advantage recursion stops there because the
    next row of the batch belongs to a new episode.

    Args:
      rewards: `[T, ...]` reward of step t.
      values: `[T, ...]` V(s_t).
      bootstrap_values: `[T, ...]` V(s'_t) of the TRUE next observation of step t (the final
        observation when the episode ended at t, never the reset observation).
      terminations: `[T, ...]` 1 where s'_t is terminal (no future reward), else 0.
      truncations: `[T, ...]` 1 where the episode was cut at t (time limit), else 0.
      gamma: discount.
      lam: GAE lambda.
      unroll: steps per pass of the reverse scan (`lax.scan`'s unroll; `True`: the whole time
        axis in one pass). A speed knob only: the same sums, in the same order.

    Returns:
      `(advantages, returns)`, both `[T, ...]`, with `returns = advantages + values`.
    """
    rewards, values, bootstrap_values = (jnp.asarray(x) for x in
                                         (rewards, values, bootstrap_values))
    _check_same_shape(rewards=rewards, values=values, bootstrap_values=bootstrap_values,
                      terminations=terminations, truncations=truncations)
    terminations = jnp.asarray(terminations, rewards.dtype)
    truncations = jnp.asarray(truncations, rewards.dtype)
    deltas = rewards + gamma * (1.0 - terminations) * bootstrap_values - values
    # The recursion is cut at every episode boundary, terminal or truncated.
    continues = (1.0 - jnp.maximum(terminations, truncations)) * gamma * lam

    advantages = _reverse_discounted_sum(deltas, continues, unroll)
    return advantages, advantages + values


def segments(x: jax.Array, length: int) -> jax.Array:
    """Cut a time-major `[T, B, ...]` array into segments of `length` steps, laid side by side
    as a time-major batch: `[length, T // length * B, ...]`, whose column `i * B + b` holds
    steps `i * length ... (i + 1) * length - 1` of column b.

    GAE on the result is GAE within each segment: the recursion stops at every segment end,
    and the last step of a segment bootstraps from the value of its next observation (which
    `gae` takes from `bootstrap_values` at every step anyway). With `length = T` the array is
    unchanged.
    """
    num_steps = x.shape[0]
    if num_steps % length:
        raise ValueError(f"a time axis of {num_steps} steps does not divide into segments of "
                         f"{length}")
    x = jnp.swapaxes(x.reshape((num_steps // length, length) + x.shape[1:]), 0, 1)
    return x.reshape((length, -1) + x.shape[3:])


def rewards_to_go(rewards: jax.Array, dones: jax.Array, *, gamma: float | jax.Array
                  ) -> jax.Array:
    """Discounted Monte-Carlo return of each step within its episode: `[T, ...]`.

    `G_t = r_t + gamma * (1 - done_t) * G_{t+1}`; the return of an episode still running at
    the end of the batch is the partial sum (no bootstrap), as in REINFORCE.
    """
    rewards = jnp.asarray(rewards)
    _check_same_shape(rewards=rewards, dones=dones)
    continues = gamma * (1.0 - jnp.asarray(dones, rewards.dtype))

    return _reverse_discounted_sum(rewards, continues)


def _reverse_discounted_sum(x: jax.Array, continues: jax.Array, unroll: int | bool = 1
                            ) -> jax.Array:
    """y_t = x_t + continues_t * y_{t+1} (y_T = 0), as a reverse scan over time."""

    def backward(next_y, inputs):
        x_t, continue_t = inputs
        y_t = x_t + continue_t * next_y
        return y_t, y_t

    _, y = jax.lax.scan(backward, jnp.zeros_like(x[0]), (x, continues), reverse=True,
                        unroll=unroll)
    return y


def _check_same_shape(**arrays: jax.Array) -> None:
    shapes = {name: jnp.shape(x) for name, x in arrays.items()}
    first = next(iter(shapes.values()))
    if len(first) < 1:
        raise ValueError(f"expected time-major arrays [T, ...], got shapes {shapes}")
    if any(shape != first for shape in shapes.values()):
        raise ValueError(f"all inputs must have the same [T, ...] shape, got {shapes}")
