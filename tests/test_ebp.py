"""Energy-based prioritization (sb3_cai.ebp): the energy of a hand-computed trajectory, the buffer's energies and
sampling frequencies (chi-square) across wrap-around with two envs, HER relabeling unchanged, Δt from the env, the
configuration, and a resumed run that keeps the energies."""

import pickle
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from helpers import TINY_RUN_OVERRIDES
from scipy import stats
from stable_baselines3.common.vec_env import DummyVecEnv

import envs  # noqa: F401  (registers OneDSlide-v0)
from sb3_cai import training
from sb3_cai.config import ConfigError, parse_overrides
from sb3_cai.ebp import EnergyHerReplayBuffer, env_delta_t, transition_energies
from sb3_cai.presets import make_config


def test_energy_of_a_hand_computed_trajectory() -> None:
    # Δt 0.04: a push of 2 cm (v = 0.5 m/s), a lift of 1 cm (v = 0.25 m/s), then rest at 1 cm height.
    positions = np.array([[0.0, 0.0, 0.0], [0.02, 0.0, 0.0], [0.02, 0.0, 0.01], [0.02, 0.0, 0.01]])
    # E_1 = ½·0.5² = 0.125; E_2 = 9.81·0.01 + ½·0.25² = 0.0981 + 0.03125 = 0.12935; E_3 = 0.0981.
    # Transitions: E_1, E_2 − E_1 = 0.00435, E_3 − E_2 = −0.03125 -> 0.
    energies = transition_energies(positions, delta_t=0.04)
    np.testing.assert_allclose(energies, [0.125, 0.00435, 0.0], atol=1e-12)
    assert energies.sum() == pytest.approx(0.12935)
    # A fast move (v = 2.5 m/s, ½·v² = 3.125) is clipped to 0.5; a lower clip clips the first entry too.
    fast = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]])
    assert transition_energies(fast, 0.04).tolist() == [0.5]
    assert transition_energies(positions, 0.04, clip_energy=0.1)[0] == pytest.approx(0.1)
    # Mass and gravity scale the terms; below the start height the potential is negative.
    # m = 2: E_1 = 0.25, E_2 = 2·0.0981 + 0.0625 = 0.2587, E_3 = 0.1962; with g = 0 only the first entry is left.
    np.testing.assert_allclose(transition_energies(positions, 0.04, mass=2.0), [0.25, 0.0087, 0.0], atol=1e-12)
    np.testing.assert_allclose(transition_energies(positions, 0.04, g=0.0, mass=2.0), [0.25, 0.0, 0.0], atol=1e-12)
    down = np.array([[0.0, 0.0, 0.1], [0.0, 0.0, 0.1], [0.0, 0.0, 0.05]])
    # E_1 = 0 (at rest), E_2 = ½·1.25² − 9.81·0.05 = 0.78125 − 0.4905 = 0.29075: the fall's speed, less the height lost.
    assert transition_energies(down, 0.04).tolist() == [0.0, pytest.approx(0.29075)]
    # A 1-D goal has no height: kinetic energy only.
    np.testing.assert_allclose(transition_energies(np.array([[0.0], [0.01]]), 0.1), [0.005])


class PositionGoalEnv(gym.Env):
    """Spaces and compute_reward of a goal env whose achieved goal is a 3-D position; the tests add() to the buffer."""

    observation_space = spaces.Dict(
        {
            "observation": spaces.Box(-np.inf, np.inf, shape=(3,), dtype=np.float32),
            "achieved_goal": spaces.Box(-np.inf, np.inf, shape=(3,), dtype=np.float32),
            "desired_goal": spaces.Box(-np.inf, np.inf, shape=(3,), dtype=np.float32),
        }
    )
    action_space = spaces.Box(-1, 1, shape=(1,), dtype=np.float32)
    dt = 0.04

    def compute_reward(self, achieved_goal: np.ndarray, desired_goal: np.ndarray, _info: Any) -> np.ndarray:
        return -(np.linalg.norm(np.asarray(achieved_goal) - desired_goal, axis=-1) > 0.05).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:  # pragma: no cover
        return self.observation_space.sample(), {}

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:  # pragma: no cover
        return self.observation_space.sample(), 0.0, False, False, {}


