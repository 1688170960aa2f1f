"""Bad input everywhere a user can reach: one line on stderr, a non-zero exit, nothing lost.

Most cases run `ppo_jax.cli.main` in this process (fast); two run the real console script
to check the exit status and that no traceback is printed.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

import ppo_jax
from ppo_jax import cli, runner
from ppo_jax.checkpoint import Checkpointer

TINY = ["--env", "pendulum", "--num-envs", "2", "--unroll-length", "8", "--num-minibatches",
        "1", "--num-epochs", "1", "--total-steps", "64", "--checkpoint-every", "1",
        "--no-tensorboard", "--quiet"]


def run_cli(capsys, *argv: str) -> tuple[int, str, str]:
    code = cli.main(list(argv))
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def one_line_error(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("ppo-jax-train: error: "), err
    return lines[0]


def snapshot(folder: Path) -> dict[str, str]:
    """Path -> SHA-256 of every file under `folder`: to show that nothing changed."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def data_files(checkpoint: Path) -> list[Path]:
    return [p for p in (checkpoint / "state").rglob("*") if p.is_file() and p.parent.name == "d"]


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """A finished 4-iteration run with checkpoints 2, 3 and 4 (copy it before changing it)."""
    out = tmp_path_factory.mktemp("cli") / "run"
    assert cli.main([*TINY, "--out", str(out)]) == 0
    return out


@pytest.fixture
def run_copy(finished_run, tmp_path):
    copy = tmp_path / "run"
    shutil.copytree(finished_run, copy)
    return copy


@pytest.mark.parametrize("argv, code, message", [
    (["--num-envs", "abc"], 2, "argument --num-envs: invalid int value: 'abc'"),
    (["--num-envs", "0"], 2, "--num-envs: must be a positive integer, got 0"),
    (["--preset", "nope"], 2, "argument --preset: invalid choice: 'nope'"),
    (["--env", "nope"], 2, "--env: unknown environment 'nope'"),
    (["--env", "brax/ant?speed=2"], 2, "--env: unknown option(s) speed"),
    (["--env", "brax/ant?backend=foo"], 2, "--env: 'brax/ant?backend=foo' names backend 'foo'"),
    (["--backend", "foo"], 2, "--backend: got 'foo'; choose one of: generalized, mjx"),
    (["--objective", "ppo2"], 2, "--objective: unknown objective 'ppo2'"),
    (["--num-envs", "3", "--unroll-length", "5", "--num-minibatches", "2"], 2,
     "--num-minibatches: the batch num_envs*unroll_length = 3*5 = 15 does not divide"),
    (["--learning-rate", "0"], 2, "--learning-rate: must be positive, got 0.0"),
    (["--learning-rate", "-0.001"], 2, "--learning-rate: must be positive, got -0.001"),
    (["--learning-rate", "nan"], 2, "--learning-rate: must be positive, got nan"),
    (["--gamma", "1.5"], 2, "--gamma: must lie in [0, 1], got 1.5"),
    (["--gae-lambda", "-0.1"], 2, "--gae-lambda: must lie in [0, 1], got -0.1"),
    (["--policy-hidden", "64,x"], 2, "argument --policy-hidden: expected comma-separated"),
    (["--max-iterations", "0"], 2, "--max-iterations: must be a positive integer, got 0"),
    (["--no-such-flag"], 2, "unrecognized arguments: --no-such-flag"),
])
def test_bad_flags_get_one_line_and_write_nothing(capsys, tmp_path, argv, code, message):
    out = tmp_path / "out"
    got, _, err = run_cli(capsys, *argv, "--out", str(out))
    assert got == code
    assert message in one_line_error(err)
    assert not out.exists()


def test_resume_from_a_folder_that_is_not_a_run(capsys, tmp_path):
    code, _, err = run_cli(capsys, "--resume", str(tmp_path))
    assert code == 2
    assert f"--resume: '{tmp_path}' is not a run folder (no config.json)" in one_line_error(err)
    assert not list(tmp_path.iterdir())


def test_resume_from_a_run_with_a_broken_config(capsys, run_copy):
    (run_copy / "config.json").write_text('{"num_envs": "four"')
    code, _, err = run_cli(capsys, "--resume", str(run_copy))
    assert code == 2
    assert "config.json is not a valid config" in one_line_error(err)


def test_resume_with_an_incompatible_config_names_the_fields(capsys, finished_run):
    before = snapshot(finished_run)
    code, _, err = run_cli(capsys, "--resume", str(finished_run), "--num-envs", "4",
                           "--gamma", "0.9")
    assert code == 2
    line = one_line_error(err)
    assert "--resume: the config differs from the run in" in line
    assert "num_envs (2 in the run, 4 now)" in line and "gamma (0.99 in the run, 0.9 now)" in line
    assert snapshot(finished_run) == before


