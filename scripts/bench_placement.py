"""Does the raw env step's rate depend on what else lies in device memory?

On an H100 (2026-12-22) the raw Brax env step (`lax.scan` of the vmapped `env.step`, random
actions) ran at 1.45M steps/s on mjx Ant before anything of ours in a process and 1.28M after
ours had trained with reset="cached", the same optimized program both times
(benchmarks/RESULTS.md, "Identical programs, two speeds"). Neither the device allocator's
preallocation nor the platform allocator removed the difference. This script times the one
compiled raw program, in one process:

1. with a spacer array of each of `--spacers-mib` sizes allocated before the env state (so the
   state and the program's temporaries land elsewhere in device memory);
2. at each of `--num-envs` (for how the rate per env scales with the batch: mjx Ant's state
   is about 12 KB an env, 47 MiB at 4,096 envs, near an H100's 50 MB L2 cache);
3. with `--train PRESET`: after training PRESET for a few iterations, once with the train
   state still held, after it was deleted (`--after-repeats` times, `--after-gap-s` apart),
   and once more after the update step itself was dropped with JAX's caches
   (`jax.clear_caches()`: its executable and what that holds on the device go). brax_ant
   trains with `reset="random"` on mjx (its preset there since 2026-12-23): add
   `--set reset=cached` for the cached runs this script was written for.

Each measurement records the host's CPU seconds per wall second while timing and the
process's threads, and the GPU's clocks, power draw, temperature and active clock-throttle
reasons as `nvidia-smi` reports them right after it (None where there is no nvidia-smi), so a
slow kind of process can be told apart from a throttled card. Writes one JSON object (`--out`)
of the measured rates; prints one line per measurement.

  python scripts/bench_placement.py --out benchmarks/placement.json
"""

from __future__ import annotations

import argparse
import gc
import itertools
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))  # scripts/, for benchmark.py's helpers
import benchmark  # noqa: E402

from ppo_jax.logging import output_file  # noqa: E402


