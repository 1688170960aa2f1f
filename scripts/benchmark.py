"""Throughput benchmark: the raw env-step rate, our PPO and Brax's own PPO, on one card.

    python scripts/benchmark.py --gpu            # the issue's table; one 10-minute GPU call
    python scripts/benchmark.py --tiny           # the same code at toy sizes (CPU smoke test)

For every row (env, backend, num_envs) it measures, on the same device and in one run:

1. raw: `lax.scan` of the vmapped `env.step` of the raw Brax env with uniform random actions
   (no wrappers, no policy, no learning), compile excluded: the ceiling for that env, timed
   in a worker process that runs nothing else (ours' worker times it again after ours,
   `raw_after_sps`: a program can run slower after another has run in its process);
2. ours: `ppo_jax.make_update_step` (compile timed ahead of time), env steps per second over
   whole iterations, and the time from the worker process's launch to its first iteration
   (with the end of each piece of the start in `ours_start_marks`: the worker's code began,
   the step built, init traced, the step's lowering began, init lowered, init compiled,
   init done, the step lowered, compiled, its first iteration); where
   asked, the same with the preset's other reset modes, the SGD phase alone (`ppo_update`
   on a batch of the same shape) and an evaluation; with `--raw-first` the raw rate before ours too;
3. Brax: `brax.training.agents.ppo.train` with the same env, backend, num_envs and the same
   transitions, minibatches and epochs per update (see PRESETS in ppo_jax.config for how
   our unroll relates to Brax's unroll and batch size); its steps per second and compile
   time from its progress_fn (one training step per epoch, evals off), then an evaluation.

Both evaluations run the same code: `eval_envs` envs of the raw env for `episode_length`
steps with the stochastic policy (Brax's default, deterministic_eval=False) and report the
mean return of each env's first episode, after the same number of env steps.

Each (row, trainer) pair, and each row's raw rate, runs in its own worker process, so
"launch to first iteration" includes interpreter start, imports and compilation, and one
failing or slow measurement cannot take the others down. Every worker has a time budget;
the whole run has a deadline. Results go to `--out` (benchmarks/ by default) and to $OUT
when that is set. Rows this run does not measure (other `--rows`, or a row whose workers
measured fewer of the raw, ours and Brax rates than its earlier row has) keep their earlier
results there, each with its own date and card, a partial re-run riding along as
`partial_rerun`; `--no-merge` writes this run's rows alone.
The GPU table refuses to run where JAX has no GPU (`--tiny` is the CPU version).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import functools
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent


@dataclasses.dataclass(frozen=True)
class Row:
    """One benchmark row; ours and Brax see the same data per update."""

    env: str                 # Brax env name
    backend: str
    preset: str              # ppo_jax preset with the Brax task's settings
    num_envs: int
    unroll_length: int       # ours: steps per env per iteration
    brax_unroll_length: int  # Brax: steps per unroll; Brax batch_size follows from it
    episode_length: int = 1000
    num_minibatches: int | None = None  # default: the preset's
    num_epochs: int | None = None       # default: the preset's
    evaluate: bool = False
    reset_variants: bool = False  # also time ours with the other reset modes
    sgd_breakdown: bool = True    # also time the SGD phase alone
    target_s: float = 5.0         # time spent on the timed iterations of each trainer
    min_iterations: int = 3
    max_iterations: int = 40
    raw_steps: int = 200          # scan length of one raw measurement call
    eval_envs: int = 128
    ours_budget_s: float = 200.0
    brax_budget_s: float = 150.0
    raw_budget_s: float = 90.0    # the raw worker's
    solver_loop: str | None = None  # ours and raw on generalized; None: the preset's
    config_changes: dict[str, Any] | None = None  # --set FIELD=VALUE, over the preset
    # Where ours' worker stops early: "start", after its first two iterations (--start-repeats);
    # "rate", once its rate is timed (--reset-processes); None: the whole worker.
    stop_after: str | None = None
    raw_first: bool = False       # also time the raw env step before ours (--raw-first)

    @property
    def name(self) -> str:
        loop = f"/{self.solver_loop}" if self.solver_loop not in (None, "scan") else ""
        return f"{self.env}/{self.backend}/{self.num_envs}{loop}"


# Brax's published settings at 4096 envs: Ant exactly; HalfCheetah and Humanoid moved from
# 2048 to 4096 envs with the same 327,680 transitions per update (Brax batch_size 512 and
# 1024 as published, 4 and 8 unrolls per env instead of 8 and 16).
GPU_ROWS = [
    Row("ant", "mjx", "brax_ant", 4096, 80, 5, reset_variants=True, target_s=3.0,
        ours_budget_s=130.0, brax_budget_s=100.0),
    Row("ant", "generalized", "brax_ant", 4096, 80, 5, reset_variants=True, target_s=3.0,
        ours_budget_s=130.0, brax_budget_s=100.0),
    Row("humanoid", "mjx", "brax_humanoid", 4096, 80, 10, sgd_breakdown=False, target_s=2.0,
        ours_budget_s=90.0, brax_budget_s=90.0),
    Row("halfcheetah", "mjx", "brax_halfcheetah", 4096, 80, 20, sgd_breakdown=False,
        target_s=2.0, ours_budget_s=90.0, brax_budget_s=90.0),
    Row("halfcheetah", "generalized", "brax_halfcheetah", 4096, 80, 20, sgd_breakdown=False,
        target_s=2.0, ours_budget_s=90.0, brax_budget_s=90.0),
]
# CPU smoke test: the same code paths at toy sizes.
TINY_ROWS = [
    Row("inverted_pendulum", "generalized", "brax_inverted_pendulum", 8, 16, 4,
        episode_length=100, num_minibatches=4, num_epochs=2, evaluate=True,
        reset_variants=True, target_s=0.5, min_iterations=2, max_iterations=4, raw_steps=20,
        eval_envs=8, ours_budget_s=400.0, brax_budget_s=400.0, raw_budget_s=300.0),
]
TINY_MJX_ROWS = [dataclasses.replace(TINY_ROWS[0], backend="mjx")]


# ----------------------------------------------------------------------------------------
# Workers (run in their own process).


def _now() -> float:
    return time.time()


class _Recorder:
    """Writes the worker's results to a JSON file after every measurement."""

    def __init__(self, path: str):
        self.path = path
        self.data: dict[str, Any] = {"errors": []}

    def set(self, **values: Any) -> None:
        self.data.update(values)
        self.flush()

    def error(self, what: str, exc: BaseException) -> None:
        self.data["errors"].append(f"{what}: {type(exc).__name__}: {str(exc)[:300]}")
        self.flush()

    def flush(self) -> None:
        tmp = self.path + ".tmp"
        with open(tmp, "w") as f:
            json.dump(self.data, f)
        os.replace(tmp, self.path)


