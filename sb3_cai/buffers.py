"""
CAI-prioritized Hindsight Experience Replay buffer.

See ``docs/buffer.md`` for the user guide. The buffer knows scores and a score function (a plain callable on
numpy arrays), never a torch model: the influence core computes scores, the training callback attaches the
scorer with :meth:`CAIHerReplayBuffer.set_score_fn` and calls :meth:`CAIHerReplayBuffer.rescore`.
"""

import copy
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.type_aliases import DictReplayBufferSamples
from stable_baselines3.common.vec_env import VecEnv, VecNormalize
from stable_baselines3.her.goal_selection_strategy import GoalSelectionStrategy
from stable_baselines3.her.her_replay_buffer import HerReplayBuffer

from sb3_cai.priorities import (
    cumulative_distribution,
    episode_priorities,
    sample_from_cdf,
    validate_prioritization,
)

#: A score function maps a batch of raw ``observation`` arrays, shape ``(N, *obs_shape)``, to CAI scores, shape (N,).
ScoreFn = Callable[[np.ndarray], Any]

#: Name of the attribute a training env exposes (e.g. :class:`sb3_cai.CAIBonusWrapper`) to ask for scores in the
#: infos handed to ``compute_reward``. Looked up with ``VecEnv.has_attr``/``get_attr`` (``get_wrapper_attr`` semantics).
BONUS_ATTR = "cai_bonus_enabled"
#: Key under which each sample's CAI score is put into the info dicts passed to ``compute_reward``.
SCORE_INFO_KEY = "cai_score"

_REQUIRED_KEYS = ("observation", "achieved_goal", "desired_goal")


def episode_cells(
    start_rows: np.ndarray, env_indices: np.ndarray, lengths: np.ndarray, buffer_size: int
) -> tuple[np.ndarray, np.ndarray]:
    """
    Storage ``(rows, envs)`` of every transition of the given episodes, episode after episode, in time order.

    :param start_rows: First row of each episode.
    :param env_indices: Column (environment index) of each episode.
    :param lengths: Number of transitions of each episode; an episode may wrap around the end of the storage.
    :param buffer_size: Rows of the storage.
    :return: Row and column index arrays of length ``sum(lengths)``.
    """
    lengths = np.asarray(lengths, dtype=np.int64)
    offsets = np.arange(int(lengths.sum()), dtype=np.int64) - np.repeat(np.cumsum(lengths) - lengths, lengths)
    rows = (np.repeat(np.asarray(start_rows, dtype=np.int64), lengths) + offsets) % buffer_size
    return rows, np.repeat(np.asarray(env_indices, dtype=np.int64), lengths)


class EpisodeScores(NamedTuple):
    """
    The valid finished episodes of a :class:`CAIHerReplayBuffer`, oldest first.

    :param start_rows: Row (index along ``buffer_size``) of each episode's first transition
    :param env_indices: Column (environment index) of each episode
    :param lengths: Number of transitions of each episode (an episode may wrap around the end of the buffer)
    :param scores: Episode score = sum of its transition scores; NaN while the episode is unscored
    :param episode_ids: Running count of finished episodes at the time each one finished (0 = first ever)
    """

    start_rows: np.ndarray
    env_indices: np.ndarray
    lengths: np.ndarray
    scores: np.ndarray
    episode_ids: np.ndarray


