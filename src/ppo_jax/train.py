"""The train state, the PPO update (SGD phase), the compiled iteration and the whole run.

    update_step(state):
      rollout   lax.scan over T of (policy sample -> vmapped env.step)
      rewards   scaled by the running std of the discounted return
      ppo_update: values -> GAE (over the unroll, or segments of it) -> K epochs x M
                  shuffled minibatches (optionally recomputing GAE in each) -> adapt beta
                  -> observation statistics

Everything is a pure function of an explicit `TrainState`; the config is static.
"""

from __future__ import annotations

import functools
import numbers
from typing import Any

import flax.struct
import jax
import jax.flatten_util
import jax.numpy as jnp
import optax
from brax.envs.base import Env, State
from jax.sharding import Mesh

from ppo_jax import distributions, environments, evaluate, losses, normalization, sharding
from ppo_jax.config import Hyperparams, PPOConfig, check_batch_shape, compiler_options
from ppo_jax.gae import gae as compute_gae
from ppo_jax.gae import segments
from ppo_jax.networks import Networks, Params, make_networks
from ppo_jax.rollout import EpisodeSums, Transition, policy_action, rollout


@flax.struct.dataclass
class TrainState:
    """Everything a run needs to continue exactly. A pytree; holds no Python state.

    Env steps so far are `iteration * config.batch_size`: computed on the host, so the count
    cannot overflow int32.
    """

    params: Params
    opt_state: optax.OptState
    obs_stats: normalization.RunningStats
    return_stats: normalization.RunningStats  # of the discounted return, for reward scaling
    discounted_return: jax.Array              # [B] running discounted return per env
    kl_beta: jax.Array                        # current KL coefficient
    hyper: Hyperparams                        # traced coefficients of this run
    env_state: State                          # batched env state; obs are the current obs
    key: jax.Array
    iteration: jax.Array                      # int32 iterations done
    evaluation: evaluate.InlineEval | None = None  # inline evaluation (config.eval_inline)


# fold_in constant of the inline evaluation's key stream.
_INLINE_EVAL_STREAM = 0x6576616C


def _optimizer(config: PPOConfig) -> optax.GradientTransformation:
    # The learning rate and gradient clip are applied by hand in `_sgd_step` so that both
    # stay traced (vmappable); Adam itself has only the static epsilon.
    return optax.scale_by_adam(eps=config.adam_eps)


def _env(config: PPOConfig) -> Env:
    return environments.make_env_from_config(config)


def _init_state(config: PPOConfig, key: jax.Array, hyper: Hyperparams | None = None,
                kl_beta: jax.Array | None = None) -> TrainState:
    """A fresh train state (pure; traceable under jit and vmap).

    Args:
      config: the run's config.
      key: PRNG key.
      hyper: traced coefficients; default `config.hyperparams()`.
      kl_beta: the starting KL coefficient (traced, so sweeps vmap it); default
        `config.kl_beta`.
    """
    env = _env(config)
    networks = make_networks(config, env.action_size)
    key, net_key, env_key = jax.random.split(key, 3)
    env_state = jax.vmap(env.reset)(jax.random.split(env_key, config.num_envs))
    obs_dim = env_state.obs.shape[-1]
    params = networks.init(net_key, obs_dim)
    hyper = config.hyperparams() if hyper is None else hyper
    obs_stats = normalization.init((obs_dim,))
    evaluate.check_inline(config, env, None)  # the device count: by the caller
    # Its own stream (folded in, not split off), so the runs' other streams are unchanged.
    evaluation = evaluate.init_inline(config, env,
                                      jax.random.fold_in(key, _INLINE_EVAL_STREAM),
                                      params.policy, obs_stats)
    return TrainState(
        params=params,
        opt_state=_optimizer(config).init(_sgd_params(params, config)[0]),
        obs_stats=obs_stats,
        return_stats=normalization.init(()),
        discounted_return=jnp.zeros((config.num_envs,), jnp.float32),
        kl_beta=jnp.asarray(config.kl_beta if kl_beta is None else kl_beta, jnp.float32),
        hyper=hyper,
        env_state=env_state,
        key=key,
        iteration=jnp.zeros((), jnp.int32),
        evaluation=evaluation,
    )