def _log(message: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {message}", flush=True)


def _ppo_settings(row: Row) -> dict[str, Any]:
    """The preset's fields with this row's shape (our field names)."""
    from ppo_jax.config import preset_fields

    settings = preset_fields(row.preset, env=f"brax/{row.env}", backend=row.backend,
                             num_envs=row.num_envs, unroll_length=row.unroll_length,
                             episode_length=row.episode_length)
    if settings.get("gae_segment_length"):  # the preset's segments are Brax's unrolls
        settings["gae_segment_length"] = row.brax_unroll_length
    if row.num_minibatches is not None:
        settings["num_minibatches"] = row.num_minibatches
    if row.num_epochs is not None:
        settings["num_epochs"] = row.num_epochs
    if row.solver_loop is not None:
        settings["solver_loop"] = row.solver_loop
    settings.update(row.config_changes or {})
    return settings


def _compiler_options(row: Row) -> dict[str, Any] | None:
    """Our config's XLA options (`config.compiler_options`: its command-buffer schedule and
    LLVM passes) for the row's programs it does not compile itself (the raw step, the parts
    timed alone, the evaluations); Brax's trainer gets them as `XLA_FLAGS`. None where there
    are none."""
    from ppo_jax.config import compiler_options

    return compiler_options(_ours_config(row)) or None


def _flag_value(value: Any) -> str:
    """An XLA option's value as `XLA_FLAGS` spells it (booleans as true/false)."""
    return str(value).lower() if isinstance(value, bool) else str(value)


def brax_kwargs(row: Row) -> dict[str, Any]:
    """`brax.training.agents.ppo.train` arguments with the same data per update as ours."""
    s = _ppo_settings(row)
    unrolls_per_env, rest = divmod(row.unroll_length, row.brax_unroll_length)
    assert rest == 0, "our unroll must be a whole number of Brax unrolls"
    batch_size, rest = divmod(row.num_envs * unrolls_per_env, s["num_minibatches"])
    assert rest == 0, "Brax's batch_size * num_minibatches must be num_envs * unrolls"
    return dict(
        num_envs=row.num_envs, episode_length=row.episode_length,
        unroll_length=row.brax_unroll_length, batch_size=batch_size,
        num_minibatches=s["num_minibatches"], num_updates_per_batch=s["num_epochs"],
        learning_rate=s["learning_rate"], entropy_cost=s["entropy_coef"],
        discounting=s["gamma"], gae_lambda=s["gae_lambda"],
        reward_scaling=s["reward_scaling"], clipping_epsilon=s["clip_eps"],
        vf_loss_coefficient=s["value_coef"],
        max_grad_norm=s["max_grad_norm"] if s["max_grad_norm"] > 0 else None,
        normalize_observations=s["normalize_observations"],
        normalize_advantage=s["normalize_advantages"],
    )


def _time_calls(fn, state, *, target_s: float, min_calls: int, max_calls: int):
    """Calls `state = fn(state)` until target_s has passed; returns (state, call times)."""
    import jax

    times = []
    start = time.perf_counter()
    while len(times) < max_calls and (len(times) < min_calls
                                      or time.perf_counter() - start < target_s):
        t = time.perf_counter()
        state = fn(state)
        jax.block_until_ready(state)
        times.append(time.perf_counter() - t)
    return state, times


def synthetic_batch(config: Any, obs_dim: int, action_dim: int, seed: int = 0) -> Any:
    """A `Transition` batch of the config's shape `[unroll_length, num_envs, ...]` (numpy,
    float32) of standard normal draws and no episode ends: what the SGD phase alone is timed
    on. Its time does not depend on the values (the phase has no data-dependent control
    flow), only on the shapes."""
    import numpy as np

    from ppo_jax.rollout import Transition

    rng = np.random.default_rng(seed)
    shape = (config.unroll_length, config.num_envs)

    def normal(*dims):
        return rng.standard_normal(shape + dims).astype(np.float32)

    return Transition(obs=normal(obs_dim), raw_actions=normal(action_dim),
                      log_probs=normal() - 5.0, rewards=normal(),
                      terminations=np.zeros(shape, np.float32),
                      truncations=np.zeros(shape, np.float32), next_obs=normal(obs_dim))


def _first_episode_return(env, act, params, key, num_envs: int, episode_length: int):
    """Mean return of every env's first episode (capped at episode_length), raw env.

    The raw env does not reset, so an env keeps stepping after its episode ended; what it
    computes then is masked out with `where` (a physics blow-up after the end, NaN, must not
    reach the sum: 0 * NaN is NaN). A step whose reward or observation is not finite ends
    a live episode, as a NaN terminates an episode in training, without adding its reward.
    """
    import jax
    import jax.numpy as jnp

    reset_key, act_key = jax.random.split(key)
    state = jax.vmap(env.reset)(jax.random.split(reset_key, num_envs))

    def one_step(carry, step_key):
        state, total, alive = carry
        state = jax.vmap(env.step)(state, act(params, state.obs, step_key))
        finite = jnp.isfinite(state.reward) & jnp.all(jnp.isfinite(state.obs), axis=-1)
        total = total + jnp.where(alive & finite, state.reward, 0.0)
        alive = alive & finite & (state.done == 0)
        return (state, total, alive), None

    carry = (state, jnp.zeros((num_envs,), jnp.float32), jnp.ones((num_envs,), bool))
    (_, total, _), _ = jax.lax.scan(one_step, carry,
                                    jax.random.split(act_key, episode_length))
    return jnp.mean(total)


def _raw_env(row: Row, solver_loop: str):
    """The row's raw Brax env; `solver_loop` as `PPOConfig.solver_loop` ("scan": Brax's own)."""
    from ppo_jax import environments

    return environments.make_base_env(f"brax/{row.env}", row.backend, solver_loop)


def measure_raw(row: Row, rec: _Recorder, budget_end: float, solver_loop: str,
                field: str = "raw") -> None:
    """Raw env-step rate: scan of vmapped env.step, uniform random actions in the env's
    action range ([-1, 1] for Brax's envs), with our preset's solver loop. Records
    `<field>_sps`, `<field>_compile_s`, `<field>_calls`, `<field>_steps_per_call` and
    `<field>_call_s_spread`."""
    import jax

    from ppo_jax import environments

    env = _raw_env(row, solver_loop)
    keys = jax.random.split(jax.random.PRNGKey(1), row.num_envs)
    state = jax.jit(jax.vmap(env.reset))(keys)

    def run(state, key):
        return environments.random_rollout(env, state, key, row.raw_steps)[0]

    t = time.perf_counter()
    compiled = jax.jit(run, donate_argnums=(0,)).lower(state, jax.random.PRNGKey(2)).compile(
        _compiler_options(row))
    compile_s = time.perf_counter() - t
    counter = [0]

    def call(state):
        counter[0] += 1
        return compiled(state, jax.random.PRNGKey(100 + counter[0]))

    state = call(state)  # warm-up
    jax.block_until_ready(state)
    target = min(3.0, max(0.5, budget_end - _now() - 5.0))
    _, times = _time_calls(call, state, target_s=target, min_calls=2, max_calls=200)
    steps = row.raw_steps * row.num_envs
    rec.set(**{f"{field}_sps": steps * len(times) / sum(times), f"{field}_compile_s": compile_s,
               f"{field}_calls": len(times), f"{field}_steps_per_call": steps,
               f"{field}_call_s_spread": [min(times), max(times)]})
    label = {"raw": "raw", "raw_first": "raw before ours",
             "raw_after": "raw after ours"}.get(field, field)
    _log(f"{label} {row.name}: {rec.data[f'{field}_sps']:,.0f} steps/s "
         f"(compile {compile_s:.1f} s)")


def _ours_config(row: Row, **changes: Any):
    from ppo_jax.config import PPOConfig

    settings = _ppo_settings(row)
    settings.update(changes)
    return PPOConfig.from_dict(settings)


def _train_ours(row: Row, config, *, target_s: float, min_iterations: int,
                max_iterations: int):
    """Init, AOT compile, first iteration, timed iterations. Returns (state, record)."""
    import jax

    import ppo_jax
    from ppo_jax.runner import init_while_compiling

    # As the runner does: the step compiles in a thread while the main thread builds the state.
    marks = {"begin": _now()}
    step = ppo_jax.make_update_step(config, donate=True)
    marks["step_built"] = _now()
    t = time.perf_counter()
    state, compiling = init_while_compiling(config, jax.random.PRNGKey(0), step, marks)
    jax.block_until_ready(state)
    init_s = time.perf_counter() - t
    marks["init_done"] = _now()
    compiled, compile_s = compiling.result()
    marks["step_lowered"] = compiling.began_at  # its XLA compile began
    marks["step_compiled"] = _now()
    t = time.perf_counter()
    state, metrics = compiled(state)
    jax.block_until_ready((state, metrics))
    first_call_s = time.perf_counter() - t
    first_done = marks["first_iteration"] = _now()

    def call(carry):
        return compiled(carry[0])

    (state, metrics), times = _time_calls(call, (state, metrics), target_s=target_s,
                                          min_calls=min_iterations - 1,
                                          max_calls=max_iterations - 1)
    iteration_s = sum(times) / len(times)
    record = dict(
        sps=config.batch_size / iteration_s, iteration_s=iteration_s,
        iteration_s_spread=[min(times), max(times)], compile_s=compile_s,
        init_s=init_s, first_call_s=first_call_s,
        iterations=1 + len(times), first_done=first_done,
        episode_return=float(metrics["episode_return"]), marks=marks,
    )
    return state, record


def _time_alone(row: Row, jitted: Any, state: Any, *rest: Any, **static: Any
                ) -> tuple[float, float]:
    """(seconds per call, compile seconds) of `jitted(state, *rest)` compiled on its own,
    each call taking the state the one before returned (the first element of its output)."""
    t = time.perf_counter()
    compiled = jitted.lower(state, *rest, **static).compile(_compiler_options(row))
    compile_s = time.perf_counter() - t

    def call(carry):
        return compiled(carry[0], *rest)

    _, times = _time_calls(call, compiled(state, *rest), target_s=min(2.0, row.target_s),
                           min_calls=3, max_calls=20)
    return sum(times) / len(times), compile_s


def worker_raw(row: Row, rec: _Recorder, launched: float, budget_end: float) -> None:
    """The raw env-step rate in a process of its own (`raw_sps`): the ceiling, timed where
    nothing else has run. A program's speed can depend on what ran before it in its
    process: on an H100 (2026-12-22) the raw program, the same optimized HLO each time, ran
    12% slower after ours had trained with reset="cached" in that process than before."""
    import jax

    rec.set(device=jax.devices()[0].device_kind, platform=jax.devices()[0].platform,
            raw_process="own")
    measure_raw(row, rec, budget_end, _ours_config(row).solver_loop)


def worker_ours(row: Row, rec: _Recorder, launched: float, budget_end: float) -> None:
    began = _now()  # main() has imported ppo_jax (and with it JAX, Brax, MuJoCo) by now
    import jax

    import ppo_jax
    from ppo_jax import environments, train
    from ppo_jax.config import RESETS
    from ppo_jax.networks import make_networks
    from ppo_jax.rollout import policy_action

    rec.set(device=jax.devices()[0].device_kind, platform=jax.devices()[0].platform)
    config = _ours_config(row)
    if row.raw_first:  # before anything of ours is compiled; the start is then not a start
        try:
            measure_raw(row, rec, budget_end, config.solver_loop, field="raw_first")
        except Exception as exc:  # noqa: BLE001 - record and go on
            rec.error("raw first", exc)
    _log(f"ours {row.name}: start ({config.batch_size} transitions per iteration)")
    state, r = _train_ours(row, config, target_s=row.target_s,
                           min_iterations=2 if row.stop_after == "start" else row.min_iterations,
                           max_iterations=2 if row.stop_after == "start" else row.max_iterations)
    rec.set(ours_sps=r["sps"], ours_iteration_s=r["iteration_s"],
            ours_iteration_s_spread=r["iteration_s_spread"], ours_compile_s=r["compile_s"],
            ours_init_s=r["init_s"],
            ours_first_call_s=r["first_call_s"], ours_iterations=r["iterations"],
            ours_first_iter_s=None if row.raw_first else r["first_done"] - launched,
            # Where the start went: seconds from the launch at the end of each piece (the
            # step's lowering ends where its XLA compile begins, in the compile thread).
            ours_start_marks=None if row.raw_first else {
                name: round(at - launched, 3) for name, at in
                {"worker": began, **r["marks"]}.items()
                if at is not None},
            # None where no episode ended in the timed iterations (the mean is NaN)
            ours_train_return=(r["episode_return"] if math.isfinite(r["episode_return"])
                               else None),
            steps_per_iteration=config.batch_size, reset=config.reset,
            solver_loop=config.solver_loop,
            command_buffer_scheduling=config.command_buffer_scheduling)
    _log(f"ours {row.name}: {r['sps']:,.0f} steps/s, compile {r['compile_s']:.1f} s, "
         f"first iteration {r['first_done'] - launched:.1f} s after launch"
         + (" (raw measured first)" if row.raw_first else ""))
    if row.stop_after is not None:
        return

    def remaining() -> float:
        return budget_end - _now()

    try:  # the raw rate after ours in ours' process, beside the raw worker's own
        measure_raw(row, rec, budget_end, config.solver_loop, field="raw_after")
    except Exception as exc:  # noqa: BLE001 - record and go on
        rec.error("raw after ours", exc)
    # An optional measurement costs about one compile of the env step.
    cost = r["compile_s"] + 5.0

    if row.evaluate and remaining() > cost:
        try:
            env = _raw_env(row, config.solver_loop)
            networks = make_networks(config, env.action_size)
            low, high = environments.action_range(env)

            def act(params, obs, key):
                policy_params, obs_stats = params
                return policy_action(networks.policy, policy_params, obs_stats, obs, key,
                                     normalize=config.normalize_observations,
                                     obs_clip=config.obs_clip, squash=config.squash,
                                     action_low=low, action_high=high).action

            evaluate = jax.jit(functools.partial(_first_episode_return, env, act,
                                                 num_envs=row.eval_envs,
                                                 episode_length=row.episode_length),
                               compiler_options=_compiler_options(row))
            params = (state.params.policy, state.obs_stats)
            t = time.perf_counter()
            value = float(evaluate(params, jax.random.PRNGKey(7)))
            rec.set(ours_eval_return=value, eval_steps=r["iterations"] * config.batch_size,
                    ours_eval_s=time.perf_counter() - t)
            _log(f"ours {row.name}: eval return {value:.1f}")
        except Exception as exc:  # noqa: BLE001
            rec.error("ours eval", exc)

    if row.sgd_breakdown and remaining() > 20.0:
        try:
            # From the env: a state-dependent std has no log_std to read it from.
            action_dim = _raw_env(row, config.solver_loop).action_size
            batch = jax.device_put(synthetic_batch(config, state.env_state.obs.shape[-1],
                                                   action_dim))
            update = jax.jit(ppo_jax.ppo_update_fn, static_argnames=("config",))
            sgd_s, sgd_compile_s = _time_alone(row, update, state, batch, config=config)
            rec.set(sgd_s_per_iter=sgd_s, sgd_compile_s=sgd_compile_s)
            _log(f"ours {row.name}: SGD phase alone {sgd_s * 1e3:.1f} ms per iteration")
        except Exception as exc:  # noqa: BLE001
            rec.error("sgd breakdown", exc)

    if row.sgd_breakdown and remaining() > cost:
        try:
            # The acting half alone (policy, our wrappers, resets, reward scaling): with the
            # raw env step and the SGD phase it splits the iteration into four parts.
            env = environments.make_env_from_config(config)
            collect = jax.jit(functools.partial(train.collect_fn, config=config, env=env,
                                                networks=make_networks(config, env.action_size)))
            rollout_s, rollout_compile_s = _time_alone(row, collect, state)
            mask = env.restart_mask()
            rec.set(rollout_s_per_iter=rollout_s, rollout_compile_s=rollout_compile_s,
                    restarted_fields=f"{sum(mask)} of {len(mask)}")
            _log(f"ours {row.name}: acting half alone {rollout_s * 1e3:.1f} ms per iteration "
                 f"(a reset restarts {sum(mask)} of {len(mask)} physics fields)")
        except Exception as exc:  # noqa: BLE001
            rec.error("rollout breakdown", exc)

    for other in (mode for mode in RESETS if mode != config.reset):
        if not (row.reset_variants and remaining() > cost + row.target_s):
            break
        try:
            _, rc = _train_ours(row, config.replace(reset=other), target_s=row.target_s / 2,
                                min_iterations=row.min_iterations,
                                max_iterations=row.max_iterations)
            rec.set(**{f"ours_{other}_sps": rc["sps"], f"ours_{other}_compile_s":
                       rc["compile_s"], f"ours_{other}_iteration_s": rc["iteration_s"]})
            _log(f"ours {row.name} reset={other}: {rc['sps']:,.0f} steps/s")
        except Exception as exc:  # noqa: BLE001
            rec.error("reset variant", exc)


def _install_brax_shim() -> None:
    """jax.device_put_replicated / device_put_sharded were removed from JAX; Brax 0.14.2's
    PPO still calls them. Stacking the value once per device is what pmap accepts."""
    import jax
    import jax.numpy as jnp

    # The stacked value goes through an identity pmap over Brax's axis name ("i", its
    # _PMAP_AXIS_NAME) so that it carries the same sharding as the outputs of Brax's pmaps;
    # a plain stacked array (or another axis name) makes Brax's training epoch compile twice.
    if not hasattr(jax, "device_put_replicated"):
        def device_put_replicated(x, devices):
            stacked = jax.tree.map(lambda a: jnp.stack([jnp.asarray(a)] * len(devices)), x)
            return jax.pmap(lambda t: t, axis_name="i", devices=devices)(stacked)

        jax.device_put_replicated = device_put_replicated
    if not hasattr(jax, "device_put_sharded"):
        def device_put_sharded(shards, devices):
            stacked = jax.tree.map(lambda *a: jnp.stack([jnp.asarray(x) for x in a]), *shards)
            return jax.pmap(lambda t: t, axis_name="i", devices=devices)(stacked)

        jax.device_put_sharded = device_put_sharded


def worker_brax(row: Row, rec: _Recorder, launched: float, budget_end: float,
                iterations: int) -> None:
    import jax
    import numpy as np

    _install_brax_shim()
    from brax.training.agents.ppo import train as brax_ppo

    rec.set(device=jax.devices()[0].device_kind)
    kwargs = brax_kwargs(row)
    steps_per_iteration = (kwargs["batch_size"] * kwargs["unroll_length"]
                           * kwargs["num_minibatches"])
    rec.set(brax_kwargs=kwargs, brax_steps_per_iteration=steps_per_iteration)
    _log(f"brax {row.name}: start, {iterations} iterations of {steps_per_iteration}")
    progress: list[tuple[float, int, float, float]] = []

    def progress_fn(step, metrics):
        progress.append((_now(), int(step), float(metrics.get("training/sps", np.nan)),
                         float(metrics.get("training/walltime", np.nan))))
        if len(progress) == 1:
            rec.set(brax_first_iter_s=progress[0][0] - launched)
        else:  # provisional, in case the worker runs out of time before train() returns
            later = np.diff([p[3] for p in progress])
            rec.set(brax_sps=steps_per_iteration / float(np.mean(later)),
                    brax_compile_s=progress[0][3] - float(np.mean(later)))

    env = _raw_env(row, "scan")  # Brax's own step, as a user of its trainer gets it
    t = time.perf_counter()
    # One training step per Brax "epoch" so that progress_fn times every iteration; evals
    # off during training (ours runs none either); one evaluation afterwards.
    make_policy, params, _ = brax_ppo.train(
        environment=env, num_timesteps=iterations * steps_per_iteration,
        num_evals=iterations + 1, run_evals=False, progress_fn=progress_fn, seed=0,
        **kwargs)
    train_s = time.perf_counter() - t
    walltimes = np.array([p[3] for p in progress])
    epoch_s = np.diff(np.concatenate([[0.0], walltimes]))
    later = epoch_s[1:] if len(epoch_s) > 1 else epoch_s
    # An epoch far slower than the median one compiled again (it should not): its excess
    # counts as compile time, not as training.
    recompiled = later > 3.0 * np.median(later)
    steady = later[~recompiled]
    iteration_s = float(np.mean(steady))
    rec.set(brax_sps=steps_per_iteration / iteration_s, brax_iteration_s=iteration_s,
            brax_iteration_s_spread=[float(steady.min()), float(steady.max())],
            brax_compile_s=float(epoch_s[0] - iteration_s),
            brax_recompile_s=float(np.sum(later[recompiled] - iteration_s)),
            brax_iterations=len(progress), brax_train_call_s=train_s,
            brax_epoch_s=[float(e) for e in epoch_s])
    _log(f"brax {row.name}: {rec.data['brax_sps']:,.0f} steps/s, compile "
         f"{rec.data['brax_compile_s']:.1f} s, first iteration "
         f"{rec.data['brax_first_iter_s']:.1f} s after launch")

    if row.evaluate and budget_end - _now() > 20.0:
        try:
            def act(params, obs, key):
                action, _ = make_policy(params, deterministic=False)(obs, key)
                return action

            evaluate = jax.jit(functools.partial(_first_episode_return, env, act,
                                                 num_envs=row.eval_envs,
                                                 episode_length=row.episode_length))
            value = float(evaluate(params, jax.random.PRNGKey(7)))
            rec.set(brax_eval_return=value, brax_eval_steps=len(progress) * steps_per_iteration)
            _log(f"brax {row.name}: eval return {value:.1f}")
        except Exception as exc:  # noqa: BLE001
            rec.error("brax eval", exc)


def run_worker(args: argparse.Namespace) -> int:
    row = Row(**json.loads(args.row))
    rec = _Recorder(args.result)
    try:
        if args.worker == "ours":
            worker_ours(row, rec, args.launched, args.budget_end)
        elif args.worker == "raw":
            worker_raw(row, rec, args.launched, args.budget_end)
        else:
            worker_brax(row, rec, args.launched, args.budget_end, args.iterations)
    except Exception as exc:  # noqa: BLE001
        import traceback

        traceback.print_exc()
        rec.error(args.worker, exc)
        return 1
    return 0


# ----------------------------------------------------------------------------------------
# The parent: runs the workers, merges their results, writes the files.


def _versions() -> dict[str, str]:
    from importlib import metadata

    out = {"python": platform.python_version()}
    for name in ("jax", "jaxlib", "brax", "mujoco", "mujoco-mjx", "flax", "optax"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "?"
    return out


def device_facts() -> dict[str, Any]:
    """What a tool's report records beside its figures: JAX's default device (`device`, its
    kind; `platform`), the `versions` and the UTC `date`."""
    import jax

    device = jax.devices()[0]
    return {"device": device.device_kind, "platform": device.platform,
            "versions": _versions(),
            "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")}


def show_and_write(report: dict[str, Any], out: str | None, show: Any) -> int:
    """`show(report)`, then the report as JSON to `out` when given; 0, a tool's exit status."""
    from ppo_jax.logging import write_json

    show(report)
    if out is not None:
        write_json(out, report)
        print(f"wrote {out}")
    return 0


def usable_cpus() -> int:
    """The host CPU cores this process may run on (compile times depend on them)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def cpu_model() -> str:
    """The host CPU's model name and widest vector extension ("AMD EPYC, avx2"): float
    results of the same program can differ between CPUs, so runs compared across sessions
    name theirs."""
    name, flags = platform.processor() or platform.machine(), set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name":
                name = value.strip()
            elif key.strip() == "flags":
                flags = set(value.split())
    except OSError:
        pass
    widest = next((f for f in ("avx512f", "avx2", "avx") if f in flags), None)
    return f"{name}, {widest}" if widest else name


def _cache_entries(cache: Path | None) -> set[str]:
    """The programs in JAX's persistent compilation cache folder (its `*-cache` files)."""
    if cache is None or not cache.is_dir():
        return set()
    return {p.name for p in cache.iterdir() if p.name.endswith("-cache")}


def cache_state(before: set[str], after: set[str]) -> str:
    """What a worker found in the compile cache: "cold" when it added programs (it compiled
    at least one), "warm" when it added none to a cache that held some (every program it
    kept came from there), "none" when the cache stayed empty (nothing compiled for long
    enough to be kept)."""
    if after - before:
        return "cold"
    return "warm" if before else "none"


def row_cache_state(row: dict[str, Any]) -> str | None:
    """The row's start conditions: "warm" or "mixed" when a worker started from programs in
    the compile cache; None for a cold start (no cache, or the workers filled it)."""
    states = {row[f"{kind}_compile_cache"] for kind in ("ours", "brax")
              if row.get(f"{kind}_compile_cache")}
    if "warm" not in states:
        return None
    return "warm" if states == {"warm"} else "mixed"


def _spawn(kind: str, row: Row, out_dir: Path, timeout_s: float, log,
           cache: Path | None = None, **extra: Any) -> dict[str, Any]:
    result = out_dir / f".{kind}-{row.env}-{row.backend}-{row.num_envs}.json"
    result.unlink(missing_ok=True)
    before = _cache_entries(cache)  # before the launch: not part of the worker's start
    launched = _now()
    budget_end = launched + timeout_s - 3.0
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", kind,
           "--row", json.dumps(dataclasses.asdict(row)), "--result", str(result),
           "--launched", repr(launched), "--budget-end", repr(budget_end)]
    for key, value in extra.items():
        cmd += [f"--{key.replace('_', '-')}", str(value)]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    if kind == "brax" and (options := _compiler_options(row)):  # the same XLA options
        env["XLA_FLAGS"] = " ".join([env.get("XLA_FLAGS", ""), *(
            f"--{name}={_flag_value(value)}" for name, value in options.items())]).strip()
    if cache is not None:
        env["JAX_COMPILATION_CACHE_DIR"] = str(cache)
    status = "ok"
    try:
        proc = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True, timeout=timeout_s, env=env)
        output = proc.stdout
        if proc.returncode != 0:
            status = f"exit {proc.returncode}"
    except subprocess.TimeoutExpired as exc:
        output = exc.stdout.decode() if isinstance(exc.stdout, bytes) else (exc.stdout or "")
        status = f"timed out after {timeout_s:.0f} s"
    log.write(f"===== {kind} {row.name} ({status}, {_now() - launched:.1f} s)\n{output}\n")
    log.flush()
    for line in output.splitlines():
        if line.startswith("[") or "Error" in line:
            print(f"  {kind}: {line}", flush=True)
    data = json.loads(result.read_text()) if result.exists() else {"errors": []}
    result.unlink(missing_ok=True)
    if status != "ok":
        data.setdefault("errors", []).append(f"{kind} worker {status}")
    data[f"{kind}_wall_s"] = _now() - launched
    if cache is not None:
        data[f"{kind}_compile_cache"] = cache_state(before, _cache_entries(cache))
    return data


