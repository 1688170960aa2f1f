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
import logging
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_train import _CompileCounter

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


def _build_logging_compiles(build):
    jax.clear_caches()  # so that every program the build needs is compiled, and logged
    counter = _CompileCounter()  # the "Compiling jit(copy) ..." messages
    logger = logging.getLogger("jax")
    logger.addHandler(counter)
    jax.config.update("jax_log_compiles", True)
    try:
        env = build()
    finally:
        jax.config.update("jax_log_compiles", False)
        logger.removeHandler(counter)
    return env, [message.split()[1] for message in counter.messages]


@pytest.mark.filterwarnings("ignore::UserWarning", "ignore::DeprecationWarning")  # Brax's
@pytest.mark.parametrize("name, backend", [("ant", "mjx"), ("hopper", "generalized")])
def test_model_arrays_not_copied_builds_the_same_system_without_copy_programs(name, backend):
    from brax import envs as brax_envs
    from brax.io import mjcf

    def build():
        return brax_envs.get_environment(name, backend=backend)

    def fast_build():
        with environments._model_arrays_not_copied():
            return build()

    fast, fast_compiles = _build_logging_compiles(fast_build)
    assert mjcf.jp is jnp  # put back
    plain, plain_compiles = _build_logging_compiles(build)
    # Brax's own build compiles a copy per shape and dtype of its device arrays and a stage
    # per shape and dtype of its host arrays (else the block is obsolete); within the block
    # none of either.
    for program in ("jit(copy)", "jit(stage)"):
        assert program in plain_compiles, plain_compiles
        assert program not in fast_compiles, fast_compiles
    fast_leaves, fast_tree = jax.tree.flatten(fast.sys)
    plain_leaves, plain_tree = jax.tree.flatten(plain.sys)
    # The same structure (the static parts hold objects, equal but for their addresses).
    assert re.sub(" at 0x[0-9a-f]+", "", str(fast_tree)) == re.sub(
        " at 0x[0-9a-f]+", "", str(plain_tree))
    for a, b in zip(fast_leaves, plain_leaves, strict=True):
        assert type(a) is type(b)
        if isinstance(a, jax.Array):
            assert (a.shape, a.dtype, a.weak_type) == (b.shape, b.dtype, b.weak_type)
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        elif isinstance(a, np.ndarray):
            np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("name", ["brax/ant", "brax/inverted_pendulum", "brax/swimmer"])
def test_the_config_s_default_backend_is_the_one_the_env_is_built_on(name):
    """A preset's per-backend fields for a run that names no backend follow the backend the
    env is then built on: Brax's default for its envs, ours for the swimmer we provide."""
    from ppo_jax.config import _backend_of

    assert _backend_of({"env": name}) == environments.make_base_env(name).backend
    assert _backend_of({"env": name + "?backend=mjx"}) == "mjx"
    assert _backend_of({"env": "pendulum"}) is None