def init(config: PPOConfig, key: jax.Array | int, hyper: Hyperparams | None = None
         ) -> TrainState:
    """A fresh train state: networks, optimizer, statistics and `num_envs` reset envs.

    When the config spreads the run over several devices (`config.devices`, default all
    local devices), the state comes back laid out for them (see `sharding.py`).

    Args:
      config: the run's config.
      key: PRNG key, or an integer seed (taken as `jax.random.key(seed)`).
      hyper: traced coefficients; default `config.hyperparams()`.
    """
    if isinstance(key, numbers.Integral) and not isinstance(key, bool):
        key = jax.random.key(int(key))
    elif not _is_one_key(key):
        raise TypeError("init: key must be one jax.random key or an integer seed, got "
                        f"{type(key).__name__} {getattr(key, 'shape', '')} "
                        f"{getattr(key, 'dtype', '')}".rstrip() + " (for several runs, "
                        "jax.vmap over the keys)")
    plain, short_compile = _initializer(config, sharding.resolve_mesh(config))
    # Compile options apply to a top-level program only (JAX refuses them on a jit staged
    # into another: init called under jit or eval_shape, where it is part of the caller's
    # program). There a new constant is a tracer, whatever the arguments are.
    staged = isinstance(jnp.zeros(()), jax.core.Tracer)
    return (plain if staged else short_compile)(key, hyper)


def init_program(config: PPOConfig) -> Any:
    """The jitted `(key, hyper) -> TrainState` that a top-level `init(config, key, hyper)`
    runs (its compile options and device layout included), for ahead-of-time use:
    `init_program(config).trace(key, None)` gives the state's shapes (`out_info`) and
    lowers and compiles to the program `init` would run."""
    return _initializer(config, sharding.resolve_mesh(config))[1]


def _is_one_key(key: Any) -> bool:
    """A typed key of shape () or a raw uint32 key of shape (2,), as a jax or numpy array
    (also as a vmap tracer)."""
    if not (hasattr(key, "shape") and hasattr(key, "dtype")):
        return False
    if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        return key.shape == ()
    return key.shape == (2,) and key.dtype == jnp.uint32


@functools.lru_cache(maxsize=32)
def _initializer(config: PPOConfig, mesh: Mesh | None) -> tuple[Any, Any]:
    """The jitted `(key, hyper) -> TrainState`, laid out for `mesh` when given, twice: as
    it is, and compiled with `init_compiler_options` where `config.short_init_compile` (for
    top-level calls; the same one where that is off or the platform has no options); one
    pair per (config, mesh), so repeated `init`s with the same config reuse their compiles.

    One compiled program, not op-by-op dispatch: for a Brax env the eager reset compiles
    each of its many small ops on its own (brax/ant on mjx, 256 envs, 2-core CPU: 52.7 s
    eager against 17.6 s jitted for the first init).
    """
    evaluate.check_inline(config, None, mesh)  # the interval: by _init_state, with its env
    platform = mesh.devices.flat[0].platform if mesh is not None else jax.default_backend()
    options = init_compiler_options(platform) if config.short_init_compile else {}
    fn = functools.partial(_init_state, config)
    shardings = {} if mesh is None else {"out_shardings": _state_shardings(config, mesh)}
    plain = jax.jit(fn, **shardings)
    return plain, (jax.jit(fn, **shardings, compiler_options=options) if options else plain)