def ebp_buffer(buffer_size: int = 400, n_envs: int = 1, **kwargs: Any) -> EnergyHerReplayBuffer:
    venv = DummyVecEnv([PositionGoalEnv for _ in range(n_envs)])
    space, action = PositionGoalEnv.observation_space, PositionGoalEnv.action_space
    return EnergyHerReplayBuffer(buffer_size, space, action, venv, n_envs=n_envs, **kwargs)


class Trajectories:
    """Episode k of length L moves its object by a random walk whose step size grows with k (so energies differ)."""

    def __init__(self, buffer: EnergyHerReplayBuffer, length: int, seed: int = 0):
        self.buffer, self.length, self.rng = buffer, length, np.random.default_rng(seed)
        self.positions: dict[int, np.ndarray] = {}
        n = buffer.n_envs
        self.episode, self.t, self.next_id = np.arange(n), np.zeros(n, dtype=np.int64), n
        for k in range(n):
            self._new(k)

    def _new(self, k: int) -> None:
        scale = 0.002 * (1 + k % 7)
        steps = self.rng.normal(scale=scale, size=(self.length, 3))
        start = np.array([1.0, 0.7, 0.42])
        self.positions[k] = start + np.concatenate((np.zeros((1, 3)), np.cumsum(steps, axis=0)))

    def step(self, n_steps: int) -> None:
        n = self.buffer.n_envs
        for _ in range(n_steps):
            ag = np.stack([self.positions[int(k)][t] for k, t in zip(self.episode, self.t, strict=True)])
            next_ag = np.stack([self.positions[int(k)][t + 1] for k, t in zip(self.episode, self.t, strict=True)])
            ids = np.stack([self.episode, self.t, np.arange(n)], axis=1).astype(np.float32)
            goal = np.zeros((n, 3), dtype=np.float32)
            obs = {"observation": ids, "achieved_goal": ag.astype(np.float32), "desired_goal": goal}
            next_obs = {
                "observation": ids + np.array([0, 1, 0], np.float32),
                "achieved_goal": next_ag.astype(np.float32),
                "desired_goal": goal,
            }
            done = self.t + 1 >= self.length
            self.buffer.add(obs, next_obs, np.zeros((n, 1), np.float32), np.zeros(n, np.float32), done, [{}] * n)
            self.t += 1
            for e in np.flatnonzero(done):
                self.episode[e], self.t[e] = self.next_id, 0
                self._new(self.next_id)
                self.next_id += 1

    def energies(self, k: int) -> np.ndarray:
        # The buffer stores float32 goals: compute from the same float32 positions.
        return transition_energies(self.positions[k].astype(np.float32), 0.04)


@pytest.mark.parametrize("n_envs", [1, 2])
def test_buffer_energies_and_sampling_frequencies(n_envs: int) -> None:
    np.random.seed(0)
    length = 10
    buffer = ebp_buffer(buffer_size=233 * n_envs, n_envs=n_envs)  # 233 rows: wraps around in the middle of an episode
    assert buffer.delta_t == 0.04  # read from the env's dt
    walks = Trajectories(buffer, length)
    walks.step(37 * length + 4)
    assert buffer.full
    table = buffer.episode_scores()
    ids = buffer.observations["observation"][table.start_rows, table.env_indices, 0].astype(int)
    for k, start, env_idx, score in zip(ids, table.start_rows, table.env_indices, table.scores, strict=True):
        rows = (start + np.arange(length)) % buffer.buffer_size
        np.testing.assert_allclose(buffer.transition_scores[rows, env_idx], walks.energies(k), rtol=1e-5, atol=1e-7)
        assert score == pytest.approx(walks.energies(k).sum(), rel=1e-5)
    # Episodes in proportion to their energy (+ the proportional mode's 1e-6).
    expected = (np.maximum(table.scores, 0) + 1e-6) / (np.maximum(table.scores, 0) + 1e-6).sum()
    np.testing.assert_allclose(buffer.episode_priorities(), expected, rtol=1e-9)
    samples = np.concatenate([buffer.sample(512).observations["observation"][:, 0].numpy() for _ in range(60)]).astype(int)
    position = {int(k): i for i, k in enumerate(ids)}
    assert set(samples.tolist()) <= set(position)  # never an unfinished or overwritten episode
    counts = np.bincount([position[int(k)] for k in samples], minlength=len(ids))
    assert stats.chisquare(counts, expected * counts.sum()).pvalue > 1e-3
    uniform = np.full(len(ids), counts.sum() / len(ids))
    assert stats.chisquare(counts, uniform).pvalue < 1e-12  # the test has power


