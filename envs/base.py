"""The shared shell of our pure-JAX environments: sizes and bounds as class attributes."""

from brax.envs.base import Env


class PureJaxEnv(Env):
    """A Brax-interface env with no physics engine.

    Subclasses set `obs_dim`, `act_dim`, `action_bounds` and `default_episode_length`, and
    implement `reset` and `step` for one unbatched environment.
    """

    obs_dim: int
    act_dim: int = 1
    action_bounds: tuple[float, float] = (-1.0, 1.0)
    default_episode_length: int

    @property
    def observation_size(self) -> int:
        return self.obs_dim

    @property
    def action_size(self) -> int:
        return self.act_dim

    @property
    def action_range(self) -> tuple[float, float]:
        return self.action_bounds

    @property
    def backend(self) -> str:
        return "jax"
