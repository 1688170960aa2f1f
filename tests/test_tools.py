"""The tools around the trainer: plot, evaluate, render, transfer, TensorBoard events.

One tiny pendulum run (module fixture) feeds the plot, evaluate and render scripts, which
are called in-process through their `main`. The transfer check runs Brax's MJCF
inverted pendulum on MJX for a few steps against native MuJoCo.
"""

from __future__ import annotations

import dataclasses
import glob
import importlib.util
import json
import math
import os
import re
import struct
import subprocess
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import ppo_jax
from ppo_jax import environments, plotting, render, transfer
from ppo_jax import logging as log_lib
from ppo_jax.runner import train_and_log

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# What every tool's report records beside its figures (benchmark.device_facts).
DEVICE_FACTS = {"device", "platform", "versions", "date"}
SCALARS = ("episode_return", "policy_loss", "value_loss", "approx_kl", "kl_final",
           "clip_fraction", "entropy", "sps", "wall_s")


def _script(name: str):
    spec = importlib.util.spec_from_file_location(f"script_{name}",
                                                  os.path.join(ROOT, "scripts", f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> str:
    out = str(tmp_path_factory.mktemp("tools") / "pendulum")
    config = ppo_jax.make_config("pendulum", num_envs=4, unroll_length=32, num_minibatches=2,
                                 num_epochs=2, total_steps=2048, log_every=1)
    train_and_log(config, out, quiet=True)
    return out


def _rows(run: str) -> list[dict]:
    with open(os.path.join(run, "metrics.jsonl"), encoding="utf-8") as f:
        return [json.loads(line) for line in f]


def _second_seed(run: str, where: str) -> str:
    """A copy of `run` posing as seed 1, its returns shifted, for grouping tests."""
    other = os.path.join(where, "seed1")
    os.makedirs(other)
    rows = _rows(run)
    walls = [row["wall_s"] for row in rows if row["episode_return"] is not None]
    wall_shift = 0.25 * (walls[-1] - walls[0])  # the return-vs-time ranges still overlap
    with open(os.path.join(run, "config.json"), encoding="utf-8") as f:
        config = json.load(f)
    with open(os.path.join(other, "config.json"), "w", encoding="utf-8") as f:
        json.dump({**config, "seed": 1}, f)
    with open(os.path.join(other, "metrics.jsonl"), "w", encoding="utf-8") as f:
        for row in rows:
            if row["episode_return"] is not None:
                row["episode_return"] += 100.0
            row["wall_s"] += wall_shift
            f.write(json.dumps(row) + "\n")
        f.write('{"step": 99')  # a partial line, as a killed run leaves
    return other


def test_plot_writes_png_of_requested_size(run_dir, tmp_path):
    from matplotlib.image import imread

    other = _second_seed(run_dir, str(tmp_path))
    out = str(tmp_path / "curves.png")
    assert _script("plot").main([run_dir, other, "--out", out, "--width", "900",
                                 "--height", "500", "--dpi", "100"]) == 0
    image = imread(out)
    assert image.shape[:2] == (500, 900)
    assert float(np.std(image[..., :3])) > 0.01  # something was drawn

    groups = plotting.group_runs(plotting.load_runs([run_dir, other]))
    assert list(groups) == ["pendulum"] and len(groups["pendulum"]) == 2
    x, mean, _, low, high = plotting.aggregate(groups["pendulum"], "step", "episode_return")
    assert np.allclose(high - low, 100.0) and np.allclose(mean, low + 50.0)
    wall = plotting.aggregate(groups["pendulum"], "wall_s", "episode_return")
    assert wall is not None and np.all(np.diff(wall[0]) > 0)
    labelled = plotting.group_runs(plotting.load_runs([f"a={run_dir}", f"b={other}"]))
    assert list(labelled) == ["a", "b"]
    by_seed = plotting.group_runs(plotting.load_runs([str(tmp_path), run_dir]), ["seed"])
    assert sorted(by_seed) == ["0", "1"]


@pytest.mark.parametrize("argv, message", [
    (["--out", "x.txt"], "--out: 'x.txt' has no image extension matplotlib writes; choose "
                         "one of: "),
    (["--out", "x"], "--out: 'x' has no image extension"),
    (["--out", "x.png", "--smooth", "0"], "--smooth: must be a positive integer, got 0"),
    (["--out", "x.png", "--width", "-5"], "--width: must be a positive integer, got -5"),
])
def test_plot_bad_flags_exit_2_naming_them(run_dir, tmp_path, capsys, monkeypatch, argv,
                                           message):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exit_info:
        _script("plot").main([run_dir, *argv])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_evaluate_rejects_a_zero_episode_length(run_dir, capsys):
    with pytest.raises(SystemExit) as exit_info:
        _script("evaluate").main([run_dir, "--episode-length", "0"])
    assert exit_info.value.code == 2
    assert "--episode-length: must be a positive integer, got 0" in capsys.readouterr().err


def test_plot_missing_run_exits_2(tmp_path, capsys):
    assert _script("plot").main([str(tmp_path / "nothing"), "--out",
                                 str(tmp_path / "x.png")]) == 2
    assert "no metrics.jsonl" in capsys.readouterr().err


@pytest.mark.parametrize("name", ["evaluate", "render", "transfer"])
def test_tools_on_a_folder_that_is_not_a_run_exit_2_naming_it(name, tmp_path, capsys):
    folder = tmp_path / "nothing"
    assert _script(name).main([str(folder), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert f"{name}: '{folder}' is not a run folder (no config.json)" in err, err
    assert not (tmp_path / "x").exists()


def test_evaluate_writes_json_with_finite_statistics(run_dir, tmp_path, capsys):
    out = str(tmp_path / "eval.json")
    assert _script("evaluate").main([run_dir, "--episodes", "3", "--out", out]) == 0
    table = capsys.readouterr().out
    assert "deterministic" in table and "stochastic" in table
    with open(out, encoding="utf-8") as f:
        report = json.load(f)
    assert report["env"] == "pendulum" and report["episode_length"] == 200
    for mode in ("deterministic", "stochastic"):
        stats = report[mode]
        for key in ("return_mean", "return_std", "return_min", "return_max", "length_mean",
                    "length_std", "length_min", "length_max"):
            assert math.isfinite(stats[key]), (mode, key)
        assert stats["episodes"] == 3 and len(stats["returns"]) == 3
        assert stats["lengths"] == [200, 200, 200]
        assert stats["return_min"] <= stats["return_mean"] <= stats["return_max"] < 0
    # Same start states, different action noise.
    assert report["deterministic"]["returns"] != report["stochastic"]["returns"]


def test_render_html_embeds_the_trajectory(run_dir, tmp_path, capsys):
    out = str(tmp_path / "pendulum.html")
    assert _script("render").main([run_dir, "--out", out, "--episode-length", "40"]) == 0
    assert "40 steps" in capsys.readouterr().out
    with open(out, encoding="utf-8") as f:
        page = f.read()
    match = re.search(r'<script type="application/json" id="ppo-jax-trajectory">(.*?)</script>',
                      page, re.S)
    data = json.loads(match.group(1))
    assert data["env"] == "pendulum" and data["frames"] == 41 and data["steps"] == 40
    theta = np.array(data["state"])[:, 0]
    obs = np.array(data["obs"])
    assert obs.shape == (41, 3) and len(data["actions"]) == 40
    np.testing.assert_allclose(np.cos(theta), obs[:, 0], atol=1e-4)
    np.testing.assert_allclose(np.sin(theta), obs[:, 1], atol=1e-4)
    assert math.isclose(data["return"], sum(data["rewards"]), rel_tol=1e-3)
    assert "frames[40]" in page and "frames[41]" not in page  # one animation frame each


def _tensorboard_scalars(directory: str) -> dict[str, list[tuple[int, float]]]:
    """Reads TFRecord event files: u64 length, u32 crc, Event proto, u32 crc."""
    from tensorboardX.proto import event_pb2

    scalars: dict[str, list[tuple[int, float]]] = {}
    for path in sorted(glob.glob(os.path.join(directory, "events.out.tfevents.*"))):
        with open(path, "rb") as f:
            data = f.read()
        offset = 0
        while offset < len(data):
            (length,) = struct.unpack("<Q", data[offset:offset + 8])
            event = event_pb2.Event.FromString(data[offset + 12:offset + 12 + length])
            offset += 12 + length + 4
            for value in event.summary.value:
                scalars.setdefault(value.tag, []).append((event.step, value.simple_value))
    return scalars


def test_tensorboard_events_hold_the_logged_scalars(run_dir):
    scalars = _tensorboard_scalars(os.path.join(run_dir, "tensorboard"))
    rows = _rows(run_dir)
    for tag in SCALARS:
        assert tag in scalars, tag
        logged = {row["step"]: row[tag] for row in rows if row.get(tag) is not None}
        written = dict(scalars[tag])
        assert sorted(written) == sorted(logged), tag
        for step, value in logged.items():
            assert math.isclose(written[step], value, rel_tol=1e-5, abs_tol=1e-6), (tag, step)


@pytest.mark.filterwarnings("ignore::UserWarning", "ignore::DeprecationWarning")  # Brax's
@pytest.mark.parametrize("action_repeat", [1, 3])
def test_transfer_to_native_mujoco_matches_mjx_on_an_mjcf_task(action_repeat):
    """Also with each action held for 3 env steps on both sides: a transition's reward is 3
    while the pole stays up (here it falls within a transition: returns 12 and 13 in 4 and 5
    transitions, seen on this project's 2-core CPU with jax 0.10.2, 2026-12-25), on both
    sides alike."""
    config = ppo_jax.make_config(env="brax/inverted_pendulum", backend="mjx",
                                 action_repeat=action_repeat)

    def policy(obs):  # a fixed linear controller is enough to exercise both simulators
        return jnp.tanh(obs[..., 1:2] * 3.0 + obs[..., 3:4])

    report = transfer.compare(config, policy, episodes=2, episode_length=6)
    assert report["n_frames"] == 2 and report["episode_length"] == 6
    assert report["reset_obs_max_abs_diff"] == 0.0  # same start states, same obs function
    assert report["first_step_obs_max_abs_diff"] < 1e-4
    assert report["native"]["lengths"] == report["brax"]["lengths"]
    np.testing.assert_allclose(report["native"]["returns"], report["brax"]["returns"],
                               rtol=1e-5)
    if action_repeat > 1:  # a transition is 3 env steps of reward 1 each until the pole falls
        assert all(ret > length for ret, length in zip(report["brax"]["returns"],
                                                        report["brax"]["lengths"], strict=True))
    assert "native mujoco" in transfer.format_table(report)
    env = environments.make_base_env_from_config(config)  # a step's simulated time: render's fps
    assert env.dt == pytest.approx(action_repeat * env.unwrapped.dt)


def test_transfer_says_so_for_a_task_without_mjcf(run_dir, capsys):
    assert _script("transfer").main([run_dir, "--episodes", "1"]) == 2
    assert "not defined by an MJCF model" in capsys.readouterr().err


def test_opengl_probe_reports_why_a_backend_fails():
    backend, failures = render.opengl_backend(("no-such-gl-backend",), timeout=60)
    assert backend is None and failures["no-such-gl-backend"]


def test_wandb_hook_is_optional(tmp_path):
    if log_lib.wandb_available():
        pytest.skip("wandb is installed here")
    with pytest.raises(ImportError, match="pip install wandb"):
        log_lib.WandbLog("project")

    class Collect:
        def __init__(self):
            self.rows = []

        def write(self, row):
            self.rows.append(row)

    path = tmp_path / "metrics.jsonl"
    path.write_text('{"step": 1, "x": 2.0}\n{"step": 2, "x": null}\n{"step": ')
    collector = Collect()
    assert log_lib.replay_metrics(path, collector) == 2
    assert [row["step"] for row in collector.rows] == [1, 2]


def test_benchmark_merge_keeps_unmeasured_rows_and_the_hand_written_sections(tmp_path):
    benchmark = _script("benchmark")

    def row(env, backend, sps, date):
        return {"env": env, "backend": backend, "num_envs": 8, "ours_sps": sps,
                "date": date, "versions": {"jax": "x"}, "device": "cpu"}

    old = [row("ant", "mjx", 1.0, "old"), row("ant", "generalized", 2.0, "old")]
    merged = benchmark.merge_rows([row("ant", "mjx", 3.0, "new")], old)
    assert [(r["backend"], r["ours_sps"], r["date"]) for r in merged] == [
        ("mjx", 3.0, "new"), ("generalized", 2.0, "old")]
    (tmp_path / "RESULTS.md").write_text("# old table\n\n## Notes by hand\nkept\n")
    benchmark.write_results(merged, tmp_path, tiny=False)
    text = (tmp_path / "RESULTS.md").read_text()
    assert "old table" not in text and text.endswith("## Notes by hand\nkept\n"), text
    assert "| ant | mjx | - | cold | - | 8 |" in text
    assert "| ant | generalized | scan | cold | - | 8 |" in text
    assert json.loads((tmp_path / "results.json").read_text()) == merged


def test_benchmark_a_row_with_the_while_solver_loop_is_a_row_of_its_own(tmp_path, monkeypatch):
    benchmark = _script("benchmark")
    old = {"env": "ant", "backend": "generalized", "num_envs": 8, "ours_sps": 1.0,
           "date": "old", "device": "cpu", "versions": {}}  # before solver_loop: scan
    new = {**old, "ours_sps": 2.0, "date": "new", "solver_loop": "while"}
    merged = benchmark.merge_rows([new], [old])
    assert merged == [new, old]
    assert benchmark.merge_rows([{**new, "solver_loop": "scan"}], [old])[0]["date"] == "new"
    benchmark.write_results(merged, tmp_path, tiny=False)
    text = (tmp_path / "RESULTS.md").read_text()
    assert "| ant | generalized | while | cold | - | 8 |" in text
    assert "| ant | generalized | scan | cold | - | 8 |" in text
    note = '- ant/generalized/8 (while loop): ours and raw: our contact solver, solver_loop="while"'
    assert note in text
    # --solver-loop reaches the generalized rows' configs and leaves the mjx rows alone.
    seen = []
    monkeypatch.setattr(benchmark, "run_parent", lambda args, rows: seen.extend(rows) or 0)
    monkeypatch.setattr(benchmark, "default_backend", lambda: "gpu")
    assert benchmark.main(["--rows", "ant/generalized,ant/mjx", "--solver-loop", "while"]) == 0
    assert {r.name: benchmark._ours_config(r).solver_loop for r in seen} == {
        "ant/generalized/4096/while": "while", "ant/mjx/4096": ppo_jax.PPOConfig.solver_loop}


def test_benchmark_start_repeats_alternate_and_report_medians(tmp_path, monkeypatch):
    # --start-repeats 3: the row's own pair, then start-only pairs with the order turned
    # round every other round; the table's start is the median, each process is kept.
    benchmark = _script("benchmark")
    order, starts = [], {"ours": iter([30.0, 20.0, 22.0]), "brax": iter([40.0, 44.0, 60.0])}

    def fake_run(cmd, env, **kwargs):
        kind = cmd[cmd.index("--worker") + 1]
        row = json.loads(cmd[cmd.index("--row") + 1])
        order.append((kind, row["stop_after"] == "start"))
        result = {"errors": [], "raw_sps": 100.0, "raw_process": "own"} if kind == "raw" else {
            "errors": [], f"{kind}_first_iter_s": next(starts[kind]), f"{kind}_compile_s": 10.0}
        Path(cmd[cmd.index("--result") + 1]).write_text(json.dumps(result))
        return subprocess.CompletedProcess(cmd, 0, stdout="")

    monkeypatch.setattr(benchmark.subprocess, "run", fake_run)
    monkeypatch.setattr(benchmark, "default_backend", lambda: "gpu")
    out = tmp_path / "out"
    assert benchmark.main(["--rows", "ant/mjx", "--start-repeats", "3", "--out", str(out),
                           "--no-merge"]) == 0
    assert order == [("raw", False), ("ours", False), ("brax", False), ("brax", True),
                     ("ours", True), ("ours", True), ("brax", True)]
    row = json.loads((out / "results.json").read_text())[0]
    assert [r["first_iter_s"] for r in row["ours_start_runs"]] == [30.0, 20.0, 22.0]
    assert (row["ours_first_iter_s"], row["brax_first_iter_s"]) == (22.0, 44.0)
    assert row["ours_first_over_brax_first"] == 0.5
    text = (out / "RESULTS.md").read_text()
    assert ("start->1st iteration ours/Brax 0.50 against the target 0.5 (medians over fresh "
            "processes: ours 20.0-30.0 s (3), Brax 40.0-60.0 s (3))") in text
    with pytest.raises(SystemExit) as exit_info:
        benchmark.main(["--rows", "ant/mjx", "--start-repeats", "0"])
    assert exit_info.value.code == 2


def test_benchmark_reset_processes_time_each_other_mode_in_a_worker_of_its_own(tmp_path,
                                                                              monkeypatch):
    # --reset-processes: ours' own worker skips the other reset modes; each runs in an ours
    # worker of its own that only times the rate, with the mode as a change to the preset.
    benchmark = _script("benchmark")
    spawned = []

    def fake_run(cmd, env, **kwargs):
        kind = cmd[cmd.index("--worker") + 1]
        row = json.loads(cmd[cmd.index("--row") + 1])
        mode = benchmark._ours_config(benchmark.Row(**row)).reset  # the preset's, or --set's
        spawned.append((kind, mode, row["stop_after"] == "rate", row["reset_variants"]))
        rates = {"cached": 90.0, "random": 120.0, "rollout": 100.0}
        result = {"errors": [], "raw_sps": 200.0, "raw_process": "own"} if kind == "raw" else {
            "errors": [], "ours_sps": rates[mode], "ours_compile_s": 10.0,
            "ours_iteration_s": 1.0, "reset": mode}
        Path(cmd[cmd.index("--result") + 1]).write_text(json.dumps(result))
        return subprocess.CompletedProcess(cmd, 0, stdout="")

    monkeypatch.setattr(benchmark.subprocess, "run", fake_run)
    monkeypatch.setattr(benchmark, "default_backend", lambda: "gpu")
    out = tmp_path / "out"
    assert benchmark.main(["--rows", "ant/mjx", "--no-brax", "--reset-processes",
                           "--out", str(out), "--no-merge"]) == 0
    # brax_ant's mode on mjx is random; the other two each get a worker.
    assert spawned == [("raw", "random", False, True), ("ours", "random", False, False),
                       ("ours", "rollout", True, False), ("ours", "cached", True, False)]
    row = json.loads((out / "results.json").read_text())[0]
    assert (row["ours_sps"], row["ours_cached_sps"], row["ours_rollout_sps"]) == (
        120.0, 90.0, 100.0)
    assert row["ours_cached_over_raw"] == 0.45 and row["reset_variants_process"] == "own"
    text = (out / "RESULTS.md").read_text()
    assert "the other reset modes each in a process of its own" in text
    assert 'reset="cached": ours/raw 0.45' in text
    # Without the flag ours' worker times them after the preset's mode, in its process.
    spawned.clear()
    assert benchmark.main(["--rows", "ant/mjx", "--no-brax", "--out", str(out),
                           "--no-merge"]) == 0
    assert spawned == [("raw", "random", False, True), ("ours", "random", False, True)]


@pytest.mark.parametrize("ratio, note", [
    (0.7997, "ours/raw 0.7997 against the target 0.8 (missed by 0.0003)"),
    (0.7, "ours/raw 0.70 against the target 0.8 (missed by 0.10)"),
    (0.8, "ours/raw 0.80 against the target 0.8 (met)")])
def test_benchmark_notes_a_near_miss_of_the_raw_target_with_enough_digits(tmp_path, ratio,
                                                                          note):
    benchmark = _script("benchmark")
    row = {"env": "ant", "backend": "mjx", "num_envs": 8, "ours_over_raw": ratio,
           "date": "d", "device": "cpu", "versions": {}}
    benchmark.write_results([row], tmp_path, tiny=False)
    assert note in (tmp_path / "RESULTS.md").read_text()


def test_benchmark_raw_first_times_raw_before_ours_and_drops_the_start(tmp_path, monkeypatch):
    # --raw-first: the worker times the raw step before ours' programs exist (raw_first_sps)
    # and again after (raw_sps); such a row's start is not a start, so it records none.
    benchmark = _script("benchmark")
    row = dataclasses.replace(benchmark.TINY_ROWS[0], raw_first=True, evaluate=False,
                              sgd_breakdown=False, reset_variants=False)
    order = []
    real_raw = benchmark.measure_raw

    def raw(row, rec, budget_end, solver_loop, field="raw"):
        order.append(field)
        real_raw(row, rec, budget_end, solver_loop, field=field)

    def train_ours(row, config, **kwargs):
        order.append("ours")
        return None, dict(sps=1.0, iteration_s=1.0, iteration_s_spread=[1.0, 1.0],
                          compile_s=1.0, init_s=1.0, first_call_s=1.0, iterations=2,
                          first_done=benchmark._now(), episode_return=float("nan"))

    monkeypatch.setattr(benchmark, "measure_raw", raw)
    monkeypatch.setattr(benchmark, "_train_ours", train_ours)
    rec = benchmark._Recorder(str(tmp_path / "result.json"))
    benchmark.worker_ours(row, rec, benchmark._now(), benchmark._now() + 120.0)
    assert order == ["raw_first", "ours", "raw_after"]
    assert rec.data["errors"] == []
    assert rec.data["raw_first_sps"] > 0 and rec.data["raw_after_sps"] > 0
    assert "raw_sps" not in rec.data  # the raw worker's, in a process of its own
    assert rec.data["raw_first_steps_per_call"] == rec.data["raw_after_steps_per_call"]
    assert rec.data["ours_first_iter_s"] is None and rec.data["ours_start_marks"] is None
    # Without it: no raw before ours, and the start's pieces as seconds from the launch.
    order.clear()
    launched = benchmark._now() - 10.0
    monkeypatch.setattr(benchmark, "_train_ours", lambda row, config, **kwargs: (
        None, {**train_ours(row, config)[1], "first_done": launched + 9.0,
               "marks": {"begin": launched + 2.0, "step_lowered": None,
                         "first_iteration": launched + 9.0}}))
    rec = benchmark._Recorder(str(tmp_path / "result2.json"))
    benchmark.worker_ours(dataclasses.replace(row, raw_first=False), rec, launched,
                          benchmark._now() + 120.0)
    assert order == ["ours", "raw_after"] and rec.data["ours_first_iter_s"] == 9.0
    # A rate-only worker (--reset-processes) trains, records its rate and stops.
    order.clear()
    rec_rate = benchmark._Recorder(str(tmp_path / "result3.json"))
    benchmark.worker_ours(dataclasses.replace(row, stop_after="rate", raw_first=False,
                                              sgd_breakdown=True),
                          rec_rate, launched, benchmark._now() + 120.0)
    assert order == ["ours"] and rec_rate.data["ours_sps"] == 1.0
    marks = rec.data["ours_start_marks"]
    assert list(marks) == ["worker", "begin", "first_iteration"]
    assert 10.0 <= marks["worker"] < 20.0 and marks["first_iteration"] == 9.0
    # The flag reaches every row, and the start-only workers of --start-repeats drop it.
    seen = []
    monkeypatch.setattr(benchmark, "run_parent", lambda args, rows: seen.extend(rows) or 0)
    monkeypatch.setattr(benchmark, "default_backend", lambda: "gpu")
    assert benchmark.main(["--rows", "ant/mjx,ant/generalized", "--raw-first"]) == 0
    assert [r.raw_first for r in seen] == [True, True]
    spawned = []

    def spawn(kind, probe, *args, **kwargs):
        spawned.append(probe.raw_first)
        return {"errors": [], "ours_first_iter_s": 20.0}

    monkeypatch.setattr(benchmark, "_spawn", spawn)
    data = {"ours_first_iter_s": None}
    benchmark.repeat_starts(seen[0], data, 2, benchmark._now() + 600.0, tmp_path, print,
                            brax=False)
    assert spawned == [False] and data["ours_first_iter_s"] == 20.0


def test_benchmark_raw_worker_times_the_raw_step_in_a_process_of_its_own(tmp_path):
    # The table's raw rate comes from a worker that runs nothing else; ours' worker times
    # the same program after ours (raw_after_sps), and the note sets the two side by side.
    benchmark = _script("benchmark")
    row = benchmark.TINY_ROWS[0]
    rec = benchmark._Recorder(str(tmp_path / "raw.json"))
    benchmark.worker_raw(row, rec, benchmark._now(), benchmark._now() + 120.0)
    assert rec.data["errors"] == [] and rec.data["raw_process"] == "own"
    assert rec.data["raw_sps"] > 0 and rec.data["raw_steps_per_call"] == row.raw_steps * 8
    base = {"env": "ant", "backend": "mjx", "num_envs": 8, "date": "d", "device": "gpu",
            "versions": {}}
    rows = [{**base, "raw_sps": 200.0, "raw_after_sps": 150.0, "raw_process": "own"},
            {**base, "num_envs": 16, "raw_sps": 100.0}]
    benchmark.write_results(rows, tmp_path, tiny=False)
    text = (tmp_path / "RESULTS.md").read_text()
    assert "- ant/mjx/8: raw in its own process; after ours in ours' process 150 (0.75 of it)" \
        in text, text
    assert "- ant/mjx/16: raw timed after ours in ours' process" in text, text


def test_benchmark_gpu_names_why_jax_has_no_backend(monkeypatch, capsys):
    # An XLA flag that XLA does not know stops JAX from starting; the error says so.
    benchmark = _script("benchmark")
    monkeypatch.setenv("XLA_FLAGS", "--xla_no_such_flag=true")
    with pytest.raises(SystemExit) as exit_info:
        benchmark.main(["--gpu", "--rows", "ant/mjx"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "default backend here is unknown (" in err and "--xla_no_such_flag" in err, err


def test_benchmark_set_changes_the_preset_in_a_row_of_its_own(tmp_path, monkeypatch, capsys):
    benchmark = _script("benchmark")
    seen = []
    monkeypatch.setattr(benchmark, "run_parent", lambda args, rows: seen.extend(rows) or 0)
    monkeypatch.setattr(benchmark, "default_backend", lambda: "gpu")
    assert benchmark.main(["--rows", "ant/mjx", "--set", "gae_unroll=5",
                           "--set", "reset=rollout"]) == 0
    config = benchmark._ours_config(seen[0])
    assert (config.gae_unroll, config.reset) == (5, "rollout")
    # Without --set a row takes the preset's fields for its backend (brax_ant: random on mjx).
    resets = {(r.env, r.backend): benchmark._ours_config(r).reset for r in benchmark.GPU_ROWS
              if r.env == "ant"}
    assert resets == {("ant", "mjx"): "random", ("ant", "generalized"): "cached"}, resets
    # The preset's XLA schedule compiles ours, the raw step and Brax's trainer alike.
    ant = {r.backend: r for r in benchmark.GPU_ROWS if r.env == "ant"}
    generalized, mjx = ant["generalized"], ant["mjx"]
    assert benchmark._compiler_options(generalized) == {
        "xla_gpu_command_buffer_scheduling_mode": "CONCURRENT",
        "xla_llvm_disable_expensive_passes": True}
    assert benchmark._compiler_options(mjx) is None
    launched = []
    monkeypatch.setattr(benchmark.subprocess, "run", lambda cmd, **kw: launched.append(
        kw["env"].get("XLA_FLAGS")) or subprocess.CompletedProcess(cmd, 0, stdout=""))
    monkeypatch.setenv("XLA_FLAGS", "--xla_dump_to=/tmp/somewhere")
    for row in (generalized, mjx):
        for kind in ("ours", "brax"):
            benchmark._spawn(kind, row, tmp_path, 10.0, open(os.devnull, "w"))
    dump = "--xla_dump_to=/tmp/somewhere"
    assert launched == [dump, f"{dump} --xla_gpu_command_buffer_scheduling_mode=CONCURRENT "
                        "--xla_llvm_disable_expensive_passes=true", dump, dump], launched
    # The row travels to the worker as JSON and comes back whole.
    row = benchmark.Row(**json.loads(json.dumps(dataclasses.asdict(seen[0]))))
    assert benchmark._ours_config(row) == config
    for bad, message in ((["--set", "gae_unrol=5"], "PPOConfig has no field 'gae_unrol'"),
                         (["--set", "gae_unroll"], "expected FIELD=VALUE, got 'gae_unroll'"),
                         (["--set", "gae_unroll=0"], "gae_unroll"),
                         (["--set", "action_repeat=4"], "action_repeat=4: the table compares")):
        with pytest.raises(SystemExit) as exit_info:
            benchmark.main(["--rows", "ant/mjx", *bad])
        assert exit_info.value.code == 2
        err = capsys.readouterr().err
        assert "--set: " in err and message in err, err
    plain = {"env": "ant", "backend": "mjx", "num_envs": 8, "ours_sps": 1.0, "date": "old",
             "device": "cpu", "versions": {}}
    changed = {**plain, "ours_sps": 2.0, "date": "new", "config_changes": {"gae_unroll": 5}}
    assert benchmark.merge_rows([changed], [plain]) == [changed, plain]
    benchmark.write_results([changed, plain], tmp_path, tiny=False)
    text = (tmp_path / "RESULTS.md").read_text()
    assert "| ant | mjx | - | cold | gae_unroll=5 | 8 |" in text
    assert "| ant | mjx | - | cold | - | 8 |" in text
    assert "- ant/mjx/8 (gae_unroll=5): the preset with gae_unroll=5 (--set)" in text


def test_benchmark_records_what_each_worker_found_in_the_compile_cache(tmp_path, monkeypatch):
    benchmark = _script("benchmark")
    assert benchmark.cache_state(set(), {"a-cache"}) == "cold"
    assert benchmark.cache_state({"a-cache"}, {"a-cache", "b-cache"}) == "cold"
    assert benchmark.cache_state({"a-cache"}, {"a-cache"}) == "warm"
    assert benchmark.cache_state(set(), set()) == "none"
    # A stand-in worker that keeps one program per kind: the first run of each kind fills
    # the cache, the second finds it there; the worker sees the folder in its environment.
    cache = tmp_path / "cache"
    cache.mkdir()
    seen = []

    def fake_run(cmd, env, **kwargs):
        seen.append(env.get("JAX_COMPILATION_CACHE_DIR"))
        kind = cmd[cmd.index("--worker") + 1]
        (cache / f"{kind}-cache").write_text("x")
        Path(cmd[cmd.index("--result") + 1]).write_text(json.dumps({"errors": []}))
        return subprocess.CompletedProcess(cmd, 0, stdout="")

    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.setattr(benchmark.subprocess, "run", fake_run)
    row = benchmark.TINY_ROWS[0]
    with open(tmp_path / "log", "w") as log:
        states = [benchmark._spawn(kind, row, tmp_path, 10.0, log, cache=cache)
                  [f"{kind}_compile_cache"] for kind in ("ours", "brax", "ours", "brax")]
        plain = benchmark._spawn("ours", row, tmp_path, 10.0, log)
    assert states == ["cold", "cold", "warm", "warm"]
    assert seen == [str(cache)] * 4 + [None]
    assert "ours_compile_cache" not in plain
    # A warm row stands beside the cold one, and says so.
    cold = {"env": "ant", "backend": "mjx", "num_envs": 8, "ours_sps": 1.0, "date": "cold",
            "versions": {}, "device": "cpu",
            "ours_compile_cache": "cold", "brax_compile_cache": "cold"}
    warm = {**cold, "date": "warm", "ours_compile_cache": "warm", "brax_compile_cache": "warm"}
    assert benchmark.row_cache_state(cold) is None
    assert benchmark.row_cache_state(warm) == "warm"
    assert benchmark.row_cache_state({**warm, "brax_compile_cache": "cold"}) == "mixed"
    warm["compile_cache"] = "warm"
    assert benchmark.merge_rows([warm], [cold]) == [warm, cold]
    benchmark.write_results([warm, cold], tmp_path, tiny=False)
    text = (tmp_path / "RESULTS.md").read_text()
    assert "| ant | mjx | - | warm | - | 8 |" in text and "| ant | mjx | - | cold | - | 8 |" in text
    assert ("- ant/mjx/8 (warm compile cache): JAX's compile cache at start: ours warm, "
            "Brax warm") in text


def test_benchmark_merge_keeps_the_old_row_where_the_new_one_measured_less():
    benchmark = _script("benchmark")
    old = [{"env": "ant", "backend": "mjx", "num_envs": 8, "ours_sps": 1.0, "date": "old"}]
    failed = {"env": "ant", "backend": "mjx", "num_envs": 8, "date": "new",
              "errors": ["skipped: out of time budget"]}
    assert benchmark.merge_rows([failed], old) == old
    assert benchmark.merge_rows([failed], []) == [failed]  # no earlier row: the failure shows
    # A re-run that measured only some figures leaves the fuller old row, carrying the re-run.
    raw_only = {**failed, "raw_sps": 5.0}
    assert benchmark.merge_rows([raw_only], old) == [{**old[0], "partial_rerun": raw_only}]
    both = {**raw_only, "ours_sps": 2.0}
    assert benchmark.merge_rows([both], old) == [both]  # measured all the old row had
    assert benchmark.merge_rows([old[0]], [raw_only]) == [{**raw_only, "partial_rerun": old[0]}]


def test_benchmark_profile_splits_an_iteration_into_its_timed_parts():
    benchmark = _script("benchmark")
    parts = benchmark.profile(0.400, 0.250, 0.120, 0.270)
    assert parts["acting beyond the raw step (policy, wrappers, resets)"] == pytest.approx(0.020)
    assert parts["rest (GAE inputs, statistics, the program's glue)"] == pytest.approx(0.010)
    assert sum(v for k, v in parts.items() if k != "total") == pytest.approx(0.400)
    lumped = benchmark.profile(0.400, 0.250, 0.120, None)  # the acting half not timed
    assert lumped["rest (policy, wrappers, reset, GAE inputs)"] == pytest.approx(0.030)


def test_benchmark_notes_a_partial_rerun(tmp_path):
    benchmark = _script("benchmark")
    old = {"env": "humanoid", "backend": "mjx", "num_envs": 8, "ours_sps": 1.0,
           "brax_sps": 2.0, "date": "old", "device": "cpu", "versions": {"jax": "x"}}
    rerun = {"env": "humanoid", "backend": "mjx", "num_envs": 8, "ours_sps": 3.0,
             "date": "new", "device": "gpu", "errors": ["brax worker timed out after 56 s"]}
    benchmark.write_results(benchmark.merge_rows([rerun], [old]), tmp_path, tiny=False)
    text = (tmp_path / "RESULTS.md").read_text()
    assert "a later run (gpu, new) measured only ours_sps 3 (errors: brax worker timed out" \
        in text, text


def test_benchmark_rows_at_another_number_of_envs():
    benchmark = _script("benchmark")
    args = benchmark.argparse.Namespace(tiny=False, mjx=False,
                                        rows="ant/generalized,ant/mjx/2048,ant/mjx")
    rows = benchmark.selected_rows(args)
    assert [(r.env, r.backend, r.num_envs) for r in rows] == [
        ("ant", "mjx", 2048), ("ant", "mjx", 4096), ("ant", "generalized", 4096)]
    assert rows[0].name == "ant/mjx/2048"
    assert benchmark.brax_kwargs(rows[0])["batch_size"] == 2048 * 16 // 32


@pytest.mark.parametrize("argv, message", [
    (["--tiny", "--rows", "inverted_pendulum/generalized,foo/bar"],
     "--rows: unknown row(s) foo/bar; this mode has: inverted_pendulum/generalized"),
    (["--rows", "ant/spring"],
     "--rows: unknown row(s) ant/spring; this mode has: ant/mjx, ant/generalized"),
    (["--rows", "ant/mjx/2048/1"], "--rows: unknown row(s) ant/mjx/2048/1;"),
    (["--rows", "ant/mjx/many"], "--rows: ant/mjx/many: the number of envs must be a positive "
     "integer that gives whole minibatches (32 of them, 16 Brax unrolls per env)"),
    (["--rows", "ant/mjx/1"], "--rows: ant/mjx/1: the number of envs must be a positive"),
])
def test_benchmark_rejects_unknown_rows_and_writes_nothing(tmp_path, capsys, argv, message):
    benchmark = _script("benchmark")
    with pytest.raises(SystemExit) as exit_info:
        benchmark.main([*argv, "--out", str(tmp_path / "out")])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_benchmark_gpu_table_refuses_a_machine_without_gpu(tmp_path, capsys):
    import jax

    if jax.default_backend() != "cpu":
        pytest.skip("this checks the refusal on a CPU-only machine")
    benchmark = _script("benchmark")
    with pytest.raises(SystemExit) as exit_info:
        benchmark.main(["--gpu", "--rows", "ant/mjx", "--out", str(tmp_path / "out")])
    assert exit_info.value.code == 2
    assert "--gpu: the GPU table needs a GPU, and JAX's default backend here is cpu" in (
        capsys.readouterr().err)
    assert not (tmp_path / "out").exists()


def test_benchmark_notes_what_one_and_a_half_times_brax_asks_of_the_raw_rate(tmp_path):
    benchmark = _script("benchmark")
    rows = [{"env": "ant", "backend": backend, "num_envs": 8, "raw_sps": raw,
             "raw_process": "own", "brax_sps": 80.0, "date": "d", "versions": {},
             "device": "cpu"} for backend, raw in (("generalized", 100.0), ("mjx", 200.0))]
    benchmark.write_results(rows, tmp_path, tiny=False)
    text = (tmp_path / "RESULTS.md").read_text()
    assert ("ant/generalized/8: raw in its own process; 1.5x Brax is 1.20 of the raw env "
            "rate, above it: out of reach") in text
    assert "ant/mjx/8: raw in its own process; 1.5x Brax is 0.60 of the raw env rate\n" in text


def test_benchmark_evaluator_ignores_what_an_env_computes_after_its_episode_ended():
    # Brax's raw envs do not reset: a fallen Ant keeps being simulated and may blow up to
    # NaN after its episode ended. The first-episode return must not see that.
    import jax
    import jax.numpy as jnp
    from brax.envs.base import State

    benchmark = _script("benchmark")

    class Toy:  # reward 1 a step, done at step 3 (slot 0) or 5 (slot 1), NaN after 4
        def reset(self, key):
            return State(pipeline_state=None, obs=jnp.zeros(2), reward=jnp.zeros(()),
                         done=jnp.zeros(()), metrics={},
                         info={"t": jnp.zeros(()), "end": 3.0 + 2.0 * (key[-1] % 2)})

        def step(self, state, action):
            t = state.info["t"] + 1
            reward = jnp.where(t > 4, jnp.nan, 1.0)
            obs = jnp.where(t > 4, jnp.nan, state.obs + action)
            return state.replace(obs=obs, reward=reward, done=(t >= state.info["end"]) * 1.0,
                                 info={**state.info, "t": t})

    def act(params, obs, key):
        return jnp.zeros_like(obs)

    key = jax.random.PRNGKey(0)
    ends = np.asarray([3.0 + 2.0 * (int(k[-1]) % 2)
                       for k in jax.random.split(jax.random.split(key)[0], 8)])
    mean = float(benchmark._first_episode_return(Toy(), act, None, key, num_envs=8,
                                                 episode_length=10))
    # Slots ending at 3 score 3; slots meant to end at 5 hit NaN at 5 and keep 4.
    assert np.isfinite(mean) and mean == pytest.approx(np.mean(np.minimum(ends, 4.0)))
    assert set(ends) == {3.0, 5.0}, ends  # both kinds of slot are in the batch


def test_bench_reset_times_every_mode_and_writes_the_report(tmp_path, capsys):
    out = tmp_path / "reset.json"
    bench = _script("bench_reset")
    assert bench.main(["--tasks", "pendulum", "--lanes", "2", "--calls", "2",
                       "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    assert DEVICE_FACTS <= report.keys() and report["platform"] == "cpu"
    (row,) = report["rows"]
    assert set(row["median_seconds"]) == {f"{mode} {part}" for mode in ("random", "rollout",
                                                                        "cached")
                                          for part in ("env", "rollout", "iteration")}
    assert all(seconds > 0 for seconds in row["median_seconds"].values())
    assert row["lanes"] == 2 and row["iterations_per_run"] == 489
    for mode, shares in row["run_seconds"].items():  # the shares add up to the iteration
        median = {part: row["median_seconds"][f"{mode} {part}"] for part in bench.PARTS}
        assert shares["env"] == pytest.approx(median["env"] * 489)
        assert shares["env"] + shares["policy"] + shares["learn"] == pytest.approx(
            shares["iteration"]) == pytest.approx(median["iteration"] * 489)
    printed = capsys.readouterr().out
    assert "pendulum: random/rollout " in printed and "pendulum cached: a 1M-step run" in printed


def test_bench_reset_times_only_the_modes_asked_for_at_the_time_limit_given(tmp_path):
    out = tmp_path / "reset.json"
    assert _script("bench_reset").main(["--tasks", "pendulum", "--lanes", "1", "--calls", "1",
                                        "--modes", "cached", "--episode-length", "50",
                                        "--actors", "128", "--sgd-unroll", "4",
                                        "--out", str(out)]) == 0
    (row,) = json.loads(out.read_text())["rows"]
    assert row["episode_length"] == 50
    assert (row["num_envs"], row["unroll_length"], row["sgd_unroll"]) == (128, 16, 4)
    assert set(row["median_seconds"]) == {"cached env", "cached rollout", "cached iteration"}
    assert set(row["compile_seconds"]) == set(row["median_seconds"])
    assert set(row["run_seconds"]) == {"cached"} and "random_over_rollout" not in row


def test_bench_reset_times_only_the_parts_asked_for(tmp_path, capsys):
    out = tmp_path / "reset.json"
    assert _script("bench_reset").main(["--tasks", "pendulum", "--lanes", "1", "--calls", "1",
                                        "--modes", "random,rollout", "--parts", "iteration",
                                        "--out", str(out)]) == 0
    (row,) = json.loads(out.read_text())["rows"]
    assert set(row["median_seconds"]) == {"random iteration", "rollout iteration"}
    for shares in row["run_seconds"].values():  # no env or rollout part: no split
        assert set(shares) == {"iteration"}
    assert set(row["random_over_rollout"]) == {"iteration"}
    assert "pendulum rollout: a 1M-step run: iteration " in capsys.readouterr().out


@pytest.mark.parametrize("argv, message", [
    (["--lanes", "0"], "--lanes: must be a positive integer, got 0"),
    (["--tasks", "nope"], "--tasks: unknown environment 'nope'"),
    (["--episode-length", "0"], "--episode-length: must be a positive integer, got 0"),
    (["--actors", "100"], "--actors: the horizon 2048 must divide by it, got 100"),
    (["--sgd-unroll", "0"], "--sgd-unroll: must be a positive integer, got 0"),
    (["--parts", "env,sgd"], "--parts: got 'env,sgd'; choose from env, rollout, iteration"),
    (["--modes", "rollout,fresh"],
     "--modes: got 'rollout,fresh'; choose from random, rollout, cached"),
])
def test_bench_reset_refuses_bad_input_and_writes_nothing(tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit) as exit_info:
        _script("bench_reset").main([*argv, "--out", str(tmp_path / "reset.json")])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "reset.json").exists()


def test_bench_solver_loop_keeps_the_rows_of_a_cut_off_run(tmp_path, monkeypatch):
    bench = _script("bench_solver_loop")
    rates = {"brax/hopper": {"while": 2.0, "scan": 1.0, "parallel": 4.0}}

    def fake_task(task, num_envs, steps, calls):
        if task not in rates:
            raise KeyboardInterrupt  # the run is cut off during the second task
        return {"task": task, **{loop: {"sps": sps} for loop, sps in rates[task].items()}}

    monkeypatch.setattr(bench, "bench_task", fake_task)
    out = tmp_path / "loops.json"
    with pytest.raises(KeyboardInterrupt):
        bench.main(["--tasks", "brax/hopper,brax/walker2d", "--table1-steps", "8",
                    "--out", str(out)])
    report = json.loads(out.read_text())
    assert [row["task"] for row in report["rows"]] == ["brax/hopper"]
    assert report["table1_env_seconds"] == {"while": 4.0, "scan": 8.0, "parallel": 2.0}
    assert report["faster"] == "parallel" and DEVICE_FACTS <= report.keys()


def test_check_solver_precision_rounds_to_tf32_and_refuses_bad_input(capsys):
    check = _script("check_solver_precision")
    one = np.float32(1.0)
    values = np.array([1 + 2.0**-12, 1 + 2.0**-10, 1 + 3 * 2.0**-12, -(1 + 2.0**-12)], np.float32)
    assert np.asarray(check.tf32(jnp.asarray(values))).tolist() == [
        one, 1 + 2.0**-10, 1 + 2.0**-10, -one]
    with pytest.raises(SystemExit) as exit_info:
        check.main(["--tasks", "brax/nope"])
    assert exit_info.value.code == 2
    assert "--tasks:" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        check.main(["--num-envs", "0"])


def test_learning_parity_brax_advantages_equal_brax_compute_gae_with_truncations():
    from brax.training.agents.ppo import losses as brax_losses

    parity = _script("learning_parity")
    rng = np.random.default_rng(3)
    steps, envs, gamma, lam = 12, 6, 0.97, 0.95
    rewards = rng.normal(size=(steps, envs)).astype(np.float32)
    values = rng.normal(size=(steps, envs)).astype(np.float32)
    last_value = rng.normal(size=envs).astype(np.float32)
    ends = rng.random((steps, envs))
    terminations = (ends < 0.1).astype(np.float32)
    truncations = ((ends >= 0.1) & (ends < 0.25)).astype(np.float32)
    assert terminations.any() and truncations.any()
    # Ours bootstraps from V(s_{t+1}) where the episode goes on; an ended step's final-obs
    # value is arbitrary here, as Brax never reads it.
    following = np.concatenate([values[1:], last_value[None]], axis=0)
    ended = np.maximum(terminations, truncations) > 0
    bootstrap = np.where(ended, rng.normal(size=(steps, envs)), following).astype(np.float32)

    _, brax_advantages = brax_losses.compute_gae(
        truncation=jnp.asarray(truncations), termination=jnp.asarray(terminations),
        rewards=jnp.asarray(rewards), values=jnp.asarray(values),
        bootstrap_value=jnp.asarray(last_value), lambda_=lam, discount=gamma)
    ours_returns = ppo_jax.gae(rewards, values, bootstrap, terminations, truncations,
                               gamma=gamma, lam=lam)[1]
    for unroll in (1, 4):
        advantages, returns = parity.brax_style_gae(
            jnp.asarray(rewards), jnp.asarray(values), jnp.asarray(bootstrap), terminations,
            truncations, gamma=gamma, lam=lam, unroll=unroll)
        np.testing.assert_allclose(advantages, brax_advantages, atol=1e-5)
        np.testing.assert_allclose(returns, ours_returns, atol=1e-6)  # the target stays ours


def test_learning_parity_runs_ours_and_records_the_run(tmp_path, capsys):
    parity = _script("learning_parity")
    out = tmp_path / "parity.json"
    assert parity.main(["--run", "ours", "--brax-advantages", "--set", "gae_unroll=2",
                        "--env", "inverted_pendulum", "--preset", "brax_inverted_pendulum",
                        "--num-envs", "4", "--brax-unroll", "4", "--unrolls-per-env", "2",
                        "--num-minibatches", "2", "--epochs", "1", "--updates", "2",
                        "--eval-every", "1", "--eval-envs", "2", "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    assert DEVICE_FACTS <= report.keys()
    run = report["runs"]["ours_gae_unroll=2_brax_advantages"]
    assert run["config"]["gae_unroll"] == 2 and run["brax_advantages"]
    assert [e["steps"] for e in run["evals"]] == [0, 32, 64]
    assert all(math.isfinite(e["eval_return"]) for e in run["evals"])
    with pytest.raises(SystemExit) as exit_info:
        parity.main(["--run", "ours", "--set", "gae_unrol=3", "--out", str(out)])
    assert exit_info.value.code == 2
    assert "PPOConfig has no field 'gae_unrol'" in capsys.readouterr().err


def test_bench_startup_times_each_part_in_its_own_process(tmp_path, capsys):
    startup = _script("bench_startup")
    out = tmp_path / "startup.json"
    tiny = ["--preset", "pendulum", "--set", "num_envs=2", "--set", "unroll_length=8",
            "--set", "num_minibatches=2", "--set", "num_epochs=1"]
    assert startup.main([*tiny, "--parts", "timeline,learn,halves,overlapped,"
                         "overlapped_step_first", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["changes"] == {"num_envs": 2, "unroll_length": 8, "num_minibatches": 2,
                                 "num_epochs": 1}
    timeline, learn, halves, overlapped, step_first = result["parts"]
    # The runner's own start: the step lowered after init's lowering, or (step first) before.
    for record, before, after in ((overlapped, "init_lowered", "step_lowering_began"),
                                  (step_first, "step_lowering_began", "init_lowered")):
        marks = record["seconds_from_start"]
        assert list(marks.values()) == sorted(marks.values())
        assert list(marks).index(before) < list(marks).index(after), record["part"]
        assert marks["init_traced"] < marks["step_lowered"] < marks["compile"]
        assert marks["init_compiled"] < marks["init"] < marks["first_call"]
    # Both halves compiled side by side: the wall time is at least the longer one's.
    assert halves["lower_s"] > 0 and len(halves["compile_each_s"]) == 2
    assert max(halves["compile_each_s"]) <= halves["compile_s"] + 0.05
    assert (timeline["part"], learn["part"], timeline["platform"]) == ("timeline", "learn", "cpu")
    stamps = timeline["seconds_from_start"]
    assert list(stamps) == ["import_jax", "backend", "import_ppo_jax", "env", "make_update_step",
                            "eval_shape_init", "lower", "init", "compile", "first_call"]
    assert list(stamps.values()) == sorted(stamps.values()) and stamps["compile"] > 0
    assert stamps["import_jax"] > 0.05  # jax is not imported before the child's first stamp
    assert learn["lower_s"] > 0 and learn["compile_s"] > 0
    assert 1 <= result["host_cpus"] <= (os.cpu_count() or 1)
    # Bad input: one line naming what is wrong, exit 2, nothing written.
    bad = tmp_path / "bad.json"
    assert startup.main([*tiny, "--set", "num_env=2", "--out", str(bad)]) == 2
    assert "PPOConfig has no field 'num_env'" in capsys.readouterr().err
    assert startup.main([*tiny, "--parts", "timeline,fuse", "--out", str(bad)]) == 2
    assert "--parts: unknown fuse" in capsys.readouterr().err
    assert not bad.exists()


def test_profile_step_attributes_kernels_to_the_library_scopes(tmp_path, capsys):
    profile = _script("profile_step")
    out = tmp_path / "profile"
    code = profile.main(["--preset", "pendulum", "--set", "num_envs=4", "--set",
                         "unroll_length=32", "--set", "num_minibatches=2", "--set",
                         "num_epochs=2", "--iterations", "2", "--out", str(out)])
    assert code == 0
    summary = json.loads((out / "profile.json").read_text())
    assert DEVICE_FACTS <= summary.keys()
    assert summary["iterations"] == 2 and len(summary["wall_ms"]) == 2
    assert 0 < summary["busy_ms"] <= summary["span_ms"] + 1e-6
    # Every scope of one iteration ran some kernel (the CPU's thunks stand in for kernels).
    for scope in ("env_step", "policy", "loss_grad", "optimizer", "gae_inputs"):
        assert summary["by_scope"][scope]["kernels"] > 0, scope
    assert sum(v["gaps"] for v in summary["idle_gaps"].values()) >= 0
    assert summary["program"] == "step"
    assert "per iteration:" in capsys.readouterr().out


@pytest.mark.parametrize("program, present, absent", [
    ("acting", ("env_step", "policy", "physics"), ("loss_grad", "optimizer", "gae_inputs")),
    ("raw", ("physics",), ("env_step", "policy", "loss_grad")),
])
def test_profile_step_profiles_the_acting_half_or_the_raw_step_alone(program, present, absent,
                                                                     tmp_path):
    profile = _script("profile_step")
    out = tmp_path / "profile"
    assert profile.main(["--preset", "pendulum", "--set", "num_envs=4", "--set",
                         "unroll_length=16", "--program", program, "--iterations", "2",
                         "--out", str(out)]) == 0
    summary = json.loads((out / "profile.json").read_text())
    assert summary["program"] == program and summary["steps_per_iteration"] == 64
    for scope in present:
        assert summary["by_scope"][scope]["kernels"] > 0, scope
    for scope in absent:
        assert scope not in summary["by_scope"], scope


def test_profile_step_busy_time_merges_overlaps_and_scopes_pick_the_innermost():
    profile = _script("profile_step")
    events = [{"start": 0, "end": 10}, {"start": 5, "end": 12}, {"start": 20, "end": 25},
              {"start": 21, "end": 22}, {"start": 40, "end": 41}]
    busy, gaps = profile.busy_and_gaps(events)
    assert busy == 12 + 5 + 1 and gaps == [8, 15]
    assert profile.scope_of("jit(step)/learning/sgd/while/body/loss_grad/"
                            "transpose(jvp(dot_general))") == "loss_grad"
    assert profile.scope_of("jit(step)/acting/while/body/env_step/physics/add") == "physics"
    assert profile.scope_of("jit(step)/learning/add") == "learning"
    assert profile.scope_of(None) == "unattributed"
    hlo = ('  %fusion.3 = f32[4]{0} fusion(f32[4]{0} %p), kind=kLoop, calls=%c, '
           'metadata={op_name="jit(f)/sgd/mul" source_file="x.py" source_line=1}\n'
           '  ROOT tuple.1 = (f32[4]{0}) tuple(%fusion.3)\n')
    names = profile.op_names(hlo)
    assert names["fusion.3"] == names["fusion_3"] == "jit(f)/sgd/mul"
    assert "tuple.1" not in names


@pytest.mark.parametrize("argv, message", [
    (["--iterations", "0"], "--iterations must be at least 1"),
    (["--set", "no_such_field=1"], "no field 'no_such_field'"),
])
def test_profile_step_bad_flags_exit_2_naming_them(argv, message, tmp_path, capsys):
    profile = _script("profile_step")
    assert profile.main(argv + ["--out", str(tmp_path)]) == 2
    assert message in capsys.readouterr().err


def test_profile_compile_reports_xla_s_compile_phases(tmp_path, capsys):
    profile = _script("profile_compile")
    out = tmp_path / "compile"
    assert profile.main(["--preset", "pendulum", "--set", "num_envs=4", "--set",
                         "unroll_length=8", "--program", "raw", "--top", "500",
                         "--out", str(out)]) == 0
    summary = json.loads((out / "compile_profile.json").read_text())
    assert DEVICE_FACTS <= summary.keys()
    assert summary["program"] == "raw" and summary["compile_s"] > 0
    assert not (out / "trace").exists() and "trace" not in summary
    names = {p["name"] for p in summary["phases"]}
    assert "CpuCompiler::RunBackend" in names, sorted(names)[:20]  # XLA's own phase marks
    assert "python" not in summary["threads"]
    # Self times are the threads' busy time split by phase, and a pool works no longer
    # than its span on each of its threads.
    busy = sum(p["busy_ms"] for p in summary["threads"].values())
    assert summary["self_ms_all_phases"] == pytest.approx(busy, rel=0.01, abs=1.0)
    for pool in summary["threads"].values():
        assert pool["busy_ms"] <= pool["span_ms"] * pool["threads"] + 0.5
    backend = next(p for p in summary["phases"] if p["name"] == "CpuCompiler::RunBackend")
    assert 0 <= backend["first_ms"] < backend["last_ms"] <= summary["compile_s"] * 1e3 + 50
    assert "phases by self time" in capsys.readouterr().out


def test_profile_compile_self_time_and_busy_time_of_nested_events():
    profile = _script("profile_compile")
    # A(0-10) holds B(1-4), which holds C(2-3); D(5-7) is A's too; E(20-22) stands alone.
    events = [("A", 0, 10), ("B", 1, 3), ("C", 2, 1), ("D", 5, 2), ("E", 20, 2)]
    own = {name: s for name, _, _, s in profile.self_times(events)}
    assert own == {"A": 5, "B": 2, "C": 1, "D": 2, "E": 2}
    assert profile.busy_ns(events) == 12 and profile.busy_ns([]) == 0
    assert profile.pool_of("tf_xla-cpu-codegen/-5429732578595025616") == "tf_xla-cpu-codegen"
    assert profile.pool_of("tf_pjrt_compile_thread_pool/42") == "tf_pjrt_compile_thread_pool"
    assert profile.pool_of("python3") == "python3"
    ms = 1_000_000  # ns
    in_ms = [(name, start * ms, duration * ms) for name, start, duration in events]
    summary = profile.summarize([("pool/1", in_ms), ("pool/2", [("A", 0, 4 * ms)]),
                                 ("python", [("frame", 0, 100 * ms)])], top=1)
    assert summary["threads"] == {"pool": {"threads": 2, "events": 6, "busy_ms": 16.0,
                                           "span_ms": 22.0}}
    assert summary["phases"] == [{"name": "A", "count": 2, "total_ms": 14.0, "self_ms": 9.0,
                                  "first_ms": 0.0, "last_ms": 10.0}]
    assert summary["self_ms_all_phases"] == 16.0


@pytest.mark.parametrize("argv, message", [
    (["--top", "0"], "--top must be at least 1"),
    (["--set", "no_such_field=1"], "no field 'no_such_field'"),
])
def test_profile_compile_bad_flags_exit_2_naming_them(argv, message, tmp_path, capsys):
    profile = _script("profile_compile")
    assert profile.main(argv + ["--out", str(tmp_path)]) == 2
    assert message in capsys.readouterr().err


def test_bench_placement_times_the_raw_step_in_each_part_and_refuses_bad_input(tmp_path,
                                                                               capsys):
    placement = _script("bench_placement")
    out = tmp_path / "placement.json"
    assert placement.main(["--env", "brax/inverted_pendulum", "--backend", "generalized",
                           "--num-envs", "4,8", "--spacers-mib", "0,1", "--steps", "5",
                           "--seconds", "0.05", "--train", "brax_inverted_pendulum",
                           "--set", "num_minibatches=2", "--set", "unroll_length=8",
                           "--set", "gae_segment_length=4", "--train-iterations", "1",
                           "--after-repeats", "2", "--after-gap-s", "0",
                           "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert [e["spacer_mib"] for e in data["spacers"]] == [0, 1]
    assert [e["num_envs"] for e in data["num_envs"]] == [8]
    assert [e["what"] for e in data["train"]] == [
        "trained", "raw, train state held", "raw, train state deleted",
        "raw, train state deleted", "raw, update step and JAX's caches dropped"]
    assert data["train"][0]["reset"] == "cached"
    rates = [e["sps"] for part in ("spacers", "num_envs") for e in data[part]]
    rates += [e["sps"] for e in data["train"][1:]]
    assert all(math.isfinite(r) and r > 0 for r in rates), rates
    assert all("gpu" in e for e in data["train"])
    timed = data["spacers"] + data["num_envs"] + data["train"][1:]
    assert all(e["host_cpu_per_wall"] > 0 for e in timed)
    assert all(e["os_threads"] is None or e["os_threads"] >= 1 for e in timed)
    capsys.readouterr()
    with pytest.raises(SystemExit) as err:
        placement.main(["--spacers-mib", "0,x"])
    assert err.value.code == 2
    assert "expected comma-separated integers, got '0,x'" in capsys.readouterr().err
    # A bad preset or change is refused before the raw timings, in one line.
    for argv, message in ((["--train", "nope"], "preset: unknown preset 'nope'"),
                          (["--train", "brax_ant", "--set", "num_minibatches=0"],
                           "num_minibatches: must be a positive integer, got 0")):
        with pytest.raises(SystemExit) as err:
            placement.main(argv)
        assert err.value.code == 2
        assert message in capsys.readouterr().err


def test_cost_step_counts_each_part_at_its_shapes(tmp_path, capsys):
    cost_step = _script("cost_step")
    small = ["--preset", "pendulum", "--set", "num_envs=4", "--set", "unroll_length=32",
             "--set", "num_minibatches=2", "--set", "num_epochs=3", "--set",
             "gae_segment_length=8", "--set", "recompute_advantages=true"]
    out = tmp_path / "cost.json"
    assert cost_step.main([*small, "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    parts = report["parts"]
    assert {name: p["trips"] for name, p in parts.items()} == {
        "acting_step": 32, "gae_inputs": 1, "epoch_shuffle": 3, "sgd_step": 6, "loss_grad": 0}
    assert parts["sgd_step"]["flops"] > parts["loss_grad"]["flops"] > 0
    assert report["per_iteration"]["flops"] == pytest.approx(
        32 * parts["acting_step"]["flops"] + parts["gae_inputs"]["flops"]
        + 3 * parts["epoch_shuffle"]["flops"] + 6 * parts["sgd_step"]["flops"])
    assert "iteration" in capsys.readouterr().out

    def loss_flops(*changes: str) -> float:
        assert cost_step.main([*small, *[a for c in changes for a in ("--set", c)],
                               "--out", str(out)]) == 0
        return json.loads(out.read_text())["parts"]["loss_grad"]["flops"]

    # The loss's work follows the minibatch: twice the envs, about twice the flops; and the
    # value net at every step's next observation costs more than at two a segment.
    base = loss_flops()
    assert 1.8 < loss_flops("num_envs=8") / base < 2.2
    assert loss_flops("recompute_bootstrap=every_step") > base
    assert cost_step.main([*small, "--set", "no_such_field=1"]) == 2
    assert "no_such_field" in capsys.readouterr().err
    assert cost_step.main([*small, "--set", "env=brax/nope"]) == 2
    assert capsys.readouterr().err.startswith("cost_step.py: env: unknown environment 'brax/nope'")


# bench_sgd.py on a small pendulum, timed briefly.
_SGD_SMALL = ["--preset", "pendulum", "--set", "num_envs=4", "--set", "unroll_length=16",
              "--set", "num_minibatches=2", "--set", "num_epochs=2", "--target-s", "0.01"]


def test_bench_sgd_times_each_variant_in_rounds_and_refuses_bad_ones(tmp_path, capsys):
    bench_sgd = _script("bench_sgd")
    small = [*_SGD_SMALL, "--rounds", "3"]
    out = tmp_path / "sgd.json"
    assert bench_sgd.main([*small, "--variants", "base;value_dtype=bfloat16;num_envs=8",
                           "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    variants = report["variants"]
    assert [v["changes"] for v in variants] == [{}, {"value_dtype": "bfloat16"},
                                                {"num_envs": 8}]
    assert [v["steps_per_iteration"] for v in variants] == [64, 64, 128]
    for v in variants:
        assert len(v["ms_per_round"]) == 3 and all(ms > 0 for ms in v["ms_per_round"])
        assert v["ms_median"] == pytest.approx(sorted(v["ms_per_round"])[1])
        assert v["compile_s"] > 0
    assert report["base_changes"]["num_envs"] == 4 and report["platform"] == "cpu"
    assert "value_dtype=bfloat16" in capsys.readouterr().out
    assert bench_sgd.parse_variants("base;policy_hidden=[32,32],value_dtype=bfloat16") == [
        {}, {"policy_hidden": [32, 32], "value_dtype": "bfloat16"}]
    for variants, message in [
            ("base;;sgd_unroll=2", "variant 2 is empty"),
            ("base;nope=1", "variant 2 ('nope=1'): PPOConfig has no field 'nope'"),
            ("value_dtype=float64", "variant 1 (value_dtype=float64): value_dtype")]:
        bad = tmp_path / "bad.json"
        assert bench_sgd.main([*small, "--variants", variants, "--out", str(bad)]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and message in err, err
        assert not bad.exists()
    with pytest.raises(SystemExit) as stopped:
        bench_sgd.main([*small, "--rounds", "0"])
    assert stopped.value.code == 2 and "--rounds" in capsys.readouterr().err


def test_bench_sgd_phase_step_times_whole_update_steps_in_one_process(tmp_path, capsys):
    bench_sgd = _script("bench_sgd")
    out = tmp_path / "step.json"
    assert bench_sgd.main([*_SGD_SMALL, "--phase", "step", "--rounds", "2",
                           "--variants", "base;sgd_unroll=2", "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["phase"] == "step" and [v["label"] for v in report["variants"]] == [
        "base", "sgd_unroll=2"]
    assert all(len(v["ms_per_round"]) == 2 and v["compile_s"] > 0 for v in report["variants"])
    assert "the whole update step of pendulum" in capsys.readouterr().out
    # The step's program is the update step's: it returns the state and the iteration's
    # metrics, and advances the iteration count.
    config = ppo_jax.make_config("pendulum", num_envs=4, unroll_length=16, num_minibatches=2,
                                 num_epochs=2)
    (prepared,) = bench_sgd.prepare([config], "step")
    state, metrics = prepared["compiled"](prepared["state"])
    assert int(state.iteration) == int(prepared["state"].iteration) + 1
    assert "episode_return" in metrics
    with pytest.raises(SystemExit) as stopped:
        bench_sgd.main(["--preset", "pendulum", "--phase", "rollout"])
    assert stopped.value.code == 2 and "--phase" in capsys.readouterr().err


def test_cost_step_counts_a_loop_body_once():
    """What the script's text says of XLA's cost analysis, checked on this JAX."""
    import jax

    cost_step = _script("cost_step")
    x = jax.ShapeDtypeStruct((64, 64), jnp.float32)
    one = cost_step.cost(lambda a: a @ a, x)
    looped = cost_step.cost(
        lambda a: jax.lax.scan(lambda c, _: (c @ a, None), a, None, length=10)[0], x)
    assert one["loops"] == [] and looped["loops"] == [10]
    # One product's flops (and the loop counter's two), not ten products'.
    assert looped["flops"] == pytest.approx(one["flops"], rel=1e-3)


@pytest.mark.parametrize("name, argv", [
    ("plot", ["no_such_run", "--out", "{bad}/curve.png"]),
    ("render", ["no_such_run", "--out", "{bad}/rollout.html"]),
    ("render", ["no_such_run", "--out", "{tmp}/r.html", "--video", "{bad}/v.mp4"]),
    ("evaluate", ["no_such_run", "--out", "{bad}/eval.json"]),
    ("cost_step", ["--preset", "pendulum", "--out", "{bad}/cost.json"]),
    ("bench_sgd", ["--preset", "pendulum", "--out", "{bad}/sgd.json"]),
    ("profile_step", ["--preset", "pendulum", "--out", "{bad}/profile"]),
    ("benchmark", ["--tiny", "--out", "{bad}/bench"]),
    ("bench_reset", ["--out", "{bad}/reset.json"]),
    ("reproduce_paper", ["--toy", "--out", "{bad}/repro"]),
])
def test_scripts_refuse_an_output_they_cannot_write_before_any_work(name, argv, tmp_path,
                                                                     capsys):
    """A path under a regular file cannot be written: the script ends with argparse's
    one-line error naming the flag (status 2) before reading its input (the run named
    here does not exist, so work would have failed otherwise)."""
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    args = [a.format(bad=blocker, tmp=tmp_path) for a in argv]
    flag = "--video" if "--video" in argv else "--out"
    with pytest.raises(SystemExit) as stopped:
        _script(name).main(args)
    assert stopped.value.code == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert f"argument {flag}: cannot make the folder" in last and str(blocker) in last, last


def test_check_output_writes_nothing_and_refuses_a_folder_for_a_file(tmp_path):
    path = tmp_path / "new" / "deeper" / "x.json"
    assert log_lib.check_output(path) == str(path)
    assert log_lib.check_output(tmp_path / "made", folder=True) == str(tmp_path / "made")
    assert list(tmp_path.iterdir()) == []  # a check, not a write
    with pytest.raises(log_lib.OutputError, match=r"^--file: .* is a folder; give a file"):
        log_lib.check_output(tmp_path, flag="--file")


@pytest.mark.parametrize("name, argv, message", [
    ("benchmark", ["--tiny", "--budget-s", "-1"], "--budget-s: must be a positive number"),
    ("reproduce_paper", ["--toy", "--dry-run", "--time-budget", "0"],
     "--time-budget: must be a positive number"),
    ("bench_placement", ["--num-envs", "4,0"], "--num-envs: every batch needs at least one"),
])
def test_scripts_refuse_budgets_and_batches_that_cannot_run(name, argv, message, tmp_path,
                                                             capsys):
    with pytest.raises(SystemExit) as stopped:
        _script(name).main([*argv, "--out", str(tmp_path / "out" / "x.json")])
    assert stopped.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_plot_refuses_a_group_field_no_run_has(run_dir, tmp_path, capsys):
    out = str(tmp_path / "c.png")
    assert _script("plot").main([run_dir, "--group-by", "env", "colour", "--out", out]) == 2
    err = capsys.readouterr().err
    assert err.startswith("plot: --group-by: no run's config has the field(s) colour;")
    assert not os.path.exists(out)


def test_brax_learning_gives_brax_its_own_env_and_stops_at_the_threshold(tmp_path, monkeypatch,
                                                                        capsys):
    """scripts/brax_learning.py up to Brax's train(), which is replaced by one that reports
    three evals: the run ends at the first at or above the threshold, and the report keeps
    the evals up to it."""
    brax_learning = _script("brax_learning")
    brax_learning.benchmark._install_brax_shim()
    from brax.training.agents.ppo import train as brax_ppo
    seen = {}

    def fake_train(environment, num_timesteps, num_evals, progress_fn, seed, **kwargs):
        seen.update(env=environment, steps=num_timesteps, kwargs=kwargs)
        for step, value in ((0, -30.0), (1000, 6500.0), (2000, 7000.0)):
            progress_fn(step, {"eval/episode_reward": value})

    monkeypatch.setattr(brax_ppo, "train", fake_train)
    out = tmp_path / "brax.json"
    assert brax_learning.main(["--env", "ant", "--backend", "generalized", "--steps", "5000",
                               "--out", str(out)]) == 0
    assert seen["env"].action_size == 8 and seen["steps"] == 5000
    assert seen["kwargs"]["num_envs"] == ppo_jax.make_config("brax_ant").num_envs
    report = json.loads(out.read_text())
    assert [e["eval_return"] for e in report["evals"]] == [-30.0, 6500.0]
    assert report["reached_at_steps"] == 1000 and DEVICE_FACTS <= report.keys()
    assert "reached at 1,000 steps" in capsys.readouterr().out


def test_gpu_job_set_flags_splits_at_the_commas_before_a_field():
    """scripts/gpu_job.sh's `set_flags` (AB_SETS, PROFILE_SETS): one --set per FIELD=VALUE, a
    JSON list value kept whole."""
    script = Path(ROOT, "scripts", "gpu_job.sh").read_text()
    function = re.search(r"^set_flags\(\) \{.*?^\}", script, re.S | re.M).group(0)
    run = subprocess.run(
        ["bash", "-c", function + '\nset_flags "$1"; printf "%s\\n" "${sets[@]}"', "-",
         "policy_hidden=[32,32],value_dtype=bfloat16, sgd_unroll=4"],
        capture_output=True, text=True, check=True)
    assert run.stdout.splitlines() == ["--set", "policy_hidden=[32,32]", "--set",
                                       "value_dtype=bfloat16", "--set", "sgd_unroll=4"]


@pytest.mark.parametrize("variant, expected", [
    ("raw:backend=generalized|--xla_gpu_autotune_level=0",
     ["--set", "backend=generalized", "--program", "raw",
      "--xla-flags=--xla_gpu_autotune_level=0"]),
    ("acting:backend=mjx", ["--set", "backend=mjx", "--program", "acting"]),
    ("backend=mjx,sgd_unroll=4", ["--set", "backend=mjx", "--set", "sgd_unroll=4",
                                  "--program", "step"]),
])
@pytest.mark.parametrize("job, script_name", [("profile", "profile_step"),
                                              ("compile", "profile_compile")])
def test_gpu_job_profile_variant_picks_the_program(variant, expected, job, script_name,
                                                   tmp_path):
    """scripts/gpu_job.sh's `profile_one` and `compile_one`: 'PROGRAM:' before a
    PROFILE_SETS (COMPILE_SETS) variant gives the script's --program, '|FLAGS' after it
    --xla-flags."""
    script = Path(ROOT, "scripts", "gpu_job.sh").read_text()
    functions = "\n".join(re.search(rf"^{name}\(\) \{{.*?^\}}", script, re.S | re.M).group(0)
                          for name in ("set_flags", "preset_script", f"{job}_one"))
    out = tmp_path / f"{job}_0"
    subprocess.run(["bash", "-c", 'py="printf %s\\n"\n' + functions + f'\n{job}_one "$1" "$2"',
                    "-", variant, str(out)], check=True)
    args = Path(f"{out}.log").read_text().splitlines()
    assert args[:3] == [f"scripts/{script_name}.py", "--preset", "brax_ant"]
    assert args[-2:] == ["--out", str(out)]
    assert args[3:-2] == expected
