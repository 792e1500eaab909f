"""Pipelined model rounds (``cai.pipeline``): the worker's round is the synchronous round, runs repeat, resume is exact.

Runs are tiny 1D-Slide runs (30 episodes of 30 steps, a round every 5 episodes); each pipelined run spawns one worker.
"""

import csv
import pickle
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from helpers import TINY_RUN_OVERRIDES

import envs  # noqa: F401  (registers OneDSlide-v0)
from sb3_cai import training
from sb3_cai.buffers import CAIHerReplayBuffer
from sb3_cai.callbacks import CAIModelTrainingCallback
from sb3_cai.components import training_callback_kwargs
from sb3_cai.config import ConfigError, parse_overrides
from sb3_cai.influence.buffer_data import gather_transitions, newest_episode_transition_indices, valid_transition_indices
from sb3_cai.influence.model import CAIModel
from sb3_cai.influence.pipeline import PendingRound, PipelinedRounds, ReplayMirror, RoundResult, RoundWorker, replay_delta
from sb3_cai.influence.scorer import CAIScorer
from sb3_cai.influence.trainer import CAIModelTrainer, RoundSettings
from sb3_cai.presets import make_config

PIPELINE = ["cai.pipeline=true"]
# Early-stopped rounds that may keep the model unchanged, newest-only rescoring, and a buffer that wraps around.
ES_ROUNDS = [
    "cai.early_stopping=true",
    "cai.validation_every=10",
    "cai.validation_size=64",
    "cai.validate_first=true",
    "cai.restore_best=true",
    "cai.rescore_newest_only=3",
    "agent.buffer_size=400",
]


def _config(episodes: int, *extra: str) -> dict[str, Any]:
    config = make_config("cai-all", "OneDSlide-v0", parse_overrides([*TINY_RUN_OVERRIDES, "torch_threads=1", *extra]))
    config["episodes"], config["progress_bar"] = episodes, False
    return config


def _run(tmp_path: Path, name: str, episodes: int, *extra: str) -> Path:
    return training.train(_config(episodes, *extra), log_dir=tmp_path / name, verbose=0)


def _results(run_dir: Path) -> list[list[str]]:
    with open(run_dir / "results.csv") as file:
        return [row[:4] for row in csv.reader(file)]  # without the wall clock


def _state(run_dir: Path) -> tuple[np.ndarray, dict[str, th.Tensor]]:
    """The buffer's transition scores and the CAI model's weights at the run's last checkpoint."""
    with open(run_dir / "checkpoint" / "replay_buffer.pkl", "rb") as file:
        buffer = pickle.load(file)
    model = th.load(run_dir / "checkpoint" / "cai_model.pt", weights_only=True)["model_state"]
    return np.asarray(buffer.transition_scores), model


def _assert_same(first: Path, second: Path) -> None:
    assert _results(first) == _results(second)
    scores_a, model_a = _state(first)
    scores_b, model_b = _state(second)
    np.testing.assert_array_equal(scores_a, scores_b)
    assert model_a.keys() == model_b.keys()
    for key in model_a:
        assert th.equal(model_a[key], model_b[key]), key


@pytest.mark.parametrize("extra", [[], ES_ROUNDS], ids=["paper-rounds", "early-stopped-newest-only-wrapping"])
def test_lag_zero_equals_the_synchronous_run(tmp_path: Path, extra: list[str]) -> None:
    """The worker trains and rescores on its mirror exactly what the synchronous round does in place."""
    synchronous = _run(tmp_path, "sync", 30, *extra)
    pipelined = _run(tmp_path, "lag0", 30, *PIPELINE, "cai.round_lag=0", *extra)
    _assert_same(synchronous, pipelined)


def test_pipelined_run_is_reproducible_and_the_lag_matters(tmp_path: Path) -> None:
    first = _run(tmp_path, "a", 30, *PIPELINE, "cai.round_lag=3")
    second = _run(tmp_path, "b", 30, *PIPELINE, "cai.round_lag=3")
    _assert_same(first, second)
    synchronous = _run(tmp_path, "sync", 30)
    scores_lag, _ = _state(first)
    scores_sync, _ = _state(synchronous)
    assert not np.array_equal(scores_lag, scores_sync, equal_nan=True)  # the scores came from other models


def test_resume_from_a_checkpoint_with_a_round_in_flight_is_the_uninterrupted_run(tmp_path: Path) -> None:
    """The checkpoint at episode 20 is taken while the round started at episode 20 (due at 23) is in flight."""
    straight = _run(tmp_path, "straight", 30, *PIPELINE, "cai.round_lag=3")
    cut = _run(tmp_path, "cut", 20, *PIPELINE, "cai.round_lag=3")
    pending = th.load(cut / "checkpoint" / "cai_model.pt", weights_only=True)["pending_round"]
    assert pending is not None and list(pending["episodes"][:2]) == [20, 23]
    training.resume(cut, episodes=30, progress_bar=False, verbose=0)
    _assert_same(straight, cut)


