"""Where the start of a training run goes: imports, env, init, tracing, compile.

    python scripts/bench_startup.py --preset brax_ant --set backend=mjx
    python scripts/bench_startup.py --preset pendulum --set num_envs=2 --out /tmp/s.json

Four fresh processes, one after another, so that no part finds another's caches warm:

- `timeline`: the steps of a run's start one at a time (the CLI overlaps init with the
  compile; here each is timed alone), seconds at the end of each from the start of the
  child's work (after the interpreter's own start, before `import jax`):
  `import jax`, the backend's start, `import ppo_jax`, the env, `make_update_step`, the
  state's shapes (`eval_shape` of init), lowering the update step, init, compiling it, and
  its first call.
- `fused`, `collect`, `learn`: the lowering and compile seconds of the whole update step, of
  its acting half (`train.collect_fn`) and of its learning half (`train.learn_fn`), each
  compiled alone. Where `fused` takes longer than `collect` and `learn` together, fusing
  them costs compile time; where not, the first compile of a process pays the extra.
- `overlapped`, `overlapped_step_first` (only when asked): the start as a training run makes
  it (`runner.init_while_compiling`: init traced, lowered and compiled while the step
  lowers and compiles in a thread), with `lower_step_first` off and on: seconds from the
  start at the end of each piece (`init_traced`, `step_lowering_began`, `init_lowered`,
  `step_lowered` where the step's compile began, `init_compiled`, `init`, `compile`,
  `first_call`), in the order they ended. For whether lowering the step first brings the
  first iteration sooner on the host at hand.
- `halves` (only when asked: `--parts halves`): `collect` and `learn` lowered one after the
  other, then compiled at the same time in two threads; `compile_s` is the wall time until
  both are done, `compile_each_s` each one's. Where `compile_s` is well under `fused`'s,
  compiling the two halves side by side for the first iteration would shorten the start;
  where it is about `collect` + `learn`, XLA's compile already keeps the host's cores busy.

Writes the four records, the config's changes, the device, the host CPU cores it may use
(`host_cpus`) and the versions to `--out` (default `benchmarks/startup_<platform>.json`) and
prints a summary.
"""

from __future__ import annotations

import argparse
import datetime
import json
import subprocess
import sys
import time

sys.path.insert(0, __file__.rsplit("/", 1)[0])  # scripts/, for benchmark.py's helpers

import benchmark  # noqa: E402

PARTS = ("timeline", "fused", "collect", "learn", "halves", "overlapped",
         "overlapped_step_first")
DEFAULT_PARTS = PARTS[:4]
_MARK = "RESULT "


def _output_file(text: str):
    """`ppo_jax.logging.output_file`, imported only where `--out` is given: the parent's
    flag. A child imports nothing of jax or ppo_jax before its first stamp."""
    from ppo_jax.logging import output_file

    return output_file(text)


def child(part: str, preset: str, changes: dict) -> dict:
    """Runs one part in this (fresh) process and returns its record."""
    start = time.perf_counter()
    wall_start = time.time()  # the clock of the runner's marks
    stamps: dict[str, float] = {}

    def stamp(name: str) -> None:
        stamps[name] = round(time.perf_counter() - start, 3)

    import functools

    import jax
    stamp("import_jax")
    device = jax.devices()[0]
    stamp("backend")
    import ppo_jax
    from ppo_jax import environments, train
    from ppo_jax.config import make_config
    from ppo_jax.networks import make_networks
    stamp("import_ppo_jax")
    config = make_config(preset, **changes)
    env = environments.make_env_from_config(config)
    networks = make_networks(config, env.action_size)
    stamp("env")
    key = jax.random.PRNGKey(0)
    record: dict = {"part": part, "device": device.device_kind, "platform": device.platform}
    if part == "timeline":
        step = ppo_jax.make_update_step(config)
        stamp("make_update_step")
        shapes = jax.eval_shape(functools.partial(train.init, config), key)
        stamp("eval_shape_init")
        lowered = step.lower(shapes)
        stamp("lower")
        state = jax.block_until_ready(train.init(config, key))
        stamp("init")
        compiled = lowered.compile()
        stamp("compile")
        jax.block_until_ready(compiled(state))
        stamp("first_call")
        return {**record, "seconds_from_start": stamps}
    if part.startswith("overlapped"):
        from ppo_jax.runner import init_while_compiling

        config = config.replace(lower_step_first=part == "overlapped_step_first")
        step = ppo_jax.make_update_step(config)  # as the runner builds it
        stamp("make_update_step")
        marks: dict[str, float] = {}
        state, compiling = init_while_compiling(config, key, step, marks)
        jax.block_until_ready(state)
        stamp("init")
        compiled, _ = compiling.result()
        stamp("compile")
        jax.block_until_ready(compiled(state))
        stamp("first_call")
        marks["step_lowered"] = compiling.began_at
        stamps.update({name: round(at - wall_start, 3) for name, at in marks.items()})
        return {**record, "seconds_from_start": dict(sorted(stamps.items(),
                                                            key=lambda kv: kv[1]))}
    state = jax.block_until_ready(train.init(config, key))
    collect = functools.partial(train.collect_fn, config=config, env=env, networks=networks)
    programs = {  # each part's jitted program(s) and arguments, made before the timing
        "fused": lambda: (ppo_jax.make_update_step(config), (state,)),
        "collect": lambda: (jax.jit(collect), (state,)),
        "learn": lambda: (jax.jit(functools.partial(train.learn_fn, config=config,
                                                    networks=networks)),
                          jax.eval_shape(collect, state)),
    }
    made = [programs[name]() for name in (("collect", "learn") if part == "halves" else (part,))]
    t = time.perf_counter()
    lowered = [jitted.lower(*args) for jitted, args in made]
    lower_s = time.perf_counter() - t
    t = time.perf_counter()
    if part != "halves":
        lowered[0].compile()
        return {**record, "lower_s": round(lower_s, 3),
                "compile_s": round(time.perf_counter() - t, 3)}
    from ppo_jax.runner import BackgroundCompile

    compiles = [BackgroundCompile(lambda x=x: x) for x in lowered]  # side by side
    each = [c.result()[1] for c in compiles]
    return {**record, "lower_s": round(lower_s, 3), "compile_s": round(time.perf_counter() - t, 3),
            "compile_each_s": [round(x, 3) for x in each]}


