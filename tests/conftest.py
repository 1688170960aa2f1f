"""Test-session settings that must be in place before JAX starts."""

import os

# XLA's concurrency-optimised CPU scheduler can deadlock vmapped training programs on small
# CPUs (seen on 2 cores with jax 0.10.2: 0% CPU, no progress); the plain scheduler is safe
# and compiles faster. Subprocess tests inherit this through the environment.
_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"
if _FLAG not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _FLAG).strip()
