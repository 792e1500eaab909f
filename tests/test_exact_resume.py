"""A resumed run is the uninterrupted run: same evaluations, weights and replay buffer, bit for bit.

Also the pieces that make it so (``sb3_cai.random_state``) and what happens where exactness cannot be had.
"""

import csv
import io
import json
import pickle
import random
import warnings
import zipfile
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from helpers import TINY_RUN_OVERRIDES, rewrite_part
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

import envs  # noqa: F401  (registers OneDSlide-v0)
from sb3_cai import checkpoints, training
from sb3_cai.config import RunError, parse_overrides
from sb3_cai.presets import make_config
from sb3_cai.random_state import (
    ResetRecorder,
    capture_global_random_state,
    generator_state,
    observations_equal,
    replay_vec_env_reset,
    restore_global_random_state,
    set_generator_state,
    vec_env_reset_records,
)


def _config(preset: str, env_id: str, episodes: int, *extra: str) -> dict[str, Any]:
    config = make_config(preset, env_id, parse_overrides([*TINY_RUN_OVERRIDES, "torch_threads=1", *extra]))
    config["episodes"], config["progress_bar"] = episodes, False
    return config


def _results(run_dir: Path) -> list[list[str]]:
    """results.csv without the wall-clock column."""
    with open(run_dir / "results.csv") as file:
        return [row[:4] for row in csv.reader(file)]


def _policy(run_dir: Path) -> dict[str, th.Tensor]:
    with zipfile.ZipFile(run_dir / "checkpoint" / "model.zip") as archive:
        return th.load(io.BytesIO(archive.read("policy.pth")), weights_only=True)


def _buffer(run_dir: Path) -> Any:
    with open(run_dir / "checkpoint" / "replay_buffer.pkl", "rb") as file:
        return pickle.load(file)


