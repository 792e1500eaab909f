"""Tests of sb3_cai.replay_diagnostics and benchmarks/replay_diagnostics.py against brute force and sampled batches."""

import json
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from helpers import load_benchmark
from scipy import stats
from stable_baselines3 import HerReplayBuffer
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.save_util import save_to_pkl
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_cai import CAIHerReplayBuffer, PrioritizedHerReplayBuffer
from sb3_cai.replay_diagnostics import (
    action_saturation,
    episode_goal_rise,
    episode_sums,
    goal_rise_diagnostics,
    moved_steps,
    replay_diagnostics,
)

LENGTH = 5  # steps per synthetic episode
STEP = 0.01  # how far the object moves in a moved step


class SlideGoalEnv(gym.Env):
    """Spaces and compute_reward only: observation = [episode_id, t], achieved_goal = the object's position."""

    observation_space = spaces.Dict(
        {
            "observation": spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float32),
            "achieved_goal": spaces.Box(-np.inf, np.inf, shape=(1,), dtype=np.float32),
            "desired_goal": spaces.Box(-np.inf, np.inf, shape=(1,), dtype=np.float32),
        }
    )
    action_space = spaces.Box(-1, 1, shape=(1,), dtype=np.float32)

    def compute_reward(self, achieved_goal: np.ndarray, desired_goal: np.ndarray, _info: Any) -> np.ndarray:
        return -(np.abs(np.asarray(achieved_goal) - np.asarray(desired_goal))[..., 0] > 0.05).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:  # pragma: no cover
        return self.observation_space.sample(), {}

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:  # pragma: no cover
        return self.observation_space.sample(), 0.0, False, False, {}


def filled_buffer(
    moved_counts: list[int],
    buffer_size: int = 400,
    cls: type = CAIHerReplayBuffer,
    action_fn: Any = None,
    **kwargs: Any,
) -> Any:
    """One env; episode k moves the object in its first ``moved_counts[k]`` steps; scored by a table if CAI; the
    action of step t of episode k is ``action_fn(k, t)`` (default 0)."""
    venv = DummyVecEnv([SlideGoalEnv])
    buffer = cls(buffer_size, SlideGoalEnv.observation_space, SlideGoalEnv.action_space, venv, **kwargs)
    for episode, n_moved in enumerate(moved_counts):
        position = 0.0
        for t in range(LENGTH):
            next_position = position + (STEP if t < n_moved else 0.0)
            obs = {
                "observation": np.array([[episode, t]], dtype=np.float32),
                "achieved_goal": np.array([[position]], dtype=np.float32),
                "desired_goal": np.array([[1.0]], dtype=np.float32),
            }
            next_obs = {
                "observation": np.array([[episode, t + 1]], dtype=np.float32),
                "achieved_goal": np.array([[next_position]], dtype=np.float32),
                "desired_goal": obs["desired_goal"].copy(),
            }
            reward = SlideGoalEnv().compute_reward(next_obs["achieved_goal"], next_obs["desired_goal"], None)
            done = np.array([t == LENGTH - 1])
            action = 0.0 if action_fn is None else action_fn(episode, t)
            buffer.add(obs, next_obs, np.full((1, 1), action, dtype=np.float32), reward, done, [{}])
            position = next_position
    return buffer


def assert_batches_have_moved_share(buffer: Any, expected: float, batches: int = 200, batch_size: int = 256) -> None:
    """The share of moved steps in batches the buffer really samples is ``expected`` (within 4 standard errors;
    HER relabels goals, not achieved goals, so a sample's movement is its stored transition's)."""
    moved_in_batches = []
    for _ in range(batches):
        batch = buffer.sample(batch_size)
        change = (batch.next_observations["achieved_goal"] - batch.observations["achieved_goal"]).abs()[:, 0]
        moved_in_batches.append((change.numpy() >= STEP / 2).mean())
    standard_error = np.sqrt(expected * (1 - expected) / (batches * batch_size))
    assert abs(float(np.mean(moved_in_batches)) - expected) < 4 * standard_error


def test_episode_sums_match_a_loop_with_wrap_around() -> None:
    rng = np.random.default_rng(0)
    values = rng.random((17, 3))
    starts, envs, lengths = rng.integers(0, 17, 40), rng.integers(0, 3, 40), rng.integers(1, 18, 40)
    expected = [sum(values[(s + i) % 17, e] for i in range(n)) for s, e, n in zip(starts, envs, lengths, strict=True)]
    np.testing.assert_allclose(episode_sums(values, starts, envs, lengths), expected, rtol=1e-12)