def init_compiler_options(platform: str) -> dict[str, Any]:
    """XLA options for `init`'s program on `platform` ("cpu", "gpu", ...): built for a short
    compile rather than a fast run, since it runs once a run and its compile is on the
    start's critical path, beside the update step's (a Brax env's batched reset is most of
    it). On the CPU, no LLVM optimisation of its kernels (brax/ant at 64 envs on this
    project's 2-core CPU, 2026-12-20: 8.2-9.8 s -> 5.2-5.7 s on mjx, 5.6-7.2 s -> 3.4-3.8 s on
    generalized; benchmarks/RESULTS.md); on GPUs, no GEMM autotuning. The state comes out
    equal up to float32 rounding (tests/test_train.py)."""
    if platform == "cpu":
        return {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
    if platform in ("gpu", "cuda", "rocm"):
        return {"xla_gpu_autotune_level": 0}
    return {}


def _state_shardings(config: PPOConfig, mesh: Mesh) -> Any:
    sharding.check_divisible(config.num_envs, mesh)
    shapes = jax.eval_shape(functools.partial(_init_state, config), jax.random.PRNGKey(0))
    return sharding.state_shardings(shapes, mesh)


def _learning_rate(state: TrainState, config: PPOConfig) -> jax.Array:
    if not config.anneal_lr:
        return state.hyper.learning_rate
    progress = state.iteration.astype(jnp.float32) / config.num_iterations
    return state.hyper.learning_rate * jnp.maximum(1.0 - progress, 0.0)


def _sgd_params(params: Params, config: PPOConfig) -> tuple[Any, Any]:
    """The parameters as the SGD loop carries them, and the map back to the tree.

    With `config.flat_optimizer` one vector (the leaves concatenated, `ravel_pytree`'s
    order), so that the gradient's norm, the clip, Adam and the step each run once over it
    instead of once per array; else the tree itself. Adam is elementwise, so both give the
    same updates. The optimizer state has the carried form."""
    if not config.flat_optimizer:
        return params, lambda p: p
    return jax.flatten_util.ravel_pytree(params)


def _sgd_step(params: Any, opt_state: optax.OptState, minibatch: losses.Minibatch,
              state: TrainState, learning_rate: jax.Array, *, networks: Networks,
              config: PPOConfig, unravel: Any):
    """One minibatch step on the carried parameters (see `_sgd_params`)."""
    def loss_fn(carried, *args):
        return losses.ppo_loss(unravel(carried), *args, networks=networks, config=config)

    with jax.named_scope("loss_grad"):
        grads, metrics = jax.grad(loss_fn, has_aux=True)(params, minibatch, state.hyper,
                                                         state.kl_beta)
    with jax.named_scope("optimizer"):
        grad_norm = optax.tree.norm(grads)
        max_norm = state.hyper.max_grad_norm
        clip_scale = jnp.where((max_norm > 0) & (grad_norm > max_norm),
                               max_norm / jnp.maximum(grad_norm, 1e-12), 1.0)
        grads = jax.tree.map(lambda g: g * clip_scale, grads)
        updates, opt_state = _optimizer(config).update(grads, opt_state, params)
        params = optax.apply_updates(params,
                                     jax.tree.map(lambda u: -learning_rate * u, updates))
    metrics = {**metrics, "grad_norm": grad_norm}
    return params, opt_state, metrics


def _explained_variance(values: jax.Array, returns: jax.Array) -> jax.Array:
    var_returns = jnp.var(returns)
    return jnp.where(var_returns > 0, 1.0 - jnp.var(returns - values) / var_returns, jnp.nan)


def minibatch_samples(state: TrainState, batch: Transition, config: PPOConfig,
                      networks: Networks) -> losses.Minibatch:
    """The samples SGD shuffles, with the values and GAE of the params that collected them.

    GAE runs within segments of `config.gae_segment_length` steps (default the whole
    unroll). The samples are `[T*B, ...]` single transitions, or with
    `config.recompute_advantages` `[S, k, ...]`: the S = T*B/k whole segments of k steps,
    with what the loss needs to recompute their GAE (`Minibatch.segments`).

    Args:
      state: the train state (params and observation statistics).
      batch: a `Transition` batch `[T, B, ...]` (see `ppo_update_fn`).
      config: the static config.
      networks: the modules.
    """
    num_steps, num_envs = batch.rewards.shape
    check_batch_shape(config, num_steps, num_envs)
    length = config.gae_segment_length or num_steps
    batch = jax.tree.map(lambda x: segments(x, length), batch)  # [k, S, ...]

    def normalize(obs):
        if not config.normalize_observations:
            return obs
        return normalization.normalize(state.obs_stats, obs, config.obs_clip)

    obs = normalize(batch.obs)
    next_obs = normalize(batch.next_obs)
    values = networks.value.apply(state.params.value, obs)
    bootstrap_values = networks.value.apply(state.params.value, next_obs)
    old_means, old_log_stds = networks.policy.apply(state.params.policy, obs)
    old_log_stds = jnp.broadcast_to(old_log_stds, old_means.shape)
    advantages, returns = compute_gae(batch.rewards, values, bootstrap_values,
                                      batch.terminations, batch.truncations,
                                      gamma=state.hyper.gamma, lam=state.hyper.gae_lambda,
                                      unroll=config.gae_unroll)
    gae_inputs = None
    if config.recompute_advantages:
        bootstrap_obs = (next_obs if config.recompute_bootstrap == "every_step"
                         else losses.bootstrap_observations(next_obs, batch.truncations))
        gae_inputs = losses.Segments(batch.rewards, bootstrap_obs, batch.terminations,
                                     batch.truncations, bootstrap_values)
    samples = losses.Minibatch(obs, batch.raw_actions, batch.log_probs, old_means,
                               old_log_stds, values, advantages, returns, gae_inputs)
    if config.recompute_advantages:
        return jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), samples)
    return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), samples)


