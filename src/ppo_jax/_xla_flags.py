"""XLA settings that must be in place before JAX starts its backend (on `import ppo_jax`)."""

from __future__ import annotations

import importlib.util
import os

CPU_SCHEDULER_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"
_CUDA_PLUGINS = ("jax_cuda12_plugin", "jax_cuda13_plugin", "jax_plugins.xla_cuda12",
                 "jax_plugins.xla_cuda13")


def _installed(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:  # a missing parent package
        return False


def prefer_plain_cpu_scheduler() -> bool:
    """Turns off XLA's concurrency-optimised CPU scheduler where no CUDA plugin is installed.

    On this project's 2-core CPU machine (jax 0.10.2) the plain scheduler runs our programs
    faster: docs/research.md's page in 39 and 37 s against 47 and 43 s, and
    `reproduce_paper.py --toy` in 34 and 33 s against 38, 37 and 36 s. (The flag was first
    set against a deadlock; that one was LAPACK's batched QR in the orthogonal init, see
    `networks.householder_q`, and is gone under either scheduler.) It must be set before
    JAX starts its backend, so a process that already ran JAX keeps the scheduler it started
    with. An explicit setting of the flag in XLA_FLAGS is left as it is, and so are GPU
    machines (an XLA flag the CUDA build did not know would abort there).

    Returns:
      Whether the flag was added to XLA_FLAGS.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if CPU_SCHEDULER_FLAG.split("=")[0] in flags or any(map(_installed, _CUDA_PLUGINS)):
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {CPU_SCHEDULER_FLAG}".strip()
    return True
