#!/usr/bin/env python3
"""What the contact solver's answers come to if its objective's products ran in TF32.

On GPUs, XLA's default precision may run a float32 matrix product in TF32 (inputs rounded
to a 10-bit mantissa, float32 sums). The parallel line search (`solver_loop="parallel"`)
forms its trials' objective values as one matrix product, which is why
`brax_pipeline.constraint_force` asks for full precision. This script shows, on any
machine, what that guards against. It collects states from a random-action rollout of each
task with Brax's own step, then solves each state's constraint problem with
`projected_fista` four ways: the parallel search with exact products, the sequential search
with exact products, the parallel search at the platform's default precision (on a GPU,
whether XLA there does pick TF32), and the parallel search with TF32 emulated. It prints
how far the forces land from the exact parallel ones, and the mean force norm.

    python scripts/check_solver_precision.py --tasks brax/halfcheetah,brax/hopper
"""

from __future__ import annotations

import argparse
import sys

import jax
import jax.numpy as jnp
import numpy as np

from ppo_jax import brax_pipeline, environments


def tf32(x: jax.Array) -> jax.Array:
    """float32 rounded to nearest at TF32's 10-bit mantissa."""
    bits = jax.lax.bitcast_convert_type(x, jnp.uint32)
    bits = (bits + jnp.uint32(0x1000)) & jnp.uint32(0xFFFFE000)
    return jax.lax.bitcast_convert_type(bits, jnp.float32)


def solve(sys_: object, state: object, *, products: str, parallel: bool) -> jax.Array:
    """`products`: "exact" (HIGHEST, as `constraint_force`), "tf32" (emulated) or "default"
    (XLA's default precision for the platform: TF32 where a GPU's library picks it)."""
    a, b = brax_pipeline.constraint_problem(state)
    product = {"exact": None,  # the library's own
               "default": jnp.matmul,
               "tf32": lambda a, x: jnp.matmul(tf32(a), tf32(x),
                                               precision=jax.lax.Precision.HIGHEST)}[products]
    objective = brax_pipeline.constraint_objective(a, b, product=product)
    return brax_pipeline.projected_fista(objective, jnp.zeros_like(b),
                                         maxiter=sys_.solver_iterations,
                                         maxls=sys_.solver_maxls,
                                         parallel_line_search=parallel)


def check(task: str, num_envs: int, steps: int) -> dict[str, float]:
    env = environments.make_base_env(task, "generalized", "scan")

    @jax.jit
    def states(key):
        start = jax.vmap(env.reset)(jax.random.split(key, num_envs))
        return environments.random_rollout(env, start, jax.random.key(3), steps,
                                           out=lambda s: s.pipeline_state)[1]

    flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), states(jax.random.key(0)))
    forces = {name: np.asarray(jax.jit(jax.vmap(lambda s, m=products, p=par: solve(
                  env.sys, s, products=m, parallel=p)))(flat))
              for name, products, par in (("exact", "exact", True),
                                          ("sequential", "exact", False),
                                          ("default precision", "default", True),
                                          ("tf32", "tf32", True))}
    scale = np.abs(forces["exact"]).max(axis=1)
    # Only states with a contact force have something to compare: elsewhere every variant
    # answers 0, and a median over all states would hide a solver that never pushes back.
    contact = scale > 1e-6
    result = {"states": int(scale.size), "states in contact": int(contact.sum())}
    for name, force in forces.items():
        result[f"{name} mean force norm"] = float(np.linalg.norm(force, axis=1).mean())
        if name != "exact" and contact.any():
            rel = np.abs(force - forces["exact"]).max(axis=1)[contact] / scale[contact]
            result[f"{name} vs exact in contact, median relative difference"] = float(
                np.median(rel))
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", default="brax/halfcheetah,brax/hopper")
    parser.add_argument("--num-envs", type=int, default=64)
    parser.add_argument("--steps", type=int, default=30)
    args = parser.parse_args(argv)
    for flag, value in (("--num-envs", args.num_envs), ("--steps", args.steps)):
        if value < 1:
            parser.error(f"{flag}: must be a positive number, got {value}")
    for task in (t.strip() for t in args.tasks.split(",") if t.strip()):
        try:
            environments.check_env_name(task, "generalized")
        except ValueError as error:
            parser.error(f"--tasks: {str(error).removeprefix('env: ')}")
        result = check(task, args.num_envs, args.steps)
        print(f"{task} ({jax.devices()[0].device_kind}): " + "; ".join(
            f"{key} {value:.4g}" for key, value in result.items()), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