def test_rank_priorities_against_closed_form_and_sampled_batches() -> None:
    moved_counts = [0, 0, 5, 1, 0, 3, 0, 0, 2, 0]
    buffer = filled_buffer(moved_counts, prioritization="rank", alpha=1.0, score_fn=lambda obs: obs[:, 0] % 3)
    scores = np.array([LENGTH * (k % 3) for k in range(len(moved_counts))], dtype=np.float64)
    ranks = stats.rankdata(-scores, method="average")
    p = (1.0 / ranks) / np.sum(1.0 / ranks)
    counts = np.array(moved_counts, dtype=np.float64)
    figures = replay_diagnostics(buffer, moved_threshold=STEP / 2)

    assert figures.n_episodes == 10 and figures.n_transitions == 50
    assert figures.moved_step_share == pytest.approx(counts.sum() / 50)
    assert figures.moved_episode_share == pytest.approx(0.4)
    assert figures.replay_moved_step_share == pytest.approx(np.sum(p * counts / LENGTH))
    assert figures.replay_moved_episode_mass == pytest.approx(p[counts > 0].sum())
    assert figures.enrichment == pytest.approx(np.sum(p * counts / LENGTH) / (counts.sum() / 50))
    assert figures.top10_mass == pytest.approx(1.0)
    assert figures.score_moved_spearman == pytest.approx(stats.spearmanr(scores, counts).statistic)
    # Ages: episode k started 50 - 5k rows before the write pointer.
    ages = 50 - LENGTH * np.arange(10)
    assert figures.mean_age == pytest.approx(ages.mean())
    assert figures.replay_mean_age == pytest.approx(np.sum(p * ages))

    # The prediction holds for the batches the buffer really samples.
    assert_batches_have_moved_share(buffer, figures.replay_moved_step_share)


@pytest.mark.parametrize("cls, kwargs", [(CAIHerReplayBuffer, {"prioritization": "uniform"}), (HerReplayBuffer, {})])
def test_uniform_replay_has_no_enrichment(cls: type, kwargs: dict) -> None:
    buffer = filled_buffer([0, 4, 0, 0, 1, 2], cls=cls, **kwargs)
    figures = replay_diagnostics(buffer)
    assert figures.moved_step_share == pytest.approx(7 / 30)
    assert figures.replay_moved_step_share == pytest.approx(7 / 30)
    assert figures.enrichment == pytest.approx(1.0)
    assert figures.replay_mean_age == pytest.approx(figures.mean_age)
    assert np.isnan(figures.score_moved_roc_auc) and np.isnan(figures.score_moved_spearman)


def test_per_transition_priorities_against_closed_form_and_sampled_batches() -> None:
    # PER draws cells by their own priority, not an episode and then a step: the moved steps get TD errors 10× larger.
    np.random.seed(0)
    moved_counts = [0, 3, 0, 1, 5, 0, 2, 0]
    buffer = filled_buffer(moved_counts, cls=PrioritizedHerReplayBuffer, alpha=0.6)
    moved = np.array([[t < n] for n in moved_counts for t in range(LENGTH)])  # (40, 1), rows in storage order
    td = np.where(moved[:, 0], 10.0, 1.0) * np.random.default_rng(1).uniform(0.5, 1.5, moved.shape[0])
    buffer.update_priorities(np.arange(moved.shape[0]), td)
    p = (td + 1e-6) ** 0.6
    p /= p.sum()
    episode_mass = p.reshape(len(moved_counts), LENGTH).sum(axis=1)
    figures = replay_diagnostics(buffer, moved_threshold=STEP / 2)

    assert figures.moved_step_share == pytest.approx(11 / 40)
    assert figures.replay_moved_step_share == pytest.approx(p[moved[:, 0]].sum())
    assert figures.replay_moved_episode_mass == pytest.approx(episode_mass[np.array(moved_counts) > 0].sum())
    assert figures.enrichment > 2  # 10× the TD error is 10^0.6 ≈ 4× the priority: the replay favours moved steps
    rise = goal_rise_diagnostics(buffer, rise_threshold=STEP / 2)
    assert rise.replay_risen_mass == pytest.approx(episode_mass[np.array(moved_counts) > 0].sum())

    assert_batches_have_moved_share(buffer, figures.replay_moved_step_share)


def test_wrap_around_counts_only_surviving_episodes() -> None:
    # 23 episodes of 5 steps in 52 cells: the last 10 episodes survive (the 11th-newest is partly overwritten).
    moved_counts = [k % 6 for k in range(23)]
    buffer = filled_buffer(moved_counts, buffer_size=52, prioritization="rank", score_fn=lambda obs: obs[:, 0])
    figures = replay_diagnostics(buffer, moved_threshold=STEP / 2)
    survivors = np.array(moved_counts[-10:], dtype=np.float64)
    assert figures.n_episodes == 10
    assert figures.moved_step_share == pytest.approx(survivors.sum() / 50)
    # The 10 newest episodes score highest → rank 1 is the newest; every surviving episode is in the top 10.
    assert figures.top10_mass == pytest.approx(1.0)
    assert 0 < figures.mean_age <= 52


