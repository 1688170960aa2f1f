"""docs/research.md runs as one script, as its "Running this page" says, and on import
ppo_jax picks XLA's plain CPU scheduler (faster on a small CPU) unless told otherwise."""

import os
import pathlib
import re
import subprocess
import sys

from ppo_jax import _xla_flags

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_import_turns_the_cpu_scheduler_off_unless_told_otherwise(monkeypatch):
    monkeypatch.setattr(_xla_flags, "_installed", lambda module: False)
    monkeypatch.setenv("XLA_FLAGS", "--xla_dump_to=/tmp/x")
    assert _xla_flags.prefer_plain_cpu_scheduler()
    assert os.environ["XLA_FLAGS"] == f"--xla_dump_to=/tmp/x {_xla_flags.CPU_SCHEDULER_FLAG}"
    explicit = "--xla_cpu_enable_concurrency_optimized_scheduler=true"
    monkeypatch.setenv("XLA_FLAGS", explicit)
    assert not _xla_flags.prefer_plain_cpu_scheduler()
    assert os.environ["XLA_FLAGS"] == explicit
    monkeypatch.delenv("XLA_FLAGS")
    monkeypatch.setattr(_xla_flags, "_installed", lambda module: module == "jax_cuda12_plugin")
    assert not _xla_flags.prefer_plain_cpu_scheduler() and "XLA_FLAGS" not in os.environ


def test_research_page_runs(tmp_path):
    text = (ROOT / "docs" / "research.md").read_text()
    script = tmp_path / "research.py"
    script.write_text("\n".join(re.findall(r"```python\n(.*?)```", text, re.S)))
    # Without the flag the tests' conftest sets: the page's own `import ppo_jax` must.
    env = {key: value for key, value in os.environ.items() if key != "XLA_FLAGS"}
    result = subprocess.run([sys.executable, str(script)], cwd=ROOT, env={
        **env, "JAX_PLATFORMS": "cpu"}, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    for line in ("iterations:", "learning rate 3e-03", "pg, one step", "iteration 59"):
        assert line in result.stdout, result.stdout