def ppo_update_fn(state: TrainState, batch: Transition, config: PPOConfig, *,
                  networks: Networks | None = None, mesh: Mesh | None = None
                  ) -> tuple[TrainState, dict[str, jax.Array]]:
    """The SGD phase of one PPO iteration on a batch collected by anyone (not jitted).

    Values, GAE (`minibatch_samples`), K epochs of M shuffled minibatches (of transitions, or
    of whole segments whose GAE the loss recomputes), the adaptive-KL beta update (after the
    epochs, from the mean KL of the final policy to the old one over the whole batch), and
    the observation statistics update (by default after the epochs, so that every minibatch
    sees the same normalisation the batch was collected with and the first ratio is exactly
    1; `obs_stats_update="before"` normalises the minibatches with the updated statistics,
    as Brax does).

    Args:
      state: the train state; its `env_state` is not touched.
      batch: a `Transition` batch `[T, B, ...]` with raw observations and the rewards to
        learn from (already scaled, if scaling is wanted).
      config: the static config (objective, switches, minibatch count).
      networks: the modules; default built from `config` and the batch's action size.
      mesh: the device mesh of a sharded run: keeps samples and minibatches split over
        its devices (see `sharding.py`); None on one device.

    Returns:
      The new state (params, optimizer, beta, observation statistics, key, iteration + 1)
      and scalar metrics.
    """
    if networks is None:
        networks = make_networks(config, batch.raw_actions.shape[-1])
    hyper = state.hyper
    obs_stats = state.obs_stats
    if config.normalize_observations:
        obs_stats = normalization.update(obs_stats, batch.obs)
    # The statistics the minibatches are normalised with (see `obs_stats_update`).
    seen = state.replace(obs_stats=obs_stats) if config.obs_stats_update == "before" else state
    with jax.named_scope("gae_inputs"):
        samples = sharding.constrain_batch(minibatch_samples(seen, batch, config, networks),
                                           mesh)
    num_units = samples.values.shape[0]  # transitions, or whole segments
    learning_rate = _learning_rate(state, config)
    key, epochs_key = jax.random.split(state.key)
    carried, unravel = _sgd_params(state.params, config)
    sgd_step = functools.partial(_sgd_step, state=state, learning_rate=learning_rate,
                                 networks=networks, config=config, unravel=unravel)

    def minibatch_step(carry, minibatch):
        params, opt_state = carry
        params, opt_state, metrics = sgd_step(params, opt_state, minibatch)
        return (params, opt_state), metrics

    def epoch(carry, epoch_key):
        order = jax.random.permutation(epoch_key, num_units)
        minibatches = jax.tree.map(
            lambda x: x[order].reshape((config.num_minibatches, -1) + x.shape[1:]), samples)
        minibatches = sharding.constrain_batch(minibatches, mesh, axis=1)
        return jax.lax.scan(minibatch_step, carry, minibatches,
                            unroll=min(config.sgd_unroll, config.num_minibatches))

    with jax.named_scope("sgd"):
        (params, opt_state), sgd_metrics = jax.lax.scan(
            epoch, (carried, state.opt_state), jax.random.split(epochs_key, config.num_epochs))
    params = unravel(params)
    metrics = jax.tree.map(jnp.mean, sgd_metrics)
    metrics["first_ratio"] = sgd_metrics["ratio_mean"][0, 0]

    # d = E[KL(pi_old || pi_new)] over the whole batch, after the policy update.
    new_means, new_log_stds = networks.policy.apply(params.policy, samples.obs)
    new_log_stds = jnp.broadcast_to(new_log_stds, new_means.shape)
    kl_final = jnp.mean(distributions.kl(samples.old_means, samples.old_log_stds, new_means,
                                         new_log_stds))
    kl_beta = state.kl_beta
    if config.adaptive_kl:
        kl_beta = losses.adapt_kl_beta(kl_beta, kl_final, hyper.kl_target)
    elif config.objective == "clip_kl":  # traced switch: adapt where kl_target > 0
        kl_beta = jnp.where(hyper.kl_target > 0,
                            losses.adapt_kl_beta(kl_beta, kl_final, hyper.kl_target), kl_beta)

    metrics.update(kl_final=kl_final, kl_beta=kl_beta, learning_rate=learning_rate,
                   explained_variance=_explained_variance(samples.values, samples.returns),
                   value_mean=jnp.mean(samples.values),
                   advantage_mean=jnp.mean(samples.advantages))
    new_state = state.replace(params=params, opt_state=opt_state, kl_beta=kl_beta,
                              obs_stats=obs_stats, key=key, iteration=state.iteration + 1)
    return new_state, metrics


