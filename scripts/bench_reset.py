#!/usr/bin/env python3
"""What each auto-reset mode costs in Table 1's programs, and where an iteration's time goes.

For each task, the "paper_brax" preset (64 actors x 32 steps, 32 minibatches, 10 epochs)
runs as `--lanes` vmapped runs, as `reproduce_paper.py` runs a task's settings and seeds,
once per reset mode (PPOConfig.reset; `--modes` picks some). Per mode it times three
programs, calling them in turn so that drifts in clock or load hit all alike; the figures
are medians:

- `env`: the rollout's T steps with uniform random actions instead of the policy (the env
  step, our wrappers and resets, and the batch the rollout stores);
- `rollout`: the acting half of an iteration (`collect_fn`: the same with the policy);
- `iteration`: the whole iteration (rollout, GAE and the SGD epochs).

So `rollout - env` is what the policy adds to acting and `iteration - rollout` the learning
half; each share is also given per 1M-step run. `random` computes an env.reset for every env
at every step (a fresh start for each episode); `rollout` one per env slot per iteration;
`cached` none. `--parts` times only some of the three programs, and `--actors` /
`--sgd-unroll` time variants of the preset (each in its own process: compare with care).

    python scripts/bench_reset.py --lanes 4 --out benchmarks/reset_cpu.json      # CPU
    python scripts/bench_reset.py --out benchmarks/reset_gpu.json                 # GPU: 33 lanes
"""

from __future__ import annotations

import argparse
import functools
import statistics
import sys
import time

import jax
import jax.numpy as jnp

sys.path.insert(0, __file__.rsplit("/", 1)[0])  # scripts/, for benchmark.py's helpers

import benchmark  # noqa: E402

import ppo_jax  # noqa: E402
from ppo_jax import environments, rollout, train  # noqa: E402
from ppo_jax.config import RESETS  # noqa: E402
from ppo_jax.logging import output_file, write_json  # noqa: E402

DEFAULT_TASKS = ("brax/inverted_double_pendulum?backend=mjx",
                 "brax/inverted_pendulum?backend=mjx", "brax/hopper?backend=generalized")


PARTS = ("env", "rollout", "iteration")
HORIZON = ppo_jax.make_config("paper_brax").batch_size  # steps per iteration of one run


def _programs(config: ppo_jax.PPOConfig, lanes: int):
    """The vmapped start states and the `PARTS` programs of `lanes` runs of `config`."""
    env = train._env(config)
    networks = train.make_networks(config, env.action_size)
    keys = jax.random.split(jax.random.PRNGKey(0), lanes)
    states = jax.jit(jax.vmap(lambda key: ppo_jax.init(config, key)))(keys)

    def random_actions(obs, key):
        action = environments.random_actions(env, key, obs.shape[0])
        return rollout.PolicyOutput(action, action, jnp.zeros(obs.shape[0]))

    def act_randomly(state):  # the rollout of collect_fn, with random actions
        key, rollout_key = jax.random.split(state.key)
        env_state = rollout.rollout(env, state.env_state, random_actions, rollout_key,
                                    config.unroll_length)[0]
        return state.replace(env_state=env_state, key=key)

    acting = jax.jit(jax.vmap(act_randomly))
    collect = jax.jit(jax.vmap(functools.partial(train.collect_fn, config=config, env=env,
                                                 networks=networks)))
    step = jax.jit(jax.vmap(functools.partial(train.update_step_fn, config=config, env=env,
                                              networks=networks)))
    return states, {"env": acting, "rollout": lambda s: collect(s)[0],
                    "iteration": lambda s: step(s)[0]}


