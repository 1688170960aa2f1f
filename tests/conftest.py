"""Test-session settings that must be in place before JAX starts."""

import os

# XLA's plain CPU scheduler runs our programs faster on a small CPU (see ppo_jax._xla_flags,
# which `import ppo_jax` applies too). Subprocess tests inherit this through the environment.
_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"
if _FLAG not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _FLAG).strip()
