"""The host loop around the compiled step: logging, evaluation, checkpoints, signals.

`train_and_log` is what the command line calls. It owns everything impure: files in the
run folder, the clock, signal handlers. The learning itself is `train.make_update_step`.

Exactness of resume: a checkpoint holds the whole `TrainState` (params, optimizer state,
statistics, KL beta, env state and current observations, PRNG key, iteration) and, in its
metadata, the byte length of `metrics.jsonl` at the save and the running sums of the
iterations not yet logged. A resumed run truncates the metrics file to that length, carries
on the sums, and draws evaluation keys from the iteration number, so it writes the same
lines with the same values (timing fields aside) as the run never interrupted, and on the
same machine its final parameters are bitwise the same. Checkpoints never force a log line:
the lines a run writes depend only on its config.

Metrics stay on the device between boundaries (iterations that log a line, evaluate or
save). A boundary's host side (one `device_get` of the metrics since the previous one and of
its evaluation, the finite check, the line, the checkpoint) runs after the next iteration has
been dispatched, so the device is not left idle while the host fetches and writes; a stop or
the end is handled at once. The step does not donate its input, so the boundary's state is
still there to save.

Failures: a non-finite loss, gradient norm or parameter (flags computed in the compiled
step) stops the run before anything is saved from the bad iteration, so the latest
checkpoint is the last good one.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import os
import shlex
import signal
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import jax
import numpy as np

from ppo_jax import checkpoint as checkpoint_lib
from ppo_jax import environments, sharding, train
from ppo_jax import logging as log_lib
from ppo_jax.config import PPOConfig
from ppo_jax.evaluate import check_inline, inline_delay, make_evaluator
from ppo_jax.train import TrainState, init, make_update_step, update_step_fn

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"
CHECKPOINT_DIR = "checkpoints"
TENSORBOARD_DIR = "tensorboard"
# Fields that may differ between a run and its resumption: they change what is logged or
# saved, never the learning.
RESUMABLE_CHANGES = ("log_every", "eval_every", "eval_episodes", "checkpoint_every",
                     "keep_checkpoints", "devices", "short_init_compile", "lower_step_first",
                     "command_buffer_scheduling", "llvm_expensive_passes")
# Per-iteration metrics that are summed over a log window (episode counts and sums) or
# whose last value is logged; every other metric is averaged over the window.
_SUM_KEYS = ("episodes", "episode_return_sum", "episode_length_sum", "nan_episodes")
_LAST_KEYS = ("kl_beta", "learning_rate", "first_ratio")
# Per-iteration episode means, NaN when no episode ended: the log computes them from the
# window's sums instead (and `--debug-nans` leaves them out, or every healthy run would stop).
_NAN_WHEN_EMPTY = ("episode_return", "episode_length")
_FINITE_CHECKS = {"total_loss": "loss", "grad_norm": "gradient norm", "params": "parameters"}
# Evaluation keys are fold_in(fold_in(PRNGKey(seed), _EVAL_STREAM), iteration): a pure
# function of the iteration, so a resumed run evaluates with the same keys.
_EVAL_STREAM = 0x4556414C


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


def load_config(out_dir: str | os.PathLike, field: str | None = None) -> PPOConfig:
    """The config of the run in `out_dir`; RunError when the folder is not a run, its
    message led by `field` (the argument that named the folder) when given."""
    lead = f"{field}: " if field else ""
    path = os.path.join(os.fspath(out_dir), CONFIG_FILE)
    if not os.path.isfile(path):
        raise RunError(f"{lead}{os.fspath(out_dir)!r} is not a run folder (no {CONFIG_FILE})")
    try:
        with open(path, encoding="utf-8") as f:
            return PPOConfig.from_dict(json.load(f))
    except (json.JSONDecodeError, TypeError, ValueError) as error:
        raise RunError(f"{lead}{path} is not a valid config: {error}") from None


def config_differences(saved: PPOConfig, given: PPOConfig) -> list[str]:
    """Names of the fields whose values differ and that a resume may not change."""
    diffs = []
    # An inline evaluation's slots and schedule are part of the train state.
    inline = saved.eval_inline or given.eval_inline
    for field in dataclasses.fields(PPOConfig):
        if field.name in RESUMABLE_CHANGES and not (
                inline and field.name in ("eval_every", "eval_episodes")):
            continue
        if getattr(saved, field.name) != getattr(given, field.name):
            diffs.append(f"{field.name} ({getattr(saved, field.name)!r} in the run, "
                         f"{getattr(given, field.name)!r} now)")
    return diffs


def _warn(text: str) -> None:
    print(f"ppo-jax-train: {text}", file=sys.stderr, flush=True)


@contextmanager
def _stop_requests() -> Iterator[list[str]]:
    """Turns SIGTERM and SIGINT into a request to stop at the next iteration boundary.

    A second Ctrl-C raises KeyboardInterrupt at once (the latest checkpoint stays intact:
    saves are atomic).
    """
    requests: list[str] = []
    previous = {}

    def handler(signum, frame):
        del frame
        if signum == signal.SIGINT and "SIGINT" in requests:
            raise KeyboardInterrupt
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


@contextmanager
def _debug_nans(enabled: bool) -> Iterator[None]:
    """JAX's NaN checking for the duration of the run (restored afterwards)."""
    before = jax.config.jax_debug_nans
    if enabled:
        jax.config.update("jax_debug_nans", True)
    try:
        yield
    finally:
        jax.config.update("jax_debug_nans", before)


