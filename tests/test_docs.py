"""docs/research.md runs as one script, as its "Running this page" says, under XLA's default
CPU scheduler (the tests' conftest sets the plain one; the page's process gets no XLA_FLAGS)."""

import os
import pathlib
import re
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_research_page_runs(tmp_path):
    text = (ROOT / "docs" / "research.md").read_text()
    script = tmp_path / "research.py"
    script.write_text("\n".join(re.findall(r"```python\n(.*?)```", text, re.S)))
    # Without the flag the tests' conftest sets, as a user's process would run.
    env = {key: value for key, value in os.environ.items() if key != "XLA_FLAGS"}
    result = subprocess.run([sys.executable, str(script)], cwd=ROOT, env={
        **env, "JAX_PLATFORMS": "cpu"}, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    for line in ("iterations:", "learning rate 3e-03", "pg, one step", "iteration 59"):
        assert line in result.stdout, result.stdout
