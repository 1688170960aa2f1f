"""The surrogate objectives of the paper, the value loss, and the combined PPO loss.

Every function returns a quantity to MINIMISE: the negative of the paper's objective.
One function serves all objectives, switched by the static `objective` string.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from ppo_jax import distributions
from ppo_jax.config import OBJECTIVES
from ppo_jax.gae import gae


def policy_loss(log_prob: jax.Array, old_log_prob: jax.Array, advantages: jax.Array, *,
                objective: str, clip_eps: float | jax.Array = 0.2,
                kl: jax.Array | None = None, beta: float | jax.Array = 1.0) -> jax.Array:
    """The surrogate loss of `objective`, averaged over all elements.

    Args:
      log_prob: `[...]` log pi(a|s) under the policy being optimised.
      old_log_prob: `[...]` log pi_old(a|s) under the policy that collected the data.
      advantages: `[...]` advantage estimates A.
      objective: "pg" (-mean(log_prob * A)), "cpi" (-mean(r A)), "clip"
        (-mean(min(r A, clip(r, 1-eps, 1+eps) A))), "kl" (-mean(r A - beta KL)) or
        "clip_kl" (-mean(min(r A, clip(r, 1-eps, 1+eps) A) - beta KL)), where
        r = exp(log_prob - old_log_prob). "clip_kl" is the general form of the last three:
        clip_eps = inf gives no clipping and beta = 0 no penalty, so "cpi" is
        (inf, 0), "clip" is (eps, 0) and "kl" is (inf, beta). With both traced, one
        compiled program serves every surrogate of the paper's Table 1.
      clip_eps: epsilon of "clip" and "clip_kl"; may be `inf` (a traced value need not pass
        `PPOConfig`'s finite check).
      kl: `[...]` KL[pi_old(.|s), pi(.|s)] per sample; required by "kl" and "clip_kl".
      beta: KL penalty coefficient of "kl" and "clip_kl".

    Returns:
      A scalar loss.
    """
    if objective not in OBJECTIVES:
        raise ValueError(f"objective: unknown objective {objective!r}; choose one of: "
                         f"{', '.join(OBJECTIVES)}")
    # Broadcasting between per-sample arrays of different shapes gives a wrong loss silently.
    shapes = {"log_prob": jnp.shape(log_prob), "advantages": jnp.shape(advantages)}
    if objective != "pg":
        shapes["old_log_prob"] = jnp.shape(old_log_prob)
    if objective in ("kl", "clip_kl") and kl is not None:
        shapes["kl"] = jnp.shape(kl)
    if len(set(shapes.values())) > 1:
        raise ValueError("policy_loss: the per-sample arrays must have one shape, got "
                         + ", ".join(f"{name} {shape}" for name, shape in shapes.items()))
    if objective == "pg":
        return -jnp.mean(log_prob * advantages)
    ratio = jnp.exp(log_prob - old_log_prob)
    if objective == "cpi":
        return -jnp.mean(ratio * advantages)
    if objective in ("clip", "clip_kl"):
        clipped = jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps)
        surrogate = jnp.minimum(ratio * advantages, clipped * advantages)
    else:
        surrogate = ratio * advantages
    if objective == "clip":
        return -jnp.mean(surrogate)
    if kl is None:
        raise ValueError(f"objective {objective!r} needs the per-sample kl")
    return -jnp.mean(surrogate - beta * kl)


def adapt_kl_beta(beta: float | jax.Array, kl_mean: float | jax.Array,
                  kl_target: float | jax.Array) -> jax.Array:
    """The paper's adaptive KL coefficient rule, applied after each policy update.

    d < d_targ / 1.5 -> beta / 2; d > d_targ * 1.5 -> beta * 2; otherwise unchanged.
    """
    beta = jnp.asarray(beta, jnp.float32)
    beta = jnp.where(kl_mean < kl_target / 1.5, beta / 2.0, beta)
    return jnp.where(kl_mean > kl_target * 1.5, beta * 2.0, beta)


def value_loss(values: jax.Array, returns: jax.Array, old_values: jax.Array | None = None,
               clip_eps: float | jax.Array | None = None) -> jax.Array:
    """0.5 * mean squared error to the returns; clipped around `old_values` when given."""
    unclipped = (values - returns) ** 2
    if old_values is None or clip_eps is None:
        return 0.5 * jnp.mean(unclipped)
    clipped_values = old_values + jnp.clip(values - old_values, -clip_eps, clip_eps)
    return 0.5 * jnp.mean(jnp.maximum(unclipped, (clipped_values - returns) ** 2))


class Segments(NamedTuple):
    """What recomputing GAE needs besides the values: `[B, k, ...]`, B whole segments of k
    steps (segment-major), as `Minibatch.segments` carries them.

    With `recompute_bootstrap="every_step"`, `bootstrap_obs` holds the TRUE next
    observation of every step, `[B, k, obs_dim]`. With "cuts": within a segment the true
    next observation of a step is the observation of the next step unless the episode
    ended there (any batch of whole trajectories is so), so the loss needs the value net
    only at two more observations per segment, `[B, 2, obs_dim]`: the next observation of
    its last step and the final observation of its first truncated step before the last.
    An episode cut at a time limit of at least k - 1 steps is cut at most once strictly
    inside a segment; a second such cut in one segment (a time limit under k - 1 steps)
    bootstraps from `old_bootstrap_values`, the value the collecting params gave its final
    observation.
    """

    rewards: jax.Array               # [B, k]
    bootstrap_obs: jax.Array         # [B, 2 or k, obs_dim] normalised (see above)
    terminations: jax.Array          # [B, k]
    truncations: jax.Array           # [B, k]
    old_bootstrap_values: jax.Array  # [B, k] V_old(s'_t) of the collecting params


def bootstrap_observations(next_obs: jax.Array, truncations: jax.Array) -> jax.Array:
    """`Segments.bootstrap_obs` `[2, S, ...]` of time-major `[k, S, ...]` segments: the
    TRUE next observation of each segment's last step, and the final observation of its
    first truncated step before the last (the last step's again where it has none)."""
    k = truncations.shape[0]
    interior = truncations[:-1] > 0
    first = jnp.where(jnp.any(interior, axis=0), jnp.argmax(interior, axis=0), k - 1)
    cut = jnp.take_along_axis(next_obs, first.reshape((1, -1) + (1,) * (next_obs.ndim - 2)),
                              axis=0)[0]
    return jnp.stack([next_obs[-1], cut])


def segment_bootstrap_values(values: jax.Array, extra_values: jax.Array,
                             segments: Segments) -> jax.Array:
    """V(s'_t) `[B, k]` of every step of segment-major segments, from the values `[B, k]`
    of their observations and those `[B, 2]` of `segments.bootstrap_obs` (see `Segments`):
    the next step's value inside the segment (multiplied by zero where the step
    terminated), the last step's next observation's value at its end, the first cut's
    final observation's value there, and `old_bootstrap_values` at any later cut."""
    interior = jnp.asarray(segments.truncations).at[:, -1].set(0) > 0
    first = interior & (jnp.cumsum(interior, axis=1) == 1)
    following = jnp.concatenate([values[:, 1:], extra_values[:, :1]], axis=1)
    following = jnp.where(first, extra_values[:, 1:2], following)
    return jnp.where(interior & ~first, segments.old_bootstrap_values, following)


class Minibatch(NamedTuple):
    """What the loss needs of each sample; every field is `[B, ...]`.

    With `config.recompute_advantages` every field is `[B, k, ...]` (B whole segments of k
    steps) and `segments` is set; `advantages` and `returns` are then the ones of the params
    that collected the batch, replaced in the loss.
    """

    obs: jax.Array            # [B, obs_dim], already normalised
    raw_actions: jax.Array    # [B, action_dim], pre-squash / pre-clip sample
    log_probs: jax.Array      # [B] log pi_old
    old_means: jax.Array      # [B, action_dim] mean of pi_old
    old_log_stds: jax.Array   # [B, action_dim] log std of pi_old
    values: jax.Array         # [B] V_old(s)
    advantages: jax.Array     # [B]
    returns: jax.Array        # [B] value targets
    segments: Segments | None = None


def recompute_targets(values: jax.Array, bootstrap_values: jax.Array, segments: Segments,
                      hyper: Any, unroll: int = 1) -> tuple[jax.Array, jax.Array]:
    """GAE advantages and value targets of segment-major `[B, k]` samples, from the values
    of their observations and of their next observations; constants of the gradient."""
    inputs = (segments.rewards, values, bootstrap_values, segments.terminations,
              segments.truncations)
    advantages, returns = gae(*(jnp.swapaxes(x, 0, 1) for x in inputs), gamma=hyper.gamma,
                              lam=hyper.gae_lambda, unroll=unroll)
    return jax.lax.stop_gradient((jnp.swapaxes(advantages, 0, 1),
                                  jnp.swapaxes(returns, 0, 1)))


def ppo_loss(params: Any, minibatch: Minibatch, hyper: Any, beta: jax.Array, *,
             networks: Any, config: Any) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The total loss of one minibatch and its diagnostics.

    total = policy_loss + value_coef * value_loss - entropy_coef * entropy.

    Args:
      params: `networks.Params`.
      minibatch: a `Minibatch`.
      hyper: `config.Hyperparams` (traced coefficients).
      beta: the current KL coefficient.
      networks: `networks.Networks` (static).
      config: the `PPOConfig` (static switches).

    Returns:
      `(loss, metrics)` with scalar metrics.
    """
    mean, log_std = networks.policy.apply(params.policy, minibatch.obs)
    log_std = jnp.broadcast_to(log_std, mean.shape)
    log_prob = distributions.log_prob(minibatch.raw_actions, mean, log_std, config.squash)
    kl = distributions.kl(minibatch.old_means, minibatch.old_log_stds, mean, log_std)
    values = networks.value.apply(params.value, minibatch.obs)
    advantages, returns = minibatch.advantages, minibatch.returns
    if config.recompute_advantages:
        bootstrap_values = networks.value.apply(params.value, minibatch.segments.bootstrap_obs)
        if config.recompute_bootstrap == "cuts":
            bootstrap_values = segment_bootstrap_values(values, bootstrap_values,
                                                        minibatch.segments)
        advantages, returns = recompute_targets(values, bootstrap_values, minibatch.segments,
                                                hyper, config.gae_unroll)
    if config.normalize_advantages:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    pi_loss = policy_loss(log_prob, minibatch.log_probs, advantages,
                          objective=config.objective, clip_eps=hyper.clip_eps, kl=kl, beta=beta)

    v_loss = value_loss(values, returns,
                        minibatch.values if config.clip_value else None,
                        hyper.value_clip_eps if config.clip_value else None)
    entropy_sample = None
    if config.squash and config.entropy_estimate == "sample":
        # A sample of the current policy, reparameterised with the noise that drew the
        # stored action: no key needed, and the gradient flows through mean and std.
        noise = distributions.noise(minibatch.raw_actions, minibatch.old_means,
                                    minibatch.old_log_stds)
        entropy_sample = distributions.sample_from_noise(noise, mean, log_std)
    entropy = jnp.mean(distributions.entropy(log_std, entropy_sample))
    total = pi_loss + hyper.value_coef * v_loss - hyper.entropy_coef * entropy

    log_ratio = log_prob - minibatch.log_probs
    ratio = jnp.exp(log_ratio)
    metrics = {
        "total_loss": total,
        "policy_loss": pi_loss,
        "value_loss": v_loss,
        "entropy": entropy,
        "approx_kl": jnp.mean((ratio - 1.0) - log_ratio),
        "kl": jnp.mean(kl),
        "clip_fraction": jnp.mean((jnp.abs(ratio - 1.0) > hyper.clip_eps).astype(jnp.float32)),
        "ratio_mean": jnp.mean(ratio),
        "policy_std": jnp.mean(jnp.exp(log_std)),
    }
    return total, metrics