def test_round_lag_must_be_below_train_every() -> None:
    with pytest.raises(ConfigError, match=r"cai\.round_lag=5: round_lag=5 must be smaller than train_every=5"):
        _config(30, *PIPELINE, "cai.round_lag=5")
    _config(30, "cai.round_lag=5")  # the lag is not used without the pipeline


# ---------------------------------------------------------------------------------------------- the mirror


def _filled_buffer(seed: int, n_episodes: int, buffer_size: int = 40, n_envs: int = 2) -> CAIHerReplayBuffer:
    """A CAI buffer with episodes of random lengths in two envs, written until it wrapped around."""
    rng = np.random.default_rng(seed)
    space = spaces.Dict(
        {
            "observation": spaces.Box(-5.0, 5.0, (3,), np.float32),
            "achieved_goal": spaces.Box(-5.0, 5.0, (2,), np.float32),
            "desired_goal": spaces.Box(-5.0, 5.0, (2,), np.float32),
        }
    )
    buffer = CAIHerReplayBuffer(buffer_size, space, spaces.Box(-1.0, 1.0, (2,), np.float32), env=None, n_envs=n_envs)  # type: ignore[arg-type]
    remaining = rng.integers(3, 9, size=n_envs)
    finished = 0
    while finished < n_episodes:

        def sample() -> dict[str, np.ndarray]:
            return {key: rng.normal(size=(n_envs, *box.shape)).astype(np.float32) for key, box in space.spaces.items()}

        remaining -= 1
        done = remaining == 0
        infos = [{"TimeLimit.truncated": False} for _ in range(n_envs)]
        buffer.add(sample(), sample(), rng.uniform(-1, 1, (n_envs, 2)).astype(np.float32), np.zeros(n_envs), done, infos)
        finished += int(done.sum())
        remaining[done] = rng.integers(3, 9, size=int(done.sum()))
    return buffer


def _assert_same_training_view(mirror: ReplayMirror, buffer: CAIHerReplayBuffer) -> None:
    for got, expected in zip(valid_transition_indices(mirror), valid_transition_indices(buffer), strict=True):
        np.testing.assert_array_equal(got, expected)
    rows, envs_ = valid_transition_indices(buffer)
    for got, expected in zip(gather_transitions(mirror, rows, envs_), gather_transitions(buffer, rows, envs_), strict=True):
        np.testing.assert_array_equal(got, expected)
    for got, expected in zip(
        newest_episode_transition_indices(mirror, 4), newest_episode_transition_indices(buffer, 4), strict=True
    ):
        np.testing.assert_array_equal(got, expected)
    for got, expected in zip(mirror.episode_scores()[:3], buffer.episode_scores()[:3], strict=True):
        np.testing.assert_array_equal(got, expected)


def test_mirror_updated_with_deltas_is_the_buffers_training_view() -> None:
    """Two deltas (the second only with the episodes finished since) across wrap-around, against the buffer."""
    buffer = _filled_buffer(0, 6)
    mirror = ReplayMirror()
    mirror.update(replay_delta(buffer, mirror.max_id))
    _assert_same_training_view(mirror, buffer)
    # Go on writing the same buffer: old episodes are overwritten, new ones come in.
    more = _filled_buffer(0, 10)
    delta = replay_delta(more, mirror.max_id)
    assert delta.rows.shape[0] < int(more.episode_scores().lengths.sum())  # only the new episodes travel
    mirror.update(delta)
    _assert_same_training_view(mirror, more)
    assert more.full  # the test spans a wrap-around


def test_round_on_the_mirror_trains_like_a_round_on_the_buffer() -> None:
    buffer = _filled_buffer(1, 30)
    mirror = ReplayMirror()
    mirror.update(replay_delta(buffer, -1))
    weights = []
    for data in (buffer, mirror):
        th.manual_seed(0)
        model = CAIModel(3, 2, 2, hidden_sizes=(16,))
        trainer = CAIModelTrainer(model, batch_size=16, seed=4)
        settings = RoundSettings(early_stopping=True, validation_every=3, validation_size=8)
        trainer.train_round(data, 12, recent_fraction=0.25, recent_episodes=5, settings=settings)
        trainer.train_round(data, 5, recent_fraction=0.5, recent_episodes=3)
        weights.append(model.state_dict())
    for key in weights[0]:
        assert th.equal(weights[0][key], weights[1][key]), key


def test_store_scores_skips_episodes_overwritten_since() -> None:
    buffer = _filled_buffer(2, 6)
    table = buffer.episode_scores()
    scores = np.arange(int(table.lengths.sum()), dtype=np.float32)
    later = _filled_buffer(2, 9)  # the same buffer three episodes on: the oldest ones are gone
    stored = later.store_scores(table.start_rows, table.env_indices, table.lengths, table.episode_ids, scores)
    kept = np.isin(table.episode_ids, later.episode_scores().episode_ids)
    assert 0 < kept.sum() < kept.size
    assert stored == int(table.lengths[kept].sum())
    offsets = np.cumsum(table.lengths) - table.lengths
    for i in np.flatnonzero(kept):
        row, env = table.start_rows[i], table.env_indices[i]
        assert later.transition_scores[row, env] == scores[offsets[i]]
    with pytest.raises(ValueError, match="one score per transition"):
        later.store_scores(table.start_rows, table.env_indices, table.lengths, table.episode_ids, scores[:-1])