def test_her_relabeling_is_unchanged() -> None:
    np.random.seed(1)
    length = 8
    buffer = ebp_buffer(n_sampled_goal=4)
    walks = Trajectories(buffer, length)
    walks.step(5 * length)
    batch = buffer.sample(400)
    n_real = 400 - int(buffer.her_ratio * 400)
    obs = batch.observations["observation"].numpy().astype(int)
    goals = batch.observations["desired_goal"].numpy()
    for (k, t, _), goal in zip(obs[n_real:], goals[n_real:], strict=True):
        # "future": the achieved goal after one of the steps t .. L−1 of the sample's own episode.
        futures = walks.positions[k][t + 1 :].astype(np.float32)
        assert np.any(np.all(futures == goal, axis=1))
    assert (goals[:n_real] == 0).all()  # real samples keep their goal


def test_delta_t_from_the_env_or_a_setting() -> None:
    class NoDt(PositionGoalEnv):
        dt = None  # type: ignore[assignment]

    with pytest.raises(ValueError, match="has no attribute 'dt'"):
        env_delta_t(DummyVecEnv([NoDt]))
    buffer = ebp_buffer(delta_t=0.5)
    assert buffer.delta_t == 0.5
    with pytest.raises(ValueError, match="ebp_clip must be > 0"):
        ebp_buffer(clip_energy=0.0)
    with pytest.raises(TypeError, match="takes no score_fn"):
        buffer.set_score_fn(lambda obs: obs[:, 0])


def test_one_d_slide_has_no_dt_and_the_preset_gives_it() -> None:
    venv = DummyVecEnv([lambda: gym.make("OneDSlide-v0")])
    with pytest.raises(ValueError, match="has no attribute 'dt'"):
        env_delta_t(venv)
    assert make_config("her-ebp", "OneDSlide-v0")["replay"]["ebp_delta_t"] == 0.1
    assert make_config("her-ebp", "FetchPush-v4")["replay"]["ebp_delta_t"] is None  # the env's dt, 0.04
    with pytest.raises(ConfigError, match="replaces the CAI components"):
        make_config("cai-bonus", "FetchPush-v4", {"replay": {"prioritization": "ebp"}})
    with pytest.raises(ConfigError, match="must be null or a finite number > 0"):
        make_config("her-ebp", "FetchPush-v4", {"replay": {"ebp_delta_t": -1}})


def test_pickle_keeps_the_energies() -> None:
    np.random.seed(2)
    buffer = ebp_buffer(n_envs=2)
    Trajectories(buffer, 6).step(40)
    copy = pickle.loads(pickle.dumps(buffer))
    np.testing.assert_array_equal(copy.transition_scores, buffer.transition_scores)
    np.testing.assert_array_equal(copy.episode_priorities(), buffer.episode_priorities())
    assert copy.delta_t == buffer.delta_t == 0.04


def _config(episodes: int) -> dict[str, Any]:
    config = make_config("her-ebp", "OneDSlide-v0", parse_overrides([*TINY_RUN_OVERRIDES, "torch_threads=1"]))
    config["episodes"], config["progress_bar"] = episodes, False
    return config


def test_a_resumed_ebp_run_keeps_the_energies(tmp_path: Path) -> None:
    straight = training.train(_config(20), log_dir=tmp_path / "straight", verbose=0)
    resumed = training.train(_config(10), log_dir=tmp_path / "resumed", verbose=0)
    training.resume(resumed, episodes=20, progress_bar=False, verbose=0)
    buffers = []
    for run in (straight, resumed):
        with open(run / "checkpoint" / "replay_buffer.pkl", "rb") as file:
            buffers.append(pickle.load(file))
    a, b = buffers
    assert isinstance(a, EnergyHerReplayBuffer) and a.delta_t == 0.1
    assert a.n_episodes == 20 and np.count_nonzero(a.episode_scores().scores > 0) > 5
    np.testing.assert_array_equal(a.transition_scores, b.transition_scores)
    np.testing.assert_array_equal(a.episode_priorities(), b.episode_priorities())
