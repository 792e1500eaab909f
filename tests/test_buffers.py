"""Tests of CAIHerReplayBuffer: score bookkeeping, prioritized sampling, HER invariants, pickling, learn()."""

import io
import pickle
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from helpers import FloatBits
from scipy import stats
from stable_baselines3 import DDPG, SAC, TD3, HerReplayBuffer
from stable_baselines3.common.envs import BitFlippingEnv
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecNormalize

from sb3_cai import CAIBonusWrapper, CAIHerReplayBuffer
from sb3_cai.episodes import EpisodeTable, scan_episodes
from sb3_cai.priorities import average_ranks_descending, episode_priorities

try:
    from sb3_contrib import TQC
except ImportError:  # pragma: no cover
    TQC = None


class TrackingGoalEnv(gym.Env):
    """
    A goal env whose stored data say where they come from: observation = [episode_id, t, env_idx],
    achieved_goal = [episode_id, t], desired_goal = [episode_id, episode_length]. Only the spaces and the
    vectorized compute_reward are used: the tests fill the buffer with ``add()`` directly.
    """

    observation_space = spaces.Dict(
        {
            "observation": spaces.Box(-np.inf, np.inf, shape=(3,), dtype=np.float32),
            "achieved_goal": spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float32),
            "desired_goal": spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float32),
        }
    )
    action_space = spaces.Box(-1, 1, shape=(1,), dtype=np.float32)

    def compute_reward(self, achieved_goal: np.ndarray, desired_goal: np.ndarray, _info: Any) -> np.ndarray:
        distance = np.linalg.norm(np.asarray(achieved_goal) - np.asarray(desired_goal), axis=-1)
        return -(distance > 0.5).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:  # pragma: no cover
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:  # pragma: no cover
        return self.observation_space.sample(), 0.0, False, False, {}


def make_buffer(
    buffer_size: int = 200,
    n_envs: int = 1,
    cls: type[HerReplayBuffer] = CAIHerReplayBuffer,
    wrap: Callable[[gym.Env], gym.Env] | None = None,
    **kwargs: Any,
) -> HerReplayBuffer:
    def make_env() -> gym.Env:
        env: gym.Env = TrackingGoalEnv()
        return wrap(env) if wrap is not None else env

    venv = DummyVecEnv([make_env for _ in range(n_envs)])
    return cls(buffer_size, TrackingGoalEnv.observation_space, TrackingGoalEnv.action_space, venv, n_envs=n_envs, **kwargs)


class Filler:
    """Steps n_envs synthetic episodes into a buffer and remembers the finishing order."""

    def __init__(self, buffer: HerReplayBuffer, length_fn: Callable[[int], int]):
        self.buffer = buffer
        self.length_fn = length_fn
        self.n_envs = buffer.n_envs
        self.next_id = self.n_envs
        self.episode = np.arange(self.n_envs)  # current episode id per env
        self.t = np.zeros(self.n_envs, dtype=np.int64)
        self.finished: list[int] = []  # episode ids in finishing order
        self.lengths: dict[int, int] = {}
        self.env_of: dict[int, int] = {}

    def step(self, n_steps: int) -> None:
        for _ in range(n_steps):
            lengths = np.array([self.length_fn(int(k)) for k in self.episode])
            ids = self.episode.astype(np.float32)
            obs = {
                "observation": np.stack([ids, self.t, np.arange(self.n_envs)], axis=1).astype(np.float32),
                "achieved_goal": np.stack([ids, self.t], axis=1).astype(np.float32),
                "desired_goal": np.stack([ids, lengths], axis=1).astype(np.float32),
            }
            next_obs = {
                "observation": np.stack([ids, self.t + 1, np.arange(self.n_envs)], axis=1).astype(np.float32),
                "achieved_goal": np.stack([ids, self.t + 1], axis=1).astype(np.float32),
                "desired_goal": obs["desired_goal"].copy(),
            }
            reward = TrackingGoalEnv().compute_reward(next_obs["achieved_goal"], next_obs["desired_goal"], None)
            done = self.t + 1 >= lengths
            action = np.zeros((self.n_envs, 1), dtype=np.float32)
            infos: list[dict[str, Any]] = [{} for _ in range(self.n_envs)]
            self.buffer.add(obs, next_obs, action, reward, done, infos)
            self.t += 1
            for e in np.flatnonzero(done):
                self.finished.append(int(self.episode[e]))
                self.lengths[int(self.episode[e])] = int(lengths[e])
                self.env_of[int(self.episode[e])] = int(e)
                self.episode[e] = self.next_id
                self.next_id += 1
                self.t[e] = 0


