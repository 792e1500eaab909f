"""
The episode table of an SB3 ``HerReplayBuffer``: where each finished episode lies in the storage.

``HerReplayBuffer`` records per storage cell ``(row, env)`` the row its episode started at (``ep_start``) and the
episode's length (``ep_length``, written when the episode finishes and set back to 0 as soon as the buffer starts
overwriting it). So a transition can be sampled iff ``ep_length > 0``, and the first transition of an episode is the
cell whose recorded start is its own row, which holds after wrap-around too. Episodes may wrap around the end of the
storage.

:func:`scan_episodes` reads the table of any HER buffer (duck-typed on ``ep_start`` and ``ep_length``, no SB3
import); :class:`EpisodeScoreBook` keeps the table of :class:`sb3_cai.CAIHerReplayBuffer` up to date incrementally,
together with the CAI scores of its transitions and episodes and the cached sampling distribution.
"""

from typing import Any, NamedTuple

import numpy as np

from sb3_cai.priorities import cumulative_distribution, episode_priorities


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


class EpisodeTable(NamedTuple):
    """
    Finished, intact episodes of a HER buffer, one entry per episode.

    :param start_rows: Row (index along ``buffer_size``) of each episode's first transition
    :param env_indices: Column (environment index) of each episode
    :param lengths: Number of transitions of each episode (an episode may wrap around the end of the buffer)
    :param scores: Episode score = sum of its transition scores; NaN while the episode is unscored (always NaN in
        the table of a buffer without scores)
    :param episode_ids: Running count of finished episodes at the time each one finished (0 = first ever); -1 where
        the buffer does not count them
    """

    start_rows: np.ndarray
    env_indices: np.ndarray
    lengths: np.ndarray
    scores: np.ndarray
    episode_ids: np.ndarray

    def cells(self, buffer_size: int) -> tuple[np.ndarray, np.ndarray]:
        """
        :param buffer_size: Rows of the storage
        :return: ``(rows, envs)`` of every transition of the table's episodes, see :func:`episode_cells`
        """
        return episode_cells(self.start_rows, self.env_indices, self.lengths, buffer_size)


def her_episode_arrays(buffer: Any) -> tuple[np.ndarray, np.ndarray]:
    """
    The ``ep_start`` and ``ep_length`` arrays of a HER buffer, checked.

    :param buffer: A ``HerReplayBuffer`` or anything with its two ``(buffer_size, n_envs)`` integer arrays
    :return: ``(ep_start, ep_length)``
    """
    try:
        ep_start, ep_length = np.asarray(buffer.ep_start), np.asarray(buffer.ep_length)
    except AttributeError as error:
        raise TypeError(f"buffer must have the ep_start/ep_length arrays of an SB3 HerReplayBuffer: {error}") from None
    if ep_length.ndim != 2 or ep_start.shape != ep_length.shape:
        raise ValueError(
            f"ep_start and ep_length must both have shape (buffer_size, n_envs), got {ep_start.shape}, {ep_length.shape}"
        )
    return ep_start, ep_length


