"""Where metrics go: `metrics.jsonl`, optional TensorBoard events, and the console.

Metrics reach the host only at log points (the runner decides when); this module only
formats and writes them.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import sys
from typing import Any, TextIO


def _clean(value: Any) -> Any:
    """JSON-safe: NaN and Inf become null; numpy scalars become Python numbers."""
    if hasattr(value, "item"):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_json(path: str | os.PathLike, data: Any, *, sort_keys: bool = False) -> None:
    """Writes `data` as indented JSON, atomically (a temporary file renamed into place),
    creating the folder when missing; a crash never leaves a half-written file."""
    path = os.fspath(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(data, f, indent=2, sort_keys=sort_keys)
        f.write("\n")
    os.replace(tmp, path)


class OutputError(ValueError):
    """A path a program cannot write to; the message is one line naming the flag and why."""


def check_output(path: str | os.PathLike, *, flag: str | None = "--out",
                 folder: bool = False) -> str:
    """Checks, without writing anything, that this process could write `path` (a file, or
    with `folder=True` a folder), the folders it lacks made later by whoever writes there:
    for a program to call before the work whose result goes there, so that a bad path costs
    nothing. Returns the absolute path.

    Raises:
      OutputError: naming `flag` (unless None), the path and why: a folder given for a
        file, a file where a folder of the path should be, a folder that is not writable.
    """
    prefix = f"{flag}: " if flag else ""
    path = os.path.abspath(os.path.expanduser(os.fspath(path)))
    target = path if folder else os.path.dirname(path)
    if not folder and os.path.isdir(path):
        raise OutputError(f"{prefix}{path!r} is a folder; give a file's path")
    existing = target  # the nearest part of the path that exists
    while not os.path.exists(existing) and os.path.dirname(existing) != existing:
        existing = os.path.dirname(existing)
    if not os.path.isdir(existing):
        raise OutputError(f"{prefix}cannot make the folder {target!r} ({existing!r} is a "
                          "file)")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise OutputError(f"{prefix}the folder {existing!r} is not writable")
    return path


def _checked_argument(text: str, folder: bool) -> pathlib.Path:
    try:
        check_output(text, flag=None, folder=folder)
    except OutputError as error:
        raise argparse.ArgumentTypeError(str(error)) from None
    return pathlib.Path(text)


def output_file(text: str) -> pathlib.Path:
    """An argparse `type` for a file a program will write: `check_output` at parse time,
    so that a bad path ends the program with argparse's one-line error before any work."""
    return _checked_argument(text, folder=False)


def output_folder(text: str) -> pathlib.Path:
    """`output_file` for a folder a program will write into."""
    return _checked_argument(text, folder=True)


class MetricsLog:
    """Appends one JSON object per logged iteration to `path`."""

    def __init__(self, path: str | os.PathLike, offset: int | None = None):
        self.path = os.fspath(path)
        if offset is not None and os.path.exists(self.path):
            # Resuming: drop lines written after the checkpoint, so none is duplicated.
            with open(self.path, "r+b") as f:
                f.truncate(offset)
        self._file = open(self.path, "a", encoding="utf-8")

    def write(self, row: dict[str, Any]) -> None:
        self._file.write(json.dumps({k: _clean(v) for k, v in row.items()}) + "\n")
        self._file.flush()

    def offset(self) -> int:
        self._file.flush()
        return self._file.tell()

    def close(self) -> None:
        self._file.close()


class NullLog:
    """Stands in for `MetricsLog` on the processes that do not write (all but process 0)."""

    def write(self, row: dict[str, Any]) -> None:
        del row

    def offset(self) -> int:
        return 0

    def close(self) -> None:
        pass


