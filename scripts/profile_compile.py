"""Where the compile of the update step goes: XLA's own compile phases, timed by the profiler.

    python scripts/profile_compile.py --preset brax_ant --set backend=generalized --out out/cp
    python scripts/profile_compile.py --preset pendulum --program raw --out /tmp/cp

Builds the program `--program` names as `profile_step.py` does (`step`: the fused update
step; `acting`: the acting half; `raw`: the raw env step), lowers it, and records its
compile under `jax.profiler`. XLA marks the phases of a compile on the host threads that
run them (on a GPU e.g. the HLO passes, LLVM's code generation, ptxas and the autotuner;
on a CPU the thunk emitter and the fusion compilers), so the trace says where the compile's
wall time goes. The report (`compile_profile.json` under `--out`):

- `lower_s`, `compile_s`: the lowering's and the compile's wall time;
- `threads`: per thread pool (a trace line, its numeric suffix dropped), how many threads
  ran compile work, their busy time (the union of each thread's events, summed over the
  threads) and the wall span from their first event to their last, so `busy_ms / span_ms`
  says how many of the pool's threads worked at once;
- `phases`: per event name, its count and total and self time (its own time less that of
  the events nested in it on the same thread), heaviest self time first, and when its first
  event began and its last ended (`first_ms`, `last_ms`, from the trace's first host event,
  the compile call's own frame): self times add up to the threads' busy time, so they say
  where the work is, whatever the nesting, and the two marks which phases overlap.

Python's own frames (the profiler's `python` line) are left out: they nest around the
compile call and would count its whole time once more. The trace is removed unless
`--keep-trace`. `--xla-flags=FLAGS` runs with other `XLA_FLAGS` (e.g. a variant of XLA's
compile parallelism), written with '=' since FLAGS start with '--'.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

sys.path.insert(0, __file__.rsplit("/", 1)[0])  # scripts/, for the helpers below

import benchmark  # noqa: E402
import profile_step  # noqa: E402

from ppo_jax.logging import output_folder, write_json  # noqa: E402

_THREAD_ID = re.compile(r"[/#:_-]+-?\d+$")  # 'tf_xla-cpu-codegen/-5429732578595025616'
_SKIPPED_LINES = ("python",)  # the Python tracer's frames, which nest around everything


def pool_of(line_name: str) -> str:
    """A trace line's thread pool: its name with the thread's numeric suffix dropped."""
    return _THREAD_ID.sub("", line_name) or line_name


def self_times(events: list[tuple[str, int, int]]) -> list[tuple[str, int, int, int]]:
    """`[(name, start, duration, self)]` of one thread's `(name, start, duration)` events
    (ns), in order of start: self is the duration less the durations of the events directly
    nested in it. Events that overlap without nesting (they should not on one thread) are
    cut at their parent's end."""
    ordered = sorted(events, key=lambda e: (e[1], -e[2]))
    out: list[list[Any]] = []
    stack: list[tuple[int, int]] = []  # (index into out, end)
    for name, start, duration in ordered:
        while stack and stack[-1][1] <= start:
            stack.pop()
        end = start + duration
        if stack:
            parent, parent_end = stack[-1]
            end = min(end, parent_end)
            out[parent][3] -= end - start
        out.append([name, start, duration, end - start])
        stack.append((len(out) - 1, end))
    return [(name, start, duration, max(own, 0)) for name, start, duration, own in out]


def busy_ns(events: list[tuple[str, int, int]]) -> int:
    """The union of the events' intervals on one thread, in ns."""
    busy, reach = 0, None
    for _, start, duration in sorted(events, key=lambda e: e[1]):
        end = start + duration
        if reach is None or start >= reach:
            busy += duration
            reach = end
        elif end > reach:
            busy += end - reach
            reach = end
    return busy