class _Window:
    """Running sums of the per-iteration metrics since the last log line, on the host.

    Python floats (float64), added in iteration order; saved in every checkpoint, so a
    resumed run continues the same sums and logs the same values.
    """

    def __init__(self, saved: dict[str, Any] | None = None):
        saved = saved or {}
        self.iterations: int = int(saved.get("iterations", 0))
        self.sums: dict[str, float] = {key: 0.0 for key in _SUM_KEYS}
        self.sums.update(saved.get("sums", {}))
        self.means: dict[str, float] = dict(saved.get("means", {}))
        self.last: dict[str, float] = dict(saved.get("last", {}))

    def add(self, rows: list[dict[str, np.ndarray]]) -> None:
        for row in rows:
            self.iterations += 1
            for key, value in row.items():
                if key.startswith("finite_") or key in _NAN_WHEN_EMPTY:
                    continue
                if key in _SUM_KEYS:
                    self.sums[key] += float(value)
                elif key in _LAST_KEYS:
                    self.last[key] = float(value)
                else:
                    self.means[key] = self.means.get(key, 0.0) + float(value)

    def row(self) -> dict[str, Any]:
        row: dict[str, Any] = {key: self.means[key] / self.iterations
                               for key in sorted(self.means)}
        row.update(sorted(self.last.items()))
        count = self.sums["episodes"]
        row["episodes"] = int(count)
        row["episode_return"] = self.sums["episode_return_sum"] / count if count else None
        row["episode_length"] = self.sums["episode_length_sum"] / count if count else None
        row["nan_episodes"] = int(self.sums["nan_episodes"])
        return row

    def to_dict(self) -> dict[str, Any]:
        return {"iterations": self.iterations, "sums": dict(self.sums),
                "means": dict(self.means), "last": dict(self.last)}


@dataclasses.dataclass(frozen=True)
class _Boundary:
    """An iteration after which the host logs or saves: its state and what is on the device.

    `metrics` are the per-iteration metrics since the previous boundary, `eval_returns`
    the evaluation dispatched with it (None when none is due or it waits for the finite
    check), of the parameters after iteration `eval_of` (an inline evaluation's are older
    than the boundary); all still device arrays.
    The state is kept for the checkpoint (the step does not donate its input buffers).
    """

    iteration: int
    state: TrainState
    metrics: list[dict[str, jax.Array]]
    log: bool
    checkpoint: bool
    evaluate: bool
    eval_returns: jax.Array | None
    eval_of: int


