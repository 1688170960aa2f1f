"""Running mean/variance against numpy on the concatenation of the batches."""

import jax
import jax.numpy as jnp
import numpy as np

from ppo_jax import normalization


def _batches(seed=0):
    rng = np.random.default_rng(seed)
    # Different sizes, offsets and scales, so a wrong merge formula shows.
    sizes = [7, 1, 30, 12]
    return [(rng.normal(size=(n, 3)) * [1.0, 5.0, 0.1] + np.array([2.0, -3.0, 100.0]) * (i + 1))
            .astype(np.float32) for i, n in enumerate(sizes)]


def test_init_is_empty():
    stats = normalization.init((3,))
    assert float(stats.count) == 0.0
    assert stats.mean.shape == stats.m2.shape == (3,)


def test_update_over_batches_equals_numpy_of_concatenation():
    batches = _batches()
    stats = normalization.init((3,))
    update = jax.jit(normalization.update)
    for batch in batches:
        stats = update(stats, batch)
    everything = np.concatenate(batches).astype(np.float64)
    assert float(stats.count) == len(everything)
    np.testing.assert_allclose(stats.mean, everything.mean(0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(stats.variance, everything.var(0), rtol=1e-4, atol=1e-5)


def test_update_flattens_leading_axes():
    batch = _batches()[2].reshape(5, 6, 3)
    stats = normalization.update(normalization.init((3,)), batch)
    flat = batch.reshape(-1, 3).astype(np.float64)
    assert float(stats.count) == 30
    np.testing.assert_allclose(stats.mean, flat.mean(0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(stats.variance, flat.var(0), rtol=1e-4, atol=1e-5)


def test_scalar_stats():
    values = np.random.default_rng(3).normal(size=(4, 9)).astype(np.float32) * 3 + 1
    stats = normalization.update(normalization.init(()), values)
    np.testing.assert_allclose(stats.mean, values.mean(), rtol=1e-5)
    np.testing.assert_allclose(stats.variance, values.astype(np.float64).var(), rtol=1e-4)


def test_masked_update_skips_masked_samples():
    batches = _batches(1)
    rng = np.random.default_rng(2)
    stats = normalization.init((3,))
    kept = []
    for i, batch in enumerate(batches):
        mask = (rng.random(len(batch)) < 0.6).astype(np.float32)
        if i == 1:
            mask[:] = 0.0  # a batch that is masked out entirely changes nothing
        poisoned = batch.copy()
        poisoned[mask == 0] = np.nan  # masked samples may be non-finite
        stats = normalization.update(stats, poisoned, mask)
        kept.append(batch[mask > 0])
    kept = np.concatenate(kept).astype(np.float64)
    assert float(stats.count) == len(kept)
    np.testing.assert_allclose(stats.mean, kept.mean(0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(stats.variance, kept.var(0), rtol=1e-4, atol=1e-5)


def test_normalize_standardises_and_clips():
    batch = _batches()[2]
    stats = normalization.update(normalization.init((3,)), batch)
    y = np.asarray(normalization.normalize(stats, batch))
    np.testing.assert_allclose(y.mean(0), 0.0, atol=1e-3)
    np.testing.assert_allclose(y.std(0), 1.0, rtol=1e-3)
    far = np.asarray(stats.mean) + 50.0 * np.sqrt(np.asarray(stats.variance))
    clipped = np.asarray(normalization.normalize(stats, far[None], clip=5.0))
    np.testing.assert_allclose(clipped, 5.0)
    low = np.asarray(stats.mean) - 50.0 * np.sqrt(np.asarray(stats.variance))
    np.testing.assert_allclose(normalization.normalize(stats, low[None], clip=5.0), -5.0)
    inside = np.asarray(stats.mean) + 2.0 * np.sqrt(np.asarray(stats.variance))
    np.testing.assert_allclose(normalization.normalize(stats, inside[None], clip=5.0), 2.0,
                               rtol=1e-4)


def test_normalize_is_identity_before_data():
    x = jnp.array([[3.0, -20.0, 0.5]])
    np.testing.assert_array_equal(normalization.normalize(normalization.init((3,)), x), x)
    np.testing.assert_array_equal(
        normalization.normalize(normalization.init((3,)), x, clip=10.0), [[3.0, -10.0, 0.5]])


def test_scale_divides_by_std_without_centring():
    values = np.random.default_rng(4).normal(size=(50,)).astype(np.float32) * 4 + 10
    stats = normalization.update(normalization.init(()), values)
    np.testing.assert_allclose(normalization.scale(stats, values),
                               values / values.astype(np.float64).std(), rtol=1e-4)