def known_score(obs: np.ndarray) -> np.ndarray:
    """A known function of the observation: 10 * episode_id + t (+ env index / 10)."""
    return 10.0 * obs[:, 0] + obs[:, 1] + 0.1 * obs[:, 2]


def table_score(table: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """Every transition of episode k scores table[k]."""
    return lambda obs: table[obs[:, 0].astype(np.int64)]


def sampled_episode_ids(buffer: HerReplayBuffer, n_batches: int, batch_size: int = 256) -> np.ndarray:
    ids = [buffer.sample(batch_size).observations["observation"][:, 0].numpy() for _ in range(n_batches)]
    return np.concatenate(ids).astype(np.int64)


# ---------------------------------------------------------------------------------------------- configuration errors


def test_bad_configuration_errors() -> None:
    venv = DummyVecEnv([TrackingGoalEnv])
    box = spaces.Box(-1, 1, shape=(3,))
    with pytest.raises(ValueError, match="Dict observation space"):
        CAIHerReplayBuffer(100, box, TrackingGoalEnv.action_space, venv)  # type: ignore[arg-type]
    no_obs = spaces.Dict({"achieved_goal": box, "desired_goal": box})
    with pytest.raises(ValueError, match="'observation'"):
        CAIHerReplayBuffer(100, no_obs, TrackingGoalEnv.action_space, venv)
    with pytest.raises(ValueError, match="Unknown prioritization mode 'ranked'"):
        make_buffer(prioritization="ranked")
    for alpha in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="alpha"):
            make_buffer(alpha=alpha)
    with pytest.raises(TypeError, match="callable"):
        make_buffer(score_fn=42)
    with pytest.raises(ValueError, match="score_batch_size"):
        make_buffer(score_batch_size=0)


@pytest.mark.parametrize(
    "bad_fn, message",
    [
        (lambda obs: np.zeros((obs.shape[0], 2)), r"one score per observation, shape \(\d+,\).*returned shape \(\d+, 2\)"),
        (lambda obs: np.zeros(obs.shape[0] - 1), r"returned shape \(\d+,\)"),
        (lambda obs: np.where(obs[:, 1] == 2, np.nan, 1.0), "non-finite score"),
        (lambda obs: np.full(obs.shape[0], np.inf), "non-finite score"),
        # Finite in float64, inf once stored as float32 (the scores would sum to inf and score_stats give NaN).
        (lambda obs: np.full(obs.shape[0], 1e39), r"(\d+) score\(s\) out of \1 beyond the float32 range.*position 0: 1e\+39"),
        (
            lambda obs: np.where(obs[:, 1] == 2, -1e300, 1.0),
            r"\d score\(s\) out of \d+ beyond the float32 range.*position 2: -1e\+300",
        ),
    ],
)
def test_score_fn_bad_output(bad_fn: Callable, message: str) -> None:
    buffer = make_buffer()
    filler = Filler(buffer, lambda k: 5)
    filler.step(10)
    with pytest.raises(ValueError, match=message):
        buffer.rescore(bad_fn)
    # Attached, the same error comes from scoring an episode when it finishes.
    buffer.set_score_fn(bad_fn)
    with pytest.raises(ValueError, match=message):
        filler.step(5)


def test_scores_at_the_float32_limit_are_stored_exactly() -> None:
    """The largest float32 scores (and float64 values that round to them) are accepted and stored as the float32
    cast of what score_fn returned, bit for bit; the stats stay finite."""
    f32_max = float(np.finfo(np.float32).max)
    rounds_to_max = f32_max * (1 + 2**-25)  # above float32's largest value, but nearer to it than to inf
    edge = np.array([f32_max, -f32_max, rounds_to_max, -rounds_to_max, 1e-50, -0.0, 1.0 / 3.0, 2e-45, 1e38, -7.5])
    buffer = make_buffer()
    Filler(buffer, lambda k: 5).step(10)
    assert buffer.rescore(lambda obs: edge[(5 * obs[:, 0] + obs[:, 1]).astype(np.int64)]) == 10
    stored = buffer.transition_scores[:10, 0]
    assert stored.tobytes() == edge.astype(np.float32).tobytes()
    assert stored[2] == stored[0] == np.finfo(np.float32).max
    stats = buffer.score_stats()
    assert all(np.isfinite(value) for value in stats.values()), stats
    np.testing.assert_array_equal(
        buffer.episode_scores().scores, [stored[:5].astype(np.float64).sum(), stored[5:].astype(np.float64).sum()]
    )


