"""Run configuration: one frozen, validated dataclass, its traced hyperparameters, and presets.

A `PPOConfig` has two kinds of field. Static fields fix shapes and code paths (number of
environments, unroll length, network sizes, the objective); changing one means a new compile.
Traced fields are coefficients (learning rate, gamma, lambda, clip epsilon, ...); they are
copied into a `Hyperparams` pytree that lives in the train state, so one compiled program can
be vmapped over many settings of them.
"""

from __future__ import annotations

import dataclasses
import math
import urllib.parse
from typing import Any, NamedTuple

import jax.numpy as jnp

OBJECTIVES = ("pg", "cpi", "clip", "kl", "clip_kl")
RESETS = ("random", "rollout", "cached")
RESET_FIELDS = ("needed", "all")
ACTIVATIONS = ("tanh", "relu", "elu", "silu", "swish")
BACKENDS = ("generalized", "mjx", "positional", "spring")
SOLVER_LOOPS = ("while", "scan", "parallel")
POLICY_STDS = ("fixed", "state")
KERNEL_INITS = ("orthogonal", "lecun_uniform")
ENTROPY_ESTIMATES = ("gaussian", "sample")
OBS_STATS_UPDATES = ("after", "before")
# The networks' matrix products: XLA's default, or one of jax.lax.DotAlgorithmPreset's
# algorithms by name (LHS_RHS_ACCUMULATION), those that take float32 inputs and keep a
# float32 result. On the CPU the networks' products stay float32 whatever is chosen
# (networks.network_precision).
MATMUL_PRECISIONS = ("default", "F32_F32_F32", "TF32_TF32_F32", "TF32_TF32_F32_X3",
                     "BF16_BF16_F32", "BF16_BF16_F32_X3", "BF16_BF16_F32_X6",
                     "BF16_BF16_F32_X9")
# The networks' hidden layers' compute dtype (parameters stay float32); "auto" is bfloat16
# on an accelerator and float32 on the CPU (networks.network_dtype).
NETWORK_DTYPES = ("float32", "bfloat16", "auto")
RECOMPUTE_BOOTSTRAPS = ("cuts", "every_step")
# XLA:GPU's order for the kernels of a CUDA graph (--xla_gpu_command_buffer_scheduling_mode)
# in the compiled training programs: "default" leaves XLA's own (LHS at jax 0.11.2).
COMMAND_BUFFER_SCHEDULINGS = ("default", "LHS", "CONCURRENT", "SERIALIZE")


# The backend a `brax/<name>` env is built on when none is named: Brax's own default for its
# envs ('brax/*'), and ours for the env ppo-jax provides in place of Brax's (envs/swimmer.py).
BRAX_DEFAULT_BACKENDS = {"brax/*": "generalized", "brax/swimmer": "mjx"}


def _field(default: Any, help: str, **kwargs: Any) -> Any:
    return dataclasses.field(default=default, metadata={"help": help, **kwargs})


class Hyperparams(NamedTuple):
    """The traced coefficients of a run: float32 scalars (or a leading sweep axis under vmap)."""

    learning_rate: jnp.ndarray
    gamma: jnp.ndarray
    gae_lambda: jnp.ndarray
    clip_eps: jnp.ndarray
    kl_target: jnp.ndarray
    entropy_coef: jnp.ndarray
    value_coef: jnp.ndarray
    value_clip_eps: jnp.ndarray
    max_grad_norm: jnp.ndarray
    reward_scaling: jnp.ndarray


