#!/usr/bin/env python3
"""Learning curves of one or more runs as a PNG.

    python scripts/plot.py runs/pendulum-s0 runs/pendulum-s1 --out curves.png
    python scripts/plot.py clip=runs/clip-* kl=runs/kl-* --out compare.png --spread std
    python scripts/plot.py runs/sweep --group-by env objective --out sweep.png

Each RUN is a run folder (one holding metrics.jsonl), a folder of run folders, or
LABEL=PATH. Runs are grouped into curves: by LABEL where given, by the config fields of
--group-by, or else runs whose configs differ only in the seed form one group. Each curve is
the mean over its runs with a min-max (or std) band. Panels: episode return against env
steps and against wall time, deterministic evaluation return (when logged), entropy, policy
and value loss, KL (approx_kl and kl_final) and clip fraction.
"""

from __future__ import annotations

import argparse
import os
import sys

from ppo_jax import plotting
from ppo_jax.logging import output_file


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog=__doc__.split("\n\n", 1)[1])
    parser.add_argument("runs", nargs="+", metavar="RUN",
                        help="run folder, folder of run folders, or LABEL=PATH")
    parser.add_argument("--out", type=output_file, required=True, help="PNG file to write")
    parser.add_argument("--group-by", nargs="+", default=None, metavar="FIELD",
                        help="config fields that name a group (e.g. env objective); "
                             "'path' gives every run its own curve")
    parser.add_argument("--spread", choices=plotting.SPREADS, default="minmax",
                        help="band around the mean of each group (default minmax)")
    parser.add_argument("--smooth", type=int, default=1, metavar="N",
                        help="moving-average window in logged points (default 1: none)")
    parser.add_argument("--width", type=int, default=1600, help="image width in pixels")
    parser.add_argument("--height", type=int, default=800, help="image height in pixels")
    parser.add_argument("--dpi", type=int, default=100)
    parser.add_argument("--title", default=None)
    args = parser.parse_args(argv)
    for flag in ("smooth", "width", "height", "dpi"):
        if getattr(args, flag) < 1:
            parser.error(f"--{flag}: must be a positive integer, got {getattr(args, flag)}")
    suffix = os.path.splitext(args.out)[1].lstrip(".").lower()
    try:
        formats = plotting.image_formats()
    except ImportError:
        print("plot: matplotlib is not installed (pip install 'ppo-jax[plot]')", file=sys.stderr)
        return 2
    if suffix not in formats:
        parser.error(f"--out: {str(args.out)!r} has no image extension matplotlib writes; choose "
                     f"one of: {', '.join(sorted(formats))}")
    try:
        runs = plotting.load_runs(args.runs)
    except FileNotFoundError as error:
        print(f"plot: {error}", file=sys.stderr)
        return 2
    try:
        groups = plotting.group_runs(runs, args.group_by)
    except ValueError as error:
        print(f"plot: {error}", file=sys.stderr)
        return 2
    panels = plotting.plot_runs(groups, args.out, spread=args.spread, smoothing=args.smooth,
                                width=args.width, height=args.height, dpi=args.dpi,
                                title=args.title)
    for label, members in groups.items():
        print(f"{label}: {len(members)} run(s)")
    print(f"wrote {args.out} ({args.width}x{args.height}, {len(panels)} panels)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
