"""GAE and Monte-Carlo returns against plain Python loops written from DESIGN.md."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ppo_jax

T, B = 37, 5


def _reference_gae(rewards, values, bootstrap_values, terminations, truncations, gamma, lam):
    """DESIGN.md's formulas, one (t, b) element at a time, in float64."""
    num_steps, num_envs = rewards.shape
    advantages = np.zeros((num_steps, num_envs))
    for b in range(num_envs):
        next_advantage = 0.0
        for t in reversed(range(num_steps)):
            delta = (rewards[t, b] + gamma * (1.0 - terminations[t, b]) * bootstrap_values[t, b]
                     - values[t, b])
            ended = terminations[t, b] > 0 or truncations[t, b] > 0
            next_advantage = delta + gamma * lam * (0.0 if ended else 1.0) * next_advantage
            advantages[t, b] = next_advantage
    return advantages, advantages + values


def _reference_rewards_to_go(rewards, dones, gamma):
    num_steps, num_envs = rewards.shape
    returns = np.zeros((num_steps, num_envs))
    for b in range(num_envs):
        running = 0.0
        for t in reversed(range(num_steps)):
            if dones[t, b]:
                running = 0.0
            running = rewards[t, b] + gamma * running
            returns[t, b] = running
    return returns


def _random_batch(seed):
    rng = np.random.default_rng(seed)
    rewards = rng.normal(size=(T, B)).astype(np.float32)
    values = rng.normal(size=(T, B)).astype(np.float32)
    bootstrap_values = rng.normal(size=(T, B)).astype(np.float32)
    terminations = (rng.random((T, B)) < 0.15).astype(np.float32)
    truncations = (rng.random((T, B)) < 0.15).astype(np.float32)
    # Both flags at once somewhere in the middle, and every combination at t = T-1.
    terminations[10, 0] = truncations[10, 0] = 1.0
    terminations[T - 1, :] = [1.0, 0.0, 1.0, 0.0, 0.0]
    truncations[T - 1, :] = [0.0, 1.0, 1.0, 0.0, 0.0]
    # A long uncut stretch in one column, so that lambda really compounds there.
    terminations[:, 4] = truncations[:, 4] = 0.0
    return rewards, values, bootstrap_values, terminations, truncations


@pytest.fixture(scope="module")
def batch():
    return _random_batch(0)


@pytest.mark.parametrize("gamma,lam", [(0.99, 0.95), (0.9, 0.0), (0.8, 1.0), (1.0, 1.0),
                                       (0.0, 0.7), (1.0, 0.5)])
