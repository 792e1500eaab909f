"""Tests of CAIModelTrainingCallback and its schedule: rounds, rescoring, logging, ROC-AUC, save/load/resume."""

import copy
import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import DDPG, HerReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.envs import BitFlippingEnv
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_cai.buffers import CAIHerReplayBuffer
from sb3_cai.callbacks import CAIDiagnosticsCallback, CAIModelTrainingCallback
from sb3_cai.influence.model import CAIModel
from sb3_cai.influence.scorer import CAIScorer
from sb3_cai.influence.trainer import CAIModelTrainer, RoundSettings
from sb3_cai.schedule import CAITrainingSchedule, TrainingPhase

REPO = Path(__file__).resolve().parents[1]
# Loading a buffer saved mid-episode truncates that episode: expected here.
pytestmark = pytest.mark.filterwarnings("ignore:The last trajectory in the replay buffer will be truncated")

N_BITS = 4
MAX_STEPS = 8


def tiny_schedule(**kwargs: Any) -> CAITrainingSchedule:
    """Rounds every 4 episodes, 20 minibatches of 64; the recent-share phase from episode 8 on."""
    defaults: dict[str, Any] = dict(
        phases=[(0, 20, 0.0), (8, 20, 0.25)], first_round=4, train_every=4, end=None, batch_size=64, recent_episodes=2
    )
    defaults.update(kwargs)
    return CAITrainingSchedule(**defaults)


