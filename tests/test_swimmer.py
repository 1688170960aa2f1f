"""The project's own MJX Swimmer: interface, reward and swimming physics (CPU)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from ppo_jax.envs.swimmer import Swimmer

BATCH = 4
GAIT_STEPS = 300
GAIT_OMEGA = 3.0  # rad/s, a period of about 2.1 s (52 env steps)
GAIT_PHASE = -np.pi / 3  # the back joint lags: a wave runs from head to tail


@pytest.fixture(scope="module")
def env():
    return Swimmer()


@pytest.fixture(scope="module")
def batched(env):
    """jit(vmap(reset)) and jit(vmap(step)), compiled once for the module."""
    return jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))


@pytest.fixture(scope="module")
def rollout(env):
    """jit(vmap(...)) of a lax.scan of a sinusoidal gait of amplitude ``amp``.

    Returns the front tip's x displacement after every step, shape [B, T].
    """

    def run(state, amp):
        x0 = state.pipeline_state.q[0]

        def body(s, t):
            phase = GAIT_OMEGA * env.dt * t
            action = amp * jnp.array([jnp.sin(phase), jnp.sin(phase + GAIT_PHASE)])
            s = env.step(s, action)
            return s, s.metrics["x_position"] - x0

        _, dx = jax.lax.scan(body, state, jnp.arange(GAIT_STEPS, dtype=jnp.float32))
        return dx

    return jax.jit(jax.vmap(run))


def test_model_and_properties(env):
    assert env.backend == "mjx"
    assert env.action_size == 2
    assert env.action_range == (-1.0, 1.0)
    assert env.default_episode_length == 1000
    assert float(env.dt) == pytest.approx(0.04)
    opt = env.sys.mj_model.opt
    assert opt.timestep == pytest.approx(0.01)
    assert opt.viscosity == pytest.approx(0.1)
    assert opt.density > 0  # the anisotropic (quadratic) drag that makes it swim
    np.testing.assert_allclose(env.sys.mj_model.actuator_gear[:, 0], [150.0, 150.0])
    np.testing.assert_allclose(env.sys.mj_model.actuator_ctrlrange, [[-1, 1], [-1, 1]])
    assert env.sys.mj_model.nq == env.sys.mj_model.nv == 5


def test_unsupported_backend_raises():
    with pytest.raises(ValueError, match="mjx"):
        Swimmer(backend="generalized")


def test_reset_step_jit_vmap(batched):
    reset, step = batched
    keys = jax.random.split(jax.random.PRNGKey(0), BATCH)
    state = reset(keys)
    assert state.obs.shape == (BATCH, 8)
    assert state.obs.dtype == jnp.float32
    assert np.all(np.isfinite(state.obs))
    # Reset noise: uniform in [-0.1, 0.1] on qpos and qvel around zero.
    q, qd = np.asarray(state.pipeline_state.q), np.asarray(state.pipeline_state.qd)
    assert np.all(np.abs(q) <= 0.1) and np.all(np.abs(qd) <= 0.1)
    assert not np.allclose(q[0], q[1])
    np.testing.assert_allclose(state.obs, np.concatenate([q[:, 2:], qd], axis=1), atol=1e-6)

    actions = jax.random.uniform(jax.random.PRNGKey(1), (BATCH, 2), minval=-1.0, maxval=1.0)
    for _ in range(3):
        state = step(state, actions)
    assert state.obs.shape == (BATCH, 8)
    assert state.obs.dtype == jnp.float32
    assert state.reward.shape == (BATCH,) and state.done.shape == (BATCH,)
    assert np.all(np.isfinite(state.obs)) and np.all(np.isfinite(state.reward))
    np.testing.assert_array_equal(state.done, 0.0)
    for name in ("x_position", "x_velocity", "reward_fwd", "reward_ctrl"):
        assert state.metrics[name].shape == (BATCH,)


def test_reward_is_forward_velocity_minus_ctrl_cost(env, batched):
    reset, step = batched
    state = reset(jax.random.split(jax.random.PRNGKey(2), BATCH))
    key = jax.random.PRNGKey(3)
    for _ in range(5):
        key, sub = jax.random.split(key)
        action = jax.random.uniform(sub, (BATCH, 2), minval=-1.0, maxval=1.0)
        x0 = np.asarray(state.pipeline_state.q[:, 0])
        state = step(state, action)
        m = {k: np.asarray(v) for k, v in state.metrics.items()}
        x_vel = (np.asarray(state.pipeline_state.q[:, 0]) - x0) / float(env.dt)
        ctrl_cost = 1e-4 * np.sum(np.square(np.asarray(action)), axis=-1)
        np.testing.assert_allclose(m["x_position"], state.pipeline_state.q[:, 0])
        np.testing.assert_allclose(m["x_velocity"], x_vel, rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(m["reward_fwd"], m["x_velocity"], rtol=1e-6)
        np.testing.assert_allclose(m["reward_ctrl"], -ctrl_cost, rtol=1e-5, atol=1e-9)
        np.testing.assert_allclose(state.reward, m["x_velocity"] - ctrl_cost, rtol=1e-5, atol=1e-6)


def test_gait_swims_forward_zero_action_does_not(env, batched, rollout):
    reset, _ = batched
    still = Swimmer(reset_noise_scale=0.0)
    noisy = reset(jax.random.split(jax.random.PRNGKey(4), BATCH))
    quiet = jax.jit(jax.vmap(still.reset))(jax.random.split(jax.random.PRNGKey(5), BATCH))

    def both(states):
        # Each start state under the gait (amp 1) and under zero action (amp 0).
        pair = jax.tree.map(lambda x: jnp.concatenate([x, x]), states)
        amps = jnp.concatenate([jnp.ones(BATCH), jnp.zeros(BATCH)])
        dx = np.asarray(rollout(pair, amps))
        return dx[:BATCH], dx[BATCH:]

    # From rest, zero action stays exactly put; the gait swims about 1 m in 300 steps.
    gait, zero = both(quiet)
    assert np.all(np.isfinite(gait))
    np.testing.assert_allclose(zero, 0.0, atol=1e-4)
    assert np.all(gait[:, -1] > 0.6), gait[:, -1]
    assert np.all(gait[:, 199] > 0.3), gait[:, 199]

    # From noisy resets the reset velocity coasts a few tenths of a metre either
    # way; the gait still goes clearly forward and further than that drift.
    gait, zero = both(noisy)
    assert np.all(gait[:, -1] > 0.6), gait[:, -1]
    assert np.all(gait[:, -1] - zero[:, -1] > 0.3), (gait[:, -1], zero[:, -1])
    assert np.mean(gait[:, -1]) > 1.5 * np.mean(np.abs(zero[:, -1]))
