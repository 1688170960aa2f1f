"""`brax_pipeline`: Brax's generalized step with the contact solver's loops as while loops."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import jaxopt
import numpy as np
import pytest

import ppo_jax
from ppo_jax import brax_pipeline, environments
from ppo_jax.brax_pipeline import PIPELINES

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning", "ignore::DeprecationWarning")
SLOTS, STEPS = 4, 12


@functools.cache
def _trajectory(name: str, solver_loop: str):
    """Per step of a vmapped random-action rollout: q, qd, the constraint force, obs, reward."""
    env = environments.make_base_env(name, "generalized", solver_loop)

    @jax.jit
    def run(key):
        state = jax.vmap(env.reset)(jax.random.split(key, SLOTS))
        return environments.random_rollout(env, state, jax.random.key(1), STEPS, out=lambda s: (
            s.pipeline_state.q, s.pipeline_state.qd, s.pipeline_state.qf_constraint, s.obs,
            s.reward))[1]

    return env, jax.device_get(run(jax.random.key(0)))


@pytest.mark.parametrize("loop", ["while", "parallel"])
@pytest.mark.parametrize("name", ["brax/hopper", "brax/halfcheetah"])
def test_our_solver_loops_follow_brax_own_step(name, loop):
    scan_env, brax_run = _trajectory(name, "scan")
    env, ours = _trajectory(name, loop)
    assert scan_env._pipeline not in PIPELINES.values()
    assert env._pipeline is PIPELINES[loop]
    # The solver has work to do: contacts push back on some step of the rollout.
    assert np.abs(np.asarray(brax_run[2])).max() > 1e-3
    # "while" runs Brax's iterates. The parallel line search rounds the solver's forces a
    # little differently from Brax's scan, and by how much depends on the CPU; what the
    # forces move (qd, then q and obs) follows. Halfcheetah's forces needed rtol 1.2e-5 on 2
    # cores of an AMD EPYC with avx2 (2026-12-21) and 7.6e-5 on 2 cores of one with avx512
    # (2026-12-24), its qd and obs under 1e-6 and 1.5e-5 there (beyond atol 1e-5; hopper's
    # none). The parallel loop gets about ten times those: rtol 1e-3 on the forces, 2e-4 on
    # the rest. One solver iteration fewer (3 instead of 4, parallel loop) puts halfcheetah's
    # qd off by a relative 91 within these 12 steps (avx512 EPYC, 2026-12-24).
    names = ("q", "qd", "qf_constraint", "obs", "reward")
    for theirs, mine, what in zip(brax_run, ours, names, strict=True):
        rtol = 1e-5 if loop == "while" else 1e-3 if what == "qf_constraint" else 2e-4
        np.testing.assert_allclose(np.asarray(mine), np.asarray(theirs), atol=1e-5, rtol=rtol,
                                   err_msg=what)


@pytest.mark.parametrize("maxls", [0, 1, 15, 50])
def test_projected_fista_matches_jaxopt_projected_gradient(maxls):
    """On random non-negative least-squares problems, as Brax's solver poses them, and with
    few and many line-search trials: both line searches give jaxopt's solution."""
    rng = np.random.default_rng(maxls)
    for size in (1, 3, 12):
        m = rng.standard_normal((size, size)).astype(np.float32)
        a = jnp.asarray(m @ m.T + 0.1 * np.eye(size, dtype=np.float32)) * 10.0
        b = jnp.asarray(rng.standard_normal(size).astype(np.float32))

        def objective(x, a=a, b=b):
            residual = a @ x + b
            return jnp.sum(0.5 * residual**2)

        # Brax's solver: jaxopt's defaults with implicit_diff=False (scanned loops).
        theirs = jaxopt.ProjectedGradient(
            objective, jaxopt.projection.projection_non_negative, maxiter=4,
            implicit_diff=False, maxls=maxls).run(jnp.zeros(size)).params
        for parallel in (False, True):
            mine = jax.jit(functools.partial(
                brax_pipeline.projected_fista, objective, maxiter=4, maxls=maxls,
                parallel_line_search=parallel))(jnp.zeros(size))
            assert (np.asarray(mine) >= 0).all()
            np.testing.assert_allclose(np.asarray(mine), np.asarray(theirs), rtol=1e-5,
                                       atol=1e-6, err_msg=f"size {size}, parallel {parallel}")
    with pytest.raises(ValueError, match="maxiter must be >= 1"):
        brax_pipeline.projected_fista(objective, jnp.zeros(1), maxiter=0, maxls=1,
                                      parallel_line_search=False)


