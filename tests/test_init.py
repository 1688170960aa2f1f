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


def _dot_algorithms(hlo: str) -> list[str]:
    """The algorithm of every dot_general in a lowered module ('-' where none is named)."""
    return [line.split("lhs_precision_type = ")[1].split(",")[0] if "algorithm" in line
            else "-" for line in hlo.splitlines() if "stablehlo.dot_general" in line]


def test_network_precision_names_the_algorithm_of_every_product_forward_and_backward():
    from ppo_jax.networks import GaussianPolicy, ValueNetwork
    value = ValueNetwork(precision="BF16_BF16_F32")
    policy = GaussianPolicy(action_dim=1)
    obs = jnp.ones((5, 3))
    value_params = value.init(jax.random.key(0), obs)
    policy_params = policy.init(jax.random.key(0), obs)

    def value_loss(params):
        return jnp.sum(value.apply(params, obs) ** 2)

    def policy_loss(params):
        mean, log_std = policy.apply(params, obs)
        return jnp.sum(mean ** 2) + jnp.sum(log_std)

    value_dots = _dot_algorithms(jax.jit(jax.grad(value_loss)).lower(value_params).as_text())
    policy_dots = _dot_algorithms(jax.jit(jax.grad(policy_loss)).lower(policy_params).as_text())
    # 3 layers: 3 forward products, 3 weight gradients, 2 input gradients.
    assert value_dots == ["bf16"] * 8, value_dots
    assert policy_dots == ["-"] * 8, policy_dots
    # The same parameters as the default network: the field changes the products only.
    default = ValueNetwork().init(jax.random.key(0), obs)
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(jnp.array_equal(a, b)),
                                     value_params, default))


def test_network_precision_is_checked_by_name_and_left_at_float32_on_the_cpu():
    with pytest.raises(ValueError, match="^value_precision: got 'bf16'; choose one of"):
        PPOConfig(value_precision="bf16")
    networks = make_networks(PPOConfig(policy_precision="TF32_TF32_F32",
                                       value_precision="BF16_BF16_F32"), action_dim=1)
    expected = "default" if jax.default_backend() == "cpu" else "BF16_BF16_F32"
    assert networks.value.precision == expected


def test_training_with_bfloat16_products_chosen_runs_on_the_cpu():
    # A single env's step: the one-row products XLA's CPU backend refuses these algorithms
    # for, had they been kept.
    from ppo_jax import init, make_update_step
    config = PPOConfig(env="pendulum", num_envs=1, unroll_length=16, num_minibatches=2,
                       num_epochs=2, policy_precision="BF16_BF16_F32",
                       value_precision="BF16_BF16_F32")
    state, metrics = make_update_step(config)(init(config, jax.random.key(0)))
    assert np.isfinite(float(metrics["total_loss"]))
    assert abs(float(metrics["first_ratio"]) - 1) < 1e-6


def test_network_precision_a_backend_refuses_is_a_one_line_error_naming_the_field(
        monkeypatch):
    # Off the CPU the algorithm is tried on a small product first; stand in for a GPU that
    # refuses it with the CPU's own refusal of TF32.
    from ppo_jax import networks
    monkeypatch.setattr(networks.jax, "default_backend", lambda: "gpu")
    with pytest.raises(ValueError, match=r"^policy_precision: 'TF32_TF32_F32' is not "
                       r"supported on this backend \(gpu\): ") as err:
        networks.network_precision("policy_precision", "TF32_TF32_F32")
    assert "\n" not in str(err.value)
    assert networks.network_precision("value_precision", "F32_F32_F32") == "F32_F32_F32"


def _dot_operand_types(hlo: str) -> list[str]:
    """The element type of every dot_general's operands in a lowered module ('bf16', 'f32')."""
    return [line.split("tensor<")[1].split(">")[0].split("x")[-1]
            for line in hlo.splitlines() if "stablehlo.dot_general" in line]