class FixedCandidateScorer(CAIScorer):
    """A CAIScorer whose K actions are the same fixed set for every state, so that scores are deterministic."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._fixed = np.random.default_rng(123).uniform(-1, 1, size=(self.n_actions, self.action_dim)).astype(np.float32)

    def sample_actions(self, n_states: int) -> np.ndarray:
        return np.broadcast_to(self._fixed, (int(n_states), *self._fixed.shape)).copy()


def make_vec_env(n_envs: int = 1, wrapper: type[gym.Wrapper] | None = None) -> DummyVecEnv:
    def make() -> gym.Env:
        env: gym.Env = BitFlippingEnv(n_bits=N_BITS, continuous=True, max_steps=MAX_STEPS)
        return wrapper(env) if wrapper is not None else env

    return DummyVecEnv([make] * n_envs)


def make_ddpg(env: Any, n_envs: int = 1, seed: int = 0, **kwargs: Any) -> DDPG:
    defaults: dict[str, Any] = dict(
        replay_buffer_class=CAIHerReplayBuffer,
        learning_starts=2 * MAX_STEPS * n_envs,
        batch_size=32,
        gradient_steps=1,
        train_freq=1,
        policy_kwargs=dict(net_arch=[32]),
        seed=seed,
    )
    defaults.update(kwargs)
    return DDPG("MultiInputPolicy", env, **defaults)


def with_round_settings(kwargs: dict[str, Any]) -> dict[str, Any]:
    """``kwargs`` with the fields of :class:`RoundSettings` gathered into ``round_settings``."""
    names = {field.name for field in dataclasses.fields(RoundSettings)}
    rounds = {key: kwargs.pop(key) for key in list(kwargs) if key in names}
    return {**kwargs, "round_settings": RoundSettings(**rounds) if rounds else None}


def fixed_scorer_callback(schedule: CAITrainingSchedule | None = None, **kwargs: Any) -> CAIModelTrainingCallback:
    model = CAIModel(N_BITS, N_BITS, N_BITS, hidden_sizes=(32, 32))
    scorer = FixedCandidateScorer(model, gym.spaces.Box(-1, 1, (N_BITS,), np.float32), n_actions=8)
    return CAIModelTrainingCallback(scorer=scorer, schedule=schedule or tiny_schedule(), seed=0, **with_round_settings(kwargs))


def valid_obs_and_scores(buffer: CAIHerReplayBuffer) -> tuple[np.ndarray, np.ndarray]:
    valid = buffer.ep_length > 0
    return buffer.observations["observation"][valid], np.asarray(buffer.transition_scores)[valid]


# ---------------------------------------------------------------------------------------------------- the schedule


@pytest.mark.parametrize(
    "episode_index, n_batches, recent_fraction",
    [
        (0, 40_000, 0.0),
        (199, 40_000, 0.0),
        (200, 10_000, 0.0),
        (299, 10_000, 0.0),
        (1_199, 10_000, 0.0),
        (1_200, 10_000, 0.25),
        (5_199, 10_000, 0.25),
        (5_200, 5_000, 0.25),
        (10_199, 5_000, 0.25),
        (10_200, 0, 0.0),
        (19_999, 0, 0.0),
    ],
)
def test_paper_schedule_table(episode_index: int, n_batches: int, recent_fraction: float) -> None:
    schedule = CAITrainingSchedule.paper()
    assert schedule.n_batches(episode_index) == n_batches
    assert schedule.recent_fraction(episode_index) == pytest.approx(recent_fraction)
    assert schedule.batch_size == 500 and schedule.recent_episodes == 100
    assert (schedule.phase_at(episode_index) is None) == (episode_index >= 10_200)


def test_paper_schedule_round_episodes() -> None:
    schedule = CAITrainingSchedule.paper()
    rounds = schedule.round_episode_indices(1_000)
    assert rounds == [199, 299, 399, 499, 599, 699, 799, 899, 999]
    # Episode counts (finished episodes), one env: the first round when 200 are stored.
    assert not schedule.round_due(198, 199)
    assert schedule.round_due(199, 200)
    assert not schedule.round_due(200, 201)
    assert schedule.round_due(299, 300)
    # Two envs finishing at once cross the threshold without hitting it.
    assert schedule.round_due(199, 201)
    assert not schedule.round_due(201, 203)
    assert schedule.round_due(298, 300)
    assert not schedule.round_due(200, 200)


@pytest.mark.parametrize(
    "before, after, due",
    [(0, 3, False), (3, 4, True), (4, 7, False), (7, 8, True), (6, 9, True), (8, 16, True), (9, 11, False)],
)
def test_tiny_schedule_round_due(before: int, after: int, due: bool) -> None:
    assert tiny_schedule().round_due(before, after) == due


def test_schedule_from_presets_and_dict_round_trip() -> None:
    from sb3_cai.config import PAPER_SCHEDULE

    # The paper's numbers (spec §3), written out: the schema's schedule is the one the default schedule uses.
    paper = CAITrainingSchedule.paper()
    assert paper.phases == (
        TrainingPhase(0, 40_000, 0.0),
        TrainingPhase(200, 10_000, 0.0),
        TrainingPhase(1_200, 10_000, 0.25),
        TrainingPhase(5_200, 5_000, 0.25),
    )
    assert (paper.first_round, paper.train_every, paper.end, paper.batch_size, paper.recent_episodes) == (
        200,
        100,
        10_200,
        500,
        100,
    )
    assert CAITrainingSchedule.from_phases(PAPER_SCHEDULE) == paper
    schedule = tiny_schedule()
    assert CAITrainingSchedule.from_dict(json.loads(json.dumps(schedule.to_dict()))) == schedule
    assert schedule.phases[1] == TrainingPhase(8, 20, 0.25)


@pytest.mark.parametrize(
    "phases, kwargs",
    [
        ([(1, 10, 0.0)], {}),  # does not start at 0
        ([(0, 10, 0.0), (0, 5, 0.0)], {}),  # not increasing
        ([(0, -1, 0.0)], {}),
        ([(0, 10, 1.5)], {}),
        ([(0, 10, 0.0)], {"train_every": 0}),
    ],
)
def test_schedule_rejects_invalid(phases: list, kwargs: dict) -> None:
    with pytest.raises(ValueError):
        CAITrainingSchedule(phases=phases, **kwargs)


# ---------------------------------------------------------------------------------------------------- errors


def test_error_without_cai_buffer() -> None:
    model = DDPG("MultiInputPolicy", make_vec_env(), replay_buffer_class=HerReplayBuffer, learning_starts=20)
    with pytest.raises(TypeError, match="CAIHerReplayBuffer"):
        model.learn(10, callback=CAIModelTrainingCallback())


def test_error_without_goal_observation() -> None:
    model = DDPG("MlpPolicy", "Pendulum-v1", learning_starts=10)
    with pytest.raises(TypeError, match="Dict observation space"):
        model.learn(10, callback=CAIModelTrainingCallback())


@pytest.mark.parametrize("threshold", [0.0, -1e-3, float("nan"), float("inf")])
def test_error_on_bad_moved_threshold(threshold: float) -> None:
    with pytest.raises(ValueError, match="moved_threshold"):
        CAIDiagnosticsCallback(CAIModelTrainingCallback(), moved_threshold=threshold)


def test_error_on_model_env_mismatch() -> None:
    wrong = CAIModel(N_BITS + 1, N_BITS, N_BITS, hidden_sizes=(8,))
    model = make_ddpg(make_vec_env())
    with pytest.raises(ValueError, match="do not match"):
        model.learn(10, callback=CAIModelTrainingCallback(cai_model=wrong))


# ---------------------------------------------------------------------------------------------------- rounds


class RoundSpy(BaseCallback):
    """Wraps the training callback's train_round to record the state around every round."""

    def __init__(self, training: CAIModelTrainingCallback) -> None:
        super().__init__()
        self.training = training
        self.records: list[dict[str, Any]] = []
        inner = training.train_round

        def spied() -> dict[str, float]:
            buffer = training.buffer
            before = np.asarray(buffer.transition_scores).copy()
            metrics = inner()
            obs, scores = valid_obs_and_scores(buffer)
            self.records.append(
                dict(
                    n_episodes=training.n_episodes,
                    buffer_episodes=buffer.n_episodes,
                    before=before[buffer.ep_length > 0],
                    after=scores,
                    expected=training.scorer(obs),  # type: ignore[misc]
                    metrics=metrics,
                )
            )
            return metrics

        training.train_round = spied  # type: ignore[method-assign]

    def _on_step(self) -> bool:
        return True