def test_rescore_without_score_fn_and_require_scores() -> None:
    buffer = make_buffer(require_scores=True)
    Filler(buffer, lambda k: 5).step(10)
    with pytest.raises(ValueError, match="needs a score function"):
        buffer.rescore()
    with pytest.raises(RuntimeError, match="no CAI score yet"):
        buffer.sample(8)
    buffer.rescore(known_score)
    buffer.sample(8)


def test_sample_before_first_episode_raises() -> None:
    buffer = make_buffer()
    Filler(buffer, lambda k: 5).step(3)
    with pytest.raises(RuntimeError, match="before the end of the first episode"):
        buffer.sample(4)


# ---------------------------------------------------------------------------------------------- score bookkeeping


def check_alignment(buffer: CAIHerReplayBuffer, filler: Filler, expected: Callable[[np.ndarray], np.ndarray]) -> None:
    """Every valid cell holds expected(its observation); every other cell is NaN; episode scores are the sums."""
    valid = buffer.ep_length > 0
    scores = buffer.transition_scores
    obs = buffer.observations["observation"]
    np.testing.assert_allclose(scores[valid], expected(obs[valid]).astype(np.float32), rtol=1e-6)
    assert np.isnan(scores[~valid]).all()
    table = buffer.episode_scores()
    for start, env_idx, length, score in zip(table.start_rows, table.env_indices, table.lengths, table.scores, strict=True):
        rows = (start + np.arange(length)) % buffer.buffer_size
        cells = obs[rows, env_idx]
        # The episode's cells are intact and in order: t = 0 .. length - 1 of one episode id.
        assert (cells[:, 0] == cells[0, 0]).all()
        np.testing.assert_array_equal(cells[:, 1], np.arange(length))
        assert length == filler.lengths[int(cells[0, 0])]
        np.testing.assert_allclose(score, expected(cells).astype(np.float32).astype(np.float64).sum(), rtol=1e-6)


@pytest.mark.parametrize("n_envs", [1, 2])
def test_episodes_scored_when_they_finish(n_envs: int) -> None:
    buffer = make_buffer(buffer_size=300, n_envs=n_envs, score_fn=known_score)
    filler = Filler(buffer, lambda k: 3 + k % 4)
    filler.step(23)
    assert buffer.has_scores
    check_alignment(buffer, filler, known_score)
    # The episodes being collected are not valid and not scored.
    for env_idx in range(n_envs):
        start = buffer._current_ep_start[env_idx]
        assert np.isnan(buffer.transition_scores[start : buffer.pos, env_idx]).all()
    assert buffer.n_episodes == len(filler.finished)
    np.testing.assert_array_equal(
        buffer.observations["observation"][buffer.episode_scores().start_rows, buffer.episode_scores().env_indices, 0],
        filler.finished,
    )


@pytest.mark.parametrize("n_envs", [1, 2])
def test_wrap_around_drops_overwritten_episodes(n_envs: int) -> None:
    buffer_size = 23
    buffer = make_buffer(buffer_size=buffer_size, n_envs=n_envs, score_fn=known_score)
    filler = Filler(buffer, lambda k: 3 + k % 4)
    filler.step(buffer.buffer_size)
    for _ in range(12):
        filler.step(7)  # many wrap-arounds, episodes straddling the buffer end
        assert buffer.full
        check_alignment(buffer, filler, known_score)
        # Independent recomputation of the valid episodes: finished and every cell still holds its data.
        obs = buffer.observations["observation"]
        expected_valid = set()
        for episode_id in filler.finished:
            count = int(np.sum(obs[:, filler.env_of[episode_id], 0] == episode_id))
            if count == filler.lengths[episode_id]:
                expected_valid.add(episode_id)
        table = buffer.episode_scores()
        got = obs[table.start_rows, table.env_indices, 0].astype(np.int64)
        assert set(got.tolist()) == expected_valid
        assert buffer.n_episodes == len(expected_valid)
        # Oldest first (finishing order), and the overwritten (old) episodes are gone.
        order = [filler.finished.index(k) for k in got]
        assert order == sorted(order)
        assert filler.finished[0] not in expected_valid
        np.testing.assert_allclose(buffer.episode_priorities().sum(), 1.0)
        assert buffer.episode_priorities().shape == (len(expected_valid),)
        # The incrementally maintained table equals a table rebuilt from scratch (unpickling scans the storage).
        rebuilt = pickle.loads(pickle.dumps(buffer))
        for got, want in zip(buffer.episode_scores(), rebuilt.episode_scores(), strict=True):
            np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("n_envs", [1, 2])