class TensorBoardLog:
    """Scalars to TensorBoard event files through tensorboardX, when it is installed.

    `purge_step` (for a resumed run): TensorBoard hides the events of earlier writers in
    `directory` at steps from `purge_step` on, so lines a killed run wrote after its last
    checkpoint do not show twice.
    """

    def __init__(self, directory: str | os.PathLike, purge_step: int | None = None):
        from tensorboardX import SummaryWriter  # optional dependency

        self._writer = SummaryWriter(os.fspath(directory), purge_step=purge_step)

    def write(self, row: dict[str, Any]) -> None:
        step = int(row["step"])
        for key, value in row.items():
            value = _clean(value)
            if key != "step" and isinstance(value, (int, float)) and not isinstance(value, bool):
                self._writer.add_scalar(key, value, step)

    def close(self) -> None:
        self._writer.close()


def tensorboard_available() -> bool:
    try:
        import tensorboardX  # noqa: F401
    except ImportError:
        return False
    return True


class WandbLog:
    """Optional Weights & Biases hook: the same rows as `metrics.jsonl`, keyed by env step.

    Off unless asked for, and `wandb` is never a dependency: constructing one without it
    installed raises ImportError saying so. `init_kwargs` go to `wandb.init` (entity,
    group, tags, mode="offline", ...).
    """

    def __init__(self, project: str, config: dict[str, Any] | None = None,
                 run_dir: str | os.PathLike | None = None, **init_kwargs: Any):
        try:
            import wandb  # optional dependency
        except ImportError:
            raise ImportError("the Weights & Biases hook needs the wandb package: "
                              "pip install wandb") from None
        self._run = wandb.init(project=project, config=config,
                               dir=os.fspath(run_dir) if run_dir else None, **init_kwargs)

    def write(self, row: dict[str, Any]) -> None:
        values = {key: _clean(value) for key, value in row.items()
                  if isinstance(_clean(value), (int, float)) and not isinstance(value, bool)}
        self._run.log(values, step=int(row["step"]))

    def close(self) -> None:
        self._run.finish()


def wandb_available() -> bool:
    try:
        import wandb  # noqa: F401
    except ImportError:
        return False
    return True


def replay_metrics(path: str | os.PathLike, *loggers: Any) -> int:
    """Writes every row of a finished run's `metrics.jsonl` to `loggers` (e.g. a
    `WandbLog`), so a run trained without the hook can still be uploaded. Returns the
    row count; a partial last line is skipped."""
    count = 0
    with open(path, encoding="utf-8") as f:
        for line in f:
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue
            for logger in loggers:
                logger.write(row)
            count += 1
    return count


class Console:
    """A progress bar on a terminal; plain periodic lines otherwise."""

    def __init__(self, total_steps: int, stream: TextIO | None = None, quiet: bool = False):
        self.total_steps = total_steps
        self.stream = stream or sys.stdout
        self.tty = self.stream.isatty()
        self.quiet = quiet
        self._bar_open = False

    def update(self, row: dict[str, Any]) -> None:
        if self.quiet:
            return
        step, sps, wall = row["step"], row.get("sps") or 0.0, row["wall_s"]
        ret = row.get("episode_return")
        ret_text = "-" if ret is None or not math.isfinite(ret) else f"{ret:.1f}"
        eta = (self.total_steps - step) / sps if sps else float("nan")
        text = (f"step {step:>10,}/{self.total_steps:,}  return {ret_text:>8}  "
                f"sps {sps:>9,.0f}  wall {wall:6.1f}s  eta {_duration(eta)}")
        if row.get("eval_return") is not None:
            text += f"  eval {row['eval_return']:.1f}"
        if self.tty:
            done = min(1.0, step / max(self.total_steps, 1))
            bar = "#" * int(done * 24)
            self.stream.write(f"\r[{bar:<24}] {text}")
            self._bar_open = True
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def message(self, text: str, important: bool = False) -> None:
        """A line of its own; under `quiet` only the important ones (how to resume)."""
        if self.quiet and not important:
            return
        if self._bar_open:
            self.stream.write("\n")
            self._bar_open = False
        self.stream.write(text + "\n")
        self.stream.flush()


def _duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "--:--"
    minutes, secs = divmod(int(seconds), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes:02d}:{secs:02d}"
