"""ppo-jax: Proximal Policy Optimization as pure JAX functions."""
