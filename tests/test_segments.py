"""GAE over segments of the unroll (gae_segment_length) and advantages recomputed with the
current value params in every minibatch (recompute_advantages): the segment layout against a
numpy reference, the recomputing loss against the stored-advantage loss, config checks, the
command line, one compile, and learning."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_train import TINY, _random_batch, chained_steps

import ppo_jax
from ppo_jax import cli, losses, train
from ppo_jax.gae import gae, segments
from ppo_jax.networks import make_networks

GAMMA, LAM = 0.9, 0.8


def _numpy_gae(rewards, values, bootstrap, terminations, truncations):
    """GAE of one 1-D stretch of steps, written out as the recursion."""
    advantages = np.zeros_like(rewards)
    next_advantage = 0.0
    for t in reversed(range(len(rewards))):
        delta = rewards[t] + GAMMA * (1 - terminations[t]) * bootstrap[t] - values[t]
        ends = max(terminations[t], truncations[t])
        next_advantage = delta + GAMMA * LAM * (1 - ends) * next_advantage
        advantages[t] = next_advantage
    return advantages


def _gae_inputs(num_steps=12, num_envs=3, seed=0):
    rng = np.random.default_rng(seed)
    shape = (num_steps, num_envs)
    return (rng.normal(size=shape), rng.normal(size=shape), rng.normal(size=shape),
            (rng.random(shape) < 0.15).astype(np.float64),
            (rng.random(shape) < 0.15).astype(np.float64))


@pytest.mark.parametrize("length", [1, 3, 4, 12])
def test_segment_gae_is_gae_of_each_segment_on_its_own(length):
    inputs = _gae_inputs()
    num_steps, num_envs = inputs[0].shape
    advantages, returns = gae(*(segments(jnp.asarray(x, jnp.float32), length)
                                for x in inputs), gamma=GAMMA, lam=LAM)
    assert advantages.shape == (length, num_steps // length * num_envs)
    for i in range(num_steps // length):
        for b in range(num_envs):
            piece = [x[i * length:(i + 1) * length, b] for x in inputs]
            expected = _numpy_gae(*piece)
            column = i * num_envs + b
            np.testing.assert_allclose(advantages[:, column], expected, rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(returns[:, column], expected + piece[1], rtol=1e-5,
                                       atol=1e-6)


def test_whole_unroll_segments_change_nothing():
    inputs = [jnp.asarray(x, jnp.float32) for x in _gae_inputs()]
    whole = gae(*inputs, gamma=GAMMA, lam=LAM)
    segmented = gae(*(segments(x, 12) for x in inputs), gamma=GAMMA,
                        lam=LAM)
    for a, b in zip(whole, segmented, strict=True):
        np.testing.assert_array_equal(a, b)


def test_segments_reject_an_indivisible_time_axis():
    with pytest.raises(ValueError, match="segments of 5"):
        segments(jnp.zeros((12, 3)), 5)


# ---------------------------------------------------------------------------------------
# The recomputing loss.


def _config(**changes):
    return ppo_jax.PPOConfig(**{**TINY, "clip_value": True, "gamma": GAMMA,
                                "gae_lambda": LAM, **changes})


def _loss_and_grads(params, minibatch, state, networks, config):
    def loss(p):
        return losses.ppo_loss(p, minibatch, state.hyper, state.kl_beta, networks=networks,
                               config=config)

    return jax.grad(loss, has_aux=True)(params)


def _trajectory_batch(seed, length, one_cut=True):
    """A random batch that could have been collected: the next observation of a step is the
    next step's observation unless the episode ended there, and (with `one_cut`) no segment
    of `length` steps has two truncations before its last step."""
    batch = _random_batch(seed)
    truncations = batch.truncations.copy()
    if one_cut:
        for start in range(0, truncations.shape[0], length):
            inside = truncations[start:start + length - 1]
            inside[np.cumsum(inside, axis=0) > 1] = 0
    ended = np.maximum(batch.terminations, truncations)[:-1, :, None] > 0
    next_obs = batch.next_obs.copy()
    next_obs[:-1] = np.where(ended, batch.next_obs[:-1], batch.obs[1:])
    return batch._replace(truncations=truncations, next_obs=next_obs)


@pytest.mark.parametrize("length", [4, None])
def test_recomputed_loss_equals_stored_loss_while_the_value_params_are_unchanged(length):
    recompute = _config(gae_segment_length=length, recompute_advantages=True)
    stored = recompute.replace(recompute_advantages=False)
    state = ppo_jax.init(recompute, jax.random.key(0))
    state = state.replace(obs_stats=ppo_jax.normalization.update(
        state.obs_stats, jnp.asarray(_random_batch(5).obs)))  # a non-trivial normalisation
    k = length or _random_batch(1).rewards.shape[0]
    batch = _trajectory_batch(1, k)
    networks = make_networks(recompute, batch.raw_actions.shape[-1])
    samples = train.minibatch_samples(state, batch, recompute, networks)
    assert samples.obs.shape[:2] == (batch.rewards.size // k, k)  # whole segments
    minibatch = samples  # every segment: some are cut inside
    assert float(jnp.sum(minibatch.segments.truncations[:, :-1])) > 0
    grads_r, metrics_r = _loss_and_grads(state.params, minibatch, state, networks, recompute)
    grads_s, metrics_s = _loss_and_grads(state.params, minibatch, state, networks, stored)
    for name in metrics_s:
        np.testing.assert_allclose(metrics_r[name], metrics_s[name], rtol=1e-5, err_msg=name)
    # The recomputed targets are constants: no gradient flows through them.
    for a, b in zip(jax.tree.leaves(grads_r), jax.tree.leaves(grads_s), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-7)

    # Other value params: the loss recomputes with them, as a fresh GAE of theirs would.
    other = ppo_jax.init(recompute, jax.random.key(7)).params.value
    moved = state.params._replace(value=other)
    _, metrics_moved = _loss_and_grads(moved, minibatch, state, networks, recompute)
    _, metrics_kept = _loss_and_grads(moved, minibatch, state, networks, stored)
    assert abs(float(metrics_moved["value_loss"]) - float(metrics_kept["value_loss"])) > 1e-4
    fresh = train.minibatch_samples(state.replace(params=moved), batch, recompute, networks)
    values = networks.value.apply(other, fresh.obs)
    extra = networks.value.apply(other, fresh.segments.bootstrap_obs)
    next_values = losses.segment_bootstrap_values(values, extra, minibatch.segments)
    advantages, returns = losses.recompute_targets(values, next_values, minibatch.segments,
                                                   state.hyper)
    np.testing.assert_allclose(advantages, fresh.advantages, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(returns, fresh.returns, rtol=1e-5, atol=1e-6)


def test_every_step_bootstrap_recomputes_any_batch_as_a_fresh_gae():
    # next observations unrelated to the next steps' and several cuts in a segment: only
    # "every_step" recomputes these as GAE with the moved params would; "cuts" does not.
    config = _config(gae_segment_length=4, recompute_advantages=True,
                     recompute_bootstrap="every_step", clip_value=False)
    state = ppo_jax.init(config, jax.random.key(0))
    batch = _random_batch(3)
    networks = make_networks(config, batch.raw_actions.shape[-1])
    other = ppo_jax.init(config, jax.random.key(7)).params.value
    samples = train.minibatch_samples(state, batch, config, networks)
    assert samples.segments.bootstrap_obs.shape == samples.obs.shape
    results = {}
    for mode in ("every_step", "cuts"):
        mode_config = config.replace(recompute_bootstrap=mode)
        mode_samples = train.minibatch_samples(state, batch, mode_config, networks)
        moved = state.params._replace(value=other)
        _, metrics = _loss_and_grads(moved, mode_samples, state, networks, mode_config)
        results[mode] = metrics
    stored = config.replace(recompute_advantages=False)
    flat = train.minibatch_samples(state.replace(params=state.params._replace(value=other)),
                                   batch, stored, networks)
    _, expected = _loss_and_grads(state.params._replace(value=other), flat, state, networks,
                                  stored)
    for name in ("value_loss", "policy_loss", "total_loss"):
        np.testing.assert_allclose(results["every_step"][name], expected[name], rtol=1e-5,
                                   err_msg=name)
    assert abs(float(results["cuts"]["value_loss"]) - float(expected["value_loss"])) > 1e-4


def test_segment_bootstrap_values_are_the_values_of_the_true_next_observations():
    # One segment of 6 steps: terminated at 1 (its next value is multiplied by zero), cut at
    # 2 and again at 4 (a time limit under 5 steps), not ended at 5, its last step.
    obs = np.arange(6.0)[None, :, None]                     # s_t = t
    next_obs = obs + 1.0
    next_obs[0, 1], next_obs[0, 2], next_obs[0, 4] = 10.0, 20.0, 40.0  # final observations
    terminations = np.zeros((1, 6))
    terminations[0, 1] = 1.0
    truncations = np.zeros((1, 6))
    truncations[0, [2, 4]] = 1.0
    extra = losses.bootstrap_observations(jnp.swapaxes(next_obs, 0, 1),
                                          jnp.swapaxes(truncations, 0, 1))
    np.testing.assert_array_equal(np.swapaxes(extra, 0, 1)[0, :, 0], [6.0, 20.0])

    def value(x):
        return 3.0 * x[..., 0] + 1.0

    old = np.full((1, 6), -7.0)
    segment = losses.Segments(np.zeros((1, 6)), jnp.swapaxes(extra, 0, 1), terminations,
                              truncations, old)
    got = losses.segment_bootstrap_values(value(obs), value(jnp.swapaxes(extra, 0, 1)),
                                          segment)
    # V(s'_t) at every step but the second cut, which takes the collecting params' value.
    np.testing.assert_array_equal(got[0], [value(next_obs)[0, 0], value(obs)[0, 2],
                                           value(next_obs)[0, 2], value(obs)[0, 4], -7.0,
                                           value(next_obs)[0, 5]])


def test_gae_unroll_changes_speed_only():
    looped = _config(gae_segment_length=4, recompute_advantages=True)
    unrolled = looped.replace(gae_unroll=4)
    state = ppo_jax.init(looped, jax.random.key(0))
    batch = _trajectory_batch(1, 4, one_cut=False)
    networks = make_networks(looped, batch.raw_actions.shape[-1])
    samples = [train.minibatch_samples(state, batch, c, networks) for c in (looped, unrolled)]
    np.testing.assert_allclose(samples[0].advantages, samples[1].advantages, rtol=1e-6,
                               atol=1e-6)
    minibatch = jax.tree.map(lambda x: x[1:3], samples[0])
    _, metrics_l = _loss_and_grads(state.params, minibatch, state, networks, looped)
    _, metrics_u = _loss_and_grads(state.params, minibatch, state, networks, unrolled)
    for name in metrics_l:
        np.testing.assert_allclose(metrics_l[name], metrics_u[name], rtol=1e-6, err_msg=name)


# ---------------------------------------------------------------------------------------
# Config checks and the command line.


@pytest.mark.parametrize("changes,message", [
    (dict(gae_segment_length=5),
     "gae_segment_length: unroll_length = 16 does not divide into segments of 5 steps"),
    (dict(gae_segment_length=0), "gae_segment_length: must be a positive integer or None"),
    (dict(gae_segment_length=2.0), "gae_segment_length: must be a positive integer or None"),
    (dict(gae_segment_length=True), "gae_segment_length: must be a positive integer or None"),
    (dict(gae_segment_length=16, recompute_advantages=True, num_minibatches=8),
     "recompute_advantages: needs minibatches of whole segments, but the "
     "num_envs*unroll_length/segment = 4*16/16 = 4 segments do not divide into 8 minibatches"),
    (dict(recompute_advantages=True, num_envs=3, unroll_length=16, num_minibatches=4),
     "recompute_advantages: needs minibatches of whole segments"),
])
def test_invalid_segment_configs_name_the_field(changes, message):
    with pytest.raises(ValueError) as info:
        ppo_jax.PPOConfig(**{**TINY, **changes})
    assert str(info.value).startswith(message), str(info.value)
    assert "\n" not in str(info.value)


def test_ppo_update_checks_the_batch_it_is_given():
    config = _config(gae_segment_length=4, recompute_advantages=True)
    state = ppo_jax.init(config, jax.random.key(0))
    batch = jax.tree.map(lambda x: x[:6], _random_batch(0))  # 6 steps: not whole segments
    with pytest.raises(ValueError, match="gae_segment_length: unroll_length = 6"):
        ppo_jax.ppo_update(state, batch, config)


def test_command_line_flags_turn_both_on_for_brax_ant():
    args = vars(cli.build_parser().parse_args(
        ["--preset", "brax_ant", "--gae-segment-length", "5", "--recompute-advantages"]))
    preset = args.pop("preset")
    config = ppo_jax.make_config(preset, **args)
    assert config.gae_segment_length == 5 and config.recompute_advantages
    assert config.batch_size // 5 // config.num_minibatches == 2048  # Brax's batch_size
    default = ppo_jax.make_config("brax_ant")  # Brax's scheme is the preset's own now
    assert default.gae_segment_length == 5 and default.recompute_advantages
    off = vars(cli.build_parser().parse_args(["--preset", "brax_ant", "--no-recompute-advantages"]))
    off.pop("preset")
    assert not ppo_jax.make_config("brax_ant", **off).recompute_advantages


# ---------------------------------------------------------------------------------------
# One compile, and learning.


def test_recomputing_update_step_compiles_once():
    config = _config(gae_segment_length=4, recompute_advantages=True)
    step, state, compiles, metrics = chained_steps(config)
    # The compile log is the check here, not JAX's C++ dispatch cache (`_cache_size()`):
    # in the full suite, after tests/test_brax_envs.py, that cache read 0 for this step
    # while no second compile was logged (seen twice on the 2-core CPU; not investigated).
    assert compiles[0] and compiles[1] == [] and compiles[2] == [], compiles
    assert int(state.iteration) == 3
    for m in metrics:
        assert abs(float(m["first_ratio"]) - 1.0) <= 1e-6
        assert np.isfinite(float(m["total_loss"]))


def test_segments_with_recomputed_advantages_learn_probe_target():
    # As test_ppo_clip_learns_probe_target, with 64 segments of 5 steps in 4 minibatches.
    config = ppo_jax.PPOConfig(env="probe_target", num_envs=16, unroll_length=20,
                               num_minibatches=4, num_epochs=4, learning_rate=1e-2,
                               gamma=0.9, total_steps=16 * 20 * 40, policy_hidden=(16, 16),
                               value_hidden=(16, 16), gae_segment_length=5,
                               recompute_advantages=True)
    train_fn = jax.jit(jax.vmap(ppo_jax.make_train(config)))
    returns = np.asarray(train_fn(jax.random.split(jax.random.key(0), 2))[1]["episode_return"])
    assert returns.shape == (2, 40)
    assert np.all(returns[:, 0] < -4.0), returns[:, 0]
    final = returns[:, -5:].mean(axis=1)
    assert np.all(final > -0.5), final


def test_both_bootstraps_give_one_update_on_a_collected_batch():
    # A real rollout (time limits of 6 steps: cuts inside segments of 4, never two): the
    # next observation of a step is the next step's observation unless the episode ended.
    config = _config(gae_segment_length=4, recompute_advantages=True, episode_length=6,
                     reset="random")
    state = ppo_jax.init(config, jax.random.key(3))
    env = train._env(config)
    networks = make_networks(config, env.action_size)
    _, batch, _, _ = train.collect_fn(state, config, env=env, networks=networks)
    assert float(jnp.sum(batch.truncations)) > 0
    ended = jnp.maximum(batch.terminations, batch.truncations)[:-1, :, None] > 0
    assert bool(jnp.all(jnp.where(ended, True, batch.next_obs[:-1] == batch.obs[1:])))
    other = ppo_jax.init(config, jax.random.key(9)).params.value
    moved = state.replace(params=state.params._replace(value=other))
    results = []
    for mode in ("cuts", "every_step"):
        mode_config = config.replace(recompute_bootstrap=mode)
        samples = train.minibatch_samples(state, batch, mode_config, networks)
        results.append(_loss_and_grads(moved.params, samples, moved, networks, mode_config))
    for name in results[0][1]:
        np.testing.assert_allclose(results[0][1][name], results[1][1][name], rtol=1e-5,
                                   atol=1e-7, err_msg=name)
