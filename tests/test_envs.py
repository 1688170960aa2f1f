"""Tests for the project's own environments (ppo_jax.envs)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Env, State
from ppo_jax.envs import PURE_JAX_ENVS as ENVS
from ppo_jax.envs import make

ENV_NAMES = sorted(ENVS)
BATCH = 8


def _gym_pendulum_step(theta: float, theta_dot: float, torque: float):
    """Gym Pendulum-v1's step, written out in float64 NumPy."""
    g, m, length, dt = 10.0, 1.0, 1.0, 0.05
    u = np.clip(torque, -2.0, 2.0)
    wrapped = ((theta + np.pi) % (2 * np.pi)) - np.pi
    cost = wrapped**2 + 0.1 * theta_dot**2 + 0.001 * u**2
    angular_acceleration = 3 * g / (2 * length) * np.sin(theta) + 3.0 / (m * length**2) * u
    new_theta_dot = np.clip(theta_dot + angular_acceleration * dt, -8.0, 8.0)
    new_theta = theta + new_theta_dot * dt
    obs = np.array([np.cos(new_theta), np.sin(new_theta), new_theta_dot])
    return obs, -cost


def _episode_return(env: Env, key: jax.Array, policy) -> float:
    """Sum of rewards until termination or the default time limit."""
    step = jax.jit(env.step)
    state = jax.jit(env.reset)(key)
    total = 0.0
    for _ in range(env.default_episode_length):
        state = step(state, policy(state.obs))
        total += float(state.reward)
        if state.done:
            break
    return total


