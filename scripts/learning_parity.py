#!/usr/bin/env python3
"""Learning parity: Brax's PPO and ours on the same env, same shapes, same evaluation.

Both trainers see the same data per update: `--num-envs` envs, Brax's `--brax-unroll`-step
unrolls, `--unrolls-per-env` of them per env per update (our unroll_length is their product),
`--num-minibatches` minibatches and `--epochs` epochs; every other setting is the `--preset`
(brax_ant: Brax's published Ant settings, see `brax_kwargs` in scripts/benchmark.py). Both are
evaluated every `--eval-every` updates, at the same env-step counts, with the same evaluator
(`benchmark._first_episode_return`: the deterministic policy on the raw Brax env, the mean
return of `--eval-envs` first episodes of up to 1000 steps).

One run per call, recorded (merged by name) into `--out`:

    python scripts/learning_parity.py --run brax
    python scripts/learning_parity.py --run ours
    python scripts/learning_parity.py --run ours --set reset=cached --name ours_cached

`--set FIELD=VALUE` (repeatable) overrides a field of our config (values parsed as JSON,
else kept as strings); the run's name defaults to `ours` plus the overrides.
"""

from __future__ import annotations

import argparse
import datetime
import functools
import json
import platform
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, __file__.rsplit("/", 1)[0])  # scripts/, for benchmark.py's helpers

import benchmark  # noqa: E402

from ppo_jax.logging import output_file, write_json  # noqa: E402

OUR_DIAGNOSTICS = ("entropy", "policy_std", "approx_kl", "clip_fraction", "explained_variance",
                   "value_loss", "first_ratio", "episode_return")
BRAX_DIAGNOSTICS = ("policy_dist_mean_std", "kl_mean", "entropy_loss", "v_loss")


def _row(args: argparse.Namespace) -> benchmark.Row:
    return benchmark.Row(args.env, args.backend, args.preset, num_envs=args.num_envs,
                         unroll_length=args.brax_unroll * args.unrolls_per_env,
                         brax_unroll_length=args.brax_unroll,
                         num_minibatches=args.num_minibatches, num_epochs=args.epochs,
                         eval_envs=args.eval_envs)


def _evaluator(env, act, args):
    import jax

    return jax.jit(functools.partial(benchmark._first_episode_return, env, act,  # noqa: SLF001
                                     num_envs=args.eval_envs, episode_length=1000))


def brax_style_gae(rewards, values, bootstrap_values, terminations, truncations, *, gamma,
                   lam, unroll=1):
    """Brax's policy advantage (brax/training/agents/ppo/losses.py, compute_gae) from our
    inputs, beside our own value target.

    Brax zeroes the TD error of a truncated step and cuts its recursion at every episode end,
    so its `vs_t - V(s_t)` is `acc_t = (1 - trunc_t) delta_t + gamma lam (1 - done_t) acc_{t+1}`.
    Its advantage is not that GAE but `(r_t + gamma (1 - term_t) vs_{t+1} - V(s_t))
    (1 - trunc_t)`, which is `(delta_t + gamma (1 - done_t) acc_{t+1}) (1 - trunc_t)` (lambda = 1
    on the first step) wherever `bootstrap_values[t]` is V(s_{t+1}), as it is on every step that
    did not end an episode. The value target stays ours (our GAE's returns, which bootstrap a
    truncated step from its final observation).
    """
    import jax.numpy as jnp

    from ppo_jax.gae import _reverse_discounted_sum, gae

    _, returns = gae(rewards, values, bootstrap_values, terminations, truncations,
                     gamma=gamma, lam=lam, unroll=unroll)
    terminations = jnp.asarray(terminations, rewards.dtype)
    truncations = jnp.asarray(truncations, rewards.dtype)
    deltas = rewards + gamma * (1.0 - terminations) * bootstrap_values - values
    continues = 1.0 - jnp.maximum(terminations, truncations)
    acc = _reverse_discounted_sum(deltas * (1.0 - truncations), gamma * lam * continues, unroll)
    following = jnp.concatenate([acc[1:], jnp.zeros_like(acc[:1])], axis=0)
    return (deltas + gamma * continues * following) * (1.0 - truncations), returns