def repeat_starts(row: Row, data: dict[str, Any], repeats: int, deadline: float,
                  out_dir: Path, log, *, brax: bool, cache: Path | None = None) -> list[str]:
    """The start to the first iteration over `repeats` fresh processes of each trainer: the
    row's own workers and `repeats - 1` more rounds of start-only workers, the order turned
    round every other round (Brax first in odd rounds), so that neither a cold first process
    on a fresh machine nor a drift in the machine's speed falls on one trainer alone. Sets
    `<kind>_first_iter_s` to the median over the processes and keeps each one's figures in
    `<kind>_start_runs`; returns the errors."""
    kinds = ("ours", "brax") if brax else ("ours",)
    fields = {"ours": ("first_iter_s", "init_s", "compile_s", "start_marks"),
              "brax": ("first_iter_s", "compile_s")}

    def start(kind: str, got: dict[str, Any]) -> dict[str, float] | None:
        if got.get(f"{kind}_first_iter_s") is None:
            return None
        return {f: got[f"{kind}_{f}"] for f in fields[kind] if got.get(f"{kind}_{f}") is not None}

    runs = {k: [r] if (r := start(k, data)) else [] for k in kinds}
    probe = dataclasses.replace(row, stop_after="start", evaluate=False,  # Brax's worker evaluates
                                raw_first=False)  # a start-only worker measures the start
    errors: list[str] = []
    order = [(i, kind) for i in range(1, repeats) for kind in (kinds[::-1] if i % 2 else kinds)]
    for i, kind in order:
        left = deadline - _now()
        if left < 30:
            errors.append(f"start repeats: out of time budget in round {i + 1} of {repeats}")
            break
        budget = row.ours_budget_s if kind == "ours" else row.brax_budget_s
        extra = {"iterations": 2} if kind == "brax" else {}
        got = _spawn(kind, probe, out_dir, min(budget, left - 5), log, cache=cache, **extra)
        errors += [f"start repeat {i}: {e}" for e in got.get("errors", [])]
        if r := start(kind, got):
            runs[kind].append(r)
    for kind, values in runs.items():
        data[f"{kind}_start_runs"] = values
        if values:
            data[f"{kind}_first_iter_s"] = statistics.median(v["first_iter_s"] for v in values)
    return errors


