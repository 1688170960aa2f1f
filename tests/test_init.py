"""The orthogonal initialisation: the same draw as flax's, without LAPACK's batched QR (which
deadlocks XLA's CPU thread pool when two run at once, see `networks.householder_q`)."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppo_jax import PPOConfig
from ppo_jax.networks import householder_q, make_networks, orthogonal


@pytest.mark.parametrize("shape", [(3, 64), (64, 64), (64, 1), (244, 64), (64, 17), (1, 1)])
def test_orthogonal_matches_flax_for_the_same_key(shape):
    for seed in range(3):
        key = jax.random.PRNGKey(seed)
        ours = orthogonal(np.sqrt(2.0))(key, shape)
        flax_init = nn.initializers.orthogonal(np.sqrt(2.0))(key, shape)
        assert ours.shape == shape and ours.dtype == jnp.float32
        np.testing.assert_allclose(ours, flax_init, atol=1e-4)
        q = ours / np.sqrt(2.0)
        gram = q.T @ q if shape[0] >= shape[1] else q @ q.T
        np.testing.assert_allclose(gram, np.eye(min(shape)), atol=1e-5)


def test_householder_q_factors_a_matrix_with_a_non_negative_r_diagonal():
    a = jax.random.normal(jax.random.PRNGKey(1), (7, 4))
    q = householder_q(a)
    r = q.T @ a
    np.testing.assert_allclose(q @ r, a, atol=1e-5)
    np.testing.assert_allclose(np.tril(r, -1), 0.0, atol=1e-5)
    assert np.all(np.diag(r) > 0)


def test_vmapped_init_calls_no_lapack_kernel():
    networks = make_networks(PPOConfig(env="pendulum"), action_dim=1)
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    compiled = jax.jit(jax.vmap(lambda key: networks.init(key, 3))).lower(keys).compile()
    assert 'custom_call_target="lapack' not in compiled.as_text()
    # The check sees LAPACK where flax's initialiser is used.
    flax_init = jax.jit(jax.vmap(lambda key: nn.initializers.orthogonal()(key, (64, 64))))
    assert 'custom_call_target="lapack' in flax_init.lower(keys).compile().as_text()
