"""Where the device's time goes in one training iteration: a kernel-level profile.

    python scripts/profile_step.py --preset brax_ant --set backend=mjx --out out/profile
    python scripts/profile_step.py --preset pendulum --iterations 2 --out /tmp/profile

Compiles the fused update step (`make_update_step`, as training runs it), warms it up, and
records `--iterations` calls under `jax.profiler`. From the trace's device events (GPU
kernels; on a CPU, XLA's thunks) it reports per iteration:

- the wall time of a call, the time some kernel ran (the union of the kernels'
  intervals: `busy`), and the device's idle time between kernels (`idle` = span - busy),
  with the idle gaps binned by length: many short gaps between short kernels mean the
  device waits on launches, long ones that it waits on the host (a loop's condition);
- the kernels' count and time by named scope of the library's code (`acting`: `policy`,
  `env_step` with its `physics` (the env's own step), `learning`: `gae_inputs`, `sgd`
  with `loss_grad` and `optimizer`), each kernel attributed by the op name XLA recorded
  for its HLO instruction (the optimized HLO's `metadata`), the innermost scope winning;
- the kernels by kind (matrix products, fusions, copies) and the heaviest kernels.

`--program` picks what is profiled, one call of it an "iteration" of `unroll_length * num_envs`
steps: `step` (default) the fused update step; `acting` the acting half alone
(`train.collect_fn`: policy, our wrappers, resets, reward scaling around the physics);
`raw` the raw env's vmapped step with random actions, no wrappers and no learning, as
`benchmark.py` times its raw rate, its steps under the `physics` scope. Profiles of `acting`
and `raw` side by side show what the acting half adds to the physics, kernel by kernel.

Writes `profile.json` (the summary) and keeps the raw trace under `--out`/trace for
TensorBoard's profile plugin or Perfetto. `--xla-flags=FLAGS` runs the same with other
`XLA_FLAGS` (e.g. `--xla-flags=--xla_gpu_enable_command_buffer=` to launch every kernel
alone, which also shows each kernel's HLO instruction where CUDA graphs hide it); written
with '=', since a value that starts with '--' would be taken for an option.
"""

from __future__ import annotations

import argparse
import bisect
import glob
import os
import re
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

sys.path.insert(0, __file__.rsplit("/", 1)[0])  # scripts/, for benchmark.py's helpers

import benchmark  # noqa: E402

from ppo_jax.logging import output_folder, write_json  # noqa: E402

# Innermost first: a kernel belongs to the first of these its op name contains.
SCOPES = ("physics", "policy", "env_step", "acting", "loss_grad", "optimizer", "sgd",
          "gae_inputs", "learning")
GAP_BINS_US = (2.0, 10.0, 50.0, 1000.0)  # idle gaps up to each bound, and longer
_DERIVED_LINES = ("XLA Modules", "XLA Ops", "Steps", "Launch Stats", "Source code",
                  "TensorFlow Ops", "TensorFlow Name Scope", "Framework Ops")
_INSTRUCTION = re.compile(r'^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=.*?metadata=\{[^}]*?op_name="([^"]*)"')


def _kernel_spelling(name: str) -> str:
    """An HLO instruction's name as its GPU kernel is named ('.' and '-' as '_')."""
    return re.sub(r"[.\-]", "_", name)


def op_names(hlo_text: str) -> dict[str, str]:
    """HLO instruction name -> the op name of its metadata, from optimized HLO text; each
    name also under its kernel spelling ('.' and '-' as '_')."""
    names: dict[str, str] = {}
    for line in hlo_text.splitlines():
        match = _INSTRUCTION.match(line)
        if match:
            names[match.group(1)] = match.group(2)
            names.setdefault(_kernel_spelling(match.group(1)), match.group(2))
    return names


def scope_of(op_name: str | None) -> str:
    if not op_name:
        return "unattributed"
    parts = set(re.split(r"[/()]", op_name))
    return next((scope for scope in SCOPES if scope in parts), "other")