def test_projected_fista_traces_its_iterations_and_line_search_trials():
    rng = np.random.default_rng(0)
    m = rng.standard_normal((6, 6)).astype(np.float32)
    a = jnp.asarray(m @ m.T) * 10.0  # a large curvature: the first step of 1 is too long
    b = jnp.asarray(rng.standard_normal(6).astype(np.float32))

    def objective(x):
        return jnp.sum(0.5 * (a @ x + b) ** 2)

    seen = {}
    for parallel in (False, True):
        events = seen[parallel] = []
        jax.block_until_ready(jax.jit(functools.partial(
            brax_pipeline.projected_fista, objective, maxiter=4, maxls=15,
            parallel_line_search=parallel,
            trace=lambda kind, value, events=events: events.append((kind, int(value)))))(
                jnp.zeros(6)))
        jax.effects_barrier()
        trials = [k for kind, k in events if kind == "trials"]
        assert [n for kind, n in events if kind == "iterations"] == [len(trials)]
        assert 1 <= len(trials) <= 4
        assert all(0 <= k <= 15 for k in trials) and max(trials) > 0
    assert seen[False] == seen[True]  # both searches take the same trial here


def test_solver_loop_leaves_other_backends_and_own_envs_alone():
    # An env on the mjx backend keeps its pipeline; so does anything that is not a Brax
    # PipelineEnv (no `_pipeline` at all).
    mjx = environments.make_base_env("brax/inverted_pendulum", "mjx", "while")
    assert mjx._pipeline not in PIPELINES.values()
    own = environments.make_base_env("pendulum", None, "while")
    assert getattr(own, "_pipeline", None) is None


@pytest.mark.parametrize("loop", ["while", "parallel"])
def test_config_picks_the_solver_loop(loop):
    config = ppo_jax.make_config(env="brax/hopper", solver_loop=loop)
    assert environments.make_env_from_config(config).unwrapped._pipeline is PIPELINES[loop]
    assert environments.make_base_env_from_config(config)._pipeline is PIPELINES[loop]
    default = ppo_jax.make_config(env="brax/hopper")
    assert environments.make_base_env_from_config(default)._pipeline is PIPELINES["parallel"]
    scan = ppo_jax.make_config(env="brax/hopper", solver_loop="scan")  # Brax's own step
    assert environments.make_base_env_from_config(scan)._pipeline not in PIPELINES.values()


def test_unknown_solver_loop_is_a_clear_error():
    with pytest.raises(ValueError, match="solver_loop: unknown value 'fast'; choose one of"):
        environments.make_base_env("pendulum", None, "fast")
    with pytest.raises(ValueError, match="solver_loop"):
        brax_pipeline.use_solver_loop(object(), "fast")
    with pytest.raises(ValueError, match="solver_loop"):
        ppo_jax.make_config(solver_loop="fast")


def _dot_precisions(jaxpr) -> list[tuple[int, object]]:
    """(largest operand rank, precision) of every dot_general in `jaxpr` and its sub-jaxprs."""
    found = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "dot_general":
            found.append((max(v.aval.ndim for v in eqn.invars), eqn.params["precision"]))
        for param in eqn.params.values():
            for sub in param if isinstance(param, (tuple, list)) else (param,):
                inner = getattr(sub, "jaxpr", None)
                if inner is not None:
                    found += _dot_precisions(getattr(inner, "jaxpr", inner))
    return found


@pytest.mark.parametrize("parallel", [False, True])
def test_the_solver_objective_runs_at_full_float32_precision(parallel):
    # On GPUs a default-precision float32 matrix product may run in TF32, and the parallel
    # search's trials form one; the objective's products inside the solver's loops ask for
    # HIGHEST (on the CPU it changes nothing, so only the program can show it).
    env = environments.make_base_env("brax/hopper", "generalized", "scan")
    state = env.reset(jax.random.key(0)).pipeline_state
    jaxpr = jax.make_jaxpr(functools.partial(brax_pipeline.constraint_force,
                                             parallel_line_search=parallel))(env.sys, state)
    highest = jax.lax.Precision.HIGHEST
    loops = [eqn for eqn in jaxpr.jaxpr.eqns if eqn.primitive.name == "while"]
    assert loops
    in_loops = [d for eqn in loops for d in _dot_precisions(eqn.params["body_jaxpr"].jaxpr)]
    matrix_products = [precision for rank, precision in in_loops if rank == 2]
    assert matrix_products
    assert all(p is not None and all(q == highest for q in p) for p in matrix_products)