TRACED_FIELDS = Hyperparams._fields + ("kl_beta",)


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """Everything that defines a PPO run. Frozen; validated on construction."""

    # Environment.
    env: str = _field("pendulum", "environment name: one of ours (pendulum, cartpole, ...) or "
                      "brax/<name>, optionally brax/<name>?backend=mjx")
    backend: str | None = _field(None, "physics backend for Brax envs (generalized, mjx, "
                                 "positional, spring); default: the env's own")
    episode_length: int | None = _field(None, "time limit in env steps (truncation; with "
                                        "action_repeat, in transitions); default: the env's "
                                        "own (1000 env steps for Brax envs: with "
                                        "action_repeat=4, 250 transitions)")
    reset: str = _field("random", "auto-reset: 'random' draws a fresh start state for every "
                        "episode (one env.reset per env step); 'rollout' draws one fresh start "
                        "per env slot at the start of every rollout (an env.reset per slot per "
                        "iteration); 'cached' restarts every slot from its first state forever")
    solver_loop: str = _field("parallel", "generalized backend only: how the contact solver's "
                              "iterations run. 'scan' is Brax's own (fixed-length loops whose "
                              "finished iterations a vmapped program computes anyway); 'while' "
                              "stops once every env in the batch has finished; 'parallel' "
                              "(the default: 1.8-4.3x Brax's raw step rate on an H100) as "
                              "'while' with each line search's trials computed at once. The "
                              "same iterates (for 'parallel', up to rounding); the last two "
                              "are not differentiable through the physics")
    reset_fields: str = _field("needed", "which physics fields an auto-reset restarts: "
                               "'needed' only those later steps read (found by dead-code "
                               "elimination on the env step; the same observations, rewards "
                               "and dones, fewer selects per step, and the cached and "
                               "rollout modes store only those fields of each start), 'all' "
                               "every field of the pipeline state")
    nan_termination: bool = _field(True, "end an episode whose physics turns non-finite as "
                                   "terminated (counted in the metrics) instead of poisoning "
                                   "the batch")
    action_repeat: int = _field(1, "env steps each policy action is held for (Brax's "
                                "action_repeat): one transition's reward is their sum, and it "
                                "stops at the first that terminates. Every step count of "
                                "ppo-jax (episode_length, total_steps, the logged steps and "
                                "steps/s) counts transitions, each action_repeat env steps")
    # Shapes of an iteration.
    num_envs: int = _field(16, "parallel environments (actors), N")
    unroll_length: int = _field(128, "steps each actor runs per iteration, T")
    num_minibatches: int = _field(4, "minibatches per epoch; N*T must divide by it")
    num_epochs: int = _field(10, "epochs of minibatch SGD per iteration, K")
    sgd_unroll: int = _field(1, "minibatch steps per pass of the compiled SGD loop "
                             "(lax.scan's unroll): a speed knob only, the same updates; "
                             "larger values compile longer")
    gae_unroll: int = _field(1, "steps per pass of GAE's reverse scan (lax.scan's unroll): a "
                             "speed knob only, the same advantages; on a GPU each pass of a "
                             "loop costs launches, which matters where GAE is recomputed for "
                             "every minibatch over short segments")
    flat_optimizer: bool = _field(False, "run the SGD loop on one flat vector of all the "
                                  "parameters (Adam's moments flat too) instead of a tree of "
                                  "arrays: a speed knob only, the same updates; fewer, larger "
                                  "kernels per minibatch step on a GPU")
    command_buffer_scheduling: str = _field(
        "default", "XLA:GPU's order for the kernels it records into a CUDA graph in the run's "
        "programs, the update step and the evaluator "
        "(--xla_gpu_command_buffer_scheduling_mode; train.compiler_options): "
        "'default' keeps XLA's own (LHS, the latency-hiding scheduler's order), 'CONCURRENT' "
        "lets kernels that share no buffer run side by side, 'SERIALIZE' one after another; "
        "a speed knob only (the same kernels in another order), ignored off GPUs")
    llvm_expensive_passes: bool = _field(
        True, "run LLVM's expensive optimisation passes on the kernels XLA generates for the "
        "run's programs, the update step and the evaluator (XLA's default); False skips them "
        "(--xla_llvm_disable_expensive_passes; train.compiler_options) for a shorter compile: "
        "a start-up knob only, the same computation up to float rounding; read by XLA on the "
        "CPU and on GPUs, where ptxas still optimises the generated code")
    short_init_compile: bool = _field(True, "compile init's program, which runs once, for a "
                                      "short compile (train.init_compiler_options: on the "
                                      "CPU no LLVM optimisation, on GPUs no GEMM "
                                      "autotuning): a start-up knob only, the same state "
                                      "up to float32 rounding")
    lower_step_first: bool = _field(False, "at the start, lower the update step right after "
                                    "init's trace and before init's own lowering, so the "
                                    "step's compile (the start's longest part) begins sooner "
                                    "and init's compile runs beside it: a start-up knob only, "
                                    "the same run; off by default until a GPU host has "
                                    "measured it (on a 2-core CPU the first iteration came "
                                    "later, two compiles sharing the cores)")
    total_steps: int = _field(1_000_000, "environment steps of the whole run (with "
                              "action_repeat, transitions)")
    # Objective.
    objective: str = _field("clip", "surrogate: pg (vanilla policy gradient), cpi (unclipped "
                            "ratio), clip (clipped ratio), kl (KL penalty), clip_kl (clipped "
                            "ratio minus the KL penalty: the general form, whose traced "
                            "clip_eps=inf and kl_beta=0 give cpi, clip and kl; its beta "
                            "adapts wherever the traced kl_target is > 0)")
    clip_eps: float = _field(0.2, "clip range epsilon of the clip objective")
    kl_beta: float = _field(1.0, "KL penalty coefficient beta (the start value when adaptive)")
    kl_target: float | None = _field(None, "adaptive KL: target d_targ; beta halves when "
                                     "KL < d_targ/1.5 and doubles when KL > 1.5 d_targ. "
                                     "None keeps beta fixed")
    entropy_coef: float = _field(0.0, "entropy bonus coefficient")
    value_coef: float = _field(0.5, "value loss coefficient")
    clip_value: bool = _field(False, "clip the value loss around the old value predictions")
    value_clip_eps: float = _field(0.2, "clip range of the clipped value loss")
    # Optimisation.
    learning_rate: float = _field(3e-4, "Adam learning rate")
    adam_eps: float = _field(1e-5, "Adam epsilon")
    anneal_lr: bool = _field(False, "decay the learning rate linearly to 0 over the run")
    max_grad_norm: float = _field(0.5, "global gradient-norm clip; 0 or less turns it off")
    gamma: float = _field(0.99, "discount factor")
    gae_lambda: float = _field(0.95, "GAE lambda")
    gae_segment_length: int | None = _field(
        None, "GAE over segments of this many steps: the unroll is cut into pieces of k "
        "steps, each bootstrapping from the value of the observation after its last step "
        "(Brax's unroll_length); unroll_length must divide by it. None: GAE over the whole "
        "unroll")
    recompute_advantages: bool = _field(
        False, "recompute the advantages and value targets of every minibatch from the "
        "current value params (held constant in the gradient), as Brax does; minibatches are "
        "then made of whole segments (gae_segment_length, else whole unrolls), shuffled as "
        "units, and num_envs*unroll_length/segment must divide by num_minibatches. The "
        "value target is the recomputed lambda-return (recomputed advantage + current "
        "value); normalize_advantages normalises the recomputed advantages over the "
        "minibatch; clip_value still clips around the values of the params that collected "
        "the batch")
    recompute_bootstrap: str = _field(
        "cuts", "with recompute_advantages, where the loss evaluates the value net at next "
        "observations: 'cuts' at two per segment (its last step's next observation and the "
        "final observation of its first time-limit cut before that), taking the next step's "
        "value elsewhere, which is V(s'_t) in any batch of whole trajectories (a second cut "
        "in one segment, under a time limit shorter than the segment, bootstraps from the "
        "collecting params' value); 'every_step' at every step's next observation, for "
        "batches whose next observations are not the next steps' observations")
    # Implementation details.
    normalize_observations: bool = _field(True, "running mean/std observation normalisation")
    obs_clip: float = _field(10.0, "clip normalised observations to [-obs_clip, obs_clip]")
    obs_stats_update: str = _field(
        "after", "when the observation statistics take in the new batch: 'after' the epochs "
        "(every minibatch sees the normalisation the batch was collected with, so the first "
        "ratio is exactly 1) or 'before' them (Brax's order: SGD sees the updated "
        "normalisation, so the first ratio differs from 1 while the statistics move)")
    normalize_rewards: bool = _field(True, "scale rewards by the running std of the "
                                     "discounted return")
    reward_clip: float = _field(10.0, "clip scaled rewards to [-reward_clip, reward_clip]")
    reward_scaling: float = _field(1.0, "constant multiplier on rewards (Brax's reward_scaling)")
    normalize_advantages: bool = _field(True, "normalise advantages per minibatch")
    # Networks.
    policy_hidden: tuple[int, ...] = _field((64, 64), "policy MLP hidden sizes")
    value_hidden: tuple[int, ...] = _field((64, 64), "value MLP hidden sizes")
    activation: str = _field("tanh", "hidden activation: tanh, relu, elu, silu, swish")
    squash: bool = _field(False, "tanh-squashed Gaussian policy (log-prob corrected); "
                          "otherwise a plain Gaussian whose actions are clipped to the range")
    init_log_std: float = _field(0.0, "initial log std (of every state, for policy_std="
                                 "'state')")
    policy_std: str = _field("fixed", "Gaussian std: 'fixed' is a learned state-independent "
                             "log std; 'state' is a second policy head, std = softplus(raw) "
                             "+ min_std (Brax's)")
    min_std: float = _field(0.001, "lower bound of the std of policy_std='state'")
    kernel_init: str = _field("orthogonal", "weight initialisation: 'orthogonal' (gain "
                              "sqrt(2) hidden, 0.01 policy head, 1 value head) or "
                              "'lecun_uniform' for every layer (Brax's)")
    entropy_estimate: str = _field("gaussian", "entropy bonus: 'gaussian' is the closed-form "
                                   "entropy of the pre-squash Gaussian; 'sample' adds the tanh "
                                   "log-det-Jacobian at one reparameterised sample, an estimate "
                                   "of the squashed policy's entropy (Brax's; same as "
                                   "'gaussian' without squash)")
    policy_precision: str = _field(
        "default", "the policy network's matrix products: 'default' (XLA's choice for "
        "float32) or a jax.lax.DotAlgorithmPreset name: F32_F32_F32 (true float32), "
        "TF32_TF32_F32 (TF32 tensor cores), BF16_BF16_F32 (bfloat16 inputs, float32 sums), "
        "or their _X3/_X6/_X9 multi-pass forms; the parameters, activations and gradients "
        "stay float32. No effect on the CPU (float32 products there)")
    value_precision: str = _field(
        "default", "the value network's matrix products, as policy_precision")
    policy_dtype: str = _field(
        "float32", "the policy network's hidden layers compute in this dtype: 'float32' or "
        "'bfloat16' (their inputs, products and activations, and the gradients through them; "
        "the parameters, the optimizer and the output layer stay float32), or 'auto': "
        "bfloat16 on a GPU or TPU, float32 on the CPU (whose XLA backend runs bfloat16 "
        "products slower than float32 ones)")
    value_dtype: str = _field(
        "float32", "the value network's hidden layers' dtype, as policy_dtype")
    # Run.
    seed: int = _field(0, "random seed")
    devices: int | None = _field(None, "devices to spread the environments over; "
                                 "default all local devices")
    log_every: int = _field(1, "iterations between metric lines")
    eval_every: int = _field(0, "iterations between deterministic evaluations (0: never)")
    eval_episodes: int = _field(16, "episodes per evaluation (run in parallel)")
    eval_inline: bool = _field(
        False, "run the evaluations inside the training rollout: eval_episodes extra env "
        "slots step a frozen copy of the policy (its mode) in the same vmapped env.step as "
        "the training envs, so an evaluation costs almost no time, and its result comes "
        "ceil(episode_length / unroll_length) iterations after the snapshot it evaluates "
        "(eval_every must be at least that); one device only. The run's last evaluation "
        "is a separate one")
    checkpoint_every: int = _field(0, "iterations between checkpoints (0: only at the end)")
    keep_checkpoints: int = _field(3, "checkpoints to keep")

    def __post_init__(self) -> None:
        validate(self)

    # Derived quantities.
    @property
    def batch_size(self) -> int:
        """Transitions per iteration, N*T."""
        return self.num_envs * self.unroll_length

    @property
    def minibatch_size(self) -> int:
        return self.batch_size // self.num_minibatches

    @property
    def num_iterations(self) -> int:
        """Iterations in the run: total_steps rounded up to whole batches."""
        return max(1, math.ceil(self.total_steps / self.batch_size))

    @property
    def adaptive_kl(self) -> bool:
        """Whether beta adapts, decided statically ("kl" with a kl_target).

        For "clip_kl" the decision is traced instead: beta adapts in every run whose
        `Hyperparams.kl_target` is > 0, so fixed- and adaptive-beta runs share one program.
        """
        return self.objective == "kl" and self.kl_target is not None

    def hyperparams(self) -> Hyperparams:
        """The traced coefficients as float32 scalars."""
        values = {name: getattr(self, name) for name in Hyperparams._fields}
        if values["kl_target"] is None:
            values["kl_target"] = 0.0
        return Hyperparams(**{k: jnp.asarray(v, jnp.float32) for k, v in values.items()})

    def replace(self, **changes: Any) -> PPOConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PPOConfig:
        known = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise ValueError(f"unknown config field(s): {', '.join(unknown)}")
        values = dict(data)
        for name in ("policy_hidden", "value_hidden"):
            if name in values and values[name] is not None:
                values[name] = tuple(values[name])
        return cls(**values)


