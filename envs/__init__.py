"""The project's own environments, shipped as ``ppo_jax.envs``."""
