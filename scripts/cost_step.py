"""XLA's count of one training iteration's work, part by part, without running it.

    python scripts/cost_step.py --preset brax_ant --set backend=mjx --out out/cost.json
    python scripts/cost_step.py --preset brax_ant --set value_dtype=bfloat16

Builds the preset's programs at their real shapes (from `jax.eval_shape` of init: nothing
is allocated or run), compiles each for this machine's default device and asks XLA's cost
analysis (`Compiled.cost_analysis()`) for its flops, transcendentals and bytes accessed:

- `acting_step`: one step of the acting half: the policy's sample and the wrapped,
  vmapped env step over `num_envs` (a one-step `rollout`); unroll_length trips an iteration;
- `gae_inputs`: the collecting params' values, GAE and the samples of the whole batch
  (`train.minibatch_samples`); one trip;
- `epoch_shuffle`: one epoch's permutation and gather of the samples; num_epochs trips;
- `sgd_step`: one minibatch's loss gradient, gradient clip and optimizer step
  (`train._sgd_step`); num_minibatches x num_epochs trips;
- `loss_grad`: the loss gradient of one minibatch alone (a part of `sgd_step`; not added
  into the iteration's total).

XLA's cost analysis counts a loop's body once, not once per trip (a `lax.scan` of ten
256x256 products counts the flops of one, jax 0.10.2), so the fused update step's own
count is not an iteration's. The iteration's total here is each part's count times its
trips; a part whose optimized program still holds loops (`loops`: their trip counts, e.g.
a GAE scan that is not unrolled, or on the CPU the 5 rounds of each threefry hash) is
undercounted by their bodies' other trips. The counts depend on the
backend's fusion decisions and XLA's version (bytes more than flops): compare two configs
on one machine and version, not across them. A session without a GPU can see what a change
does to the work before a GPU times it.
"""

from __future__ import annotations

import argparse
import functools
import re
import sys
from typing import Any

sys.path.insert(0, __file__.rsplit("/", 1)[0])  # scripts/, for benchmark.py's helpers

import benchmark  # noqa: E402

from ppo_jax.logging import output_file  # noqa: E402

COUNTS = ("flops", "transcendentals", "bytes accessed")


def cost(fn: Any, *args: Any) -> dict[str, float]:
    """XLA's cost analysis of `jax.jit(fn)` compiled for `args` (arrays or
    ShapeDtypeStructs), and `loops`: the trip count XLA knows of each while loop left in
    its optimized HLO (None where it knows none)."""
    import jax

    compiled = jax.jit(fn).lower(*args).compile()
    analysis = compiled.cost_analysis()
    if isinstance(analysis, list):  # older JAX: one dict per program
        analysis = analysis[0]
    out: dict[str, Any] = {name: float(analysis.get(name, 0.0)) for name in COUNTS}
    out["loops"] = [int(n) if n else None for n in re.findall(
        r'\swhile\(.*?(?:known_trip_count":\{"n":"(\d+)"|$)', compiled.as_text(), re.M)]
    return out


def part_costs(config: Any) -> dict[str, dict[str, Any]]:
    """Each part's counts and its trips per iteration (see the module's text)."""
    import jax

    from ppo_jax import environments, losses, train
    from ppo_jax.networks import make_networks
    from ppo_jax.rollout import rollout

    key = jax.random.PRNGKey(0)
    state = train.init_program(config).trace(key, None).out_info
    env = environments.make_env_from_config(config)
    networks = make_networks(config, env.action_size)
    _, batch, _, _ = jax.eval_shape(
        functools.partial(train.collect_fn, config=config, env=env, networks=networks), state)
    gae_inputs = functools.partial(train.minibatch_samples, config=config, networks=networks)
    samples = jax.eval_shape(gae_inputs, state, batch)
    units = samples.values.shape[0]  # transitions, or whole segments
    minibatch = jax.tree.map(
        lambda x: jax.ShapeDtypeStruct((units // config.num_minibatches,) + x.shape[1:],
                                       x.dtype), samples)

    def acting_step(state, step_key):
        act = train.acting_policy(state, config, env=env, networks=networks)
        return rollout(env, state.env_state, act, step_key, 1)[:3]

    def epoch_shuffle(samples, epoch_key):
        order = jax.random.permutation(epoch_key, units)
        return jax.tree.map(
            lambda x: x[order].reshape((config.num_minibatches, -1) + x.shape[1:]), samples)

    def sgd_step(state, carried, minibatch):
        _, unravel = train._sgd_params(state.params, config)  # noqa: SLF001 - shapes only
        return train._sgd_step(carried, state.opt_state, minibatch, state,  # noqa: SLF001
                               train._learning_rate(state, config),  # noqa: SLF001
                               networks=networks, config=config, unravel=unravel)

    def loss_grad(state, minibatch):
        return jax.grad(losses.ppo_loss, has_aux=True)(
            state.params, minibatch, state.hyper, state.kl_beta, networks=networks,
            config=config)

    carried = jax.eval_shape(lambda p: train._sgd_params(p, config)[0],  # noqa: SLF001
                             state.params)
    sgd_trips = config.num_minibatches * config.num_epochs
    return {
        "acting_step": {**cost(acting_step, state, key), "trips": config.unroll_length},
        "gae_inputs": {**cost(gae_inputs, state, batch), "trips": 1},
        "epoch_shuffle": {**cost(epoch_shuffle, samples, key), "trips": config.num_epochs},
        "sgd_step": {**cost(sgd_step, state, carried, minibatch), "trips": sgd_trips},
        "loss_grad": {**cost(loss_grad, state, minibatch), "trips": 0},
    }


def per_iteration(parts: dict[str, dict[str, Any]]) -> dict[str, float]:
    """Each count summed over the parts, times their trips."""
    return {name: sum(p[name] * p["trips"] for p in parts.values()) for name in COUNTS}


def print_report(report: dict[str, Any]) -> None:
    print(f"{report['device']}, {report['steps_per_iteration']:,} steps an iteration "
          f"(preset {report['preset']}, changes {report['changes'] or 'none'})")
    print(f"{'part':<14} {'trips':>6} {'GFLOP':>10} {'MB accessed':>12}  loops' trips")
    for name, p in report["parts"].items():
        loops = ", ".join("?" if n is None else str(n) for n in p["loops"]) or "-"
        print(f"{name:<14} {p['trips']:>6} {p['flops'] / 1e9:>10.3f} "
              f"{p['bytes accessed'] / 1e6:>12.1f}  {loops}")
    total = report["per_iteration"]
    print(f"{'iteration':<14} {'':>6} {total['flops'] / 1e9:>10.3f} "
          f"{total['bytes accessed'] / 1e6:>12.1f}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    benchmark.add_preset_flags(parser)
    parser.add_argument("--out", type=output_file, help="write the report as JSON here too")
    args = parser.parse_args(argv)
    try:
        config, changes = benchmark.preset_config(args)
    except (ValueError, TypeError) as error:
        print(f"cost_step.py: {error}", file=sys.stderr)
        return 2
    parts = part_costs(config)
    report = {
        "preset": args.preset, "changes": changes,
        "config": config.to_dict(),
        "steps_per_iteration": config.batch_size, "parts": parts,
        "per_iteration": per_iteration(parts), **benchmark.device_facts(),
    }
    return benchmark.show_and_write(report, args.out, print_report)


if __name__ == "__main__":
    sys.exit(main())