def run_ours(args: argparse.Namespace, changes: dict[str, Any]) -> dict[str, Any]:
    import jax
    import numpy as np

    import ppo_jax
    from ppo_jax import losses, train

    if args.brax_advantages:  # both GAE call sites: the batch's and the per-minibatch one
        train.compute_gae = brax_style_gae
        losses.gae = brax_style_gae
    from ppo_jax import environments
    from ppo_jax.networks import make_networks
    from ppo_jax.rollout import policy_action

    row = _row(args)
    settings = benchmark._ppo_settings(row)  # noqa: SLF001 - the preset at this row's shape
    settings.update(total_steps=args.updates * row.num_envs * row.unroll_length,
                    seed=args.seed, devices=1, **changes)
    config = ppo_jax.PPOConfig.from_dict(settings)
    env = benchmark._raw_env(row, config.solver_loop)  # noqa: SLF001
    networks = make_networks(config, env.action_size)
    low, high = environments.action_range(env)

    def act(params, obs, key):
        policy_params, obs_stats = params
        return policy_action(networks.policy, policy_params, obs_stats, obs, None,
                             normalize=config.normalize_observations, obs_clip=config.obs_clip,
                             squash=config.squash, action_low=low, action_high=high).action

    evaluate = _evaluator(env, act, args)
    step = ppo_jax.make_update_step(config)
    state = ppo_jax.init(config, jax.random.PRNGKey(args.seed))
    evals, diagnostics, window = [], [], []
    t0 = time.perf_counter()
    for it in range(args.updates + 1):
        if it % args.eval_every == 0:
            value = float(evaluate((state.params.policy, state.obs_stats),
                                   jax.random.PRNGKey(args.eval_seed)))
            evals.append({"steps": it * config.batch_size, "eval_return": value})
            if window:
                diagnostics.append({"steps": it * config.batch_size, **{
                    k: float(np.nanmean([w[k] for w in window])) for k in OUR_DIAGNOSTICS}})
                window = []
            print(f"ours {it * config.batch_size:>9,} steps {time.perf_counter() - t0:6.0f} s"
                  f"  eval {value:8.1f}  " + (" ".join(
                      f"{k} {v:.3g}" for k, v in diagnostics[-1].items() if k != "steps")
                      if diagnostics else ""), flush=True)
        if it == args.updates:
            break
        state, metrics = step(state)
        window.append({k: float(v) for k, v in jax.device_get(metrics).items()
                       if k in OUR_DIAGNOSTICS})
    return {"trainer": "ours", "changes": changes, "brax_advantages": args.brax_advantages,
            "config": config.to_dict(),
            "steps_per_update": config.batch_size, "evals": evals,
            "diagnostics": diagnostics, "wall_s": time.perf_counter() - t0}


