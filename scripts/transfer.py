#!/usr/bin/env python3
"""Transfer check: the trained policy in native MuJoCo beside its return in Brax/MJX.

    python scripts/transfer.py runs/swimmer --episodes 16 --out transfer.json

For tasks defined by an MJCF model (our swimmer; Brax's inverted_pendulum,
inverted_double_pendulum, hopper, halfcheetah), the run's deterministic policy plays the
same episodes (same start states) in the Brax env and in the `mujoco` package on the CPU,
with the model Brax loaded, the env's frame skip, and the env's observation and reward
rewritten in NumPy. Prints a table and writes JSON. Exits with status 2, saying why, for a
task with no native version.
"""

from __future__ import annotations

import argparse
import os
import sys

from ppo_jax import runner, transfer
from ppo_jax.checkpoint import CheckpointError
from ppo_jax.logging import output_file, write_json
from ppo_jax.policy import load_policy


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog=__doc__.split("\n\n", 1)[1])
    parser.add_argument("run", metavar="OUT", help="run folder")
    parser.add_argument("--episodes", type=int, default=8, help="episodes on each side")
    parser.add_argument("--episode-length", type=int, default=None,
                        help="time limit; default the run's")
    parser.add_argument("--seed", type=int, default=0, help="draws the start states")
    parser.add_argument("--out", type=output_file, default=None, help="JSON file to write")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error("--episodes: must be a positive integer")
    try:
        config = runner.load_config(args.run)
        policy = load_policy(args.run)
        report = transfer.compare(config, policy, episodes=args.episodes,
                                  episode_length=args.episode_length, seed=args.seed)
    except (runner.RunError, CheckpointError, transfer.UnsupportedTask) as error:
        print(f"transfer: {error}", file=sys.stderr)
        return 2
    report["run"] = os.path.abspath(args.run)
    print(transfer.format_table(report))
    if args.out:
        write_json(args.out, report)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
