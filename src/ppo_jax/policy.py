"""A trained policy from a run folder alone: `policy = load_policy(OUT)`, `policy(obs)`.

The config comes from `OUT/config.json`; the params and the observation normaliser from the
latest readable checkpoint, restored into an abstract target (`jax.eval_shape` of `init`), so
no environment is reset or stepped. The returned function applies the normaliser and maps the
action into the env's range exactly as the training rollout does (`rollout.policy_action`).
"""

from __future__ import annotations

import functools
import os
import warnings
from collections.abc import Callable

import jax

from ppo_jax import checkpoint as checkpoint_lib
from ppo_jax import environments, runner
from ppo_jax.networks import make_networks
from ppo_jax.rollout import policy_action
from ppo_jax.train import init


def load_policy(out_dir: str | os.PathLike, *, deterministic: bool = True,
                step: int | None = None) -> Callable[..., jax.Array]:
    """The policy of the run in `out_dir` as a jitted function of raw observations.

    Args:
      out_dir: a run folder (holding `config.json` and `checkpoints/`).
      deterministic: True gives `policy(obs) -> action`, the mode of the Gaussian (what
        evaluation uses); False gives `policy(obs, key) -> action`, a sample.
      step: the checkpoint (iteration) to load; default the latest readable one. Damaged
        checkpoints are skipped with a warning and left in place (a live run may own them).

    Returns:
      A jitted function of `obs` `[..., obs_dim]` (and `key`) returning the action
      `[..., action_dim]` the env receives, inside its action range.

    Raises:
      runner.RunError: `out_dir` is not a run folder.
      checkpoint.CheckpointError: no checkpoint (or not `step`) loads.
    """
    out_dir = os.fspath(out_dir)
    config = runner.load_config(out_dir)
    env = environments.make_env_from_config(config)
    networks = make_networks(config, env.action_size)
    low, high = environments.action_range(env)
    # Restored onto the default device: params and statistics are small and replicated.
    target = jax.eval_shape(functools.partial(init, config.replace(devices=1)),
                            jax.random.PRNGKey(0))
    directory = os.path.join(out_dir, runner.CHECKPOINT_DIR)
    with checkpoint_lib.Checkpointer(directory, cleanup_tmp=False) as checkpointer:
        state = _restore(checkpointer, target, step)

    act = functools.partial(policy_action, networks.policy, normalize=config.normalize_observations,
                            obs_clip=config.obs_clip, squash=config.squash, action_low=low,
                            action_high=high)

    if deterministic:
        @jax.jit
        def mode(params, obs_stats, obs):
            return act(params, obs_stats, obs, None).action

        return functools.partial(mode, state.params.policy, state.obs_stats)

    @jax.jit
    def sample(params, obs_stats, obs, key):
        return act(params, obs_stats, obs, key).action

    return functools.partial(sample, state.params.policy, state.obs_stats)


def _restore(checkpointer: checkpoint_lib.Checkpointer, target, step: int | None):
    if step is not None:
        return checkpointer.restore(target, step)[0]
    steps = checkpointer.all_steps()
    if not steps:
        raise checkpoint_lib.CheckpointError(f"no checkpoint in {checkpointer.directory}")
    first_error = None
    for candidate in reversed(steps):
        try:
            return checkpointer.restore(target, candidate)[0]
        except checkpoint_lib.CheckpointError as error:
            warnings.warn(f"load_policy: skipping checkpoint {candidate}: {error}",
                          stacklevel=3)
            first_error = first_error or error
    raise first_error


__all__ = ["load_policy"]