def kind_of(name: str) -> str:
    low = name.lower()
    if any(k in low for k in ("gemm", "cublas", "cutlass", "xmma", "matmul", "dot")):
        return "matrix product"
    if "memcpy" in low or "copy" in low or "memset" in low:
        return "copy/memset"
    if any(k in low for k in ("reduce", "scatter", "sort", "gather")):
        return "reduce/scatter/gather"
    if "fusion" in low:
        return "fusion"
    return "other"


def device_events(xspace_path: str) -> tuple[list[dict[str, Any]], str]:
    """The kernel events of the trace, [{name, hlo_op, start, end}] in ns, and their source
    ('gpu' kernels, or 'cpu' thunks where the trace has no device plane)."""
    from jax.profiler import ProfileData

    data = ProfileData.from_file(xspace_path)
    events: list[dict[str, Any]] = []
    source = "cpu"
    gpu_planes = [p for p in data.planes if p.name.startswith("/device:GPU")]
    if gpu_planes:
        source = "gpu"
        lines = [line for plane in gpu_planes for line in plane.lines]
        streams = [line for line in lines if line.name.startswith("Stream")]
        # Derived lines (XLA Ops, XLA Modules, Steps, ...) repeat the kernels' times.
        for line in streams or [line for line in lines if line.name not in _DERIVED_LINES]:
            for ev in line.events:
                stats = dict(ev.stats)
                events.append({"name": ev.name, "hlo_op": stats.get("hlo_op"),
                               "start": ev.start_ns, "end": ev.start_ns + ev.duration_ns})
    else:
        for plane in data.planes:
            if not plane.name.startswith("/host:CPU"):
                continue
            for line in plane.lines:
                for ev in line.events:
                    stats = dict(ev.stats)
                    if "hlo_op" in stats:
                        events.append({"name": ev.name, "hlo_op": stats["hlo_op"],
                                       "start": ev.start_ns,
                                       "end": ev.start_ns + ev.duration_ns})
    events.sort(key=lambda e: e["start"])
    return events, source


def busy_and_gaps(events: list[dict[str, Any]]) -> tuple[float, list[float]]:
    """(ns some event ran, the idle gaps between them in ns)."""
    busy, gaps = 0.0, []
    cur_start = cur_end = None
    for ev in events:
        if cur_end is None:
            cur_start, cur_end = ev["start"], ev["end"]
        elif ev["start"] > cur_end:
            busy += cur_end - cur_start
            gaps.append(ev["start"] - cur_end)
            cur_start, cur_end = ev["start"], ev["end"]
        else:
            cur_end = max(cur_end, ev["end"])
    if cur_end is not None:
        busy += cur_end - cur_start
    return busy, gaps


def summarize(events: list[dict[str, Any]], names: dict[str, str], iterations: int,
              wall_s: list[float], source: str, top: int = 25) -> dict[str, Any]:
    per = 1.0 / iterations
    busy, gaps = busy_and_gaps(events)
    span = (events[-1]["end"] - events[0]["start"]) if events else 0.0
    bounds = [b * 1e3 for b in GAP_BINS_US]
    binned = [[0, 0.0] for _ in range(len(bounds) + 1)]
    for gap in gaps:
        slot = binned[bisect.bisect_left(bounds, gap)]
        slot[0] += 1
        slot[1] += gap
    labels = [f"<= {b:g} us" for b in GAP_BINS_US] + [f"> {GAP_BINS_US[-1]:g} us"]

    by_scope: dict[str, list[float]] = defaultdict(lambda: [0, 0.0])
    by_kind: dict[str, list[float]] = defaultdict(lambda: [0, 0.0])
    by_kernel: dict[str, list[Any]] = {}
    for ev in events:
        op = (names.get(ev["hlo_op"] or "") or names.get(ev["name"])
              or names.get(_kernel_spelling(ev["name"])))
        scope = scope_of(op)
        duration = ev["end"] - ev["start"]
        for table, key in ((by_scope, scope), (by_kind, kind_of(ev["name"]))):
            table[key][0] += 1
            table[key][1] += duration
        row = by_kernel.setdefault(ev["name"], [0, 0.0, scope, op])
        row[0] += 1
        row[1] += duration

    def table(rows: dict[str, list[Any]]) -> dict[str, dict[str, float]]:
        return {key: {"kernels": round(v[0] * per, 1), "ms": round(v[1] * per / 1e6, 3)}
                for key, v in sorted(rows.items(), key=lambda kv: -kv[1][1])}

    heaviest = sorted(by_kernel.items(), key=lambda kv: -kv[1][1])[:top]
    return {
        "source": source,
        "iterations": iterations,
        "wall_ms": [round(w * 1e3, 3) for w in wall_s],
        "kernels": round(len(events) * per, 1),
        "span_ms": round(span * per / 1e6, 3),
        "busy_ms": round(busy * per / 1e6, 3),
        "idle_ms": round((span - busy) * per / 1e6, 3),
        "kernel_sum_ms": round(sum(e["end"] - e["start"] for e in events) * per / 1e6, 3),
        "idle_gaps": {label: {"gaps": round(n * per, 1), "ms": round(t * per / 1e6, 3)}
                      for label, (n, t) in zip(labels, binned, strict=True)},
        "by_scope": table(by_scope),
        "by_kind": table(by_kind),
        "heaviest": [{"kernel": name[:120], "calls": round(v[0] * per, 1),
                      "ms": round(v[1] * per / 1e6, 3),
                      "mean_us": round(v[1] / max(v[0], 1) / 1e3, 2), "scope": v[2],
                      "op_name": (v[3] or "")[-160:]} for name, v in heaviest],
    }