def compiler_options(config: PPOConfig) -> dict[str, Any]:
    """XLA options for a run's programs (the update step and the evaluator; pass them to
    your own `jax.jit` of `train.make_train`): `config.command_buffer_scheduling` where it
    is not "default" (XLA reads it on every platform and uses it on GPUs only), and no
    expensive LLVM passes where `config.llvm_expensive_passes` is off (on every platform).
    Empty where the config keeps XLA's defaults."""
    options: dict[str, Any] = {}
    if config.command_buffer_scheduling != "default":
        options["xla_gpu_command_buffer_scheduling_mode"] = config.command_buffer_scheduling
    if not config.llvm_expensive_passes:
        options["xla_llvm_disable_expensive_passes"] = True
    return options


def _check(ok: bool, field: str, message: str) -> None:
    if not ok:
        raise ValueError(f"{field}: {message}")


def validate(config: PPOConfig) -> None:
    """Raise ValueError naming the first bad field and what it allows."""
    c = config
    _check(c.objective in OBJECTIVES, "objective",
           f"unknown objective {c.objective!r}; choose one of: {', '.join(OBJECTIVES)}")
    for name, choices in (("reset", RESETS), ("reset_fields", RESET_FIELDS),
                          ("solver_loop", SOLVER_LOOPS),
                          ("activation", ACTIVATIONS),
                          ("policy_std", POLICY_STDS), ("kernel_init", KERNEL_INITS),
                          ("entropy_estimate", ENTROPY_ESTIMATES),
                          ("obs_stats_update", OBS_STATS_UPDATES),
                          ("policy_precision", MATMUL_PRECISIONS),
                          ("value_precision", MATMUL_PRECISIONS),
                          ("policy_dtype", NETWORK_DTYPES), ("value_dtype", NETWORK_DTYPES),
                          ("recompute_bootstrap", RECOMPUTE_BOOTSTRAPS),
                          ("command_buffer_scheduling", COMMAND_BUFFER_SCHEDULINGS)):
        value = getattr(c, name)
        _check(value in choices, name, f"got {value!r}; choose one of: {', '.join(choices)}")
    for net in ("policy", "value"):
        _check(getattr(c, f"{net}_dtype") == "float32"
               or getattr(c, f"{net}_precision") == "default", f"{net}_precision",
               f"must be 'default' with {net}_dtype={getattr(c, f'{net}_dtype')!r} (the "
               f"algorithms take float32 inputs), got {getattr(c, f'{net}_precision')!r}")
    _check(c.backend is None or c.backend in BACKENDS, "backend",
           f"got {c.backend!r}; choose one of: {', '.join(BACKENDS)}")
    _check(isinstance(c.env, str) and bool(c.env), "env", "must be a non-empty name")
    for name in ("action_repeat", "num_envs", "unroll_length", "num_minibatches",
                 "num_epochs", "sgd_unroll", "gae_unroll", "total_steps", "log_every",
                 "eval_episodes", "keep_checkpoints"):
        value = getattr(c, name)
        _check(isinstance(value, int) and not isinstance(value, bool) and value > 0, name,
               f"must be a positive integer, got {value!r}")
    for name in ("eval_every", "checkpoint_every", "seed"):
        value = getattr(c, name)
        _check(isinstance(value, int) and value >= 0, name,
               f"must be a non-negative integer, got {value!r}")
    _check(not c.eval_inline or c.eval_every > 0, "eval_inline",
           "needs eval_every > 0 (iterations between the snapshots it evaluates)")
    if c.episode_length is not None:
        _check(isinstance(c.episode_length, int) and c.episode_length > 0, "episode_length",
               f"must be a positive integer or None, got {c.episode_length!r}")
    if c.devices is not None:
        _check(isinstance(c.devices, int) and c.devices > 0, "devices",
               f"must be a positive integer or None, got {c.devices!r}")
    segment = c.gae_segment_length
    if segment is not None:
        _check(isinstance(segment, int) and not isinstance(segment, bool) and segment > 0,
               "gae_segment_length", f"must be a positive integer or None, got {segment!r}")
    check_batch_shape(c, c.unroll_length, c.num_envs)
    for name in ("gamma", "gae_lambda"):
        value = getattr(c, name)
        _check(_is_number(value) and 0.0 <= value <= 1.0, name,
               f"must lie in [0, 1], got {value!r}")
    _check(_is_number(c.learning_rate) and c.learning_rate > 0, "learning_rate",
           f"must be positive, got {c.learning_rate!r}")
    for name in ("adam_eps", "obs_clip", "reward_clip", "reward_scaling", "clip_eps",
                 "value_clip_eps"):
        value = getattr(c, name)
        _check(_is_number(value) and value > 0, name, f"must be positive, got {value!r}")
    for name in ("kl_beta", "entropy_coef", "value_coef"):
        value = getattr(c, name)
        _check(_is_number(value) and value >= 0, name, f"must be non-negative, got {value!r}")
    _check(_is_number(c.max_grad_norm), "max_grad_norm", f"must be a number, got "
           f"{c.max_grad_norm!r}")
    _check(_is_number(c.init_log_std), "init_log_std", "must be a finite number")
    _check(_is_number(c.min_std) and c.min_std > 0, "min_std",
           f"must be positive, got {c.min_std!r}")
    if c.policy_std == "state":
        _check(c.init_log_std > math.log(c.min_std), "init_log_std",
               f"the initial std exp({c.init_log_std!r}) must exceed min_std = "
               f"{c.min_std!r} with policy_std='state'")
    if c.kl_target is not None:
        _check(_is_number(c.kl_target) and c.kl_target > 0, "kl_target",
               f"must be positive or None, got {c.kl_target!r}")
    for name in ("policy_hidden", "value_hidden"):
        sizes = getattr(c, name)
        _check(isinstance(sizes, tuple) and all(isinstance(s, int) and s > 0 for s in sizes),
               name, f"must be a tuple of positive integers, got {sizes!r}")


