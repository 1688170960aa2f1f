"""A run over two processes (two "hosts" of 2 fake CPU devices each, joined by JAX's
distributed runtime on this machine), against the same run in one process on 4 devices.

Each case launches the processes as subprocesses with the coordinator variables the CLI
reads (`sharding.maybe_initialize_distributed`), so nothing leaks into the test process.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

ITERATIONS = 6
DRIVER = textwrap.dedent(f"""
    import json, sys
    import jax, numpy as np
    import ppo_jax
    from ppo_jax import runner, sharding

    mode, out = sys.argv[1], sys.argv[2]
    sharding.maybe_initialize_distributed()
    config = ppo_jax.make_config(
        "pendulum", num_envs=8, unroll_length=16, num_minibatches=4, num_epochs=2,
        total_steps=8 * 16 * ({ITERATIONS} if mode != "long" else 10_000),
        checkpoint_every=2, keep_checkpoints=2, log_every=1)
    kwargs = dict(quiet=True, tensorboard=False)
    if mode == "part":
        result = runner.train_and_log(config, out, max_iterations=4, **kwargs)
    elif mode == "resume":
        result = runner.train_and_log(None, out, resume=True, **kwargs)
    else:
        result = runner.train_and_log(config, out, **kwargs)
    params = [np.asarray(x.addressable_data(0)).ravel().tolist()
              for x in jax.tree.leaves(result.state.params)]
    print("RESULT " + json.dumps({{
        "process": jax.process_index(), "processes": jax.process_count(),
        "devices": jax.device_count(), "status": result.status,
        "iterations": result.iterations, "params": params,
        "sharding": str(result.state.env_state.obs.sharding)}}), flush=True)
