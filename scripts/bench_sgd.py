"""The SGD phase alone, or the whole update step, timed for several variants of a preset
in one process.

    python scripts/bench_sgd.py --preset brax_ant \\
        --variants "base;value_dtype=bfloat16;value_dtype=bfloat16,policy_dtype=bfloat16"
    python scripts/bench_sgd.py --preset pendulum --set num_envs=8 --variants "base;sgd_unroll=2"
    python scripts/bench_sgd.py --preset brax_ant --set backend=mjx --phase step \\
        --variants "base;policy_dtype=bfloat16"

The SGD phase is `ppo_update` (the batch's values and GAE, then every epoch's minibatch
steps) on a batch of the preset's shape `[unroll_length, num_envs]`: what a training
iteration does after its rollout, on a synthetic batch (standard normal draws, no episode
ends; the phase has no data-dependent control flow, so its time follows the shapes only).
Without the rollout and the env's physics, a change to the learning half (the networks'
dtypes or precisions, unrolls, minibatch shapes) is timed in seconds of device time
instead of a training run's minutes: `scripts/benchmark.py --quick` times a whole
iteration, one process a variant.

`--phase step` times the whole update step instead (`make_update_step`: the rollout on the
preset's env, then the SGD phase), each variant from its own `init` state and each call
taking the state the one before returned, so the variants' whole iterations compare in one
process, on one device, interleaved in rounds: what a learning-half change does to the
fused program, without the processes and machines an A/B of `benchmark.py` runs spans.

`--variants` lists the variants, split by ';', each a comma-separated list of FIELD=VALUE
over the preset and its `--set` changes ('base': none). Each variant is compiled once; then
`--rounds` rounds time each one, the order reversed every other round, so that a drift in
the device's speed over the process shows up as a difference between rounds rather than
between variants. Variants whose train states have the same shapes share one state
(built by `init` once); the state's values do not change the phase's time.

Prints a table (ms an iteration in each round, their median, the ratio to the first
variant) and writes it, with the device and versions, to `--out` when given.
"""

from __future__ import annotations

import argparse
import re
import statistics
import sys
import time
from typing import Any

sys.path.insert(0, __file__.rsplit("/", 1)[0])  # scripts/, for benchmark.py's helpers

import benchmark  # noqa: E402

from ppo_jax.logging import output_file  # noqa: E402


def parse_variants(text: str) -> list[dict[str, Any]]:
    """`"base;F=V,G=W"` -> `[{}, {F: V, G: W}]`; a value may be a JSON list (`H=[64,64]`).

    Raises:
      ValueError: no variant, an empty one, or a bad FIELD=VALUE (named with its place).
    """
    variants = []
    for i, item in enumerate(text.split(";")):
        item = item.strip()
        if not item:
            raise ValueError(f"--variants: variant {i + 1} is empty (use 'base' for none)")
        try:
            # Split at the commas before a FIELD=, not inside a list value ([64,64]).
            fields = re.split(r",(?=\s*[A-Za-z_]\w*\s*=)", item)
            variants.append({} if item == "base" else benchmark.parse_changes(fields))
        except ValueError as error:
            raise ValueError(f"--variants: variant {i + 1} ({item!r}): {error}") from None
    return variants


def variant_configs(preset: str, base: dict[str, Any], variants: list[dict[str, Any]]
                    ) -> list[Any]:
    """Each variant's config (the preset, the base changes, then the variant's), checked and
    its env built before any program is.

    Raises:
      ValueError, TypeError: naming the variant and what is wrong with it.
    """
    from ppo_jax import environments
    from ppo_jax.config import make_config

    configs = []
    for i, changes in enumerate(variants):
        try:
            config = make_config(preset, **{**base, **changes})
            environments.make_env_from_config(config)
        except (ValueError, TypeError) as error:
            raise type(error)(f"variant {i + 1} ({label(changes)}): {error}") from None
        configs.append(config)
    return configs


def label(changes: dict[str, Any]) -> str:
    return ",".join(f"{k}={v}" for k, v in changes.items()) or "base"


PHASES = ("sgd", "step")


