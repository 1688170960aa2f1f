"""Watch a policy: roll out one episode and write an HTML viewer, and a video where possible.

- Brax and MJX tasks (anything with an MJCF model): Brax's own three.js viewer,
  `brax.io.html.render(sys, states)`. The page loads three.js from a CDN when opened.
- Our classic-control tasks (pendulum, cartpole, point_reach): a matplotlib animation
  (`FuncAnimation.to_jshtml`, frames embedded, no network needed). Other pure-JAX tasks get
  plots of observation, action and reward over time.
- MJCF tasks, where an OpenGL backend works: an MP4 (when `ffmpeg` is on the PATH) or GIF
  through `mujoco.Renderer`. MuJoCo picks its GL backend from `MUJOCO_GL` when it is
  imported, so each backend (egl, then osmesa) is probed in a subprocess and the frames are
  drawn in another; when none works the caller is told so in one line.

Every HTML page also carries the trajectory as JSON in
`<script type="application/json" id="ppo-jax-trajectory">`: frames, observations, actions,
rewards, and the physical state (`qpos` for MJCF tasks, the env's own state otherwise).
"""

from __future__ import annotations

import base64
import dataclasses
import html as html_lib
import io
import json
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env

from ppo_jax import environments
from ppo_jax.config import PPOConfig
from ppo_jax.evaluate import episode_length_of

GL_BACKENDS = ("egl", "osmesa")
TRAJECTORY_ID = "ppo-jax-trajectory"
_GL_PROBE = ("import mujoco\n"
             "m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size=\"1\"/>"
             "</worldbody></mujoco>')\n"
             "r = mujoco.Renderer(m, 16, 16)\n"
             "r.update_scene(mujoco.MjData(m))\n"
             "r.render()\n"
             "r.close()\n")


@dataclasses.dataclass
class Trajectory:
    """One episode on the host; `T` env steps, `T + 1` frames (the start state first)."""

    env: str
    obs: np.ndarray                  # [T + 1, obs_dim]
    actions: np.ndarray              # [T, action_dim]
    rewards: np.ndarray              # [T]
    terminated: bool                 # ended by the task (not by the time limit)
    states: Any = None               # pure-JAX envs: the pipeline state pytree, [T + 1, ...]
    qpos: np.ndarray | None = None   # MJCF envs: [T + 1, nq]
    qvel: np.ndarray | None = None   # MJCF envs: [T + 1, nv]
    xpos: np.ndarray | None = None   # MJCF envs: body positions [T + 1, nbody - 1, 3]
    xrot: np.ndarray | None = None   # MJCF envs: body quaternions [T + 1, nbody - 1, 4]

    @property
    def steps(self) -> int:
        return len(self.rewards)

    @property
    def episode_return(self) -> float:
        return float(np.sum(self.rewards))


def is_mjcf_env(env: Env) -> bool:
    """Whether the env is a Brax pipeline env with an MJCF model."""
    return getattr(getattr(env, "sys", None), "mj_model", None) is not None


def rollout(config: PPOConfig, policy: Callable[..., jax.Array], key: jax.Array, *,
            episode_length: int | None = None, deterministic: bool = True,
            env: Env | None = None) -> Trajectory:
    """One episode of `policy` in the raw env (no auto-reset), cut where it terminates.

    Args:
      config: the run's config.
      policy: `policy(obs)` (deterministic) or `policy(obs, key)`, as `load_policy` gives.
      key: PRNG key for the start state and action sampling.
      episode_length: steps at most; default the run's time limit.
      deterministic: how `policy` is called.
      env: the raw env, if already built (`environments.make_base_env`).
    """
    env = env or environments.make_base_env_from_config(config)
    length = episode_length or episode_length_of(config, env)
    mjcf = is_mjcf_env(env)

    def record(state):
        ps = state.pipeline_state
        physics = (ps.q, ps.qd, ps.x.pos, ps.x.rot) if mjcf else ps
        return state.obs, physics

    def run(key):
        reset_key, act_key = jax.random.split(key)
        start = env.reset(reset_key)

        def one_step(carry, step_key):
            state, alive = carry
            action = policy(state.obs) if deterministic else policy(state.obs, step_key)
            state = env.step(state, action)
            out = (record(state), action, state.reward, state.done, alive)
            return (state, alive & (state.done == 0)), out

        _, steps = jax.lax.scan(one_step, (start, jnp.array(True)),
                                jax.random.split(act_key, length))
        return record(start), steps

    first, ((obs, physics), actions, rewards, dones, alive) = jax.device_get(
        jax.jit(run)(key))
    steps = int(np.sum(alive))
    terminated = bool(steps and dones[steps - 1] > 0)

    def frames(start, rest):
        return np.concatenate([np.asarray(start)[None], np.asarray(rest)[:steps]])

    trajectory = Trajectory(config.env, frames(first[0], obs), np.asarray(actions)[:steps],
                            np.asarray(rewards)[:steps], terminated)
    if mjcf:
        trajectory.qpos, trajectory.qvel, trajectory.xpos, trajectory.xrot = (
            frames(a, b) for a, b in zip(first[1], physics, strict=True))
    else:
        trajectory.states = jax.tree.map(frames, first[1], physics)
    return trajectory


