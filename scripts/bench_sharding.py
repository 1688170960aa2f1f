#!/usr/bin/env python3
"""What the sharded code path costs on one device: the same step with and without a mesh.

Both variants are compiled in one process, on the same device, with the same config; they
alternate call by call so drifts in clock or load hit both alike. The figure is the median
time per iteration.

    python scripts/bench_sharding.py --preset pendulum --out benchmarks/sharding.json
    python scripts/bench_sharding.py --preset brax_ant --backend mjx --out ...   # on a GPU
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import jax

sys.path.insert(0, __file__.rsplit("/", 1)[0])  # scripts/, for benchmark.py's helpers

import benchmark  # noqa: E402

import ppo_jax  # noqa: E402
from ppo_jax import sharding  # noqa: E402
from ppo_jax.logging import output_file, write_json  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="pendulum")
    parser.add_argument("--backend", default=None)
    parser.add_argument("--num-envs", type=int, default=None)
    parser.add_argument("--calls", type=int, default=30)
    parser.add_argument("--out", type=output_file, default="benchmarks/sharding.json")
    args = parser.parse_args(argv)
    overrides = {k: v for k, v in (("backend", args.backend), ("num_envs", args.num_envs))
                 if v is not None}
    config = ppo_jax.make_config(args.preset, devices=1, **overrides)
    state = ppo_jax.init(config, jax.random.PRNGKey(0))
    mesh = sharding.make_mesh(1)
    variants = {
        "single-device path (no mesh)": ppo_jax.make_update_step(config),
        "sharded path on a 1-device mesh": ppo_jax.make_update_step(config, mesh=mesh),
    }
    # Each variant starts from the state laid out as its own outputs are, so neither
    # compiles again after the warm-up.
    starts = {name: state for name in variants}
    starts["sharded path on a 1-device mesh"] = jax.device_put(
        state, sharding.state_shardings(state, mesh))
    states = {}
    for name, step in variants.items():  # compile and warm up
        states[name], metrics = step(starts[name])
        states[name], metrics = step(states[name])
        jax.block_until_ready(metrics)
    times: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(args.calls):
        for name, step in variants.items():
            start = time.perf_counter()
            states[name], metrics = step(states[name])
            jax.block_until_ready((states[name], metrics))
            times[name].append(time.perf_counter() - start)
    medians = {name: statistics.median(values) for name, values in times.items()}
    plain, sharded = medians.values()
    report = {
        "preset": args.preset, "env": config.env, "backend": config.backend,
        "num_envs": config.num_envs, "batch_size": config.batch_size,
        **benchmark.device_facts(), "calls": args.calls,
        "median_seconds_per_iteration": medians, "overhead": sharded / plain - 1.0,
    }
    write_json(args.out, report)
    for name, value in medians.items():
        print(f"{name:>32}: {value * 1e3:8.2f} ms per iteration")
    print(f"sharded-path overhead on one device: {report['overhead'] * 100:+.1f}% "
          f"({report['device']}, {config.env}, {config.num_envs} envs); wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