@pytest.mark.parametrize("n_envs", [1, 2])
def test_rounds_fire_at_schedule_and_rescore(n_envs: int) -> None:
    training = fixed_scorer_callback()
    spy = RoundSpy(training)
    model = make_ddpg(make_vec_env(n_envs), n_envs=n_envs)
    model.learn(30 * MAX_STEPS, callback=[training, spy])
    schedule = training.schedule

    assert training.n_episodes >= 12
    expected_rounds = [t for t in range(schedule.first_round, training.n_episodes + 1, schedule.train_every)]
    # Where the last threshold was crossed only at the very last step, the round may still be pending: it is not.
    assert len(spy.records) == len(expected_rounds) == training.n_rounds
    for threshold, record in zip(expected_rounds, spy.records, strict=True):
        # The round fires when the threshold is reached (several envs can overshoot by at most n_envs - 1) ...
        assert threshold <= record["n_episodes"] <= threshold + n_envs - 1
        # ... after the episode that reached it was stored.
        assert record["buffer_episodes"] == record["n_episodes"]
        # Rescoring: every stored transition now has the new scorer's score.
        np.testing.assert_allclose(record["after"], record["expected"], rtol=1e-5, atol=1e-6)
        assert record["metrics"]["n_rescored"] == record["after"].size
    # The model changed between rounds, so the rescored values differ from those before.
    later = spy.records[-1]
    old = ~np.isnan(later["before"])
    assert old.any() and not np.allclose(later["before"][old], later["after"][old])
    # Between rounds new episodes are scored when stored (the scorer is attached to the buffer).
    assert training.buffer.score_fn is training.scorer
    obs, scores = valid_obs_and_scores(training.buffer)
    np.testing.assert_allclose(scores, training.scorer(obs), rtol=1e-5, atol=1e-6)  # type: ignore[misc]


def test_no_scorer_attached_before_first_round() -> None:
    training = fixed_scorer_callback(schedule=tiny_schedule(first_round=1_000))
    model = make_ddpg(make_vec_env())
    model.learn(10 * MAX_STEPS, callback=training)
    assert training.n_rounds == 0 and training.buffer.score_fn is None and not training.buffer.has_scores


