"""Every registered Brax env, on both backends, through our wrapper stack (CPU, small batch).

One compiled program per env and backend: reset a batch of 2 slots and step it 7 times with
zero actions under an episode limit of 3. Zero actions keep every task healthy for 7 steps,
so the only episode ends are the two time limits, and the test pins the whole pattern: the
ends are truncations, the step after an end is not an end (Brax's envs that cannot terminate
pass the incoming `done` through, which once made every step after the first time limit an
end), and the kept final observation is the episode's last, not the next episode's first.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppo_jax import environments

# Brax's `fast` is its own speed-test stub: no physics, no backends.
NAMES = [name for name in environments.brax_env_names() if name != "fast"]
# About 40 s or more each on this project's 2-core CPU (measured with other tests running
# beside them); `-m "not slow"` leaves them out of a quick run, CI runs them all.
SLOW = {("ant", "generalized"), ("humanoid", "generalized"), ("pusher", "generalized"),
        ("ant", "mjx"), ("halfcheetah", "mjx"), ("hopper", "mjx"), ("humanoid", "mjx"),
        ("humanoidstandup", "mjx"), ("pusher", "mjx")}
CASES = [pytest.param(name, backend, marks=[pytest.mark.slow] if (name, backend) in SLOW
                      else [], id=f"{name}-{backend}")
         for name in NAMES for backend in ("generalized", "mjx")]
LIMIT, STEPS, SLOTS = 3, 7, 2
ENDS = np.array([0, 0, 1, 0, 0, 1, 0], np.float32)  # the 3rd and 6th steps


@functools.cache
def _rollout(name: str, backend: str):
    env = environments.make_env(f"brax/{name}", backend=backend, episode_length=LIMIT,
                                reset="cached")

    @jax.jit
    def run(key):
        state = jax.vmap(env.reset)(jax.random.split(key, SLOTS))
        action = jnp.zeros((SLOTS, env.action_size))

        def one(state, _):
            state = jax.vmap(env.step)(state, action)
            return state, (state.obs, state.done, state.info["truncation"],
                           state.info["final_obs"], state.info["steps"], state.reward)

        return state, jax.lax.scan(one, state, None, length=STEPS)[1]

    return env, run(jax.random.key(0))


@pytest.mark.filterwarnings("ignore::UserWarning", "ignore::DeprecationWarning")  # Brax's
@pytest.mark.parametrize("name, backend", CASES)
def test_brax_env_steps_through_the_wrappers(name, backend):
    try:
        env, (start, (obs, done, truncation, final_obs, steps, reward)) = _rollout(name, backend)
    except (NotImplementedError, ValueError) as error:  # a backend this env does not offer
        pytest.skip(f"{name} on {backend}: {error}")
    assert obs.shape == (STEPS, SLOTS, env.observation_size)
    assert start.obs.shape == (SLOTS, env.observation_size)
    for values in (obs, final_obs, reward):
        assert np.all(np.isfinite(np.asarray(values)))
    for slot in range(SLOTS):
        np.testing.assert_array_equal(done[:, slot], ENDS)
        np.testing.assert_array_equal(truncation[:, slot], ENDS)
        np.testing.assert_array_equal(steps[:, slot], [1, 2, 0, 1, 2, 0, 1])
    ended = ENDS > 0
    # Where an episode did not end, the final observation is the observation itself ...
    np.testing.assert_array_equal(final_obs[~ended], obs[~ended])
    # ... and where it ended, the observation is the fresh start, not the final one.
    assert not np.allclose(final_obs[ended], obs[ended])


@functools.cache
def _fields_rollout(name: str, backend: str, reset: str, fields: str):
    env = environments.make_env(f"brax/{name}", backend=backend, episode_length=LIMIT,
                                reset=reset, reset_fields=fields)

    @jax.jit
    def run(key):
        reset_key, act_key = jax.random.split(key)
        state = jax.vmap(env.reset)(jax.random.split(reset_key, SLOTS))

        def one(state, step_key):
            state = jax.vmap(env.step)(state, environments.random_actions(env, step_key, SLOTS))
            return state, (state.obs, state.reward, state.done, state.info["final_obs"])

        return jax.lax.scan(one, state, jax.random.split(act_key, STEPS))[1]

    return env, run(jax.random.key(3))


@pytest.mark.filterwarnings("ignore::UserWarning", "ignore::DeprecationWarning")  # Brax's
@pytest.mark.parametrize("reset", ["random", "cached"])
@pytest.mark.parametrize("name, backend", [
    ("inverted_pendulum", "generalized"), ("inverted_pendulum", "mjx"),
    pytest.param("hopper", "mjx", marks=pytest.mark.slow)])
def test_needed_reset_fields_step_as_all(name, backend, reset):
    """Restarting only the physics fields later steps read gives the observations, rewards
    and dones of restarting them all, across two episode ends under random actions."""
    env, needed = _fields_rollout(name, backend, reset, "needed")
    _, every = _fields_rollout(name, backend, reset, "all")
    assert np.sum(np.asarray(needed[2])) == 2 * SLOTS  # both slots end two episodes
    for a, b in zip(needed, every, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
    mask = env.restart_mask()
    assert len(mask) == len(jax.tree.leaves(env.reset(jax.random.key(0)).pipeline_state))
    if backend == "mjx":  # MJX recomputes most of its Data every step
        assert 0 < sum(mask) < len(mask) / 2