def _check_finite(fetched: list[dict[str, np.ndarray]], first_iteration: int,
                  batch_size: int, checkpointer: checkpoint_lib.Checkpointer) -> None:
    for offset, row in enumerate(fetched):
        bad = [name for key, name in _FINITE_CHECKS.items() if not bool(row[f"finite_{key}"])]
        if not bad:
            continue
        iteration = first_iteration + offset
        names = " and ".join(bad) if len(bad) < 3 else f"{bad[0]}, {bad[1]} and {bad[2]}"
        raise RunError(f"non-finite {names} at iteration {iteration} (step "
                       f"{iteration * batch_size:,}); the run stopped; {_kept(checkpointer)}",
                       exit_code=1)


def _kept(checkpointer: checkpoint_lib.Checkpointer) -> str:
    latest = checkpointer.latest_step()
    if latest is None:
        return "no checkpoint had been saved yet"
    return f"the last good checkpoint, iteration {latest}, is kept in {checkpointer.directory}"


def train_and_log(config: PPOConfig | None = None, out_dir: str | os.PathLike = "runs/run", *,
                  resume: bool = False, start_time: float | None = None,
                  quiet: bool = False, tensorboard: bool = True, debug_nans: bool = False,
                  max_iterations: int | None = None, wandb_project: str | None = None
                  ) -> RunResult:
    """Trains `config` and writes the run folder (see DESIGN.md, "Files a run writes").

    SIGTERM and SIGINT (Ctrl-C) stop the run at the next iteration boundary with a
    checkpoint; `status` is then "interrupted" and `--resume` continues it exactly.

    Args:
      config: the run's config; with `resume`, None means the saved one, and a given one
        must agree with it except in the fields of `RESUMABLE_CHANGES`.
      out_dir: the run folder.
      resume: continue the run in `out_dir` from its latest readable checkpoint (from the
        beginning when it stopped before saving any).
      start_time: `time.time()` at process start, so `wall_s` includes imports.
      quiet: no console output.
      tensorboard: also write TensorBoard events (when tensorboardX is installed).
      debug_nans: turn on JAX's NaN checking (slow; pinpoints the operation).
      max_iterations: stop (with a checkpoint) after this many iterations of this call;
        for tests and staged runs.
      wandb_project: also send every metric line to this Weights & Biases project (needs
        the optional `wandb` package; off by default).

    Returns:
      A `RunResult`.

    Raises:
      RunError: bad input (exit code 2) or a failed run (exit code 1), with a one-line
        message; nothing in `out_dir` is lost.
    """
    start_time = time.time() if start_time is None else start_time
    out_dir = os.fspath(out_dir)
    if max_iterations is not None and (not isinstance(max_iterations, int)
                                       or max_iterations < 1):
        raise RunError(f"max_iterations: must be a positive integer, got {max_iterations!r}")
    if wandb_project is not None and not log_lib.wandb_available():
        raise RunError("wandb_project: the Weights & Biases hook needs the wandb package "
                       "(pip install wandb)")
    # Several processes: all check the folder before process 0 writes to it, and where one
    # refuses it (a folder seen differently), all stop.
    refused: RunError | None = None
    try:
        config = _resolve_config(config, out_dir, resume)
    except RunError as error:
        refused = error
    if not sharding.all_processes(refused is None):
        raise refused or RunError(f"out: another process of this run refused {out_dir!r}")
    # Unknown env, or an inline evaluation that cannot run: fail before writing.
    base_env = environments.make_base_env_from_config(config)
    check_inline(config, base_env, sharding.resolve_mesh(config))
    delay = inline_delay(config, base_env) if config.eval_inline else 0
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise RunError(f"out: {out_dir!r} is a file, not a folder")

    with _stop_requests() as stop, _debug_nans(debug_nans):
        try:
            os.makedirs(out_dir, exist_ok=True)
        except OSError as error:
            raise RunError(f"out: cannot write the run folder {out_dir!r}: "
                           f"{error.strerror or error}") from None
        checkpointer = checkpoint_lib.Checkpointer(os.path.join(out_dir, CHECKPOINT_DIR),
                                                   keep=config.keep_checkpoints)
        try:
            return _run(config, out_dir, checkpointer, stop, resume=resume,
                        start_time=start_time, quiet=quiet, tensorboard=tensorboard,
                        debug_nans=debug_nans, max_iterations=max_iterations,
                        wandb_project=wandb_project, eval_delay=delay)
        finally:
            checkpointer.close()


