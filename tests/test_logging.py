"""When the runner moves metrics from the device to the host.

Metrics stay on the device between boundaries (log lines, checkpoints), and a boundary's
fetch waits until the next iteration has been dispatched, so the device never idles while
the host writes. The tests record the order of the two events, dispatching a step and
`jax.device_get`, in a real run.
"""

from __future__ import annotations

import json
import logging

import jax
import pytest
from test_train import _CompileCounter

import ppo_jax
from ppo_jax import runner
from ppo_jax.checkpoint import Checkpointer

ITERATIONS = 20


class _RecordedStep:
    """Stands in for `make_update_step(config)`: the same step, each call recorded."""

    def __init__(self, step, events: list[str]):
        self._step, self._events = step, events

    def lower(self, state):
        compiled = self._step.lower(state).compile()
        events = self._events

        class _Compiled:
            def compile(self):
                def call(state):
                    events.append("step")
                    return compiled(state)

                return call

        return _Compiled()


def _recorded_run(tmp_path, monkeypatch, max_iterations=None, **fields
                  ) -> tuple[list[str], runner.RunResult]:
    events: list[str] = []
    make_update_step = runner.make_update_step
    device_get, save = jax.device_get, Checkpointer.save
    saving: list[bool] = []

    def recorded_get(tree):
        if not saving:  # what a checkpoint save fetches is the checkpoint's business
            events.append("get")
        return device_get(tree)

    def recorded_save(self, *args, **kwargs):
        saving.append(True)
        try:
            return save(self, *args, **kwargs)
        finally:
            saving.pop()

    monkeypatch.setattr(runner, "make_update_step",
                        lambda config, **kw: _RecordedStep(make_update_step(config, **kw), events))
    monkeypatch.setattr(jax, "device_get", recorded_get)
    monkeypatch.setattr(Checkpointer, "save", recorded_save)
    config = ppo_jax.make_config(env="pendulum", num_envs=2, unroll_length=8,
                                 num_minibatches=1, num_epochs=1,
                                 total_steps=16 * ITERATIONS, **fields)
    result = runner.train_and_log(config, tmp_path / "run", quiet=True, tensorboard=False,
                                  max_iterations=max_iterations)
    return events, result


def _runs(events: list[str]) -> list[int]:
    """The lengths of the runs of "step" between fetches: [6, 5, 5, 4] for S*6 G S*5 G..."""
    return [len(run) for run in "".join("S" if e == "step" else "G" for e in events)
            .split("G")[:-1]]


def test_log_every_5_fetches_once_per_line_after_the_next_step(tmp_path, monkeypatch):
    events, result = _recorded_run(tmp_path, monkeypatch, log_every=5)
    assert result.status == "finished" and result.iterations == ITERATIONS
    assert events.count("step") == ITERATIONS
    # One fetch per log line (iterations 5, 10, 15, 20), not one per iteration; each but
    # the last comes after the next iteration was dispatched (after step 6, 11, 16).
    assert events.count("get") == ITERATIONS // 5, events
    assert _runs(events) == [6, 5, 5, 4], events
    with open(tmp_path / "run" / runner.METRICS_FILE, encoding="utf-8") as f:
        assert [json.loads(line)["iteration"] for line in f] == [5, 10, 15, 20]


def test_checkpoints_and_evaluations_fetch_one_step_behind_too(tmp_path, monkeypatch):
    events, _ = _recorded_run(tmp_path, monkeypatch, log_every=10, checkpoint_every=4,
                              eval_every=10, eval_episodes=1)
    # Boundaries at 4, 8, 10 (log + eval), 12, 16: one fetch each, after the next step; at
    # 20, the end, the metrics and then (once they are known finite) the evaluation.
    assert _runs(events) == [5, 4, 2, 2, 4, 3, 0], events


def test_a_stop_fetches_its_iteration_before_any_further_step(tmp_path, monkeypatch):
    events, result = _recorded_run(tmp_path, monkeypatch, log_every=3, max_iterations=7)
    assert result.status == "interrupted" and result.iterations == 7
    # Lines at 3 and 6 fetched after steps 4 and 7; the stop at 7 (a checkpoint) at once.
    assert _runs(events) == [4, 3, 0], events
    assert events[-1] == "get"


