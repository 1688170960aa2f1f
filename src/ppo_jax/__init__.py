"""ppo-jax: Proximal Policy Optimization as pure JAX functions, on Brax and MuJoCo MJX.

The public API (see DESIGN.md): advantage estimation, the surrogate losses, the config, and
the compiled training functions.
"""

import contextlib as _contextlib
import io as _io

# mujoco.mjx prints "Failed to import warp" to stdout when its optional Warp backend is
# absent; import it once here with stdout captured so the CLI's output stays clean.
with _contextlib.redirect_stdout(_io.StringIO()):
    import mujoco.mjx  # noqa: F401

from ppo_jax.config import PRESETS, Hyperparams, PPOConfig, make_config
from ppo_jax.gae import gae, rewards_to_go
from ppo_jax.losses import adapt_kl_beta, policy_loss, value_loss
from ppo_jax.policy import load_policy
from ppo_jax.rollout import Transition
from ppo_jax.runner import train_and_log
from ppo_jax.train import (
    TrainState,
    init,
    make_grouped_train,
    make_train,
    make_update_step,
    ppo_update,
    ppo_update_fn,
)

__all__ = [
    "PRESETS", "Hyperparams", "PPOConfig", "TrainState", "Transition", "adapt_kl_beta", "gae",
    "init", "load_policy", "make_config", "make_grouped_train", "make_train",
    "make_update_step", "policy_loss", "ppo_update", "ppo_update_fn", "rewards_to_go",
    "train_and_log", "value_loss",
]