def _run(config: PPOConfig, out_dir: str, checkpointer: checkpoint_lib.Checkpointer,
         stop: list[str], *, resume: bool, start_time: float, quiet: bool, tensorboard: bool,
         debug_nans: bool, max_iterations: int | None, wandb_project: str | None,
         eval_delay: int) -> RunResult:
    """The body of `train_and_log`, once the folder and the checkpointer are in place;
    `eval_delay`: iterations from an inline evaluation's snapshot to its result."""
    update_step = make_update_step(config, wrap=_without_nan_metrics if debug_nans else None)
    init_key = jax.random.PRNGKey(config.seed)
    early_compile = None
    if resume:  # the fresh state is the target of the restore: the layout over devices
        state = init(config, init_key)
    else:
        state, early_compile = init_while_compiling(config, init_key, update_step)
    metadata: dict[str, Any] = {}
    restored = _restore(checkpointer, state, out_dir) if resume else None
    if restored is not None:
        state, metadata = restored
    # Several hosts: every process computes, only process 0 writes files and the console.
    writer = jax.process_index() == 0
    # Written once the resume is known to work (it may change the fields a resume may).
    if writer:
        log_lib.write_json(os.path.join(out_dir, CONFIG_FILE), config.to_dict(), sort_keys=True)
    iteration = int(metadata.get("iteration", 0))
    wall_offset = float(metadata.get("wall_s", 0.0))
    batch_size = config.batch_size
    metrics_log = (_open_metrics(os.path.join(out_dir, METRICS_FILE),
                                 int(metadata.get("metrics_offset", 0)))
                   if writer else log_lib.NullLog())
    # Extra destinations of every metric line, beside metrics.jsonl.
    sinks: list[Any] = []
    if writer and tensorboard and log_lib.tensorboard_available():
        # On resume, TensorBoard hides the events a killed process wrote after the checkpoint.
        sinks.append(log_lib.TensorBoardLog(os.path.join(out_dir, TENSORBOARD_DIR),
                                            purge_step=iteration * batch_size + 1 if resume
                                            else None))
    if writer and wandb_project is not None:
        sinks.append(log_lib.WandbLog(wandb_project, config=config.to_dict(),
                                      run_dir=out_dir))
    console = log_lib.Console(config.num_iterations * batch_size, quiet=quiet or not writer)
    window = _Window(metadata.get("window"))
    resume_hint = f"resume with: ppo-jax-train --resume {shlex.quote(out_dir)}"

    def wall() -> float:
        return wall_offset + time.time() - start_time

    def save(at_iteration: int, at_state: TrainState) -> None:
        checkpointer.save(at_iteration, at_state, {
            "iteration": at_iteration, "metrics_offset": metrics_log.offset(),
            "window": window.to_dict(), "wall_s": wall(), "config": config.to_dict()})

    def result(status: str, compile_s: float, last_eval: float | None = None,
               last_row: dict[str, Any] | None = None) -> RunResult:
        return RunResult(state=state, status=status, iterations=iteration,
                         steps=iteration * batch_size, wall_s=wall(), compile_s=compile_s,
                         final_eval_return=last_eval, last_row=last_row)

    try:
        if iteration >= config.num_iterations:
            console.message(f"the run in {out_dir} is already finished "
                            f"({iteration} iterations, {iteration * batch_size:,} steps)",
                            important=True)
            return result("finished", 0.0)
        eval_stream = jax.random.fold_in(init_key, _EVAL_STREAM)
        evaluator = make_evaluator(config) if config.eval_every else None
        # The evaluator is first needed `eval_every` iterations in: it compiles in a thread
        # meanwhile (lower+compile fills the cache that `evaluator(...)` then hits).
        eval_compile = None if evaluator is None else BackgroundCompile(
            evaluator.lower, state.params, state.obs_stats, eval_stream)
        compiling = early_compile or BackgroundCompile(update_step.lower, state)
        compiled, compile_s = compiling.result()
        if debug_nans:  # through `jit`, which JAX checks (it does not check `compiled`)
            compiled = _checked_step(update_step, config)

        # A stop (SIGTERM, SIGINT) asked of this process or, in a run over several, of any
        # of them: all get the same answer, so all stop at the same iteration with the same
        # checkpoint. Mid-run the answer is for the check before (lag 1), so no process
        # waits on another's device; the check after the compile answers for itself.
        stop_agreed = sharding.Agreement()
        if stop_agreed(bool(stop), lag=0):  # asked to stop while compiling
            if iteration not in checkpointer.all_steps():
                save(iteration, state)
            console.message(f"stopped by {_stop_reason(stop)} at iteration {iteration}; "
                            f"{resume_hint}", important=True)
            return result("interrupted", compile_s)

        last_row: dict[str, Any] | None = None
        last_eval: float | None = None
        pending: list[dict[str, jax.Array]] = []
        window_start_iteration, window_start_time = iteration, time.time()

        def evaluate(at_iteration: int, at_state: TrainState) -> jax.Array:
            if eval_compile is not None:
                eval_compile.result()
            key = jax.random.fold_in(eval_stream, at_iteration)
            return evaluator(at_state.params, at_state.obs_stats, key)["returns"]

        def finish(due: _Boundary) -> None:
            """The host side of a boundary: fetch, check, log, save, in that order."""
            nonlocal window, window_start_iteration, window_start_time, last_row, last_eval
            fetched, returns = jax.device_get((due.metrics, due.eval_returns))
            _check_finite(fetched, due.iteration - len(fetched) + 1, batch_size, checkpointer)
            if due.evaluate and returns is None:  # not dispatched ahead: now, on a good state
                returns = jax.device_get(evaluate(due.iteration, due.state))
            window.add(fetched)
            if due.log:
                now = time.time()
                row = {"iteration": due.iteration, "step": due.iteration * batch_size,
                       **window.row(),
                       "sps": ((due.iteration - window_start_iteration) * batch_size
                               / max(now - window_start_time, 1e-9)),
                       "wall_s": wall()}
                if returns is not None:
                    last_eval = float(np.mean(returns))
                    row["eval_return"] = last_eval
                    row["eval_return_std"] = float(np.std(returns))
                    row["eval_iteration"] = due.eval_of
                    row["eval_step"] = due.eval_of * batch_size
                row["compile_s"] = compile_s
                metrics_log.write(row)
                for sink in sinks:
                    sink.write(row)
                console.update(row)
                last_row = row
                window = _Window()
                window_start_iteration, window_start_time = due.iteration, time.time()
            if due.checkpoint:
                save(due.iteration, due.state)

        # A boundary's host side waits until the next iteration is dispatched, so the
        # device never idles while the host fetches and writes (one boundary behind).
        deferred: _Boundary | None = None
        this_call = 0
        while iteration < config.num_iterations:
            try:
                state, metrics = compiled(state)
            except FloatingPointError as error:  # raised by --debug-nans
                if deferred is not None:  # the iteration before was good: log and save it
                    finish(deferred)
                raise RunError(f"--debug-nans: {_first_line(error)} in iteration "
                               f"{iteration + 1}; the run stopped; {_kept(checkpointer)}",
                               exit_code=1) from None
            pending.append(metrics)
            iteration += 1
            this_call += 1
            if deferred is not None:
                finish(deferred)
                deferred = None
            at_end = iteration == config.num_iterations
            asked = stop_agreed(bool(stop))
            stopping = asked or (max_iterations is not None and this_call >= max_iterations)
            # Separate: every eval_every iterations and at the end. Inline: the result of the
            # snapshot `eval_delay` iterations back; at the end, a separate one.
            separate_due = evaluator is not None and (at_end or (
                not config.eval_inline and iteration % config.eval_every == 0))
            inline_due = (config.eval_inline and not separate_due and iteration >= eval_delay
                          and (iteration - eval_delay) % config.eval_every == 0)
            eval_due = separate_due or inline_due
            log_due = iteration % config.log_every == 0 or eval_due or at_end
            checkpoint_due = (at_end or stopping or (
                config.checkpoint_every and iteration % config.checkpoint_every == 0))
            if not (log_due or checkpoint_due):
                continue
            # Under --debug-nans nothing waits, and nothing is evaluated before its check.
            defer = not (at_end or stopping or debug_nans)
            if inline_due:
                returns, eval_of = state.evaluation.returns, iteration - eval_delay
            else:
                returns = evaluate(iteration, state) if separate_due and defer else None
                eval_of = iteration
            due = _Boundary(iteration, state, pending, log_due, bool(checkpoint_due), eval_due,
                            returns, eval_of)
            pending = []
            if defer:
                deferred = due
                continue
            finish(due)
            if stopping and not at_end:
                reason = _stop_reason(stop) if asked else f"max_iterations={max_iterations}"
                console.message(f"stopped by {reason} at iteration {iteration} (step "
                                f"{iteration * batch_size:,}); checkpoint saved; "
                                f"{resume_hint}", important=True)
                return result("interrupted", compile_s, last_eval, last_row)
    finally:
        metrics_log.close()
        for sink in sinks:
            sink.close()
    console.message(f"done: {iteration * batch_size:,} steps in {wall():.1f}s"
                    + (f", final return {last_row['episode_return']:.1f}"
                       if last_row and last_row.get("episode_return") is not None else ""))
    return result("finished", compile_s, last_eval, last_row)