""")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _launch(mode: str, out: Path, processes: int, devices_each: int,
            command: list[str] | None = None) -> list[subprocess.Popen]:
    """`processes` processes of `devices_each` CPU devices running the driver in `mode` on
    the run folder `out` (or `command`, arguments of the interpreter)."""
    port = _free_port()
    flags = (os.environ.get("XLA_FLAGS", "")
             + f" --xla_force_host_platform_device_count={devices_each}").strip()
    launched = []
    for index in range(processes):
        env = {**os.environ, "XLA_FLAGS": flags}
        if processes > 1:
            env.update(JAX_COORDINATOR_ADDRESS=f"localhost:{port}",
                       JAX_NUM_PROCESSES=str(processes), JAX_PROCESS_ID=str(index))
        # Files, not pipes: a process blocked on a full pipe while the test reads the
        # other's would stall them both at their next collective.
        logs = out.parent / f"{out.name}.{index}"
        with open(f"{logs}.out", "w") as stdout, open(f"{logs}.err", "w") as stderr:
            launched.append(subprocess.Popen(
                [sys.executable, *(command or ["-c", DRIVER, mode, str(out)])], env=env,
                stdout=stdout, stderr=stderr))
        launched[-1].logs = logs
    return launched


def _results(launched: list[subprocess.Popen], timeout: float = 300) -> list[dict]:
    results = []
    for proc in launched:
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            for other in launched:
                other.kill()
            raise
        stdout = Path(f"{proc.logs}.out").read_text()
        stderr = Path(f"{proc.logs}.err").read_text()
        assert proc.returncode == 0, stderr[-3000:]
        line = next(line for line in stdout.splitlines() if line.startswith("RESULT "))
        results.append({**json.loads(line[len("RESULT "):]), "stderr": stderr})
    return results


def _run(mode: str, out: Path, processes: int = 2, devices_each: int = 2) -> list[dict]:
    return _results(_launch(mode, out, processes, devices_each))


def _flat(result: dict) -> np.ndarray:
    return np.concatenate([np.asarray(p, np.float32) for p in result["params"]])


@pytest.fixture(scope="module")
def whole_folder(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("multihost") / "whole"


@pytest.fixture(scope="module")
def whole(whole_folder) -> list[dict]:
    return _run("whole", whole_folder)


def test_two_processes_make_one_run_over_four_devices(whole):
    assert [r["process"] for r in whole] == [0, 1]
    assert all(r["processes"] == 2 and r["devices"] == 4 for r in whole)
    assert all(r["status"] == "finished" and r["iterations"] == ITERATIONS for r in whole)
    assert "devices" in whole[0]["sharding"]  # the env batch split over the global mesh
    # Both processes hold the same (replicated) parameters.
    np.testing.assert_array_equal(_flat(whole[0]), _flat(whole[1]))


def test_two_processes_match_one_process_on_four_devices(whole, tmp_path):
    (single,) = _run("whole", tmp_path / "single", processes=1, devices_each=4)
    assert single["devices"] == 4
    np.testing.assert_allclose(_flat(whole[0]), _flat(single), rtol=1e-4, atol=1e-5)


def test_only_process_zero_writes_and_checkpoints_are_pruned(whole, whole_folder):
    folder = whole_folder
    rows = [json.loads(line) for line in (folder / "metrics.jsonl").read_text().splitlines()]
    assert [row["iteration"] for row in rows] == list(range(1, ITERATIONS + 1))  # one writer
    steps = sorted(int(p.name) for p in (folder / "checkpoints").iterdir() if p.name.isdigit())
    assert steps == [ITERATIONS - 2, ITERATIONS]  # keep_checkpoints=2, pruned on process 0
    assert not [p for p in (folder / "checkpoints").iterdir() if not p.name.isdigit()]


def test_resume_over_two_processes_past_a_damaged_checkpoint_is_exact(whole, tmp_path):
    out = tmp_path / "part"
    part = _run("part", out)
    assert all(r["status"] == "interrupted" and r["iterations"] == 4 for r in part)
    # Damage the newest checkpoint (step 4): both processes must skip it, move it aside
    # once and resume from step 2 together.
    (out / "checkpoints" / "4" / "manifest" / "metadata").write_text("{ damaged")
    resumed = _run("resume", out)
    assert all(r["status"] == "finished" and r["iterations"] == ITERATIONS for r in resumed)
    assert (out / "checkpoints" / "4.corrupt").is_dir()
    assert "checkpoint 4 is damaged and was moved aside" in resumed[0]["stderr"]
    assert "continuing from checkpoint 2" in resumed[0]["stderr"]
    for r in resumed:
        np.testing.assert_array_equal(_flat(r), _flat(whole[0]))


def test_arrays_over_both_processes_carry_checksums_that_catch_a_flipped_bit(whole,
                                                                           tmp_path):
    out = tmp_path / "part"
    _run("part", out)
    step = out / "checkpoints" / "4"
    manifest = json.loads(next((step / "manifest").rglob("metadata")).read_text())
    spanning = [leaf for leaf in manifest["leaves"] if "process_crc32" in leaf]
    assert spanning and all(len(leaf["process_crc32"]) == 2 for leaf in spanning)
    # A flipped bit in the array data decodes silently: only the checksums notice it.
    data = [p for p in (step / "state").rglob("*") if p.is_file() and p.parent.name == "d"]
    largest = max(data, key=lambda p: p.stat().st_size)
    damaged = bytearray(largest.read_bytes())
    damaged[len(damaged) // 2] ^= 0x01
    largest.write_bytes(bytes(damaged))
    resumed = _run("resume", out)
    assert any("fails its checksum" in r["stderr"] for r in resumed), resumed[0]["stderr"]
    assert (out / "checkpoints" / "4.corrupt").is_dir()
    assert "continuing from checkpoint 2" in resumed[0]["stderr"]
    for r in resumed:
        np.testing.assert_array_equal(_flat(r), _flat(whole[0]))


def test_a_resume_on_another_layout_is_not_taken_for_damage(tmp_path):
    # Saved over 2 processes of 2 devices, resumed over 2 processes of 4: each process holds
    # the same rows in other shards than at the save. Nothing is taken for damage (the
    # checksums run over a process's distinct shards in order, and one whose shards lie
    # elsewhere than at the save skips its check).
    out = tmp_path / "part"
    _run("part", out)
    resumed = _run("resume", out, devices_each=4)
    assert all(r["status"] == "finished" and r["iterations"] == ITERATIONS
               and r["devices"] == 8 for r in resumed)
    assert all("checksum" not in r["stderr"] for r in resumed)
    assert not [p for p in (out / "checkpoints").iterdir() if p.name.endswith(".corrupt")]


def test_a_stop_asked_of_one_process_stops_both_at_the_same_iteration(tmp_path):
    out = tmp_path / "long"
    launched = _launch("long", out, processes=2, devices_each=2)
    metrics = out / "metrics.jsonl"
    deadline = time.time() + 300
    while not (metrics.exists() and metrics.read_text().count("\n") >= 2):
        assert time.time() < deadline, "the run never logged two iterations"
        assert all(p.poll() is None for p in launched), Path(
            f"{launched[0].logs}.err").read_text()[-3000:]
        time.sleep(0.5)
    launched[1].send_signal(signal.SIGTERM)  # process 1 only
    results = _results(launched)
    assert all(r["status"] == "interrupted" for r in results)
    assert results[0]["iterations"] == results[1]["iterations"]
    steps = sorted(int(p.name) for p in (out / "checkpoints").iterdir() if p.name.isdigit())
    assert steps[-1] == results[0]["iterations"]  # the checkpoint of the stop
    np.testing.assert_array_equal(_flat(results[0]), _flat(results[1]))


AGREEMENT = textwrap.dedent("""
    import json, sys, time
    import jax
    from ppo_jax import sharding

    sharding.maybe_initialize_distributed()
    me = jax.process_index()
    agreed = sharding.Agreement(timeout_s=60)
    if me == 1:  # a host that reads late: each blocking read starts 0.5 s after its write
        client = agreed._client

        class LateReader:
            def __getattr__(self, name):
                return getattr(client, name)

            def blocking_key_value_get(self, *args):
                time.sleep(0.5)
                return client.blocking_key_value_get(*args)

        agreed._client = LateReader()
    first = agreed(False, lag=0)  # as the runner's check after the compile
    # Process 1 raises its flag at check 3 only; every process hears of it one check later.
    answers = [agreed(me == 1 and check == 3) for check in range(1, 7)]
    print("RESULT " + json.dumps({"first": first, "answers": answers}), flush=True)
