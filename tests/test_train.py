"""The compiled PPO iteration, the SGD phase, the whole run, and config validation."""

import dataclasses
import logging

import chex
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

import ppo_jax
from ppo_jax import environments

TINY = dict(env="pendulum", episode_length=10, num_envs=4, unroll_length=16,
            num_minibatches=2, num_epochs=2, policy_hidden=(8, 8), value_hidden=(8, 8),
            total_steps=4 * 16 * 3, learning_rate=3e-3)


def _config(**changes):
    return ppo_jax.PPOConfig(**{**TINY, **changes})


def _numpy_leaves(tree):
    def to_numpy(x):
        if jnp.issubdtype(jnp.asarray(x).dtype, jax.dtypes.prng_key):
            x = jax.random.key_data(x)
        return np.asarray(x)

    return [to_numpy(x) for x in jax.tree.leaves(tree)]


def _trees_equal(a, b):
    leaves_a, leaves_b = _numpy_leaves(a), _numpy_leaves(b)
    assert len(leaves_a) == len(leaves_b)
    return all(x.shape == y.shape and np.array_equal(x, y, equal_nan=True)
               for x, y in zip(leaves_a, leaves_b, strict=True))


class _CompileCounter(logging.Handler):
    """The "Compiling ..." messages JAX logs (one as each program's lowering begins), or
    those starting with `prefix`, and the name of the thread of each."""

    def __init__(self, prefix: str = "Compiling"):
        super().__init__()
        self.prefix = prefix
        self.messages = []
        self.threads = []

    def emit(self, record):
        message = record.getMessage()
        if message.startswith(self.prefix):
            self.messages.append(message)
            self.threads.append(record.threadName)


# ---------------------------------------------------------------------------------------
# (a) the update step compiles once; (c) the first ratio of every iteration is 1.


@pytest.fixture(scope="module")
def clip_steps():
    """Three chained calls of the compiled clip step, with the compiles of each call."""
    return chained_steps(_config())


def chained_steps(config, calls=3):
    """`(step, state, compiles, metrics)` after `calls` chained calls of the compiled step
    of `config`: the last state, the compile messages and the metrics of each call."""
    step = ppo_jax.make_update_step(config)
    state = ppo_jax.init(config, jax.random.key(0))
    counter = _CompileCounter()
    logger = logging.getLogger("jax")
    logger.addHandler(counter)
    compiles, metrics = [], []
    try:
        with jax.log_compiles():
            for _ in range(calls):
                before = len(counter.messages)
                state, m = step(state)
                jax.block_until_ready(m)
                compiles.append(counter.messages[before:])
                metrics.append(m)
    finally:
        logger.removeHandler(counter)
    return step, state, compiles, metrics


def test_update_step_compiles_once(clip_steps):
    step, state, compiles, _ = clip_steps
    assert len(compiles[0]) >= 1, "the counter saw no compile at all: it does not work"
    assert compiles[1] == [] and compiles[2] == [], compiles[1:]
    assert step._cache_size() == 1
    assert int(state.iteration) == 3


def test_update_step_metrics_are_finite_scalars(clip_steps):
    _, _, _, metrics = clip_steps
    for m in metrics:
        for name in ("total_loss", "policy_loss", "value_loss", "entropy", "approx_kl",
                     "kl_final", "grad_norm", "first_ratio", "clip_fraction"):
            assert m[name].shape == ()
            assert np.isfinite(float(m[name])), name
    # Episodes of 10 steps in a 16-step unroll of 4 envs: some end every iteration.
    assert all(float(m["episodes"]) >= 4 for m in metrics)


@pytest.mark.parametrize("objective", ["clip", "pg", "cpi", "kl"])
def test_first_ratio_is_one(clip_steps, objective):
    if objective == "clip":
        metrics = clip_steps[3]
    else:
        # "kl" with a fixed beta here; the adaptive rule is tested on ppo_update below.
        config = _config(objective=objective, kl_beta=0.8)
        step = ppo_jax.make_update_step(config)
        state = ppo_jax.init(config, jax.random.key(1))
        metrics = []
        for _ in range(2):
            state, m = step(state)
            metrics.append(m)
        assert float(state.kl_beta) == pytest.approx(0.8)
    for m in metrics:
        assert abs(float(m["first_ratio"]) - 1.0) <= 1e-6
    # The ratio does move away from 1 during the epochs (else the check above is empty).
    assert any(abs(float(m["ratio_mean"]) - 1.0) > 1e-6 for m in metrics)


