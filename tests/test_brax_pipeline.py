"""`brax_pipeline`: Brax's generalized step with the contact solver's loops as while loops."""

from __future__ import annotations

import jax
import numpy as np
import pytest

import ppo_jax
from ppo_jax import brax_pipeline, environments
from ppo_jax.brax_pipeline import WHILE_LOOP_PIPELINE

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning", "ignore::DeprecationWarning")
SLOTS, STEPS = 4, 12


def _trajectory(name: str, solver_loop: str):
    """Per step of a vmapped random-action rollout: q, qd, the constraint force, obs, reward."""
    env = environments.make_base_env(name, "generalized", solver_loop)

    @jax.jit
    def run(key):
        state = jax.vmap(env.reset)(jax.random.split(key, SLOTS))

        def one(state, step_key):
            action = environments.random_actions(env, step_key, SLOTS)
            state = jax.vmap(env.step)(state, action)
            ps = state.pipeline_state
            return state, (ps.q, ps.qd, ps.qf_constraint, state.obs, state.reward)

        return jax.lax.scan(one, state, jax.random.split(jax.random.key(1), STEPS))[1]

    return env, run(jax.random.key(0))


@pytest.mark.parametrize("name", ["brax/hopper", "brax/halfcheetah"])
def test_while_loop_solver_follows_brax_own_step(name):
    scan_env, brax_run = _trajectory(name, "scan")
    while_env, ours = _trajectory(name, "while")
    assert scan_env._pipeline is not WHILE_LOOP_PIPELINE
    assert while_env._pipeline is WHILE_LOOP_PIPELINE
    # The solver has work to do: contacts push back on some step of the rollout.
    assert np.abs(np.asarray(brax_run[2])).max() > 1e-3
    names = ("q", "qd", "qf_constraint", "obs", "reward")
    for theirs, mine, what in zip(brax_run, ours, names, strict=True):
        np.testing.assert_allclose(np.asarray(mine), np.asarray(theirs), rtol=1e-5, atol=1e-5,
                                   err_msg=what)


def test_solver_loop_leaves_other_backends_and_own_envs_alone():
    # An env on the mjx backend keeps its pipeline; so does anything that is not a Brax
    # PipelineEnv (no `_pipeline` at all).
    mjx = environments.make_base_env("brax/inverted_pendulum", "mjx", "while")
    assert mjx._pipeline is not WHILE_LOOP_PIPELINE
    own = environments.make_base_env("pendulum", None, "while")
    assert getattr(own, "_pipeline", None) is None


def test_config_picks_the_solver_loop():
    config = ppo_jax.make_config(env="brax/hopper", solver_loop="while")
    assert environments.make_env_from_config(config).unwrapped._pipeline is WHILE_LOOP_PIPELINE
    assert environments.make_base_env_from_config(config)._pipeline is WHILE_LOOP_PIPELINE
    default = ppo_jax.make_config(env="brax/hopper")
    assert environments.make_base_env_from_config(default)._pipeline is not WHILE_LOOP_PIPELINE


def test_unknown_solver_loop_is_a_clear_error():
    with pytest.raises(ValueError, match="solver_loop: unknown value 'fast'; choose one of"):
        environments.make_base_env("pendulum", None, "fast")
    with pytest.raises(ValueError, match="solver_loop"):
        brax_pipeline.use_solver_loop(object(), "fast")
    with pytest.raises(ValueError, match="solver_loop"):
        ppo_jax.make_config(solver_loop="fast")