def test_one_episode_table_for_every_reader(n_envs: int) -> None:
    """The CAI buffer's incremental table, the storage scan of a plain HER buffer and its cells all agree."""
    cai = make_buffer(buffer_size=41, n_envs=n_envs, score_fn=known_score)
    plain = make_buffer(buffer_size=41, n_envs=n_envs, cls=HerReplayBuffer)
    fillers = [Filler(buffer, lambda k: 2 + k % 5) for buffer in (cai, plain)]
    for n_steps in (3, 17, 40, 9, 33):  # before and after wrap-around
        for filler in fillers:
            filler.step(n_steps)
        table, scanned = cai.episode_scores(), scan_episodes(plain)
        assert np.isnan(scanned.scores).all() and (scanned.episode_ids == -1).all()

        def episodes(t: EpisodeTable) -> set[tuple[int, int, int]]:
            return set(zip(t.start_rows.tolist(), t.env_indices.tolist(), t.lengths.tolist(), strict=True))

        assert episodes(table) == episodes(scanned) == episodes(scan_episodes(cai))
        assert len(episodes(table)) == len(table.start_rows) == cai.n_episodes
        # The cells of the table are exactly the sampleable ones, each once.
        rows, envs = table.cells(cai.buffer_size)
        valid_rows, valid_envs = np.nonzero(cai.ep_length > 0)
        cells = sorted(zip(rows.tolist(), envs.tolist(), strict=True))
        assert cells == sorted(zip(valid_rows.tolist(), valid_envs.tolist(), strict=True))
        # A rescan (as after unpickling) rebuilds the same table, in the same finishing order.
        cai._book.invalidate(rescan=True)
        for got, want in zip(cai.episode_scores(), table, strict=True):
            np.testing.assert_array_equal(got, want)


def test_pickle_of_an_older_layout_is_refused() -> None:
    buffer = make_buffer()
    Filler(buffer, lambda k: 3).step(10)
    state = buffer.__getstate__()
    del state["_book"]
    with pytest.raises(ValueError, match="collect it again"):
        CAIHerReplayBuffer.__new__(CAIHerReplayBuffer).__setstate__(state)


def test_rescore_newest_episodes_only() -> None:
    buffer = make_buffer(buffer_size=60, n_envs=2)
    filler = Filler(buffer, lambda k: 3 + k % 4)
    filler.step(70)
    n_scored = buffer.rescore(known_score, batch_size=7)
    assert n_scored == int(buffer.episode_scores().lengths.sum())
    assert n_scored == int(np.sum(buffer.ep_length > 0))
    check_alignment(buffer, filler, known_score)

    def other(obs: np.ndarray) -> np.ndarray:
        return -known_score(obs)

    n_newest = buffer.rescore(other, newest_episodes=3)
    table = buffer.episode_scores()
    newest_ids = set(filler.finished[-3:])
    episode_ids = buffer.observations["observation"][table.start_rows, table.env_indices, 0].astype(np.int64)
    assert n_newest == sum(filler.lengths[k] for k in newest_ids)
    for start, env_idx, length, episode_id, score in zip(
        table.start_rows, table.env_indices, table.lengths, episode_ids, table.scores, strict=True
    ):
        rows = (start + np.arange(length)) % buffer.buffer_size
        fn = other if episode_id in newest_ids else known_score
        cells = buffer.observations["observation"][rows, env_idx]
        np.testing.assert_allclose(buffer.transition_scores[rows, env_idx], fn(cells), rtol=1e-6)
        np.testing.assert_allclose(score, fn(cells).sum(), rtol=1e-6)
    assert buffer.rescore(known_score, newest_episodes=0) == 0
    with pytest.raises(ValueError, match="newest_episodes"):
        buffer.rescore(known_score, newest_episodes=-1)


def test_torch_and_column_outputs_accepted() -> None:
    buffer = make_buffer()
    Filler(buffer, lambda k: 5).step(10)
    assert buffer.rescore(lambda obs: th.as_tensor(known_score(obs))[:, None]) == 10
    np.testing.assert_allclose(buffer.episode_scores().scores, [sum(range(5)), sum(10 + t for t in range(5))])


# ---------------------------------------------------------------------------------------------- priorities


