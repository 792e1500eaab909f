"""
Episode-priority math for :class:`sb3_cai.CAIHerReplayBuffer`: pure numpy, no SB3.

The paper (Seitzer et al., 2021, Sec. 3 of ``cai-method.md``) samples an episode with probability
``p_i ∝ rank_i^-α`` (rank 1 = highest episode score, α = 1), then a step uniformly inside it.
These helpers turn a vector of episode scores into that distribution and draw from it with a cached CDF,
so that a buffer only recomputes them when scores or episodes change.
"""

from typing import Literal

import numpy as np

from sb3_cai.config import PRIORITIZATIONS, CAISettings, check_setting

PrioritizationMode = Literal["rank", "proportional", "uniform"]
PRIORITIZATION_MODES: tuple[str, ...] = PRIORITIZATIONS

#: Floor added to proportional priorities, so that an episode whose score is zero (or unknown) is still
#: sampled now and then instead of never (the same role as PER's epsilon).
PROPORTIONAL_EPS = 1e-6


def validate_prioritization(prioritization: str, alpha: float) -> None:
    """
    Check a prioritization mode and exponent, raising a ``ValueError`` that names the problem.

    :param prioritization: One of ``"rank"``, ``"proportional"``, ``"uniform"``
    :param alpha: Priority exponent, finite and > 0
    """
    if prioritization not in PRIORITIZATION_MODES:
        raise ValueError(f"Unknown prioritization mode {prioritization!r}: use one of {list(PRIORITIZATION_MODES)}")
    if not isinstance(alpha, (int, float, np.floating, np.integer)) or isinstance(alpha, bool):
        raise ValueError(f"alpha must be a number, got {alpha!r}")
    if not np.isfinite(alpha):
        raise ValueError(f"alpha must be finite, got {alpha!r}")
    check_setting(CAISettings, "alpha", alpha)


def average_ranks_descending(scores: np.ndarray) -> np.ndarray:
    """
    Rank scores from the highest (rank 1) to the lowest, giving tied scores the mean of the ranks they span
    ("fractional ranking", scipy's ``rankdata(-scores, method="average")``).

    Ties therefore get exactly equal priorities whatever the storage order of the episodes, and a buffer whose
    scores are all equal (e.g. an untrained model) samples uniformly. NaN scores (unscored episodes) rank after
    every finite score and are tied among themselves.

    :param scores: Episode scores, shape (n,)
    :return: float64 ranks in [1, n], shape (n,)
    """
    scores = np.asarray(scores, dtype=np.float64)
    n = scores.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.float64)
    # Map NaN to -inf so that unscored episodes sort last; -inf itself cannot come from a validated score_fn.
    keys = np.where(np.isnan(scores), -np.inf, scores)
    # Any sort order works: tied values get the same averaged rank whatever their relative order.
    order = np.argsort(-keys)
    sorted_keys = keys[order]
    # Boundaries of runs of equal values in the sorted order.
    new_group = np.empty(n, dtype=bool)
    new_group[0] = True
    new_group[1:] = sorted_keys[1:] != sorted_keys[:-1]
    group_id = np.cumsum(new_group) - 1
    group_first = np.flatnonzero(new_group)  # 0-based position of the first element of each run
    group_last = np.append(group_first[1:], n) - 1
    group_rank = (group_first + group_last) / 2.0 + 1.0
    ranks = np.empty(n, dtype=np.float64)
    ranks[order] = group_rank[group_id]
    return ranks


def episode_priorities(scores: np.ndarray, prioritization: str, alpha: float) -> np.ndarray:
    """
    Sampling distribution over episodes.

    - ``"rank"``: ``p_i ∝ rank_i^-α`` with :func:`average_ranks_descending` (the paper's choice, α = 1).
    - ``"proportional"``: ``p_i ∝ (max(score_i, 0) + PROPORTIONAL_EPS)^α``; NaN scores count as 0.
    - ``"uniform"``: ``p_i = 1 / n``.

    :param scores: Episode scores, shape (n,), NaN for unscored episodes
    :param prioritization: Mode, see above
    :param alpha: Priority exponent
    :return: float64 probabilities summing to 1, shape (n,); empty when n == 0
    """
    validate_prioritization(prioritization, alpha)
    scores = np.asarray(scores, dtype=np.float64)
    n = scores.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.float64)
    if prioritization == "uniform":
        weights = np.ones(n, dtype=np.float64)
    elif prioritization == "rank":
        weights = average_ranks_descending(scores) ** (-float(alpha))
    else:
        clean = np.where(np.isnan(scores), 0.0, np.maximum(scores, 0.0))
        weights = (clean + PROPORTIONAL_EPS) ** float(alpha)
    total = weights.sum()
    if not np.isfinite(total) or total <= 0.0:  # e.g. overflow with a huge alpha: fall back to uniform
        return np.full(n, 1.0 / n)
    return weights / total


def cumulative_distribution(probabilities: np.ndarray) -> np.ndarray:
    """
    CDF for :func:`sample_from_cdf`: the cumulative sum with its last entry forced to exactly 1.

    :param probabilities: Probabilities, shape (n,), n >= 1
    :return: Non-decreasing float64 array ending in 1.0
    """
    cdf = np.cumsum(probabilities, dtype=np.float64)
    cdf /= cdf[-1]
    cdf[-1] = 1.0
    return cdf


def sample_from_cdf(cdf: np.ndarray, size: int) -> np.ndarray:
    """
    Draw ``size`` indices from the distribution whose CDF is ``cdf`` (inverse transform with ``searchsorted``,
    O(size · log n)). Uses numpy's global RNG, like SB3's buffers, so ``set_random_seed`` makes it reproducible.

    :param cdf: Output of :func:`cumulative_distribution`
    :param size: Number of draws
    :return: int64 indices in [0, len(cdf))
    """
    u = np.random.random(size)
    idx = np.searchsorted(cdf, u, side="right")
    # u < 1 = cdf[-1] always, but guard against any round-off anyway.
    return np.minimum(idx, cdf.shape[0] - 1).astype(np.int64)
