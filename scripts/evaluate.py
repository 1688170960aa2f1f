#!/usr/bin/env python3
"""Evaluate a trained run: N episodes with the deterministic and the stochastic policy.

    python scripts/evaluate.py runs/pendulum --episodes 100 --out eval.json

The policy is the run's latest checkpoint (`ppo_jax.load_policy`), observation normaliser
applied. Deterministic: the Gaussian's mean; stochastic: a sample every step, as in
training. The episodes run in parallel, each to its end or the time limit. Prints a table of
mean, std, min and max of the return and length, and writes them as JSON.
"""

from __future__ import annotations

import argparse
import os
import sys

import jax

from ppo_jax import environments, evaluate, runner
from ppo_jax.checkpoint import CheckpointError
from ppo_jax.logging import output_file, write_json
from ppo_jax.policy import load_policy

MODES = ("deterministic", "stochastic")


def evaluate_run(out_dir: str, episodes: int, seed: int = 0,
                 episode_length: int | None = None, step: int | None = None) -> dict:
    """The JSON report: config summary plus, per mode, the episode statistics and values."""
    config = runner.load_config(out_dir)
    report: dict = {"run": os.path.abspath(out_dir), "env": config.env,
                    "backend": config.backend, "episodes": episodes, "seed": seed,
                    "episode_length": episode_length or evaluate.episode_length_of(
                        config, environments.make_base_env_from_config(config))}
    for mode in MODES:
        deterministic = mode == "deterministic"
        policy = load_policy(out_dir, deterministic=deterministic, step=step)
        evaluator = evaluate.make_policy_evaluator(config, policy, episodes,
                                          deterministic=deterministic,
                                          episode_length=episode_length)
        # The same key in both modes: the same start states, so the two compare pairwise.
        result = jax.device_get(evaluator(jax.random.PRNGKey(seed)))
        report[mode] = {**evaluate.summarize(result["returns"], result["lengths"]),
                        "returns": [float(r) for r in result["returns"]],
                        "lengths": [int(n) for n in result["lengths"]]}
    return report


def format_table(report: dict) -> str:
    header = f"{'policy':<14}{'episodes':>9}{'return mean':>13}{'std':>10}{'min':>10}" \
             f"{'max':>10}{'length mean':>13}{'min':>7}{'max':>7}"
    lines = [f"{report['env']}: {report['run']}", header, "-" * len(header)]
    for mode in MODES:
        s = report[mode]
        lines.append(f"{mode:<14}{s['episodes']:>9}{s['return_mean']:>13.2f}"
                     f"{s['return_std']:>10.2f}{s['return_min']:>10.2f}{s['return_max']:>10.2f}"
                     f"{s['length_mean']:>13.1f}{s['length_min']:>7.0f}{s['length_max']:>7.0f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog=__doc__.split("\n\n", 1)[1])
    parser.add_argument("run", metavar="OUT", help="run folder (holds config.json and "
                        "checkpoints/)")
    parser.add_argument("--episodes", type=int, default=16, help="episodes per policy")
    parser.add_argument("--out", type=output_file, default=None,
                        help="JSON file to write (default: print only)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--episode-length", type=int, default=None,
                        help="time limit; default the run's")
    parser.add_argument("--step", type=int, default=None,
                        help="checkpoint (iteration) to load; default the latest")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error("--episodes: must be a positive integer")
    if args.episode_length is not None and args.episode_length < 1:
        parser.error(f"--episode-length: must be a positive integer, got {args.episode_length}")
    try:
        report = evaluate_run(args.run, args.episodes, args.seed, args.episode_length,
                              args.step)
    except (runner.RunError, CheckpointError) as error:
        print(f"evaluate: {error}", file=sys.stderr)
        return 2
    print(format_table(report))
    if args.out:
        write_json(args.out, report)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
