"""The paper reproduction: the general "clip_kl" objective, the sweep's lanes, the scoring, and
toy-size runs of both experiments of scripts/reproduce_paper.py."""

import importlib.util
import json
import math
import os
import pathlib
import shutil
import subprocess
import sys
import threading
import time
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ppo_jax
from ppo_jax import runner

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "reproduce_paper.py"


def _load_script():
    spec = importlib.util.spec_from_file_location("reproduce_paper", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


repro = _load_script()

# ---------------------------------------------------------------------------------------
# "clip_kl" is cpi, clip and kl in its special cases: loss values and gradients.

RNG = np.random.default_rng(0)
OLD_LOG_PROB = jnp.asarray(RNG.normal(size=32) - 1.0, jnp.float32)
LOG_PROB = OLD_LOG_PROB + jnp.asarray(RNG.normal(size=32) * 0.4, jnp.float32)  # r in ~[0.3, 3]
ADVANTAGES = jnp.asarray(RNG.normal(size=32), jnp.float32)
KL = jnp.asarray(RNG.random(32) * 0.2, jnp.float32)


def _loss_and_grad(objective, clip_eps, beta):
    def loss(log_prob, clip_eps, beta):
        return ppo_jax.policy_loss(log_prob, OLD_LOG_PROB, ADVANTAGES, objective=objective,
                                   clip_eps=clip_eps, kl=KL, beta=beta)

    # Jitted with clip_eps and beta as traced arguments, as in the vmapped sweep.
    value, grad = jax.jit(jax.value_and_grad(loss))(LOG_PROB, jnp.float32(clip_eps),
                                                    jnp.float32(beta))
    return float(value), np.asarray(grad)


@pytest.mark.parametrize("special,clip_eps,beta", [
    ("cpi", math.inf, 0.0),
    ("cpi", 1e6, 0.0),
    ("clip", 0.1, 0.0),
    ("clip", 0.2, 0.0),
    ("kl", math.inf, 0.3),
    ("kl", math.inf, 3.0),
])
def test_clip_kl_equals_its_special_cases(special, clip_eps, beta):
    value, grad = _loss_and_grad("clip_kl", clip_eps, beta)
    expected_value, expected_grad = _loss_and_grad(special, clip_eps, beta)
    assert np.isfinite(value) and np.all(np.isfinite(grad))
    assert value == pytest.approx(expected_value, rel=1e-6, abs=1e-7)
    np.testing.assert_allclose(grad, expected_grad, rtol=1e-6, atol=1e-8)


def test_clip_kl_clips_and_penalises_at_once():
    value, _ = _loss_and_grad("clip_kl", 0.2, 2.0)
    clip_value, _ = _loss_and_grad("clip", 0.2, 0.0)
    assert value == pytest.approx(clip_value + 2.0 * float(jnp.mean(KL)), abs=1e-6)


def test_config_accepts_clip_kl():
    assert "clip_kl" in ppo_jax.config.OBJECTIVES
    config = ppo_jax.make_config("paper_brax", env="pendulum", episode_length=None)
    assert config.objective == "clip_kl" and config.kl_beta == 0.0
    assert config.batch_size == 2048 and config.minibatch_size == 64


# ---------------------------------------------------------------------------------------
# The traced adaptive switch, and per-lane starting betas, in one vmapped program.

TINY = dict(env="pendulum", episode_length=10, num_envs=4, unroll_length=16,
            num_minibatches=2, num_epochs=2, policy_hidden=(8, 8), value_hidden=(8, 8),
            learning_rate=3e-3, objective="clip_kl", clip_eps=0.2, kl_beta=0.0)


def _random_batch(seed, steps=16, envs=4):
    rng = np.random.default_rng(seed)
    batch = ppo_jax.Transition(
        obs=rng.normal(size=(steps, envs, 3)),
        raw_actions=rng.normal(size=(steps, envs, 1)),
        log_probs=rng.normal(size=(steps, envs)) * 0.3 - 1.0,
        rewards=rng.normal(size=(steps, envs)),
        terminations=rng.random((steps, envs)) < 0.1,
        truncations=rng.random((steps, envs)) < 0.1,
        next_obs=rng.normal(size=(steps, envs, 3)),
    )
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), batch)


def _rule(beta, kl, target):
    if kl < target / 1.5:
        return beta / 2
    if kl > target * 1.5:
        return beta * 2
    return beta


def test_traced_switch_adapts_only_lanes_with_a_positive_kl_target():
    config = ppo_jax.PPOConfig(**TINY)
    state = ppo_jax.init(config, jax.random.PRNGKey(0))
    batch = _random_batch(1)
    targets = jnp.asarray([0.0, 1e-9, 1e3, 0.0], jnp.float32)
    start_betas = jnp.asarray([1.0, 1.0, 1.0, 3.0], jnp.float32)
    lanes = jax.tree.map(lambda x: jnp.broadcast_to(x, (4,)), state.hyper)
    lanes = lanes._replace(kl_target=targets, clip_eps=jnp.full((4,), jnp.inf))

    def update(hyper, beta):
        new_state, metrics = ppo_jax.ppo_update_fn(state.replace(hyper=hyper, kl_beta=beta),
                                                   batch, config)
        return new_state.kl_beta, metrics["kl_final"]

    betas, kls = jax.jit(jax.vmap(update))(lanes, start_betas)
    betas, kls = np.asarray(betas), np.asarray(kls)
    assert np.all(kls > 0)
    assert betas[0] == 1.0 and betas[3] == 3.0  # kl_target 0: beta stays fixed
    assert betas[1] == pytest.approx(_rule(1.0, kls[1], 1e-9)) == 2.0
    assert betas[2] == pytest.approx(_rule(1.0, kls[2], 1e3)) == 0.5