def check_batch_shape(config: PPOConfig, num_steps: int, num_envs: int) -> None:
    """Raise ValueError naming the field when a `[num_steps, num_envs]` batch does not split
    into the config's segments and minibatches."""
    c = config
    batch_size = num_steps * num_envs
    _check(batch_size % c.num_minibatches == 0, "num_minibatches",
           f"the batch num_envs*unroll_length = {num_envs}*{num_steps} = "
           f"{batch_size} does not divide into {c.num_minibatches} minibatches")
    segment = num_steps if c.gae_segment_length is None else c.gae_segment_length
    _check(num_steps % segment == 0, "gae_segment_length",
           f"unroll_length = {num_steps} does not divide into segments of {segment} steps")
    segments = batch_size // segment
    _check(not c.recompute_advantages or segments % c.num_minibatches == 0,
           "recompute_advantages", f"needs minibatches of whole segments, but the "
           f"num_envs*unroll_length/segment = {num_envs}*{num_steps}/{segment} = {segments} "
           f"segments do not divide into {c.num_minibatches} minibatches")


def _is_number(value: Any) -> bool:
    return (isinstance(value, (int, float)) and not isinstance(value, bool)
            and math.isfinite(value))


# What every Brax preset shares (see the comment above the Brax presets in PRESETS).
_BRAX_COMMON: dict[str, Any] = dict(
    reset="cached", recompute_advantages=True, obs_stats_update="before", obs_clip=1e6,
    episode_length=1000, num_minibatches=32, gae_lambda=0.95,
    learning_rate=3e-4, objective="clip", clip_eps=0.3, value_coef=0.5, max_grad_norm=0.0,
    adam_eps=1e-8, anneal_lr=False, normalize_observations=True, normalize_rewards=False,
    normalize_advantages=True, squash=True, policy_std="state", min_std=0.001,
    init_log_std=math.log(math.log(2.0) + 0.001), kernel_init="lecun_uniform",
    entropy_estimate="sample", policy_hidden=(32, 32, 32, 32),
    value_hidden=(256, 256, 256, 256, 256), activation="swish",
    # A speed knob only (the same updates). brax_ant on an H200: the optimizer ran 5 kernels
    # a minibatch step with it against 49 without (1.8 against 8.6 ms an iteration; kernel
    # profiles of 2026-12-22, mjx with it, generalized without: the optimizer is the same
    # program on both), and it took 5.3-5.8 ms off the SGD phase alone and 2.3-2.5 s off the
    # compile in the A/Bs of 2026-12-20 and 12-21 (benchmarks/RESULTS.md, "Variants of the
    # SGD phase"). Until 2026-12-22 the presets had it off.
    flat_optimizer=True,
)


