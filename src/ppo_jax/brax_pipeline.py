"""Brax's `generalized` physics step with its contact solver run as a while loop.

Brax's generalized pipeline solves each physics step's contact and joint-limit constraints
with jaxopt's projected gradient (FISTA with a backtracking line search): at most
`sys.solver_iterations` iterations, each with a line search of at most `sys.solver_maxls`
trials. Brax builds the solver with `implicit_diff=False`, under which jaxopt runs both loops
as fixed-length scans whose finished iterations are no-ops. In a vmapped program those no-ops
are computed anyway (the branch becomes a select), so every physics step pays for
`solver_iterations * solver_maxls` line-search trials whatever the envs need: 4 x 50 for
HalfCheetah, 4 x 15 for Hopper, Walker2d and Ant.

`while_loop_step` is the same step with both loops as `lax.while_loop`, which a vmapped program
runs until the last env in the batch has finished. The iterates are the same (the tests compare
trajectories against Brax's step); what is lost is reverse-mode differentiation through the
physics, which PPO never takes. `use_solver_loop(env, "while")` installs it on a built Brax env.
"""

from __future__ import annotations

import types
from typing import Any

import jax
import jax.numpy as jnp
import jaxopt
from brax import actuator, contact, kinematics
from brax.generalized import constraint, dynamics, integrator, mass
from brax.generalized import pipeline as brax_generalized

from ppo_jax.config import SOLVER_LOOPS


def constraint_force(sys: Any, state: Any) -> jax.Array:
    """The generalized constraint force of `state`, as `brax.generalized.constraint.force`
    computes it, with the solver's loops as while loops."""
    if state.con_jac.shape[0] == 0:
        return jnp.zeros(sys.qd_size())
    # The constraint-space problem A x + b = 0, x >= 0, in the same operations as Brax's.
    a = state.con_jac @ state.mass_mx_inv @ state.con_jac.T
    a = a + jnp.diag(state.con_diag)
    b = state.con_jac @ state.mass_mx_inv @ state.qf_smooth - state.con_aref

    def objective(x):
        residual = a @ x + b
        return jnp.sum(0.5 * residual**2)

    solver = jaxopt.ProjectedGradient(
        objective, jaxopt.projection.projection_non_negative, maxiter=sys.solver_iterations,
        implicit_diff=False, maxls=sys.solver_maxls, unroll=False, jit=True)
    return state.con_jac.T @ solver.run(jnp.zeros_like(b)).params


def while_loop_step(sys: Any, state: Any, act: jax.Array, debug: bool = False) -> Any:
    """One physics step of `brax.generalized.pipeline.step`, with `constraint_force`."""
    tau = actuator.to_tau(sys, act, state.q, state.qd)
    state = state.replace(qf_smooth=dynamics.forward(sys, state, tau))
    state = state.replace(qf_constraint=constraint_force(sys, state))
    state = integrator.integrate(sys, state)
    x, xd = kinematics.forward(sys, state.q, state.qd)
    state = state.replace(x=x, xd=xd)
    state = dynamics.transform_com(sys, state)
    state = mass.matrix_inv(sys, state, sys.matrix_inv_iterations)
    state = constraint.jacobian(sys, state)
    if debug:
        state = state.replace(contact=contact.get(sys, state.x))
    return state


# What a Brax `PipelineEnv` calls its pipeline through: `init` and `step`.
WHILE_LOOP_PIPELINE = types.SimpleNamespace(init=brax_generalized.init, step=while_loop_step)


def check_solver_loop(solver_loop: str) -> None:
    """Raise ValueError naming `solver_loop` and the choices unless it is one of them."""
    if solver_loop not in SOLVER_LOOPS:
        raise ValueError(f"solver_loop: unknown value {solver_loop!r}; choose one of: "
                         f"{', '.join(SOLVER_LOOPS)}")


def use_solver_loop(env: Any, solver_loop: str) -> Any:
    """`env` (a raw Brax env) stepping with the named solver loop: "while" installs
    `while_loop_step` where the env runs on the generalized backend, "scan" keeps Brax's own
    step. Envs on other backends, and envs that are not Brax `PipelineEnv`s, are returned
    unchanged.

    Raises:
      ValueError: for a solver loop not in `SOLVER_LOOPS`.
    """
    check_solver_loop(solver_loop)
    if solver_loop == "while" and getattr(env, "_pipeline", None) is brax_generalized:
        env._pipeline = WHILE_LOOP_PIPELINE
    return env