def prepare(configs: list[Any], phase: str = "sgd") -> list[dict[str, Any]]:
    """Each variant's compiled program (`phase` "sgd": `ppo_update` on a synthetic batch;
    "step": the whole update step), its state and arguments, and its compile seconds."""
    import jax

    import ppo_jax
    from ppo_jax import environments, train

    key = jax.random.PRNGKey(0)
    update = jax.jit(ppo_jax.ppo_update_fn, static_argnames=("config",))
    states: list[tuple[Any, Any]] = []  # (the state's shapes, the state), one per layout
    prepared = []
    for config in configs:
        leaves, treedef = jax.tree.flatten(train.init_program(config).trace(key, None).out_info)
        shapes = ([(x.shape, x.dtype) for x in leaves], treedef)
        state = next((s for layout, s in states if layout == shapes), None)
        if state is None:
            state = jax.block_until_ready(train.init(config, key))
            states.append((shapes, state))
        # The variant's own coefficients (traced values, the same shapes).
        state = state.replace(hyper=config.hyperparams())
        if phase == "step":
            args: tuple[Any, ...] = ()
            program = ppo_jax.make_update_step(config).lower(state)
        else:
            action_size = environments.make_env_from_config(config).action_size
            args = (jax.device_put(benchmark.synthetic_batch(
                config, state.env_state.obs.shape[-1], action_size)),)
            program = update.lower(state, *args, config=config)
        t = time.perf_counter()
        compiled = program.compile()
        compile_s = time.perf_counter() - t
        prepared.append({"compiled": compiled, "state": state, "args": args,
                         "compile_s": compile_s})
    return prepared


def time_rounds(prepared: list[dict[str, Any]], rounds: int, target_s: float
                ) -> list[list[float]]:
    """Seconds an iteration, `[variant][round]`: each round times every variant (its calls
    chained, each taking the state the one before returned), in order, then reversed."""
    times: list[list[float]] = [[] for _ in prepared]
    for r in range(rounds):
        order = range(len(prepared)) if r % 2 == 0 else reversed(range(len(prepared)))
        for i in order:
            p = prepared[i]

            def call(carry, p=p):
                return p["compiled"](carry[0], *p["args"])

            start = call((p["state"],))  # one untimed call: the first one's warm-up
            _, calls = benchmark._time_calls(call, start, target_s=target_s,  # noqa: SLF001
                                             min_calls=3, max_calls=50)
            times[i].append(sum(calls) / len(calls))
    return times


def print_report(report: dict[str, Any]) -> None:
    what = "the SGD phase" if report["phase"] == "sgd" else "the whole update step"
    print(f"{report['device']}: {what} of {report['preset']} "
          f"({report['steps_per_iteration']:,} steps an iteration; base changes "
          f"{label(report['base_changes'])}), {report['rounds']} rounds")
    first = report["variants"][0]["ms_median"]
    print(f"{'variant':<48} {'compile s':>9}  ms an iteration (rounds)  median  vs first")
    for v in report["variants"]:
        rounds = ", ".join(f"{ms:.1f}" for ms in v["ms_per_round"])
        print(f"{v['label']:<48} {v['compile_s']:>9.1f}  {rounds:<24}  {v['ms_median']:>6.1f}"
              f"  {v['ms_median'] / first:>7.3f}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    benchmark.add_preset_flags(parser)
    parser.add_argument("--variants", default="base",
                        help="';'-separated variants, each FIELD=VALUE,... ('base': none)")
    parser.add_argument("--phase", choices=PHASES, default="sgd",
                        help="sgd: the SGD phase alone on a synthetic batch (default); step: "
                             "the whole update step, rollout included")
    parser.add_argument("--rounds", type=int, default=2, help="timing rounds (default 2)")
    parser.add_argument("--target-s", type=float, default=2.0,
                        help="seconds of calls a variant a round, at least 3 calls")
    parser.add_argument("--out", type=output_file, help="write the report as JSON here too")
    args = parser.parse_args(argv)
    if args.rounds < 1:
        parser.error(f"argument --rounds: must be at least 1, got {args.rounds}")
    if not args.target_s > 0:
        parser.error(f"argument --target-s: must be above 0, got {args.target_s}")
    try:
        _, base = benchmark.preset_config(args)
        variants = parse_variants(args.variants)
        configs = variant_configs(args.preset, base, variants)
    except (ValueError, TypeError) as error:
        print(f"bench_sgd.py: {error}", file=sys.stderr)
        return 2
    prepared = prepare(configs, args.phase)
    seconds = time_rounds(prepared, args.rounds, args.target_s)
    report = {
        "preset": args.preset, "phase": args.phase, "base_changes": base,
        "rounds": args.rounds,
        "steps_per_iteration": configs[0].batch_size,
        "variants": [{"changes": changes, "label": label(changes),
                      "steps_per_iteration": config.batch_size,
                      "compile_s": round(p["compile_s"], 2),
                      "ms_per_round": [round(s * 1e3, 3) for s in per_round],
                      "ms_median": round(statistics.median(per_round) * 1e3, 3)}
                     for changes, config, p, per_round in zip(variants, configs, prepared, seconds,
                                                              strict=True)],
        **benchmark.device_facts(),
    }
    return benchmark.show_and_write(report, args.out, print_report)


if __name__ == "__main__":
    sys.exit(main())