def test_rank_ties_are_averaged_and_order_independent() -> None:
    ranks = average_ranks_descending(np.array([3.0, 5.0, 1.0, 5.0, 3.0, np.nan, 3.0]))
    np.testing.assert_array_equal(ranks, [4.0, 1.5, 6.0, 1.5, 4.0, 7.0, 4.0])
    table = np.array([5.0, 5.0, 3.0, 3.0, 3.0, 1.0, 0.0, 0.0])
    priorities = {}
    for permutation in (np.arange(8), np.array([7, 3, 0, 5, 1, 6, 2, 4])):
        # Episode k holds table[k]; the episodes are stored in the order of `permutation`.
        buffer = make_buffer()
        filler = Filler(buffer, lambda k: 5)
        filler.step(40)
        buffer.rescore(table_score(table[permutation]))
        ids = permutation[buffer.observations["observation"][buffer.episode_scores().start_rows, 0, 0].astype(np.int64)]
        priorities[tuple(permutation)] = dict(zip(ids.tolist(), buffer.episode_priorities().tolist(), strict=True))
    first, second = priorities.values()
    for k in range(8):
        assert first[k] == pytest.approx(second[k], rel=1e-12)
    expected = 1.0 / np.array([1.5, 1.5, 4, 4, 4, 6, 7.5, 7.5])
    np.testing.assert_allclose([first[k] for k in range(8)], expected / expected.sum())


def test_equal_scores_give_uniform_priorities() -> None:
    buffer = make_buffer()
    Filler(buffer, lambda k: 5).step(50)
    buffer.rescore(lambda obs: np.ones(obs.shape[0]))
    np.testing.assert_allclose(buffer.episode_priorities(), np.full(10, 0.1))


def test_rank_is_as_peaked_as_the_paper_says() -> None:
    # 10,000 episodes with p ∝ 1/rank: the top 10 get H_10 / H_10000 ≈ 30 % of all samples.
    p = episode_priorities(np.random.default_rng(0).random(10_000), "rank", 1.0)
    top10 = np.sort(p)[::-1][:10].sum()
    harmonic = np.cumsum(1.0 / np.arange(1, 10_001))
    assert top10 == pytest.approx(harmonic[9] / harmonic[-1], rel=1e-9)
    assert 0.29 < top10 < 0.31


def chi_square_pvalue(counts: np.ndarray, probabilities: np.ndarray) -> float:
    expected = probabilities * counts.sum()
    return float(stats.chisquare(counts, expected).pvalue)


@pytest.mark.parametrize("prioritization, alpha", [("rank", 1.0), ("rank", 0.5), ("proportional", 1.0), ("proportional", 2.0)])
def test_sampling_frequencies_match_priorities(prioritization: str, alpha: float) -> None:
    np.random.seed(0)
    n_episodes, length = 20, 5
    buffer = make_buffer(prioritization=prioritization, alpha=alpha)
    filler = Filler(buffer, lambda k: length)
    filler.step(n_episodes * length)
    table = np.random.default_rng(1).permutation(np.arange(1, n_episodes + 1)).astype(np.float64)
    buffer.rescore(table_score(table))
    # Expected distribution, computed independently of the buffer from the episode scores (= length * table[k]).
    episode_score = length * table
    if prioritization == "rank":
        ranks = np.empty(n_episodes)
        ranks[np.argsort(-episode_score)] = np.arange(1, n_episodes + 1)
        weights = ranks ** (-alpha)
    else:
        weights = (episode_score + 1e-6) ** alpha
    expected = weights / weights.sum()
    np.testing.assert_allclose(buffer.episode_priorities(), expected, rtol=1e-10)

    ids = sampled_episode_ids(buffer, n_batches=300)  # 76,800 samples, real and relabeled halves
    counts = np.bincount(ids, minlength=n_episodes)
    assert chi_square_pvalue(counts, expected) > 1e-3
    # The test has power: the same counts reject uniform sampling.
    assert chi_square_pvalue(counts, np.full(n_episodes, 1 / n_episodes)) < 1e-12
    # Both halves of the batch come from prioritized episodes.
    batch = buffer.sample(20_000).observations["observation"][:, 0].numpy().astype(np.int64)
    n_real = 20_000 - int(buffer.her_ratio * 20_000)  # real samples first, then relabeled ones
    for half in (batch[:n_real], batch[n_real:]):
        assert chi_square_pvalue(np.bincount(half, minlength=n_episodes), expected) > 1e-3
    # Steps are uniform inside an episode.
    steps = np.concatenate([buffer.sample(256).observations["observation"][:, 1].numpy() for _ in range(100)])
    assert chi_square_pvalue(np.bincount(steps.astype(np.int64), minlength=length), np.full(length, 1 / length)) > 1e-3