class CAIHerReplayBuffer(HerReplayBuffer):
    """
    ``HerReplayBuffer`` whose episodes are sampled by Causal Action Influence (Seitzer et al., NeurIPS 2021).

    Each stored transition (s_t, a_t, s_{t+1}) carries the score CAI(s_t), computed by a score function from the
    raw ``observation`` entry of s_t; an episode's score is the sum over its transitions. ``sample()`` draws an
    episode with probability ``p_i ∝ rank_i^-alpha`` (rank 1 = highest score), then a step uniformly inside it,
    then hands the chosen ``(batch_indices, env_indices)`` to the unchanged upstream HER machinery
    (``_get_real_samples``, ``_get_virtual_samples``, ``_sample_goals``), so relabeling stays exactly HER's and
    ``train()`` of any off-policy algorithm (DDPG, TD3, SAC, TQC) is untouched.

    When the training env exposes ``cai_bonus_enabled`` (as :class:`sb3_cai.CAIBonusWrapper` does), the buffer
    passes every sample's score to ``compute_reward`` as ``{"cai_score": score}`` in the infos, for relabeled and
    real samples alike (real rewards are then recomputed from the stored desired goal instead of read from
    storage), because ``compute_reward`` only ever sees goals and infos: a bonus added in ``step()`` would reach
    only the ~20 % real samples. Without such an env and with ``prioritization="uniform"`` the buffer consumes the
    RNG exactly like ``HerReplayBuffer`` and returns bit-identical batches.

    Until a score exists (no score function attached yet, nothing rescored), every mode samples like upstream.
    Episodes finish unscored if no score function is attached; while other episodes are scored they rank last
    (rank mode) or weigh as a score of 0 (proportional mode). No importance-sampling weights are computed: the
    paper uses none.

    :param buffer_size: Max number of transitions (over all envs), as for ``HerReplayBuffer``
    :param observation_space: A ``spaces.Dict`` with ``"observation"``, ``"achieved_goal"`` and ``"desired_goal"``
        keys; the score function sees the raw ``"observation"`` entry (no goal), as the forward model does
    :param action_space: Action space
    :param env: The training VecEnv (possibly a VecNormalize), used for ``compute_reward`` and to detect the bonus
    :param device: PyTorch device
    :param n_envs: Number of parallel environments
    :param optimize_memory_usage: Not supported by ``HerReplayBuffer`` (kept for signature compatibility)
    :param handle_timeout_termination: Treat time-limit truncation as non-terminal
        (https://github.com/DLR-RM/stable-baselines3/issues/284)
    :param n_sampled_goal: Virtual transitions per real one; her_ratio = 1 - 1 / (n_sampled_goal + 1)
    :param goal_selection_strategy: ``"future"`` (the paper's), ``"final"`` or ``"episode"``
    :param copy_info_dict: Store infos and pass (deep copies of) them to ``compute_reward`` (slow, upstream option)
    :param prioritization: ``"rank"`` (default, the paper's), ``"proportional"``
        (``p_i ∝ (max(score_i, 0) + 1e-6)^alpha``) or ``"uniform"`` (upstream ``HerReplayBuffer`` sampling)
    :param alpha: Priority exponent (> 0); 1.0 is the paper's ``p ∝ 1 / rank``
    :param score_fn: Optional callable mapping raw observations ``(N, *obs_shape)`` to scores (N,). Attached, it
        scores each episode when it finishes. Prefer attaching it with :meth:`set_score_fn` (the training
        callback does): anything passed in ``replay_buffer_kwargs`` is saved with ``model.save()``
    :param score_batch_size: Observations per call of the score function
    :param require_scores: Raise in ``sample()`` instead of sampling uniformly when a prioritized mode has no
        score yet (catches a forgotten scorer)
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Dict,
        action_space: spaces.Space,
        env: VecEnv,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        n_sampled_goal: int = 4,
        goal_selection_strategy: GoalSelectionStrategy | str = "future",
        copy_info_dict: bool = False,
        prioritization: str = "rank",
        alpha: float = 1.0,
        score_fn: ScoreFn | None = None,
        score_batch_size: int = 4096,
        require_scores: bool = False,
    ):
        if not isinstance(observation_space, spaces.Dict):
            raise ValueError(
                "CAIHerReplayBuffer needs a goal-conditioned spaces.Dict observation space with keys "
                f"{list(_REQUIRED_KEYS)}, got {observation_space!r}"
            )
        missing = [key for key in _REQUIRED_KEYS if key not in observation_space.spaces]
        if missing:
            raise ValueError(
                f"CAIHerReplayBuffer: the Dict observation space lacks the key(s) {missing}; it needs {list(_REQUIRED_KEYS)} "
                f"(CAI scores are computed from 'observation'), got keys {list(observation_space.spaces)}"
            )
        validate_prioritization(prioritization, alpha)
        if isinstance(score_batch_size, bool) or not isinstance(score_batch_size, (int, np.integer)) or score_batch_size < 1:
            raise ValueError(f"score_batch_size must be a positive integer, got {score_batch_size!r}")
        super().__init__(
            buffer_size,
            observation_space,
            action_space,
            env,
            device=device,
            n_envs=n_envs,
            optimize_memory_usage=optimize_memory_usage,
            handle_timeout_termination=handle_timeout_termination,
            n_sampled_goal=n_sampled_goal,
            goal_selection_strategy=goal_selection_strategy,
            copy_info_dict=copy_info_dict,
        )
        self.prioritization = prioritization
        self.alpha = float(alpha)
        self.score_batch_size = int(score_batch_size)
        self.require_scores = bool(require_scores)
        self._score_fn: ScoreFn | None = None
        self.set_score_fn(score_fn)

        # Score of the transition stored in each cell (= CAI of its start state); NaN where unscored or invalid.
        self._transition_scores = np.full((self.buffer_size, self.n_envs), np.nan, dtype=np.float32)
        # Per finished episode, stored at its start cell: its score (sum) and its finishing order.
        self._episode_score_at_start = np.full((self.buffer_size, self.n_envs), np.nan, dtype=np.float64)
        self._episode_id_at_start = np.full((self.buffer_size, self.n_envs), -1, dtype=np.int64)
        self._n_finished_episodes = 0
        # Episodes finished during the current add() call, scored in one batch afterwards: (start_row, env_idx).
        self._pending_episodes: list[tuple[int, int]] = []
        self._bonus_enabled: bool | None = None  # cached answer of the env, see _env_wants_scores()
        # Episode table: the last one built, and the episodes finished since (start_row, env_idx, id).
        self._table_base: EpisodeScores | None = None
        self._new_episodes: list[tuple[int, int, int]] = []
        self._invalidate_cache()

    # ------------------------------------------------------------------ score function

    @property
    def score_fn(self) -> ScoreFn | None:
        """The attached score function (never pickled: ``None`` after loading until re-attached)."""
        return self._score_fn

    def set_score_fn(self, score_fn: ScoreFn | None) -> None:
        """
        Attach (or, with ``None``, detach) the score function used for new episodes and by :meth:`rescore`.

        Attaching does not rescore what is stored: call :meth:`rescore` for that (the training callback does).

        :param score_fn: Callable mapping raw observations ``(N, *obs_shape)`` to scores (N,), or ``None``
        """
        if score_fn is not None and not callable(score_fn):
            raise TypeError(f"score_fn must be callable or None, got {type(score_fn).__name__}")
        self._score_fn = score_fn

    def _call_score_fn(self, score_fn: ScoreFn, observations: np.ndarray) -> np.ndarray:
        """Call ``score_fn`` in batches and check its output; raises ``ValueError`` naming the problem."""
        n = observations.shape[0]
        out = np.empty(n, dtype=np.float32)
        for begin in range(0, n, self.score_batch_size):
            chunk = observations[begin : begin + self.score_batch_size]
            result = score_fn(chunk)
            if hasattr(result, "detach"):  # a torch tensor, possibly on GPU
                result = result.detach().cpu().numpy()
            values = np.asarray(result, dtype=np.float64)
            expected = chunk.shape[0]
            if values.shape == (expected, 1):
                values = values[:, 0]
            if values.shape != (expected,):
                raise ValueError(
                    f"score_fn must return one score per observation, shape ({expected},), "
                    f"for observations of shape {chunk.shape}; it returned shape {values.shape}"
                )
            bad = ~np.isfinite(values)
            if bad.any():
                raise ValueError(
                    f"score_fn returned {int(bad.sum())} non-finite score(s) (NaN or inf) out of {expected}, "
                    f"first at batch position {int(np.flatnonzero(bad)[0])}: {values[bad][0]}"
                )
            out[begin : begin + expected] = values
        return out

    # ------------------------------------------------------------------ storage hooks

    def add(  # type: ignore[override]
        self,
        obs: dict[str, np.ndarray],
        next_obs: dict[str, np.ndarray],
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        # Upstream zeroes the length of an old episode as soon as its first cell is overwritten: drop its scores
        # with it, so that overwritten episodes leave episode_scores() and the priorities.
        for env_idx in range(self.n_envs):
            episode_length = self.ep_length[self.pos, env_idx]
            if episode_length > 0:
                episode_start = self.ep_start[self.pos, env_idx]
                rows = np.arange(self.pos, episode_start + episode_length) % self.buffer_size
                self._transition_scores[rows, env_idx] = np.nan
                self._episode_score_at_start[episode_start, env_idx] = np.nan
                self._episode_id_at_start[episode_start, env_idx] = -1
                self._invalidate_cache()
        self._transition_scores[self.pos] = np.nan  # the new transition is unscored until its episode finishes
        super().add(obs, next_obs, action, reward, done, infos)
        self._score_pending_episodes()

    def _compute_episode_length(self, env_idx: int) -> None:
        """Upstream bookkeeping of a finished episode, plus its id and (if a scorer is attached) its scores."""
        episode_start = int(self._current_ep_start[env_idx])
        super()._compute_episode_length(env_idx)
        self._episode_id_at_start[episode_start, env_idx] = self._n_finished_episodes
        self._new_episodes.append((episode_start, env_idx, self._n_finished_episodes))
        self._n_finished_episodes += 1
        self._episode_score_at_start[episode_start, env_idx] = np.nan
        self._pending_episodes.append((episode_start, env_idx))
        self._invalidate_cache()

    def truncate_last_trajectory(self) -> None:
        """Upstream truncation (called by ``load_replay_buffer``); the truncated episodes are scored if possible."""
        super().truncate_last_trajectory()
        self._score_pending_episodes()

    def _score_pending_episodes(self) -> None:
        """Score the episodes finished by the last ``add()`` in one call of the score function."""
        if not self._pending_episodes:
            return
        pending, self._pending_episodes = self._pending_episodes, []
        if self._score_fn is None:
            return
        starts = np.array([start for start, _ in pending], dtype=np.int64)
        envs = np.array([env for _, env in pending], dtype=np.int64)
        lengths = self.ep_length[starts, envs]
        keep = lengths > 0
        self._score_episodes(self._score_fn, starts[keep], envs[keep], lengths[keep])

    def _score_episodes(self, score_fn: ScoreFn, starts: np.ndarray, envs: np.ndarray, lengths: np.ndarray) -> int:
        """Recompute the transition scores and episode sums of the given episodes; returns #transitions scored."""
        total = int(lengths.sum())
        if total == 0:
            return 0
        rows, cols = episode_cells(starts, envs, lengths, self.buffer_size)
        seg_begin = np.cumsum(lengths) - lengths
        scores = self._call_score_fn(score_fn, self.observations["observation"][rows, cols])
        self._transition_scores[rows, cols] = scores
        # Sums with reduceat over each episode's own values only: equal episodes get bit-equal scores (exact ties).
        self._episode_score_at_start[starts, envs] = np.add.reduceat(scores.astype(np.float64), seg_begin)
        self._invalidate_cache()
        return total

    def rescore(
        self,
        score_fn: ScoreFn | None = None,
        batch_size: int | None = None,
        newest_episodes: int | None = None,
    ) -> int:
        """
        Recompute the scores of stored transitions (the paper rescores the whole buffer after each model update).

        Only transitions of finished episodes are scored: the episode being collected is scored when it finishes
        (if a score function is attached) or by the next ``rescore``.

        :param score_fn: Score function to use; defaults to the attached one (it is not attached by this call)
        :param batch_size: Observations per call of the score function; defaults to ``score_batch_size``
        :param newest_episodes: Only rescore this many of the most recently finished valid episodes
        :return: Number of transitions scored
        """
        fn = score_fn if score_fn is not None else self._score_fn
        if fn is None:
            raise ValueError("rescore() needs a score function: pass score_fn or attach one with set_score_fn()")
        if score_fn is not None and not callable(score_fn):
            raise TypeError(f"score_fn must be callable, got {type(score_fn).__name__}")
        if newest_episodes is not None and (
            isinstance(newest_episodes, bool) or not isinstance(newest_episodes, (int, np.integer)) or newest_episodes < 0
        ):
            raise ValueError(f"newest_episodes must be a non-negative integer or None, got {newest_episodes!r}")
        if batch_size is not None and (
            isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) or batch_size < 1
        ):
            raise ValueError(f"batch_size must be a positive integer or None, got {batch_size!r}")
        self._pending_episodes = []
        episodes = self.episode_scores()
        starts, envs, lengths = episodes.start_rows, episodes.env_indices, episodes.lengths
        if newest_episodes is not None:
            # episode_scores() is ordered by finishing order: the newest are last.
            n_keep = min(int(newest_episodes), starts.shape[0])
            first = starts.shape[0] - n_keep
            starts, envs, lengths = starts[first:], envs[first:], lengths[first:]
        previous_batch_size = self.score_batch_size
        if batch_size is not None:
            self.score_batch_size = int(batch_size)
        try:
            return self._score_episodes(fn, starts, envs, lengths)
        finally:
            self.score_batch_size = previous_batch_size

    # ------------------------------------------------------------------ cached episode table and priorities

    def _invalidate_cache(self) -> None:
        """Mark the episode table and the priorities as out of date (episodes or scores changed)."""
        self._cache: EpisodeScores | None = None
        self._cache_priorities: np.ndarray | None = None
        self._cache_cdf: np.ndarray | None = None
        self._cache_n_scored = 0

    def _episode_table(self) -> EpisodeScores:
        """
        Valid finished episodes, oldest first, rebuilt only after episodes or scores changed.

        The rebuild is incremental, O(number of episodes): the last table plus the episodes finished since, each
        re-validated by a gather (its start cell still has ``ep_length > 0`` and its id), with scores re-read from
        the start cells. Only the first build after unpickling scans the whole storage.
        """
        if self._cache is not None:
            return self._cache
        base = self._table_base
        if base is None:
            rows = np.arange(self.buffer_size, dtype=np.int64)[:, None]
            # Episode start cells: valid (ep_length > 0) and the episode starts here (holds after wrap-around too).
            start_rows, env_indices = np.nonzero((self.ep_length > 0) & (self.ep_start == rows))
            ids = self._episode_id_at_start[start_rows, env_indices]
            order = np.argsort(ids, kind="stable")
            start_rows, env_indices, ids = start_rows[order].astype(np.int64), env_indices[order].astype(np.int64), ids[order]
        else:
            start_rows, env_indices, ids = base.start_rows, base.env_indices, base.episode_ids
            if self._new_episodes:
                new = np.array(self._new_episodes, dtype=np.int64)  # (start_row, env_idx, id), in finishing order
                start_rows = np.concatenate((start_rows, new[:, 0]))
                env_indices = np.concatenate((env_indices, new[:, 1]))
                ids = np.concatenate((ids, new[:, 2]))
            # Overwritten episodes have ep_length 0 at their start; a start cell reused by a newer episode has its id.
            valid = (self.ep_length[start_rows, env_indices] > 0) & (self._episode_id_at_start[start_rows, env_indices] == ids)
            start_rows, env_indices, ids = start_rows[valid], env_indices[valid], ids[valid]
        self._new_episodes = []
        scores = self._episode_score_at_start[start_rows, env_indices]
        table = EpisodeScores(
            start_rows=start_rows,
            env_indices=env_indices,
            lengths=self.ep_length[start_rows, env_indices],
            scores=scores,
            episode_ids=ids,
        )
        for array in table:
            array.flags.writeable = False
        self._cache = self._table_base = table
        self._cache_n_scored = int(np.count_nonzero(~np.isnan(scores)))
        self._cache_priorities = None
        self._cache_cdf = None
        return table

    def _priorities_and_cdf(self) -> tuple[np.ndarray, np.ndarray]:
        table = self._episode_table()
        if self._cache_priorities is None or self._cache_cdf is None:
            n = table.scores.shape[0]
            if n == 0:
                priorities = np.zeros(0, dtype=np.float64)
            elif self._cache_n_scored == 0:
                priorities = np.full(n, 1.0 / n)
            else:
                priorities = episode_priorities(table.scores, self.prioritization, self.alpha)
            cdf = cumulative_distribution(priorities) if n > 0 else np.zeros(0, dtype=np.float64)
            priorities.flags.writeable = False
            self._cache_priorities, self._cache_cdf = priorities, cdf
        return self._cache_priorities, self._cache_cdf

    # ------------------------------------------------------------------ public read access

    @property
    def transition_scores(self) -> np.ndarray:
        """
        Read-only view (buffer_size, n_envs) of the transition scores, aligned with the storage arrays: cell
        ``[t, e]`` holds CAI(``observations["observation"][t, e]``), the score of the transition stored there.
        NaN where the cell is empty, belongs to an unfinished or overwritten episode, or is not scored yet.
        """
        view = self._transition_scores.view()
        view.flags.writeable = False
        return view

    def episode_scores(self) -> EpisodeScores:
        """Valid finished episodes (oldest first) with their scores; the arrays are read-only."""
        return self._episode_table()

    def episode_priorities(self) -> np.ndarray:
        """
        The sampling distribution over the episodes of :meth:`episode_scores` (same order), summing to 1.

        Uniform while no episode has a score, or when ``prioritization="uniform"``.
        """
        return self._priorities_and_cdf()[0]

    @property
    def has_scores(self) -> bool:
        """Whether at least one valid finished episode has a score (prioritized sampling is then active)."""
        self._episode_table()
        return self._cache_n_scored > 0

    @property
    def n_episodes(self) -> int:
        """Number of valid finished episodes (the ones that can be sampled)."""
        return int(self._episode_table().start_rows.shape[0])

    def score_stats(self) -> dict[str, float]:
        """
        Summary for logging: transition-score mean/std/percentiles/max, mean episode score, the share of the
        sampling mass held by the top 1 % of episodes (at least one) and by the top 10 episodes, and counts.
        Score entries are NaN while nothing is scored.
        """
        table = self._episode_table()
        priorities, _ = self._priorities_and_cdf()
        valid = self._transition_scores[self.ep_length > 0]
        valid = valid[~np.isnan(valid)].astype(np.float64)
        stats: dict[str, float] = {
            "n_episodes": float(table.start_rows.shape[0]),
            "n_scored_episodes": float(self._cache_n_scored),
            "n_scored_transitions": float(valid.shape[0]),
        }
        if valid.shape[0] > 0:
            p50, p90, p99 = np.percentile(valid, [50, 90, 99])
            stats.update(
                score_mean=float(valid.mean()),
                score_std=float(valid.std()),
                score_p50=float(p50),
                score_p90=float(p90),
                score_p99=float(p99),
                score_max=float(valid.max()),
                episode_score_mean=float(np.nanmean(table.scores)),
            )
        else:
            for key in ("score_mean", "score_std", "score_p50", "score_p90", "score_p99", "score_max", "episode_score_mean"):
                stats[key] = float("nan")
        if priorities.shape[0] > 0:
            sorted_p = np.sort(priorities)[::-1]
            n_top = max(1, int(np.ceil(0.01 * sorted_p.shape[0])))
            stats["top1pct_priority_mass"] = float(sorted_p[:n_top].sum())
            stats["top10_priority_mass"] = float(sorted_p[:10].sum())
        else:
            stats["top1pct_priority_mass"] = float("nan")
            stats["top10_priority_mass"] = float("nan")
        return stats

    # ------------------------------------------------------------------ sampling

    def _sample_indices(self, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
        """Choose (batch_indices, env_indices): upstream-uniform, or episode by priority then step uniformly."""
        if self.prioritization == "uniform" or not self.has_scores:
            if self.require_scores and self.prioritization != "uniform":
                raise RuntimeError(
                    f"CAIHerReplayBuffer(prioritization={self.prioritization!r}, require_scores=True) has no CAI "
                    "score yet: attach a score function (set_score_fn) or call rescore() before sampling"
                )
            # Exactly upstream HerReplayBuffer.sample(): same RNG calls, hence the same batches for the same seed.
            is_valid = self.ep_length > 0
            if not np.any(is_valid):
                raise RuntimeError(
                    "Unable to sample before the end of the first episode. We recommend choosing a value "
                    "for learning_starts that is greater than the maximum number of timesteps in the environment."
                )
            valid_indices = np.flatnonzero(is_valid)
            sampled_indices = np.random.choice(valid_indices, size=batch_size, replace=True)
            batch_indices, env_indices = np.unravel_index(sampled_indices, is_valid.shape)
            return batch_indices, env_indices
        table = self._episode_table()
        _, cdf = self._priorities_and_cdf()
        episodes = sample_from_cdf(cdf, batch_size)
        lengths = table.lengths[episodes]
        offsets = np.random.randint(0, lengths)  # a step uniformly inside the episode
        batch_indices = (table.start_rows[episodes] + offsets) % self.buffer_size
        return batch_indices, table.env_indices[episodes]

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> DictReplayBufferSamples:  # type: ignore[override]
        """
        Sample a batch: prioritized (or uniform) transitions, then upstream's deterministic split into the first
        ``int(her_ratio * batch_size)`` relabeled samples and the remaining real ones.

        :param batch_size: Number of transitions
        :param env: VecNormalize to normalize observations and rewards with (as upstream)
        :return: Samples
        """
        batch_indices, env_indices = self._sample_indices(batch_size)
        nb_virtual = int(self.her_ratio * batch_size)
        virtual_batch_indices, real_batch_indices = np.split(batch_indices, [nb_virtual])
        virtual_env_indices, real_env_indices = np.split(env_indices, [nb_virtual])

        real_data = self._get_real_samples(real_batch_indices, real_env_indices, env)
        virtual_data = self._get_virtual_samples(virtual_batch_indices, virtual_env_indices, env)

        observations = {
            key: th.cat((real_data.observations[key], virtual_data.observations[key])) for key in virtual_data.observations
        }
        next_observations = {
            key: th.cat((real_data.next_observations[key], virtual_data.next_observations[key]))
            for key in virtual_data.next_observations
        }
        return DictReplayBufferSamples(
            observations=observations,
            actions=th.cat((real_data.actions, virtual_data.actions)),
            next_observations=next_observations,
            dones=th.cat((real_data.dones, virtual_data.dones)),
            rewards=th.cat((real_data.rewards, virtual_data.rewards)),
        )

    # ------------------------------------------------------------------ scores into compute_reward

    def _env_wants_scores(self) -> bool:
        """
        Whether the training env applies a CAI bonus, i.e. exposes a truthy ``cai_bonus_enabled``.

        Asked once per env through ``VecEnv.has_attr``/``get_attr`` (which use ``get_wrapper_attr``, so the attribute
        is found beneath Monitor and other gymnasium wrappers; VecNormalize forwards both), then cached.
        """
        if self.env is None:
            return False
        if self._bonus_enabled is None:
            wants = False
            if self.env.has_attr(BONUS_ATTR):
                wants = bool(self.env.get_attr(BONUS_ATTR, indices=[0])[0])
            self._bonus_enabled = wants
        return self._bonus_enabled

    def _scores_for(self, batch_indices: np.ndarray, env_indices: np.ndarray) -> np.ndarray:
        """Current scores of the given cells as float64; unscored cells give 0 (no bonus)."""
        scores = self._transition_scores[batch_indices, env_indices].astype(np.float64)
        return np.nan_to_num(scores, nan=0.0)

    def _score_infos(self, batch_indices: np.ndarray, env_indices: np.ndarray) -> list[dict[str, Any]]:
        """Info dicts for ``compute_reward``: the stored ones if ``copy_info_dict`` (copied), plus ``cai_score``."""
        scores = self._scores_for(batch_indices, env_indices).tolist()
        if self.copy_info_dict:
            # Deep copy as upstream does for relabeled samples: compute_reward may modify its infos.
            stored = copy.deepcopy(self.infos[batch_indices, env_indices])
            for info, score in zip(stored, scores, strict=True):
                info[SCORE_INFO_KEY] = score
            return list(stored)
        return [{SCORE_INFO_KEY: score} for score in scores]

    def _compute_rewards(
        self, next_achieved_goal: np.ndarray, desired_goal: np.ndarray, infos: list[dict[str, Any]]
    ) -> np.ndarray:
        assert self.env is not None, "CAIHerReplayBuffer needs a VecEnv to compute rewards: call set_env()"
        rewards = self.env.env_method("compute_reward", next_achieved_goal, desired_goal, infos, indices=[0])
        return np.asarray(rewards[0]).astype(np.float32).reshape(-1)

    def _bonus_active(self, n_samples: int) -> bool:
        return n_samples > 0 and self._env_wants_scores() and self.has_scores

    def _get_real_samples(
        self,
        batch_indices: np.ndarray,
        env_indices: np.ndarray,
        env: VecNormalize | None = None,
    ) -> DictReplayBufferSamples:
        """
        Upstream real samples; with a bonus env, their rewards are recomputed by ``compute_reward`` from the stored
        next achieved goal and desired goal plus the current scores (stored rewards are extrinsic, from ``step()``).
        """
        data = super()._get_real_samples(batch_indices, env_indices, env)
        if not self._bonus_active(len(batch_indices)):
            return data
        rewards = self._compute_rewards(
            self.next_observations["achieved_goal"][batch_indices, env_indices],
            self.observations["desired_goal"][batch_indices, env_indices],
            self._score_infos(batch_indices, env_indices),
        )
        return data._replace(rewards=self.to_torch(self._normalize_reward(rewards.reshape(-1, 1), env)))

    def _get_virtual_samples(
        self,
        batch_indices: np.ndarray,
        env_indices: np.ndarray,
        env: VecNormalize | None = None,
    ) -> DictReplayBufferSamples:
        """
        Upstream relabeled samples; with a bonus env, the infos handed to ``compute_reward`` carry ``cai_score``.
        The RNG use (``_sample_goals``) is the same as upstream's.
        """
        if not self._bonus_active(len(batch_indices)):
            return super()._get_virtual_samples(batch_indices, env_indices, env)
        obs = {key: obs[batch_indices, env_indices, :] for key, obs in self.observations.items()}
        next_obs = {key: obs[batch_indices, env_indices, :] for key, obs in self.next_observations.items()}
        infos = self._score_infos(batch_indices, env_indices)
        new_goals = self._sample_goals(batch_indices, env_indices)
        obs["desired_goal"] = new_goals
        next_obs["desired_goal"] = new_goals
        # r_t depends on the achieved goal after the action, as upstream: compute_reward(next_ag, new goal).
        rewards = self._compute_rewards(next_obs["achieved_goal"], new_goals, infos)
        obs_ = self._normalize_obs(obs, env)
        next_obs_ = self._normalize_obs(next_obs, env)
        assert isinstance(obs_, dict) and isinstance(next_obs_, dict)
        return DictReplayBufferSamples(
            observations={key: self.to_torch(value) for key, value in obs_.items()},
            actions=self.to_torch(self.actions[batch_indices, env_indices]),
            next_observations={key: self.to_torch(value) for key, value in next_obs_.items()},
            dones=self.to_torch(
                self.dones[batch_indices, env_indices] * (1 - self.timeouts[batch_indices, env_indices])
            ).reshape(-1, 1),
            rewards=self.to_torch(self._normalize_reward(rewards.reshape(-1, 1), env)),
        )

    # ------------------------------------------------------------------ env and pickling

    def set_env(self, env: VecEnv) -> None:
        """Set the env (after loading); the bonus detection is redone for it."""
        super().set_env(env)
        self._bonus_enabled = None

    def __getstate__(self) -> dict[str, Any]:
        """
        State for pickling (``model.save_replay_buffer``): upstream drops ``env``; this also drops the score
        function (a torch model or closure must not end up in the pickle) and the derived caches. Scores,
        episode scores and finishing order are kept, so priorities are identical after loading.
        """
        state = super().__getstate__()
        state["_score_fn"] = None
        state["_bonus_enabled"] = None
        state["_pending_episodes"] = []
        state["_new_episodes"] = []
        for key in ("_cache", "_cache_priorities", "_cache_cdf", "_table_base"):
            state[key] = None
        state["_cache_n_scored"] = 0
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        """Restore; call ``set_env()`` (``load_replay_buffer`` does) and re-attach the score function."""
        super().__setstate__(state)
        self._invalidate_cache()