# Presets: named starting points; any field can still be overridden.
PRESETS: dict[str, dict[str, Any]] = {
    # The paper's MuJoCo settings (Schulman et al. 2017, Table 3): one actor, horizon 2048,
    # Adam 3e-4, 10 epochs, minibatch 64, gamma 0.99, lambda 0.95, clip 0.2, 64-64 tanh
    # policy with state-independent log std, separate value net, no entropy bonus.
    "paper": dict(
        num_envs=1, unroll_length=2048, num_minibatches=32, num_epochs=10,
        learning_rate=3e-4, gamma=0.99, gae_lambda=0.95, objective="clip", clip_eps=0.2,
        entropy_coef=0.0, total_steps=1_000_000, policy_hidden=(64, 64),
        value_hidden=(64, 64), activation="tanh",
    ),
    # The paper's MuJoCo settings with the horizon of 2048 split across 64 actors of 32 steps
    # (the batch and the minibatches of 64 as in Table 3), so that many runs vmap on one GPU;
    # the start of the paper's reproductions (scripts/reproduce_paper.py). The objective is the
    # general "clip_kl": each run's clip_eps, kl_beta and kl_target are set per lane.
    "paper_brax": dict(
        num_envs=64, unroll_length=32, num_minibatches=32, num_epochs=10,
        learning_rate=3e-4, gamma=0.99, gae_lambda=0.95, objective="clip_kl", clip_eps=0.2,
        kl_beta=0.0, entropy_coef=0.0, total_steps=1_000_000, episode_length=1000,
        policy_hidden=(64, 64), value_hidden=(64, 64), activation="tanh",
    ),
    # Pendulum on a laptop CPU: 16 actors x 128 steps, 4 minibatches of 512.
    "pendulum": dict(
        env="pendulum", num_envs=16, unroll_length=128, num_minibatches=4, num_epochs=10,
        learning_rate=1e-3, gamma=0.95, gae_lambda=0.95, objective="clip", clip_eps=0.2,
        entropy_coef=0.0, total_steps=300_000, anneal_lr=True, log_every=10,
    ),
    # Brax tasks: Brax's PPO as brax.training.agents.ppo (0.14.2) runs it, so that a
    # brax_* preset learns like Brax's trainer. That includes Brax's cached resets
    # (reset="cached"; brax_ant on mjx: "random", PRESET_BACKEND_FIELDS below), its
    # advantages recomputed per minibatch from the current value net over unroll-length
    # segments (gae_segment_length = Brax's unroll_length,
    # recompute_advantages), its normaliser order (obs_stats_update="before") and no
    # observation clip (obs_clip=1e6). With all four, ours matched Brax's eval return at
    # equal steps on CPU-scale generalized Ant (2 seeds, benchmarks/RESULTS.md, "Learning
    # parity"); with none of them it learned about 4x slower. Left out one at a time (3 seeds),
    # only the per-minibatch advantages cost beyond the seed spread. On an H100, brax_ant on
    # generalized passed an eval return of 6,000 at 26.2M steps (Brax's trainer: 20.6M); on
    # mjx both stay near 3,500 at 50M (RESULTS.md, "Learning check"). The rest: the PPO settings
    # Brax publishes in its training notebook
    # (github.com/google/brax, notebooks/training.ipynb, `train_fn` per env) and the
    # defaults of brax.training.agents.ppo (0.14.2): clip 0.3, GAE lambda 0.95, value
    # coefficient 0.5, no gradient clipping (max_grad_norm=None there, 0 here), Adam eps
    # 1e-8, advantages normalised, observations normalised, rewards only multiplied by
    # reward_scaling; networks of brax.training.agents.ppo.networks: policy (32,)*4, value
    # (256,)*5, swish, lecun_uniform kernels in every layer, zero biases; a tanh-squashed
    # Gaussian whose std is a second head, softplus(raw) + 0.001 (policy_std="state",
    # init_log_std = log(softplus(0) + 0.001): the head's bias starts at 0, as Brax's);
    # the entropy bonus is Brax's one-sample estimate of the squashed entropy.
    #
    # Shapes. One Brax update collects batch_size * num_minibatches / num_envs unrolls of
    # unroll_length steps in every env (GAE within each unroll), then runs
    # num_updates_per_batch epochs of num_minibatches SGD steps of batch_size unrolls each.
    # Ours collects one unroll of unroll_length steps per env, so we set unroll_length to
    # Brax's unroll_length * batch_size * num_minibatches / num_envs: the same transitions
    # per update, the same minibatch count and size, the same epochs (GAE runs over the
    # unroll in segments of Brax's unroll_length, recomputed per minibatch).
    # Ant: 4096 envs, batch 2048, 32 minibatches, unroll 5, 4 epochs: 2048*32/4096 = 16
    # unrolls of 5 -> 80 steps; 327,680 transitions, minibatches of 10,240.
    # gae_unroll=5 (a speed knob: the same advantages) unrolls each 5-step segment's GAE
    # scan whole: on an H100 (mjx, 2026-12-15) the SGD phase took 98.9 ms per iteration
    # against 121.5 ms with 1, ours 861k steps/s against 812k, compile 18.7 s against 17.4
    # (benchmarks/gae_unroll_ab_h100.json). brax_humanoid and brax_halfcheetah: below; not measured
    # for the others.
    "brax_ant": dict(
        **_BRAX_COMMON,
        gae_segment_length=5, gae_unroll=5,
        env="brax/ant", num_envs=4096, unroll_length=80, num_epochs=4, total_steps=50_000_000,
        gamma=0.97, entropy_coef=1e-2, reward_scaling=10.0,
        # The value net's hidden layers in bfloat16 on a GPU (float32 on the CPU). NVIDIA
        # H200, 2026-12-24: the SGD phase alone 72.0 -> 54.2 ms an iteration on mjx, and
        # ours/raw 0.734 -> 0.779 (mjx) and 0.730 -> 0.753 (generalized) in a process each;
        # generalized Ant still passed an eval return of 6,000 (66.6 s and 77.3 s on the run's
        # clock, two runs of seed 0, against Brax's 142.3 s on the same card that session;
        # benchmarks/RESULTS.md, "The value net in bfloat16"). The policy stays float32: in
        # bfloat16 too, the whole step in one process (bench_sgd.py --phase step, H200,
        # 2026-12-24) took 0.7 ms (mjx) and 4.1 ms (generalized) off an iteration of
        # 288-416 ms, and no learning run of it has been compared with Brax's.
        value_dtype="auto",
        # Two minibatch steps per pass of the SGD loop (the same updates): the whole step in
        # one process, H200, 2026-12-24, 288.5 -> 282.9 ms an iteration (mjx) and 415.9 ->
        # 411.7 ms (generalized); ours 1.180M -> 1.196M steps/s on mjx, a process each
        # (RESULTS.md, "Two minibatch steps a pass").
        sgd_unroll=2,
    ),
    # HalfCheetah: 2048 envs, batch 512, 32 minibatches, unroll 20, 8 epochs, gamma 0.95,
    # entropy 1e-3, reward scaling 1: 512*32/2048 = 8 unrolls of 20 -> 160 steps.
    # gae_unroll=20 unrolls each segment's GAE scan whole: on an H100 (mjx, 4096 envs x 80
    # steps, 2026-12-23) ours trained at 151.5k steps/s against 133.7k with 1 (0.90 and 0.79
    # of the raw step's 168k), compile 29.7 s against 26.0 s, one process each
    # (benchmarks/gae_unroll_halfcheetah_ab_h100_2026-12-23.json).
    "brax_halfcheetah": dict(
        **_BRAX_COMMON,
        gae_segment_length=20, gae_unroll=20,
        env="brax/halfcheetah", num_envs=2048, unroll_length=160, num_epochs=8,
        total_steps=50_000_000, gamma=0.95, entropy_coef=1e-3, reward_scaling=1.0,
    ),
    # Humanoid: 2048 envs, batch 1024, 32 minibatches, unroll 10, 8 epochs, gamma 0.97,
    # entropy 1e-3, reward scaling 0.1: 1024*32/2048 = 16 unrolls of 10 -> 160 steps.
    # gae_unroll=10 unrolls each segment's GAE scan whole, as brax_ant does: on an H100
    # (mjx, 4096 envs x 80 steps, 2026-12-23) an iteration took 618.8 ms against 682.7 ms
    # with 1, ours 529.5k steps/s against 480.0k, compile 24.0 s against 31.6 s, one
    # process each (benchmarks/gae_unroll_humanoid_ab_h100_2026-12-23.json).
    "brax_humanoid": dict(
        **_BRAX_COMMON,
        gae_segment_length=10, gae_unroll=10,
        env="brax/humanoid", num_envs=2048, unroll_length=160, num_epochs=8,
        total_steps=50_000_000, gamma=0.97, entropy_coef=1e-3, reward_scaling=0.1,
    ),
    # The paper's tasks that Brax publishes PPO settings for (for Hopper and Walker2d the
    # notebook publishes SAC only, for Swimmer nothing). InvertedPendulum: 2048 envs, batch
    # 1024, 32 minibatches, unroll 5, 4 epochs, gamma 0.97, entropy 1e-2, reward scaling 10,
    # 2M steps: 1024*32/2048 = 16 unrolls of 5 -> 80 steps.
    "brax_inverted_pendulum": dict(
        **_BRAX_COMMON,
        gae_segment_length=5,
        env="brax/inverted_pendulum", num_envs=2048, unroll_length=80, num_epochs=4,
        total_steps=2_000_000, gamma=0.97, entropy_coef=1e-2, reward_scaling=10.0,
    ),
    # InvertedDoublePendulum: as InvertedPendulum, 20M steps.
    "brax_inverted_double_pendulum": dict(
        **_BRAX_COMMON,
        gae_segment_length=5,
        env="brax/inverted_double_pendulum", num_envs=2048, unroll_length=80, num_epochs=4,
        total_steps=20_000_000, gamma=0.97, entropy_coef=1e-2, reward_scaling=10.0,
    ),
    # Reacher: 2048 envs, batch 256, 32 minibatches, unroll 50, 8 epochs, gamma 0.95,
    # entropy 1e-3, reward scaling 5, each action repeated 4 times (action_repeat=4), 50M
    # env steps: 256*32/2048 = 4 unrolls of 50 -> 200 transitions. Brax counts env steps
    # (its episode of 1000 steps is 250 transitions, its 50M steps 12.5M transitions); we
    # count transitions.
    "brax_reacher": dict(
        _BRAX_COMMON,  # its episode_length overridden
        gae_segment_length=50, action_repeat=4, episode_length=250,
        env="brax/reacher", num_envs=2048, unroll_length=200, num_epochs=8,
        total_steps=12_500_000, gamma=0.95, entropy_coef=1e-3, reward_scaling=5.0,
    ),
}