def trajectory_json(trajectory: Trajectory, digits: int = 5) -> dict[str, Any]:
    """The trajectory as JSON-ready lists (floats rounded to `digits` decimals)."""

    def rounded(x):
        return np.round(np.asarray(x, np.float64), digits).tolist()

    data: dict[str, Any] = {
        "env": trajectory.env, "frames": trajectory.steps + 1, "steps": trajectory.steps,
        "return": trajectory.episode_return, "terminated": trajectory.terminated,
        "obs": rounded(trajectory.obs), "actions": rounded(trajectory.actions),
        "rewards": rounded(trajectory.rewards)}
    if trajectory.qpos is not None:
        data["qpos"] = rounded(trajectory.qpos)
    if trajectory.states is not None:
        state = trajectory.states
        if hasattr(state, "_asdict"):
            data["state"] = {k: rounded(v) for k, v in state._asdict().items()}
        else:
            data["state"] = rounded(state)
    return data


def _embed(page: str, trajectory: Trajectory) -> str:
    payload = json.dumps(trajectory_json(trajectory)).replace("</", "<\\/")
    tag = f'<script type="application/json" id="{TRAJECTORY_ID}">{payload}</script>\n'
    index = page.rfind("</body>")
    return page[:index] + tag + page[index:] if index >= 0 else page + tag


def brax_html(env: Env, trajectory: Trajectory, height: int = 480) -> str:
    """Brax's viewer for an MJCF task, with the trajectory JSON embedded."""
    from brax import base
    from brax.io import html

    states = [base.State(q=q, qd=qd, x=base.Transform(pos=pos, rot=rot), xd=None,
                         contact=None)
              for q, qd, pos, rot in zip(trajectory.qpos, trajectory.qvel, trajectory.xpos,
                                         trajectory.xrot, strict=True)]
    return _embed(html.render(env.sys, states, height=height, colab=False), trajectory)


def _draw_pendulum(ax, trajectory: Trajectory):
    theta = trajectory.states[:, 0]
    ax.set_xlim(-1.3, 1.3)
    ax.set_ylim(-1.3, 1.3)
    (rod,) = ax.plot([], [], "-", color="tab:red", linewidth=6, solid_capstyle="round")
    ax.plot([0], [0], "ko", markersize=5, zorder=3)
    # theta is measured from upright and not wrapped; show it in [-pi, pi) as Gym does.
    wrapped = np.mod(theta + np.pi, 2 * np.pi) - np.pi

    def update(i):
        rod.set_data([0.0, np.sin(theta[i])], [0.0, np.cos(theta[i])])
        return (f"angle from upright {wrapped[i]:+.2f} rad", rod)

    return update


def _draw_cartpole(ax, trajectory: Trajectory):
    x, theta = trajectory.states[:, 0], trajectory.states[:, 2]
    ax.set_xlim(-2.6, 2.6)
    ax.set_ylim(-0.6, 1.4)
    ax.axhline(0.0, color="0.6", linewidth=1)
    for limit in (-2.4, 2.4):
        ax.axvline(limit, color="0.8", linestyle="--", linewidth=1)
    import matplotlib.patches as patches

    cart = patches.Rectangle((0, -0.1), 0.4, 0.2, color="0.3")
    ax.add_patch(cart)
    (pole,) = ax.plot([], [], "-", color="tab:orange", linewidth=4)

    def update(i):
        cart.set_x(x[i] - 0.2)
        pole.set_data([x[i], x[i] + np.sin(theta[i])], [0.0, np.cos(theta[i])])
        return (f"x {x[i]:+.2f}  theta {theta[i]:+.3f} rad", cart, pole)

    return update