# ---------------------------------------------------------------------------------------------- the worker


def test_worker_reports_a_failed_round_and_a_dead_worker() -> None:
    worker = RoundWorker()
    try:
        worker._connection.send("not a round")  # run_round fails on it in the worker
        worker._in_flight = True
        with pytest.raises(RuntimeError, match=r"(?s)failed in the worker process:\n.*AttributeError"):
            worker.result()
        worker._process.kill()
        worker._process.join()
        worker._in_flight = True
        with pytest.raises(RuntimeError, match=r"worker process died \(exit code -9\)"):
            worker.result()
    finally:
        worker.close()


def test_a_round_is_due_at_its_lag_and_a_second_one_waits_for_the_hand_over() -> None:
    rounds = PipelinedRounds(round_lag=3)
    assert not rounds.due(10**6)  # nothing pending
    rounds.close()  # nothing started: no worker to stop, no round to wait for
    rounds.pending = PendingRound(10, 13, 9, True, {}, {})
    assert not rounds.due(12) and rounds.due(13) and rounds.due(14)
    settings = RoundSettings()
    with pytest.raises(RuntimeError, match="a pipelined round is pending: hand it over first"):
        rounds.start(
            None,
            None,
            None,
            None,
            13,
            n_batches=1,
            recent_fraction=0.0,
            recent_episodes=1,  # type: ignore[arg-type]
            settings=settings,
            rescore_newest=None,
            first_round=False,
        )


def _worker_round(threads: int) -> tuple[RoundResult, int]:
    """A first round (3 minibatches, full rescore) of a small model on a wrapped-around buffer, through the worker."""
    buffer = _filled_buffer(3, 12)
    th.manual_seed(0)
    model = CAIModel(3, 2, 2, hidden_sizes=(16,))
    trainer = CAIModelTrainer(model, batch_size=16, seed=5)
    scorer = CAIScorer(model, spaces.Box(-1.0, 1.0, (2,), np.float32), n_actions=4, seed=6, chunk_size=8)
    rounds = PipelinedRounds(round_lag=0, torch_threads=threads)
    try:
        rounds.start(
            model,
            trainer,
            scorer,
            buffer,
            12,
            n_batches=3,
            recent_fraction=0.0,
            recent_episodes=4,
            settings=RoundSettings(),
            rescore_newest=None,
            first_round=True,
        )
        handed = rounds.hand_over(model, trainer, scorer, buffer)
    finally:
        rounds.close()
    assert handed.pending.result is not None and trainer.n_updates == 3
    assert np.isfinite(buffer.episode_scores().scores).all()  # every episode scored
    return handed.pending.result, handed.n_rescored


def test_the_worker_runs_with_worker_threads() -> None:
    """``cai.worker_threads`` reaches the worker's torch: its round reports the threads it ran with. (Its training's
    reductions split across the threads, so the weights differ from one thread's in the last bits: the BatchNorm
    running mean already does here. That chunks scored side by side equal one thread's is a scorer test.)"""
    one, n_one = _worker_round(1)
    two, n_two = _worker_round(2)
    assert (one.torch_threads, two.torch_threads) == (1, 2)
    assert n_one == n_two > 0 and one.scores.shape == two.scores.shape
    for key in one.model_state:
        th.testing.assert_close(one.model_state[key], two.model_state[key], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(one.scores, two.scores, rtol=1e-3, atol=1e-5)
    # A checkpoint of an earlier version has no thread count: its worker ran on one thread.
    state = two.to_state()
    assert RoundResult.from_state(state).torch_threads == 2
    del state["torch_threads"]
    assert RoundResult.from_state(state).torch_threads == 1


def test_worker_threads_setting_reaches_the_callback() -> None:
    config = _config(30, *PIPELINE, "cai.round_lag=3", "cai.worker_threads=2")
    kwargs = training_callback_kwargs(config)
    assert kwargs["worker_threads"] == 2
    assert CAIModelTrainingCallback(**kwargs).pipelined.torch_threads == 2
    assert CAIModelTrainingCallback().pipelined.torch_threads == 1
    with pytest.raises(ConfigError, match=r"cai\.worker_threads=0"):
        _config(30, *PIPELINE, "cai.round_lag=3", "cai.worker_threads=0")


@pytest.mark.skipif(not th.cuda.is_available(), reason="needs CUDA")
def test_pipelined_rounds_on_cuda_match_the_synchronous_ones_on_cuda(tmp_path: Path) -> None:
    """With a GPU the worker trains and rescores on it (``cai.device=cuda``); lag 0 is still the synchronous run
    (the same device, the same kernels)."""
    cuda = ["agent.device=cpu", "cai.device=cuda"]
    synchronous = _run(tmp_path, "sync", 20, *cuda)
    pipelined = _run(tmp_path, "lag0", 20, *PIPELINE, "cai.round_lag=0", *cuda)
    _assert_same(synchronous, pipelined)
