#!/usr/bin/env python3
"""Roll out a trained policy for one episode and write an HTML viewer (and a video).

    python scripts/render.py runs/pendulum --out pendulum.html
    python scripts/render.py runs/ant --out ant.html --video ant.mp4

Brax and MJX tasks get Brax's three.js viewer (it loads three.js from a CDN when opened);
our classic-control tasks (pendulum, cartpole, point_reach) a self-contained matplotlib
animation. For MJCF tasks a video is drawn with MuJoCo's renderer where an OpenGL backend
works (MUJOCO_GL=egl, then osmesa): MP4 if ffmpeg is installed, else GIF. Every page embeds
the trajectory as JSON (script id "ppo-jax-trajectory").
"""

from __future__ import annotations

import argparse
import os
import sys

import jax

from ppo_jax import environments, render, runner
from ppo_jax.checkpoint import CheckpointError
from ppo_jax.logging import output_file
from ppo_jax.policy import load_policy


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog=__doc__.split("\n\n", 1)[1])
    parser.add_argument("run", metavar="OUT", help="run folder")
    parser.add_argument("--out", type=output_file, required=True, help="HTML file to write")
    parser.add_argument("--episode-length", type=int, default=None,
                        help="steps at most; default the run's time limit")
    parser.add_argument("--video", type=output_file, default=None, metavar="FILE",
                        help="video path (.mp4 or .gif) for MJCF tasks; default next to "
                             "--out, .mp4 if ffmpeg is installed else .gif")
    parser.add_argument("--no-video", action="store_true", help="HTML only")
    parser.add_argument("--stochastic", action="store_true",
                        help="sample actions instead of taking the Gaussian's mean")
    parser.add_argument("--seed", type=int, default=0, help="start state (and sampling)")
    parser.add_argument("--fps", type=int, default=None,
                        help="playback frames per second; default real time")
    args = parser.parse_args(argv)
    try:
        config = runner.load_config(args.run)
        policy = load_policy(args.run, deterministic=not args.stochastic)
    except (runner.RunError, CheckpointError) as error:
        print(f"render: {error}", file=sys.stderr)
        return 2
    env = environments.make_base_env_from_config(config)
    trajectory = render.rollout(config, policy, jax.random.PRNGKey(args.seed),
                                episode_length=args.episode_length,
                                deterministic=not args.stochastic, env=env)
    mjcf = render.is_mjcf_env(env)
    if mjcf:
        page = render.brax_html(env, trajectory)
    else:
        fps = args.fps or round(1.0 / float(getattr(env, "dt", 0.05)))
        page = render.classic_html(trajectory, fps=fps)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w", encoding="utf-8") as f:
        f.write(page)
    print(f"wrote {args.out}: {config.env}, {trajectory.steps} steps, return "
          f"{trajectory.episode_return:.2f}" + (" (terminated)" if trajectory.terminated else ""))
    if args.no_video:
        return 0
    if not mjcf:
        if args.video:
            print(f"video: {config.env} has no MJCF model, so MuJoCo's renderer does not "
                  "apply: wrote HTML only")
        return 0
    backend, failures = render.opengl_backend()
    if backend is None:
        tried = ", ".join(failures)
        print(f"no OpenGL renderer available (tried {tried}): wrote HTML only")
        for name, reason in failures.items():
            print(f"  {name}: {reason}")
        return 0
    video = args.video or os.path.splitext(args.out)[0] + ".mp4"
    try:
        written = render.write_video(env, trajectory, video, backend=backend, fps=args.fps)
    except RuntimeError as error:
        print(f"{error}: wrote HTML only")
        return 0
    print(f"wrote {written} (MuJoCo renderer, MUJOCO_GL={backend})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