""")


def test_an_agreement_gives_every_process_the_same_answer_one_check_later(tmp_path):
    launched = _launch("agreement", tmp_path / "agreement", 2, 1,
                       command=["-c", AGREEMENT])
    # Before keys were kept four checks, the late reader waited on a key process 0 had
    # already deleted (and process 0 on the late reader's next key): both timed out.
    results = _results(launched, timeout=120)
    assert [r["first"] for r in results] == [False, False]
    # Checks 1..6; the flag of check 3 is the answer at check 4 (and only there).
    assert [r["answers"] for r in results] == [[False, False, False, True, False, False]] * 2


def test_a_folder_that_holds_a_run_is_refused_by_every_process(whole, whole_folder):
    cli = ["-c", "import sys; from ppo_jax.cli import main; sys.exit(main())", "--preset",
           "pendulum", "--num-envs", "8", "--out", str(whole_folder)]
    launched = _launch("cli", whole_folder.parent / "refused", 2, 2, command=cli)
    for proc in launched:
        proc.wait(timeout=300)
        assert proc.returncode == 2
        errors = [line for line in Path(f"{proc.logs}.err").read_text().splitlines()
                  if line.startswith("ppo-jax-train:")]
        assert errors == [f"ppo-jax-train: error: --out: {str(whole_folder)!r} already holds "
                          "a run (config.json, metrics.jsonl, checkpoints); continue it with "
                          f"--resume {whole_folder} or choose another --out"]


@pytest.mark.parametrize("variables, message", [
    ({"JAX_COORDINATOR_ADDRESS": "nonsense"},
     "JAX_COORDINATOR_ADDRESS: expected HOST:PORT of the coordinator (process 0), got "
     "'nonsense'"),
    ({"JAX_NUM_PROCESSES": "two"}, "JAX_NUM_PROCESSES: expected an integer, got 'two'"),
    ({"JAX_NUM_PROCESSES": "0"}, "JAX_NUM_PROCESSES: must be at least 1, got 0"),
    ({"JAX_PROCESS_ID": "2"},
     "JAX_PROCESS_ID: 2 is not below JAX_NUM_PROCESSES=2 (the processes are numbered from 0)"),
])
def test_bad_coordinator_variables_are_one_line_errors(variables, message, monkeypatch,
                                                       tmp_path, capsys):
    from ppo_jax import cli

    good = {"JAX_COORDINATOR_ADDRESS": "localhost:1", "JAX_NUM_PROCESSES": "2",
            "JAX_PROCESS_ID": "1"}
    for name, value in {**good, **variables}.items():
        monkeypatch.setenv(name, value)
    # Refused before JAX's distributed runtime is touched, so nothing waits for a peer.
    assert cli.main(["--preset", "pendulum", "--out", str(tmp_path / "run")]) == 2
    assert capsys.readouterr().err.strip() == f"ppo-jax-train: error: {message}"
    assert not (tmp_path / "run").exists()


def test_an_agreement_refuses_a_lag_it_keeps_no_keys_for():
    from ppo_jax import sharding

    with pytest.raises(ValueError, match="lag must be 0 or 1, got 2"):
        sharding.Agreement()(False, lag=2)
