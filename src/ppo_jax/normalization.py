"""Running mean and variance as a pure `init` / `update` pair (for observations and returns).

The statistics are merged batch by batch with Chan et al.'s parallel formula, so a batch of
any size updates them exactly as feeding its elements one at a time would.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class RunningStats(NamedTuple):
    """Count, mean and sum of squared deviations (M2) over everything seen so far."""

    count: jax.Array  # float32 scalar
    mean: jax.Array   # [*shape]
    m2: jax.Array     # [*shape]

    @property
    def variance(self) -> jax.Array:
        return self.m2 / jnp.maximum(self.count, 1.0)


def init(shape: tuple[int, ...] = ()) -> RunningStats:
    """Empty statistics for values of `shape`."""
    return RunningStats(jnp.zeros((), jnp.float32), jnp.zeros(shape, jnp.float32),
                        jnp.zeros(shape, jnp.float32))


def update(stats: RunningStats, batch: jax.Array, mask: jax.Array | None = None
           ) -> RunningStats:
    """Merges `batch` `[..., *shape]` (all leading axes are samples) into `stats`.

    `mask` (shaped like the leading axes) selects the samples to include (1) or skip (0),
    e.g. to leave out non-finite observations.
    """
    shape = stats.mean.shape
    batch = jnp.reshape(batch, (-1,) + shape).astype(jnp.float32)
    weights = (jnp.ones(batch.shape[:1], jnp.float32) if mask is None
               else jnp.reshape(mask, (-1,)).astype(jnp.float32))
    weights = jnp.reshape(weights, (-1,) + (1,) * len(shape))
    batch = jnp.where(weights > 0, batch, 0.0)
    batch_count = jnp.sum(weights)
    batch_mean = jnp.sum(weights * batch, axis=0) / jnp.maximum(batch_count, 1.0)
    batch_m2 = jnp.sum(weights * (batch - batch_mean) ** 2, axis=0)
    total = stats.count + batch_count
    delta = batch_mean - stats.mean
    safe_total = jnp.maximum(total, 1.0)
    mean = stats.mean + delta * batch_count / safe_total
    m2 = stats.m2 + batch_m2 + delta**2 * stats.count * batch_count / safe_total
    return RunningStats(total, mean, m2)


def normalize(stats: RunningStats, x: jax.Array, clip: float | None = None,
              eps: float = 1e-8) -> jax.Array:
    """(x - mean) / std, optionally clipped to [-clip, clip]; identity before any data."""
    std = jnp.sqrt(stats.variance + eps)
    seen = stats.count > 0
    y = jnp.where(seen, (x - stats.mean) / std, x)
    return y if clip is None else jnp.clip(y, -clip, clip)


def scale(stats: RunningStats, x: jax.Array, eps: float = 1e-8) -> jax.Array:
    """x / std (no centring), the reward-scaling transform; identity before any data."""
    return jnp.where(stats.count > 0, x / jnp.sqrt(stats.variance + eps), x)