def _stop_reason(stop: list[str]) -> str:
    """What asked for the stop the agreement found: this process's signal, or another's."""
    return stop[0] if stop else "a stop asked of another process"


def _restore(checkpointer: checkpoint_lib.Checkpointer, target: TrainState, out_dir: str
             ) -> tuple[TrainState, dict[str, Any]] | None:
    """The latest readable checkpoint's state and metadata; None when the run saved none.

    Damaged checkpoints are moved aside (to `<step>.corrupt`); when an older one loads,
    each gets a line on stderr; when none does, the one-line error says so.
    """
    directory = checkpointer.directory
    names = os.listdir(directory) if os.path.isdir(directory) else []
    steps = checkpointer.all_steps()
    if not steps:
        if any(".corrupt" in name for name in names):
            raise RunError(f"resume: no readable checkpoint in {directory} (the damaged "
                           "ones were moved aside as <step>.corrupt)")
        _warn(f"resume: the run in {out_dir} stopped before its first checkpoint; "
              "starting it again from the beginning")
        return None
    reasons = _Collect()
    checkpoint_logger = logging.getLogger(checkpoint_lib.__name__)
    checkpoint_logger.addHandler(reasons)
    propagate, checkpoint_logger.propagate = checkpoint_logger.propagate, False
    try:
        step, state, metadata = checkpointer.restore_latest_valid(target)
    except checkpoint_lib.CheckpointError as error:
        moved = len(checkpointer.all_steps()) < len(steps)
        raise RunError(f"resume: {error}" + ("; the damaged ones are kept as <step>.corrupt"
                                             if moved else "")) from None
    finally:
        checkpoint_logger.removeHandler(reasons)
        checkpoint_logger.propagate = propagate
    skipped = [s for s in reversed(steps) if s > step]
    for skipped_step, reason in zip(skipped, reasons.messages, strict=False):
        _warn(f"resume: checkpoint {skipped_step} is damaged and was moved aside to "
              f"{skipped_step}.corrupt ({reason})")
    if skipped:
        _warn(f"resume: continuing from checkpoint {step}, the newest readable one")
    return state, metadata