@functools.partial(jax.jit, static_argnames=("config",))
def ppo_update(state: TrainState, batch: Transition, config: PPOConfig
               ) -> tuple[TrainState, dict[str, jax.Array]]:
    """Jitted `ppo_update_fn`: the pure SGD phase of PPO on a `Transition` batch."""
    return ppo_update_fn(state, batch, config)


def _scale_rewards(state: TrainState, batch: Transition, config: PPOConfig,
                   ) -> tuple[jax.Array, TrainState]:
    """Reward scaling by the running std of the discounted return (clipped), then the constant."""
    rewards = batch.rewards * state.hyper.reward_scaling
    if not config.normalize_rewards:
        return rewards, state
    dones = jnp.maximum(batch.terminations, batch.truncations)

    def accumulate(running, inputs):
        reward, done = inputs
        running = running * state.hyper.gamma + reward
        return running * (1.0 - done), running

    discounted, returns = jax.lax.scan(accumulate, state.discounted_return, (rewards, dones))
    return_stats = normalization.update(state.return_stats, returns)
    scaled = jnp.clip(normalization.scale(return_stats, rewards), -config.reward_clip,
                      config.reward_clip)
    return scaled, state.replace(return_stats=return_stats, discounted_return=discounted)


def acting_policy(state: TrainState, config: PPOConfig, *, env: Env, networks: Networks
                  ) -> Any:
    """`(raw obs [B, obs_dim], key) -> PolicyOutput`: the state's policy as the rollout
    samples it (observations normalised with the state's statistics, actions squashed or
    clipped into the env's range)."""
    low, high = environments.action_range(env)

    def act(obs: jax.Array, step_key: jax.Array) -> Any:
        return policy_action(networks.policy, state.params.policy, state.obs_stats, obs,
                             step_key, normalize=config.normalize_observations,
                             obs_clip=config.obs_clip, squash=config.squash,
                             action_low=low, action_high=high)

    return act