def episode_start_cells(ep_start: np.ndarray, ep_length: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """
    The first cell of every finished, intact episode, in storage order (row by row, env by env).

    :param ep_start: ``HerReplayBuffer.ep_start``, shape (buffer_size, n_envs)
    :param ep_length: ``HerReplayBuffer.ep_length``, same shape
    :return: ``(start_rows, env_indices)``, int64
    """
    rows = np.arange(ep_length.shape[0], dtype=np.int64)[:, None]
    start_rows, env_indices = np.nonzero((ep_length > 0) & (ep_start == rows))
    return start_rows.astype(np.int64), env_indices.astype(np.int64)


def scan_episodes(buffer: Any) -> EpisodeTable:
    """
    The episode table of any HER buffer, read from its storage, in storage order; no scores, no ids.

    :param buffer: A ``HerReplayBuffer`` or anything with its ``ep_start`` and ``ep_length`` arrays
    :return: The table, ``scores`` all NaN and ``episode_ids`` all -1
    """
    ep_start, ep_length = her_episode_arrays(buffer)
    start_rows, env_indices = episode_start_cells(ep_start, ep_length)
    n = start_rows.shape[0]
    lengths = ep_length[start_rows, env_indices].astype(np.int64)
    return EpisodeTable(start_rows, env_indices, lengths, np.full(n, np.nan), np.full(n, -1, dtype=np.int64))


class EpisodeScoreBook:
    """
    The CAI scores of a HER storage and its episode table, oldest episode first, with the sampling distribution.

    Cell ``[t, e]`` of :attr:`transition_scores` holds the score of the transition stored there; an episode's score
    (the sum over its transitions) and its finishing number are kept at its start cell. The owning buffer reports
    every storage event (:meth:`overwrite_row`, :meth:`finish_episode`, :meth:`set_scores`); the table and the
    priorities are then rebuilt on the next read only. The rebuild is incremental, O(number of episodes): the last
    table plus the episodes finished since, each re-validated by a gather (its start cell still has
    ``ep_length > 0`` and its id), with scores re-read from the start cells. Only the first build after unpickling
    scans the whole storage.

    :param ep_start: The buffer's ``ep_start`` array (read, never written; upstream updates it in place)
    :param ep_length: The buffer's ``ep_length`` array (likewise)
    """

    def __init__(self, ep_start: np.ndarray, ep_length: np.ndarray):
        shape = ep_length.shape
        self.buffer_size = int(shape[0])
        self.ep_start, self.ep_length = ep_start, ep_length
        #: Score of the transition stored in each cell (= CAI of its start state); NaN where unscored or invalid.
        self.transition_scores = np.full(shape, np.nan, dtype=np.float32)
        # Per finished episode, stored at its start cell: its score (sum) and its finishing number.
        self.episode_score_at_start = np.full(shape, np.nan, dtype=np.float64)
        self.episode_id_at_start = np.full(shape, -1, dtype=np.int64)
        self.n_finished = 0
        # The last table built (None: scan the storage) and the episodes finished since: (start_row, env_idx, id).
        self._base: EpisodeTable | None = None
        self._new: list[tuple[int, int, int]] = []
        self.invalidate()

    def attach(self, ep_start: np.ndarray, ep_length: np.ndarray) -> None:
        """Point at the buffer's bookkeeping arrays again (after unpickling, which drops them from the book's state)."""
        self.ep_start, self.ep_length = ep_start, ep_length

    # ------------------------------------------------------------------ storage events

    def invalidate(self, rescan: bool = False) -> None:
        """
        Mark the table and the priorities as out of date (episodes or scores changed).

        :param rescan: Also forget the last table, so that the next read scans the storage (as after unpickling)
        """
        if rescan:
            self._base, self._new = None, []
        self._table: EpisodeTable | None = None
        self._n_scored = 0
        self._priorities: tuple[str, float, np.ndarray, np.ndarray] | None = None  # (mode, alpha, priorities, cdf)

    def overwrite_row(self, row: int) -> None:
        """
        Forget what row ``row`` is about to overwrite: upstream ``add()`` then zeroes the length of each old
        episode that has a cell there, so its transition scores and its episode score go with it.
        """
        for env_idx in np.flatnonzero(self.ep_length[row] > 0):
            start, length = self.ep_start[row, env_idx], self.ep_length[row, env_idx]
            self.transition_scores[np.arange(row, start + length) % self.buffer_size, env_idx] = np.nan
            self.episode_score_at_start[start, env_idx] = np.nan
            self.episode_id_at_start[start, env_idx] = -1
            self.invalidate()
        self.transition_scores[row] = np.nan  # the new transition is unscored until its episode finishes

    def finish_episode(self, start_row: int, env_idx: int) -> None:
        """Give the episode that just finished at ``(start_row, env_idx)`` the next finishing number, unscored."""
        self.episode_id_at_start[start_row, env_idx] = self.n_finished
        self._new.append((start_row, env_idx, self.n_finished))
        self.n_finished += 1
        self.episode_score_at_start[start_row, env_idx] = np.nan
        self.invalidate()

    def set_scores(self, starts: np.ndarray, envs: np.ndarray, lengths: np.ndarray, scores: np.ndarray) -> None:
        """
        Store new transition scores of whole episodes and their sums.

        :param starts: First row of each episode
        :param envs: Column of each episode
        :param lengths: Transitions of each episode, each >= 1
        :param scores: float32 scores of their cells, in the order of :func:`episode_cells`
        """
        rows, cols = episode_cells(starts, envs, lengths, self.buffer_size)
        self.transition_scores[rows, cols] = scores
        # Sums with reduceat over each episode's own values only: equal episodes get bit-equal scores (exact ties).
        self.episode_score_at_start[starts, envs] = np.add.reduceat(scores.astype(np.float64), np.cumsum(lengths) - lengths)
        self.invalidate()

    # ------------------------------------------------------------------ reads

    def table(self) -> EpisodeTable:
        """The valid finished episodes, oldest first (finishing order), as read-only arrays."""
        if self._table is not None:
            return self._table
        if self._base is None:
            start_rows, env_indices = episode_start_cells(self.ep_start, self.ep_length)
            ids = self.episode_id_at_start[start_rows, env_indices]
            order = np.argsort(ids, kind="stable")
            start_rows, env_indices, ids = start_rows[order], env_indices[order], ids[order]
        else:
            start_rows, env_indices, ids = self._base.start_rows, self._base.env_indices, self._base.episode_ids
            if self._new:
                new = np.array(self._new, dtype=np.int64)  # in finishing order
                start_rows = np.concatenate((start_rows, new[:, 0]))
                env_indices = np.concatenate((env_indices, new[:, 1]))
                ids = np.concatenate((ids, new[:, 2]))
            # Overwritten episodes have ep_length 0 at their start; a start cell reused by a newer episode has its id.
            valid = (self.ep_length[start_rows, env_indices] > 0) & (self.episode_id_at_start[start_rows, env_indices] == ids)
            start_rows, env_indices, ids = start_rows[valid], env_indices[valid], ids[valid]
        self._new = []
        scores = self.episode_score_at_start[start_rows, env_indices]
        table = EpisodeTable(start_rows, env_indices, self.ep_length[start_rows, env_indices], scores, ids)
        for array in table:
            array.flags.writeable = False
        self._table = self._base = table
        self._n_scored = int(np.count_nonzero(~np.isnan(scores)))
        return table

    @property
    def n_scored(self) -> int:
        """Number of valid finished episodes with a score."""
        self.table()
        return self._n_scored

    def priorities(self, prioritization: str, alpha: float) -> tuple[np.ndarray, np.ndarray]:
        """
        The sampling distribution over the episodes of :meth:`table` (same order) and its CDF, cached.

        :param prioritization: Mode, see :func:`sb3_cai.priorities.episode_priorities`
        :param alpha: Priority exponent
        :return: ``(priorities, cdf)``; uniform while no episode has a score
        """
        table = self.table()
        cached = self._priorities
        if cached is not None and cached[:2] == (prioritization, alpha):
            return cached[2], cached[3]
        n = table.scores.shape[0]
        if n == 0:
            priorities = np.zeros(0, dtype=np.float64)
        elif self._n_scored == 0:
            priorities = np.full(n, 1.0 / n)
        else:
            priorities = episode_priorities(table.scores, prioritization, alpha)
        cdf = cumulative_distribution(priorities) if n > 0 else np.zeros(0, dtype=np.float64)
        priorities.flags.writeable = False
        self._priorities = (prioritization, alpha, priorities, cdf)
        return priorities, cdf

    def stats(self, prioritization: str, alpha: float) -> dict[str, float]:
        """
        Summary for logging: transition-score mean/std/percentiles/max, mean episode score, the share of the
        sampling mass held by the top 1 % of episodes (at least one) and by the top 10 episodes, and counts.
        Score entries are NaN while nothing is scored.

        :param prioritization: Mode of the sampling distribution
        :param alpha: Its exponent
        :return: The figures by name
        """
        table = self.table()
        priorities, _ = self.priorities(prioritization, alpha)
        valid = self.transition_scores[self.ep_length > 0]
        valid = valid[~np.isnan(valid)].astype(np.float64)
        stats: dict[str, float] = {
            "n_episodes": float(table.start_rows.shape[0]),
            "n_scored_episodes": float(self._n_scored),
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

    # ------------------------------------------------------------------ pickling

    def __getstate__(self) -> dict[str, Any]:
        """The scores and finishing numbers; not the buffer's arrays (the buffer re-attaches them) nor the caches."""
        state = self.__dict__.copy()
        state.update(ep_start=None, ep_length=None, _base=None, _new=[], _table=None, _n_scored=0, _priorities=None)
        return state