def test_schedule_end_stops_training_and_rescoring() -> None:
    training = fixed_scorer_callback(schedule=tiny_schedule(end=8))
    spy = RoundSpy(training)
    model = make_ddpg(make_vec_env())
    model.learn(30 * MAX_STEPS, callback=[training, spy])
    assert training.n_episodes >= 16
    # Rounds due at 4 and 8 episodes (indices 3 and 7) train; from index 8 on, nothing.
    assert training.n_rounds == 2
    assert [r["metrics"] != {} for r in spy.records] == [True, True] + [False] * (len(spy.records) - 2)


def test_rescore_newest_only() -> None:
    training = fixed_scorer_callback(rescore_newest_only=2, full_rescore_every=8)
    spy = RoundSpy(training)
    model = make_ddpg(make_vec_env())
    model.learn(30 * MAX_STEPS, callback=[training, spy])
    n_rescored = [r["metrics"]["n_rescored"] for r in spy.records]
    sizes = [r["after"].size for r in spy.records]
    # Round 1 is full, round 2 (4 episodes after the full one) rescores 2 episodes, round 3 (8 after) is full again.
    assert n_rescored[0] == sizes[0]
    assert n_rescored[1] <= 2 * MAX_STEPS < sizes[1]
    assert n_rescored[2] == sizes[2]


@pytest.mark.parametrize("n_batches", [20, 200])
def test_early_stopping_holds_out_and_stops(n_batches: int) -> None:
    schedule = tiny_schedule(phases=[(0, n_batches, 0.0), (8, n_batches, 0.25)])
    training = fixed_scorer_callback(
        schedule=schedule, early_stopping=True, validation_every=10, patience=1, min_delta=1e9, holdout_every=3
    )
    model = make_ddpg(make_vec_env())
    model.learn(14 * MAX_STEPS, callback=training)
    metrics = training.last_round_metrics
    # min_delta that no improvement reaches: stops after the second check (the first always improves on inf).
    assert metrics["n_batches"] == 20
    assert np.isfinite(metrics["val_nll"]) and np.isfinite(metrics["val_mse"])


@pytest.mark.parametrize("patience", [1, 3])
def test_validate_first_counts_the_first_check_against_the_model_before_the_round(patience: int) -> None:
    schedule = tiny_schedule(phases=[(0, 200, 0.0), (8, 200, 0.25)])
    n_batches = {}
    for validate_first in (False, True):
        training = fixed_scorer_callback(
            schedule=schedule,
            early_stopping=True,
            validation_every=10,
            validate_first=validate_first,
            patience=patience,
            min_delta=1e9,  # no check ever improves by this much
            holdout_every=3,
        )
        model = make_ddpg(make_vec_env())
        model.learn(14 * MAX_STEPS, callback=training)
        n_batches[validate_first] = training.last_round_metrics["n_batches"]
        assert np.isfinite(training.last_round_metrics["val_nll"])
    # Without it the first check improves on inf, then `patience` bad checks; with it every check is a bad one.
    assert n_batches == {False: 10 * (patience + 1), True: 10 * patience}


def test_validate_first_is_a_config_key() -> None:
    from sb3_cai.components import training_callback_kwargs
    from sb3_cai.config import parse_overrides
    from sb3_cai.presets import make_config

    assert training_callback_kwargs(make_config("cai-prio", "FetchPush-v4"))["round_settings"]["validate_first"] is False
    config = make_config("cai-prio", "FetchPush-v4", parse_overrides(["cai.early_stopping=true", "cai.validate_first=true"]))
    assert CAIModelTrainingCallback(**training_callback_kwargs(config)).round_settings.validate_first is True
    assert training_callback_kwargs(config)["round_settings"]["restore_best"] is False
    config = make_config("cai-prio", "FetchPush-v4", parse_overrides(["cai.early_stopping=true", "cai.restore_best=true"]))
    assert CAIModelTrainingCallback(**training_callback_kwargs(config)).round_settings.restore_best is True