def reset_processes(row: Row, data: dict[str, Any], deadline: float, out_dir: Path, log,
                    *, cache: Path | None = None) -> list[str]:
    """Ours' rate with each reset mode other than the preset's (`data["reset"]`), each in an
    ours worker of its own that trains, times and stops (`ours_<mode>_sps`,
    `reset_variants_process: "own"`), instead of after the preset's mode in ours' process,
    where a run can slow what follows it. Returns the errors."""
    from ppo_jax.config import RESETS

    errors: list[str] = []
    if data.get("reset") not in RESETS:
        return ["reset processes: ours' worker recorded no reset mode"]
    data["reset_variants_process"] = "own"
    for mode in (m for m in RESETS if m != data["reset"]):
        left = deadline - _now()
        if left < 40:
            errors.append(f"reset processes: out of time budget before reset={mode}")
            break
        variant = dataclasses.replace(
            row, stop_after="rate", reset_variants=False, evaluate=False, raw_first=False,
            config_changes={**(row.config_changes or {}), "reset": mode})
        got = _spawn("ours", variant, out_dir, min(row.ours_budget_s, left - 5), log,
                     cache=cache)
        errors += [f"reset={mode}: {e}" for e in got.get("errors", [])]
        for field in ("sps", "compile_s", "iteration_s"):
            if got.get(f"ours_{field}") is not None:
                data[f"ours_{mode}_{field}"] = got[f"ours_{field}"]
    return errors