def test_unscored_episodes_rank_last() -> None:
    buffer = make_buffer()
    filler = Filler(buffer, lambda k: 5)
    filler.step(20)
    buffer.rescore(lambda obs: 1.0 + obs[:, 0])  # 4 episodes, scored
    filler.step(10)  # 2 more, unscored (no score_fn attached)
    table = buffer.episode_scores()
    assert np.isnan(table.scores[-2:]).all() and not np.isnan(table.scores[:-2]).any()
    expected = 1.0 / np.array([4, 3, 2, 1, 5.5, 5.5])
    np.testing.assert_allclose(buffer.episode_priorities(), expected / expected.sum())


def test_priorities_are_cached() -> None:
    buffer = make_buffer(score_fn=known_score)
    filler = Filler(buffer, lambda k: 5)
    filler.step(50)
    buffer.sample(32)
    book = buffer._book
    table, priorities = book._table, book._priorities
    assert table is not None and priorities is not None
    for _ in range(5):
        buffer.sample(32)
    assert book._table is table and book._priorities is priorities  # not recomputed while nothing changes
    assert buffer.episode_scores() is table and buffer.episode_priorities() is priorities[2]
    filler.step(5)  # one more finished episode
    buffer.sample(32)
    assert book._table is not table and buffer.n_episodes == 11
    buffer.rescore()
    assert book._table is None and book._priorities is None


def test_score_stats() -> None:
    buffer = make_buffer()
    filler = Filler(buffer, lambda k: 5)
    filler.step(100)
    stats_before = buffer.score_stats()
    assert stats_before["n_scored_episodes"] == 0 and np.isnan(stats_before["score_mean"])
    assert stats_before["top1pct_priority_mass"] == pytest.approx(0.05)  # uniform over 20
    buffer.rescore(known_score)
    s = buffer.score_stats()
    all_scores = known_score(buffer.observations["observation"][:100, 0])
    assert s["n_episodes"] == 20 and s["n_scored_transitions"] == 100
    assert s["score_mean"] == pytest.approx(all_scores.mean(), rel=1e-6)
    assert s["score_p90"] == pytest.approx(np.percentile(all_scores, 90), rel=1e-6)
    ranks_mass = 1.0 / np.arange(1, 21)
    assert s["top1pct_priority_mass"] == pytest.approx(ranks_mass[0] / ranks_mass.sum())
    assert s["top10_priority_mass"] == pytest.approx(ranks_mass[:10].sum() / ranks_mass.sum())


# ---------------------------------------------------------------------------------------------- HER invariants


@pytest.mark.parametrize("n_envs", [1, 2])
@pytest.mark.parametrize("prioritization", ["rank", "proportional", "uniform"])
def test_her_goals_are_future_achieved_goals_of_the_same_episode(n_envs: int, prioritization: str) -> None:
    buffer = make_buffer(buffer_size=57, n_envs=n_envs, prioritization=prioritization, score_fn=known_score)
    filler = Filler(buffer, lambda k: 3 + k % 5)
    filler.step(130)  # wrapped around
    batch_size = 2000
    batch = buffer.sample(batch_size)
    obs = batch.observations["observation"].numpy()
    goals = batch.observations["desired_goal"].numpy()
    next_goals = batch.next_observations["desired_goal"].numpy()
    np.testing.assert_array_equal(goals, next_goals)
    # upstream's order in the batch: the real samples first, then the relabeled ones
    n_real = batch_size - int(buffer.her_ratio * batch_size)
    real, virtual = slice(0, n_real), slice(n_real, batch_size)
    episode_id, t = obs[:, 0], obs[:, 1]
    lengths = np.array([filler.lengths[int(k)] for k in episode_id])
    # Relabeled: the goal is achieved_goal_{j+1} for some step j >= t of the same episode ("future", inclusive).
    assert (goals[virtual, 0] == episode_id[virtual]).all()
    assert (goals[virtual, 1] >= t[virtual] + 1).all()
    assert (goals[virtual, 1] <= lengths[virtual]).all()
    assert len(np.unique(goals[virtual, 1] - t[virtual])) > 1  # really resampled
    # Real: the stored goal; the reward matches compute_reward(next achieved goal, goal).
    np.testing.assert_array_equal(goals[real, 1], lengths[real])
    next_ag = batch.next_observations["achieved_goal"].numpy()
    np.testing.assert_array_equal(
        batch.rewards.numpy()[:, 0], TrackingGoalEnv().compute_reward(next_ag, goals, None).astype(np.float32)
    )