PROGRAMS = ("step", "acting", "raw")


def program(config: Any, which: str) -> tuple[Any, Any]:
    """`(function, first input)` for `--program which`: a jitted function of one argument
    that it donates and whose result's first item is the next call's argument, compiled
    with the run's XLA options (`train.compiler_options`: its command-buffer schedule and
    LLVM passes), as the update step is."""
    import functools

    import jax

    import ppo_jax
    from ppo_jax import environments, train
    from ppo_jax.networks import make_networks

    if which == "raw":
        env = environments.make_base_env_from_config(config)
        keys = jax.random.split(jax.random.PRNGKey(1), config.num_envs)
        carry = (jax.jit(jax.vmap(env.reset))(keys), jax.random.PRNGKey(2))

        def raw(carry):
            state, key = carry
            key, steps_key = jax.random.split(key)
            with jax.named_scope("physics"):
                state = environments.random_rollout(env, state, steps_key,
                                                    config.unroll_length)[0]
            return ((state, key),)

        return (jax.jit(raw, donate_argnums=0, compiler_options=train.compiler_options(config)),
                carry)
    state = train.init(config, jax.random.PRNGKey(0))
    if which == "step":
        return ppo_jax.make_update_step(config, donate=True), state
    env = environments.make_env_from_config(config)
    collect = functools.partial(train.collect_fn, config=config, env=env,
                                networks=make_networks(config, env.action_size))

    def acting(state):
        with jax.named_scope("acting"):
            return collect(state)

    return jax.jit(acting, donate_argnums=0,
                   compiler_options=train.compiler_options(config)), state


def newest_trace(trace_dir: Path) -> str:
    """The newest `*.xplane.pb` the profiler wrote under `trace_dir`.

    Raises:
      RuntimeError: where it wrote none.
    """
    paths = sorted(glob.glob(str(trace_dir / "**" / "*.xplane.pb"), recursive=True),
                   key=os.path.getmtime)
    if not paths:
        raise RuntimeError(f"the profiler wrote no trace under {trace_dir}")
    return paths[-1]


