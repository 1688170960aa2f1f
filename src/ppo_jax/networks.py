"""Actor and critic: separate flax.linen MLPs, as in the paper (no parameter sharing).

The policy maps an observation to a diagonal Gaussian `(mean, log_std)`. Its std is either a
learned state-independent vector (`std="fixed"`, the paper's) or a second output head,
`std = softplus(raw) + min_std` (`std="state"`, Brax's), whose head bias starts at the value
that gives `exp(init_log_std)` in every state. Weights use orthogonal initialisation (gain
sqrt(2) for hidden layers, 0.01 for the policy head, so the initial mean is near zero, and 1
for the value head) or, as Brax, lecun_uniform for every layer; biases start at zero.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "tanh": nn.tanh, "relu": nn.relu, "elu": nn.elu, "silu": nn.silu, "swish": nn.swish,
}


def householder_q(a: jax.Array) -> jax.Array:
    """The Q of `a = Q R` ([n, m], n >= m) with a non-negative diagonal of R, in plain jnp.

    Householder reflections in a `fori_loop`, one per column. The result is the same
    matrix as `jnp.linalg.qr(a)[0] * sign(diag(R))` (the QR factor with diag(R) >= 0 is
    unique for a full-rank `a`), without LAPACK: on the CPU, batched `jnp.linalg.qr` (what
    `vmap` makes of an orthogonal init over seeds) runs a LAPACK kernel that splits the
    batch over XLA's intra-op thread pool and blocks a pool thread until the pieces finish.
    With two such kernels at once on a 2-core machine (the policy's and the value net's
    layers), both pool threads wait on work queued behind them: the program deadlocks at 0%
    CPU (seen with gdb in `reproduce_paper.py --toy`, jax 0.10.2).
    """
    n, m = a.shape
    rows = jnp.arange(n)

    def reflect(k: jax.Array, carry: tuple[jax.Array, jax.Array]
                ) -> tuple[jax.Array, jax.Array]:
        q, r = carry
        x = jnp.where(rows >= k, jax.lax.dynamic_index_in_dim(r, k, 1, keepdims=False), 0.0)
        x_k = x[k]
        alpha = -jnp.where(x_k >= 0, 1.0, -1.0) * jnp.linalg.norm(x)
        v = x - alpha * (rows == k)
        norm = jnp.linalg.norm(v)
        v = jnp.where(norm > 0, v / jnp.where(norm > 0, norm, 1.0), 0.0)
        return q - 2.0 * jnp.outer(q @ v, v), r - 2.0 * jnp.outer(v, v @ r)

    q, r = jax.lax.fori_loop(0, m, reflect, (jnp.eye(n, dtype=a.dtype), a))
    return q[:, :m] * jnp.where(jnp.diagonal(r) < 0, -1.0, 1.0).astype(a.dtype)


def orthogonal(scale: float = 1.0) -> Callable[..., jax.Array]:
    """Orthogonal initialisation (Saxe et al.), the same draw as `nn.initializers.orthogonal`
    for the same key, computed with `householder_q` instead of LAPACK."""

    def init(key: jax.Array, shape: Sequence[int], dtype: Any = jnp.float32) -> jax.Array:
        n_cols = shape[-1]
        n_rows = math.prod(shape) // n_cols
        transpose = n_rows < n_cols
        a = jax.random.normal(key, (n_cols, n_rows) if transpose else (n_rows, n_cols), dtype)
        q = householder_q(a)
        return scale * jnp.reshape(q.T if transpose else q, shape)

    return init


def _kernel_init(name: str, scale: float) -> Callable[..., jax.Array]:
    """orthogonal(scale), or lecun_uniform (which ignores `scale`)."""
    if name == "lecun_uniform":
        return nn.initializers.lecun_uniform()
    return orthogonal(scale)


class MLP(nn.Module):
    """Dense layers with an activation between them and a linear output layer.

    `out_bias`, when given, is the initial bias of the output layer (one value per output).
    `dtype` is the hidden layers' compute dtype ("float32" or "bfloat16": their inputs,
    products and activations; the parameters stay float32); the output layer computes in
    float32 whatever it is, so the outputs are float32.
    """

    hidden: Sequence[int]
    out_dim: int
    activation: str = "tanh"
    out_scale: float = 1.0
    kernel_init: str = "orthogonal"
    out_bias: tuple[float, ...] | None = None
    precision: str = "default"
    dtype: str = "float32"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        act = ACTIVATIONS[self.activation]
        precision = None if self.precision == "default" else self.precision
        dtype = jnp.dtype(self.dtype)
        for size in self.hidden:
            x = act(nn.Dense(size, kernel_init=_kernel_init(self.kernel_init, math.sqrt(2.0)),
                             precision=precision, dtype=dtype)(x))
        bias_init = (nn.initializers.zeros_init() if self.out_bias is None
                     else nn.initializers.constant(jnp.asarray(self.out_bias)))
        return nn.Dense(self.out_dim, kernel_init=_kernel_init(self.kernel_init, self.out_scale),
                        bias_init=bias_init, precision=precision, dtype=jnp.float32)(x)


def softplus_inverse(y: float) -> float:
    """x with softplus(x) = y > 0: log(expm1(y))."""
    return math.log(math.expm1(y))


class GaussianPolicy(nn.Module):
    """obs [..., obs_dim] -> (mean [..., action_dim], log_std).

    `log_std` is `[action_dim]` for `std="fixed"` and `[..., action_dim]` for `std="state"`.
    """

    action_dim: int
    hidden: Sequence[int] = (64, 64)
    activation: str = "tanh"
    init_log_std: float = 0.0
    std: str = "fixed"
    min_std: float = 0.001
    kernel_init: str = "orthogonal"
    precision: str = "default"
    dtype: str = "float32"

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        if self.std == "fixed":
            mean = MLP(self.hidden, self.action_dim, self.activation, 0.01,
                       self.kernel_init, precision=self.precision, dtype=self.dtype)(obs)
            log_std = self.param("log_std", nn.initializers.constant(self.init_log_std),
                                 (self.action_dim,))
            return mean, log_std
        raw_start = softplus_inverse(math.exp(self.init_log_std) - self.min_std)
        out_bias = (0.0,) * self.action_dim + (raw_start,) * self.action_dim
        out = MLP(self.hidden, 2 * self.action_dim, self.activation, 0.01, self.kernel_init,
                  out_bias, self.precision, self.dtype)(obs)
        mean, raw_std = jnp.split(out, 2, axis=-1)
        return mean, jnp.log(jax.nn.softplus(raw_std) + self.min_std)


class ValueNetwork(nn.Module):
    """obs [..., obs_dim] -> V(s) [...]."""

    hidden: Sequence[int] = (64, 64)
    activation: str = "tanh"
    kernel_init: str = "orthogonal"
    precision: str = "default"
    dtype: str = "float32"

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        return MLP(self.hidden, 1, self.activation, 1.0, self.kernel_init,
                   precision=self.precision, dtype=self.dtype)(obs)[..., 0]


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


def network_precision(field: str, precision: str) -> str:
    """The precision the networks' products get for a config's `field` on JAX's default
    backend.

    On the CPU this is always "default" (float32 products): XLA's CPU backend ignores these
    algorithms for some shapes and refuses them for others (a product with one row, as in a
    single env's step). Elsewhere the backend must be able to run the algorithm; a
    ValueError names the field where it cannot, before a training program is traced with it.
    """
    platform = jax.default_backend()
    if precision == "default" or platform == "cpu":
        return "default"
    refusal = _refusal(precision, platform)
    if refusal:
        raise ValueError(f"{field}: {precision!r} is not supported on this backend "
                         f"({platform}): {refusal}")
    return precision


def network_dtype(dtype: str) -> str:
    """The hidden layers' compute dtype a config's `policy_dtype`/`value_dtype` gives on JAX's
    default backend: "auto" is "bfloat16" on an accelerator and "float32" on the CPU, whose
    XLA backend converts around each bfloat16 product and so runs it slower than float32;
    "float32" and "bfloat16" are themselves everywhere."""
    if dtype != "auto":
        return dtype
    return "float32" if jax.default_backend() == "cpu" else "bfloat16"


@functools.cache
def _refusal(precision: str, platform: str) -> str | None:
    """The first line of the backend's error for a small product at `precision`, or None
    (a compile per precision and platform, once per process)."""
    x = jax.ShapeDtypeStruct((2, 2), jnp.float32)
    try:
        jax.jit(lambda a: jnp.dot(a, a, precision=precision)).lower(x).compile()
    except Exception as err:  # noqa: BLE001 - the backend's refusal, reworded
        return str(err).splitlines()[0] if str(err) else type(err).__name__
    return None


def make_networks(config: Any, action_dim: int) -> Networks:
    """Builds the policy and value modules a `PPOConfig` describes."""
    return Networks(
        policy=GaussianPolicy(action_dim, tuple(config.policy_hidden), config.activation,
                              config.init_log_std, config.policy_std, config.min_std,
                              config.kernel_init,
                              network_precision("policy_precision", config.policy_precision),
                              network_dtype(config.policy_dtype)),
        value=ValueNetwork(tuple(config.value_hidden), config.activation, config.kernel_init,
                           network_precision("value_precision", config.value_precision),
                           network_dtype(config.value_dtype)),
    )