def run_brax(args: argparse.Namespace) -> dict[str, Any]:
    import jax

    benchmark._install_brax_shim()  # noqa: SLF001
    from brax.training.agents.ppo import train as brax_ppo

    row = _row(args)
    kwargs = benchmark.brax_kwargs(row)
    steps_per_update = kwargs["batch_size"] * kwargs["unroll_length"] * kwargs["num_minibatches"]
    assert steps_per_update == row.num_envs * row.unroll_length
    num_evals = args.updates // args.eval_every + 1
    env = benchmark._raw_env(row, "scan")  # noqa: SLF001 - Brax's own step, as its trainer's
    evals, diagnostics = [], []
    t0 = time.perf_counter()
    evaluate = {}

    def policy_params_fn(step, make_policy, params):
        if "fn" not in evaluate:
            def act(p, obs, key):
                return make_policy(p, deterministic=True)(obs, key)[0]

            evaluate["fn"] = _evaluator(env, act, args)
        value = float(evaluate["fn"](params, jax.random.PRNGKey(args.eval_seed)))
        evals.append({"steps": int(step), "eval_return": value})

    def progress_fn(step, metrics):
        diag = {k: float(metrics[f"training/{k}"]) for k in BRAX_DIAGNOSTICS
                if f"training/{k}" in metrics}
        if diag:
            diagnostics.append({"steps": int(step), **diag})
        print(f"brax {int(step):>9,} steps {time.perf_counter() - t0:6.0f} s  eval "
              f"{evals[-1]['eval_return'] if evals else float('nan'):8.1f}  "
              + " ".join(f"{k} {v:.3g}" for k, v in diag.items()), flush=True)

    brax_ppo.train(environment=env, num_timesteps=args.updates * steps_per_update,
                   num_evals=num_evals, run_evals=False, progress_fn=progress_fn,
                   policy_params_fn=policy_params_fn, seed=args.seed, **kwargs)
    return {"trainer": "brax", "brax_kwargs": kwargs, "steps_per_update": steps_per_update,
            "evals": evals, "diagnostics": diagnostics, "wall_s": time.perf_counter() - t0}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", choices=("brax", "ours"), required=True)
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    parser.add_argument("--name", default=None)
    parser.add_argument("--brax-advantages", action="store_true",
                        help="ours with Brax's advantage formula (brax_style_gae)")
    parser.add_argument("--env", default="ant")
    parser.add_argument("--backend", default="generalized")
    parser.add_argument("--preset", default="brax_ant")
    parser.add_argument("--num-envs", type=int, default=64)
    parser.add_argument("--brax-unroll", type=int, default=5)
    parser.add_argument("--unrolls-per-env", type=int, default=16)
    parser.add_argument("--num-minibatches", type=int, default=32)
    parser.add_argument("--epochs", type=int, default=4)
    parser.add_argument("--updates", type=int, default=40)
    parser.add_argument("--eval-every", type=int, default=10)
    parser.add_argument("--eval-envs", type=int, default=16)
    parser.add_argument("--eval-seed", type=int, default=7)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=output_file, default="benchmarks/learning_parity_cpu.json")
    args = parser.parse_args(argv)
    try:
        changes = benchmark.parse_changes(args.set)
    except ValueError as error:
        parser.error(f"--set: {error}")

    name = args.name or "_".join([args.run] + [f"{k}={v}" for k, v in changes.items()]
                                 + (["brax_advantages"] if args.brax_advantages else []))
    result = run_brax(args) if args.run == "brax" else run_ours(args, changes)
    result.update(seed=args.seed, cpu=benchmark.cpu_model(),
                  date=datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"))

    path = Path(args.out)
    report = json.loads(path.read_text()) if path.exists() else {}
    report.update({
        "machine": f"{benchmark.usable_cpus()}-core {platform.machine()} CPU",
        **benchmark.device_facts(),
        "env": args.env, "backend": args.backend, "preset": args.preset,
        "shape": {"num_envs": args.num_envs, "brax_unroll_length": args.brax_unroll,
                  "unrolls_per_env": args.unrolls_per_env,
                  "our_unroll_length": args.brax_unroll * args.unrolls_per_env,
                  "num_minibatches": args.num_minibatches, "epochs": args.epochs,
                  "updates": args.updates, "eval_every_updates": args.eval_every},
        "evaluation": f"deterministic policy, mean return of {args.eval_envs} first episodes "
                      f"(up to 1000 steps) on the raw env, key PRNGKey({args.eval_seed}) "
                      "(benchmark._first_episode_return)",
    })
    report.setdefault("runs", {})[name] = result
    write_json(path, report)  # atomic: the runs already in the file survive a crash here
    print(f"wrote {name} to {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
