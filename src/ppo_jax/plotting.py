"""Learning curves from run folders: read `metrics.jsonl`, group runs, draw mean and spread.

`scripts/plot.py` is the command line; the functions here are importable for notebooks.
Runs are grouped (seeds of one setting become one curve with its spread) and every group is
put on a common x grid by linear interpolation over the range all its runs cover, since
seeds log at the same steps but never at the same wall times.

matplotlib is an optional dependency (`pip install ppo-jax[plot]`); it is imported, with the
non-interactive Agg backend, only when a figure is drawn.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence
from typing import Any

import numpy as np

METRICS_FILE = "metrics.jsonl"
CONFIG_FILE = "config.json"
# Config fields that never tell two settings apart: seeds are what a group averages over,
# the rest change only logging and bookkeeping.
_NOT_A_SETTING = ("seed", "log_every", "eval_every", "eval_episodes", "checkpoint_every",
                  "keep_checkpoints", "devices")
SPREADS = ("minmax", "std", "none")

# (title, y key(s), x key, y label); a panel whose keys no run logged is left out.
PANELS: tuple[tuple[str, tuple[str, ...], str, str], ...] = (
    ("return vs env steps", ("episode_return",), "step", "episode return"),
    ("return vs wall time", ("episode_return",), "wall_s", "episode return"),
    ("deterministic evaluation", ("eval_return",), "eval_step", "eval return"),
    ("entropy", ("entropy",), "step", "entropy (nats)"),
    ("policy loss", ("policy_loss",), "step", "policy loss"),
    ("value loss", ("value_loss",), "step", "value loss"),
    ("KL (solid: approx_kl, dashed: kl_final)", ("approx_kl", "kl_final"), "step", "KL"),
    ("clip fraction", ("clip_fraction",), "step", "fraction of samples clipped"),
)
_X_LABELS = {"step": "env steps", "eval_step": "env steps of the evaluated policy",
             "wall_s": "wall time (s, compile included)"}


@dataclasses.dataclass
class Run:
    """One run folder's metrics (columns of `metrics.jsonl`, NaN where null) and config."""

    path: str
    config: dict[str, Any]
    columns: dict[str, np.ndarray]
    label: str | None = None  # given on the command line as LABEL=PATH

    def series(self, x_key: str, y_key: str) -> tuple[np.ndarray, np.ndarray]:
        """The finite (x, y) points of `y_key` against `x_key`, sorted by x."""
        if x_key not in self.columns or y_key not in self.columns:
            return np.zeros(0), np.zeros(0)
        x, y = self.columns[x_key], self.columns[y_key]
        keep = np.isfinite(x) & np.isfinite(y)
        order = np.argsort(x[keep], kind="stable")
        return x[keep][order], y[keep][order]


