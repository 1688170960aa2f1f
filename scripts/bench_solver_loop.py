#!/usr/bin/env python3
"""Brax's generalized step with Brax's masked-scan contact solver against ours (while loops).

For each task on the generalized backend it builds the raw env with each `PPOConfig.solver_loop`
(`ppo_jax.brax_pipeline`), and times a `lax.scan` of `--steps` vmapped `env.step` calls over
`--num-envs` envs with uniform random actions: no wrappers, no policy, no learning. One task
at a time (each prints as it finishes), its programs compile side by side in threads and
its timed calls alternate between the loops, so that drifts in clock or load hit all alike;
the rates are medians. It also reports the
largest difference between each of our loops' rewards and Brax's over the scan (the iterates
should agree: exactly for "while", up to float rounding for "parallel"), and each loop's mean
reward and mean constraint-force norm over all envs and steps, which should agree however
far chaotic physics has carried the trajectories apart
and, for Table 1 (`--table1-steps` env steps a task), the seconds of env stepping each loop
would take over all the tasks given. `--passes STEPS` also counts how many passes the while
loops make per physics step (a vmapped while loop runs as many as the batch's slowest env
needs; Brax's scans always run their bound): the solver's outer loop (at most
`solver_iterations - 1`) and its line search (at most `solver_maxls`). The count calls back
to the host once per env and loop, so keep it to a CPU and a small batch.

    python scripts/bench_solver_loop.py --num-envs 64 --steps 20 \
        --out benchmarks/solver_loop_cpu.json                  # CPU
    python scripts/bench_solver_loop.py --out benchmarks/solver_loop_gpu.json   # GPU: 2,112 envs
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, __file__.rsplit("/", 1)[0])  # scripts/, for benchmark.py's helpers

import benchmark  # noqa: E402

from ppo_jax import environments  # noqa: E402
from ppo_jax.config import SOLVER_LOOPS  # noqa: E402
from ppo_jax.logging import output_file, write_json  # noqa: E402

DEFAULT_TASKS = ("brax/halfcheetah", "brax/hopper", "brax/walker2d")  # Table 1's generalized


def build(task: str, solver_loop: str, num_envs: int, steps: int):
    """(compiled `start -> (rewards, constraint-force norms) [steps, num_envs]`, start states,
    compile seconds)."""
    env = environments.make_base_env(task, "generalized", solver_loop)

    def run(state, key):
        return environments.random_rollout(env, state, key, steps, out=lambda s: (
            s.reward, jnp.linalg.norm(s.pipeline_state.qf_constraint, axis=-1)))[1]

    start = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), num_envs))
    t = time.perf_counter()
    compiled = jax.jit(run).lower(start, jax.random.PRNGKey(1)).compile()
    seconds = time.perf_counter() - t
    print(f"{task} {solver_loop}: compiled in {seconds:.1f} s", flush=True)
    return compiled, start, seconds


def bench_task(task: str, num_envs: int, steps: int, calls: int) -> dict:
    """One task's row: the loops compiled side by side, then timed in alternating calls."""
    with ThreadPoolExecutor(len(SOLVER_LOOPS)) as pool:
        built = dict(zip(SOLVER_LOOPS, pool.map(lambda loop: build(task, loop, num_envs, steps),
                                                SOLVER_LOOPS), strict=True))
    rewards, forces = {}, {}
    for loop, (compiled, start, _) in built.items():  # the first call, untimed
        t = time.perf_counter()
        rewards[loop], forces[loop] = map(np.asarray, compiled(start, jax.random.PRNGKey(1)))
        print(f"{task} {loop}: first call {time.perf_counter() - t:.1f} s", flush=True)
    times: dict[str, list[float]] = {loop: [] for loop in SOLVER_LOOPS}
    for _ in range(calls):
        for loop, (compiled, start, _) in built.items():
            t = time.perf_counter()
            jax.block_until_ready(compiled(start, jax.random.PRNGKey(1)))
            times[loop].append(time.perf_counter() - t)
    row = {"task": task, "backend": "generalized", "num_envs": num_envs, "steps": steps}
    for loop in SOLVER_LOOPS:
        median = statistics.median(times[loop])
        # Statistics that chaotic drift leaves alone, unlike the trajectories: a solver that
        # went wrong (say, one that accepted no trial) shows here.
        row[loop] = {"sps": num_envs * steps / median, "median_s": median,
                     "times_s": times[loop], "compile_s": built[loop][2],
                     "mean_reward": float(rewards[loop].mean()),
                     "mean_constraint_force": float(forces[loop].mean())}
    ours = [loop for loop in SOLVER_LOOPS if loop != "scan"]
    for loop in ours:
        row[f"{loop}_over_scan"] = row[loop]["sps"] / row["scan"]["sps"]
        row[f"{loop}_max_reward_diff"] = float(np.abs(rewards[loop] - rewards["scan"]).max())
    print(f"{task}: " + ", ".join(
        f"{loop} {row[loop]['sps']:,.0f} steps/s (compile {row[loop]['compile_s']:.1f} s)"
        for loop in SOLVER_LOOPS) + "; " + ", ".join(
        f"{loop}/scan {row[f'{loop}_over_scan']:.2f} (max |reward diff| "
        f"{row[f'{loop}_max_reward_diff']:.3g})" for loop in ours)
        + "; mean reward, mean |constraint force|: " + ", ".join(
        f"{loop} {row[loop]['mean_reward']:.4g}, {row[loop]['mean_constraint_force']:.4g}"
        for loop in SOLVER_LOOPS), flush=True)
    return row


