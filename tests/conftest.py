"""Test-session settings that must be in place before JAX starts."""

import os

# The suite runs under XLA's plain CPU scheduler, the setting it has run green under since
# before the LAPACK QR hang was found and fixed (README, "A hang on small CPUs"); that hang
# was not the scheduler's, and tests/test_docs.py runs the research page under XLA's default
# scheduler. Subprocess tests inherit this through the environment.
_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"
if _FLAG not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _FLAG).strip()