def _ratio(a: Any, b: Any) -> float | None:
    return a / b if isinstance(a, (int, float)) and isinstance(b, (int, float)) and b else None


def selected_rows(args: argparse.Namespace) -> list[Row]:
    """The rows this run measures: the mode's table, or the `--rows` named in it, in the
    table's order. A name `env/backend/N` is that row at N envs instead of the table's
    (the same unroll, minibatch count and epochs, so N/num_envs times the transitions an
    update), e.g. to see how the rates scale with the batch.

    Raises:
      ValueError: naming the unknown `--rows` entries and the ones this mode has, or a
        number of envs that is not a positive integer the minibatches divide.
    """
    rows = TINY_ROWS if args.tiny else GPU_ROWS
    if args.tiny and args.mjx:
        rows = rows + TINY_MJX_ROWS
    if not args.rows:
        return rows
    known = {f"{r.env}/{r.backend}": r for r in rows}
    wanted = [name for name in args.rows.split(",") if name]
    unknown = [name for name in wanted
               if "/".join(name.split("/")[:2]) not in known or name.count("/") > 2]
    if unknown or not wanted:
        raise ValueError(f"--rows: unknown row(s) {', '.join(unknown) or repr(args.rows)}; "
                         f"this mode has: {', '.join(known)}")
    chosen = []
    for row in rows:
        for name in wanted:
            parts = name.split("/")
            if "/".join(parts[:2]) == f"{row.env}/{row.backend}":
                chosen.append(_row_at(row, parts[2], name) if len(parts) == 3 else row)
    return chosen


def _row_at(row: Row, envs: str, name: str) -> Row:
    """`row` at `envs` envs (the text after the row's second '/'), checked."""
    try:
        num_envs = int(envs)
    except ValueError:
        num_envs = 0
    transitions = num_envs * row.unroll_length // row.brax_unroll_length
    minibatches = _ppo_settings(row)["num_minibatches"]
    if num_envs <= 0 or transitions % minibatches:
        raise ValueError(f"--rows: {name}: the number of envs must be a positive integer "
                         f"that gives whole minibatches ({minibatches} of them, "
                         f"{row.unroll_length // row.brax_unroll_length} Brax unrolls per env)")
    return dataclasses.replace(row, num_envs=num_envs)


def parse_changes(items: list[str]) -> dict[str, Any]:
    """`["FIELD=VALUE", ...]` -> `{FIELD: VALUE}`, each VALUE read as JSON where it parses
    (numbers, true/false, null, lists), else kept as a string.

    Raises:
      ValueError: an item without `=`, or a FIELD that PPOConfig does not have.
    """
    from ppo_jax.config import PPOConfig

    fields = {f.name for f in dataclasses.fields(PPOConfig)}
    changes: dict[str, Any] = {}
    for item in items:
        name, sep, text = item.partition("=")
        name = name.strip()
        if not sep or not name:
            raise ValueError(f"expected FIELD=VALUE, got {item!r}")
        if name not in fields:
            raise ValueError(f"PPOConfig has no field {name!r}")
        try:
            changes[name] = json.loads(text)
        except json.JSONDecodeError:
            changes[name] = text
    return changes


def add_preset_flags(parser: argparse.ArgumentParser) -> None:
    """`--preset NAME` (default brax_ant) and the repeatable `--set FIELD=VALUE`: the config
    a tool script studies (`preset_config`)."""
    parser.add_argument("--preset", default="brax_ant")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="change a field of the preset (repeatable)")