@pytest.mark.parametrize("step_first", [False, True])
def test_init_while_compiling_gives_inits_state_and_a_step_for_it(monkeypatch, step_first):
    # Init's own program, traced and lowered ahead of time: the same state as `init`, and
    # the step compiled from its shapes takes it (a shape or weak type apart would not).
    # With lower_step_first the step's compile is started before init's.
    config = ppo_jax.make_config(env="pendulum", num_envs=2, unroll_length=8,
                                 num_minibatches=1, num_epochs=1, total_steps=64,
                                 lower_step_first=step_first)
    key = jax.random.PRNGKey(3)
    started = []

    class Recorded(runner.BackgroundCompile):
        def __init__(self, lower, *args, **kwargs):
            started.append("step" if "spent_s" in kwargs else "init")
            super().__init__(lower, *args, **kwargs)

    monkeypatch.setattr(runner, "BackgroundCompile", Recorded)
    marks = {}
    state, compiling = runner.init_while_compiling(config, key,
                                                   ppo_jax.make_update_step(config), marks)
    assert started == (["step", "init"] if step_first else ["init", "step"])
    # The start's pieces in the order they ran: the step lowered before or after init's.
    order = sorted(marks, key=marks.get)
    assert order == (["init_traced", "step_lowering_began", "init_lowered", "init_compiled"]
                     if step_first else
                     ["init_traced", "init_lowered", "step_lowering_began", "init_compiled"])
    expected = ppo_jax.init(config, key)
    for got, want in zip(jax.tree.leaves(state), jax.tree.leaves(expected), strict=True):
        assert got.dtype == want.dtype and got.shape == want.shape
        assert bool(jax.numpy.all(got == want))
    compiled, seconds = compiling.result()
    assert seconds > 0
    state, _ = compiled(state)
    assert int(state.iteration) == 1


def test_update_step_and_evaluator_compile_off_the_main_thread(tmp_path):
    # A fresh run lowers its update step on the main thread (tracing is Python: beside
    # init's tracing in another thread the two would take turns on the GIL), then compiles
    # it in a thread while the main thread builds the state; its evaluator lowers and
    # compiles in a thread while the first iterations run; the first evaluation only waits.
    config = ppo_jax.make_config(env="pendulum", num_envs=2, unroll_length=8,
                                 num_minibatches=1, num_epochs=1, total_steps=16 * 4,
                                 log_every=2, eval_every=2, eval_episodes=2, seed=5)
    lowerings = _CompileCounter()
    compiles = _CompileCounter("Finished XLA compilation of")
    logger = logging.getLogger("jax")
    for counter in (lowerings, compiles):
        logger.addHandler(counter)
    jax.config.update("jax_log_compiles", True)  # for every thread (the context is local)
    try:
        result = runner.train_and_log(config, tmp_path / "run", quiet=True,
                                      tensorboard=False)
    finally:
        jax.config.update("jax_log_compiles", False)
        for counter in (lowerings, compiles):
            logger.removeHandler(counter)
    assert result.status == "finished" and result.final_eval_return is not None

    def threads(counter, word, program):
        return [thread for thread, message in zip(counter.threads, counter.messages,
                                                  strict=True)
                if program in message.split()[word]]

    seen = list(zip(lowerings.threads, lowerings.messages, strict=True)) + list(
        zip(compiles.threads, compiles.messages, strict=True))
    assert threads(lowerings, 1, "update_step_fn") == ["MainThread"], seen
    assert threads(compiles, 4, "update_step_fn") == ["ppo-jax-compile"], seen
    assert threads(lowerings, 1, "evaluate") == ["ppo-jax-compile"], seen
    assert threads(compiles, 4, "evaluate") == ["ppo-jax-compile"], seen


@pytest.mark.parametrize("stop_after", [0, 3])
def test_a_stop_asked_of_another_process_stops_this_one_and_names_it(tmp_path, monkeypatch,
                                                                      capsys, stop_after):
    # Over several processes every stop check is agreed (sharding.Agreement): a stand-in
    # for the agreement answers as if another process were asked to stop once this one had
    # made `stop_after` checks after the compile's (0: while it compiled). This process
    # then stops too, saves its checkpoint and says what asked for the stop.
    checks = []

    class OtherProcessStops:
        def __call__(self, flag, lag=1):
            checks.append((flag, lag))
            return len(checks) > stop_after

    monkeypatch.setattr(runner.sharding, "Agreement", OtherProcessStops)
    config = ppo_jax.make_config(env="pendulum", num_envs=2, unroll_length=8,
                                 num_minibatches=1, num_epochs=1, total_steps=16 * ITERATIONS)
    result = runner.train_and_log(config, tmp_path / "run", quiet=True, tensorboard=False)
    assert result.status == "interrupted" and result.iterations == stop_after
    # This process itself was never asked; the compile's check wants this check's flags.
    assert checks == [(False, 0)] + [(False, 1)] * stop_after
    out = capsys.readouterr()
    line = f"stopped by a stop asked of another process at iteration {stop_after}"
    assert line in out.out + out.err, out
    assert Checkpointer(tmp_path / "run" / runner.CHECKPOINT_DIR).all_steps()[-1] == stop_after