def collect_fn(state: TrainState, config: PPOConfig, *, env: Env, networks: Networks,
               mesh: Mesh | None = None
               ) -> tuple[TrainState, Transition, EpisodeSums, jax.Array]:
    """The acting half of one iteration (not jitted): T steps of rollout, reward scaling.

    Returns:
      The state with the env state, key and reward statistics moved on; the batch with the
      rewards to learn from (scaled); the finished episodes' sums; the mean raw reward.
    """
    held = jnp.shape(state.discounted_return)
    if held != (config.num_envs,):
        raise ValueError(f"state: holds {held[0] if held else 'no'} envs but the config's "
                         f"num_envs is {config.num_envs}; build it with init() of this config")
    evaluation = state.evaluation
    if (evaluation is not None) != config.eval_inline or (
            evaluation is not None and evaluation.returns.shape != (config.eval_episodes,)):
        slots = "no" if evaluation is None else f"{evaluation.returns.shape[0]} slots of an"
        raise ValueError(f"state: holds {slots} inline evaluation but the config has "
                         f"eval_inline={config.eval_inline}, eval_episodes="
                         f"{config.eval_episodes}; build it with init() of this config")
    key, rollout_key = jax.random.split(state.key)
    act = acting_policy(state, config, env=env, networks=networks)
    passengers = None
    if evaluation is not None:
        evaluation = evaluate.start_inline(evaluation, config, env, state.iteration,
                                           state.params.policy, state.obs_stats)
        passengers = evaluate.inline_passengers(evaluation, config, networks, env)
    env_state, batch, sums, riders = rollout(env, state.env_state, act, rollout_key,
                                             config.unroll_length, passengers)
    if riders is not None:
        evaluation = evaluate.record_inline(evaluation, *riders)
    state = state.replace(env_state=env_state, key=key, evaluation=evaluation)
    batch = sharding.constrain_batch(batch, mesh, axis=1)
    rewards, state = _scale_rewards(state, batch, config)
    return state, batch._replace(rewards=rewards), sums, jnp.mean(batch.rewards)


def learn_fn(state: TrainState, batch: Transition, sums: EpisodeSums, reward_mean: jax.Array,
             config: PPOConfig, *, networks: Networks, mesh: Mesh | None = None
             ) -> tuple[TrainState, dict[str, jax.Array]]:
    """The learning half of one iteration (not jitted): `ppo_update_fn` on what
    `collect_fn` returned, and the iteration's metrics."""
    state, metrics = ppo_update_fn(state, batch, config, networks=networks, mesh=mesh)
    metrics.update(_episode_metrics(sums), reward_mean=reward_mean,
                   **_finite_flags(state, metrics))
    return state, metrics


def update_step_fn(state: TrainState, config: PPOConfig, *, env: Env | None = None,
                   networks: Networks | None = None, mesh: Mesh | None = None
                   ) -> tuple[TrainState, dict[str, jax.Array]]:
    """One PPO iteration (not jitted): `collect_fn` (rollout, reward scaling), then
    `learn_fn` (`ppo_update_fn` and the metrics)."""
    env = _env(config) if env is None else env
    networks = make_networks(config, env.action_size) if networks is None else networks
    # Named scopes (here and in the halves) only label the compiled ops for profilers
    # (scripts/profile_step.py); they change no computation.
    with jax.named_scope("acting"):
        collected = collect_fn(state, config, env=env, networks=networks, mesh=mesh)
    with jax.named_scope("learning"):
        return learn_fn(*collected, config, networks=networks, mesh=mesh)


def _finite_flags(state: TrainState, metrics: dict[str, jax.Array]) -> dict[str, jax.Array]:
    """Whether the loss, the gradient norm and every parameter are finite (1) or not (0)."""
    params_finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x))
                                       for x in jax.tree.leaves(state.params)]))
    return {"finite_total_loss": jnp.isfinite(metrics["total_loss"]),
            "finite_grad_norm": jnp.isfinite(metrics["grad_norm"]),
            "finite_params": params_finite}