def summarize(lines: list[tuple[str, list[tuple[str, int, int]]]], top: int) -> dict[str, Any]:
    """The report's `threads` and `phases` from the trace's host lines, each
    `(line name, [(event name, start ns, duration ns)])`."""
    pools: dict[str, dict[str, Any]] = defaultdict(
        lambda: {"threads": 0, "events": 0, "busy_ms": 0.0, "first": None, "last": None})
    # count, total ms, self ms, first start, last end (ns)
    phases: dict[str, list[Any]] = defaultdict(lambda: [0, 0.0, 0.0, None, None])
    starts = [e[1] for _, events in lines for e in events]
    origin = min(starts) if starts else 0
    for line_name, events in lines:
        if not events or line_name in _SKIPPED_LINES:
            continue
        pool = pools[pool_of(line_name)]
        pool["threads"] += 1
        pool["events"] += len(events)
        pool["busy_ms"] += busy_ns(events) / 1e6
        first = min(e[1] for e in events)
        last = max(e[1] + e[2] for e in events)
        pool["first"] = first if pool["first"] is None else min(pool["first"], first)
        pool["last"] = last if pool["last"] is None else max(pool["last"], last)
        for name, start, duration, own in self_times(events):
            phase = phases[name]
            phase[0] += 1
            phase[1] += duration / 1e6
            phase[2] += own / 1e6
            phase[3] = start if phase[3] is None else min(phase[3], start)
            phase[4] = start + duration if phase[4] is None else max(phase[4], start + duration)
    threads = {name: {"threads": p["threads"], "events": p["events"],
                      "busy_ms": round(p["busy_ms"], 1),
                      "span_ms": round((p["last"] - p["first"]) / 1e6, 1)}
               for name, p in sorted(pools.items(), key=lambda kv: -kv[1]["busy_ms"])}
    heaviest = sorted(phases.items(), key=lambda kv: -kv[1][2])[:top]
    return {"threads": threads,
            "phases": [{"name": name, "count": int(count), "total_ms": round(total, 1),
                        "self_ms": round(own, 1), "first_ms": round((first - origin) / 1e6, 1),
                        "last_ms": round((last - origin) / 1e6, 1)}
                       for name, (count, total, own, first, last) in heaviest],
            "self_ms_all_phases": round(sum(v[2] for v in phases.values()), 1)}


def host_lines(xspace_path: str) -> list[tuple[str, list[tuple[str, int, int]]]]:
    """The host planes' lines of a trace: `(line name, [(event, start ns, duration ns)])`."""
    from jax.profiler import ProfileData

    data = ProfileData.from_file(xspace_path)
    return [(line.name, [(ev.name, ev.start_ns, ev.duration_ns) for ev in line.events])
            for plane in data.planes if plane.name.startswith("/host:")
            for line in plane.lines]


def profile_compile(config: Any, out: Path, which: str, top: int) -> dict[str, Any]:
    import jax

    function, carry = profile_step.program(config, which)
    carry = jax.block_until_ready(carry)
    t = time.perf_counter()
    lowered = function.lower(carry)
    lower_s = time.perf_counter() - t
    trace_dir = out / "trace"
    jax.profiler.start_trace(str(trace_dir))
    try:
        t = time.perf_counter()
        lowered.compile()
        compile_s = time.perf_counter() - t
    finally:
        jax.profiler.stop_trace()
    trace = profile_step.newest_trace(trace_dir)
    summary = summarize(host_lines(trace), top)
    if not summary["phases"]:
        raise RuntimeError(f"the trace {trace} holds no compile events on the host")
    summary.update(program=which, lower_s=round(lower_s, 2), compile_s=round(compile_s, 2),
                   trace=str(Path(trace).relative_to(out)))
    return summary


def print_summary(s: dict[str, Any]) -> None:
    print(f"{s['device']}, {s['program']}: lowering {s['lower_s']:.2f} s, compile "
          f"{s['compile_s']:.2f} s")
    print("thread pools (threads, busy ms, span ms):")
    for name, p in s["threads"].items():
        print(f"  {p['threads']:4d} {p['busy_ms']:10.1f} {p['span_ms']:10.1f}  {name}")
    print("phases by self time (self ms, total ms, count, first began - last ended ms):")
    for p in s["phases"]:
        print(f"  {p['self_ms']:10.1f} {p['total_ms']:10.1f} {p['count']:7d} "
              f"{p['first_ms']:9.1f} - {p['last_ms']:9.1f}  {p['name'][:80]}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    benchmark.add_preset_flags(parser)
    profile_step.add_program_flags(parser, "compile")
    parser.add_argument("--top", type=int, default=40, help="phases to keep, heaviest first")
    parser.add_argument("--keep-trace", action="store_true",
                        help="keep the raw trace under --out/trace")
    parser.add_argument("--out", type=output_folder, default="out/compile_profile",
                        help="folder for compile_profile.json")
    args = parser.parse_args(argv)
    if args.top < 1:
        print(f"profile_compile.py: --top must be at least 1, got {args.top}", file=sys.stderr)
        return 2
    try:
        config, changes = profile_step.program_config(args)
    except (ValueError, TypeError) as error:
        print(f"profile_compile.py: {error}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    try:
        summary = profile_compile(config, args.out, args.program, args.top)
    except RuntimeError as error:
        print(f"profile_compile.py: {error}", file=sys.stderr)
        return 1
    finally:
        if not args.keep_trace:
            shutil.rmtree(args.out / "trace", ignore_errors=True)
    if not args.keep_trace:
        summary.pop("trace")
    summary.update(preset=args.preset, changes=changes,
                   xla_flags=os.environ.get("XLA_FLAGS", ""), **benchmark.device_facts())
    write_json(args.out / "compile_profile.json", summary)
    print_summary(summary)
    print(f"wrote {args.out / 'compile_profile.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