class _Collect(logging.Handler):
    """Keeps the reasons the checkpoint module logs for the checkpoints it skips."""

    def __init__(self):
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        reason = record.args[0] if isinstance(record.args, tuple) and record.args else None
        self.messages.append(str(reason) if reason is not None else record.getMessage())


def _open_metrics(path: str, offset: int) -> log_lib.MetricsLog:
    """The metrics file, cut back to `offset` bytes (the length recorded with the checkpoint)."""
    size = os.path.getsize(path) if os.path.exists(path) else 0
    if size < offset:
        _warn(f"resume: {path} is shorter ({size} bytes) than when the checkpoint was saved "
              f"({offset} bytes); appending to it as it is")
        return log_lib.MetricsLog(path)
    return log_lib.MetricsLog(path, offset=offset)


def _checked_step(update_step: Any, config: PPOConfig) -> Any:
    """The step under `--debug-nans`: an iteration that goes non-finite is re-run checked.

    JAX checks the outputs of a jitted function, and on a NaN re-runs it op by op to raise
    FloatingPointError naming the operation; but (jax 0.10) only on calls that take the
    Python path, which repeated calls to one function skip. So an iteration whose finite
    flags are down is run again through a fresh `jit` of the plain (unjitted) step, whose
    first call is checked and whose op-by-op re-run reaches inside it.
    """
    plain_step = _without_nan_metrics(functools.partial(update_step_fn, config=config))

    def step(state: TrainState) -> tuple[TrainState, dict[str, jax.Array]]:
        new_state, metrics = update_step(state)
        if not all(bool(metrics[f"finite_{key}"]) for key in _FINITE_CHECKS):
            jax.jit(plain_step)(state)
        return new_state, metrics

    return step


