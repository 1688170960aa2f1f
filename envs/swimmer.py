"""Three-link swimmer in a viscous medium, on MuJoCo MJX (Gym's Swimmer task).

Brax 0.14.2 ships a ``swimmer`` env, but it runs only on the ``generalized``
backend, whose fluid code (``brax/fluid.py``) calls ``jnp.clip(..., a_min=...)``
and so fails on current JAX. This env uses the project's own model
(``swimmer.xml`` next to this file) on the ``mjx`` backend, where MuJoCo's
inertia-box fluid model (``<option viscosity density>``) provides the drag.
"""

from __future__ import annotations

import pathlib
import warnings

import jax
import mujoco
from brax import base
from brax.envs.base import PipelineEnv, State
from brax.io import mjcf
from jax import numpy as jp

_XML_PATH = pathlib.Path(__file__).with_name("swimmer.xml")

# Backends that run this model. Brax's other pipelines model the fluid with
# brax/fluid.py, which is broken on current JAX.
SUPPORTED_BACKENDS = ("mjx",)


def load_system() -> base.System:
    """Loads the swimmer MJCF model as a Brax ``System`` (an MJX model)."""
    mj_model = mujoco.MjModel.from_xml_path(str(_XML_PATH))
    with warnings.catch_warnings():
        # Brax warns on every load that its System is unmaintained; MJX is.
        warnings.filterwarnings("ignore", message="Brax System", category=UserWarning)
        return mjcf.load_model(mj_model)


class Swimmer(PipelineEnv):
    """Planar three-link swimmer that is rewarded for swimming along +x.

    Model (``swimmer.xml``): three capsule links (length 1, radius 0.1,
    density 1000) in a chain; the front link carries a planar root (slide x,
    slide y, hinge z) at its front tip, and two hinges (range +-100 degrees)
    join the links, each driven by a motor with gear 150 and control range
    [-1, 1]. The medium has viscosity 0.1 and density 4000 (MuJoCo's default
    inertia-box fluid model), as in Gym's Swimmer. Timestep 0.01 with 4
    frames per env step, so ``dt`` is 0.04.

    Observation (8): ``qpos[2:]`` (root angle and the two joint angles) then
    ``qvel`` (root x/y velocity, root angular velocity, two joint velocities).
    The root x, y position is excluded by default.

    Action (2): motor controls in [-1, 1].

    Reward: ``forward_reward_weight * x_velocity - ctrl_cost_weight *
    sum(action**2)``, where ``x_velocity`` is the change of the front tip's
    x position over one env step divided by ``dt``.

    Reset: ``qpos`` and ``qvel`` are the initial values plus uniform noise in
    ``[-reset_noise_scale, reset_noise_scale]``. The episode never
    terminates (``done`` is always 0); time limits belong to a wrapper.
    """

    def __init__(
        self,
        forward_reward_weight: float = 1.0,
        ctrl_cost_weight: float = 1e-4,
        reset_noise_scale: float = 0.1,
        exclude_current_positions_from_observation: bool = True,
        backend: str = "mjx",
        **kwargs,
    ):
        if backend not in SUPPORTED_BACKENDS:
            raise ValueError(
                f"Swimmer supports only the {', '.join(map(repr, SUPPORTED_BACKENDS))} "
                f"backend, got {backend!r} (Brax's other pipelines use brax/fluid.py, "
                "which fails on current JAX)."
            )
        sys = load_system()
        kwargs["n_frames"] = kwargs.get("n_frames", 4)
        super().__init__(sys=sys, backend=backend, **kwargs)

        self._forward_reward_weight = forward_reward_weight
        self._ctrl_cost_weight = ctrl_cost_weight
        self._reset_noise_scale = reset_noise_scale
        self._exclude_current_positions_from_observation = (
            exclude_current_positions_from_observation
        )

    @property
    def action_range(self) -> tuple[float, float]:
        return (-1.0, 1.0)

    @property
    def default_episode_length(self) -> int:
        return 1000

    def reset(self, rng: jax.Array) -> State:
        """Starts near the straight pose at the origin, with uniform noise."""
        rng_q, rng_qd = jax.random.split(rng)
        scale = self._reset_noise_scale
        qpos = self.sys.init_q + jax.random.uniform(
            rng_q, (self.sys.q_size(),), minval=-scale, maxval=scale
        )
        qvel = jax.random.uniform(rng_qd, (self.sys.qd_size(),), minval=-scale, maxval=scale)
        pipeline_state = self.pipeline_init(qpos, qvel)

        obs = self._get_obs(pipeline_state)
        reward, done, zero = jp.zeros(3)
        metrics = {
            "x_position": pipeline_state.q[0],
            "y_position": pipeline_state.q[1],
            "x_velocity": zero,
            "y_velocity": zero,
            "reward_fwd": zero,
            "reward_ctrl": zero,
        }
        return State(pipeline_state, obs, reward, done, metrics)

    def step(self, state: State, action: jax.Array) -> State:
        """Advances the physics by ``n_frames`` timesteps under ``action``."""
        pipeline_state0 = state.pipeline_state
        assert pipeline_state0 is not None
        pipeline_state = self.pipeline_step(pipeline_state0, action)

        # The root joints sit at the front tip of the front link: q[:2] is its x, y.
        xy0 = pipeline_state0.q[:2]
        xy = pipeline_state.q[:2]
        velocity = (xy - xy0) / self.dt

        forward_reward = self._forward_reward_weight * velocity[0]
        ctrl_cost = self._ctrl_cost_weight * jp.sum(jp.square(action))
        reward = forward_reward - ctrl_cost

        obs = self._get_obs(pipeline_state)
        state.metrics.update(
            x_position=xy[0],
            y_position=xy[1],
            x_velocity=velocity[0],
            y_velocity=velocity[1],
            reward_fwd=forward_reward,
            reward_ctrl=-ctrl_cost,
        )
        return state.replace(pipeline_state=pipeline_state, obs=obs, reward=reward)

    def _get_obs(self, pipeline_state: base.State) -> jax.Array:
        """Joint angles (root x, y excluded by default) then joint velocities."""
        position = pipeline_state.q
        if self._exclude_current_positions_from_observation:
            position = position[2:]
        return jp.concatenate([position, pipeline_state.qd])