class ScriptedTrainer(CAIModelTrainer):
    """A trainer whose validation NLLs follow a script (the same one in every round) and that keeps a copy of the
    model's state after every training chunk."""

    def __init__(self, model: CAIModel, script: list[float], **kwargs: Any) -> None:
        super().__init__(model, **kwargs)
        self.script = script
        self.checks = 0
        self.chunk_states: list[dict[str, th.Tensor]] = []

    def evaluate(self, obs: np.ndarray, actions: np.ndarray, delta_goal: np.ndarray) -> dict[str, float]:
        real = super().evaluate(obs, actions, delta_goal)
        value = self.script[self.checks % len(self.script)]
        self.checks += 1
        return {"nll": value, "mse": real["mse"]}

    def fit(self, obs: np.ndarray, actions: np.ndarray, delta_goal: np.ndarray, n_batches: int) -> dict[str, float]:
        result = super().fit(obs, actions, delta_goal, n_batches)
        self.chunk_states.append(copy.deepcopy(self.model.state_dict()))
        return result


def scripted_callback(script: list[float], **kwargs: Any) -> CAIModelTrainingCallback:
    model = CAIModel(N_BITS, N_BITS, N_BITS, hidden_sizes=(32, 32))
    scorer = FixedCandidateScorer(model, gym.spaces.Box(-1, 1, (N_BITS,), np.float32), n_actions=8)
    trainer = ScriptedTrainer(model, script, batch_size=64, seed=0)
    schedule = tiny_schedule(phases=[(0, 200, 0.0)])
    settings = dict(early_stopping=True, validation_every=10, validate_first=True, patience=2, holdout_every=3, **kwargs)
    return CAIModelTrainingCallback(
        scorer=scorer, trainer=trainer, schedule=schedule, seed=0, round_settings=RoundSettings(**settings)
    )


def states_equal(a: dict[str, th.Tensor], b: dict[str, th.Tensor]) -> bool:
    return a.keys() == b.keys() and all(th.equal(a[key], b[key]) for key in a)


@pytest.mark.parametrize("restore_best", [False, True])
def test_restore_best_ends_the_round_with_the_best_checks_weights(restore_best: bool) -> None:
    # Checks per round: before (5), after chunk 1 (3, the best), chunks 2 and 3 (4, 4: two bad checks -> stop).
    training = scripted_callback([5.0, 3.0, 4.0, 4.0], restore_best=restore_best)
    make_ddpg(make_vec_env()).learn(10 * MAX_STEPS, callback=training)  # rounds at episodes 4 and 8
    trainer = training.trainer
    assert isinstance(trainer, ScriptedTrainer) and training.n_rounds == 2
    metrics = training.last_round_metrics
    assert metrics["n_batches"] == 30 and len(trainer.chunk_states) == 6
    after_best, after_last = trainer.chunk_states[3], trainer.chunk_states[5]  # the second round's chunks 1 and 3
    assert not states_equal(after_best, after_last)
    assert states_equal(dict(trainer.model.state_dict()), after_best if restore_best else after_last)
    if restore_best:
        assert metrics["val_nll"] == 3.0 and metrics["last_val_nll"] == 4.0
        assert metrics["kept_batches"] == 10 and metrics["model_unchanged"] == 0.0
        assert metrics["n_rescored"] > 0
    else:
        assert metrics["val_nll"] == 4.0 and "kept_batches" not in metrics


def test_restore_best_leaves_a_converged_model_unchanged_and_skips_the_rescore() -> None:
    # No check beats the model before the round: every round ends with the weights it started from.
    training = scripted_callback([3.0, 4.0, 4.0], restore_best=True)
    rescored: list[int] = []
    model = make_ddpg(make_vec_env())

    class RoundWatcher(BaseCallback):
        def _on_step(self) -> bool:
            return True

        def _on_rollout_end(self) -> None:
            if training.n_rounds > len(rescored):
                rescored.append(int(training.last_round_metrics["n_rescored"]))

    start: dict[str, th.Tensor] = copy.deepcopy(training.trainer.model.state_dict())  # type: ignore[union-attr]
    model.learn(10 * MAX_STEPS, callback=[training, RoundWatcher()])
    assert training.n_rounds == 2
    buffer = training.buffer
    stored_scores = np.asarray(buffer.transition_scores).copy()
    metrics = training.last_round_metrics
    assert metrics["model_unchanged"] == 1.0 and metrics["kept_batches"] == 0 and metrics["n_batches"] == 20
    assert states_equal(dict(training.trainer.model.state_dict()), start)  # type: ignore[union-attr]
    # The first round always rescores the whole buffer (it attaches the scorer); the second has nothing to redo.
    assert rescored[0] > 0 and rescored[1] == 0
    assert training.rescored_transitions == rescored[0]
    # The stored scores are still those of the (unchanged) model: rescoring now would not change them.
    buffer.rescore(training.scorer)
    assert np.array_equal(np.asarray(buffer.transition_scores), stored_scores, equal_nan=True)


