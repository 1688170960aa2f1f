#!/usr/bin/env python3
"""Brax's own PPO learning run, timed from process launch to an eval-return threshold.

The counterpart of our learning check (`ppo-jax-train --preset brax_ant ... --eval-every`):
`brax.training.agents.ppo.train` with the settings Brax publishes for the task (the same
numbers as our preset, see `brax_kwargs` in scripts/benchmark.py), evaluated `--num-evals`
times over the run with Brax's own evaluator (128 envs, stochastic policy, its defaults).
Each eval is recorded with the seconds since this process started (imports and compile
included), and the run stops at the first eval at or above `--threshold`.

    python scripts/brax_learning.py --env ant --backend mjx --out benchmarks/brax_ant_mjx.json
"""

from __future__ import annotations

import argparse
import sys
import time

LAUNCHED = time.time()

sys.path.insert(0, __file__.rsplit("/", 1)[0])  # scripts/, for benchmark.py's helpers

import benchmark  # noqa: E402

import ppo_jax  # noqa: E402
from ppo_jax.logging import output_file, write_json  # noqa: E402


class _Reached(Exception):
    """Raised from progress_fn to end Brax's train() at the threshold."""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="ant")
    parser.add_argument("--backend", default="mjx")
    parser.add_argument("--preset", default="brax_ant")
    parser.add_argument("--steps", type=int, default=50_000_000)
    parser.add_argument("--num-evals", type=int, default=20)
    parser.add_argument("--threshold", type=float, default=6000.0)
    parser.add_argument("--num-envs", type=int, default=None,
                        help="default: the preset's")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=output_file, default="benchmarks/brax_learning.json")
    args = parser.parse_args(argv)

    benchmark._install_brax_shim()
    from brax.training.agents.ppo import train as brax_ppo

    # The preset's shape: its unroll holds Brax's unrolls of gae_segment_length steps.
    preset = ppo_jax.make_config(args.preset)
    row = benchmark.Row(args.env, args.backend, args.preset,
                        num_envs=args.num_envs or preset.num_envs,
                        unroll_length=preset.unroll_length,
                        brax_unroll_length=preset.gae_segment_length)
    kwargs = benchmark.brax_kwargs(row)
    evals: list[dict[str, float]] = []

    def progress_fn(step, metrics):
        value = float(metrics["eval/episode_reward"])
        evals.append({"steps": int(step), "wall_s": time.time() - LAUNCHED,
                      "eval_return": value})
        print(f"{int(step):>11,} steps  {evals[-1]['wall_s']:7.1f} s  return {value:8.1f}",
              flush=True)
        if value >= args.threshold:
            raise _Reached

    env = benchmark._raw_env(row, "scan")  # Brax's own step, as a user of its trainer gets it
    try:
        brax_ppo.train(environment=env, num_timesteps=args.steps, num_evals=args.num_evals,
                       progress_fn=progress_fn, seed=args.seed, **kwargs)
    except _Reached:
        pass
    reached = next((e for e in evals if e["eval_return"] >= args.threshold), None)
    report = {
        "env": args.env, "backend": args.backend, "brax_kwargs": kwargs,
        "threshold": args.threshold, "evals": evals,
        "reached_at_steps": reached and reached["steps"],
        "reached_at_wall_s": reached and reached["wall_s"],
        **benchmark.device_facts(),
    }
    write_json(args.out, report)
    print(f"threshold {args.threshold:g}: " + (
        f"reached at {reached['steps']:,} steps, {reached['wall_s']:.1f} s after launch"
        if reached else "not reached"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