def _train_both_ways(tmp_path: Path, preset: str, env_id: str, total: int, cut: int, *extra: str) -> tuple[Path, Path]:
    """One run of ``total`` episodes; one of ``cut`` episodes resumed (in the same process) to ``total``."""
    straight = training.train(_config(preset, env_id, total, *extra), log_dir=tmp_path / "straight", verbose=0)
    resumed = training.train(_config(preset, env_id, cut, *extra), log_dir=tmp_path / "resumed", verbose=0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        training.resume(resumed, episodes=total, progress_bar=False, verbose=0)
    messages = [str(w.message) for w in caught]
    assert not [m for m in messages if "truncated" in m or "replayed" in m], messages
    return straight, resumed


def _assert_same_run(straight: Path, resumed: Path, cai: bool) -> None:
    assert _results(resumed) == _results(straight)
    first, second = _policy(straight), _policy(resumed)
    assert first.keys() == second.keys()
    for key in first:
        assert th.equal(first[key], second[key]), key
    buffer_a, buffer_b = _buffer(straight), _buffer(resumed)
    assert buffer_a.pos == buffer_b.pos > 0
    for key in buffer_a.observations:
        np.testing.assert_array_equal(buffer_a.observations[key], buffer_b.observations[key])
    np.testing.assert_array_equal(buffer_a.actions, buffer_b.actions)
    if cai:
        np.testing.assert_array_equal(buffer_a.transition_scores, buffer_b.transition_scores)
        model_a = th.load(straight / "checkpoint" / "cai_model.pt", weights_only=True)["model_state"]
        model_b = th.load(resumed / "checkpoint" / "cai_model.pt", weights_only=True)["model_state"]
        for key in model_a:
            assert th.equal(model_a[key], model_b[key]), key


def test_resumed_cai_all_run_is_the_uninterrupted_run(tmp_path: Path) -> None:
    """cai-all draws from every stream: HER and prioritized sampling, action noise, env resets, evaluation resets,
    the scorer's candidates (bonus, rescoring, diagnostics), the trainer's minibatches, active exploration."""
    straight, resumed = _train_both_ways(tmp_path, "cai-all", "OneDSlide-v0", 30, 20)
    _assert_same_run(straight, resumed, cai=True)
    # Without the fix the two runs part at the first round after the cut; make sure the test spans one.
    assert json.loads((resumed / "checkpoint" / "state.json").read_text())["episodes_done"] == 30


def test_resumed_sac_run_with_two_subprocess_envs_is_the_uninterrupted_run(tmp_path: Path) -> None:
    """SAC samples its actions from torch's generator; two sub-envs run in subprocesses (SubprocVecEnv)."""
    straight, resumed = _train_both_ways(tmp_path, "cai-prio", "OneDSlide-v0", 30, 20, "n_envs=2", "algo=sac")
    _assert_same_run(straight, resumed, cai=True)


@pytest.mark.slow
def test_resumed_fetch_run_is_the_uninterrupted_run(tmp_path: Path) -> None:
    straight, resumed = _train_both_ways(tmp_path, "cai-all", "FetchPush-v4", 30, 20)
    _assert_same_run(straight, resumed, cai=True)


def test_checkpoint_without_its_random_state_is_an_error(tmp_path: Path) -> None:
    """Without ``random_state.json`` a resumed run would draw new random numbers: refused, not resumed inexactly."""
    run_dir = training.train(_config("her", "OneDSlide-v0", 10), log_dir=tmp_path, verbose=0)
    (run_dir / "checkpoint" / checkpoints.RANDOM_STATE_FILE).unlink()
    with pytest.raises(RunError, match=r"random_state\.json' is missing"):
        training.resume(run_dir, episodes=20, progress_bar=False, verbose=0)


@pytest.mark.parametrize("content", ["{not json", "[1, 2]", '{"global": {}}'])
def test_corrupt_random_state_is_an_error(tmp_path: Path, content: str) -> None:
    """Damaged (the manifest's checksum) or written so (the manifest rewritten to match): both refused."""
    run_dir = training.train(_config("her", "OneDSlide-v0", 10), log_dir=tmp_path, verbose=0)
    path = run_dir / "checkpoint" / checkpoints.RANDOM_STATE_FILE
    path.write_text(content)
    with pytest.raises(RunError, match=r"random_state\.json' does not match its checksum|random_state\.json' has"):
        training.resume(run_dir, episodes=20, progress_bar=False, verbose=0)
    rewrite_part(run_dir / "checkpoint", checkpoints.RANDOM_STATE_FILE, content.encode())
    with pytest.raises(RunError, match=r"Corrupt random state .*random_state\.json"):
        training.resume(run_dir, episodes=20, progress_bar=False, verbose=0)


# ------------------------------------------------------------------------------------------- sb3_cai.random_state


def test_global_random_state_round_trip_through_json() -> None:
    state = json.loads(json.dumps(capture_global_random_state()))
    first = (np.random.random(5), [random.random() for _ in range(5)], th.rand(5))
    np.random.random(7), random.random(), th.rand(3)  # move every stream on
    restore_global_random_state(state)
    second = (np.random.random(5), [random.random() for _ in range(5)], th.rand(5))
    np.testing.assert_array_equal(first[0], second[0])
    assert first[1] == second[1]
    assert th.equal(first[2], second[2])


def test_generator_state_round_trip_and_wrong_kind() -> None:
    rng = np.random.default_rng(3)
    rng.random(4)
    saved = json.loads(json.dumps(generator_state(rng)))
    expected = rng.random(6)
    set_generator_state(rng, saved)
    np.testing.assert_array_equal(rng.random(6), expected)
    with pytest.raises(ValueError, match="MT19937"):
        set_generator_state(rng, generator_state(np.random.Generator(np.random.MT19937(0))))


@pytest.mark.parametrize("env_id", ["OneDSlide-v0", "FetchPickAndPlace-v4"])
def test_reset_recorder_replays_the_last_reset(env_id: str) -> None:
    """A fresh env replays the recorded reset: the same observation, and the same draws afterwards."""
    training.ensure_env_registered(env_id)  # gymnasium-robotics registers its envs only when imported
    recorded = ResetRecorder(gym.make(env_id))
    recorded.reset(seed=5)
    for _ in range(3):
        recorded.step(recorded.action_space.sample())
        expected, _ = recorded.reset()
    record = json.loads(json.dumps(recorded.last_reset))
    fresh = ResetRecorder(gym.make(env_id))
    fresh.reset(seed=123)  # another seed: only the record decides
    fresh.prepare_replay(record)
    obs, _ = fresh.reset()
    assert observations_equal(obs, expected)
    assert observations_equal(fresh.reset()[0], recorded.reset()[0])  # the generators agree from there on


def test_reset_recorder_replays_a_seeded_reset() -> None:
    recorded = ResetRecorder(gym.make("OneDSlide-v0"))
    expected, _ = recorded.reset(seed=11)
    fresh = ResetRecorder(gym.make("OneDSlide-v0"))
    fresh.reset(seed=0)
    fresh.prepare_replay(recorded.last_reset)  # type: ignore[arg-type]
    assert observations_equal(fresh.reset()[0], expected)


def test_replay_vec_env_reset_needs_one_record_per_env() -> None:
    venv = DummyVecEnv([lambda: ResetRecorder(gym.make("OneDSlide-v0"))] * 2)
    venv.reset()
    records = vec_env_reset_records(venv)
    assert records is not None and len(records) == 2
    with pytest.raises(ValueError, match="one reset record per sub-env"):
        replay_vec_env_reset(venv, records[:1])
    assert vec_env_reset_records(DummyVecEnv([lambda: gym.make("OneDSlide-v0")])) is None  # no recorders


class _GlobalRandomStart(gym.Env):
    """An env whose reset draws from NumPy's global RNG instead of ``np_random``: not replayable."""

    observation_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
    action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        return np.random.uniform(-1, 1, size=2).astype(np.float32), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        return np.zeros(2, dtype=np.float32), 0.0, False, False, {}


class _AgentStub:
    def __init__(self, venv: VecNormalize, last_original_obs: np.ndarray) -> None:
        self._venv = venv
        self._last_original_obs = last_original_obs
        self._last_obs: np.ndarray | None = venv.normalize_obs(last_original_obs)

    def get_vec_normalize_env(self) -> VecNormalize:
        return self._venv


def test_an_env_that_cannot_replay_its_reset_starts_a_new_episode_with_a_warning() -> None:
    def make() -> VecNormalize:
        return VecNormalize(DummyVecEnv([lambda: ResetRecorder(_GlobalRandomStart())]), norm_reward=False)

    recorded = make()
    recorded.seed(0)
    recorded.reset()
    recorded.reset()
    state = {"train_env_resets": vec_env_reset_records(recorded)}
    agent = _AgentStub(make(), recorded.get_original_obs())
    with pytest.warns(UserWarning, match="could not be replayed exactly"):
        training._continue_episode_start(agent, agent._venv, state)  # type: ignore[arg-type]
    assert agent._last_obs is None  # SB3 resets the env at the start of learn()


def test_label_diagnostics_leave_the_scorers_generator_as_it_was() -> None:
    """Scoring the labelled window (ROC-AUC / AP after each round) must not change what training draws next."""
    from sb3_cai import CAIModel, CAIModelTrainingCallback, CAIScorer
    from sb3_cai.callbacks import CAIDiagnosticsCallback

    model = CAIModel(3, 2, 1, hidden_sizes=(8, 8))
    scorer = CAIScorer(model, spaces.Box(-1.0, 1.0, (2,), np.float32), n_actions=4, seed=0)
    callback = CAIDiagnosticsCallback(CAIModelTrainingCallback(scorer=scorer, seed=0))
    rng = np.random.default_rng(1)
    for index in range(20):
        callback._labelled_obs.append(rng.normal(size=3).astype(np.float32))
        callback._labels.append(index % 3 == 0)
    before = generator_state(scorer.rng)
    metrics = callback._label_metrics()
    assert set(metrics) == {"roc_auc", "average_precision"} and 0.0 <= metrics["roc_auc"] <= 1.0
    assert generator_state(scorer.rng) == before
    assert scorer.rng.random() == np.random.default_rng(0).random()  # the scorer has drawn nothing yet


def test_run_stopped_at_success_and_resumed_is_the_uninterrupted_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A run that ``eval.stop_at_success`` ended, resumed once the threshold is lifted, continues exactly: its last
    checkpoint holds the stopping episode's last transition and gradient updates."""
    from sb3_cai import evaluation

    def scripted(rates: list[float]) -> Any:
        script = iter(rates)
        return lambda model, env, n_episodes: (next(script), -1.0)

    monkeypatch.setattr(evaluation, "evaluate_final_success", scripted([0.1, 0.9, 0.2]))
    straight = training.train(_config("cai-prio", "OneDSlide-v0", 30), log_dir=tmp_path / "straight", verbose=0)
    monkeypatch.setattr(evaluation, "evaluate_final_success", scripted([0.1, 0.9, 0.2]))
    stopped = training.train(
        _config("cai-prio", "OneDSlide-v0", 30, "eval.stop_at_success=0.8"), log_dir=tmp_path / "stopped", verbose=0
    )
    state = json.loads((stopped / "checkpoint" / "state.json").read_text())
    assert state["episodes_done"] == 20 and state["num_timesteps"] == 20 * 30
    assert state[training.STOPPED_KEY] == {"success_rate": 0.8, "episode": 20}
    config = (stopped / training.CONFIG_FILE).read_text().replace("stop_at_success: 0.8", "stop_at_success: null")
    (stopped / training.CONFIG_FILE).write_text(config)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        training.resume(stopped, progress_bar=False, verbose=0)
    assert not [w for w in caught if "truncated" in str(w.message) or "replayed" in str(w.message)]
    _assert_same_run(straight, stopped, cai=True)


def test_records_that_do_not_fit_the_env_start_a_new_episode_with_a_warning() -> None:
    venv = VecNormalize(DummyVecEnv([lambda: ResetRecorder(gym.make("OneDSlide-v0"))]), norm_reward=False)
    venv.seed(0)
    venv.reset()
    agent = _AgentStub(venv, venv.get_original_obs())
    with pytest.warns(UserWarning, match="one reset record per sub-env"):
        training._continue_episode_start(agent, venv, {"train_env_resets": [None]})  # type: ignore[arg-type]
    assert agent._last_obs is None