def test_scores_that_equal_the_movement_separate_it_perfectly() -> None:
    def moved_score(obs: np.ndarray) -> np.ndarray:  # the episode's step t moved iff t < moved_counts[episode]
        return (obs[:, 1] < np.array(moved)[obs[:, 0].astype(int)]).astype(np.float64)

    moved = [0, 2, 5, 0, 1]
    figures = replay_diagnostics(filled_buffer(moved, prioritization="rank", score_fn=moved_score), STEP / 2)
    assert figures.score_moved_roc_auc == pytest.approx(1.0)
    assert figures.score_moved_spearman == pytest.approx(1.0)


def test_goal_rise_against_the_construction_with_wrap_around() -> None:
    # Episode k's goal rises by STEP in each of its first moved_counts[k] steps; 52 cells keep the newest 10 episodes.
    moved_counts = [k % 6 for k in range(23)]
    buffer = filled_buffer(moved_counts, buffer_size=52, prioritization="rank", score_fn=lambda obs: obs[:, 0])
    table = buffer.episode_scores()
    episode_ids = buffer.observations["observation"][table.start_rows, table.env_indices, 0].astype(int)
    expected = STEP * np.array([moved_counts[k] for k in episode_ids], dtype=np.float64)
    np.testing.assert_allclose(episode_goal_rise(buffer), expected, atol=1e-6)
    np.testing.assert_allclose(episode_goal_rise(buffer, axis=0), expected, atol=1e-6)


def test_goal_rise_replay_mass_against_closed_form() -> None:
    moved_counts = [0, 4, 5, 1, 0, 3, 0, 0, 2, 0, 5, 0, 1, 0, 0, 4, 0, 0, 0, 2]
    buffer = filled_buffer(moved_counts, buffer_size=200, prioritization="rank", score_fn=lambda obs: obs[:, 0] % 7)
    scores = np.array([LENGTH * (k % 7) for k in range(len(moved_counts))], dtype=np.float64)
    ranks = stats.rankdata(-scores, method="average")
    p = (1.0 / ranks) / np.sum(1.0 / ranks)
    risen = np.array(moved_counts) >= 3  # rise 3 * STEP or more
    figures = goal_rise_diagnostics(buffer, rise_threshold=2.5 * STEP)
    assert figures.n_episodes == 20
    assert figures.risen_episode_share == pytest.approx(risen.mean())
    assert figures.uniform_risen_mass == pytest.approx(risen.mean())
    assert figures.replay_risen_mass == pytest.approx(p[risen].sum())
    top = np.argsort(-p, kind="stable")[:2]  # scores 30 (episodes 6, 13): the two most likely episodes
    assert sorted(top) == [6, 13]
    assert figures.top_decile_mass == pytest.approx(p[top].sum())
    assert figures.top_decile_risen_share == pytest.approx(risen[top].mean())

    uniform = goal_rise_diagnostics(filled_buffer(moved_counts, buffer_size=200, cls=HerReplayBuffer), 2.5 * STEP)
    assert uniform.replay_risen_mass == pytest.approx(risen.mean())
    assert uniform.top_decile_mass == pytest.approx(0.1)


def test_goal_rise_bad_input() -> None:
    buffer = filled_buffer([1, 2])
    with pytest.raises(ValueError, match="axis 1 is out of range for a 1-dim"):
        episode_goal_rise(buffer, axis=1)
    with pytest.raises(ValueError, match="rise_threshold"):
        goal_rise_diagnostics(buffer, rise_threshold=0.0)
    with pytest.raises(TypeError, match="HerReplayBuffer"):
        episode_goal_rise(object())  # type: ignore[arg-type]
    empty = filled_buffer([])
    assert episode_goal_rise(empty).shape == (0,)
    with pytest.raises(ValueError, match="no finished episode"):
        goal_rise_diagnostics(empty)


ACTIONS = [1.0, -1.0, 0.9995, -0.5, 0.25]  # step t of every episode, scaled by the episode's factor below


def _action(episode: int, t: int) -> float:
    return ACTIONS[t] * (1.0 if episode % 2 == 0 else 0.5)  # odd episodes never reach a bound