def test_resume_may_change_logging_fields_and_refuses_a_preset(capsys, run_copy):
    code, out, _ = run_cli(capsys, "--resume", str(run_copy), "--log-every", "2")
    assert code == 0 and "already finished (4 iterations" in out
    assert json.loads((run_copy / "config.json").read_text())["log_every"] == 2
    code, _, err = run_cli(capsys, "--resume", str(run_copy), "--preset", "pendulum")
    assert code == 2 and "--preset: not allowed with --resume" in one_line_error(err)
    code, _, err = run_cli(capsys, "--resume", str(run_copy), "--out", "elsewhere")
    assert code == 2 and "--out: not allowed with --resume" in one_line_error(err)


def test_resume_from_a_checkpoint_that_does_not_fit_the_config(capsys, run_copy):
    """A hand-edited config.json: the checkpoint's leaves no longer fit; nothing changes."""
    config = json.loads((run_copy / "config.json").read_text())
    config["policy_hidden"] = [32, 32]
    (run_copy / "config.json").write_text(json.dumps(config))
    before = snapshot(run_copy)
    code, _, err = run_cli(capsys, "--resume", str(run_copy))
    assert code == 2
    line = one_line_error(err)
    assert "--resume: checkpoint at" in line and "does not match the run: params/" in line
    assert "has shape (64,), expected (32,)" in line and ".corrupt" not in line
    assert snapshot(run_copy) == before


def test_help_exits_0(capsys):
    code, out, _ = run_cli(capsys, "--help")
    assert code == 0 and "--resume OUT" in out and "--debug-nans" in out


def test_out_pointing_at_an_existing_run_is_refused(capsys, finished_run):
    before = snapshot(finished_run)
    code, _, err = run_cli(capsys, *TINY, "--out", str(finished_run))
    assert code == 2
    assert "already holds a run (config.json, metrics.jsonl, checkpoints); continue it with " \
           f"--resume {finished_run}" in one_line_error(err)
    assert snapshot(finished_run) == before


def test_out_being_a_file_is_refused(capsys, tmp_path):
    path = tmp_path / "a-file"
    path.write_text("keep me\n")
    code, _, err = run_cli(capsys, *TINY, "--out", str(path))
    assert code == 2
    assert f"--out: '{path}' is a file, not a folder" in one_line_error(err)
    assert path.read_text() == "keep me\n"