def _without_nan_metrics(update_step: Any) -> Any:
    def step(state: TrainState) -> tuple[TrainState, dict[str, jax.Array]]:
        state, metrics = update_step(state)
        return state, {k: v for k, v in metrics.items() if k not in _NAN_WHEN_EMPTY}

    return step


class BackgroundCompile:
    """`lower(*args).compile()` in a thread, started now; `result()` waits for it.

    `result()` gives `(compiled, seconds the compile took)` and re-raises the thread's
    error. The thread is not a daemon: a process that never asks still waits for it at
    exit rather than tearing down a compile in progress.

    With `after` (another `BackgroundCompile`), the compile begins only once that one has
    ended, however it ended: a chain of them compiles one at a time, in order. Compiles
    side by side share the host's cores and the GIL (tracing is Python), so each finishes
    later than it would alone: three at once took 65 s each on an H100 host, where each
    alone took 29-30 s. `began_at` is the `time.time()` at which the compile began (None
    until then); the seconds exclude the wait and add `spent_s` (work done for this
    compile before it, such as a lowering on the caller's thread).
    """

    def __init__(self, lower: Any, *args: Any, after: BackgroundCompile | None = None,
                 spent_s: float = 0.0):
        self._outcome: tuple[Any, float] | BaseException | None = None
        self.began_at: float | None = None

        def work() -> None:
            if after is not None:
                after.wait()
            start = self.began_at = time.time()
            try:
                self._outcome = (lower(*args).compile(), time.time() - start + spent_s)
            except BaseException as error:  # handed to the caller of result()
                self._outcome = error

        self._thread = threading.Thread(target=work, name="ppo-jax-compile")
        self._thread.start()

    def done(self) -> bool:
        """Whether the compile has ended (result() would not wait)."""
        return not self._thread.is_alive()

    def wait(self) -> None:
        """Waits for the compile to end, however it ends (result() gives the outcome)."""
        self._thread.join()

    def result(self) -> tuple[Any, float]:
        self._thread.join()
        if isinstance(self._outcome, BaseException):
            raise self._outcome
        assert self._outcome is not None
        return self._outcome