def bench_task(task: str, lanes: int, calls: int, modes: tuple[str, ...] = RESETS,
               episode_length: int | None = None, actors: int | None = None,
               sgd_unroll: int = 1, parts: tuple[str, ...] = PARTS) -> dict:
    programs = {}
    compile_seconds = {}
    overrides = {"sgd_unroll": sgd_unroll}
    if episode_length is not None:
        overrides["episode_length"] = episode_length
    if actors is not None:  # the same 2,048-step horizon, split over more or fewer actors
        overrides.update(num_envs=actors, unroll_length=HORIZON // actors)
    for mode in modes:
        config = ppo_jax.make_config("paper_brax", env=task, reset=mode, **overrides)
        states, fns = _programs(config, lanes)
        for part, fn in fns.items():
            if part not in parts:
                continue
            start = time.perf_counter()
            programs[mode, part] = [fn, jax.block_until_ready(fn(states))]  # compile, warm up
            compile_seconds[f"{mode} {part}"] = time.perf_counter() - start
            print(f"  {task} {mode:<8} {part:<9} compiled in "
                  f"{compile_seconds[f'{mode} {part}']:.1f} s", flush=True)
    times = {key: [] for key in programs}
    for _ in range(calls):
        for key, entry in programs.items():
            start = time.perf_counter()
            entry[1] = jax.block_until_ready(entry[0](entry[1]))
            times[key].append(time.perf_counter() - start)
    medians = {f"{mode} {part}": statistics.median(times[mode, part])
               for mode, part in programs}
    iterations = -(-config.total_steps // config.batch_size)

    def run_seconds(mode: str) -> dict[str, float]:
        """Where a 1M-step run's time goes: acting with random actions, what the policy adds
        to acting, and the learning half (GAE and SGD); the shares of the parts timed."""
        run = {part: medians[f"{mode} {part}"] * iterations for part in PARTS
               if f"{mode} {part}" in medians}
        shares = {"env": run.get("env")}
        if {"env", "rollout"} <= set(run):
            shares["policy"] = run["rollout"] - run["env"]
        if {"rollout", "iteration"} <= set(run):
            shares["learn"] = run["iteration"] - run["rollout"]
        shares["iteration"] = run.get("iteration")
        return {name: value for name, value in shares.items() if value is not None}

    row = {
        "task": task, "lanes": lanes, "num_envs": config.num_envs,
        "unroll_length": config.unroll_length, "sgd_unroll": config.sgd_unroll, "calls": calls,
        "episode_length": config.episode_length,  # None: the env's own time limit
        "median_seconds": medians, "compile_seconds": compile_seconds,
        "iterations_per_run": iterations,
        "run_seconds": {mode: run_seconds(mode) for mode in modes},
    }
    if {"random", "rollout"} <= set(modes):
        timed = [part for part in ("rollout", "iteration") if part in parts]
        row["random_over_rollout"] = {part: medians[f"random {part}"]
                                      / medians[f"rollout {part}"] for part in timed}
        if "iteration" in timed:
            row["run_seconds_saved_by_rollout"] = (medians["random iteration"]
                                                   - medians["rollout iteration"]) * iterations
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(DEFAULT_TASKS),
                        help="env names, a backend in the name (default: %(default)s)")
    parser.add_argument("--lanes", type=int, default=33,
                        help="vmapped runs (Table 1: 11 settings x 3 seeds = 33)")
    parser.add_argument("--calls", type=int, default=10, help="timed calls per variant")
    parser.add_argument("--modes", default=",".join(RESETS),
                        help="comma-separated reset modes (default: %(default)s)")
    parser.add_argument("--episode-length", type=int, help="time limit of every task "
                        "(default: each env's own; Table 1 runs reacher at Gym's 50)")
    parser.add_argument("--actors", type=int, help="actors per run, the 2,048-step horizon "
                        "split over them (default: the preset's 64 x 32 steps)")
    parser.add_argument("--sgd-unroll", type=int, default=1,
                        help="PPOConfig.sgd_unroll (default: %(default)s)")
    parser.add_argument("--parts", default=",".join(PARTS), help="comma-separated programs "
                        "to time (default: %(default)s); the shares need their parts")
    parser.add_argument("--out", type=output_file, default="benchmarks/reset.json")
    args = parser.parse_args(argv)
    for flag, value in (("--lanes", args.lanes), ("--calls", args.calls),
                        ("--episode-length", args.episode_length), ("--actors", args.actors),
                        ("--sgd-unroll", args.sgd_unroll)):
        if value is not None and value < 1:
            parser.error(f"{flag}: must be a positive integer, got {value}")
    if args.actors is not None and HORIZON % args.actors:
        parser.error(f"--actors: the horizon {HORIZON} must divide by it, got {args.actors}")
    modes = tuple(dict.fromkeys(m.strip() for m in args.modes.split(",") if m.strip()))
    unknown = [mode for mode in modes if mode not in RESETS]
    if unknown or not modes:
        parser.error(f"--modes: got {args.modes!r}; choose from {', '.join(RESETS)}")
    parts = tuple(dict.fromkeys(p.strip() for p in args.parts.split(",") if p.strip()))
    if not parts or any(part not in PARTS for part in parts):
        parser.error(f"--parts: got {args.parts!r}; choose from {', '.join(PARTS)}")
    for task in args.tasks:
        try:
            environments.check_env_name(task)
        except ValueError as error:
            parser.error(f"--tasks: {str(error).removeprefix('env: ')}")
    rows = []
    for task in args.tasks:
        rows.append(bench_task(task, args.lanes, args.calls, modes, args.episode_length,
                               args.actors, args.sgd_unroll, parts))
        row = rows[-1]
        for name, seconds in row["median_seconds"].items():
            print(f"{task} {name:>18}: {seconds * 1e3:8.1f} ms")
        for mode, shares in row["run_seconds"].items():
            print(f"{task} {mode}: a 1M-step run: " + ", ".join(
                f"{name} {seconds:.1f} s" for name, seconds in shares.items()), flush=True)
        if "run_seconds_saved_by_rollout" in row:
            print(f"{task}: random/rollout " + ", ".join(
                f"{ratio:.2f} ({part})" for part, ratio in row["random_over_rollout"].items())
                + f"; a 1M-step run {row['run_seconds_saved_by_rollout']:.0f} s shorter with "
                "rollout resets", flush=True)
    report = {**benchmark.device_facts(), "rows": rows}
    write_json(args.out, report)
    print(f"wrote {args.out} ({report['platform']}: {report['device']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