# A preset's fields that depend on the run's physics backend: {preset: {backend: fields}},
# over the preset's own fields and under any field the caller sets. A run that names no
# backend gets the fields of its env's default one (BRAX_DEFAULT_BACKENDS).
PRESET_BACKEND_FIELDS: dict[str, dict[str, dict[str, Any]]] = {
    # mjx Ant trains faster with a fresh start every episode than with Brax's cached starts,
    # and learns as well: in a fresh process of its own each, on H100s on two days, random at
    # 1.03M steps/s (2026-12-22, 2 processes; 2026-12-23, 1) against cached at 0.86-0.90M
    # (3 processes); 50M steps of one seed reached a best eval of 3,584 with random
    # (2026-12-23) and 3,534 with cached (2026-12-13), where Brax's own PPO reaches 3,561
    # (benchmarks/RESULTS.md, "Random resets on mjx Ant"). On generalized random is the
    # slowest mode (715k against 760k cached, H100, 2026-12-22), so that keeps cached.
    # Generalized Ant's kernels run side by side: 833,616 -> 1,022,447 steps/s with
    # command_buffer_scheduling="CONCURRENT" (H200, 2026-12-25, a process each); on mjx the
    # same schedule slowed the physics more than it sped up SGD (1,208,101 -> 1,152,924),
    # so mjx keeps XLA's own (benchmarks/RESULTS.md, "XLA's command-buffer schedule").
    # Without LLVM's expensive passes generalized Ant's update step compiled in 11.3 s
    # against 16.5 s and the first iteration came at 22.0 s against 30.2 s, at the same
    # speed (1,031,263 against 1,021,207 steps/s; H200, 2026-12-25, one process each, so
    # the flag's share of the gain is not separated from the spread between processes;
    # benchmarks/RESULTS.md, "LLVM's expensive passes"). mjx is not measured yet.
    "brax_ant": {"mjx": dict(reset="random"),
                 "generalized": dict(command_buffer_scheduling="CONCURRENT",
                                     llvm_expensive_passes=False)},
    # The same on generalized HalfCheetah: 431,521 -> 500,363 steps/s, the raw step 573,648
    # -> 619,052 under the same schedule (H200, 2026-12-25, a process each); mjx
    # HalfCheetah under CONCURRENT is not measured, so it keeps XLA's own.
    "brax_halfcheetah": {"generalized": dict(command_buffer_scheduling="CONCURRENT")},
}


