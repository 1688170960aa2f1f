"""The inline evaluation (`PPOConfig.eval_inline`): extra env slots in the training rollout
that run a frozen snapshot of the policy."""

import json
import os

import jax
import numpy as np
import pytest

import ppo_jax
from ppo_jax import environments, evaluate, plotting, runner
from ppo_jax.networks import make_networks
from ppo_jax.rollout import policy_action

# Cartpole ends episodes early (variable lengths); 60-step limit, 20 steps an iteration:
# an evaluation takes ceil(60 / 20) = 3 iterations.
SMALL = dict(env="cartpole", episode_length=60, num_envs=4, unroll_length=20,
             num_minibatches=2, num_epochs=1, policy_hidden=(8, 8), value_hidden=(8, 8),
             total_steps=4 * 20 * 10, eval_every=3, eval_episodes=5, eval_inline=True)


def _config(**changes):
    return ppo_jax.PPOConfig(**{**SMALL, **changes})


def _run(config, state, iterations):
    step = ppo_jax.make_update_step(config)
    for _ in range(iterations):
        state, _ = step(state)
    return state


def _reference_episodes(config, start, key):
    """The first episode of each slot from the snapshot's start states, stepped one env
    batch at a time in Python: an independent account of what the inline lanes must get."""
    env = environments.make_env_from_config(config)
    networks = make_networks(config, env.action_size)
    low, high = environments.action_range(env)
    _, reset_key = jax.random.split(key)
    count = config.eval_episodes
    state = jax.vmap(env.reset)(jax.random.split(reset_key, count))
    step = jax.jit(jax.vmap(env.step))

    @jax.jit
    def act(obs):
        return policy_action(networks.policy, start.params.policy, start.obs_stats, obs, None,
                             normalize=config.normalize_observations,
                             obs_clip=config.obs_clip, squash=config.squash,
                             action_low=low, action_high=high).action

    returns, lengths = np.zeros(count), np.zeros(count)
    finished = np.zeros(count, bool)
    for _ in range(config.episode_length):
        state = step(state, act(state.obs))
        ended = (np.asarray(state.done) > 0) & ~finished
        returns[ended] = np.asarray(state.info["ended_return"])[ended]
        lengths[ended] = np.asarray(state.info["ended_length"])[ended]
        finished |= ended
    assert finished.all()
    return returns, lengths


def test_inline_result_is_the_snapshots_episodes():
    config = _config()
    start = ppo_jax.init(config, 0)
    state = _run(config, start, 3)
    returns, lengths = _reference_episodes(config, start, start.evaluation.key)
    assert bool(np.all(state.evaluation.finished))
    np.testing.assert_allclose(state.evaluation.returns, returns, rtol=1e-5)
    np.testing.assert_allclose(state.evaluation.lengths, lengths)
    assert len(set(lengths.tolist())) > 1  # early ends and time limits both seen

    # The next snapshot (iteration 3) is of the policy after 3 updates, not the first one.
    later = _run(config, state, 3)
    returns, _ = _reference_episodes(config, state, state.evaluation.key)
    np.testing.assert_allclose(later.evaluation.returns, returns, rtol=1e-5)


