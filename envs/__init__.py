"""The project's own environments, shipped as ``ppo_jax.envs``.

Every environment implements Brax's ``Env`` interface for a single, unbatched
environment, plus ``action_range`` (the valid action bounds, shared by every
action dimension) and ``default_episode_length``. None of them applies a time
limit or resets itself: ``done`` marks real terminations only.
"""

from collections.abc import Callable

from brax.envs.base import Env

from .cartpole import CartPole
from .pendulum import Pendulum
from .point_reach import PointReach
from .probes import ProbeBandit, ProbeTarget, ProbeValue


def _swimmer(**kwargs) -> Env:
    # Imported on demand: the MJX model costs a second to load and is not needed by the rest.
    from .swimmer import Swimmer

    return Swimmer(**kwargs)


# Pure-JAX tasks: no physics engine, no backend; cheap on a CPU.
PURE_JAX_ENVS: dict[str, Callable[..., Env]] = {
    "pendulum": Pendulum,
    "cartpole": CartPole,
    "point_reach": PointReach,
    "probe_bandit": ProbeBandit,
    "probe_target": ProbeTarget,
    "probe_value": ProbeValue,
}
# Every env of ours; the MJX ones take a `backend` argument.
ENVS: dict[str, Callable[..., Env]] = {**PURE_JAX_ENVS, "swimmer": _swimmer}


def make(name: str, **kwargs) -> Env:
    """Builds one of the project's environments.

    Args:
      name: a key of ``ENVS``.
      **kwargs: passed to the environment's constructor.

    Returns:
      The environment, unbatched.

    Raises:
      ValueError: if ``name`` is not registered.
    """
    if name not in ENVS:
        raise ValueError(f"unknown environment {name!r}; choose one of: {', '.join(sorted(ENVS))}")
    return ENVS[name](**kwargs)


__all__ = [
    "ENVS",
    "PURE_JAX_ENVS",
    "CartPole",
    "Pendulum",
    "PointReach",
    "ProbeBandit",
    "ProbeTarget",
    "ProbeValue",
    "make",
]
