#!/usr/bin/env python3
"""What logging costs: the same run with a metric line every iteration, at the preset's rate,
and with one at the end.

Metrics stay on the device between log points; this measures what moving them to the host,
writing metrics.jsonl and TensorBoard events and drawing the console costs. Variants
alternate within each repeat, after an unrecorded warm-up run; the figures are the median
time per iteration outside compilation and, per repeat, each variant's time over the
silent one's of the same repeat (the median of those ratios is less hurt by a machine
shared with other jobs).

The silent variant has TensorBoard off; "log only at the end, TensorBoard on" shows how much
of the difference is the writer's start and close, paid once a run, not per line.

`--num-envs 16 64` measures the preset's shape and one with 4x larger iterations (the same
env steps in all). `--compare-rev REV` also times the runner of git revision REV in the
same repeats (a fair before/after on a noisy machine).

    python scripts/bench_logging.py --preset pendulum --repeats 5 --compare-rev 7e76c12
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from types import ModuleType
from typing import Any

sys.path.insert(0, __file__.rsplit("/", 1)[0])  # scripts/, for benchmark.py's helpers

import benchmark  # noqa: E402

import ppo_jax  # noqa: E402
from ppo_jax import runner
from ppo_jax.logging import output_file, write_json

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def one_run(train_and_log: Any, config: ppo_jax.PPOConfig, log_every: int,
            tensorboard: bool) -> float:
    """Seconds per iteration of the host loop (init and compile excluded)."""
    with tempfile.TemporaryDirectory() as out:
        start = time.time()
        result = train_and_log(config.replace(log_every=log_every), os.path.join(out, "run"),
                               quiet=True, tensorboard=tensorboard, start_time=start)
    return (result.wall_s - result.compile_s) / result.iterations


def runner_at(rev: str, folder: str) -> ModuleType:
    """`ppo_jax/runner.py` as it was at git revision `rev`, imported beside the current one."""
    try:
        source = subprocess.run(["git", "-C", ROOT, "show", f"{rev}:src/ppo_jax/runner.py"],
                                capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError) as error:
        raise SystemExit(f"bench_logging: --compare-rev {rev}: git cannot show "
                         f"src/ppo_jax/runner.py there ({error})") from None
    path = os.path.join(folder, "runner_at_rev.py")
    with open(path, "w", encoding="utf-8") as f:
        f.write(source)
    spec = importlib.util.spec_from_file_location("runner_at_rev", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up here
    spec.loader.exec_module(module)
    return module


def _spread(values: list[float]) -> dict[str, float]:
    return {"median": statistics.median(values), "min": min(values), "max": max(values)}


def summary(times: dict[str, list[float]], silent: str) -> dict[str, Any]:
    """Medians of the times and of the per-repeat ratios to the `silent` variant."""
    overheads = {name: _spread([t / s - 1.0 for t, s in zip(values, times[silent],
                                                              strict=True)])
                 for name, values in times.items() if name != silent}
    return {"seconds_per_iteration": times,
            "median_seconds_per_iteration": {n: statistics.median(v) for n, v in times.items()},
            "overhead_per_repeat": overheads}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="pendulum")
    parser.add_argument("--total-steps", type=int, default=300_000)
    parser.add_argument("--num-envs", type=int, nargs="+", default=None,
                        help="env counts to measure (default: the preset's)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--compare-rev", default=None,
                        help="also time the runner of this git revision")
    parser.add_argument("--out", type=output_file, default="benchmarks/logging.json")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error(f"--repeats: must be at least 1, got {args.repeats}")
    base = ppo_jax.make_config(args.preset, total_steps=args.total_steps)
    configs = [ppo_jax.make_config(args.preset, total_steps=args.total_steps, num_envs=n)
               for n in (args.num_envs or [base.num_envs])]
    with tempfile.TemporaryDirectory() as folder:
        runners = {"current": runner.train_and_log}
        if args.compare_rev:
            runners[args.compare_rev] = runner_at(args.compare_rev, folder).train_and_log

        def variants(config: ppo_jax.PPOConfig) -> dict[str, tuple[int, bool]]:
            return {"log every iteration, TensorBoard on": (1, True),
                    f"log every {config.log_every} (the preset), TensorBoard on":
                        (config.log_every, True),
                    "log only at the end, TensorBoard on": (config.num_iterations, True),
                    f"log only at the end ({config.num_iterations} iterations)":
                        (config.num_iterations, False)}

        times = {(c.num_envs, r, v): [] for c in configs for r in runners for v in variants(c)}
        for train_and_log in runners.values():  # the first run in a process is slower
            one_run(train_and_log, configs[0].replace(total_steps=4 * configs[0].batch_size),
                    1, True)
        for _ in range(args.repeats):
            for config in configs:
                for name, train_and_log in runners.items():
                    for variant, (log_every, tensorboard) in variants(config).items():
                        times[(config.num_envs, name, variant)].append(
                            one_run(train_and_log, config, log_every, tensorboard))
    results = []
    for config in configs:
        silent = list(variants(config))[-1]
        results.append({
            "num_envs": config.num_envs, "unroll_length": config.unroll_length,
            "batch_size": config.batch_size, "iterations": config.num_iterations,
            "log_every_preset": config.log_every,
            "runners": {name: summary({v: times[(config.num_envs, name, v)]
                                       for v in variants(config)}, silent)
                        for name in runners}})
    report = {
        "preset": args.preset, "env": base.env, "total_steps": args.total_steps,
        "repeats": args.repeats, "compare_rev": args.compare_rev,
        **benchmark.device_facts(),
        "machine": f"{platform.machine()}, {benchmark.usable_cpus()} cores", "configs": results,
    }
    write_json(args.out, report)
    for result in results:
        for name, measured in result["runners"].items():
            print(f"{result['num_envs']} envs x {result['unroll_length']} steps, "
                  f"runner {name}:")
            for variant, value in measured["median_seconds_per_iteration"].items():
                overhead = measured["overhead_per_repeat"].get(variant)
                extra = (f"  overhead median {overhead['median'] * 100:+.1f}% "
                         f"[{overhead['min'] * 100:+.1f}%, {overhead['max'] * 100:+.1f}%]"
                         if overhead else "")
                print(f"  {variant:>45}: {value * 1e3:8.2f} ms per iteration{extra}")
    print(f"({report['device']}, jax {report['versions']['jax']}); wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
