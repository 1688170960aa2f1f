"""The state-dependent std option (policy_std="state"), Brax's kernel init and the sampled
squashed entropy: the policy head, log-probabilities, KL, entropy, configs, learning, and a
saved policy."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.scipy.stats import norm

import ppo_jax
from ppo_jax import distributions, evaluate, losses, normalization, runner
from ppo_jax.networks import MLP, GaussianPolicy, make_networks

OBS = jax.random.normal(jax.random.PRNGKey(3), (7, 5)) * 2.0
ACTION_DIM = 3
STATE_POLICY = GaussianPolicy(ACTION_DIM, (16, 16), "swish", math.log(math.log(2.0) + 0.001),
                              "state", 0.001, "lecun_uniform")
TINY = dict(env="pendulum", episode_length=10, num_envs=4, unroll_length=16,
            num_minibatches=2, num_epochs=2, policy_hidden=(8, 8), value_hidden=(8, 8),
            total_steps=4 * 16 * 3, learning_rate=3e-3)


def _params(policy=STATE_POLICY, seed=0):
    return policy.init(jax.random.PRNGKey(seed), OBS)


def _head_outputs(policy, params, obs):
    """The raw [mean, pre-softplus scale] outputs of the policy MLP, applied on their own."""
    mlp = MLP(policy.hidden, 2 * policy.action_dim, policy.activation, 0.01, policy.kernel_init)
    return mlp.apply({"params": params["params"]["MLP_0"]}, obs)


def test_state_std_is_softplus_of_the_second_head_plus_min_std():
    params = _params()
    mean, log_std = STATE_POLICY.apply(params, OBS)
    raw = _head_outputs(STATE_POLICY, params, OBS)
    assert mean.shape == log_std.shape == (7, ACTION_DIM)
    np.testing.assert_allclose(mean, raw[:, :ACTION_DIM], rtol=1e-6)
    np.testing.assert_allclose(np.exp(log_std), np.log1p(np.exp(raw[:, ACTION_DIM:])) + 0.001,
                               rtol=1e-5)
    assert float(jnp.std(log_std, axis=0).max()) > 0  # it depends on the state


def test_initial_std_is_exp_init_log_std_and_brax_bias_is_zero():
    params = _params()
    bias = params["params"]["MLP_0"]["Dense_2"]["bias"]
    np.testing.assert_allclose(bias, 0.0, atol=1e-6)  # softplus(0) + 0.001 = exp(init_log_std)
    policy = GaussianPolicy(ACTION_DIM, (16, 16), "swish", math.log(0.3), "state", 0.001)
    _, log_std = policy.apply(_params(policy), OBS)
    np.testing.assert_allclose(np.exp(log_std), 0.3, rtol=0.05)  # 0.01-scaled head


def test_std_never_falls_below_min_std():
    params = _params()
    head = params["params"]["MLP_0"]["Dense_2"]
    low = jax.tree.map(lambda x: x, params)
    low["params"]["MLP_0"]["Dense_2"] = {"kernel": head["kernel"],
                                         "bias": head["bias"] - 200.0}
    _, log_std = STATE_POLICY.apply(low, OBS)
    std = np.exp(np.asarray(log_std, np.float64))
    assert np.all(np.isfinite(log_std))
    np.testing.assert_allclose(std, 0.001, rtol=1e-5)  # softplus(-200) = 0
    _, log_std = STATE_POLICY.apply(params, OBS * 1e3)  # any input, any output
    assert np.all(np.exp(np.asarray(log_std, np.float64)) >= 0.001 * (1 - 1e-6))


def test_state_log_prob_matches_jax_scipy_with_the_tanh_correction():
    params = _params()
    mean, log_std = STATE_POLICY.apply(params, OBS)
    raw = _head_outputs(STATE_POLICY, params, OBS)
    std = jax.nn.softplus(raw[:, ACTION_DIM:]) + 0.001
    u = mean + std * jax.random.normal(jax.random.PRNGKey(4), mean.shape) * 1.5
    gaussian = jnp.sum(norm.logpdf(u, raw[:, :ACTION_DIM], std), axis=-1)
    squashed = gaussian - jnp.sum(jnp.log(1.0 - jnp.tanh(u) ** 2), axis=-1)
    np.testing.assert_allclose(distributions.log_prob(u, mean, log_std), gaussian, rtol=1e-5)
    np.testing.assert_allclose(distributions.log_prob(u, mean, log_std, squash=True), squashed,
                               rtol=1e-4)


def test_state_kl_is_zero_for_identical_params_and_positive_otherwise():
    p, q = STATE_POLICY.apply(_params(seed=0), OBS), STATE_POLICY.apply(_params(seed=1), OBS)
    same = distributions.kl(*p, *p)
    other = distributions.kl(*p, *q)
    assert same.shape == other.shape == (7,)
    np.testing.assert_allclose(same, 0.0, atol=1e-6)
    assert np.all(np.asarray(other) > 1e-6)


def _squashed_entropy_by_quadrature(mean, std):
    """-int p_y log p_y dy of y = tanh(u), u ~ N(mean, std^2), on a fine grid of u."""
    u = np.linspace(mean - 12 * std, mean + 12 * std, 400_001)
    log_pu = -0.5 * ((u - mean) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi)
    log_py = log_pu - np.log1p(-np.tanh(u) ** 2)
    return -np.trapezoid(np.exp(log_pu) * log_py, u)


@pytest.mark.parametrize("mean,std", [(0.0, 0.7), (0.8, 1.5), (-0.3, 0.2)])
def test_sampled_entropy_estimates_the_squashed_entropy(mean, std):
    noise = jax.random.normal(jax.random.PRNGKey(5), (200_000, 1))
    means, log_stds = jnp.full((1,), mean), jnp.full((1,), math.log(std))
    u = distributions.sample_from_noise(noise, means, log_stds)
    estimate = float(jnp.mean(distributions.entropy(log_stds, u)))
    exact = _squashed_entropy_by_quadrature(mean, std)
    assert abs(estimate - exact) < 0.01, (estimate, exact)
    closed = float(distributions.entropy(log_stds))  # the pre-squash entropy is larger
    assert closed > exact + 0.05


def _minibatch(policy, params, key):
    mean, log_std = policy.apply(params, OBS)
    log_std = jnp.broadcast_to(log_std, mean.shape)
    u = distributions.sample(key, mean, log_std)
    advantages = jax.random.normal(jax.random.fold_in(key, 1), (7,))
    return losses.Minibatch(OBS, u, distributions.log_prob(u, mean, log_std, True), mean,
                            log_std, jnp.zeros(7), advantages, jnp.ones(7))


def test_ppo_loss_sampled_entropy_reuses_the_stored_noise():
    config = ppo_jax.PPOConfig(**TINY, squash=True, policy_std="state",
                               entropy_estimate="sample", init_log_std=-0.5)
    networks = make_networks(config, ACTION_DIM)
    params = networks.init(jax.random.PRNGKey(0), 5)
    batch = _minibatch(networks.policy, params.policy, jax.random.PRNGKey(6))
    hyper = config.hyperparams()
    _, metrics = losses.ppo_loss(params, batch, hyper, jnp.float32(1.0), networks=networks,
                                 config=config)
    # At the params that drew the batch, the reparameterised sample is the stored action.
    expected = jnp.mean(distributions.entropy(batch.old_log_stds, batch.raw_actions))
    np.testing.assert_allclose(metrics["entropy"], expected, rtol=1e-5)
    gaussian = config.replace(entropy_estimate="gaussian")
    _, plain = losses.ppo_loss(params, batch, hyper, jnp.float32(1.0), networks=networks,
                               config=gaussian)
    np.testing.assert_allclose(plain["entropy"], jnp.mean(distributions.entropy(
        batch.old_log_stds)), rtol=1e-5)
    assert float(plain["entropy"]) > float(metrics["entropy"])
    # The entropy bonus reaches the std head.
    grads = jax.grad(lambda p: losses.ppo_loss(p, batch, hyper, jnp.float32(1.0),
                                               networks=networks, config=config)[0])(params)
    head_bias = grads.policy["params"]["MLP_0"]["Dense_2"]["bias"]
    assert np.all(np.abs(np.asarray(head_bias[ACTION_DIM:])) > 0)


# ---------------------------------------------------------------------------------------
# Configs.


@pytest.mark.parametrize("changes,field", [
    (dict(policy_std="learned"), "policy_std"),
    (dict(policy_std=None), "policy_std"),
    (dict(min_std=0.0), "min_std"),
    (dict(min_std=-1e-3), "min_std"),
    (dict(min_std=float("nan")), "min_std"),
    (dict(min_std="small"), "min_std"),
    (dict(policy_std="state", min_std=0.5, init_log_std=math.log(0.4)), "init_log_std"),
    (dict(kernel_init="xavier"), "kernel_init"),
    (dict(entropy_estimate="exact"), "entropy_estimate"),
])
def test_bad_new_fields_give_one_line_value_errors(changes, field):
    with pytest.raises(ValueError) as info:
        ppo_jax.PPOConfig(**{**TINY, **changes})
    message = str(info.value)
    assert message.startswith(f"{field}:") and "\n" not in message, message


def test_paper_presets_keep_the_fixed_std_and_brax_presets_use_brax_s_policy():
    for name, preset in ppo_jax.PRESETS.items():
        config = ppo_jax.make_config(name)
        if name.startswith("brax_"):
            assert (config.policy_std, config.kernel_init, config.entropy_estimate) == (
                "state", "lecun_uniform", "sample"), name
            assert math.isclose(math.exp(config.init_log_std), math.log(2.0) + 0.001)
            # Brax's advantages, normaliser order, observations and resets (issue 3).
            assert config.recompute_advantages and config.obs_stats_update == "before", name
            assert config.reset == "cached" and config.obs_clip >= 1e6, name
            assert config.unroll_length % config.gae_segment_length == 0, name
        else:
            assert "policy_std" not in preset and "kernel_init" not in preset, name
            assert (config.policy_std, config.kernel_init, config.entropy_estimate) == (
                "fixed", "orthogonal", "gaussian"), name


def test_old_config_dicts_load_with_today_s_defaults():
    data = ppo_jax.PPOConfig(**TINY).to_dict()
    for name in ("policy_std", "min_std", "kernel_init", "entropy_estimate"):
        data.pop(name)
    config = ppo_jax.PPOConfig.from_dict(data)
    assert config == ppo_jax.PPOConfig(**TINY)


# ---------------------------------------------------------------------------------------
# Learning and a saved policy.


def test_state_std_learns_probe_target():
    """As test_ppo_clip_learns_probe_target, with Brax's policy (state std, lecun, sampled
    squashed entropy): the random start fails, the end is near the optimum 0."""
    config = ppo_jax.PPOConfig(env="probe_target", num_envs=16, unroll_length=20,
                               num_minibatches=4, num_epochs=4, learning_rate=1e-2,
                               gamma=0.9, total_steps=16 * 20 * 40, policy_hidden=(16, 16),
                               value_hidden=(16, 16), squash=True, policy_std="state",
                               kernel_init="lecun_uniform", entropy_estimate="sample",
                               entropy_coef=1e-3)
    train = jax.jit(ppo_jax.make_train(config))
    returns, stds = [], []
    for seed in range(3):
        _, metrics = train(jax.random.key(seed))
        returns.append(np.asarray(metrics["episode_return"]))
        stds.append(np.asarray(metrics["policy_std"]))
    returns = np.stack(returns)
    assert np.all(returns[:, 0] < -4.0), returns[:, 0]
    final = returns[:, -5:].mean(axis=1)
    assert np.all(final > -0.5), final
    assert np.all(np.stack(stds)[:, -1] < np.stack(stds)[:, 0])  # the std shrinks


def test_saved_state_std_policy_loads_and_matches_the_live_one(tmp_path):
    config = ppo_jax.PPOConfig(**{**TINY, "total_steps": 4 * 16 * 4, "checkpoint_every": 2},
                               squash=True, policy_std="state", kernel_init="lecun_uniform",
                               entropy_estimate="sample")
    out = tmp_path / "run"
    result = runner.train_and_log(config, out, quiet=True, tensorboard=False)
    assert result.status == "finished"
    networks = make_networks(config, 1)
    obs = jax.random.normal(jax.random.PRNGKey(7), (32, 3)) * 3.0
    policy = ppo_jax.load_policy(out)
    actions = np.asarray(policy(obs))
    stats = result.state.obs_stats
    normalized = normalization.normalize(stats, obs, config.obs_clip)
    mean, log_std = networks.policy.apply(result.state.params.policy, normalized)
    assert log_std.shape == (32, 1)
    np.testing.assert_allclose(actions, 2.0 * np.tanh(mean), rtol=1e-5, atol=1e-6)
    key = jax.random.PRNGKey(8)
    sampled = np.asarray(ppo_jax.load_policy(out, deterministic=False)(obs, key))
    u = distributions.sample(key, mean, log_std)
    np.testing.assert_allclose(sampled, 2.0 * np.tanh(u), rtol=1e-5, atol=1e-6)


@pytest.mark.filterwarnings("ignore::UserWarning", "ignore::DeprecationWarning")  # Brax's
def test_brax_inverted_pendulum_preset_with_state_std_balances():
    """The brax_inverted_pendulum preset (state std and the rest of Brax's policy), shrunk to
    128 envs for a CPU: the deterministic policy balances for the whole 1000 steps."""
    config = ppo_jax.make_config("brax_inverted_pendulum", backend="mjx", num_envs=128,
                                 unroll_length=40, num_minibatches=8, total_steps=20 * 128 * 40,
                                 policy_hidden=(32, 32), value_hidden=(64, 64),
                                 learning_rate=3e-3, eval_episodes=16)
    assert config.policy_std == "state"
    step = ppo_jax.make_update_step(config)
    evaluator = evaluate.make_evaluator(config)
    state = ppo_jax.init(config, jax.random.key(0))
    first = float(evaluator(state.params, state.obs_stats, jax.random.key(1))["returns"].mean())
    for _ in range(config.num_iterations):
        state, _ = step(state)
    final = float(evaluator(state.params, state.obs_stats, jax.random.key(2))["returns"].mean())
    assert first < 500 and final >= 900, (first, final)