def read_metrics(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """The columns of a `metrics.jsonl` file as float arrays (NaN for null or missing).

    A partial last line (a run killed mid-write) is skipped.
    """
    rows = []
    with open(path, encoding="utf-8") as f:
        for line in f:
            line = line.strip()
            if not line:
                continue
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    keys = sorted({key for row in rows for key, value in row.items()
                   if value is None or isinstance(value, (int, float))})

    def number(value: Any) -> float:
        return float(value) if isinstance(value, (int, float)) else np.nan

    columns = {key: np.array([number(row.get(key)) for row in rows], np.float64)
               for key in keys}
    # Runs from before `eval_step` was logged evaluated the policy of the row's own step.
    if "eval_return" in columns and "eval_step" not in columns and "step" in columns:
        columns["eval_step"] = columns["step"]
    return columns


def find_runs(path: str | os.PathLike) -> list[str]:
    """Run folders at `path`: itself if it holds `metrics.jsonl`, else every folder below
    it that does (a sweep's parent folder), sorted."""
    path = os.fspath(path)
    if os.path.isfile(path) and os.path.basename(path) == METRICS_FILE:
        return [os.path.dirname(path) or "."]
    if os.path.isfile(os.path.join(path, METRICS_FILE)):
        return [path]
    found = [root for root, _, files in os.walk(path) if METRICS_FILE in files]
    return sorted(found)


def load_runs(specs: Sequence[str]) -> list[Run]:
    """Loads `PATH` or `LABEL=PATH` specs; a path may be a folder of run folders.

    Raises:
      FileNotFoundError: naming the spec when it holds no run.
    """
    runs = []
    for spec in specs:
        label, path = _split_spec(spec)
        folders = find_runs(path)
        if not folders:
            raise FileNotFoundError(f"{spec!r}: no {METRICS_FILE} at or below {path!r}")
        for folder in folders:
            config_path = os.path.join(folder, CONFIG_FILE)
            config = {}
            if os.path.isfile(config_path):
                with open(config_path, encoding="utf-8") as f:
                    config = json.load(f)
            runs.append(Run(folder, config, read_metrics(os.path.join(folder, METRICS_FILE)),
                            label))
    return runs


def _split_spec(spec: str) -> tuple[str | None, str]:
    label, sep, path = spec.partition("=")
    # "a=b" is a label only when the whole spec is not itself an existing path.
    if sep and label and not os.path.exists(spec):
        return label, path
    return None, spec


def group_runs(runs: Sequence[Run], group_by: Sequence[str] | None = None
               ) -> dict[str, list[Run]]:
    """Groups runs into labelled curves, in first-seen order.

    Args:
      runs: the runs.
      group_by: config fields whose values name a group (e.g. `["env"]`); `["path"]`
        makes every run its own curve. Default: the LABEL of `LABEL=PATH` specs where
        given; otherwise runs whose configs differ only in the seed (and logging fields)
        form one group, labelled by the fields that differ between groups.

    Returns:
      label -> runs.

    Raises:
      ValueError: a `group_by` field (other than "path") that no run's config has.
    """
    groups: dict[str, list[Run]] = {}
    if group_by:
        unknown = [field for field in group_by if field != "path"
                   and not any(field in run.config for run in runs)]
        if unknown:
            raise ValueError(f"--group-by: no run's config has the field(s) "
                             f"{', '.join(unknown)}; the configs have: "
                             f"{', '.join(sorted({k for r in runs for k in r.config}))}")
        for run in runs:
            values = [os.path.basename(run.path.rstrip("/")) if field == "path"
                      else _text(run.config.get(field)) for field in group_by]
            label = (values[0] if len(values) == 1 else
                     ", ".join(f"{f}={v}" for f, v in zip(group_by, values, strict=True)))
            groups.setdefault(label, []).append(run)
        return groups
    settings = [_setting(run) for run in runs]
    varying = sorted({key for s in settings for key in s
                      if len({_text(t.get(key)) for t in settings}) > 1})
    for run, setting in zip(runs, settings, strict=True):
        if run.label is not None:
            label = run.label
        elif varying:
            label = ", ".join(f"{key}={_text(setting.get(key))}" for key in varying)
        else:
            label = _text(run.config.get("env", os.path.basename(run.path.rstrip("/"))))
        groups.setdefault(label, []).append(run)
    return groups


def _setting(run: Run) -> dict[str, Any]:
    return {k: v for k, v in run.config.items() if k not in _NOT_A_SETTING}


def _text(value: Any) -> str:
    if isinstance(value, (list, tuple)):
        return "x".join(str(v) for v in value)
    return str(value)


def aggregate(runs: Sequence[Run], x_key: str, y_key: str, points: int = 200
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """Mean, std, min and max of `y_key` over runs, on a common grid of `x_key`.

    The grid is the x values themselves when every run logged the same ones (seeds of one
    config), otherwise `points` evenly spaced values over the range every run covers.

    Returns:
      `(x, mean, std, low, high)`, or None when no run has a point or the runs' ranges do
      not overlap.
    """
    series = [run.series(x_key, y_key) for run in runs]
    series = [(x, y) for x, y in series if len(x)]
    if not series:
        return None
    same_grid = all(len(x) == len(series[0][0]) and np.array_equal(x, series[0][0])
                    for x, _ in series)
    if same_grid:
        grid = series[0][0]
        values = np.stack([y for _, y in series])
    else:
        start = max(x[0] for x, _ in series)
        stop = min(x[-1] for x, _ in series)
        if stop < start:  # runs that never overlap have no mean
            return None
        grid = np.linspace(start, stop, points) if stop > start else np.array([start])
        values = np.stack([np.interp(grid, x, y) for x, y in series])
    return (grid, values.mean(0), values.std(0), values.min(0), values.max(0))


def smooth(y: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average over `window` points (the first points average fewer)."""
    if window <= 1 or len(y) < 2:
        return y
    cumulative = np.cumsum(np.insert(y, 0, 0.0))
    counts = np.minimum(np.arange(1, len(y) + 1), window)
    return (cumulative[1:] - cumulative[np.maximum(np.arange(1, len(y) + 1) - window, 0)]
            ) / counts


def image_formats() -> set[str]:
    """The file extensions matplotlib's Agg canvas writes (png, pdf, svg, ...)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    return set(FigureCanvasAgg.get_supported_filetypes())


def plot_runs(groups: dict[str, list[Run]], out: str | os.PathLike, *,
              spread: str = "minmax", smoothing: int = 1, width: int = 1600,
              height: int = 800, dpi: int = 100, title: str | None = None) -> list[str]:
    """Draws every panel of `PANELS` that some run logged and writes a PNG.

    Args:
      groups: label -> runs (see `group_runs`); one colour per group.
      out: the PNG path (its folder is created).
      spread: band around each group's mean: "minmax" (min to max over runs), "std"
        (one standard deviation) or "none".
      smoothing: trailing moving-average window in logged points, applied per run curve
        after aggregation.
      width, height, dpi: the image size is exactly `width` x `height` pixels.
      title: figure title; default the run count.

    Returns:
      The titles of the panels drawn.
    """
    if spread not in SPREADS:
        raise ValueError(f"spread: got {spread!r}; choose one of: {', '.join(SPREADS)}")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    all_runs = [run for runs in groups.values() for run in runs]
    panels = [p for p in PANELS
              if any(len(run.series(p[2], key)[0]) for run in all_runs for key in p[1])]
    columns = 4 if len(panels) > 4 else max(len(panels), 1)
    rows = max(1, -(-len(panels) // columns))
    fig, axes = plt.subplots(rows, columns, figsize=(width / dpi, height / dpi), dpi=dpi,
                             squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, (panel_title, keys, x_key, y_label) in zip(axes.flat, panels, strict=False):
        for index, (label, runs) in enumerate(groups.items()):
            colour = colours[index % len(colours)]
            for key_index, key in enumerate(keys):
                if x_key == "wall_s" and len(runs) > 1:
                    # Seeds never share wall times: show each run, then the mean where
                    # they overlap.
                    for run in runs:
                        ax.plot(*run.series(x_key, key), color=colour, linewidth=0.7,
                                alpha=0.4)
                stats = aggregate(runs, x_key, key)
                if stats is None:
                    continue
                x, mean, std, low, high = stats
                mean, std = smooth(mean, smoothing), smooth(std, smoothing)
                low, high = smooth(low, smoothing), smooth(high, smoothing)
                curve_label = (f"{label} (n={len(runs)})" if key_index == 0 else None)
                ax.plot(x, mean, color=colour, linestyle="-" if key_index == 0 else "--",
                        linewidth=1.5, label=curve_label)
                if spread != "none" and len(runs) > 1:
                    band = (low, high) if spread == "minmax" else (mean - std, mean + std)
                    ax.fill_between(x, *band, color=colour, alpha=0.2, linewidth=0)
        ax.set_title(panel_title, fontsize=9)
        ax.set_xlabel(_X_LABELS[x_key], fontsize=8)
        ax.set_ylabel(y_label, fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(panels):]:
        ax.axis("off")
    if panels:
        handles, labels = axes.flat[0].get_legend_handles_labels()
        if handles:
            axes.flat[0].legend(handles, labels, fontsize=7, loc="best")
    band_text = {"minmax": "band: min-max over runs", "std": "band: +-1 std over runs",
                 "none": ""}[spread]
    fig.suptitle(title or f"{len(all_runs)} run(s) in {len(groups)} group(s); mean line"
                 + (f", {band_text}" if band_text else ""), fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    out = os.fspath(out)
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return [p[0] for p in panels]