def _episode_metrics(sums: EpisodeSums) -> dict[str, jax.Array]:
    count = sums.count
    safe = jnp.maximum(count, 1.0)
    return {
        "episodes": count,
        "episode_return_sum": sums.return_sum,
        "episode_length_sum": sums.length_sum,
        "episode_return": jnp.where(count > 0, sums.return_sum / safe, jnp.nan),
        "episode_length": jnp.where(count > 0, sums.length_sum / safe, jnp.nan),
        "nan_episodes": sums.nan_count,
    }


def make_update_step(config: PPOConfig, *, mesh: Mesh | None = None, donate: bool = False,
                     wrap: Any = None) -> Any:
    """The compiled PPO iteration: `state -> (state, metrics)`, scalar metrics.

    The env and networks are built once here; the returned function is jitted and, for a
    given config, compiles on its first call only. It is a top-level program: it carries
    `compiler_options(config)` (XLA's command-buffer schedule and LLVM passes, where the
    config sets them), which JAX refuses on a jit nested in another, so to step inside your
    own `jit`, `vmap` or `scan`, use `update_step_fn` and give your outer `jit` those
    options.

    Args:
      config: the run's config.
      mesh: devices to spread the run over; default from `config.devices` (all local
        devices), None-equivalent on a single device. The state must come from `init`
        with the same config (it is laid out for the mesh).
      donate: reuse the input state's buffers for the output (faster on accelerators;
        the old state is invalid afterwards).
      wrap: a function of the unjitted step that returns the function to jit in its place
        (e.g. one that drops metrics), compiled with the step's options and layout.
    """
    env = _env(config)
    networks = make_networks(config, env.action_size)
    mesh = sharding.resolve_mesh(config) if mesh is None else mesh
    evaluate.check_inline(config, env, mesh)
    step = functools.partial(update_step_fn, config=config, env=env, networks=networks,
                             mesh=mesh)
    if wrap is not None:
        step = wrap(step)
    options = {"donate_argnums": (0,) if donate else (),
               "compiler_options": compiler_options(config)}
    if mesh is None:
        return jax.jit(step, **options)
    shardings = _state_shardings(config, mesh)
    return jax.jit(step, in_shardings=(shardings,),
                   out_shardings=(shardings, sharding.replicated(mesh)), **options)


def make_train(config: PPOConfig) -> Any:
    """The whole run as one function: `(key, hyper=None, kl_beta=None) -> (state, metrics)`.

    `metrics` are stacked over the `config.num_iterations` iterations. The function is pure
    and can be jitted and vmapped over keys, over `Hyperparams` (traced coefficients) and
    over the starting `kl_beta` (default `config.kl_beta`):

        train = jax.jit(jax.vmap(make_train(config)),
                        compiler_options=compiler_options(config))
        states, metrics = train(jax.random.split(key, 3))
    """
    env = _env(config)
    networks = make_networks(config, env.action_size)
    step = functools.partial(update_step_fn, config=config, env=env, networks=networks)

    def train(key: jax.Array, hyper: Hyperparams | None = None,
              kl_beta: jax.Array | None = None):
        state = _init_state(config, key, hyper, kl_beta)
        return jax.lax.scan(lambda s, _: step(s), state, None, length=config.num_iterations)

    return train


# The config fields the acting half of an iteration and the train state's layout depend on:
# groups of `make_grouped_train` must agree on them (they may differ in the rest, e.g. the
# objective, epochs and minibatches of the SGD phase).
ROLLOUT_FIELDS = ("env", "backend", "solver_loop", "episode_length", "action_repeat", "reset",
                  "reset_fields", "nan_termination", "num_envs", "unroll_length", "total_steps",
                  "normalize_observations", "obs_clip", "normalize_rewards", "reward_clip",
                  "squash", "policy_hidden", "value_hidden", "activation", "policy_std",
                  "min_std", "init_log_std", "kernel_init", "flat_optimizer")


