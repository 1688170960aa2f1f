"""The host loop around the compiled step: logging, evaluation, checkpoints, signals.

`train_and_log` is what the command line calls. It owns everything impure: files in the
run folder, the clock, signal handlers. The learning itself is `train.make_update_step`.

Exactness of resume: a checkpoint holds the whole `TrainState` (params, optimizer state,
statistics, KL beta, env state and current observations, PRNG key, iteration) plus, in its
metadata, the byte offset of `metrics.jsonl` and the episode sums not yet logged. A resumed
run truncates the metrics file to that offset and continues; on the same machine its final
parameters are bitwise those of the run never interrupted.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import jax
import numpy as np

from ppo_jax import checkpoint as checkpoint_lib
from ppo_jax import environments
from ppo_jax import logging as log_lib
from ppo_jax.config import PPOConfig
from ppo_jax.evaluate import make_evaluator
from ppo_jax.train import TrainState, init, make_update_step

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"
CHECKPOINT_DIR = "checkpoints"
# Fields that may differ between a run and its resumption: they change what is logged or
# saved, never the learning.
RESUMABLE_CHANGES = ("log_every", "eval_every", "eval_episodes", "checkpoint_every",
                     "keep_checkpoints", "devices")
# Metrics averaged over the iterations between two log lines.
_MEAN_KEYS = ("total_loss", "policy_loss", "value_loss", "entropy", "approx_kl", "kl",
              "kl_final", "clip_fraction", "grad_norm", "explained_variance", "value_mean",
              "reward_mean", "ratio_mean")
_LAST_KEYS = ("kl_beta", "learning_rate", "first_ratio")
_FINITE_CHECKS = ("total_loss", "grad_norm", "params")


class RunError(Exception):
    """A run cannot start or continue; the message is one line for the user.

    `exit_code` is 2 for bad input (a wrong folder, an incompatible config) and 1 for a run
    that failed (non-finite numbers).
    """

    def __init__(self, message: str, exit_code: int = 2):
        super().__init__(message)
        self.exit_code = exit_code


@dataclasses.dataclass
class RunResult:
    """What `train_and_log` returns."""

    state: TrainState
    status: str                     # "finished" or "interrupted"
    iterations: int
    steps: int
    wall_s: float
    compile_s: float
    final_eval_return: float | None = None
    last_row: dict[str, Any] | None = None


def load_config(out_dir: str | os.PathLike) -> PPOConfig:
    """The config of the run in `out_dir`; RunError when the folder is not a run."""
    path = os.path.join(os.fspath(out_dir), CONFIG_FILE)
    if not os.path.isfile(path):
        raise RunError(f"resume: {os.fspath(out_dir)!r} is not a run folder (no {CONFIG_FILE})")
    try:
        with open(path, encoding="utf-8") as f:
            return PPOConfig.from_dict(json.load(f))
    except (json.JSONDecodeError, TypeError, ValueError) as error:
        raise RunError(f"resume: {path} is not a valid config: {error}") from None


def config_differences(saved: PPOConfig, given: PPOConfig) -> list[str]:
    """Names of the fields whose values differ and that a resume may not change."""
    diffs = []
    for field in dataclasses.fields(PPOConfig):
        if field.name in RESUMABLE_CHANGES:
            continue
        if getattr(saved, field.name) != getattr(given, field.name):
            diffs.append(f"{field.name} ({getattr(saved, field.name)!r} in the run, "
                         f"{getattr(given, field.name)!r} now)")
    return diffs


def _write_json_atomic(path: str, data: Any) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(data, f, indent=2, sort_keys=True)
        f.write("\n")
    os.replace(tmp, path)


@contextmanager
def _stop_requests() -> Iterator[list[str]]:
    """Turns SIGTERM and SIGINT into a request to stop at the next iteration boundary."""
    requests: list[str] = []
    previous = {}

    def handler(signum, frame):
        del frame
        requests.append(signal.Signals(signum).name)

    for sig in (signal.SIGTERM, signal.SIGINT):
        try:
            previous[sig] = signal.signal(sig, handler)
        except ValueError:  # not the main thread: leave signals alone
            pass
    try:
        yield requests
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


class _Window:
    """Per-iteration device metrics since the last log line, fetched in one transfer."""

    def __init__(self, sums: dict[str, float] | None = None):
        self.items: list[dict[str, jax.Array]] = []
        self.sums = dict(sums or {"episodes": 0.0, "episode_return_sum": 0.0,
                                  "episode_length_sum": 0.0, "nan_episodes": 0.0})

    def add(self, metrics: dict[str, jax.Array]) -> None:
        self.items.append(metrics)

    def fetch(self) -> list[dict[str, np.ndarray]]:
        fetched = jax.device_get(self.items)
        self.items = []
        for row in fetched:
            for key in self.sums:
                self.sums[key] += float(row[key])
        return fetched


def _row(fetched: list[dict[str, np.ndarray]], sums: dict[str, float]) -> dict[str, Any]:
    row: dict[str, Any] = {}
    for key in _MEAN_KEYS:
        if key in fetched[0]:
            row[key] = float(np.mean([float(r[key]) for r in fetched]))
    for key in _LAST_KEYS:
        if key in fetched[-1]:
            row[key] = float(fetched[-1][key])
    count = sums["episodes"]
    row["episodes"] = int(count)
    row["episode_return"] = sums["episode_return_sum"] / count if count else None
    row["episode_length"] = sums["episode_length_sum"] / count if count else None
    row["nan_episodes"] = int(sums["nan_episodes"])
    return row


def _check_finite(fetched: list[dict[str, np.ndarray]], first_iteration: int) -> None:
    for offset, row in enumerate(fetched):
        for name in _FINITE_CHECKS:
            if not bool(row[f"finite_{name}"]):
                raise RunError(
                    f"non-finite {name.replace('_', ' ')} at iteration "
                    f"{first_iteration + offset}; the run stopped and its last good checkpoint "
                    "is kept", exit_code=1)


def train_and_log(config: PPOConfig | None = None, out_dir: str | os.PathLike = "runs/run", *,
                  resume: bool = False, start_time: float | None = None,
                  quiet: bool = False, tensorboard: bool = True, debug_nans: bool = False,
                  max_iterations: int | None = None) -> RunResult:
    """Trains `config` and writes the run folder (see DESIGN.md, "Files a run writes").

    Args:
      config: the run's config; with `resume`, None means the saved one, and a given one
        must agree with it except in the fields of `RESUMABLE_CHANGES`.
      out_dir: the run folder.
      resume: continue the run in `out_dir` from its latest checkpoint.
      start_time: `time.time()` at process start, so `wall_s` includes imports.
      quiet: no console output.
      tensorboard: also write TensorBoard events (when tensorboardX is installed).
      debug_nans: turn on JAX's NaN checking (slow; pinpoints the operation).
      max_iterations: stop (with a checkpoint) after this many iterations of this call;
        for tests and staged runs.

    Returns:
      A `RunResult`.

    Raises:
      RunError: bad input (exit code 2) or a failed run (exit code 1), with a one-line
        message; nothing in `out_dir` is lost.
    """
    start_time = time.time() if start_time is None else start_time
    out_dir = os.fspath(out_dir)
    config = _resolve_config(config, out_dir, resume)
    if debug_nans:
        jax.config.update("jax_debug_nans", True)
    environments.make_base_env(config.env, config.backend)  # unknown env: fail before writing

    os.makedirs(out_dir, exist_ok=True)
    _write_json_atomic(os.path.join(out_dir, CONFIG_FILE), config.to_dict())
    checkpointer = checkpoint_lib.Checkpointer(os.path.join(out_dir, CHECKPOINT_DIR),
                                               keep=config.keep_checkpoints)
    console = log_lib.Console(config.num_iterations * config.batch_size, quiet=quiet)
    state = init(config, jax.random.PRNGKey(config.seed))
    metadata: dict[str, Any] = {}
    if resume:
        try:
            _, state, metadata = checkpointer.restore_latest_valid(state)
        except checkpoint_lib.CheckpointError as error:
            raise RunError(f"resume: {error}") from None
    iteration = int(metadata.get("iteration", 0))
    wall_offset = float(metadata.get("wall_s", 0.0))
    metrics_log = log_lib.MetricsLog(os.path.join(out_dir, METRICS_FILE),
                                     offset=metadata.get("metrics_offset", 0 if not resume
                                                         else None) if resume else 0)
    tb_log = (log_lib.TensorBoardLog(os.path.join(out_dir, "tensorboard"))
              if tensorboard and log_lib.tensorboard_available() else None)
    window = _Window(metadata.get("pending_sums"))

    def wall() -> float:
        return wall_offset + time.time() - start_time

    def save() -> None:
        checkpointer.save(iteration, state, {
            "iteration": iteration, "metrics_offset": metrics_log.offset(),
            "pending_sums": window.sums, "wall_s": wall(), "config": config.to_dict()})

    update_step = make_update_step(config)
    compile_start = time.time()
    compiled = update_step.lower(state).compile()
    compile_s = time.time() - compile_start
    evaluator = make_evaluator(config) if config.eval_every else None
    eval_key = jax.random.PRNGKey(config.seed + 1)

    status = "finished"
    last_row: dict[str, Any] | None = None
    last_eval: float | None = None
    window_start_iteration, window_start_time = iteration, time.time()
    this_call = 0
    try:
        with _stop_requests() as stop:
            while iteration < config.num_iterations:
                state, metrics = compiled(state)
                window.add(metrics)
                iteration += 1
                this_call += 1
                at_end = iteration == config.num_iterations
                stopping = bool(stop) or (max_iterations is not None
                                          and this_call >= max_iterations)
                checkpoint_due = (config.checkpoint_every
                                  and iteration % config.checkpoint_every == 0)
                if iteration % config.log_every and not (at_end or stopping or checkpoint_due):
                    continue
                fetched = window.fetch()
                _check_finite(fetched, window_start_iteration + 1)
                now = time.time()
                steps_done = (iteration - window_start_iteration) * config.batch_size
                row = {"iteration": iteration, "step": iteration * config.batch_size,
                       **_row(fetched, window.sums),
                       "sps": steps_done / max(now - window_start_time, 1e-9),
                       "wall_s": wall()}
                if evaluator is not None and (iteration % config.eval_every == 0 or at_end):
                    eval_key, key = jax.random.split(eval_key)
                    result = jax.device_get(evaluator(state.params, state.obs_stats, key))
                    last_eval = float(np.mean(result["returns"]))
                    row["eval_return"] = last_eval
                    row["eval_return_std"] = float(np.std(result["returns"]))
                row["compile_s"] = compile_s
                metrics_log.write(row)
                if tb_log is not None:
                    tb_log.write(row)
                console.update(row)
                last_row = row
                window.sums = {k: 0.0 for k in window.sums}
                window_start_iteration, window_start_time = iteration, time.time()
                if checkpoint_due or at_end or stopping:
                    save()
                if stopping and not at_end:
                    status = "interrupted"
                    reason = stop[0] if stop else f"max_iterations={max_iterations}"
                    console.message(f"stopped by {reason} at step {iteration * config.batch_size:,}"
                                    f"; resume with: ppo-jax-train --resume {out_dir}")
                    break
    finally:
        metrics_log.close()
        if tb_log is not None:
            tb_log.close()
        checkpointer.close()
    if status == "finished":
        console.message(f"done: {iteration * config.batch_size:,} steps in {wall():.1f}s"
                        + (f", final return {last_row['episode_return']:.1f}"
                           if last_row and last_row.get("episode_return") is not None else ""))
    return RunResult(state=state, status=status, iterations=iteration,
                     steps=iteration * config.batch_size, wall_s=wall(), compile_s=compile_s,
                     final_eval_return=last_eval, last_row=last_row)


def _resolve_config(config: PPOConfig | None, out_dir: str, resume: bool) -> PPOConfig:
    if resume:
        saved = load_config(out_dir)
        if config is None:
            return saved
        diffs = config_differences(saved, config)
        if diffs:
            raise RunError(f"resume: the config differs from the run in {out_dir}: "
                           + "; ".join(diffs))
        return config
    if config is None:
        raise RunError("config: a config is needed unless resuming")
    existing = [name for name in (CONFIG_FILE, METRICS_FILE, CHECKPOINT_DIR)
                if os.path.exists(os.path.join(out_dir, name))]
    if existing:
        raise RunError(f"out: {out_dir!r} already holds a run ({', '.join(existing)}); "
                       f"continue it with --resume {out_dir} or choose another --out")
    return config


def steps_to_text(steps: int) -> str:
    return f"{steps:,}" if steps < 1e6 else f"{steps / 1e6:.1f}M"


__all__ = ["RunError", "RunResult", "config_differences", "load_config", "train_and_log",
           "math"]