def test_gae_matches_python_loop(batch, gamma, lam):
    adv, ret = ppo_jax.gae(*batch, gamma=gamma, lam=lam)
    expected_adv, expected_ret = _reference_gae(*[x.astype(np.float64) for x in batch],
                                                gamma, lam)
    assert adv.shape == ret.shape == (T, B)
    np.testing.assert_allclose(adv, expected_adv, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ret, expected_ret, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("unroll", [3, True])
def test_unroll_changes_speed_only(batch, unroll):
    looped = ppo_jax.gae(*batch, gamma=0.97, lam=0.9)
    unrolled = ppo_jax.gae(*batch, gamma=0.97, lam=0.9, unroll=unroll)
    for a, b in zip(looped, unrolled, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
    # ... and the knob reaches the scan.
    programs = [str(jax.make_jaxpr(lambda *x, u=u: ppo_jax.gae(*x, gamma=0.97, lam=0.9,
                                                                unroll=u))(*batch))
                for u in (1, unroll)]
    assert programs[0] != programs[1]


def test_returns_are_advantages_plus_values(batch):
    adv, ret = ppo_jax.gae(*batch, gamma=0.97, lam=0.9)
    np.testing.assert_allclose(ret, np.asarray(adv) + batch[1], rtol=1e-6, atol=1e-6)


def test_gamma_zero_gives_one_step_td(batch):
    rewards, values, _, _, _ = batch
    adv, _ = ppo_jax.gae(*batch, gamma=0.0, lam=0.95)
    np.testing.assert_allclose(adv, rewards - values, rtol=1e-6, atol=1e-6)


def _advantage_change(batch, t, b, *, terminated, truncated, gamma=0.9, lam=0.8):
    rewards, values, bootstrap_values, terminations, truncations = (x.copy() for x in batch)
    terminations[t, b], truncations[t, b] = float(terminated), float(truncated)
    adv, _ = ppo_jax.gae(rewards, values, bootstrap_values, terminations, truncations,
                         gamma=gamma, lam=lam)
    bootstrap_values[t, b] += 3.0
    adv2, _ = ppo_jax.gae(rewards, values, bootstrap_values, terminations, truncations,
                          gamma=gamma, lam=lam)
    return np.asarray(adv2) - np.asarray(adv)


def test_truncated_step_bootstraps_from_bootstrap_values(batch):
    t, b = 20, 1
    change = _advantage_change(batch, t, b, terminated=False, truncated=True)
    np.testing.assert_allclose(change[t, b], 0.9 * 3.0, rtol=1e-5)
    # Nothing outside (t, b) uses the bootstrap value of a truncated step... except the steps
    # before t in the same episode, which see it through the recursion.
    mask = np.zeros_like(change, dtype=bool)
    mask[: t + 1, b] = True
    assert np.all(change[~mask] == 0.0)


def test_terminated_step_ignores_bootstrap_values(batch):
    for truncated in (False, True):
        change = _advantage_change(batch, 20, 1, terminated=True, truncated=truncated)
        assert np.all(change == 0.0)


def test_truncation_at_last_step_bootstraps(batch):
    change = _advantage_change(batch, T - 1, 3, terminated=False, truncated=True)
    np.testing.assert_allclose(change[T - 1, 3], 0.9 * 3.0, rtol=1e-5)
    # Not truncated at T-1 either: the batch end still bootstraps (next advantage 0).
    change = _advantage_change(batch, T - 1, 3, terminated=False, truncated=False)
    np.testing.assert_allclose(change[T - 1, 3], 0.9 * 3.0, rtol=1e-5)


def test_truncation_cuts_the_recursion(batch):
    """A reward after a truncation must not leak into the advantage before it."""
    rewards, values, bootstrap_values, terminations, truncations = (x.copy() for x in batch)
    terminations[:, 2] = 0.0
    truncations[:, 2] = 0.0
    truncations[15, 2] = 1.0
    adv, _ = ppo_jax.gae(rewards, values, bootstrap_values, terminations, truncations,
                         gamma=0.9, lam=0.9)
    rewards[16, 2] += 5.0
    adv2, _ = ppo_jax.gae(rewards, values, bootstrap_values, terminations, truncations,
                          gamma=0.9, lam=0.9)
    diff = np.asarray(adv2) - np.asarray(adv)
    assert np.all(diff[:16, 2] == 0.0)
    assert diff[16, 2] == pytest.approx(5.0)


def test_gae_under_jit_and_vmap(batch):
    expected_adv, expected_ret = ppo_jax.gae(*batch, gamma=0.95, lam=0.9)

    @jax.jit
    def jitted(r, v, bv, term, trunc, gamma, lam):
        return ppo_jax.gae(r, v, bv, term, trunc, gamma=gamma, lam=lam)

    adv, ret = jitted(*batch, jnp.float32(0.95), jnp.float32(0.9))
    np.testing.assert_allclose(adv, expected_adv, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(ret, expected_ret, rtol=1e-6, atol=1e-6)

    # vmap over the batch axis of unbatched [T] inputs gives the same columns.
    per_env = jax.vmap(lambda r, v, bv, term, trunc: ppo_jax.gae(r, v, bv, term, trunc,
                                                                 gamma=0.95, lam=0.9),
                       in_axes=1, out_axes=1)
    adv, ret = per_env(*batch)
    np.testing.assert_allclose(adv, expected_adv, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(ret, expected_ret, rtol=1e-6, atol=1e-6)

    # vmap over gamma: each lane equals the reference of its own gamma.
    gammas = jnp.array([0.5, 0.99], jnp.float32)
    advs, _ = jax.jit(jax.vmap(lambda g: ppo_jax.gae(*batch, gamma=g, lam=0.9)))(gammas)
    for i, g in enumerate([0.5, 0.99]):
        ref, _ = _reference_gae(*[x.astype(np.float64) for x in batch], g, 0.9)
        np.testing.assert_allclose(advs[i], ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("bad", ["values", "bootstrap_values", "terminations", "truncations"])
def test_gae_shape_mismatch_raises(batch, bad):
    names = ["rewards", "values", "bootstrap_values", "terminations", "truncations"]
    arrays = dict(zip(names, batch, strict=True))
    arrays[bad] = arrays[bad][:-1]
    with pytest.raises(ValueError):
        ppo_jax.gae(*arrays.values(), gamma=0.9, lam=0.9)


def test_gae_scalar_input_raises():
    with pytest.raises(ValueError):
        ppo_jax.gae(1.0, 1.0, 1.0, 0.0, 0.0, gamma=0.9, lam=0.9)


@pytest.mark.parametrize("gamma", [0.0, 0.9, 1.0])
def test_rewards_to_go_matches_python_loop(gamma):
    rng = np.random.default_rng(1)
    rewards = rng.normal(size=(T, B)).astype(np.float32)
    dones = (rng.random((T, B)) < 0.2).astype(np.float32)
    dones[T - 1, 0] = 1.0
    dones[:, 1] = 0.0
    returns = ppo_jax.rewards_to_go(rewards, dones, gamma=gamma)
    expected = _reference_rewards_to_go(rewards.astype(np.float64), dones, gamma)
    np.testing.assert_allclose(returns, expected, rtol=1e-5, atol=1e-5)


def test_rewards_to_go_shape_mismatch_raises():
    with pytest.raises(ValueError):
        ppo_jax.rewards_to_go(np.zeros((T, B)), np.zeros((T, B + 1)), gamma=0.9)
