#!/usr/bin/env python3
"""What logging costs: the same run with a metric line every iteration and with one at the end.

Metrics stay on the device between log points; this measures what moving them to the host,
writing metrics.jsonl and TensorBoard events and drawing the console costs. Variants alternate
and repeat; the figure is the median time per iteration outside compilation.

    python scripts/bench_logging.py --preset pendulum --repeats 3 --out benchmarks/logging.json
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time

import jax

import ppo_jax
from ppo_jax import runner
from ppo_jax.logging import write_json


def one_run(config: ppo_jax.PPOConfig, log_every: int, tensorboard: bool) -> float:
    """Seconds per iteration of the host loop (init and compile excluded)."""
    with tempfile.TemporaryDirectory() as out:
        start = time.time()
        result = runner.train_and_log(config.replace(log_every=log_every),
                                      os.path.join(out, "run"), quiet=True,
                                      tensorboard=tensorboard, start_time=start)
    return (result.wall_s - result.compile_s) / result.iterations


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="pendulum")
    parser.add_argument("--total-steps", type=int, default=300_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default="benchmarks/logging.json")
    args = parser.parse_args(argv)
    config = ppo_jax.make_config(args.preset, total_steps=args.total_steps)
    variants = {"log every iteration, TensorBoard on": (1, True),
                f"log every {config.log_every} (the preset), TensorBoard on":
                    (config.log_every, True),
                f"log only at the end ({config.num_iterations} iterations)":
                    (config.num_iterations, False)}
    times: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(args.repeats):
        for name, (log_every, tensorboard) in variants.items():
            times[name].append(one_run(config, log_every, tensorboard))
    medians = {name: statistics.median(values) for name, values in times.items()}
    every, preset_rate, silent = medians.values()
    report = {
        "preset": args.preset, "env": config.env, "num_envs": config.num_envs,
        "iterations": config.num_iterations, "batch_size": config.batch_size,
        "device": jax.devices()[0].device_kind, "backend": jax.default_backend(),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "date": time.strftime("%Y-%m-%d"), "jax": jax.__version__,
        "seconds_per_iteration": times, "median_seconds_per_iteration": medians,
        "overhead_every_iteration": every / silent - 1.0,
        "overhead_preset_rate": preset_rate / silent - 1.0,
    }
    write_json(args.out, report)
    for name, value in medians.items():
        print(f"{name:>45}: {value * 1e3:8.2f} ms per iteration")
    print(f"logging overhead: every iteration "
          f"{report['overhead_every_iteration'] * 100:+.1f}%, at the preset's rate "
          f"{report['overhead_preset_rate'] * 100:+.1f}% ({report['device']}); wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