def profile(config: Any, iterations: int, out: Path, which: str = "step") -> dict[str, Any]:
    import jax

    function, carry = program(config, which)
    carry = jax.block_until_ready(carry)
    t = time.perf_counter()
    compiled = function.lower(carry).compile()
    compile_s = time.perf_counter() - t
    names = op_names(compiled.as_text())
    for _ in range(2):  # warm: the first calls may allocate and autotune
        result = compiled(carry)
        carry = result[0]
    jax.block_until_ready(result)
    trace_dir = out / "trace"
    wall = []
    jax.profiler.start_trace(str(trace_dir))
    try:
        for i in range(iterations):
            t = time.perf_counter()
            with jax.profiler.TraceAnnotation(f"iteration {i}"):
                result = compiled(carry)
                jax.block_until_ready(result)
            carry = result[0]
            wall.append(time.perf_counter() - t)
    finally:
        jax.profiler.stop_trace()
    trace = newest_trace(trace_dir)
    events, source = device_events(trace)
    if not events:
        raise RuntimeError(f"the trace {trace} holds no kernel events (on a GPU: is "
                           "CUPTI, the profiler's CUDA library, installed?)")
    summary = summarize(events, names, iterations, wall, source)
    summary.update(program=which, compile_s=round(compile_s, 2),
                   steps_per_iteration=config.batch_size,
                   trace=str(Path(trace).relative_to(out)))
    return summary


def print_summary(s: dict[str, Any]) -> None:
    print(f"{s['device']} ({s['source']} events), {s['program']}: {s['iterations']} calls of "
          f"{s['steps_per_iteration']} steps; wall ms {s['wall_ms']}")
    print(f"per iteration: {s['kernels']:.0f} kernels, span {s['span_ms']:.1f} ms, busy "
          f"{s['busy_ms']:.1f} ms, idle {s['idle_ms']:.1f} ms (kernel time summed "
          f"{s['kernel_sum_ms']:.1f} ms)")
    print("idle gaps: " + ", ".join(f"{k}: {v['gaps']:.0f} gaps {v['ms']:.1f} ms"
                                   for k, v in s["idle_gaps"].items()))
    for title in ("by_scope", "by_kind"):
        print(title.replace("_", " ") + ": " + ", ".join(
            f"{k} {v['ms']:.1f} ms ({v['kernels']:.0f})" for k, v in s[title].items()))
    print("heaviest kernels (ms per iteration, calls, mean us, scope):")
    for row in s["heaviest"]:
        print(f"  {row['ms']:8.2f} {row['calls']:7.0f} {row['mean_us']:9.2f}  "
              f"{row['scope']:<12} {row['kernel'][:70]}")


def add_program_flags(parser: argparse.ArgumentParser, verb: str) -> None:
    """`--program` (one of `PROGRAMS`) and `--xla-flags`, for a tool that `verb`s a program."""
    parser.add_argument("--program", choices=PROGRAMS, default="step",
                        help=f"what to {verb}: the fused update step (default), the acting "
                        "half alone, or the raw env step")
    parser.add_argument("--xla-flags", metavar="FLAGS",
                        help="XLA_FLAGS for this run (replaces the environment's); give it "
                        "as --xla-flags=FLAGS, since FLAGS start with '--'")


def program_config(args: argparse.Namespace) -> tuple[Any, dict[str, Any]]:
    """`benchmark.preset_config(args)`, with `--xla-flags` put into the environment first
    (before JAX starts its backend, which reads them once).

    Raises:
      ValueError, TypeError: naming the bad `--set` item, field value or env.
    """
    if args.xla_flags is not None:
        os.environ["XLA_FLAGS"] = args.xla_flags
    return benchmark.preset_config(args)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    benchmark.add_preset_flags(parser)
    parser.add_argument("--iterations", type=int, default=3, help="traced iterations")
    add_program_flags(parser, "profile")
    parser.add_argument("--out", type=output_folder, default="out/profile",
                        help="folder for profile.json and the trace")
    args = parser.parse_args(argv)
    if args.iterations < 1:
        print(f"profile_step.py: --iterations must be at least 1, got {args.iterations}",
              file=sys.stderr)
        return 2
    try:
        config, changes = program_config(args)
    except (ValueError, TypeError) as error:
        print(f"profile_step.py: {error}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    try:
        summary = profile(config, args.iterations, args.out, args.program)
    except RuntimeError as error:
        print(f"profile_step.py: {error}", file=sys.stderr)
        return 1
    summary.update(preset=args.preset, changes=changes,
                   xla_flags=os.environ.get("XLA_FLAGS", ""),
                   **benchmark.device_facts())
    write_json(args.out / "profile.json", summary)  # atomic, as every tool's report
    print_summary(summary)
    print(f"wrote {args.out / 'profile.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