# ---------------------------------------------------------------------------------------------- uniform = upstream


def assert_same_samples(a: Any, b: Any) -> None:
    for key in a.observations:
        assert th.equal(a.observations[key], b.observations[key]), key
        assert th.equal(a.next_observations[key], b.next_observations[key]), key
    assert th.equal(a.actions, b.actions)
    assert th.equal(a.rewards, b.rewards)
    assert th.equal(a.dones, b.dones)


@pytest.mark.parametrize("n_envs", [1, 2])
@pytest.mark.parametrize(
    "kwargs",
    [
        {"prioritization": "uniform", "score_fn": known_score},  # scores exist, uniform mode
        {"prioritization": "rank"},  # prioritized mode, but no score yet
        {"prioritization": "proportional"},
    ],
)
def test_uniform_is_bit_identical_to_upstream(n_envs: int, kwargs: dict) -> None:
    buffers = [
        make_buffer(buffer_size=61, n_envs=n_envs, cls=HerReplayBuffer),
        make_buffer(buffer_size=61, n_envs=n_envs, **kwargs),
    ]
    for buffer in buffers:
        Filler(buffer, lambda k: 3 + k % 5).step(150)
    for seed in range(5):
        samples = []
        for buffer in buffers:
            np.random.seed(seed)
            samples.append(buffer.sample(64))
        assert_same_samples(*samples)
    # And the RNG stream ends in the same state (the same number of draws).
    np.random.seed(0)
    buffers[0].sample(32)
    upstream_next = np.random.random()
    np.random.seed(0)
    buffers[1].sample(32)
    assert np.random.random() == upstream_next


# ---------------------------------------------------------------------------------------------- pickling


def module_level_score(obs: np.ndarray) -> np.ndarray:
    return obs[:, 0] + obs[:, 1]


@pytest.mark.parametrize("score_fn", [module_level_score, lambda obs: obs[:, 1] * 2.0])
def test_pickle_keeps_scores_and_drops_score_fn(score_fn: Callable) -> None:
    buffer = make_buffer(buffer_size=500, n_envs=2, score_fn=score_fn)
    filler = Filler(buffer, lambda k: 3 + k % 4)
    filler.step(300)
    data = pickle.dumps(buffer)  # a lambda cannot be pickled: succeeding shows it is dropped
    assert b"module_level_score" not in data
    loaded = pickle.loads(data)
    assert loaded.score_fn is None and loaded.env is None
    assert buffer.score_fn is score_fn  # the original is untouched
    np.testing.assert_array_equal(loaded.transition_scores, buffer.transition_scores)
    for got, want in zip(loaded.episode_scores(), buffer.episode_scores(), strict=True):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(loaded.episode_priorities(), buffer.episode_priorities())
    # Pickle size: upstream's plus the three score arrays (and a little).
    upstream = make_buffer(buffer_size=500, n_envs=2, cls=HerReplayBuffer)
    Filler(upstream, lambda k: 3 + k % 4).step(300)
    book = loaded._book
    extra = book.transition_scores.nbytes + book.episode_score_at_start.nbytes + book.episode_id_at_start.nbytes
    assert len(data) < len(pickle.dumps(upstream)) + extra + 4096


def make_bitflip_env(n_envs: int = 1, bonus: bool = True, vec_cls: type = DummyVecEnv, float_obs: bool = False) -> Any:
    def make() -> gym.Env:
        env: gym.Env = BitFlippingEnv(n_bits=4, continuous=True, max_steps=5)
        if float_obs:
            env = FloatBits(env)
        return CAIBonusWrapper(env) if bonus else env

    if vec_cls is SubprocVecEnv:
        return SubprocVecEnv([make for _ in range(n_envs)], start_method="fork")
    return vec_cls([make for _ in range(n_envs)])


def bit_score(obs: np.ndarray) -> np.ndarray:
    return obs.astype(np.float64).sum(axis=1) / obs.shape[1]