# ---------------------------------------------------------------------------------------
# (b) determinism; (e) jit + vmap over keys and over hyperparameters.


@pytest.fixture(scope="module")
def train_config():
    return _config()


@pytest.fixture(scope="module")
def train_fn(train_config):
    return jax.jit(ppo_jax.make_train(train_config))


@pytest.fixture(scope="module")
def run_seed0(train_fn):
    return train_fn(jax.random.key(0))


def test_same_seed_is_bitwise_identical(train_fn, run_seed0):
    again = train_fn(jax.random.key(0))
    assert _trees_equal(run_seed0, again)


def test_different_seed_differs(train_fn, run_seed0):
    other_state, other_metrics = train_fn(jax.random.key(1))
    state, metrics = run_seed0
    assert not np.array_equal(metrics["total_loss"], other_metrics["total_loss"])
    for a, b in zip(_numpy_leaves(state.params), _numpy_leaves(other_state.params), strict=True):
        assert not np.array_equal(a, b)


def test_make_train_shapes(train_config, run_seed0):
    state, metrics = run_seed0
    assert int(state.iteration) == train_config.num_iterations == 3
    for value in metrics.values():
        assert value.shape == (3,)
    np.testing.assert_allclose(metrics["first_ratio"], 1.0, atol=1e-6)


def _assert_lane_close(vmapped, lane, single):
    for a, b in zip(_numpy_leaves(vmapped), _numpy_leaves(single), strict=True):
        np.testing.assert_allclose(a[lane], b, rtol=1e-5, atol=1e-6)


@pytest.fixture(scope="module")
def vmapped_train_fn(train_config):
    """One compile serves both sweeps: keys and Hyperparams are both batched arguments."""
    return jax.jit(jax.vmap(ppo_jax.make_train(train_config)))


def _stack(*trees):
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *trees)


def test_vmap_over_keys(train_config, train_fn, run_seed0, vmapped_train_fn):
    keys = jnp.stack([jax.random.key(0), jax.random.key(1)])
    base = train_config.hyperparams()
    states, metrics = vmapped_train_fn(keys, _stack(base, base))
    for value in metrics.values():
        assert value.shape == (2, 3)
    assert not np.array_equal(metrics["total_loss"][0], metrics["total_loss"][1])
    _assert_lane_close(metrics, 0, run_seed0[1])
    _assert_lane_close(states.params, 0, run_seed0[0].params)
    _assert_lane_close(metrics, 1, train_fn(jax.random.key(1))[1])


def test_vmap_over_hyperparams(train_config, run_seed0, vmapped_train_fn):
    base = train_config.hyperparams()
    other = base._replace(learning_rate=jnp.float32(3e-2))
    keys = jnp.stack([jax.random.key(0), jax.random.key(0)])
    states, metrics = vmapped_train_fn(keys, _stack(base, other))
    for value in metrics.values():
        assert value.shape == (2, 3)
    np.testing.assert_allclose(metrics["learning_rate"][:, 0], [3e-3, 3e-2], rtol=1e-6)
    assert not np.array_equal(metrics["total_loss"][0], metrics["total_loss"][1])
    # The lane with the config's own coefficients is the plain run.
    _assert_lane_close(metrics, 0, run_seed0[1])
    _assert_lane_close(states.params, 0, run_seed0[0].params)
    assert vmapped_train_fn._cache_size() == 1


# ---------------------------------------------------------------------------------------
# (d) ppo_update on a hand-built batch.

T, B = 16, 4