def count_passes(task: str, num_envs: int, steps: int) -> dict[str, dict]:
    """Passes of each of the solver's while loops per physics step, the batch's largest (what a
    vmapped while loop runs), over `steps` random-action steps of `num_envs` envs with the
    "while" loop: the solver's iterations after the first (at most `solver_iterations - 1`)
    and each line search's trials after the first (at most `solver_maxls`). Brax's scans
    always run their bound. The solver's `trace` hook reports to the host once per env and
    loop, so keep this to a CPU and a small batch."""
    from ppo_jax import brax_pipeline

    seen: dict[str, list[np.ndarray]] = {"iterations": [], "trials": []}

    def trace(kind, value):  # under vmap: once per env, in env order
        seen[kind].append(np.asarray(value))

    env = environments.make_base_env(task, "generalized", "scan")
    env._pipeline = brax_pipeline.pipeline(parallel_line_search=False, trace=trace)
    step = jax.jit(lambda state, key: jax.vmap(env.step)(
        state, environments.random_actions(env, key, num_envs)))
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), num_envs))
    for key in jax.random.split(jax.random.PRNGKey(1), steps):
        state = step(state, key)
    jax.block_until_ready(state)
    jax.effects_barrier()
    bounds = {"iterations": env.sys.solver_iterations - 1, "trials": env.sys.solver_maxls}
    result = {}
    for kind, values in seen.items():
        largest = np.stack(values).reshape(-1, num_envs).max(axis=1)
        if kind == "iterations":
            largest = largest - 1  # the loop's passes: the first iteration runs before it
        result[f"{kind} (at most {bounds[kind]})"] = {
            "runs": int(largest.size), "mean": float(largest.mean()), "max": int(largest.max()),
            "histogram": np.bincount(largest).tolist()}
    return result


def _report(rows: list[dict], table1_steps: float) -> dict:
    """The file's contents for the rows so far: each loop's env seconds for Table 1's
    `table1_steps` a task over those rows, and the faster loop."""
    table1 = {loop: sum(table1_steps / row[loop]["sps"] for row in rows)
              for loop in SOLVER_LOOPS}
    return {**benchmark.device_facts(), "rows": rows, "table1_env_seconds": table1,
            "faster": min(table1, key=table1.get)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", default=",".join(DEFAULT_TASKS),
                        help="comma-separated Brax env names (default: %(default)s)")
    parser.add_argument("--num-envs", type=int, default=2112,
                        help="vmapped envs (default: Table 1's 33 runs x 64 actors = 2112)")
    parser.add_argument("--steps", type=int, default=200, help="env steps per timed call")
    parser.add_argument("--calls", type=int, default=3, help="timed calls per loop")
    parser.add_argument("--table1-steps", type=float, default=33e6,
                        help="env steps a task for the Table 1 estimate (default: 33 runs x 1M)")
    parser.add_argument("--passes", type=int, metavar="STEPS", default=0,
                        help="also count the while loops' passes (the batch's largest) over "
                        "this many env steps, one jitted step at a time (default 0: no count)")
    parser.add_argument("--out", type=output_file, default="benchmarks/solver_loop.json")
    args = parser.parse_args(argv)
    if args.passes < 0:
        parser.error(f"--passes: must be 0 or more, got {args.passes}")
    for flag, value in (("--num-envs", args.num_envs), ("--steps", args.steps),
                        ("--calls", args.calls), ("--table1-steps", args.table1_steps)):
        if value < 1:
            parser.error(f"{flag}: must be a positive number, got {value}")
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    if not tasks:
        parser.error("--tasks: name at least one env")
    for task in tasks:
        try:
            base, _ = environments.check_env_name(task, "generalized")
        except ValueError as error:
            parser.error(f"--tasks: {str(error).removeprefix('env: ')}")
        name = base.removeprefix(environments.BRAX_PREFIX)
        if name == base or name in environments.BRAX_REPLACED_BY_OURS:
            parser.error(f"--tasks: {task!r} is not one of Brax's own envs, which alone have "
                         "a generalized backend")
    rows: list[dict] = []
    for task in tasks:  # the file is rewritten after each task, so a cut-off run keeps its rows
        rows.append(bench_task(task, args.num_envs, args.steps, args.calls))
        report = _report(rows, args.table1_steps)
        write_json(args.out, report)
    if args.passes > 0:
        for row in rows:
            row["while_passes"] = count_passes(row["task"], args.num_envs, args.passes)
            print(f"{row['task']}: passes per physics step, the batch's largest: " + "; ".join(
                f"{bound}: mean {c['mean']:.1f}, max {c['max']}"
                for bound, c in row["while_passes"].items()), flush=True)
        write_json(args.out, report)
    print("env stepping for Table 1 over these tasks: " + ", ".join(
        f"{loop} {seconds:.0f} s" for loop, seconds in report["table1_env_seconds"].items())
        + f"; faster: {report['faster']}")
    print(f"wrote {args.out} ({report['platform']}: {report['device']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