def _ints(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers, got {text!r}") from None
    if not values or any(v < 0 for v in values):
        raise argparse.ArgumentTypeError(f"expected non-negative integers, got {text!r}")
    return values


GPU_QUERY = ("clocks.sm", "clocks.mem", "power.draw", "temperature.gpu",
             "clocks_throttle_reasons.active")


def gpu_state() -> dict[str, str] | None:
    """The first GPU's clocks, power, temperature and throttle reasons, or None."""
    if shutil.which("nvidia-smi") is None:
        return None
    try:
        out = subprocess.run(["nvidia-smi", f"--query-gpu={','.join(GPU_QUERY)}",
                              "--format=csv,noheader"], capture_output=True, text=True,
                             timeout=10, check=True).stdout.splitlines()[0]
    except (OSError, subprocess.SubprocessError, IndexError):
        return None
    return dict(zip(GPU_QUERY, (v.strip() for v in out.split(",")), strict=False))


def os_threads() -> int | None:
    """The process's threads as Linux counts them, or None elsewhere."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Threads:"):
                return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return None


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="brax/ant")
    p.add_argument("--backend", default="mjx")
    p.add_argument("--num-envs", type=_ints, default=[4096, 2048, 8192],
                   help="batch sizes; the first is the one the spacers and --train use")
    p.add_argument("--spacers-mib", type=_ints, default=[0, 16, 47, 94, 188, 1024, 0])
    p.add_argument("--steps", type=int, default=200, help="scan length of one call")
    p.add_argument("--seconds", type=float, default=2.0, help="timed seconds a measurement")
    p.add_argument("--train", default=None, help="preset to train before the last part")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="a change to --train's preset (repeatable)")
    p.add_argument("--train-iterations", type=int, default=3)
    p.add_argument("--after-repeats", type=int, default=3,
                   help="with --train: times the raw step is timed after the state was deleted")
    p.add_argument("--after-gap-s", type=float, default=10.0,
                   help="seconds of idle between those timings (does a slow kind recover?)")
    p.add_argument("--compile-only", action="store_true",
                   help="with --train: compile the update step (init runs) but never run it")
    p.add_argument("--out", type=output_file, default=None)
    args = p.parse_args(argv)
    if args.steps <= 0 or args.seconds <= 0 or args.train_iterations <= 0:
        p.error("--steps, --seconds and --train-iterations must be positive")
    if any(n < 1 for n in args.num_envs):
        p.error(f"--num-envs: every batch needs at least one env, got {args.num_envs}")
    if args.after_repeats < 1 or args.after_gap_s < 0:
        p.error("--after-repeats must be positive and --after-gap-s non-negative")
    args.changes, args.config = {}, None
    if args.train:  # checked before the raw timings, which take minutes on a GPU
        try:
            args.changes = benchmark.parse_changes(args.set)
            from ppo_jax.config import make_config
            args.config = make_config(args.train, **{"num_envs": args.num_envs[0],
                                                     "backend": args.backend, **args.changes})
        except (ValueError, TypeError) as error:
            p.error(str(error))
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    import jax
    import jax.numpy as jnp

    from ppo_jax import environments

    results: dict[str, Any] = {"device": jax.devices()[0].device_kind, "env": args.env,
                               "backend": args.backend, "steps_per_call": args.steps,
                               "spacers": [], "num_envs": [], "train": []}
    env = environments.make_base_env(args.env, args.backend)
    programs: dict[int, Any] = {}

    def program(num_envs: int):
        if num_envs not in programs:
            def run(state, key):
                return environments.random_rollout(env, state, key, args.steps)[0]
            state = fresh_state(num_envs)
            t = time.perf_counter()
            programs[num_envs] = jax.jit(run, donate_argnums=(0,)).lower(
                state, jax.random.key(0)).compile()
            print(f"compiled the raw program at {num_envs} envs in "
                  f"{time.perf_counter() - t:.1f} s", flush=True)
        return programs[num_envs]

    def fresh_state(num_envs: int):
        keys = jax.random.split(jax.random.key(1), num_envs)
        return jax.block_until_ready(jax.jit(jax.vmap(env.reset))(keys))

    def rate(num_envs: int) -> dict[str, Any]:
        """The raw rate at num_envs, with the host's side of it: the process's CPU seconds
        per wall second while timing (a thread left spinning would raise it) and its
        threads."""
        compiled = program(num_envs)
        state = compiled(fresh_state(num_envs), jax.random.key(2))  # warm-up
        jax.block_until_ready(state)
        keys = (jax.random.key(3 + i) for i in itertools.count())
        cpu = time.process_time()
        state, times = benchmark._time_calls(  # noqa: SLF001
            lambda state: compiled(state, next(keys)), state, target_s=args.seconds,
            min_calls=2, max_calls=10_000)
        cpu, wall = time.process_time() - cpu, sum(times)
        del state
        return {"sps": args.steps * num_envs * len(times) / wall,
                "host_cpu_per_wall": cpu / wall, "os_threads": os_threads()}

    def record(part: str, entry: dict[str, Any]) -> None:
        entry = {**entry, "gpu": gpu_state()}
        results[part].append(entry)
        print(part, json.dumps(entry), flush=True)
        if args.out:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(results, indent=1) + "\n")

    base = args.num_envs[0]
    for mib in args.spacers_mib:
        spacer = jax.block_until_ready(jnp.ones((mib * 2**18,), jnp.float32)) if mib else None
        record("spacers", {"spacer_mib": mib, "num_envs": base, **rate(base)})
        del spacer
        gc.collect()
    for n in args.num_envs[1:]:
        record("num_envs", {"num_envs": n, **rate(n)})
    if args.train:
        import ppo_jax

        config, changes = args.config, args.changes
        step = ppo_jax.make_update_step(config)
        state = ppo_jax.init(config, jax.random.key(0))
        t = time.perf_counter()
        metrics = None
        if args.compile_only:
            step.lower(state).compile()
        else:
            for _ in range(args.train_iterations):
                state, metrics = step(state)
        jax.block_until_ready((state, metrics))
        record("train", {"what": "compiled" if args.compile_only else "trained",
                         "preset": args.train, "changes": changes, "reset": config.reset,
                         "iterations": 0 if args.compile_only else args.train_iterations,
                         "s_with_compile": time.perf_counter() - t})
        record("train", {"what": "raw, train state held", **rate(base)})
        del state, metrics
        gc.collect()
        for i in range(args.after_repeats):
            if i:
                time.sleep(args.after_gap_s)
            record("train", {"what": "raw, train state deleted", **rate(base),
                             "idle_s_before": args.after_gap_s if i else 0.0})
        # Whatever the update step's executable holds on the device (its kernels, command
        # buffers, autotuning) goes with it: does the raw rate come back?
        del step
        jax.clear_caches()
        gc.collect()
        record("train", {"what": "raw, update step and JAX's caches dropped", **rate(base)})
    return 0


if __name__ == "__main__":
    sys.exit(main())