def _random_batch(seed, obs_dim=3, action_dim=1):
    rng = np.random.default_rng(seed)
    f32 = np.float32
    return ppo_jax.Transition(
        obs=rng.normal(size=(T, B, obs_dim)).astype(f32),
        raw_actions=rng.normal(size=(T, B, action_dim)).astype(f32),
        log_probs=(rng.normal(size=(T, B)) * 0.3 - 1.0).astype(f32),
        rewards=rng.normal(size=(T, B)).astype(f32),
        terminations=(rng.random((T, B)) < 0.1).astype(f32),
        truncations=(rng.random((T, B)) < 0.1).astype(f32),
        next_obs=rng.normal(size=(T, B, obs_dim)).astype(f32),
    )


@pytest.fixture(scope="module")
def kl_config():
    return _config(objective="kl", kl_target=0.01, kl_beta=0.8)


@pytest.fixture(scope="module")
def kl_update(kl_config):
    state = ppo_jax.init(kl_config, jax.random.key(2))
    batch = _random_batch(0)
    new_state, metrics = ppo_jax.ppo_update(state, batch, kl_config)
    return state, batch, new_state, metrics


def test_ppo_update_on_a_hand_built_batch(kl_update):
    state, _, new_state, metrics = kl_update
    assert int(new_state.iteration) == int(state.iteration) + 1
    for old, new in zip(_numpy_leaves(state.params), _numpy_leaves(new_state.params), strict=True):
        assert old.shape == new.shape
        assert not np.array_equal(old, new)
    for name, value in metrics.items():
        assert value.shape == (), name
        assert np.isfinite(float(value)), name
    # The env is untouched; the observation statistics now include the batch.
    assert _trees_equal(state.env_state, new_state.env_state)
    assert float(new_state.obs_stats.count) == T * B
    assert not _trees_equal(state.key, new_state.key)