def test_static_objectives_ignore_a_traced_kl_target():
    config = ppo_jax.PPOConfig(**{**TINY, "objective": "clip", "kl_beta": 1.0})
    state = ppo_jax.init(config, jax.random.PRNGKey(0))
    hyper = state.hyper._replace(kl_target=jnp.float32(1e-9))
    new_state, _ = ppo_jax.ppo_update(state.replace(hyper=hyper), _random_batch(1), config)
    assert float(new_state.kl_beta) == 1.0


def test_sweep_lanes_start_from_their_own_beta():
    names = ["fixed_kl_3", "adaptive_kl_0.003", "no_clip"]
    config = ppo_jax.PPOConfig(**{**TINY, "total_steps": 64})  # one iteration
    keys, hyper, kl_beta = repro.lane_inputs(config, names, (0,))
    assert np.asarray(hyper.clip_eps).tolist() == [math.inf, math.inf, math.inf]
    assert np.asarray(hyper.kl_target).tolist() == pytest.approx([0.0, 0.003, 0.0])
    assert np.asarray(kl_beta).tolist() == [3.0, 1.0, 0.0]
    _, metrics = jax.jit(jax.vmap(ppo_jax.make_train(config)))(keys, hyper, kl_beta)
    betas = np.asarray(metrics["kl_beta"])[:, 0]
    assert betas[0] == 3.0 and betas[2] == 0.0
    assert betas[1] in (0.5, 1.0, 2.0)


# ---------------------------------------------------------------------------------------
# Scoring: the last episodes from per-iteration sums, and the normalisation.

def test_last_episodes_mean_accumulates_whole_iterations_from_the_end():
    sums = np.array([10.0, 0.0, 30.0, 40.0])
    counts = np.array([1.0, 0.0, 3.0, 2.0])  # mean returns 10, -, 10, 20
    assert repro.last_episodes_mean(sums, counts, 2) == pytest.approx(20.0)
    assert repro.last_episodes_mean(sums, counts, 3) == pytest.approx(70.0 / 5.0)
    assert repro.last_episodes_mean(sums, counts, 100) == pytest.approx(80.0 / 6.0)
    assert math.isnan(repro.last_episodes_mean(np.zeros(3), np.zeros(3), 100))


def test_normalize_maps_random_to_zero_and_best_to_one():
    assert repro.normalize(-50.0, -50.0, 150.0) == 0.0
    assert repro.normalize(150.0, -50.0, 150.0) == 1.0
    assert repro.normalize(50.0, -50.0, 150.0) == 0.5
    assert repro.normalize(-150.0, -50.0, 150.0) == -0.5


def test_normalized_scores_on_a_hand_made_table():
    per_task = {
        "a": {"x": [100.0, 120.0], "y": [10.0, 30.0]},   # best: x (mean 110)
        "b": {"x": [-5.0, -5.0], "y": [0.0, 2.0]},       # best: y (mean 1)
    }
    random_scores = {"a": 10.0, "b": -5.0}
    scores, normalized = repro.normalized_scores(per_task, random_scores)
    assert normalized["a"]["x"] == pytest.approx([0.9, 1.1])
    assert normalized["a"]["y"] == pytest.approx([0.0, 0.2])
    assert normalized["b"]["x"] == pytest.approx([0.0, 0.0])
    assert normalized["b"]["y"] == pytest.approx([5 / 6, 7 / 6])
    assert scores == pytest.approx({"x": 0.5, "y": (0.2 + 2.0) / 4})
    # The best setting averages to 1 and the random policy maps to 0 on every task.
    for task, settings in per_task.items():
        best = max(settings, key=lambda name: np.mean(settings[name]))
        assert np.mean(normalized[task][best]) == pytest.approx(1.0)
        assert repro.normalize(random_scores[task], random_scores[task],
                               np.mean(settings[best])) == 0.0
    assert repro.degenerate_tasks(per_task, random_scores) == []
    assert repro.degenerate_tasks(per_task, {"a": 200.0, "b": -5.0}) == ["a"]


