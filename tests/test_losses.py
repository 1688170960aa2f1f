"""Surrogate objectives, the value loss and the adaptive KL rule against hand computations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ppo_jax

EPS = 0.2
# Ratios inside and outside [0.8, 1.2] on both sides, with positive and negative advantages.
RATIOS = np.array([1.0, 1.1, 1.5, 0.5, 1.5, 0.5, 0.9, 1.3], np.float64)
ADVANTAGES = np.array([2.0, -1.0, 1.0, 1.0, -2.0, -1.0, 0.5, 3.0], np.float64)
OLD_LOG_PROB = np.array([-1.0, -0.5, -2.0, -0.3, -1.2, -0.7, -0.1, -3.0], np.float64)
LOG_PROB = OLD_LOG_PROB + np.log(RATIOS)
KL = np.array([0.01, 0.02, 0.3, 0.4, 0.25, 0.5, 0.0, 0.1], np.float64)


def _f32(x):
    return jnp.asarray(x, jnp.float32)


def _hand_clip_terms():
    """min(r A, clip(r) A), element by element, written out case by case."""
    terms = []
    for r, a in zip(RATIOS, ADVANTAGES, strict=True):
        clipped = min(max(r, 1 - EPS), 1 + EPS)
        terms.append(min(r * a, clipped * a))
    return np.array(terms)


def test_hand_clip_terms_are_as_intended():
    # The fixed example above, evaluated by eye: guards the hand computation itself.
    np.testing.assert_allclose(_hand_clip_terms(),
                               [2.0, -1.1, 1.2, 0.5, -3.0, -0.8, 0.45, 3.6])


@pytest.mark.parametrize("objective,expected", [
    ("pg", -np.mean(LOG_PROB * ADVANTAGES)),
    ("cpi", -np.mean(RATIOS * ADVANTAGES)),
    ("clip", -np.mean(_hand_clip_terms())),
])
def test_policy_loss_matches_hand_value(objective, expected):
    loss = ppo_jax.policy_loss(_f32(LOG_PROB), _f32(OLD_LOG_PROB), _f32(ADVANTAGES),
                               objective=objective, clip_eps=EPS)
    assert float(loss) == pytest.approx(expected, rel=1e-5, abs=1e-6)


@pytest.mark.parametrize("beta", [0.0, 0.3, 3.0])
def test_kl_penalty_loss_matches_hand_value(beta):
    loss = ppo_jax.policy_loss(_f32(LOG_PROB), _f32(OLD_LOG_PROB), _f32(ADVANTAGES),
                               objective="kl", kl=_f32(KL), beta=beta)
    expected = -np.mean(RATIOS * ADVANTAGES - beta * KL)
    assert float(loss) == pytest.approx(expected, rel=1e-5, abs=1e-6)


@pytest.mark.parametrize("beta", [0.0, 0.5])
def test_clip_kl_loss_matches_hand_value(beta):
    loss = ppo_jax.policy_loss(_f32(LOG_PROB), _f32(OLD_LOG_PROB), _f32(ADVANTAGES),
                               objective="clip_kl", clip_eps=EPS, kl=_f32(KL), beta=beta)
    expected = -np.mean(_hand_clip_terms() - beta * KL)
    assert float(loss) == pytest.approx(expected, rel=1e-5, abs=1e-6)


def test_clip_kl_specialises_to_cpi_clip_and_kl():
    def loss(objective, clip_eps, beta):
        return float(ppo_jax.policy_loss(_f32(LOG_PROB), _f32(OLD_LOG_PROB), _f32(ADVANTAGES),
                                         objective=objective, clip_eps=clip_eps, kl=_f32(KL),
                                         beta=beta))

    inf = jnp.float32(jnp.inf)
    assert loss("clip_kl", inf, 0.0) == pytest.approx(loss("cpi", EPS, 0.0), rel=1e-6)
    assert loss("clip_kl", EPS, 0.0) == pytest.approx(loss("clip", EPS, 0.0), rel=1e-6)
    assert loss("clip_kl", inf, 2.0) == pytest.approx(loss("kl", EPS, 2.0), rel=1e-6)
    with pytest.raises(ValueError):
        ppo_jax.policy_loss(_f32(LOG_PROB), _f32(OLD_LOG_PROB), _f32(ADVANTAGES),
                            objective="clip_kl")


def test_clip_eps_changes_the_clip_loss():
    losses = [float(ppo_jax.policy_loss(_f32(LOG_PROB), _f32(OLD_LOG_PROB), _f32(ADVANTAGES),
                                        objective="clip", clip_eps=e)) for e in (0.1, 0.2, 0.6)]
    assert len(set(losses)) == 3


def test_clip_gradient_is_zero_where_the_min_picks_the_clipped_term():
    def loss_fn(log_prob):
        return ppo_jax.policy_loss(log_prob, _f32(OLD_LOG_PROB), _f32(ADVANTAGES),
                                   objective="clip", clip_eps=EPS)

    grad = np.asarray(jax.grad(loss_fn)(_f32(LOG_PROB)))
    n = len(RATIOS)
    for i, (r, a) in enumerate(zip(RATIOS, ADVANTAGES, strict=True)):
        clipped_side = (a > 0 and r > 1 + EPS) or (a < 0 and r < 1 - EPS)
        if clipped_side:
            assert grad[i] == 0.0, i
        else:
            # d/dlogp of -(r A)/n = -r A / n: the unclipped term is active.
            assert grad[i] == pytest.approx(-r * a / n, rel=1e-5), i


def test_kl_requires_kl():
    with pytest.raises(ValueError):
        ppo_jax.policy_loss(_f32(LOG_PROB), _f32(OLD_LOG_PROB), _f32(ADVANTAGES),
                            objective="kl")


@pytest.mark.parametrize("objective", ["pg", "cpi", "clip", "kl", "clip_kl"])
def test_mismatched_shapes_are_refused(objective):
    # [8] against [8, 1] would broadcast to [8, 8] and average the wrong products.
    column = _f32(ADVANTAGES)[:, None]
    with pytest.raises(ValueError, match=r"log_prob \(8,\), advantages \(8, 1\)"):
        ppo_jax.policy_loss(_f32(LOG_PROB), _f32(OLD_LOG_PROB), column, objective=objective,
                            kl=_f32(LOG_PROB) * 0)


@pytest.mark.parametrize("objective", ["kl", "clip_kl"])
def test_mismatched_kl_shape_is_refused(objective):
    with pytest.raises(ValueError, match=r"kl \(4,\)"):
        ppo_jax.policy_loss(_f32(LOG_PROB), _f32(OLD_LOG_PROB), _f32(ADVANTAGES),
                            objective=objective, kl=_f32(LOG_PROB)[:4])


def test_unknown_objective_names_the_choices():
    with pytest.raises(ValueError, match="objective") as info:
        ppo_jax.policy_loss(_f32(LOG_PROB), _f32(OLD_LOG_PROB), _f32(ADVANTAGES),
                            objective="trpo")
    for name in ("pg", "cpi", "clip", "kl"):
        assert name in str(info.value)


D_TARG = 0.01


@pytest.mark.parametrize("kl_mean,factor", [
    (D_TARG / 1.5, 1.0),
    (D_TARG * 1.5, 1.0),
    (D_TARG / 1.5 * (1 - 1e-4), 0.5),
    (D_TARG * 1.5 * (1 + 1e-4), 2.0),
    (D_TARG / 1.5 * (1 + 1e-4), 1.0),
    (D_TARG * 1.5 * (1 - 1e-4), 1.0),
    (D_TARG, 1.0),
    (0.0, 0.5),
    (1.0, 2.0),
])
def test_adapt_kl_beta_thresholds(kl_mean, factor):
    beta = 0.7
    new_beta = float(ppo_jax.adapt_kl_beta(beta, kl_mean, D_TARG))
    assert new_beta == pytest.approx(beta * factor, rel=1e-6)


def test_adapt_kl_beta_exact_thresholds_in_float32():
    target = jnp.float32(D_TARG)
    for kl_mean in (target / 1.5, target * 1.5):
        assert float(ppo_jax.adapt_kl_beta(jnp.float32(2.0), kl_mean, target)) == 2.0


def test_adapt_kl_beta_is_jittable_and_vmappable():
    kls = jnp.array([0.0, D_TARG, 1.0], jnp.float32)
    betas = jax.jit(jax.vmap(lambda k: ppo_jax.adapt_kl_beta(1.0, k, D_TARG)))(kls)
    np.testing.assert_allclose(betas, [0.5, 1.0, 2.0])


VALUES = np.array([1.0, 2.0, 0.5, -1.0, 3.0], np.float64)
RETURNS = np.array([1.5, 0.0, 0.5, 1.0, 2.9], np.float64)
OLD_VALUES = np.array([1.4, 1.0, 0.0, -1.1, 2.0], np.float64)


def test_value_loss_plain_by_hand():
    loss = ppo_jax.value_loss(_f32(VALUES), _f32(RETURNS))
    expected = 0.5 * np.mean((VALUES - RETURNS) ** 2)
    assert float(loss) == pytest.approx(expected, rel=1e-6)


def test_value_loss_clipped_by_hand():
    clip = 0.3
    expected_terms = []
    for v, ret, old in zip(VALUES, RETURNS, OLD_VALUES, strict=True):
        clipped_v = old + min(max(v - old, -clip), clip)
        expected_terms.append(max((v - ret) ** 2, (clipped_v - ret) ** 2))
    expected = 0.5 * np.mean(expected_terms)
    loss = ppo_jax.value_loss(_f32(VALUES), _f32(RETURNS), _f32(OLD_VALUES), clip)
    assert float(loss) == pytest.approx(expected, rel=1e-6)
    # The example does clip: the clipped loss is strictly larger than the plain one here.
    assert expected > 0.5 * np.mean((VALUES - RETURNS) ** 2)
    # Old values but no clip range: the plain loss.
    plain = ppo_jax.value_loss(_f32(VALUES), _f32(RETURNS), _f32(OLD_VALUES), None)
    assert float(plain) == pytest.approx(0.5 * np.mean((VALUES - RETURNS) ** 2), rel=1e-6)
