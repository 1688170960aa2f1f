"""Actor and critic: separate flax.linen MLPs, as in the paper (no parameter sharing).

The policy maps an observation to the mean of a diagonal Gaussian; its log std is a learned,
state-independent vector. Weights use orthogonal initialisation: gain sqrt(2) for hidden
layers, 0.01 for the policy head (so the initial mean is near zero) and 1 for the value head.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "tanh": nn.tanh, "relu": nn.relu, "elu": nn.elu, "silu": nn.silu, "swish": nn.swish,
}


class MLP(nn.Module):
    """Dense layers with an activation between them and a linear output layer."""

    hidden: Sequence[int]
    out_dim: int
    activation: str = "tanh"
    out_scale: float = 1.0

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        act = ACTIVATIONS[self.activation]
        for size in self.hidden:
            x = act(nn.Dense(size, kernel_init=nn.initializers.orthogonal(jnp.sqrt(2.0)))(x))
        return nn.Dense(self.out_dim, kernel_init=nn.initializers.orthogonal(self.out_scale))(x)


class GaussianPolicy(nn.Module):
    """obs [..., obs_dim] -> (mean [..., action_dim], log_std [action_dim])."""

    action_dim: int
    hidden: Sequence[int] = (64, 64)
    activation: str = "tanh"
    init_log_std: float = 0.0

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        mean = MLP(self.hidden, self.action_dim, self.activation, out_scale=0.01)(obs)
        log_std = self.param("log_std", nn.initializers.constant(self.init_log_std),
                             (self.action_dim,))
        return mean, log_std


class ValueNetwork(nn.Module):
    """obs [..., obs_dim] -> V(s) [...]."""

    hidden: Sequence[int] = (64, 64)
    activation: str = "tanh"

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        return MLP(self.hidden, 1, self.activation, out_scale=1.0)(obs)[..., 0]


class Params(NamedTuple):
    """The learnable parameters: policy and value networks."""

    policy: Any
    value: Any


class Networks(NamedTuple):
    """The two modules of a run (static; hold no parameters)."""

    policy: GaussianPolicy
    value: ValueNetwork

    def init(self, key: jax.Array, obs_dim: int) -> Params:
        policy_key, value_key = jax.random.split(key)
        dummy = jnp.zeros((1, obs_dim), jnp.float32)
        return Params(self.policy.init(policy_key, dummy), self.value.init(value_key, dummy))


def make_networks(config: Any, action_dim: int) -> Networks:
    """Builds the policy and value modules a `PPOConfig` describes."""
    return Networks(
        policy=GaussianPolicy(action_dim, tuple(config.policy_hidden), config.activation,
                              config.init_log_std),
        value=ValueNetwork(tuple(config.value_hidden), config.activation),
    )