def test_table1_why_names_saturated_and_deciding_tasks():
    normalized = {
        "brax/a": {"no_clip": [0.0, 0.02], "clip_0.1": [1.0, 1.0], "clip_0.2": [0.9, 1.0]},
        "brax/b": {"no_clip": [-0.5, -0.3], "clip_0.1": [0.4, 0.6], "clip_0.2": [1.0, 1.0]},
        "brax/c": {"no_clip": [0.0, 0.0], "clip_0.1": [1.0, 1.0], "clip_0.2": [1.0, 1.0]},
    }
    saturated, no_clip = repro._table1_why(normalized)
    # a and c: every setting but no_clip at least 0.9; b sets the order.
    assert saturated.startswith("Saturated: on a, c every setting")
    assert "comes from b (best clip_0.2)." in saturated
    assert no_clip.startswith("no_clip ends within 0.1 of the random policy on 2 of 3 tasks "
                              "and below it on 1 (b)")
    only_no_clip = repro._table1_why({"brax/a": {"no_clip": [0.0]}})
    assert only_no_clip == ["no_clip ends within 0.1 of the random policy on 1 of 1 tasks and "
                            "below it on 0; the paper's negative average means its unclipped "
                            "runs ended worse than random on some tasks."]
    assert repro._best_text({"x": 1.0, "y": 0.998, "z": 0.5}) == "x = y"
    assert repro._best_text({n: 1.0 for n in "abcd"}) == "4 settings tied at 1.00"


def test_fallbacks_finds_a_curve_that_rose_and_fell():
    curves = {"brax/a": {
        "kept": {"steps": [1, 2, 3], "curves": [[0.0, 80.0, 90.0], [0.0, 60.0, 70.0]]},
        # seed mean 0 -> 100 -> 30: ends 30 above random (0) against its best 100
        "fell": {"steps": [1, 2, 3], "curves": [[0.0, 100.0, 40.0], [0.0, 100.0, None]]},
        "never": {"steps": [1, 2], "curves": [[-5.0, -3.0]]},  # never above random
    }}
    falls = repro.fallbacks(curves, {"brax/a": 0.0})
    assert falls == {"kept": {}, "fell": {"brax/a": (100.0, 40.0)}, "never": {}}
    # Half-way is the line: a last point at exactly half the best is not a fall.
    curves["brax/a"]["fell"]["curves"] = [[0.0, 100.0, 50.0]]
    assert repro.fallbacks(curves, {"brax/a": 0.0})["fell"] == {}


def test_program_seconds_counts_a_shared_program_once():
    fused = "table1:brax/a:vanilla_pg+a2c"
    tasks = {
        "brax/a": {"algorithms": {"ppo_clip": {"source": "table1", "wall_s": 50.0},
                                  "vanilla_pg": {"program": fused, "wall_s": 300.0},
                                  "a2c": {"program": fused, "wall_s": 300.0}}},
        "brax/b": {"algorithms": {"vanilla_pg": {"wall_s": 20.0}, "a2c": {"wall_s": 30.0}}},
    }
    assert repro._program_seconds(tasks) == 350.0


def test_binned_curve():
    steps, returns = repro.binned_curve(np.array([1.0, 3.0, 0.0, 8.0]),
                                        np.array([1.0, 1.0, 0.0, 2.0]), 10, 2)
    assert steps == [20, 40] and returns == [2.0, 4.0]
    _, returns = repro.binned_curve(np.zeros(4), np.zeros(4), 10, 4)
    assert returns == [None] * 4


def test_table1_settings_and_paper_scores_match_the_issue():
    assert list(repro.TABLE1_SETTINGS) == [
        "no_clip", "clip_0.1", "clip_0.2", "clip_0.3", "adaptive_kl_0.003",
        "adaptive_kl_0.01", "adaptive_kl_0.03", "fixed_kl_0.3", "fixed_kl_1", "fixed_kl_3",
        "fixed_kl_10"]
    assert list(repro.PAPER_TABLE1.values()) == [
        -0.39, 0.76, 0.82, 0.70, 0.68, 0.74, 0.71, 0.62, 0.71, 0.72, 0.69]
    assert repro.DEFAULT_BACKENDS["brax/halfcheetah"] == "generalized"
    assert repro.DEFAULT_BACKENDS["brax/reacher"] == "mjx"
    assert repro.DEFAULT_BACKENDS["brax/swimmer"] == "mjx"