def test_sgd_unroll_changes_speed_only(kl_config, kl_update):
    state, batch, new_state, metrics = kl_update
    unrolled = dataclasses.replace(kl_config, sgd_unroll=2)
    again, again_metrics = ppo_jax.ppo_update(state, batch, unrolled)
    for a, b in zip(_numpy_leaves(new_state.params), _numpy_leaves(again.params), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(float(metrics["kl_final"]), float(again_metrics["kl_final"]),
                               rtol=1e-4)


@pytest.mark.parametrize("max_grad_norm", [0.0, 0.05])  # 0.05: every step clips
def test_flat_optimizer_changes_speed_only(max_grad_norm):
    tree = _config(max_grad_norm=max_grad_norm)
    flat = tree.replace(flat_optimizer=True)
    batch = _random_batch(0)
    results = {}
    for name, config in (("tree", tree), ("flat", flat)):
        state = ppo_jax.init(config, jax.random.key(2))
        results[name] = (state, *ppo_jax.ppo_update(state, batch, config))
    (tree_state, tree_new, tree_metrics), (flat_state, flat_new, flat_metrics) = (
        results["tree"], results["flat"])
    assert _trees_equal(tree_state.params, flat_state.params)
    # The flat run's Adam moments are one vector each: the tree's leaves concatenated.
    flat_adam, tree_adam = flat_new.opt_state, tree_new.opt_state
    assert flat_adam.mu.ndim == 1
    np.testing.assert_allclose(flat_adam.mu, jax.flatten_util.ravel_pytree(tree_adam.mu)[0],
                               rtol=1e-5, atol=1e-8)
    for a, b in zip(_numpy_leaves(tree_new.params), _numpy_leaves(flat_new.params), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    for name in tree_metrics:
        np.testing.assert_allclose(float(tree_metrics[name]), float(flat_metrics[name]),
                                   rtol=1e-4, atol=1e-6, err_msg=name)
    if max_grad_norm:
        assert float(tree_metrics["grad_norm"]) > max_grad_norm


def _beta_rule(beta, kl_mean, target):
    if kl_mean < target / 1.5:
        return beta / 2
    if kl_mean > target * 1.5:
        return beta * 2
    return beta


def test_ppo_update_adapts_kl_beta(kl_config, kl_update):
    state, batch, new_state, metrics = kl_update
    kl_final = float(metrics["kl_final"])
    assert kl_final > 0
    assert float(new_state.kl_beta) == pytest.approx(_beta_rule(0.8, kl_final, 0.01))
    assert float(metrics["kl_beta"]) == float(new_state.kl_beta)
    # kl_target is traced: the same compiled update, three targets, three outcomes.
    outcomes = set()
    for target in (kl_final * 1e-3, kl_final, kl_final * 1e3):
        hyper = state.hyper._replace(kl_target=jnp.float32(target))
        new_state, m = ppo_jax.ppo_update(state.replace(hyper=hyper), batch, kl_config)
        # The target changes only the beta rule, not the SGD, so kl_final is the same.
        assert float(m["kl_final"]) == pytest.approx(kl_final, rel=1e-5)
        expected = _beta_rule(0.8, float(m["kl_final"]), target)
        assert float(new_state.kl_beta) == pytest.approx(expected)
        outcomes.add(round(float(new_state.kl_beta), 6))
    assert outcomes == {0.4, 0.8, 1.6}


def test_clip_kl_adapts_beta_where_the_traced_target_is_positive():
    config = _config(objective="clip_kl", kl_beta=0.8, kl_target=None)
    state = ppo_jax.init(config, jax.random.key(4))
    batch = _random_batch(2)
    betas = []
    for target in (0.0, 1e-9, 1e3):
        hyper = state.hyper._replace(kl_target=jnp.float32(target))
        new_state, metrics = ppo_jax.ppo_update(state.replace(hyper=hyper), batch, config)
        expected = 0.8 if target == 0.0 else _beta_rule(0.8, float(metrics["kl_final"]), target)
        assert float(new_state.kl_beta) == pytest.approx(expected)
        betas.append(float(new_state.kl_beta))
    assert betas == pytest.approx([0.8, 1.6, 0.4])


def test_ppo_update_rejects_an_indivisible_batch(kl_config):
    state = ppo_jax.init(kl_config, jax.random.key(2))
    batch = jax.tree.map(lambda x: x[:15, :3], _random_batch(0))  # 45 transitions, M = 2
    with pytest.raises(ValueError, match="num_minibatches"):
        ppo_jax.ppo_update(state, batch, kl_config)


# ---------------------------------------------------------------------------------------
# (f) learning: PPO-clip solves probe_target (optimal return 0; ignoring the observation
# gives at best -10/3; the initial random policy gets about -7).


def test_ppo_clip_learns_probe_target():
    config = ppo_jax.PPOConfig(env="probe_target", num_envs=16, unroll_length=20,
                               num_minibatches=4, num_epochs=4, learning_rate=1e-2,
                               gamma=0.9, total_steps=16 * 20 * 40, policy_hidden=(16, 16),
                               value_hidden=(16, 16))
    train = jax.jit(ppo_jax.make_train(config))
    returns = np.stack([np.asarray(train(jax.random.key(seed))[1]["episode_return"])
                        for seed in range(3)])
    assert returns.shape == (3, 40)
    assert np.all(returns[:, 0] < -4.0), returns[:, 0]  # the random start policy fails
    # At this learning rate a seed can relapse for a few iterations (this project's 2-core
    # CPU, 2026-12-20): of 16 seeds, one ended at -1.65 over its last 5 at 60 iterations; and
    # in one CI run (the suite's other tests before it) seed 0 ended at -0.54 where alone it
    # ends at -0.07. So most seeds must reach the target and none may stay near the start.
    final = returns[:, -5:].mean(axis=1)
    assert np.median(final) > -0.5, final
    assert np.all(final > -2.0), final


# ---------------------------------------------------------------------------------------
# (g) invalid configs name the field.


@pytest.mark.parametrize("changes,field", [
    (dict(objective="trpo"), "objective"),
    (dict(num_envs=3, unroll_length=5, num_minibatches=2), "num_minibatches"),
    (dict(learning_rate=0.0), "learning_rate"),
    (dict(learning_rate=-1e-3), "learning_rate"),
    (dict(gamma=1.5), "gamma"),
    (dict(gae_lambda=-0.1), "gae_lambda"),
    (dict(num_envs=0), "num_envs"),
    (dict(kl_target=0.0), "kl_target"),
    (dict(reset="sometimes"), "reset"),
    (dict(sgd_unroll=0), "sgd_unroll"),
    (dict(gae_unroll=0), "gae_unroll"),
    (dict(action_repeat=0), "action_repeat"),
    (dict(command_buffer_scheduling="concurrent"), "command_buffer_scheduling"),
])
def test_invalid_config_names_the_field(changes, field):
    with pytest.raises(ValueError, match=field):
        ppo_jax.PPOConfig(**{**TINY, **changes})


def test_unknown_objective_lists_the_choices():
    with pytest.raises(ValueError) as info:
        ppo_jax.PPOConfig(objective="trpo")
    for name in ("pg", "cpi", "clip", "kl"):
        assert name in str(info.value)


def test_make_config_presets():
    with pytest.raises(ValueError, match="preset") as info:
        ppo_jax.make_config("no_such_preset")
    assert "paper" in str(info.value)
    with pytest.raises(ValueError, match="no_such_field"):
        ppo_jax.make_config("pendulum", no_such_field=1)
    config = ppo_jax.make_config("pendulum", num_envs=8)
    assert config.num_envs == 8 and config.learning_rate == ppo_jax.PRESETS["pendulum"][
        "learning_rate"]
    with pytest.raises(ValueError, match="gamma"):
        ppo_jax.make_config("paper", gamma=1.5)


def test_a_preset_takes_its_backend_s_fields_under_the_caller_s():
    from ppo_jax import cli

    assert ppo_jax.make_config("brax_ant").reset == "cached"
    assert ppo_jax.make_config("brax_ant", backend="generalized").reset == "cached"
    assert ppo_jax.make_config("brax_ant", backend="mjx").reset == "random"
    assert ppo_jax.make_config("brax_ant", env="brax/ant?backend=mjx").reset == "random"
    assert ppo_jax.make_config("brax_ant", backend="mjx", reset="cached").reset == "cached"
    assert ppo_jax.make_config("brax_humanoid", backend="mjx").reset == "cached"
    schedules = {backend: ppo_jax.make_config("brax_ant", backend=backend)
                 .command_buffer_scheduling for backend in ("generalized", "mjx")}
    assert schedules == {"generalized": "CONCURRENT", "mjx": "default"}, schedules
    schedules = {backend: ppo_jax.make_config("brax_halfcheetah", backend=backend)
                 .command_buffer_scheduling for backend in ("generalized", "mjx")}
    assert schedules == {"generalized": "CONCURRENT", "mjx": "default"}, schedules
    passes = {backend: ppo_jax.make_config("brax_ant", backend=backend).llvm_expensive_passes
              for backend in ("generalized", "mjx")}
    assert passes == {"generalized": False, "mjx": True}, passes
    # A run that names no backend gets its env's default one's fields (Brax's: generalized).
    assert ppo_jax.make_config("brax_ant").command_buffer_scheduling == "CONCURRENT"
    assert ppo_jax.make_config("brax_halfcheetah").command_buffer_scheduling == "CONCURRENT"
    parse = cli.build_parser().parse_args
    for argv, reset in ((["--backend", "mjx"], "random"), (["--env", "brax/ant?backend=mjx"],
                        "random"), (["--backend", "mjx", "--reset", "rollout"], "rollout")):
        flags = vars(parse(["--preset", "brax_ant", *argv]))
        assert ppo_jax.make_config(flags.pop("preset"), **flags).reset == reset, argv


def test_unknown_env_raises_at_init_and_make_env():
    config = _config(env="no_such_env")  # a name is only checked when the env is built
    with pytest.raises(ValueError, match="env"):
        ppo_jax.init(config, jax.random.key(0))
    with pytest.raises(ValueError, match="env"):
        ppo_jax.make_update_step(config)
    with pytest.raises(ValueError, match="pendulum"):
        environments.make_env("no_such_env")


@pytest.mark.parametrize("when", ["after", "before"])
def test_obs_stats_update_order(when):
    # A batch collected by the state's own policy, on observations far from the fresh
    # statistics (mean 0, std 1), so taking them in moves the normalisation a lot.
    config = _config(obs_stats_update=when)
    state = ppo_jax.init(config, jax.random.key(3))
    batch = _random_batch(4)
    obs = batch.obs * 2.0 + 3.0
    from ppo_jax.networks import make_networks
    from ppo_jax.rollout import policy_action

    policy = make_networks(config, 1).policy
    taken = policy_action(policy, state.params.policy, state.obs_stats, jnp.asarray(obs),
                          jax.random.key(5), normalize=True, obs_clip=config.obs_clip,
                          squash=False, action_low=-2.0, action_high=2.0)
    batch = batch._replace(obs=obs, next_obs=obs, raw_actions=taken.raw_action,
                           log_probs=taken.log_prob)
    new_state, metrics = ppo_jax.ppo_update(state, batch, config)
    # Either way the statistics end up holding the batch.
    assert float(new_state.obs_stats.count) == T * B
    np.testing.assert_allclose(np.asarray(new_state.obs_stats.mean), obs.reshape(-1, 3).mean(0),
                               rtol=1e-4, atol=1e-4)
    first_ratio = float(metrics["first_ratio"])
    if when == "after":  # SGD sees the normalisation the batch was collected with
        assert abs(first_ratio - 1.0) <= 1e-6
    else:  # Brax's order: the behaviour log-probs no longer match the normalised inputs
        assert abs(first_ratio - 1.0) > 1e-3


def test_obs_stats_update_rejects_unknown_values():
    with pytest.raises(ValueError, match="^obs_stats_update: got 'during'; choose one of"):
        _config(obs_stats_update="during")


def test_init_takes_an_integer_seed():
    config = _config()
    from_int = ppo_jax.init(config, 7)
    from_key = ppo_jax.init(config, jax.random.key(7))
    chex.assert_trees_all_equal(jax.random.key_data(from_int.key),
                                jax.random.key_data(from_key.key))
    chex.assert_trees_all_equal(from_int.params, from_key.params)
    assert not np.array_equal(jax.random.key_data(ppo_jax.init(config, 8).key),
                              jax.random.key_data(from_key.key))


@pytest.mark.parametrize("key", ["7", 7.0, True, jax.random.split(jax.random.key(0), 2),
                                 np.zeros(3, np.float32)])
def test_init_refuses_what_is_not_one_key(key):
    with pytest.raises(TypeError, match="^init: key must be one jax.random key or an integer "
                                        "seed, got "):
        ppo_jax.init(_config(), key)


def test_init_takes_a_raw_key_and_vmaps_over_keys():
    config = _config()
    assert ppo_jax.init(config, jax.random.PRNGKey(3)).iteration == 0
    assert ppo_jax.init(config, np.asarray(jax.random.PRNGKey(3))).iteration == 0
    states = jax.vmap(lambda key: ppo_jax.init(config, key))(
        jax.random.split(jax.random.key(0), 2))
    assert states.iteration.shape == (2,)


def test_init_inside_the_callers_jit():
    """Under jit and eval_shape init is part of the caller's program, whether its key is
    a tracer or a concrete key the function closes over (no compile options there)."""
    config = _config()
    key = jax.random.key(4)
    alone = ppo_jax.init(config, key)
    inside = jax.jit(lambda: ppo_jax.init(config, key))()
    assert int(inside.iteration) == 0
    np.testing.assert_allclose(_numpy_leaves(inside.params)[0], _numpy_leaves(alone.params)[0],
                               rtol=1e-5, atol=1e-6)
    assert jax.jit(lambda k: ppo_jax.init(config, k))(key).iteration.shape == ()
    shapes = jax.eval_shape(lambda: ppo_jax.init(config, key))
    assert shapes.discounted_return.shape == (config.num_envs,)


def test_update_step_refuses_a_state_of_another_num_envs():
    state = ppo_jax.init(_config(), 0)
    other = _config(num_envs=2 * _config().num_envs)
    with pytest.raises(ValueError, match=f"^state: holds {_config().num_envs} envs but the "
                                         f"config's num_envs is {other.num_envs}"):
        ppo_jax.make_update_step(other)(state)


@pytest.mark.parametrize("short", [True, False])
@pytest.mark.parametrize("changes", [{}, dict(env="brax/inverted_pendulum", backend="mjx")])
def test_init_compiled_for_a_short_compile_gives_the_same_state(changes, short):
    """With `short_init_compile` (the default) `init`'s program is built with
    `init_compiler_options`, a cheaper compile: its state is the default-compiled one's up to
    float32 rounding, keys and counters exactly. Without it, it is that program."""
    from ppo_jax import train
    config = _config(**changes, short_init_compile=short)
    ours = _numpy_leaves(ppo_jax.init(config, 3))
    plain = _numpy_leaves(jax.jit(lambda key: train._init_state(config, key))(
        jax.random.key(3)))
    assert len(ours) == len(plain)
    for a, b in zip(ours, plain, strict=True):
        if short and np.issubdtype(a.dtype, np.floating):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
        else:
            np.testing.assert_array_equal(a, b)


def test_the_command_buffer_schedule_reaches_the_step_s_and_the_evaluator_s_compiles(monkeypatch):
    """`command_buffer_scheduling` becomes an XLA option of the step and the evaluator, which
    the CPU parses and ignores: the same iteration as XLA's default. The option does reach
    both compiles: a value XLA does not know fails them."""
    from ppo_jax import train
    config = _config(command_buffer_scheduling="CONCURRENT")
    assert train.compiler_options(config) == {
        "xla_gpu_command_buffer_scheduling_mode": "CONCURRENT"}
    assert train.compiler_options(_config()) == {}
    state = ppo_jax.init(config, 0)
    ours = _numpy_leaves(ppo_jax.make_update_step(config)(state))
    plain = _numpy_leaves(ppo_jax.make_update_step(_config())(state))
    for a, b in zip(ours, plain, strict=True):
        np.testing.assert_array_equal(a, b)
    from ppo_jax import evaluate
    bogus = {"xla_gpu_command_buffer_scheduling_mode": "NO_SUCH_MODE"}
    evaluator_args = (state.params, state.obs_stats, jax.random.key(1))
    evaluate.make_evaluator(config, num_episodes=2)(*evaluator_args)
    for module, build in ((train, lambda: ppo_jax.make_update_step(config)(state)),
                          (evaluate, lambda: evaluate.make_evaluator(config, num_episodes=2)(
                              *evaluator_args))):
        with monkeypatch.context() as patch:
            patch.setattr(module, "compiler_options", lambda c: bogus)
            with pytest.raises(Exception, match="NO_SUCH_MODE"):
                build()


def test_without_llvm_s_expensive_passes_the_step_computes_the_same():
    """`llvm_expensive_passes=False` becomes an XLA option of the step's and the evaluator's
    compiles (with the schedule beside it where one is set), which the CPU's compiler reads
    too: the iteration it compiles computes what XLA's default one does."""
    from ppo_jax import evaluate, train
    config = _config(llvm_expensive_passes=False)
    assert train.compiler_options(config) == {"xla_llvm_disable_expensive_passes": True}
    assert train.compiler_options(config.replace(command_buffer_scheduling="CONCURRENT")) == {
        "xla_gpu_command_buffer_scheduling_mode": "CONCURRENT",
        "xla_llvm_disable_expensive_passes": True}
    state = ppo_jax.init(config, 0)
    ours = _numpy_leaves(ppo_jax.make_update_step(config)(state))
    plain = _numpy_leaves(ppo_jax.make_update_step(_config())(state))
    for a, b in zip(ours, plain, strict=True):
        if np.issubdtype(a.dtype, np.floating):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
        else:
            np.testing.assert_array_equal(a, b)
    evaluator_args = (state.params, state.obs_stats, jax.random.key(1))
    returns = [np.asarray(evaluate.make_evaluator(c, num_episodes=2)(*evaluator_args)["returns"])
               for c in (config, _config())]
    np.testing.assert_allclose(returns[0], returns[1], rtol=1e-5)


@pytest.mark.parametrize("platform", ["cpu", "gpu", "tpu"])
def test_init_compiler_options_are_options_xla_knows(platform):
    """Each platform's set parses (a misspelt XLA option fails the compile on any backend)."""
    from ppo_jax.train import init_compiler_options
    options = init_compiler_options(platform)
    assert platform == "tpu" or options
    jax.jit(lambda x: x + 1, compiler_options=options or None).lower(1.0).compile()