def _backend_of(values: dict[str, Any]) -> str | None:
    """The backend a run of these fields uses: its `backend`, else its env name's
    `?backend=` option, else the env's own default (`BRAX_DEFAULT_BACKENDS`); None for an
    env without backends."""
    if values.get("backend") is not None:
        return values["backend"]
    base, _, query = str(values.get("env", "")).partition("?")
    named = urllib.parse.parse_qs(query).get("backend", [None])[-1]
    if named is not None or not base.startswith("brax/"):
        return named
    return BRAX_DEFAULT_BACKENDS.get(base, BRAX_DEFAULT_BACKENDS["brax/*"])


def preset_fields(preset: str, **overrides: Any) -> dict[str, Any]:
    """A preset's fields for a run with `overrides` (its backend picks the preset's
    `PRESET_BACKEND_FIELDS`), the overrides applied on top; not validated.

    Raises:
      ValueError: for an unknown preset.
    """
    if preset not in PRESETS:
        raise ValueError(f"preset: unknown preset {preset!r}; choose one of: "
                         f"{', '.join(sorted(PRESETS))}")
    values = {**PRESETS[preset], **overrides}
    by_backend = PRESET_BACKEND_FIELDS.get(preset, {})
    return {**values, **by_backend.get(_backend_of(values), {}), **overrides}


def make_config(preset: str | None = None, **overrides: Any) -> PPOConfig:
    """Build a validated config from a preset (its fields for the run's backend; see
    `PRESET_BACKEND_FIELDS`) and field overrides.

    Raises:
      ValueError: for an unknown preset or field, or an invalid value.
    """
    values = dict(overrides) if preset is None else preset_fields(preset, **overrides)
    return PPOConfig.from_dict(values)