@pytest.mark.parametrize("cls", [CAIHerReplayBuffer, HerReplayBuffer])
def test_action_saturation_against_brute_force_with_wrap_around(cls: type) -> None:
    n_episodes, buffer_size = 7, 3 * LENGTH + 2  # the buffer keeps only the newest 3 whole episodes
    buffer = filled_buffer([0] * n_episodes, buffer_size=buffer_size, cls=cls, action_fn=_action)
    surviving = [4, 5, 6]

    def brute(episodes: list[int], tolerance: float) -> tuple[float, float]:
        values = np.abs([_action(k, t) for k in episodes for t in range(LENGTH)], dtype=np.float64)
        return float(np.mean(values >= 1.0 - tolerance)), float(values.mean())

    for newest, episodes in ((None, surviving), (2, [5, 6]), (1, [6]), (10, surviving)):
        for tolerance in (1e-3, 1e-4):
            result = action_saturation(buffer, newest_episodes=newest, tolerance=tolerance)
            assert result.n_transitions == LENGTH * len(episodes)
            share, mean_abs = brute(episodes, tolerance)
            assert result.bound_share == pytest.approx(share) and result.mean_abs_action == pytest.approx(mean_abs, abs=1e-6)
    # Even episodes: 2 of 5 components at exactly ±1 and a third at 0.9995 (within 1e-3, outside 1e-4).
    assert action_saturation(buffer, newest_episodes=1, tolerance=1e-3).bound_share == pytest.approx(3 / 5)
    assert action_saturation(buffer, newest_episodes=1, tolerance=1e-4).bound_share == pytest.approx(2 / 5)
    assert action_saturation(buffer, newest_episodes=2).bound_share == pytest.approx(3 / 10)


def test_bad_input_errors() -> None:
    buffer = filled_buffer([1, 0])
    with pytest.raises(ValueError, match="threshold"):
        moved_steps(buffer, 0.0)
    with pytest.raises(ValueError, match="threshold"):
        replay_diagnostics(buffer, float("nan"))
    plain = ReplayBuffer(10, spaces.Box(-1, 1, (2,)), spaces.Box(-1, 1, (1,)))
    with pytest.raises(TypeError, match="HerReplayBuffer"):
        moved_steps(plain)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="no finished episode"):
        replay_diagnostics(filled_buffer([]))
    with pytest.raises(ValueError, match="no finished episode"):
        action_saturation(filled_buffer([]))
    with pytest.raises(TypeError, match="HerReplayBuffer"):
        action_saturation(plain)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="tolerance"):
        action_saturation(buffer, tolerance=1.0)
    with pytest.raises(ValueError, match="newest_episodes"):
        action_saturation(buffer, newest_episodes=0)


def test_script_writes_table_json_and_plot(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: Any) -> None:
    script = load_benchmark("replay_diagnostics")
    buffers = {
        "Env_cai_s0": filled_buffer([0, 3, 1, 0], prioritization="rank", score_fn=lambda o: o[:, 1]),
        "Env_her_s0": filled_buffer([0, 3, 1, 0], cls=HerReplayBuffer, action_fn=_action),
    }
    for name, buffer in buffers.items():
        (tmp_path / name / "checkpoint").mkdir(parents=True)
        save_to_pkl(tmp_path / name / "checkpoint" / "replay_buffer.pkl", buffer)
        (tmp_path / name / "checkpoint" / "state.json").write_text(json.dumps({"episodes_done": 4}))
    (tmp_path / "no_checkpoint").mkdir()
    out_json, out_png = tmp_path / "out.json", tmp_path / "out.png"
    argv = ["replay_diagnostics.py", *[str(p) for p in sorted(tmp_path.iterdir())], "--json", str(out_json)]
    thresholds = ["--moved-threshold", str(STEP / 2), "--rise-threshold", str(2.5 * STEP)]
    monkeypatch.setattr(sys, "argv", [*argv, "--plot", str(out_png), *thresholds])
    script.main()
    written = json.loads(out_json.read_text())
    assert sorted(written) == ["Env_cai_s0", "Env_her_s0"]
    for name, buffer in buffers.items():
        expected = replay_diagnostics(buffer, STEP / 2).as_dict()
        assert written[name]["episodes_done"] == 4
        for key, value in expected.items():
            assert written[name][key] == pytest.approx(value, nan_ok=True), key
        for prefix, newest in (("actions_", None), ("newest_actions_", script.NEWEST_EPISODES)):
            for key, value in action_saturation(buffer, newest_episodes=newest).as_dict().items():
                assert written[name][prefix + key] == pytest.approx(value), prefix + key
        for key, value in goal_rise_diagnostics(buffer, 2.5 * STEP).as_dict().items():
            assert written[name]["rise_" + key] == pytest.approx(value, nan_ok=True), "rise_" + key
    # One of the four episodes rose by 3 steps (the threshold is 2.5 steps).
    assert written["Env_her_s0"]["rise_replay_risen_mass"] == pytest.approx(0.25)
    # Env_her_s0's even episodes 0 and 2 have 3 of 5 actions at a bound, the odd ones none.
    assert written["Env_her_s0"]["actions_bound_share"] == pytest.approx(6 / 20)
    assert out_png.stat().st_size > 1000
    assert "| Env_her_s0 | 4 | 0.200 | 0.200 | 1.0× |" in capsys.readouterr().out
