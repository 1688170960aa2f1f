"""Brax's `generalized` physics step with its contact solver's loops as while loops.

Brax's generalized pipeline solves each physics step's contact and joint-limit constraints
with jaxopt's projected gradient (FISTA with a backtracking line search): at most
`sys.solver_iterations` iterations, each with a line search of at most `sys.solver_maxls`
trials. Brax builds the solver with `implicit_diff=False`, under which jaxopt runs both loops
as fixed-length scans whose finished iterations are no-ops. In a vmapped program those no-ops
are computed anyway (the branch becomes a select), so every physics step pays for
`solver_iterations * solver_maxls` line-search trials one after another, whatever the envs
need: 4 x 50 for HalfCheetah, 4 x 15 for Hopper, Walker2d and Ant.

`solver_step` is the same step with the same solver written out here
(`projected_fista`), its iterations a `lax.while_loop` that a vmapped program runs until the
last env of the batch has finished, and its line search in one of two forms:

- "while": the trials one after another in a `lax.while_loop`, stopping at the first one
  accepted (fewest operations; on a CPU with a small batch the faster);
- "parallel" (`PPOConfig`'s default): all `maxls + 1` trial points computed at once as one
  batch and the first accepted one taken (more arithmetic, but a fixed handful of operations
  instead of a loop of up to `maxls` small steps). On an H100 at 2,112 envs it stepped
  halfcheetah, hopper and walker2d 4.3x, 2.8x and 1.8x as fast as Brax's scan, where
  "while" was slower than the scan (benchmarks/RESULTS.md).

"while" picks the iterates Brax's solver picks, with the same operations (on the CPU the
rewards come out identical). "parallel" evaluates the trials' objective as one batched product,
whose rounding differs from one product per trial: where a trial sits at the edge of the
acceptance test the two can choose differently, and the trajectories then drift apart as
chaotic physics does (the tests compare short trajectories of both against Brax's step, and
the solutions of random problems against jaxopt's). What is lost is reverse-mode
differentiation through the physics, which PPO never takes. `use_solver_loop(env, loop)`
installs the step on a built Brax env.
"""

from __future__ import annotations

import functools
import types
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from brax import actuator, contact, kinematics
from brax.generalized import constraint, dynamics, integrator, mass
from brax.generalized import pipeline as brax_generalized

from ppo_jax.config import SOLVER_LOOPS


def projected_fista(fun: Callable[[jax.Array], jax.Array], x0: jax.Array, *, maxiter: int,
                    maxls: int, parallel_line_search: bool, tol: float = 1e-3,
                    decrease_factor: float = 0.5,
                    trace: Callable[[str, Any], None] | None = None) -> jax.Array:
    """Minimise `fun` over x >= 0 from `x0`, as `jaxopt.ProjectedGradient(fun,
    projection_non_negative, maxiter=maxiter, maxls=maxls, tol=tol)` does with its defaults
    (FISTA acceleration, a backtracking line search that halves the step, the step grown
    again after each iteration and reset to 1 below 1e-6; stop once the iterates move less
    than `tol` per unit step), with the same operations in the same order, so the iterates
    match (with `parallel_line_search`, up to the rounding of the batched objective). The
    iterations run as a `lax.while_loop`; `parallel_line_search` computes all the
    line search's trials at once instead of one after another.

    `trace`, a diagnostic, is called from the compiled program (`jax.debug.callback`; under
    `vmap`, once per env) with ("trials", k) after every line search, k the trials beyond the
    first it took (0 to `maxls`), and with ("iterations", n) once the solver has stopped."""
    if maxiter < 1 or maxls < 0:
        raise ValueError(f"projected_fista: maxiter must be >= 1 and maxls >= 0, got "
                         f"{maxiter} and {maxls}")
    eps = jnp.finfo(x0.dtype).eps
    value_and_grad = jax.value_and_grad(fun)

    def trial(y, grad, step):  # the projected gradient step from y
        return jax.nn.relu(y + (-step) * grad)

    def rejected(y, fy, grad, x, step):  # not a sufficient decrease (jaxopt's test)
        diff = x - y
        decrease = step * (fun(x) - fy)
        bound = (step * jnp.vdot(diff, grad, precision=jax.lax.Precision.HIGHEST)
                 + 0.5 * jnp.sum(jnp.square(diff)))
        return decrease > bound + eps

    def line_search_while(y, fy, grad, step):
        def cond(carry):
            k, x, step = carry
            return jnp.logical_and(rejected(y, fy, grad, x, step), k <= maxls - 1)

        def body(carry):
            k, _, step = carry
            step = step * decrease_factor
            return k + 1, trial(y, grad, step), step

        k, x, step = jax.lax.while_loop(cond, body, (0, trial(y, grad, step), step))
        return x, step, k

    def line_search_parallel(y, fy, grad, step):
        steps = [step]
        for _ in range(maxls):  # the same products the sequential search forms
            steps.append(steps[-1] * decrease_factor)
        steps = jnp.stack(steps)
        xs = jax.vmap(trial, in_axes=(None, None, 0))(y, grad, steps)
        bad = jax.vmap(rejected, in_axes=(None, None, None, 0, 0))(y, fy, grad, xs, steps)
        # The first trial accepted; the last one if none of the first `maxls` is.
        first = jnp.argmin(bad.at[-1].set(False).astype(jnp.int32))
        return xs[first], steps[first], first

    line_search = line_search_parallel if parallel_line_search else line_search_while

    def iteration(carry):
        it, x, y, t, step, _ = carry
        fy, grad = value_and_grad(y)
        next_x, step, trials = line_search(y, fy, grad, step)
        if trace is not None:
            jax.debug.callback(functools.partial(trace, "trials"), trials)
        step = jnp.where(step <= 1e-6, 1.0, step / decrease_factor)
        next_t = 0.5 * (1 + jnp.sqrt(1 + 4 * t**2))
        diff = next_x - x
        next_y = next_x + (t - 1) / next_t * diff
        error = jnp.sqrt(jnp.sum(jnp.square(diff))) / step
        return it + 1, next_x, next_y, next_t, step, error

    one = jnp.asarray(1.0, x0.dtype)
    first = iteration((0, x0, x0, jnp.asarray(1.0), one, jnp.asarray(jnp.inf, x0.dtype)))
    last = jax.lax.while_loop(lambda c: jnp.logical_and(c[5] > tol, c[0] < maxiter),
                              iteration, first)
    if trace is not None:
        jax.debug.callback(functools.partial(trace, "iterations"), last[0])
    return last[1]