def preset_config(args: argparse.Namespace) -> tuple[Any, dict[str, Any]]:
    """The config of `add_preset_flags`' flags, and the changes to the preset; its env is
    built here (the process's shared one), so an unknown env is refused before any work.

    Raises:
      ValueError, TypeError: naming the bad `--set` item, field value or env.
    """
    from ppo_jax import environments
    from ppo_jax.config import make_config

    changes = parse_changes(args.set)
    config = make_config(args.preset, **changes)
    environments.make_env_from_config(config)
    return config, changes


def default_backend() -> str:
    """JAX's default backend, asked in a child process: the parent must not initialise the
    GPU, or JAX would reserve most of its memory before the workers start. Where JAX cannot
    start (an XLA flag it does not know, say), "unknown" with the child's last line of error
    output, so that the reason reaches the user."""
    try:
        done = subprocess.run([sys.executable, "-c", "import jax; print(jax.default_backend())"],
                              capture_output=True, text=True, timeout=300)
    except subprocess.TimeoutExpired:
        return "unknown (asking JAX for its backend took over 300 s)"
    lines = done.stdout.split()
    if done.returncode == 0 and lines:
        return lines[-1]
    errors = [line.strip() for line in done.stderr.splitlines() if line.strip()]
    return f"unknown ({errors[-1][:300] if errors else f'exit status {done.returncode}'})"


def run_parent(args: argparse.Namespace, rows: list[Row]) -> int:
    if args.quick:
        rows = [dataclasses.replace(r, evaluate=False, reset_variants=False,
                                    target_s=min(r.target_s, 2.0)) for r in rows]
    out_dirs = [Path(args.out)]
    if os.environ.get("OUT"):
        out_dirs.append(Path(os.environ["OUT"]))
    for d in out_dirs:
        d.mkdir(parents=True, exist_ok=True)
    deadline = _now() + args.budget_s
    versions = _versions()
    date = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    from ppo_jax.config import RESETS

    results: list[dict[str, Any]] = []
    stem = "results_tiny" if args.tiny else "results"
    earlier = (json.loads((out_dirs[0] / f"{stem}.json").read_text())
               if args.merge and (out_dirs[0] / f"{stem}.json").exists() else [])
    log = open(out_dirs[-1] / "benchmark.log", "a")
    print(f"benchmark: {len(rows)} rows, budget {args.budget_s:.0f} s, {versions}", flush=True)
    for row in rows:
        data: dict[str, Any] = {
            "env": row.env, "backend": row.backend, "num_envs": row.num_envs,
            "preset": row.preset, "unroll_length": row.unroll_length,
            "brax_unroll_length": row.brax_unroll_length, "date": date, "versions": versions,
            "mode": "tiny" if args.tiny else "gpu", "errors": [],
        }
        if row.config_changes:
            data["config_changes"] = row.config_changes
        left = deadline - _now()
        if left < 30:
            data["errors"].append("skipped: out of time budget")
            results.append(data)
            continue
        print(f"== {row.name} ({left:.0f} s left)", flush=True)
        raw = _spawn("raw", row, out_dirs[0], min(row.raw_budget_s, left / 4), log)
        data["errors"] += raw.pop("errors", [])
        data.update(raw)
        left = deadline - _now()
        # Leave Brax's trainer the time it needs in this row: ours drops its optional
        # measurements first.
        ours_s = min(row.ours_budget_s, max(left - 5 - (0 if args.no_brax else 65), left / 2))
        ours_row = dataclasses.replace(row, reset_variants=row.reset_variants
                                       and not args.reset_processes)
        ours = _spawn("ours", ours_row, out_dirs[0], ours_s, log, cache=args.compile_cache)
        errors = data["errors"] + ours.pop("errors", [])
        data.update(ours)
        if args.reset_processes and row.reset_variants:
            errors += reset_processes(row, data, deadline - (0 if args.no_brax else 65),
                                      out_dirs[0], log, cache=args.compile_cache)
        iterations = ours.get("ours_iterations", row.min_iterations)
        left = deadline - _now()
        if args.no_brax:
            pass
        elif left > 30:
            brax = _spawn("brax", row, out_dirs[0], min(row.brax_budget_s, left - 5), log,
                          cache=args.compile_cache, iterations=iterations)
            errors += brax.pop("errors", [])
            data.update(brax)
        else:
            errors.append("brax skipped: out of time budget")
        if args.start_repeats > 1:
            errors += repeat_starts(row, data, args.start_repeats, deadline, out_dirs[0], log,
                                    brax=not args.no_brax, cache=args.compile_cache)
        data["errors"] = errors
        data["ours_over_raw"] = _ratio(data.get("ours_sps"), data.get("raw_sps"))
        data["ours_over_brax"] = _ratio(data.get("ours_sps"), data.get("brax_sps"))
        for mode in RESETS:
            data[f"ours_{mode}_over_raw"] = _ratio(data.get(f"ours_{mode}_sps"),
                                                   data.get("raw_sps"))
            data[f"ours_{mode}_over_brax"] = _ratio(data.get(f"ours_{mode}_sps"),
                                                    data.get("brax_sps"))
        data["brax_over_raw"] = _ratio(data.get("brax_sps"), data.get("raw_sps"))
        if state := row_cache_state(data):
            data["compile_cache"] = state
        data["ours_first_over_brax_first"] = _ratio(data.get("ours_first_iter_s"),
                                                    data.get("brax_first_iter_s"))
        # The parts of an iteration timed alone in ours' process: its raw rate, where it has one.
        raw_here = data.get("raw_after_sps") or data.get("raw_sps")
        if data.get("sgd_s_per_iter") and data.get("ours_iteration_s") and raw_here:
            raw_iter_s = data["steps_per_iteration"] / raw_here
            data["profile_s_per_iter"] = profile(data["ours_iteration_s"], raw_iter_s,
                                                 data["sgd_s_per_iter"],
                                                 data.get("rollout_s_per_iter"))
        results.append(data)
        for d in out_dirs:
            write_results(merge_rows(results, earlier), d, tiny=args.tiny)
    log.close()
    merged_rows = merge_rows(results, earlier)  # `earlier` is [] under --no-merge
    for d in out_dirs:
        write_results(merged_rows, d, tiny=args.tiny)
    print(summary_table(results), flush=True)
    for row in results:
        if row not in merged_rows:
            print(f"benchmark: {row['env']}/{row['backend']} measured less than its earlier "
                  f"row ({'; '.join(row['errors'])}); the earlier row is kept"
                  + (", with this run as its partial_rerun" if measured_anything(row) else ""),
                  flush=True)
    return 0


def _fmt(value: Any, spec: str = ",.0f") -> str:
    return "-" if not isinstance(value, (int, float)) else format(value, spec)


COLUMNS = [
    ("env", "env", None), ("backend", "backend", None), ("solver_loop", "solver loop", None),
    ("compile_cache", "start", None), ("changes", "preset changes", None),
    ("num_envs", "envs", "d"),
    ("raw_sps", "raw SPS", ",.0f"), ("ours_sps", "ours SPS", ",.0f"),
    ("ours_over_raw", "ours/raw", ".2f"), ("reset", "ours reset", None),
    ("ours_rollout_sps", "ours rollout SPS", ",.0f"),
    ("ours_cached_sps", "ours cached SPS", ",.0f"),
    ("ours_random_sps", "ours random SPS", ",.0f"),
    ("brax_sps", "Brax SPS", ",.0f"), ("ours_over_brax", "ours/Brax", ".2f"),
    ("ours_compile_s", "ours compile s", ".1f"), ("brax_compile_s", "Brax compile s", ".1f"),
    ("ours_first_iter_s", "ours start->1st iter s", ".1f"),
    ("brax_first_iter_s", "Brax start->1st iter s", ".1f"),
    ("eval_steps", "eval at steps", ",.0f"), ("ours_eval_return", "ours return", ".1f"),
    ("brax_eval_return", "Brax return", ".1f"), ("device", "card", None),
    ("date", "date", None),
]


