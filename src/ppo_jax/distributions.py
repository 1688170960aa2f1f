"""Diagonal Gaussian policies: sampling, log-probabilities, entropy and analytic KL.

A distribution is given by its `mean` and `log_std`, both shaped `[..., action_dim]`
(`log_std` broadcasts). With `squash=True` the action is `tanh(u)` for a Gaussian `u`; log
probabilities then carry the change-of-variables term `-sum log(1 - tanh(u)^2)`. The KL
between two squashed Gaussians equals the KL between their pre-squash Gaussians (tanh is a
bijection), so `kl` serves both. The entropy of a squashed Gaussian has no closed form; we
return the pre-squash entropy, as is common practice.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

_LOG_2PI = math.log(2.0 * math.pi)


def sample(key: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """Draws the pre-squash Gaussian sample `u`, shaped like `mean`."""
    return mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)


def log_prob(u: jax.Array, mean: jax.Array, log_std: jax.Array, squash: bool = False
             ) -> jax.Array:
    """Log density of the action made from the pre-squash sample `u`; shape `[...]`."""
    z = (u - mean) * jnp.exp(-log_std)
    per_dim = -0.5 * z**2 - log_std - 0.5 * _LOG_2PI
    if squash:
        per_dim = per_dim - _log_tanh_jacobian(u)
    return jnp.sum(per_dim, axis=-1)


def _log_tanh_jacobian(u: jax.Array) -> jax.Array:
    # log(1 - tanh(u)^2), written stably: 2 * (log 2 - u - softplus(-2u)).
    return 2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u))


def entropy(log_std: jax.Array) -> jax.Array:
    """Differential entropy of the (pre-squash) diagonal Gaussian; shape `log_std.shape[:-1]`."""
    return jnp.sum(log_std + 0.5 * (1.0 + _LOG_2PI), axis=-1)


def kl(mean_p: jax.Array, log_std_p: jax.Array, mean_q: jax.Array, log_std_q: jax.Array
       ) -> jax.Array:
    """KL[p || q] between diagonal Gaussians, summed over the action axis.

    KL = sum_i log(s_q / s_p) + (s_p^2 + (m_p - m_q)^2) / (2 s_q^2) - 1/2.
    """
    var_ratio = jnp.exp(2.0 * (log_std_p - log_std_q))
    mean_term = ((mean_p - mean_q) * jnp.exp(-log_std_q)) ** 2
    per_dim = 0.5 * (var_ratio + mean_term - 1.0) - (log_std_p - log_std_q)
    return jnp.sum(per_dim, axis=-1)


def to_action(u: jax.Array, squash: bool) -> jax.Array:
    """Maps a pre-squash sample to an action in [-1, 1] (squash) or leaves it as is."""
    return jnp.tanh(u) if squash else u