def test_model_precision_and_fused_adam_are_config_keys_that_reach_the_trainer() -> None:
    from sb3_cai.components import training_callback_kwargs
    from sb3_cai.config import ConfigError, parse_overrides
    from sb3_cai.presets import make_config

    default = training_callback_kwargs(make_config("cai-prio", "FetchPush-v4"))["trainer_kwargs"]
    assert default == {"lr": 8e-4, "precision": "float32", "fused": False}
    overrides = parse_overrides(["cai.model_precision=bfloat16", "cai.model_fused_adam=true"])
    config = make_config("cai-prio", "FetchPush-v4", overrides)
    trainer_kwargs = training_callback_kwargs(config)["trainer_kwargs"]
    assert trainer_kwargs == {"lr": 8e-4, "precision": "bfloat16", "fused": True}
    training = fixed_scorer_callback(trainer_kwargs=trainer_kwargs)
    make_ddpg(make_vec_env()).learn(14 * MAX_STEPS, callback=training)
    assert training.trainer is not None and training.n_rounds >= 1
    assert training.trainer.precision == "bfloat16" and training.trainer.optimizer.param_groups[0]["fused"] is True
    assert np.isfinite(training.last_round_metrics["model_nll"])
    with pytest.raises(ConfigError, match=r"cai\.model_precision"):
        make_config("cai-prio", "FetchPush-v4", parse_overrides(["cai.model_precision=float16"]))


# ---------------------------------------------------------------------------------------------------- logging


def read_json_log(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (path / "progress.json").read_text().splitlines() if line.strip()]


def test_logged_keys_are_finite(tmp_path: Path) -> None:
    training = fixed_scorer_callback()
    model = make_ddpg(make_vec_env())
    model.set_logger(configure(str(tmp_path), ["json", "csv", "tensorboard"]))
    model.learn(16 * MAX_STEPS, callback=[training, CAIDiagnosticsCallback(training)], log_interval=1)
    rows = [row for row in read_json_log(tmp_path) if "cai/model_nll" in row]
    assert rows, "no cai/ metrics were written"
    keys = {
        "cai/model_nll",
        "cai/model_mse",
        "cai/train_seconds",
        "cai/rescore_seconds",
        "cai/n_rescored",
        "cai/round",
        "cai/score_mean",
        "cai/score_p50",
        "cai/score_p90",
        "cai/score_p99",
        "cai/top1pct_priority_mass",
        "cai/goal_moved_share",
        "cai/replay_goal_moved_share",
        "cai/replay_mean_age",
    }
    for row in rows:
        assert keys <= set(row)
        for key in keys:
            assert np.isfinite(row[key]), key
    assert "cai/score_hist" not in rows[0]  # histograms go to TensorBoard only
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    accumulator = EventAccumulator(str(tmp_path), size_guidance={"histograms": 0})
    accumulator.Reload()
    assert "cai/score_hist" in accumulator.Tags()["histograms"]
    assert "cai/priority_hist" in accumulator.Tags()["histograms"]
    assert "cai/model_nll" in accumulator.Tags()["scalars"]


class BitZeroLabel(gym.Wrapper):
    """Labels each step with info["has_influence"] = (bit 0 of the step's start state is set); a test label."""

    def reset(self, **kwargs: Any) -> tuple[Any, dict]:
        obs, info = self.env.reset(**kwargs)
        self._last = obs
        return obs, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        label = bool(self._last["observation"][0] > 0.5)
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._last = obs
        return obs, float(reward), terminated, truncated, {**info, "has_influence": label}

    def compute_reward(self, achieved_goal: Any, desired_goal: Any, info: Any) -> Any:
        return self.env.get_wrapper_attr("compute_reward")(achieved_goal, desired_goal, info)