def summary_table(results: list[dict[str, Any]]) -> str:
    header = "| " + " | ".join(c[1] for c in COLUMNS) + " |"
    lines = [header, "|" + "---|" * len(COLUMNS)]
    for r in results:
        shown = {**r, "solver_loop": _solver_loop(r) or "-",
                 "compile_cache": r.get("compile_cache") or "cold",
                 "changes": _changes(r) or "-"}
        cells = [str(shown.get(k, "-")) if spec is None else _fmt(shown.get(k), spec)
                 for k, _, spec in COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_results(results: list[dict[str, Any]], out_dir: Path, *, tiny: bool) -> None:
    from ppo_jax.config import RESETS

    stem = "results_tiny" if tiny else "results"
    (out_dir / f"{stem}.json").write_text(json.dumps(results, indent=1) + "\n")
    devices = sorted({str(r.get("device")) for r in results if r.get("device")})
    versions = results[0]["versions"] if results else {}
    lines = [
        "# Benchmark: raw env steps, our PPO, Brax's PPO" + (" (tiny CPU smoke test)"
                                                           if tiny else ""),
        "",
        f"Produced by `python scripts/benchmark.py {'--tiny' if tiny else '--gpu'}` on "
        f"{', '.join(devices) or '?'} (each row's card and date in its last columns); "
        "first row's versions: " + ", ".join(f"{k} {v}" for k, v in versions.items()) + ".",
        "",
        "SPS: env steps per second, compile excluded, over whole training iterations (ours and",
        "Brax: 327,680 transitions per iteration on the GPU rows, the same minibatches and",
        "epochs). raw: `lax.scan` of the vmapped raw Brax `env.step`, random actions, in a",
        "process of its own (rows without the note 'raw in its own process' timed it after",
        "ours, in ours' process, where a run can slow what follows it). ours: the",
        "preset as it is, its reset mode in 'ours reset'; 'ours <mode> SPS': the same preset",
        "with the other reset modes, timed after it in ours' process, or each in a process",
        "of its own where the row's notes say so (`--reset-processes`; `rollout`: fresh starts",
        "drawn once per rollout; `cached`:",
        "every slot restarts from its first state, Brax's behaviour; `random`: a fresh start",
        "every episode, an env.reset computed every step). start->1st iter: from the worker",
        "process's launch (imports and compile included) to the end of the first training",
        "iteration (with `--start-repeats N`, the median over N fresh processes of each",
        "trainer). start: `cold` (every program compiled), `warm` where the workers loaded",
        "their programs from JAX's persistent compilation cache (`--compile-cache`, a second",
        "run). preset changes: the fields `--set` changed ('-': the preset as it is). Returns:",
        "mean first-episode return of 128 envs (stochastic policy, as Brax's default eval)",
        "after the same steps.",
        "",
        summary_table(results),
        "",
    ]
    for r in results:
        notes = []
        loop = _solver_loop(r)
        ours_loop = loop not in (None, "scan")  # our contact solver, not Brax's step
        if r.get("raw_process") == "own":
            notes.append("raw in its own process" + (
                f"; after ours in ours' process {r['raw_after_sps']:,.0f} "
                f"({r['raw_after_sps'] / r['raw_sps']:.2f} of it)"
                if r.get("raw_after_sps") and r.get("raw_sps") else ""))
        elif r.get("raw_sps") and not tiny:
            notes.append("raw timed after ours in ours' process")
        if r.get("profile_s_per_iter"):
            p = r["profile_s_per_iter"]
            notes.append("profile per iteration: " + ", ".join(
                f"{k} {v * 1e3:.0f} ms" for k, v in p.items()))
        if r.get("ours_over_raw") is not None and not tiny and r["env"] == "ant":
            gap = 0.8 - r["ours_over_raw"]
            digits = 4 if 0 < gap < 0.005 else 2  # a miss that two digits would round away
            notes.append(f"ours/raw {r['ours_over_raw']:.{digits}f} against the target 0.8 "
                         + ("(met)" if gap <= 0 else f"(missed by {gap:.{digits}f})"))
        if r.get("reset_variants_process") == "own":
            notes.append("the other reset modes each in a process of its own")
        for mode in RESETS:
            if r.get(f"ours_{mode}_over_raw") is not None:
                notes.append(f"reset=\"{mode}\": ours/raw {r[f'ours_{mode}_over_raw']:.2f}"
                             + (f", ours/Brax {r[f'ours_{mode}_over_brax']:.2f}"
                                if r.get(f"ours_{mode}_over_brax") is not None else ""))
        states = {kind: r[f"{kind}_compile_cache"] for kind in ("ours", "brax")
                  if r.get(f"{kind}_compile_cache")}
        if states:
            notes.append("JAX's compile cache at start: " + ", ".join(
                f"{'Brax' if kind == 'brax' else kind} {state}"
                for kind, state in states.items()))
        if r.get("config_changes"):
            notes.append(f"the preset with {_changes(r)} (--set)")
        if ours_loop:
            notes.append(f"ours and raw: our contact solver, solver_loop=\"{loop}\"; "
                         "Brax's trainer: Brax's own step")
        if r.get("command_buffer_scheduling") not in (None, "default"):
            notes.append(f"XLA's command-buffer schedule {r['command_buffer_scheduling']} "
                         "for ours, raw and Brax's trainer (command_buffer_scheduling)")
        if r.get("note"):
            notes.append(r["note"])
        if r.get("ours_over_brax") is not None and not tiny:
            notes.append(f"ours/Brax {r['ours_over_brax']:.2f} against the target 1.5")
        if r.get("raw_sps") and r.get("brax_sps") and not tiny:
            needed = 1.5 * r["brax_sps"] / r["raw_sps"]
            notes.append(f"1.5x Brax is {needed:.2f} of the raw env rate"
                         + (", above it: out of reach for any trainer that steps this env"
                            if needed > 1 else ""))
        if r.get("ours_first_over_brax_first") is not None and not tiny:
            notes.append(f"start->1st iteration ours/Brax {r['ours_first_over_brax_first']:.2f}"
                         " against the target 0.5" + _start_spread(r))
        if r.get("errors"):
            notes.append("errors: " + "; ".join(r["errors"]))
        if r.get("partial_rerun"):
            rerun = r["partial_rerun"]
            notes.append(f"a later run ({rerun.get('device')}, {rerun.get('date')}) measured "
                         "only " + ", ".join(f"{k} {rerun[k]:,.0f}"
                                             for k in _FIGURES if k in _measured(rerun))
                         + " (errors: " + "; ".join(rerun.get("errors") or ["none"])
                         + "), so this row is kept; that run is its `partial_rerun` in "
                         "results.json")
        if notes:
            name = f"{r['env']}/{r['backend']}/{r['num_envs']}" + (
                f" ({loop} loop)" if ours_loop else "") + (
                f" ({r['compile_cache']} compile cache)" if r.get("compile_cache") else "") + (
                f" ({_changes(r)})" if r.get("config_changes") else "")
            lines.append(f"- {name}: " + "; ".join(notes))
    # Sections written by hand below the table (from the first "## " heading on) are kept.
    path = out_dir / ("RESULTS_tiny.md" if tiny else "RESULTS.md")
    old = path.read_text() if path.exists() else ""
    kept = old[old.index("\n## ") + 1:] if "\n## " in old else ""
    path.write_text("\n".join(lines) + "\n" + ("\n" + kept if kept else ""))


def _start_spread(row: dict[str, Any]) -> str:
    """Where --start-repeats ran: ' (medians over fresh processes: ours a-b s (n), Brax c-d
    s (n))', the range and count of each trainer's starts."""
    runs = {k: [v["first_iter_s"] for v in row.get(f"{k}_start_runs") or []]
            for k in ("ours", "brax")}
    if max(len(v) for v in runs.values()) < 2:
        return ""
    spread = ", ".join(f"{name} {min(v):.1f}-{max(v):.1f} s ({len(v)})"
                       for name, v in (("ours", runs["ours"]), ("Brax", runs["brax"])) if v)
    return f" (medians over fresh processes: {spread})"


def _changes(row: dict[str, Any]) -> str:
    """A row's `--set` changes to the preset, as `a=1 b=x`; '' where none."""
    return " ".join(f"{k}={json.dumps(v)}" for k, v in sorted(
        (row.get("config_changes") or {}).items()))


def _solver_loop(row: dict[str, Any]) -> str | None:
    """A generalized row's contact-solver loop (rows from before `solver_loop` existed ran
    Brax's own scan); None on the other backends, which have no such choice."""
    return (row.get("solver_loop") or "scan") if row["backend"] == "generalized" else None


def _row_key(row: dict[str, Any]) -> tuple[str, str, int, str | None, str | None, str]:
    """A row's identity: a row started from a warm compile cache, or with `--set` changes to
    the preset, stands beside the plain cold one."""
    return (row["env"], row["backend"], row["num_envs"], _solver_loop(row),
            row.get("compile_cache"), json.dumps(row.get("config_changes"), sort_keys=True))


_FIGURES = ("raw_sps", "ours_sps", "brax_sps")


def _measured(row: dict[str, Any]) -> set[str]:
    return {k for k in _FIGURES if isinstance(row.get(k), (int, float))}


def measured_anything(row: dict[str, Any]) -> bool:
    return bool(_measured(row))


def profile(total: float, env_raw: float, sgd: float, acting: float | None
            ) -> dict[str, float]:
    """Where an iteration's seconds go, from its parts timed alone: the raw env step, the
    acting half (`collect_fn`: env step, policy, wrappers, resets), the SGD phase
    (`ppo_update_fn`). Without the acting half the policy, wrappers and GAE inputs are one
    rest. Parts timed in programs of their own need not add up to the whole: a negative
    rest says so (on a 2-core CPU the tiny row's came out at -3 of 20 ms)."""
    if acting is None:
        return {"total": total, "env_step_raw": env_raw, "sgd_phase": sgd,
                "rest (policy, wrappers, reset, GAE inputs)": total - env_raw - sgd}
    return {"total": total, "env_step_raw": env_raw,
            "acting beyond the raw step (policy, wrappers, resets)": acting - env_raw,
            "sgd_phase": sgd,
            "rest (GAE inputs, statistics, the program's glue)": total - acting - sgd}


def merge_rows(new: list[dict[str, Any]], old: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """`new` with the rows of `old` that it does not re-measure (same env, backend,
    num_envs and, on generalized, solver loop) appended, in `old`'s order; each keeps its
    own date and card.

    A new row replaces the old one only if it measured every figure (raw, ours, Brax SPS)
    the old one has. One that measured less (its workers failed or ran out of time) leaves
    the old row in place, and rides in it as `partial_rerun` when it measured anything, so
    neither run's figures are lost."""
    earlier = {_row_key(r): r for r in old}
    merged = []
    for row in new:
        before = earlier.get(_row_key(row))
        if before is None or _measured(row) >= _measured(before):
            merged.append(row)
        elif measured_anything(row):
            merged.append({**before, "partial_rerun": row})
        else:
            merged.append(before)
    seen = {_row_key(r) for r in new}
    return merged + [r for r in old if _row_key(r) not in seen]


def main(argv: list[str] | None = None) -> int:
    from ppo_jax.config import SOLVER_LOOPS
    from ppo_jax.logging import output_folder

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--gpu", action="store_true", help="the full table (default)")
    mode.add_argument("--tiny", "--cpu", action="store_true",
                      help="toy sizes on inverted_pendulum (CPU smoke test)")
    parser.add_argument("--mjx", action="store_true", help="--tiny: also the mjx backend")
    parser.add_argument("--rows", default="", help="only these env/backend pairs, "
                        "comma-separated, e.g. ant/mjx,ant/generalized; env/backend/N: that "
                        "row at N envs")
    parser.add_argument("--quick", action="store_true", help="no evals, no reset variants, short "
                        "timings")
    parser.add_argument("--no-brax", action="store_true", help="skip Brax's trainer")
    parser.add_argument("--raw-first", action="store_true",
                        help="also time the raw env step in our worker before anything of "
                             "ours is compiled (raw_first_sps beside raw_sps, timed after "
                             "ours): whether ours' programs change the raw rate of the "
                             "process. Such a row records no start figures of ours")
    parser.add_argument("--reset-processes", action="store_true",
                        help="time ours with each reset mode other than the preset's in a "
                             "worker process of its own (each one compile more), instead of "
                             "after the preset's mode in ours' process, where a run can slow "
                             "the programs after it")
    parser.add_argument("--solver-loop", choices=SOLVER_LOOPS, default=None,
                        help="generalized rows: our trainer's and the raw rate's contact-solver "
                             "loop (default: the preset's, PPOConfig's 'parallel' unless it "
                             "names one); Brax's trainer keeps Brax's own "
                             "step. A row with another loop is a row of its own")
    parser.add_argument("--set", dest="changes", action="append", default=[],
                        metavar="FIELD=VALUE",
                        help="change a PPOConfig field of every row's preset (repeatable; "
                             "VALUE as JSON, else a string), e.g. --set gae_unroll=5. Brax's "
                             "trainer takes the fields it shares with ours (learning_rate, "
                             "gamma, ...) from the same settings. A changed row is a row of "
                             "its own")
    parser.add_argument("--merge", action="store_true", default=True,
                        help="(the default) keep the rows of OUT's results.json that this run "
                             "does not re-measure (same env, backend, num_envs, solver loop) "
                             "or for which it measured nothing")
    parser.add_argument("--no-merge", dest="merge", action="store_false",
                        help="write OUT's files from this run's rows alone")
    parser.add_argument("--budget-s", type=float, default=None,
                        help="deadline for the whole run (default 540 s; --tiny 1500 s)")
    parser.add_argument("--start-repeats", type=int, default=1, metavar="N",
                        help="time the start to the first iteration in N fresh processes of "
                             "each trainer (the row's own and N-1 start-only ones, the order "
                             "alternating) and report the medians (default 1)")
    parser.add_argument("--out", type=output_folder, default=str(ROOT / "benchmarks"))
    parser.add_argument("--compile-cache", type=Path,
                        default=(Path(os.environ["JAX_COMPILATION_CACHE_DIR"]) if
                                 os.environ.get("JAX_COMPILATION_CACHE_DIR") else None),
                        help="JAX's persistent compilation cache folder for every worker (ours "
                             "and Brax's; default $JAX_COMPILATION_CACHE_DIR, else none). Each "
                             "worker records whether it found its programs there; a row whose "
                             "workers started warm is a row of its own. Run twice with the "
                             "same folder for the warm start")
    # Worker mode (internal).
    parser.add_argument("--worker", choices=("raw", "ours", "brax"), help=argparse.SUPPRESS)
    parser.add_argument("--row", help=argparse.SUPPRESS)
    parser.add_argument("--result", help=argparse.SUPPRESS)
    parser.add_argument("--launched", type=float, help=argparse.SUPPRESS)
    parser.add_argument("--budget-end", type=float, help=argparse.SUPPRESS)
    parser.add_argument("--iterations", type=int, default=3, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        return run_worker(args)
    if args.budget_s is None:
        args.budget_s = 1500.0 if args.tiny else 540.0
    if args.start_repeats < 1:
        parser.error(f"--start-repeats: expected a count of at least 1, got {args.start_repeats}")
    if not args.budget_s > 0:
        parser.error(f"--budget-s: must be a positive number of seconds, got {args.budget_s}")
    try:
        rows = selected_rows(args)
    except ValueError as error:
        parser.error(str(error))
    if args.solver_loop is not None:
        rows = [dataclasses.replace(r, solver_loop=args.solver_loop)
                if r.backend == "generalized" else r for r in rows]
    if args.changes:
        try:
            changes = parse_changes(args.changes)
            for r in rows:
                if (repeat := _ours_config(r, **changes).action_repeat) != 1:
                    raise ValueError(
                        f"action_repeat={repeat}: the table compares "
                        "steps per second, ours in transitions and Brax's and the raw "
                        "step's in env steps, so its rows hold each action for one step")
        except ValueError as error:
            parser.error(f"--set: {error}")
        rows = [dataclasses.replace(r, config_changes=changes) for r in rows]
    if args.raw_first:
        rows = [dataclasses.replace(r, raw_first=True) for r in rows]
    if not args.tiny and (backend := default_backend()) not in ("gpu", "cuda", "rocm"):
        parser.error(f"--gpu: the GPU table needs a GPU, and JAX's default backend here is "
                     f"{backend}; --tiny runs the same code at toy sizes on the CPU")
    return run_parent(args, rows)


if __name__ == "__main__":
    sys.exit(main())