def _draw_point_reach(ax, trajectory: Trajectory):
    position, goal = np.asarray(trajectory.states.position), np.asarray(trajectory.states.goal)
    ax.set_xlim(-1.6, 1.6)
    ax.set_ylim(-1.6, 1.6)
    ax.plot(goal[0, 0], goal[0, 1], "*", color="tab:green", markersize=14)
    (trail,) = ax.plot([], [], "-", color="tab:blue", alpha=0.4)
    (point,) = ax.plot([], [], "o", color="tab:blue", markersize=8)

    def update(i):
        trail.set_data(position[: i + 1, 0], position[: i + 1, 1])
        point.set_data([position[i, 0]], [position[i, 1]])
        distance = np.linalg.norm(goal[i] - position[i])
        return (f"distance to goal {distance:.3f}", trail, point)

    return update


DRAWERS = {"pendulum": _draw_pendulum, "cartpole": _draw_cartpole,
           "point_reach": _draw_point_reach}


def classic_html(trajectory: Trajectory, *, fps: int = 20, max_frames: int = 250,
                 size_px: int = 360) -> str:
    """A self-contained HTML page: the animation (or time plots) and the trajectory JSON."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import animation

    base, _ = environments.parse_env_name(trajectory.env)
    summary = (f"{html_lib.escape(trajectory.env)}: {trajectory.steps} steps, return "
               f"{trajectory.episode_return:.2f}"
               + (", terminated" if trajectory.terminated else ""))
    dpi = 72
    if base in DRAWERS:
        fig, ax = plt.subplots(figsize=(size_px / dpi, size_px / dpi), dpi=dpi)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        update = DRAWERS[base](ax, trajectory)
        label = ax.text(0.02, 0.97, "", transform=ax.transAxes, va="top", fontsize=8)
        rewards = np.concatenate([[0.0], trajectory.rewards])
        cumulative = np.cumsum(rewards)
        stride = max(1, -(-(trajectory.steps + 1) // max_frames))
        frame_ids = list(range(0, trajectory.steps + 1, stride))

        def draw(i):
            text, *artists = update(i)
            label.set_text(f"step {i}  {text}\nreturn so far {cumulative[i]:.1f}")
            return [*artists, label]

        matplotlib.rcParams["animation.embed_limit"] = 200.0  # MB
        anim = animation.FuncAnimation(fig, draw, frames=frame_ids, blit=False,
                                       interval=1000 * stride / fps)
        body = anim.to_jshtml(fps=max(1, fps // stride), default_mode="once")
        plt.close(fig)
    else:
        fig, axes = plt.subplots(3, 1, figsize=(8, 6), dpi=dpi, sharex=True)
        for ax, values, name in ((axes[0], trajectory.obs, "observation"),
                                 (axes[1], trajectory.actions, "action"),
                                 (axes[2], trajectory.rewards, "reward")):
            ax.plot(np.asarray(values))
            ax.set_ylabel(name)
        axes[-1].set_xlabel("step")
        buffer = io.BytesIO()
        fig.savefig(buffer, format="png")
        plt.close(fig)
        encoded = base64.b64encode(buffer.getvalue()).decode("ascii")
        body = (f"<p>No drawing for {html_lib.escape(base)}: observation, action and reward "
                f"over the episode.</p><img src=\"data:image/png;base64,{encoded}\">")
    page = (f"<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>{summary}</title>"
            f"</head>\n<body>\n<h3>{summary}</h3>\n{body}\n</body></html>\n")
    return _embed(page, trajectory)


def opengl_backend(candidates: tuple[str, ...] = GL_BACKENDS, timeout: float = 60.0
                   ) -> tuple[str | None, dict[str, str]]:
    """The first `MUJOCO_GL` backend that renders, probed in subprocesses.

    A backend already named in the environment's `MUJOCO_GL` is tried first.

    Returns:
      `(backend or None, {backend: why it failed})`.
    """
    preset = os.environ.get("MUJOCO_GL")
    order = ([preset] if preset and preset not in candidates else []) + list(candidates)
    failures: dict[str, str] = {}
    for backend in order:
        try:
            result = subprocess.run([sys.executable, "-c", _GL_PROBE], capture_output=True,
                                    text=True, timeout=timeout,
                                    env={**os.environ, "MUJOCO_GL": backend})
        except subprocess.TimeoutExpired:
            failures[backend] = f"timed out after {timeout:.0f}s"
            continue
        if result.returncode == 0:
            return backend, failures
        lines = [line for line in result.stderr.strip().splitlines() if line.strip()]
        failures[backend] = lines[-1] if lines else f"exit status {result.returncode}"
    return None, failures


def write_video(env: Env, trajectory: Trajectory, path: str | os.PathLike, *, backend: str,
                fps: int | None = None, width: int = 480, height: int = 360) -> str:
    """Draws the trajectory with `mujoco.Renderer` under `MUJOCO_GL=backend`.

    Writes MP4 when `path` ends in .mp4 and `ffmpeg` is on the PATH, else GIF (the path's
    suffix changed to .gif). Returns the path written.

    Raises:
      RuntimeError: the drawing subprocess failed (its last error line).
    """
    import mujoco

    path = os.fspath(path)
    if path.endswith(".mp4") and shutil.which("ffmpeg") is None:
        path = os.path.splitext(path)[0] + ".gif"
    fps = fps or max(1, round(1.0 / float(env.dt)))
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        model_path, data_path = os.path.join(tmp, "model.mjb"), os.path.join(tmp, "traj.npz")
        model = env.sys.mj_model
        mujoco.mj_saveModel(model, model_path, None)
        np.savez(data_path, qpos=trajectory.qpos, qvel=trajectory.qvel)
        result = subprocess.run(
            [sys.executable, "-m", "ppo_jax.render", "--video-worker", model_path, data_path,
             path, str(fps), str(width), str(height)],
            capture_output=True, text=True, env={**os.environ, "MUJOCO_GL": backend})
    if result.returncode != 0:
        lines = [line for line in result.stderr.strip().splitlines() if line.strip()]
        raise RuntimeError(f"video ({backend}): {lines[-1] if lines else 'failed'}")
    return path


def _video_worker(model_path: str, data_path: str, path: str, fps: str, width: str,
                  height: str) -> None:
    """Runs in a subprocess whose `MUJOCO_GL` is set: draws every frame and encodes them."""
    import mujoco

    model = mujoco.MjModel.from_binary_path(model_path)
    data = mujoco.MjData(model)
    trajectory = np.load(data_path)
    renderer = mujoco.Renderer(model, int(height), int(width))
    if model.ncam:  # the model's own (tracking) camera, as Gym's and Brax's models define
        camera: mujoco.MjvCamera | int = 0
    else:  # else follow the first body from the side
        camera = mujoco.MjvCamera()
        camera.type = mujoco.mjtCamera.mjCAMERA_TRACKING
        camera.trackbodyid = 1 if model.nbody > 1 else 0
        camera.distance = 2.0 * float(model.stat.extent)
        camera.elevation = -20.0
        camera.azimuth = 90.0
    frames = []
    for qpos, qvel in zip(trajectory["qpos"], trajectory["qvel"], strict=True):
        data.qpos[:], data.qvel[:] = qpos, qvel
        mujoco.mj_forward(model, data)
        renderer.update_scene(data, camera)
        frames.append(renderer.render().copy())
    renderer.close()  # now, not at interpreter exit, when EGL teardown fails noisily
    if path.endswith(".mp4"):
        command = ["ffmpeg", "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24",
                   "-s", f"{width}x{height}", "-r", fps, "-i", "-", "-pix_fmt", "yuv420p",
                   "-vcodec", "libx264", path]
        subprocess.run(command, input=b"".join(f.tobytes() for f in frames), check=True)
        return
    from PIL import Image

    images = [Image.fromarray(frame) for frame in frames]
    images[0].save(path, save_all=True, append_images=images[1:], loop=0,
                   duration=max(20, round(1000 / int(fps))))


if __name__ == "__main__" and sys.argv[1:2] == ["--video-worker"]:
    _video_worker(*sys.argv[2:8])