class LabelOracleScorer(FixedCandidateScorer):
    """Scores a state by its bit 0 (``sign`` = +1: a perfect detector of the test label, -1: a perfectly wrong one)."""

    sign = 1.0

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return self.sign * np.asarray(obs, dtype=np.float64)[:, 0]


@pytest.mark.parametrize("sign, roc_auc", [(1.0, 1.0), (-1.0, 0.0)])
@pytest.mark.parametrize("n_envs", [1, 2])
def test_online_roc_auc(sign: float, roc_auc: float, n_envs: int) -> None:
    model_net = CAIModel(N_BITS, N_BITS, N_BITS, hidden_sizes=(16,))
    scorer = LabelOracleScorer(model_net, gym.spaces.Box(-1, 1, (N_BITS,), np.float32), n_actions=4)
    scorer.sign = sign
    training = CAIModelTrainingCallback(scorer=scorer, schedule=tiny_schedule(), seed=0)
    diagnostics = CAIDiagnosticsCallback(training)
    model = make_ddpg(make_vec_env(n_envs, wrapper=BitZeroLabel), n_envs=n_envs)
    model.learn(12 * MAX_STEPS, callback=[training, diagnostics])
    metrics = diagnostics.last_metrics
    assert metrics["roc_auc"] == pytest.approx(roc_auc, abs=1e-9)
    assert 0.0 <= metrics["average_precision"] <= 1.0
    if sign > 0:
        assert metrics["average_precision"] == pytest.approx(1.0)


def test_the_labelled_window_is_saved_with_the_training_callback(tmp_path: Path) -> None:
    """A resumed run's diagnostics score the same window of labelled states as the uninterrupted run's."""
    model_net = CAIModel(N_BITS, N_BITS, N_BITS, hidden_sizes=(16,))
    scorer = LabelOracleScorer(model_net, gym.spaces.Box(-1, 1, (N_BITS,), np.float32), n_actions=4)
    training = CAIModelTrainingCallback(scorer=scorer, schedule=tiny_schedule(), seed=0)
    diagnostics = CAIDiagnosticsCallback(training)
    make_ddpg(make_vec_env(wrapper=BitZeroLabel)).learn(6 * MAX_STEPS, callback=[training, diagnostics])
    assert len(diagnostics._labels) == 6 * MAX_STEPS
    training.save(tmp_path / "cai_model.pt")

    resumed = CAIModelTrainingCallback().load(tmp_path / "cai_model.pt")
    resumed_diagnostics = CAIDiagnosticsCallback(resumed)
    resumed_diagnostics._on_training_start()
    assert list(resumed_diagnostics._labels) == list(diagnostics._labels)
    np.testing.assert_array_equal(np.stack(resumed_diagnostics._labelled_obs), np.stack(diagnostics._labelled_obs))


def test_roc_auc_skipped_without_labels() -> None:
    training = fixed_scorer_callback()
    diagnostics = CAIDiagnosticsCallback(training)
    make_ddpg(make_vec_env()).learn(8 * MAX_STEPS, callback=[training, diagnostics])
    assert training.n_rounds >= 1 and diagnostics.last_metrics and "roc_auc" not in diagnostics.last_metrics


# ---------------------------------------------------------------------------------------------------- save / load / resume


def test_default_callback_builds_model_from_env() -> None:
    training = CAIModelTrainingCallback(
        schedule=tiny_schedule(),
        model_kwargs=dict(hidden_sizes=(16, 16), target_scale=50.0),
        scorer_kwargs=dict(n_actions=4),
        seed=0,
    )
    make_ddpg(make_vec_env()).learn(6 * MAX_STEPS, callback=training)
    assert isinstance(training.cai_model, CAIModel) and isinstance(training.scorer, CAIScorer)
    assert (training.cai_model.obs_dim, training.cai_model.action_dim, training.cai_model.target_dim) == (4, 4, 4)
    assert training.cai_model.target_scale == 50.0
    assert training.cai_model.get_constructor_kwargs()["hidden_sizes"] == (16, 16)
    assert training.scorer.n_actions == 4