def test_pendulum_matches_gym_step_by_step():
    env = make("pendulum")
    step = jax.jit(env.step)
    state = jax.jit(env.reset)(jax.random.key(0))
    # Wider than the torque bound, so Gym's clipping is exercised too.
    torques = np.random.default_rng(0).uniform(-3.0, 3.0, size=env.default_episode_length)
    for torque in torques:
        obs = np.asarray(state.obs, np.float64)
        # The observation fixes theta modulo 2 pi, which is all the dynamics depend on.
        expected_obs, expected_reward = _gym_pendulum_step(
            math.atan2(obs[1], obs[0]), obs[2], torque
        )
        state = step(state, jnp.array([torque], jnp.float32))
        np.testing.assert_allclose(state.obs, expected_obs, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(state.reward, expected_reward, rtol=1e-5, atol=1e-5)
        assert float(state.done) == 0.0


def test_pendulum_reset_ranges():
    env = make("pendulum")
    states = jax.vmap(env.reset)(jax.random.split(jax.random.key(1), 2000))
    obs = np.asarray(states.obs)
    np.testing.assert_allclose(obs[:, 0] ** 2 + obs[:, 1] ** 2, 1.0, rtol=1e-5)
    assert np.all(np.abs(obs[:, 2]) <= 1.0)
    theta = np.arctan2(obs[:, 1], obs[:, 0])
    # Both ranges are covered, not only respected.
    assert theta.min() < -3.0 and theta.max() > 3.0
    assert obs[:, 2].min() < -0.95 and obs[:, 2].max() > 0.95
    assert env.default_episode_length == 200
    assert env.action_range == (-2.0, 2.0)


def _fallen(obs: np.ndarray) -> bool:
    return abs(obs[0]) > 2.4 or abs(obs[2]) > 12 * math.pi / 180


@pytest.mark.parametrize("push", [1.0, -1.0])
def test_cartpole_terminates_when_pushed_one_way(push: float):
    env = make("cartpole")
    step = jax.jit(env.step)
    state = jax.jit(env.reset)(jax.random.key(2))
    assert np.all(np.abs(np.asarray(state.obs)) <= 0.05)
    steps_survived = 0
    for _ in range(env.default_episode_length):
        state = step(state, jnp.array([push], jnp.float32))
        steps_survived += 1
        assert float(state.reward) == 1.0
        assert bool(state.done) == _fallen(np.asarray(state.obs))
        if state.done:
            break
    assert state.done, "cart-pole never fell under a constant push"
    # A constant push tips the pole within a second or so, the other way.
    assert steps_survived < 100
    assert np.sign(state.obs[2]) == -push


def test_cartpole_terminates_at_the_cart_limit():
    env = make("cartpole")
    state = env.reset(jax.random.key(3))
    step = jax.jit(env.step)
    # Pole upright and still; the cart drifts at 1 m/s, 0.02 m a step.
    near_edge = state.replace(pipeline_state=jnp.array([2.37, 1.0, 0.0, 0.0], jnp.float32))
    inside = step(near_edge, jnp.zeros(1))
    assert float(inside.obs[0]) == pytest.approx(2.39)
    assert float(inside.done) == 0.0
    outside = step(inside, jnp.zeros(1))
    assert float(outside.obs[0]) == pytest.approx(2.41)
    assert float(outside.done) == 1.0
    assert float(outside.reward) == 1.0


def test_cartpole_terminates_at_the_angle_limit():
    env = make("cartpole")
    state = env.reset(jax.random.key(4))
    limit = 12 * math.pi / 180
    just_inside = state.replace(pipeline_state=jnp.array([0.0, 0.0, limit - 0.01, 0.0]))
    assert float(env.step(just_inside, jnp.zeros(1)).done) == 0.0
    # theta_dot = 1 rad/s adds 0.02 rad in one step.
    crossing = state.replace(pipeline_state=jnp.array([0.0, 0.0, limit - 0.01, 1.0]))
    assert float(env.step(crossing, jnp.zeros(1)).done) == 1.0


@pytest.mark.parametrize("name", ENV_NAMES)
def test_env_contract_under_jit_and_vmap(name: str):
    env = make(name)
    assert isinstance(env, Env)
    assert env.backend == "jax"
    assert isinstance(env.observation_size, int) and isinstance(env.action_size, int)
    assert isinstance(env.default_episode_length, int) and env.default_episode_length >= 1
    low, high = env.action_range
    assert low < high

    reset = jax.jit(jax.vmap(env.reset))
    step = jax.jit(jax.vmap(env.step))
    state = reset(jax.random.split(jax.random.key(5), BATCH))
    assert isinstance(state, State)
    actions = jax.random.uniform(
        jax.random.key(6), (20, BATCH, env.action_size), jnp.float32, 2 * low, 2 * high
    )
    for t in range(actions.shape[0] + 1):
        assert state.obs.shape == (BATCH, env.observation_size)
        assert state.reward.shape == (BATCH,) and state.done.shape == (BATCH,)
        for array in (state.obs, state.reward, state.done):
            assert array.dtype == jnp.float32
            assert np.all(np.isfinite(array))
        assert np.all((state.done == 0.0) | (state.done == 1.0))
        if t < actions.shape[0]:
            state = step(state, actions[t])

    single = jax.jit(env.reset)(jax.random.key(7))
    assert single.obs.shape == (env.observation_size,)
    assert single.reward.shape == () and single.done.shape == ()
    assert float(single.done) == 0.0
    after = jax.jit(env.step)(single, jnp.zeros(env.action_size, jnp.float32))
    assert after.obs.shape == (env.observation_size,)
    assert after.reward.shape == () and after.done.shape == ()
    # One compiled step serves the reset state and the stepped state alike.
    assert jax.tree.structure(after) == jax.tree.structure(single)


@pytest.mark.parametrize("name", ENV_NAMES)
def test_actions_outside_range_are_clipped(name: str):
    env = make(name)
    low, high = env.action_range
    step = jax.jit(env.step)
    state = env.reset(jax.random.key(8))
    for bound in (low, high):
        huge = jnp.full(env.action_size, 1e6 * np.sign(bound), jnp.float32)
        at_bound = jnp.full(env.action_size, bound, jnp.float32)
        clipped, exact = step(state, huge), step(state, at_bound)
        for a, b in zip(jax.tree.leaves(clipped), jax.tree.leaves(exact), strict=True):
            np.testing.assert_array_equal(a, b)


def test_probe_bandit_optimum():
    env = make("probe_bandit")
    key = jax.random.key(9)
    assert _episode_return(env, key, lambda obs: jnp.array([0.5])) == 0.0
    assert _episode_return(env, key, lambda obs: jnp.array([-0.5])) == pytest.approx(-1.0)
    state = env.step(env.reset(key), jnp.array([0.5]))
    assert float(state.done) == 1.0
    np.testing.assert_array_equal(state.obs, [1.0])


def test_probe_target_optimum_needs_the_observation():
    env = make("probe_target")
    keys = jax.random.split(jax.random.key(10), 4)
    targets = jax.vmap(env.reset)(keys).obs[:, 0]
    assert len(set(np.asarray(targets).tolist())) == len(keys)  # reset really draws c
    for key in keys:
        assert _episode_return(env, key, lambda obs: obs) == 0.0
        # Ignoring the observation costs 10 c^2.
        blind = _episode_return(env, key, lambda obs: jnp.zeros(1))
        c = float(env.reset(key).obs[0])
        assert blind == pytest.approx(-10 * c**2, rel=1e-5)
        assert blind < 0.0


def test_probe_value_pays_one_per_step_whatever_the_action():
    env = make("probe_value")
    key = jax.random.key(11)
    for action in (-1.0, 0.0, 1.0):
        returns = _episode_return(env, key, lambda obs, a=action: jnp.array([a]))
        assert returns == env.default_episode_length == 20


def test_make_unknown_name_lists_choices():
    with pytest.raises(ValueError, match="'nope'") as info:
        make("nope")
    for name in ENVS:
        assert name in str(info.value)