def _check_groups(configs: tuple[PPOConfig, ...]) -> None:
    if not configs:
        raise ValueError("make_grouped_train: needs at least one config")
    first = configs[0]
    for index, config in enumerate(configs[1:], 1):
        differ = [name for name in ROLLOUT_FIELDS
                  if getattr(config, name) != getattr(first, name)]
        if differ:
            raise ValueError(f"make_grouped_train: group {index} differs from group 0 in "
                             f"{', '.join(differ)}; groups share one rollout and may differ "
                             "only in the SGD phase")
    if any(config.devices not in (None, 1) for config in configs):
        raise ValueError("make_grouped_train: runs on one device; set devices=1 (or None)")


def make_grouped_train(configs: Any) -> Any:
    """Several groups of runs as one program whose runs share each iteration's rollout.

    `make_train` vmaps over traced values only; runs whose SGD phase differs statically
    (objective, epochs, minibatches) need programs of their own, and where the env step is
    latency-bound (few envs a run) each such program pays the whole rollout time again.
    Here every group's runs step their envs in one vmapped rollout per iteration, then each
    group runs its own (vmapped) `learn_fn` on its own lanes. Every run computes exactly what
    it would alone.

        train = jax.jit(make_grouped_train([ppo_config, pg_config]))
        (ppo_states, ppo_metrics), (pg_states, pg_metrics) = train([keys_a, keys_b])

    Args:
      configs: one config per group; they agree on `ROLLOUT_FIELDS`.

    Returns:
      `train(keys, hypers=None, kl_betas=None)`: per group a `[lanes]` stack of keys and
      optionally of `Hyperparams` and starting betas (a list, one entry per group, None
      entries for the defaults); returns per group `(states, metrics)`, the states stacked
      `[lanes]` and the metrics `[lanes, iterations]` as from `jax.vmap(make_train(c))`.
    """
    configs = tuple(configs)
    _check_groups(configs)
    env = _env(configs[0])
    networks = [make_networks(config, env.action_size) for config in configs]
    collect = jax.vmap(functools.partial(collect_fn, config=configs[0], env=env,
                                         networks=networks[0]))
    learners = [jax.vmap(functools.partial(learn_fn, config=config, networks=nets))
                for config, nets in zip(configs, networks, strict=True)]

    def train(keys: Any, hypers: Any = None, kl_betas: Any = None) -> list[Any]:
        count = len(configs)
        hypers = [None] * count if hypers is None else list(hypers)
        kl_betas = [None] * count if kl_betas is None else list(kl_betas)
        if not len(keys) == len(hypers) == len(kl_betas) == count:
            raise ValueError(f"make_grouped_train: {count} groups but {len(keys)} key "
                             f"stacks, {len(hypers)} hypers, {len(kl_betas)} kl_betas")
        states = [jax.vmap(functools.partial(_init_state, config))(key, hyper, beta)
                  for config, key, hyper, beta
                  in zip(configs, keys, hypers, kl_betas, strict=True)]
        layouts = [(jax.tree.structure(state),
                    [(x.shape[1:], x.dtype) for x in jax.tree.leaves(state)])
                   for state in states]
        for index, layout in enumerate(layouts[1:], 1):
            if layout != layouts[0]:
                raise ValueError(f"make_grouped_train: group {index}'s train state has "
                                 "another layout than group 0's")
        sizes = [int(key.shape[0]) for key in keys]
        bounds = [sum(sizes[:i]) for i in range(count + 1)]

        def lanes(tree: Any, index: int) -> Any:
            return jax.tree.map(lambda x: x[bounds[index]:bounds[index + 1]], tree)

        def iteration(state, _):
            collected = collect(state)
            results = [learn(*lanes(collected, index))
                       for index, learn in enumerate(learners)]
            new_state = jax.tree.map(lambda *xs: jnp.concatenate(xs),
                                     *[group_state for group_state, _ in results])
            return new_state, [metric for _, metric in results]

        joined = jax.tree.map(lambda *xs: jnp.concatenate(xs), *states)
        state, metrics = jax.lax.scan(iteration, joined, None,
                                      length=configs[0].num_iterations)
        return [(lanes(state, index), jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), metric))
                for index, metric in enumerate(metrics)]

    return train
