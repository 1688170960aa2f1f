"""Diagonal Gaussian log-probabilities, entropy and KL against scipy and numerical checks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from ppo_jax import distributions

RNG = np.random.default_rng(0)
MEAN = RNG.normal(size=(6, 3))
LOG_STD = RNG.uniform(-1.0, 0.7, size=(6, 3))
U = MEAN + np.exp(LOG_STD) * RNG.normal(size=(6, 3)) * 1.5


def _f32(x):
    return jnp.asarray(x, jnp.float32)


def test_log_prob_matches_scipy():
    log_prob = distributions.log_prob(_f32(U), _f32(MEAN), _f32(LOG_STD))
    expected = stats.norm.logpdf(U, MEAN, np.exp(LOG_STD)).sum(axis=-1)
    assert log_prob.shape == (6,)
    np.testing.assert_allclose(log_prob, expected, rtol=1e-5, atol=1e-5)


def test_log_prob_broadcasts_a_state_independent_log_std():
    log_std = LOG_STD[0]
    log_prob = distributions.log_prob(_f32(U), _f32(MEAN), _f32(log_std))
    expected = stats.norm.logpdf(U, MEAN, np.exp(log_std)[None]).sum(axis=-1)
    np.testing.assert_allclose(log_prob, expected, rtol=1e-5, atol=1e-5)


def test_squashed_log_prob_is_change_of_variables():
    u = np.clip(U, -4.0, 4.0)  # where 1 - tanh(u)^2 is still accurate in float64 directly
    log_prob = distributions.log_prob(_f32(u), _f32(MEAN), _f32(LOG_STD), squash=True)
    expected = (stats.norm.logpdf(u, MEAN, np.exp(LOG_STD))
                - np.log(1.0 - np.tanh(u) ** 2)).sum(axis=-1)
    np.testing.assert_allclose(log_prob, expected, rtol=1e-5, atol=1e-4)


def test_squashed_log_prob_is_finite_for_large_u():
    u = _f32([[30.0], [-30.0]])
    log_prob = distributions.log_prob(u, _f32([[0.0], [0.0]]), _f32([0.0]), squash=True)
    assert np.all(np.isfinite(np.asarray(log_prob)))


def _integral_over_actions(mean, log_std, squash):
    """Integral over a in (-1, 1) of exp(log_prob(atanh(a))), by 400-point Gauss-Legendre."""
    nodes, weights = np.polynomial.legendre.leggauss(400)
    u = np.arctanh(nodes)[:, None]
    log_prob = distributions.log_prob(_f32(u), jnp.full((len(u), 1), mean, jnp.float32),
                                      jnp.full((1,), log_std, jnp.float32), squash=squash)
    return float(np.sum(weights * np.exp(np.asarray(log_prob, np.float64))))


@pytest.mark.parametrize("mean,log_std", [(0.3, 0.0), (-0.5, -0.7), (1.0, 0.3)])
def test_squashed_density_integrates_to_one(mean, log_std):
    assert _integral_over_actions(mean, log_std, squash=True) == pytest.approx(1.0, abs=2e-3)
    # Without the Jacobian term the same integral is not 1: the check can fail.
    assert abs(_integral_over_actions(mean, log_std, squash=False) - 1.0) > 0.05


def test_entropy_matches_closed_form():
    entropy = distributions.entropy(_f32(LOG_STD))
    expected = stats.norm(scale=np.exp(LOG_STD)).entropy().sum(axis=-1)
    assert entropy.shape == (6,)
    np.testing.assert_allclose(entropy, expected, rtol=1e-5, atol=1e-5)
    closed = np.sum(LOG_STD + 0.5 * np.log(2 * np.pi * np.e), axis=-1)
    np.testing.assert_allclose(entropy, closed, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("case", range(3))
def test_kl_matches_monte_carlo(case):
    rng = np.random.default_rng(10 + case)
    dim = 3
    mean_p, mean_q = rng.normal(size=dim), rng.normal(size=dim)
    log_std_p, log_std_q = rng.uniform(-0.5, 0.5, dim), rng.uniform(-0.5, 0.5, dim)
    analytic = float(distributions.kl(_f32(mean_p), _f32(log_std_p), _f32(mean_q),
                                      _f32(log_std_q)))
    n = 400_000
    x = mean_p + np.exp(log_std_p) * rng.normal(size=(n, dim))
    log_ratio = (stats.norm.logpdf(x, mean_p, np.exp(log_std_p))
                 - stats.norm.logpdf(x, mean_q, np.exp(log_std_q))).sum(axis=-1)
    estimate = log_ratio.mean()
    standard_error = log_ratio.std() / np.sqrt(n)
    assert abs(analytic - estimate) < 4.0 * standard_error + 1e-5
    # KL is not symmetric; the order (p = old, q = new) matters and is the one documented.
    reverse = float(distributions.kl(_f32(mean_q), _f32(log_std_q), _f32(mean_p),
                                     _f32(log_std_p)))
    assert abs(reverse - estimate) > 4.0 * standard_error


def test_kl_zero_for_identical_and_positive_otherwise():
    kl_same = distributions.kl(_f32(MEAN), _f32(LOG_STD), _f32(MEAN), _f32(LOG_STD))
    assert kl_same.shape == (6,)
    np.testing.assert_allclose(kl_same, 0.0, atol=1e-6)
    kl_diff = distributions.kl(_f32(MEAN), _f32(LOG_STD), _f32(MEAN + 0.1), _f32(LOG_STD))
    # Equal stds: KL = sum (dm / s)^2 / 2.
    np.testing.assert_allclose(kl_diff, np.sum(0.5 * (0.1 / np.exp(LOG_STD)) ** 2, axis=-1),
                               rtol=1e-4)


def test_sample_has_the_right_moments():
    mean = _f32(np.full((100_000, 2), [0.5, -1.0]))
    log_std = _f32([np.log(0.3), np.log(2.0)])
    u = np.asarray(distributions.sample(jax.random.key(0), mean, log_std))
    assert u.shape == (100_000, 2)
    np.testing.assert_allclose(u.mean(0), [0.5, -1.0], atol=0.03)
    np.testing.assert_allclose(u.std(0), [0.3, 2.0], rtol=0.02)


def test_to_action():
    u = _f32([-3.0, 0.2, 5.0])
    np.testing.assert_allclose(distributions.to_action(u, True), np.tanh([-3.0, 0.2, 5.0]),
                               rtol=1e-6)
    np.testing.assert_array_equal(distributions.to_action(u, False), u)