def test_save_load_replay_buffer_keeps_scores(tmp_path: Any) -> None:
    env = make_bitflip_env(n_envs=2)
    model = SAC(
        "MultiInputPolicy",
        env,
        replay_buffer_class=CAIHerReplayBuffer,
        buffer_size=2_000,
        learning_starts=20,
        policy_kwargs=dict(net_arch=[16]),
        seed=0,
    )
    buffer = model.replay_buffer
    assert isinstance(buffer, CAIHerReplayBuffer)
    buffer.set_score_fn(lambda obs: bit_score(obs) + 0.5)  # a closure, as the training callback attaches
    model.learn(120)
    with pytest.warns(UserWarning, match="truncated"):
        buffer.truncate_last_trajectory()  # so that load_replay_buffer has nothing left to truncate
    path = tmp_path / "buffer.pkl"
    model.save_replay_buffer(path)
    assert path.stat().st_size < 2_000_000
    new_model = SAC("MultiInputPolicy", make_bitflip_env(n_envs=2), buffer_size=10, replay_buffer_class=CAIHerReplayBuffer)
    new_model.load_replay_buffer(path)
    loaded = new_model.replay_buffer
    assert isinstance(loaded, CAIHerReplayBuffer) and loaded.score_fn is None and loaded.has_scores
    np.testing.assert_array_equal(loaded.transition_scores, buffer.transition_scores)
    for got, want in zip(loaded.episode_scores(), buffer.episode_scores(), strict=True):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(loaded.episode_priorities(), buffer.episode_priorities())
    loaded.set_score_fn(bit_score)
    new_model.learn(30, reset_num_timesteps=False)


def test_model_save_does_not_carry_the_buffer_or_score_fn(tmp_path: Any) -> None:
    model = DDPG(
        "MultiInputPolicy",
        make_bitflip_env(),
        replay_buffer_class=CAIHerReplayBuffer,
        buffer_size=1_000,
        learning_starts=10,
        policy_kwargs=dict(net_arch=[8]),
    )
    model.replay_buffer.set_score_fn(lambda obs: bit_score(obs))  # type: ignore[union-attr]
    model.learn(20)
    buf = io.BytesIO()
    model.save(buf)
    buf.seek(0)
    loaded = DDPG.load(buf, env=make_bitflip_env())
    assert isinstance(loaded.replay_buffer, CAIHerReplayBuffer)
    assert loaded.replay_buffer.score_fn is None and loaded.replay_buffer.n_episodes == 0


# ---------------------------------------------------------------------------------------------- learn()

ALGOS: list[Any] = [DDPG, TD3, SAC] + ([TQC] if TQC is not None else [])


def run_learn(algo: Any, env: Any, total_timesteps: int = 150, **buffer_kwargs: Any) -> CAIHerReplayBuffer:
    kwargs: dict[str, Any] = dict(
        replay_buffer_class=CAIHerReplayBuffer,
        replay_buffer_kwargs=buffer_kwargs,
        buffer_size=2_000,
        learning_starts=20,
        batch_size=32,
        policy_kwargs=dict(net_arch=[16]),
        seed=1,
    )
    if algo in (DDPG, TD3):
        kwargs["action_noise"] = NormalActionNoise(np.zeros(4), 0.2 * np.ones(4))
    model = algo("MultiInputPolicy", env, **kwargs)
    buffer = model.replay_buffer
    assert isinstance(buffer, CAIHerReplayBuffer)
    buffer.set_score_fn(bit_score)
    model.learn(total_timesteps)
    assert buffer.has_scores and buffer.n_episodes > 0
    valid = buffer.ep_length > 0
    np.testing.assert_allclose(
        buffer.transition_scores[valid], bit_score(buffer.observations["observation"][valid]).astype(np.float32)
    )
    return buffer


@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize("n_envs", [1, 2])
def test_learn(algo: Any, n_envs: int) -> None:
    run_learn(algo, make_bitflip_env(n_envs=n_envs, bonus=n_envs == 2))


@pytest.mark.parametrize("norm_reward", [False, True])
def test_learn_with_vec_normalize(norm_reward: bool) -> None:
    env = VecNormalize(make_bitflip_env(n_envs=2, float_obs=True), norm_obs=True, norm_reward=norm_reward)
    buffer = run_learn(SAC, env, prioritization="proportional")
    # The buffer stores raw observations (bits), not normalized ones.
    assert set(np.unique(buffer.observations["observation"][buffer.ep_length > 0])) <= {0, 1}
    assert buffer._env_wants_scores()  # found through VecNormalize and the DummyVecEnv


def test_learn_with_subproc_vec_env() -> None:
    env = make_bitflip_env(n_envs=2, vec_cls=SubprocVecEnv)
    try:
        buffer = run_learn(TD3, env)
        assert buffer._env_wants_scores()
    finally:
        env.close()