def test_corrupt_latest_checkpoint_falls_back_to_the_previous_one(capsys, finished_run,
                                                                  run_copy):
    """Damage checkpoint 4: resume moves it aside, redoes iteration 4 from checkpoint 3, and
    ends bitwise where the undamaged run ended."""
    files = data_files(run_copy / "checkpoints" / "4")
    assert files
    for path in files:  # truncated to half: as a disk that filled up mid-write leaves them
        with open(path, "r+b") as f:
            f.truncate(os.path.getsize(path) // 2)
    code, _, err = run_cli(capsys, "--resume", str(run_copy))
    assert code == 0, err
    assert "resume: checkpoint 4 is damaged and was moved aside to 4.corrupt" in err
    assert "step 4 is unreadable" in err
    assert "continuing from checkpoint 3, the newest readable one" in err
    assert "Traceback" not in err
    assert (run_copy / "checkpoints" / "4.corrupt").is_dir()
    config = runner.load_config(finished_run)
    target = ppo_jax.init(config, jax.random.PRNGKey(0))
    with Checkpointer(finished_run / "checkpoints") as a, \
            Checkpointer(run_copy / "checkpoints") as b:
        original, resumed = a.restore(target, 4)[0], b.restore(target, 4)[0]
    for x, y in zip(jax.tree.leaves(original), jax.tree.leaves(resumed), strict=True):
        assert np.asarray(x).tobytes() == np.asarray(y).tobytes()
    rows = (run_copy / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(row)["iteration"] for row in rows] == [1, 2, 3, 4]


def test_resume_before_the_first_checkpoint_starts_again(capsys, tmp_path):
    """A run killed before its first checkpoint resumes from the start (exactly: same seed)."""
    out = tmp_path / "early"
    out.mkdir()
    config = ppo_jax.make_config(env="pendulum", num_envs=2, unroll_length=8,
                                 num_minibatches=1, num_epochs=1, total_steps=16)
    (out / "config.json").write_text(json.dumps(config.to_dict()))
    (out / "metrics.jsonl").write_text('{"iteration": 1, "partial": true}\n')
    code, _, err = run_cli(capsys, "--resume", str(out), "--no-tensorboard", "--quiet")
    assert code == 0, err
    assert "stopped before its first checkpoint; starting it again" in err
    rows = (out / "metrics.jsonl").read_text().splitlines()
    assert len(rows) == 1 and '"partial"' not in rows[0]


def _corrupt_every_checkpoint(run: Path) -> None:
    for step in ("2", "3", "4"):
        for path in data_files(run / "checkpoints" / step):
            path.unlink()


def test_all_checkpoints_corrupt_is_one_line(capsys, run_copy):
    _corrupt_every_checkpoint(run_copy)
    metrics = (run_copy / "metrics.jsonl").read_bytes()
    code, _, err = run_cli(capsys, "--resume", str(run_copy))
    assert code == 2
    line = one_line_error(err)
    assert "--resume: no readable checkpoint in" in line and "are damaged" in line
    assert (run_copy / "metrics.jsonl").read_bytes() == metrics  # nothing truncated


def test_unexpected_errors_are_one_line_unless_verbose(capsys, monkeypatch, tmp_path):
    def broken(*args, **kwargs):
        raise RuntimeError("disk on fire\nsecond line")

    monkeypatch.setattr(runner, "train_and_log", broken)
    code, _, err = run_cli(capsys, *TINY, "--out", str(tmp_path / "x"))
    assert code == 1
    assert "RuntimeError: disk on fire (--verbose shows the traceback)" in one_line_error(err)
    with pytest.raises(RuntimeError):
        cli.main([*TINY, "--out", str(tmp_path / "x"), "--verbose"])
    with pytest.raises(ValueError, match="gamma"):
        cli.main(["--gamma", "2", "--verbose"])


def _console(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    script = Path(sys.executable).with_name("ppo-jax-train")
    command = [str(script)] if script.exists() else [sys.executable, "-m", "ppo_jax.cli"]
    env = dict(os.environ, JAX_PLATFORMS="cpu", **(env or {}))
    return subprocess.run([*command, *args], capture_output=True, text=True, env=env,
                          timeout=120)


def test_real_exit_codes_and_no_traceback(run_copy, tmp_path):
    done = _console("--env", "nope", "--out", str(tmp_path / "new"))
    assert done.returncode == 2
    assert "--env: unknown environment 'nope'" in one_line_error(done.stderr)
    assert not (tmp_path / "new").exists()

    _corrupt_every_checkpoint(run_copy)
    done = _console("--resume", str(run_copy))
    assert done.returncode == 2
    assert "no readable checkpoint" in one_line_error(done.stderr)
    assert "Traceback" not in done.stderr + done.stdout


def test_wandb_hook_is_optional_and_gets_every_row(capsys, tmp_path, monkeypatch):
    import types

    from ppo_jax import logging as log_lib

    # Without the package: one line, nothing written.
    monkeypatch.setattr(log_lib, "wandb_available", lambda: False)
    out = tmp_path / "without"
    code, _, err = run_cli(capsys, *TINY, "--wandb-project", "p", "--out", str(out))
    assert code == 2 and "--wandb-project" in one_line_error(err) and not out.exists()

    # With a stand-in package: every metric line reaches run.log, keyed by env step.
    logged, finished = [], []
    run = types.SimpleNamespace(log=lambda values, step: logged.append((step, values)),
                                finish=lambda: finished.append(True))
    fake = types.SimpleNamespace(init=lambda **kwargs: run)
    monkeypatch.setitem(sys.modules, "wandb", fake)
    monkeypatch.setattr(log_lib, "wandb_available", lambda: True)
    out = tmp_path / "with"
    code, _, _ = run_cli(capsys, *TINY, "--wandb-project", "p", "--out", str(out))
    assert code == 0 and finished == [True]
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [step for step, _ in logged] == [row["step"] for row in rows]
    for (_, values), row in zip(logged, rows, strict=True):
        assert values["total_loss"] == row["total_loss"]


def test_the_run_clock_starts_with_the_process_not_at_import():
    # wall_s (and so time-to-return figures) must include the interpreter's start and the
    # imports: a process that sleeps 1 s before importing the CLI sees its clock >= 1 s.
    code = ("import time; time.sleep(1.0); from ppo_jax import cli; "
            "print(time.time() - cli._START)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert 1.0 <= float(out.strip()) < 60.0, out


def test_compile_cache_lets_a_second_run_skip_the_compile(capsys, tmp_path):
    cache = tmp_path / "cache"
    # Not a folder: one line, exit 2, no run written.
    blocker = tmp_path / "file"
    blocker.write_text("x")
    code, _, err = run_cli(capsys, *TINY, "--compile-cache", str(blocker / "sub"),
                           "--out", str(tmp_path / "bad"))
    assert code == 2 and "--compile-cache: cannot make the folder" in one_line_error(err)
    assert not (tmp_path / "bad").exists()

    # Two processes, the same config: the first fills the cache, the second finds every
    # program there. With a minimum compile time of 0 a miss would always write an entry.
    rows = []
    for name in ("first", "second"):
        done = _console(*TINY, "--compile-cache", str(cache), "--out", str(tmp_path / name),
                        env={"JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0"})
        assert done.returncode == 0, done.stderr
        rows.append([json.loads(line) for line in
                     (tmp_path / name / "metrics.jsonl").read_text().splitlines()])
        if name == "first":
            entries = sorted(p.name for p in cache.iterdir())
            assert entries, "the first run wrote nothing to the cache"
    assert sorted(p.name for p in cache.iterdir()) == entries  # no miss in the second
    for mine, theirs in zip(rows[1], rows[0], strict=True):  # and the same learning
        assert mine["total_loss"] == theirs["total_loss"] and mine["step"] == theirs["step"]