def test_save_load_resume(tmp_path: Path) -> None:
    env = make_vec_env()
    training = CAIModelTrainingCallback(schedule=tiny_schedule(), model_kwargs=dict(hidden_sizes=(16, 16)), seed=0)
    model = make_ddpg(env)
    model.learn(10 * MAX_STEPS, callback=training)
    assert training.n_rounds >= 1
    model.save(tmp_path / "model.zip")
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    training.save(tmp_path / "cai_model.pt")

    resumed_cb = CAIModelTrainingCallback(seed=1).load(tmp_path / "cai_model.pt")
    assert resumed_cb.schedule == training.schedule
    assert (resumed_cb.n_episodes, resumed_cb.n_rounds) == (training.n_episodes, training.n_rounds)
    assert resumed_cb.rescored_transitions == training.rescored_transitions > 0
    assert training.cai_model is not None and resumed_cb.cai_model is not None
    for key, value in training.cai_model.state_dict().items():
        th.testing.assert_close(resumed_cb.cai_model.state_dict()[key], value)

    resumed = DDPG.load(tmp_path / "model.zip", env=make_vec_env())
    resumed.load_replay_buffer(tmp_path / "buffer.pkl")
    spy = RoundSpy(resumed_cb)
    episodes_before = resumed_cb.n_episodes
    resumed.learn(8 * MAX_STEPS, callback=[resumed_cb, spy], reset_num_timesteps=False)
    # Same counter: rounds continue at the next multiple of train_every, not at first_round again.
    assert spy.records, "no round after resuming"
    assert spy.records[0]["n_episodes"] == (episodes_before // 4 + 1) * 4
    assert resumed_cb.n_rounds == training.n_rounds + len(spy.records)
    # The optimizer state was restored (Adam's step count continues).
    assert resumed_cb.trainer is not None and training.trainer is not None
    steps = [s["step"] for s in resumed_cb.trainer.optimizer.state_dict()["state"].values()]
    assert float(steps[0]) == float(training.trainer.optimizer.state_dict()["state"][0]["step"]) + 20 * len(spy.records)
    assert resumed.replay_buffer.score_fn is resumed_cb.scorer  # type: ignore[union-attr]


def test_a_file_without_the_later_counters_loads_them_as_zero(tmp_path: Path) -> None:
    training = CAIModelTrainingCallback(schedule=tiny_schedule(), model_kwargs=dict(hidden_sizes=(16, 16)), seed=0)
    make_ddpg(make_vec_env()).learn(10 * MAX_STEPS, callback=training)
    training.save(tmp_path / "cai_model.pt")
    state = th.load(tmp_path / "cai_model.pt", weights_only=True)
    for name in ("wait_seconds", "worker_cpu_seconds", "rescored_transitions"):  # what older files lack
        del state["counters"][name]
    th.save(state, tmp_path / "older.pt")
    resumed = CAIModelTrainingCallback().load(tmp_path / "older.pt")
    assert resumed.rescored_transitions == 0 and isinstance(resumed.rescored_transitions, int)
    assert resumed.wait_seconds == 0.0 and resumed.worker_cpu_seconds == 0.0
    assert (resumed.n_episodes, resumed.n_rounds) == (training.n_episodes, training.n_rounds)
    del state["counters"]["n_rounds"]  # a counter every file has is required
    th.save(state, tmp_path / "broken.pt")
    with pytest.raises(ValueError, match="lacks the counters n_rounds"):
        CAIModelTrainingCallback().load(tmp_path / "broken.pt")


def test_save_before_build_raises(tmp_path: Path) -> None:
    with pytest.raises(RuntimeError):
        CAIModelTrainingCallback().save(tmp_path / "x.pt")


# ---------------------------------------------------------------------------------------------------- benchmark smoke


def test_bench_overhead_smoke(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    result = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / "bench_overhead.py"), "--smoke", "--json", str(out)],
        capture_output=True,
        text=True,
        timeout=300,  # < 30 s on an idle core; generous for loaded CI machines
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    assert result.returncode == 0, result.stdout + result.stderr
    data = json.loads(out.read_text())
    assert data["her"]["episodes"] > 0 and data["cai"]["episodes"] > 0
    assert np.isfinite(data["ratio_median_episode_seconds"])