@pytest.mark.parametrize("std", ["fixed", "state"])
def test_bfloat16_hidden_layers_keep_float32_parameters_outputs_and_gradients(std):
    from ppo_jax.networks import GaussianPolicy, ValueNetwork
    obs = jax.random.normal(jax.random.key(1), (64, 5))
    value32, value16 = (ValueNetwork((32, 32), "silu", dtype=d) for d in ("float32", "bfloat16"))
    policy16 = GaussianPolicy(2, (32, 32), std=std, dtype="bfloat16")
    params = value32.init(jax.random.key(0), obs)
    # The dtype changes the computation only: the same parameters from the same key.
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(jnp.array_equal(a, b)), params,
                                     value16.init(jax.random.key(0), obs)))
    assert {a.dtype for a in jax.tree.leaves(params)} == {jnp.dtype(jnp.float32)}
    exact, rounded = value32.apply(params, obs), value16.apply(params, obs)
    assert rounded.dtype == jnp.float32 and rounded.shape == (64,)
    error = float(jnp.max(jnp.abs(exact - rounded)))
    assert 0 < error < 0.05 * float(jnp.max(jnp.abs(exact))), error  # bfloat16: ~3 digits

    def loss(p):
        return jnp.mean(value16.apply(p, obs) ** 2)

    grads = jax.grad(loss)(params)
    assert {g.dtype for g in jax.tree.leaves(grads)} == {jnp.dtype(jnp.float32)}
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree.leaves(grads))
    # Hidden products in bfloat16 forward and backward; the output layer's in float32.
    dots = _dot_operand_types(jax.jit(jax.grad(loss)).lower(params).as_text())
    assert dots.count("bf16") == 5 and dots.count("f32") == 3, dots  # fwd 2+1, bwd 3+2
    policy_params = policy16.init(jax.random.key(0), obs)
    mean, log_std = policy16.apply(policy_params, obs)
    assert mean.dtype == log_std.dtype == jnp.float32


def test_network_dtype_is_checked_by_name_and_refuses_a_float32_algorithm():
    with pytest.raises(ValueError, match="^value_dtype: got 'bf16'; choose one of: float32, "
                       "bfloat16, auto$"):
        PPOConfig(value_dtype="bf16")
    with pytest.raises(ValueError, match="^policy_precision: must be 'default' with "
                       "policy_dtype='bfloat16'"):
        PPOConfig(policy_dtype="bfloat16", policy_precision="TF32_TF32_F32")
    networks = make_networks(PPOConfig(policy_dtype="bfloat16", value_dtype="bfloat16"), 1)
    assert networks.policy.dtype == networks.value.dtype == "bfloat16"


def test_auto_network_dtype_is_bfloat16_on_an_accelerator_and_float32_on_the_cpu(monkeypatch):
    import ppo_jax
    config = ppo_jax.make_config("brax_ant")  # the preset's value net: "auto"
    assert (config.policy_dtype, config.value_dtype) == ("float32", "auto")
    assert make_networks(config, 8).value.dtype == "float32"  # this CPU
    for platform in ("gpu", "tpu"):
        monkeypatch.setattr(jax, "default_backend", lambda platform=platform: platform)
        networks = make_networks(config, 8)
        assert (networks.policy.dtype, networks.value.dtype) == ("float32", "bfloat16")
    # Named dtypes are themselves on every platform.
    assert make_networks(PPOConfig(value_dtype="float32"), 1).value.dtype == "float32"
    with pytest.raises(ValueError, match="^value_precision: must be 'default' with "
                       "value_dtype='auto'"):
        PPOConfig(value_dtype="auto", value_precision="BF16_BF16_F32")


def test_training_with_bfloat16_networks_runs_and_starts_at_ratio_one():
    from ppo_jax import init, make_update_step
    config = PPOConfig(env="pendulum", num_envs=4, unroll_length=16, num_minibatches=2,
                       num_epochs=2, policy_dtype="bfloat16", value_dtype="bfloat16")
    state, metrics = make_update_step(config)(init(config, jax.random.key(0)))
    assert np.isfinite(float(metrics["total_loss"]))
    # The same bfloat16 policy collected the batch and scores it: the first ratio is 1.
    assert abs(float(metrics["first_ratio"]) - 1) < 1e-6
    assert {a.dtype for a in jax.tree.leaves(state.params)} == {jnp.dtype(jnp.float32)}