def init_while_compiling(config: PPOConfig, key: jax.Array, update_step: Any,
                         marks: dict[str, float] | None = None
                         ) -> tuple[TrainState, BackgroundCompile]:
    """`init(config, key)`, while `update_step` compiles in a thread from the state's shapes.
    Returns the state and the step's compile, whose seconds count its lowering too.

    The Python work (tracing init, which gives the shapes, lowering it, then lowering the
    step) runs here, one piece after another, and each XLA compile in a thread as soon as
    its program is lowered: init's compile overlaps the step's lowering, and the step's
    compile overlaps init's compile and run. Two threads tracing at once would take turns
    on the GIL (brax_ant on mjx, 64 envs, this project's 2-core CPU, 2026-12-22: the step's
    lowering ended 3.0-3.1 s later when it ran in the thread beside init's tracing).

    With `config.lower_step_first` the step is lowered before init's program (both need
    only init's trace), so the step's compile begins sooner and init's lowering and compile
    happen beside it.

    `marks`, where given, gets the `time.time()` at the end of each piece on this thread:
    `init_traced`, `step_lowering_began`, `init_lowered`, `init_compiled` (the step's
    lowering ends at the returned compile's `began_at`)."""
    def mark(name: str) -> None:
        if marks is not None:
            marks[name] = time.time()

    traced = train.init_program(config).trace(key, None)
    mark("init_traced")

    def lower_step() -> BackgroundCompile:
        start = time.time()
        mark("step_lowering_began")
        step_lowered = update_step.lower(traced.out_info)
        return BackgroundCompile(lambda: step_lowered, spent_s=time.time() - start)

    compiling = lower_step() if config.lower_step_first else None
    init_lowered = traced.lower()
    mark("init_lowered")
    init_compiling = BackgroundCompile(lambda: init_lowered)
    if compiling is None:
        compiling = lower_step()
    init_compiled, _ = init_compiling.result()
    mark("init_compiled")
    return init_compiled(key, None), compiling


def enable_compile_cache(path: str | os.PathLike) -> str:
    """Keep compiled programs in the folder `path` (made if missing) and read them back: a
    later process that compiles the same program on the same machine, JAX version and
    flags loads it instead (JAX's persistent compilation cache; programs that compiled in
    under a second are not kept). Takes effect for the compiles after this call, even when
    the process has compiled before. Returns the folder; RunError when it cannot be used.

    The cache is trusted code: a folder others may write to lets them run code here."""
    from jax.experimental.compilation_cache import compilation_cache

    folder = os.path.abspath(os.path.expanduser(os.fspath(path)))
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as error:
        raise RunError(f"compile_cache: cannot make the folder {folder!r} "
                       f"({error.strerror or error})") from None
    if not os.access(folder, os.W_OK | os.X_OK):
        raise RunError(f"compile_cache: the folder {folder!r} is not writable")
    jax.config.update("jax_compilation_cache_dir", folder)
    compilation_cache.reset_cache()  # JAX reads the setting once, at its first compile
    return folder


def _first_line(error: BaseException) -> str:
    lines = str(error).strip().splitlines()
    return lines[0] if lines else type(error).__name__


def _resolve_config(config: PPOConfig | None, out_dir: str, resume: bool) -> PPOConfig:
    if resume:
        saved = load_config(out_dir, "resume")
        if config is None:
            return saved
        diffs = config_differences(saved, config)
        if diffs:
            raise RunError(f"resume: the config differs from the run in {out_dir} in "
                           + "; ".join(diffs))
        return config
    if config is None:
        raise RunError("config: a config is needed unless resuming")
    existing = [name for name in (CONFIG_FILE, METRICS_FILE, CHECKPOINT_DIR)
                if os.path.exists(os.path.join(out_dir, name))]
    if existing:
        raise RunError(f"out: {out_dir!r} already holds a run ({', '.join(existing)}); "
                       f"continue it with --resume {shlex.quote(out_dir)} or choose another "
                       "--out")
    return config


__all__ = ["RunError", "RunResult", "config_differences", "load_config", "train_and_log"]