def test_inline_slots_leave_training_unchanged():
    with_eval, without = _config(), _config(eval_inline=False)
    a = _run(with_eval, ppo_jax.init(with_eval, 0), 4)
    b = _run(without, ppo_jax.init(without, 0), 4)
    assert b.evaluation is None and a.evaluation is not None
    for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params), strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(a.env_state.obs, b.env_state.obs, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(jax.random.key_data(a.key), jax.random.key_data(b.key))


def test_inline_eval_vmaps_over_runs():
    config = _config()
    step = jax.jit(jax.vmap(ppo_jax.make_update_step(config)))
    states = jax.vmap(lambda key: ppo_jax.init(config, key))(jax.random.split(
        jax.random.PRNGKey(1), 2))
    for _ in range(3):
        states, _ = step(states)
    assert states.evaluation.returns.shape == (2, config.eval_episodes)
    assert bool(np.all(states.evaluation.finished))


def test_runner_logs_each_inline_result_with_the_iteration_it_evaluates(tmp_path):
    config = _config(log_every=100)
    result = ppo_jax.train_and_log(config, tmp_path / "run", quiet=True, tensorboard=False)
    with open(os.path.join(tmp_path, "run", "metrics.jsonl"), encoding="utf-8") as f:
        rows = [json.loads(line) for line in f]
    evals = [(row["iteration"], row["eval_iteration"]) for row in rows if "eval_return" in row]
    # Snapshots at 0, 3 and 6 report at 3, 6 and 9; the end (10) is a separate evaluation.
    assert evals == [(3, 0), (6, 3), (9, 6), (10, 10)]
    assert all(row["eval_step"] == row["eval_iteration"] * config.batch_size
               for row in rows if "eval_return" in row)
    assert all(np.isfinite(row["eval_return"]) for row in rows if "eval_return" in row)
    assert result.final_eval_return == rows[-1]["eval_return"]


def test_a_resume_mid_evaluation_logs_what_an_unbroken_run_logs(tmp_path):
    config = _config(log_every=1, checkpoint_every=2)
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    ppo_jax.train_and_log(config, whole, quiet=True, tensorboard=False)
    # Stopped at iteration 4: the evaluation of the iteration-3 snapshot is half done.
    first = ppo_jax.train_and_log(config, parts, quiet=True, tensorboard=False,
                                  max_iterations=4)
    assert first.status == "interrupted"
    ppo_jax.train_and_log(None, parts, resume=True, quiet=True, tensorboard=False)

    def rows(out):
        with open(os.path.join(out, "metrics.jsonl"), encoding="utf-8") as f:
            return [{k: v for k, v in json.loads(line).items()
                     if k not in ("sps", "wall_s", "compile_s")} for line in f]

    assert rows(parts) == rows(whole)
    assert sum("eval_return" in row for row in rows(whole)) == 4


def test_config_refuses_inline_eval_without_a_schedule():
    with pytest.raises(ValueError, match="eval_inline: needs eval_every > 0"):
        _config(eval_every=0)


def test_inline_eval_refuses_an_interval_shorter_than_an_episode():
    config = _config(eval_every=2)
    with pytest.raises(ValueError, match=r"eval_every: .* = 3 iterations, so eval_every must "
                                         r"be at least 3, got 2"):
        ppo_jax.make_update_step(config)
    with pytest.raises(ValueError, match="eval_every: "):
        ppo_jax.init(config, 0)


def test_train_and_log_refuses_a_short_interval_before_writing(tmp_path):
    out = tmp_path / "run"
    with pytest.raises(ValueError, match="eval_every must be at least 3, got 2"):
        ppo_jax.train_and_log(_config(eval_every=2), out, quiet=True)
    assert not out.exists()


def test_inline_eval_refuses_several_devices():
    config = _config()
    env = environments.make_env_from_config(config)
    with pytest.raises(ValueError, match="eval_inline: runs on one device"):
        evaluate.check_inline(config, env, mesh=object())


def test_step_refuses_a_state_without_the_configs_inline_eval():
    config = _config()
    plain = ppo_jax.init(config.replace(eval_inline=False), 0)
    with pytest.raises(ValueError, match="state: holds no inline evaluation but the config "
                                         "has eval_inline=True"):
        ppo_jax.make_update_step(config)(plain)
    other = ppo_jax.init(config.replace(eval_episodes=3), 0)
    with pytest.raises(ValueError, match="state: holds 3 slots of an inline evaluation"):
        ppo_jax.make_update_step(config)(other)


def test_resume_may_not_change_the_inline_schedule():
    config = _config()
    diffs = runner.config_differences(config, config.replace(eval_every=6))
    assert diffs == ["eval_every (3 in the run, 6 now)"]
    plain = config.replace(eval_inline=False)
    assert runner.config_differences(plain, plain.replace(eval_every=6)) == []


def test_plots_read_old_runs_eval_at_the_rows_step(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_text('{"step": 10, "eval_return": 1.0}\n{"step": 20, "episode_return": 2.0}\n')
    columns = plotting.read_metrics(path)
    np.testing.assert_array_equal(columns["eval_step"], [10, 20])


def _full_scan_episodes(env, act, key, num_episodes, episode_length):
    """The reference: every one of `episode_length` steps, however early the episodes end."""
    reset_key, act_key = jax.random.split(key)
    state = jax.vmap(env.reset)(jax.random.split(reset_key, num_episodes))

    def one_step(carry, step_key):
        state, returns, lengths, finished = carry
        state = jax.vmap(env.step)(state, act(state.obs, step_key))
        ended = (state.done > 0) & ~finished
        returns = jax.numpy.where(ended, state.info["ended_return"], returns)
        lengths = jax.numpy.where(ended, state.info["ended_length"], lengths)
        return (state, returns, lengths, finished | ended), None

    zeros = jax.numpy.zeros((num_episodes,))
    carry = (state, zeros, zeros, jax.numpy.zeros((num_episodes,), bool))
    (_, returns, lengths, _), _ = jax.lax.scan(one_step, carry,
                                               jax.random.split(act_key, episode_length))
    return returns, lengths


@pytest.mark.parametrize("name, limit", [("cartpole", 500), ("pendulum", 200)])
def test_run_episodes_stops_when_every_episode_has_ended(name, limit):
    env = environments.make_env(name)

    def act(obs, key):
        return environments.random_actions(env, key, obs.shape[0])

    key = jax.random.PRNGKey(3)
    result = jax.jit(lambda k: evaluate.run_episodes(env, act, k, 16, limit))(key)
    returns, lengths = jax.jit(_full_scan_episodes, static_argnums=(0, 1, 3, 4))(
        env, act, key, 16, limit)
    # The same episodes (float sums may differ in the last bits: two programs, two fusions).
    np.testing.assert_allclose(result["returns"], returns, rtol=1e-5)
    np.testing.assert_array_equal(result["lengths"], lengths)
    # Random cartpole falls well before its limit; pendulum never terminates.
    assert int(result["steps"]) == int(np.max(lengths))
    assert (int(result["steps"]) < limit) == (name == "cartpole")
