"""Diagonal Gaussian policies: sampling, log-probabilities, entropy and analytic KL.

A distribution is given by its `mean` and `log_std`, both shaped `[..., action_dim]`
(`log_std` broadcasts). With `squash=True` the action is `tanh(u)` for a Gaussian `u`; log
probabilities then carry the change-of-variables term `-sum log(1 - tanh(u)^2)`. The KL
between two squashed Gaussians equals the KL between their pre-squash Gaussians (tanh is a
bijection), so `kl` serves both. The entropy of a squashed Gaussian has no closed form:
`entropy` returns the pre-squash entropy, as is common practice, or, given a pre-squash
sample, the one-sample estimate H(u) + sum log(1 - tanh(u)^2) of the squashed entropy.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

_LOG_2PI = math.log(2.0 * math.pi)


def sample(key: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """Draws the pre-squash Gaussian sample `u`, shaped like `mean`."""
    return sample_from_noise(jax.random.normal(key, mean.shape, mean.dtype), mean, log_std)


def sample_from_noise(noise: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """The pre-squash sample `mean + std * noise` for standard-normal `noise`."""
    return mean + jnp.exp(log_std) * noise


def noise(u: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """The standard-normal noise `(u - mean) / std` that makes `u` from `mean` and `log_std`."""
    return (u - mean) * jnp.exp(-log_std)


def log_prob(u: jax.Array, mean: jax.Array, log_std: jax.Array, squash: bool = False
             ) -> jax.Array:
    """Log density of the action made from the pre-squash sample `u`; shape `[...]`."""
    per_dim = -0.5 * noise(u, mean, log_std) ** 2 - log_std - 0.5 * _LOG_2PI
    if squash:
        per_dim = per_dim - _log_tanh_jacobian(u)
    return jnp.sum(per_dim, axis=-1)


def _log_tanh_jacobian(u: jax.Array) -> jax.Array:
    # log(1 - tanh(u)^2), written stably: 2 * (log 2 - u - softplus(-2u)).
    return 2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u))


def entropy(log_std: jax.Array, u: jax.Array | None = None) -> jax.Array:
    """Entropy of the diagonal Gaussian; shape `log_std.shape[:-1]` (or `u.shape[:-1]`).

    Without `u`, the closed-form entropy of the (pre-squash) Gaussian. With a pre-squash
    sample `u`, the one-sample estimate of the entropy of the squashed action `tanh(u)`:
    the Gaussian entropy plus `sum log(1 - tanh(u)^2)`. For a gradient through the sample,
    pass a reparameterised one (`mean + exp(log_std) * noise`).
    """
    per_dim = log_std + 0.5 * (1.0 + _LOG_2PI)
    if u is not None:
        per_dim = per_dim + _log_tanh_jacobian(u)
    return jnp.sum(per_dim, axis=-1)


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