def test_dry_run_prints_an_estimate(capsys, tmp_path):
    assert repro.main(["--dry-run", "--workers", "8", "--out", str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    assert "total on one GPU" in out and "longest of 8 workers" in out
    # The comparison's algorithms run beside each task's Table 1 lanes; PPO is Table 1's.
    assert "table1:brax/hopper:vanilla_pg+a2c " in out and "ppo_clip" not in out
    assert "compare:" not in out
    assert not (tmp_path / "out").exists()  # a dry run writes nothing
    assert repro.main(["--dry-run", "--no-fuse", "--out", str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    assert "table1:brax/hopper " in out and "compare:brax/hopper:a2c " in out
    assert "compiles hidden behind earlier jobs" in out
    assert repro.main(["--dry-run", "--compile-ahead", "0", "--out", str(tmp_path / "out")]) == 0
    assert "compiles hidden" not in capsys.readouterr().out


def test_dry_run_leaves_the_host_jobs_out_of_the_gpu_total(capsys, tmp_path):
    totals = {}
    for where in ("device", "host"):
        assert repro.main(["--dry-run", "--experiment", "table1", "--random-on", where,
                           "--out", str(tmp_path / "out")]) == 0
        lines = capsys.readouterr().out.splitlines()
        total = next(line for line in lines if line.startswith("total on one GPU"))
        totals[where] = float(total.split()[4])
        random = next(line for line in lines if line.startswith("random:brax/hopper "))
        assert random.endswith("host CPU") == (where == "host")
    # Seven random jobs leave the total: each has its own estimate on the device.
    args = repro.parse_args(["--experiment", "table1"])
    left = sum(repro.estimate_seconds(args, repro.Job("random", task))
               for task in repro.PAPER_TASKS)
    assert totals["device"] - totals["host"] == pytest.approx(left, abs=1.0)


def test_finished_table1_leaves_one_comparison_program_per_task(tmp_path):
    args = repro.parse_args(["--out", str(tmp_path), "--tasks", "brax/hopper,brax/reacher"])
    cache = repro.Cache(tmp_path, [], False)
    cache.save("table1__brax_hopper", {"spec": repro.job_spec(args, repro.Job("table1",
                                                                            "brax/hopper"))})
    cache.save("compare__brax_reacher__a2c",
               {"spec": repro.job_spec(args, repro.Job("compare", "brax/reacher", "a2c"))})
    jobs = [str(job) for job in repro.planned_jobs(args, cache)]
    assert jobs == ["table1:brax/hopper", "random:brax/hopper",
                    "table1:brax/reacher:vanilla_pg", "random:brax/reacher",
                    "compare:brax/hopper:vanilla_pg+a2c"]
    assert repro.is_done(args, cache, repro.Job("table1", "brax/hopper"))
    assert not repro.is_done(args, cache, repro.Job("table1", "brax/reacher", "a2c"))
    parts = repro.Job.parse("table1:brax/reacher:vanilla_pg+a2c").parts
    assert [str(part) for part in parts] == [
        "table1:brax/reacher", "compare:brax/reacher:vanilla_pg", "compare:brax/reacher:a2c"]


def test_the_quickest_compiling_task_runs_first_and_the_rest_keep_their_order(tmp_path):
    args = repro.parse_args(["--out", str(tmp_path), "--experiment", "table1"])
    jobs = [str(job) for job in repro.planned_jobs(args, repro.Cache(tmp_path, [], False))]
    first = min(repro.PAPER_TASKS, key=repro.COMPILE_S_H100.__getitem__)
    assert first == "brax/inverted_pendulum"
    assert jobs[:2] == [f"table1:{first}", f"random:{first}"]
    rest = [task for task in repro.PAPER_TASKS if task != first]
    assert jobs[2::2] == [f"table1:{task}" for task in rest]
    toy = repro.parse_args(["--toy", "--out", str(tmp_path), "--experiment", "table1"])
    assert [job.task for job in repro.planned_jobs(toy, repro.Cache(tmp_path, [], False))
            ][::2] == list(repro.TOY_TASKS)  # no measured compile: the given order


def test_reset_mode_is_part_of_the_spec_and_old_results_mean_random(tmp_path):
    def spec(*flags):
        args = repro.parse_args(["--out", str(tmp_path), "--tasks", "brax/hopper", *flags])
        return args, repro.job_spec(args, repro.Job("table1", "brax/hopper"))

    args, default = spec()
    assert default["reset"] == "random"
    assert repro.task_config(repro.make_spec(args, "brax/hopper")).reset == "random"
    rollout_args, rollout = spec("--reset-for", "brax/hopper=rollout")
    assert rollout["reset"] == "rollout" and spec("--reset", "cached")[1]["reset"] == "cached"
    assert repro.task_config(repro.make_spec(rollout_args, "brax/hopper")).reset == "rollout"
    # Results cached before the spec had a reset key were made with random resets.
    old = {k: v for k, v in default.items() if k != "reset"}
    cache = repro.Cache(tmp_path, [], False)
    cache.save("table1__brax_hopper", {"spec": old, "scores": {}})
    assert cache.load("table1__brax_hopper", default) is not None
    assert cache.load("table1__brax_hopper", rollout) is None
    # The comparison's PPO, taken from such a Table 1's clip_0.2 lanes, is found the same way.
    lanes = {"spec": old, "scores": {"clip_0.2": [1.0, 2.0, 3.0]}, "curve_steps": [],
             "curves": {"clip_0.2": []}, "diagnostics": {"clip_0.2": {}},
             "env_steps_per_run": 1, "sps": 1.0, "device": "cpu"}
    cache.save("table1__brax_hopper", lanes)
    ppo = repro._ppo_from_table1(args, cache, "brax/hopper")  # noqa: SLF001
    assert ppo is not None and ppo["scores"]["ppo_clip"] == [1.0, 2.0, 3.0]
    assert repro._ppo_from_table1(rollout_args, cache, "brax/hopper") is None  # noqa: SLF001
    # The random policy's episodes never auto-reset: one cached result serves every mode.
    random_job = repro.Job("random", "brax/hopper")
    assert repro.job_spec(args, random_job) == repro.job_spec(rollout_args, random_job)


def test_workers_get_the_longest_jobs_first():
    args = repro.parse_args(["--out", "unused"])
    jobs = repro.planned_jobs(args, repro.Cache(pathlib.Path("unused"), [], False))
    queues = repro.assign_workers(args, jobs, 4)
    assert sorted(map(str, sum(queues, []))) == sorted(map(str, jobs))
    longest = max((job for job in jobs if job.kind != "compare"),
                  key=lambda job: repro.estimate_seconds(args, job))
    assert str(queues[0][0]) == str(longest)
    # With Brax's own step, halfcheetah's (124k steps/s at 2112 envs) is the slowest env.
    scan = repro.parse_args(["--out", "unused", "--solver-loop", "scan"])
    first = repro.assign_workers(scan, repro.planned_jobs(scan, repro.Cache(
        pathlib.Path("unused"), [], False)), 4)[0][0]
    assert str(first) == "table1:brax/halfcheetah:vanilla_pg+a2c"
    order = [job.kind for job in repro._longest_first(args, jobs)]
    assert order == sorted(order, key=lambda kind: kind == "compare")  # Table 1's jobs first
    loads = [sum(repro.estimate_seconds(args, job) for job in queue) for queue in queues]
    assert max(loads) < 1.3 * sum(loads) / len(loads) + 1  # roughly balanced


def test_workers_claim_each_job_once(tmp_path):
    args = repro.parse_args(["--out", str(tmp_path)])
    args.claim_dir = str(tmp_path)
    job = repro.Job("table1", "brax/hopper")
    assert repro._claim(args, job) and not repro._claim(args, job)
    assert repro._claim(args, repro.Job("random", "brax/hopper"))
    args.claim_dir = None  # no --workers: every job is this process's
    assert repro._claim(args, job)


def test_workers_share_gpus_and_split_their_memory():
    assert repro.worker_environment(3, 8, 8) == {"CUDA_VISIBLE_DEVICES": "3"}
    shared = [repro.worker_environment(i, 3, 1) for i in range(3)]
    assert {env["CUDA_VISIBLE_DEVICES"] for env in shared} == {"0"}
    assert shared[0]["XLA_PYTHON_CLIENT_MEM_FRACTION"] == "0.30"
    assert repro.worker_environment(5, 4, 2)["CUDA_VISIBLE_DEVICES"] == "1"


def test_elapsed_counts_overlapping_jobs_once():
    jobs = [{"started_at": 0.0, "ended_at": 10.0}, {"started_at": 5.0, "ended_at": 12.0},
            {"started_at": 20.0, "ended_at": 21.0}, {"started_at": 6.0, "ended_at": 7.0}]
    assert repro.elapsed_seconds(jobs) == pytest.approx(13.0)
    assert repro.elapsed_seconds(jobs + [{"wall_s": 3.0}]) is None  # saved without times
    assert repro.elapsed_seconds([]) == 0.0


def _job(start: float, compile_s: float, run_from: float, end: float, **extra: object) -> dict:
    return {"started_at": start, "compile_s": compile_s, "ended_at": end,
            "wall_s": compile_s + end - run_from, "device": "gpu: H100", **extra}


def test_device_idle_reads_the_first_compile_and_the_gaps_between_programs():
    # A compiles 0-20 and runs 20-70; B compiled behind it and runs 76-150; C runs 150-200.
    a, b, c = _job(0, 20, 20, 70), _job(20, 56, 76, 150), _job(76, 70, 150, 200)
    host = _job(25, 10, 35, 36, device="cpu: cpu")  # a random-policy job beside them
    idle = repro.device_idle(repro._device_jobs([c, host, a, b, {**b}]))  # b twice: one program
    assert idle["first_compile_s"] == pytest.approx(20.0)
    assert idle["between_programs_s"] == pytest.approx([6.0, 0.0])
    assert idle["total_s"] == pytest.approx(26.0)
    assert "between programs 6.0 s (6.0, 0.0)" in repro._idle_text(idle)
    # no single timeline: runs that overlap (workers), several processes, missing times
    assert repro.device_idle([a, _job(0, 20, 30, 80)]) is None
    assert repro.device_idle([{**a, "process": "p1"}, {**b, "process": "p2"}]) is None
    assert repro.device_idle([a, {"started_at": 1.0, "ended_at": 2.0}]) is None
    assert "not known" in repro._idle_text(None)
    # on a CPU every job is the device's
    cpu = [{**a, "device": "cpu: cpu"}, {**b, "device": "cpu: cpu"}]
    assert repro._device_jobs(cpu) == cpu


# ---------------------------------------------------------------------------------------
# Toy-size runs of both experiments (2 of our tasks, 2 settings, 2 seeds, 4096 steps), in a
# subprocess, as the script runs from the command line (its own process and JAX backend).

@pytest.fixture(scope="module")
def toy_out(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    result = subprocess.run([sys.executable, str(SCRIPT), "--toy", "--experiment", "both",
                             "--out", str(out)], cwd=ROOT, env=env, capture_output=True,
                            text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    return out


def test_toy_table1_files(toy_out):
    table = json.loads((toy_out / "table1.json").read_text())
    for key in ("scores", "per_task", "random_scores", "wall_s", "device", "tasks", "steps",
                "verdict"):
        assert key in table
    assert list(table["scores"]) == ["no_clip", "clip_0.2"]
    assert set(table["per_task"]) == {"pendulum", "point_reach"}
    for settings in table["per_task"].values():
        assert set(settings) == {"no_clip", "clip_0.2"}
        assert all(len(seeds) == 2 and all(map(math.isfinite, seeds))
                   for seeds in settings.values())
    assert set(table["random_scores"]) == {"pendulum", "point_reach"}
    assert table["wall_s"] > 0 and table["device"].startswith("cpu")
    # wall_s is the wall time (the jobs' union), never more than their seconds summed.
    assert table["wall_s"] == table["elapsed_s"]
    assert table["wall_s"] <= table["jobs_summed_s"] + 1e-6
    assert table["steps"] == 4096
    markdown = (toy_out / "table1.md").read_text()
    assert "| setting | ours | paper |" in markdown and "-0.39" in markdown
    assert "random policy" in markdown and "Agreement with the paper" in markdown
    assert "episodes, run on cpu: cpu." in markdown
    curves = json.loads((toy_out / "table1_curves.json").read_text())
    assert len(curves["pendulum"]["curves"]["clip_0.2"]) == 2


def test_toy_jobs_fuse_the_comparison_and_compile_in_order_ahead(toy_out):
    raw = {path.stem: json.loads(path.read_text()) for path in (toy_out / "raw").glob("*")}
    table1, a2c = raw["table1__pendulum"], raw["compare__pendulum__a2c"]
    assert table1["program"] == a2c["program"] == "table1:pendulum:vanilla_pg+a2c"
    assert table1["started_at"] == a2c["started_at"] and table1["run_s"] == a2c["run_s"]
    assert table1["speed_knobs"] == {"sgd_unroll": 1, "solver_loop": "parallel"}
    # Jobs in plan order, compiled one at a time: each one's compile began once the one
    # before had compiled, and (with --compile-ahead 2, the default) before that one ran.
    order = ["table1__pendulum", "random__pendulum", "table1__point_reach",
             "random__point_reach"]
    for before, after in zip(order, order[1:], strict=False):
        began, earlier = raw[after]["started_at"], raw[before]
        assert began >= earlier["started_at"] + earlier["compile_s"], (before, after)
        assert began <= earlier["ended_at"] - earlier["run_s"], (before, after)


def test_toy_compare_files(toy_out):
    compare = json.loads((toy_out / "compare.json").read_text())
    for key in ("per_task", "random_scores", "ppo_beats", "verdict", "wall_s", "device"):
        assert key in compare
    for algorithms in compare["per_task"].values():
        assert list(algorithms) == ["ppo_clip", "vanilla_pg", "a2c"]
        assert all(len(seeds) == 2 for seeds in algorithms.values())
    # PPO's runs came from Table 1's clip_0.2 lanes of the same program.
    table = json.loads((toy_out / "table1.json").read_text())
    for task in ("pendulum", "point_reach"):
        assert compare["per_task"][task]["ppo_clip"] == table["per_task"][task]["clip_0.2"]
        assert "table1" in compare["ppo_source"][task]
    assert (toy_out / "figure3.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "PPO clip beats vanilla_pg" in (toy_out / "compare.md").read_text()
    curves = json.loads((toy_out / "compare_curves.json").read_text())
    assert set(curves["point_reach"]) == {"ppo_clip", "vanilla_pg", "a2c"}


def test_toy_rerun_reuses_the_finished_tasks(toy_out):
    before = json.loads((toy_out / "table1.json").read_text())
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    result = subprocess.run([sys.executable, str(SCRIPT), "--toy", "--experiment", "table1",
                             "--out", str(toy_out)], cwd=ROOT, env=env, capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "running" not in result.stdout  # nothing was trained again
    after = json.loads((toy_out / "table1.json").read_text())
    assert after["per_task"] == before["per_task"]


def test_toy_random_jobs_in_the_host_child_give_the_same_scores(toy_out, tmp_path):
    # --random-on host: the random-policy jobs leave the queue for a child process on the
    # CPU, which starts once the first task program has compiled. On this CPU the program
    # and its device are the ones the queue would use, so the scores are the same.
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    result = subprocess.run([sys.executable, str(SCRIPT), "--toy", "--experiment", "table1",
                             "--tasks", "pendulum", "--random-on", "host", "--out",
                             str(tmp_path)], cwd=ROOT, env=env, capture_output=True,
                            text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "random:pendulum: on the host CPU (cores " in result.stdout
    log = (tmp_path / "logs" / "host_jobs.log").read_text()
    assert "[random:pendulum] done" in log
    assert f"device cpu: cpu on cores {sorted(repro.host_cores())}" in log
    assert "fork" not in result.stdout + result.stderr + log  # no fork of a threaded process
    raw = {path.stem: json.loads(path.read_text()) for path in (tmp_path / "raw").glob("*")}
    program, random = raw["table1__pendulum"], raw["random__pendulum"]
    assert random["started_at"] >= program["started_at"] + program["compile_s"]
    assert random["device"] == "cpu: cpu"
    before = json.loads((toy_out / "raw" / "random__pendulum.json").read_text())
    assert random["returns"] == before["returns"]


def test_host_jobs_that_fail_raise_naming_their_log(tmp_path, monkeypatch):
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    args = repro.parse_args(["--toy", "--experiment", "table1", "--out", str(tmp_path)])
    host = repro.HostJobs(args, [repro.Job("random", "no_such_task")])
    with pytest.raises(RuntimeError, match=r"host CPU exited [1-9]\d*; see .*host_jobs\.log"):
        host.join()
    assert "no_such_task" in (tmp_path / "logs" / "host_jobs.log").read_text()


def test_toy_workers_run_only_the_missing_jobs(toy_out, tmp_path):
    # Table 1 is reused from toy_out; the random policy with 4 episodes is a new job, which
    # runs in a child process; the parent then writes the tables.
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    result = subprocess.run([sys.executable, str(SCRIPT), "--toy", "--experiment", "table1",
                             "--tasks", "point_reach", "--random-episodes", "4",
                             "--workers", "2", "--resume", str(toy_out), "--out",
                             str(tmp_path)], cwd=ROOT, env=env, capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "worker 0 on GPU 0: takes jobs from random:point_reach" in result.stdout
    assert "worker 1" not in result.stdout  # one job: one worker
    assert "[random:point_reach] done" in (tmp_path / "logs" / "worker0.log").read_text()
    table = json.loads((tmp_path / "table1.json").read_text())
    before = json.loads((toy_out / "table1.json").read_text())
    assert table["per_task"]["point_reach"] == before["per_task"]["point_reach"]
    random = json.loads((tmp_path / "raw" / "random__point_reach.json").read_text())
    assert len(random["returns"]) == 4 and table["random_scores"]["point_reach"] == (
        pytest.approx(random["score"]))


def test_toy_report_for_some_tasks_keeps_the_others(toy_out, tmp_path, capsys):
    out = tmp_path / "out"
    shutil.copytree(toy_out, out)
    assert repro.main(["--toy", "--report-only", "--tasks", "pendulum", "--out", str(out)]) == 0
    table = json.loads((out / "table1.json").read_text())
    assert set(table["per_task"]) == {"pendulum", "point_reach"}
    assert set(json.loads((out / "compare.json").read_text())["per_task"]) == {
        "pendulum", "point_reach"}


@pytest.mark.parametrize("task", ["nope", "brax/nope"])
def test_unknown_task_exits_2_naming_it(task, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        repro.main(["--tasks", f"brax/hopper,{task}", "--out", str(tmp_path / "out")])
    assert exit_info.value.code == 2
    assert f"--tasks: unknown environment '{task}'; choose one of: " in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("argv, message", [
    (["--backend-for", "brax/hopper=foo"],
     "--backend-for: brax/hopper=foo: choose a backend from generalized, mjx"),
    (["--backend-for", "brax/nope=mjx"], "--backend-for: unknown environment 'brax/nope'"),
    (["--reset-for", "brax/hopper=fresh"],
     "--reset-for: brax/hopper=fresh: choose a reset from random, rollout, cached"),
    (["--reset-for", "brax/nope=rollout"], "--reset-for: unknown environment 'brax/nope'"),
    (["--episode-length-for", "brax/hopper=0"],
     "--episode-length-for: brax/hopper=0: must be positive"),
    (["--sgd-unroll", "0"], "--sgd-unroll: must be a positive integer, got 0"),
    (["--solver-loop", "fast"], "--solver-loop: invalid choice: 'fast'"),
])
def test_bad_per_task_options_exit_2_naming_them(argv, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        repro.main([*argv, "--dry-run", "--out", str(tmp_path / "out")])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize("ahead,chain", [(0, "all"), (1, "all"), (2, "all"), (2, "first")])
def test_run_jobs_compiles_the_next_jobs_while_one_runs(ahead, chain, monkeypatch):
    events, prepared = [], []

    class FakeJob:  # a PreparedJob that logs when it starts compiling and when it runs
        def __init__(self, args, job, after=None):
            self.job, self.after = job, after
            self.compiling = types.SimpleNamespace(done=lambda: False)
            events.append(("compile", job.task))
            prepared.append(self)

        def run(self):
            events.append(("run", self.job.task))
            return {self.job.cache_name: {"score": 0.0}}

    class FakeCache:
        def save(self, name, data):
            pass

    monkeypatch.setattr(repro, "PreparedJob", FakeJob)
    monkeypatch.setattr(repro, "is_done", lambda args, cache, job: False)
    monkeypatch.setattr(repro, "estimate_seconds", lambda args, job: None)
    args = repro.parse_args(["--compile-ahead", str(ahead), "--compile-chain", chain])
    jobs = [repro.Job("random", task) for task in "abcde"]
    assert repro.run_jobs(args, FakeCache(), jobs, None) == []
    for index, task in enumerate("abcde"):
        # Job i starts compiling once job i - ahead - 1 has run, before job i - ahead runs.
        compiled = events.index(("compile", task))
        runs_before = sum(kind == "run" for kind, _ in events[:compiled])
        assert runs_before == max(0, index - ahead), (ahead, events)
    assert [t for kind, t in events if kind == "run"] == list("abcde")
    if chain == "all":  # one compile at a time, in run order: each waits for the one before
        assert [job.after for job in prepared] == [None, *prepared[:-1]]
    else:  # the first compiles alone, the others side by side once it has ended
        assert [job.after for job in prepared] == [None] + [prepared[0]] * 4


def test_chained_background_compiles_run_one_at_a_time_in_order():
    log, lock = [], threading.Lock()

    def lower(name, seconds):
        with lock:
            log.append(("begin", name))
        time.sleep(seconds)
        if name == "b":
            raise ValueError("b failed")  # the next one still waits for it, then runs
        with lock:
            log.append(("end", name))
        return types.SimpleNamespace(compile=lambda: name)

    first = runner.BackgroundCompile(lower, "a", 0.3)
    second = runner.BackgroundCompile(lower, "b", 0.2, after=first)
    third = runner.BackgroundCompile(lower, "c", 0.0, after=second)
    assert third.result()[0] == "c" and first.result()[0] == "a"
    with pytest.raises(ValueError, match="b failed"):
        second.result()
    assert log == [("begin", "a"), ("end", "a"), ("begin", "b"), ("begin", "c"), ("end", "c")]
    assert first.began_at < second.began_at < third.began_at
    # The seconds count the compile alone, not the wait behind the one before.
    assert third.result()[1] < 0.25 and second.done() and third.done()


def test_negative_compile_ahead_exits_2_naming_it(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        repro.main(["--compile-ahead", "-1", "--dry-run", "--out", str(tmp_path / "out")])
    assert exit_info.value.code == 2
    assert "--compile-ahead: must be 0 or more, got -1" in capsys.readouterr().err


def test_figure3_leaves_spare_panels_empty(tmp_path):
    """5 tasks on a 2 x 4 grid: the three spare panels stay blank (no error)."""
    curves = {f"task{i}": {"ppo_clip": {"steps": [1, 2], "curves": [[1.0, 2.0], [1.5, None]]}}
              for i in range(5)}
    path = tmp_path / "figure3.png"
    repro.plot_figure3(curves, {task: 0.0 for task in curves}, path)
    assert path.stat().st_size > 0


TRACING_DRIVER = """
import json, sys
import jax, numpy as np
from jax._src import array as jax_array
sys.path.insert(0, sys.argv[1])
import reproduce_paper as repro

target, host = jax.devices()
reads = []  # the devices of the arrays read back to the host
value = jax_array.ArrayImpl._value
jax_array.ArrayImpl._value = property(lambda a: (reads.append(a.devices()), value.fget(a))[1])

def prepare(kind, with_host):
    repro.tracing_device = (lambda t: host) if with_host else (lambda t: None)
    args = repro.parse_args(["--toy", "--experiment", "table1", "--tasks",
                             sys.argv[3], "--out", sys.argv[2]])
    reads.clear()
    job = repro.PreparedJob(args, repro.Job(kind, sys.argv[3]))
    job.compiling.wait()
    return job, sum(target in d for d in reads)

def on_target(compiled):
    return all(s.device_set == {target} for s in jax.tree.leaves(compiled.input_shardings))

result = {}
for with_host in (False, True):
    job, result[f"table1 reads, host {with_host}"] = prepare("table1", with_host)
    result[f"table1 on target, host {with_host}"] = on_target(job.compiling.result()[0])
    result[f"table1 scores, host {with_host}"] = {
        name: (part["scores"], part["curves"]) for name, part in job.run().items()}
    job, result[f"random reads, host {with_host}"] = prepare("random", with_host)
    compiled, _ = job.compiling.result()
    out = compiled(*job.inputs)
    result[f"random returns, host {with_host}"] = np.asarray(out).tolist()
    result[f"random on target, host {with_host}"] = out.devices() == {target}
print("RESULT " + json.dumps(result))
"""


@pytest.mark.parametrize("task", ["brax/inverted_pendulum", "brax/hopper"])  # mjx, generalized
def test_programs_are_traced_without_reading_back_from_the_target_device(task, tmp_path):
    # Two CPU devices stand in for the accelerator (the first) and the host (the second).
    # A program's constants read back from a busy accelerator wait for its running program
    # (tracing_device): with the host as the tracing device none is read from the target,
    # and the program still runs on the target with the same results.
    flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    proc = subprocess.run([sys.executable, "-c", TRACING_DRIVER, str(ROOT / "scripts"),
                           str(tmp_path / "out"), task],
                          env={**os.environ, "XLA_FLAGS": flags.strip()},
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = next(line for line in proc.stdout.splitlines() if line.startswith("RESULT "))
    r = json.loads(line[len("RESULT "):])
    for kind in ("table1", "random"):
        assert r[f"{kind} reads, host False"] > 0, r  # the check sees reads
        assert r[f"{kind} reads, host True"] == 0, r
        assert r[f"{kind} on target, host True"] and r[f"{kind} on target, host False"], r
    assert r["random returns, host True"] == r["random returns, host False"]
    assert r["table1 scores, host True"] == r["table1 scores, host False"]


def test_speed_knobs_reach_the_task_configs():
    args = repro.parse_args(["--solver-loop", "while", "--sgd-unroll", "4", "--out", "unused"])
    spec = repro.make_spec(args, "brax/hopper")
    config = repro.task_config(spec, **repro.speed_knobs(args))
    assert (config.solver_loop, config.sgd_unroll) == ("while", 4)
    default = repro.parse_args(["--out", "unused"])
    assert repro.speed_knobs(default) == dict(sgd_unroll=1, solver_loop="parallel")
