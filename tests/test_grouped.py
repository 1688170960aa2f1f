"""`make_grouped_train`: runs with different SGD phases sharing one rollout per iteration."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ppo_jax

BASE = ppo_jax.PPOConfig(env="pendulum", episode_length=10, num_envs=4, unroll_length=16,
                         num_minibatches=2, num_epochs=2, policy_hidden=(8, 8),
                         value_hidden=(8, 8), learning_rate=3e-3, total_steps=3 * 64)
PPO = dataclasses.replace(BASE, objective="clip_kl", clip_eps=0.2, kl_beta=0.0)
A2C = dataclasses.replace(BASE, objective="pg", num_epochs=1, num_minibatches=1)


def _keys(*seeds):
    return jnp.stack([jax.random.PRNGKey(seed) for seed in seeds])


def test_each_group_computes_what_it_would_alone():
    ppo_keys, a2c_keys = _keys(0, 1, 2), _keys(0, 4)
    betas = jnp.asarray([0.0, 1.0, 3.0], jnp.float32)
    grouped = jax.jit(ppo_jax.make_grouped_train([PPO, A2C]))
    (ppo_states, ppo_metrics), (a2c_states, a2c_metrics) = grouped(
        [ppo_keys, a2c_keys], kl_betas=[betas, None])
    alone_ppo = jax.jit(jax.vmap(ppo_jax.make_train(PPO), in_axes=(0, None, 0)))(
        ppo_keys, None, betas)
    alone_a2c = jax.jit(jax.vmap(ppo_jax.make_train(A2C)))(a2c_keys)
    for (states, metrics), (alone_states, alone_metrics) in [
            ((ppo_states, ppo_metrics), alone_ppo), ((a2c_states, a2c_metrics), alone_a2c)]:
        assert metrics["total_loss"].shape == alone_metrics["total_loss"].shape
        for name in ("total_loss", "kl_final", "episode_return_sum", "episodes", "kl_beta"):
            np.testing.assert_allclose(metrics[name], alone_metrics[name], rtol=1e-4,
                                       atol=1e-5, err_msg=name)
        for got, want in zip(jax.tree.leaves(states.params),
                             jax.tree.leaves(alone_states.params), strict=True):
            np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
    # Lane 0 of each group starts from the same key and sees the same first rollout, yet
    # the groups learn differently: four clipped steps an iteration against one pg step.
    np.testing.assert_array_equal(ppo_metrics["reward_mean"][0, 0],
                                  a2c_metrics["reward_mean"][0, 0])
    ppo_leaf = jax.tree.leaves(ppo_states.params)[0][0]
    a2c_leaf = jax.tree.leaves(a2c_states.params)[0][0]
    assert not np.allclose(ppo_leaf, a2c_leaf)


@pytest.mark.parametrize("change, field", [(dict(num_envs=8), "num_envs"),
                                           (dict(unroll_length=8), "unroll_length"),
                                           (dict(env="cartpole"), "env"),
                                           (dict(flat_optimizer=True), "flat_optimizer")])
def test_groups_must_share_the_rollout(change, field):
    with pytest.raises(ValueError, match=f"group 1 differs from group 0 in {field}"):
        ppo_jax.make_grouped_train([PPO, dataclasses.replace(A2C, **change)])


def test_one_key_stack_per_group():
    train = ppo_jax.make_grouped_train([PPO, A2C])
    with pytest.raises(ValueError, match="2 groups but 1 key stacks"):
        train([_keys(0)])