def constraint_problem(state: Any) -> tuple[jax.Array, jax.Array]:
    """The constraint-space problem of a generalized `state`, A x + b = 0 with x >= 0, as
    `(A, b)`, in the same operations as Brax's."""
    a = state.con_jac @ state.mass_mx_inv @ state.con_jac.T
    a = a + jnp.diag(state.con_diag)
    b = state.con_jac @ state.mass_mx_inv @ state.qf_smooth - state.con_aref
    return a, b


def _full_precision_matmul(a: jax.Array, x: jax.Array) -> jax.Array:
    return jnp.matmul(a, x, precision=jax.lax.Precision.HIGHEST)


def constraint_objective(a: jax.Array, b: jax.Array, *,
                         product: Callable[[jax.Array, jax.Array], jax.Array] | None = None
                         ) -> Callable[[jax.Array], jax.Array]:
    """The solver's objective for `constraint_problem`'s `(A, b)`: 0.5 |A x + b|^2.

    `product(a, x)` forms A x; the default runs at full float32 precision. On GPUs XLA's
    default precision lets a float32 matrix product run in TF32 (10-bit mantissa), and the
    parallel search's trials form one (a @ [x_0 .. x_maxls]), where one trial at a time is a
    matrix-vector product. The line search's acceptance test compares differences of these
    values, so it needs them precise. (A no-op on the CPU, where the results stay those of
    Brax's step.) Other products are for diagnostics (scripts/check_solver_precision.py)."""
    product = product or _full_precision_matmul

    def objective(x):
        residual = product(a, x) + b
        return jnp.sum(0.5 * residual**2)

    return objective


def constraint_force(sys: Any, state: Any, *, parallel_line_search: bool,
                     trace: Callable[[str, Any], None] | None = None) -> jax.Array:
    """The generalized constraint force of `state`, as `brax.generalized.constraint.force`
    computes it, solved by `projected_fista`."""
    if state.con_jac.shape[0] == 0:
        return jnp.zeros(sys.qd_size())
    a, b = constraint_problem(state)
    force = projected_fista(constraint_objective(a, b), jnp.zeros_like(b),
                            maxiter=sys.solver_iterations, maxls=sys.solver_maxls,
                            parallel_line_search=parallel_line_search, trace=trace)
    return state.con_jac.T @ force


def solver_step(sys: Any, state: Any, act: jax.Array, debug: bool = False, *,
                parallel_line_search: bool = False,
                trace: Callable[[str, Any], None] | None = None) -> Any:
    """One physics step of `brax.generalized.pipeline.step`, with `constraint_force`
    (`trace`: as `projected_fista`'s)."""
    tau = actuator.to_tau(sys, act, state.q, state.qd)
    state = state.replace(qf_smooth=dynamics.forward(sys, state, tau))
    state = state.replace(qf_constraint=constraint_force(
        sys, state, parallel_line_search=parallel_line_search, trace=trace))
    state = integrator.integrate(sys, state)
    x, xd = kinematics.forward(sys, state.q, state.qd)
    state = state.replace(x=x, xd=xd)
    state = dynamics.transform_com(sys, state)
    state = mass.matrix_inv(sys, state, sys.matrix_inv_iterations)
    state = constraint.jacobian(sys, state)
    if debug:
        state = state.replace(contact=contact.get(sys, state.x))
    return state


def pipeline(*, parallel_line_search: bool,
             trace: Callable[[str, Any], None] | None = None) -> types.SimpleNamespace:
    """What a Brax `PipelineEnv` calls its pipeline through, `init` and `step`, with
    `solver_step` as the step (its arguments as `solver_step`'s)."""
    return types.SimpleNamespace(init=brax_generalized.init, step=functools.partial(
        solver_step, parallel_line_search=parallel_line_search, trace=trace))


# The pipeline of each of our solver loops, installed by `use_solver_loop`.
PIPELINES = {loop: pipeline(parallel_line_search=loop == "parallel")
             for loop in ("while", "parallel")}


def check_solver_loop(solver_loop: str) -> None:
    """Raise ValueError naming `solver_loop` and the choices unless it is one of them."""
    if solver_loop not in SOLVER_LOOPS:
        raise ValueError(f"solver_loop: unknown value {solver_loop!r}; choose one of: "
                         f"{', '.join(SOLVER_LOOPS)}")


def use_solver_loop(env: Any, solver_loop: str) -> Any:
    """`env` (a raw Brax env) stepping with the named solver loop: "while" and "parallel"
    install `solver_step` with that line search where the env runs on the generalized
    backend, "scan" keeps Brax's own step. Envs on other backends, and envs that are not Brax
    `PipelineEnv`s, are returned unchanged.

    Raises:
      ValueError: for a solver loop not in `SOLVER_LOOPS`.
    """
    check_solver_loop(solver_loop)
    if solver_loop in PIPELINES and getattr(env, "_pipeline", None) is brax_generalized:
        env._pipeline = PIPELINES[solver_loop]
    return env