def run_part(part: str, args: argparse.Namespace) -> dict:
    cmd = [sys.executable, __file__, "--child", part, "--preset", args.preset,
           "--child-changes", json.dumps(args.changes)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=args.timeout)
    for line in proc.stdout.splitlines():
        if line.startswith(_MARK):
            return json.loads(line[len(_MARK):])
    tail = (proc.stderr.strip().splitlines() or ["no output"])[-1]
    return {"part": part, "error": f"exit {proc.returncode}: {tail}"}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="brax_ant")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="change a field of the preset (repeatable)")
    parser.add_argument("--parts", default=",".join(DEFAULT_PARTS),
                        help=f"comma-separated, of {', '.join(PARTS)} (default: "
                             f"{','.join(DEFAULT_PARTS)})")
    parser.add_argument("--timeout", type=float, default=600.0, help="seconds per part")
    parser.add_argument("--out", type=_output_file, help="JSON file; default "
                        "benchmarks/startup_<platform>.json")
    parser.add_argument("--child", choices=PARTS, help=argparse.SUPPRESS)
    parser.add_argument("--child-changes", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:  # validated by the parent; nothing imported before the first stamp
        record = child(args.child, args.preset, json.loads(args.child_changes or "{}"))
        print(_MARK + json.dumps(record), flush=True)
        return 0
    try:
        args.changes = benchmark.parse_changes(args.set)
        from ppo_jax.config import make_config
        make_config(args.preset, **args.changes)
    except (ValueError, TypeError) as error:
        print(f"bench_startup.py: {error}", file=sys.stderr)
        return 2
    parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    unknown = sorted(set(parts) - set(PARTS))
    if unknown or not parts:
        print(f"bench_startup.py: --parts: unknown {', '.join(unknown) or 'empty list'}; "
              f"choose from {', '.join(PARTS)}", file=sys.stderr)
        return 2
    records = [run_part(part, args) for part in parts]
    platform_name = next((r["platform"] for r in records if "platform" in r), "unknown")
    out = args.out or benchmark.ROOT / "benchmarks" / f"startup_{platform_name}.json"
    result = {"preset": args.preset, "changes": args.changes, "parts": records,
              "versions": benchmark._versions(),  # noqa: SLF001
              "host_cpus": benchmark.usable_cpus(),
              "date": datetime.datetime.now(datetime.timezone.utc).strftime(
                  "%Y-%m-%d %H:%M UTC")}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1) + "\n")
    for r in records:
        if "error" in r:
            print(f"{r['part']:>9}: {r['error']}")
        elif "seconds_from_start" in r:
            print(f"{r['part']:>9}: " + ", ".join(
                f"{k} {v:.1f}" for k, v in r["seconds_from_start"].items()) + f" ({r['device']})")
        else:
            each = (" (each " + ", ".join(f"{x:.1f}" for x in r["compile_each_s"]) + " s)"
                    if "compile_each_s" in r else "")
            print(f"{r['part']:>9}: lower {r['lower_s']:.1f} s, compile {r['compile_s']:.1f} s"
                  + each)
    print(f"wrote {out}")
    return 1 if any("error" in r for r in records) else 0


if __name__ == "__main__":
    sys.exit(main())
