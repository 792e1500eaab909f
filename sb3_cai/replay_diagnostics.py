"""
What a :class:`~sb3_cai.CAIHerReplayBuffer` replays: how much of the sampling mass lands on steps where the object moved.

The priorities only help if they send the agent's updates to the informative part of its experience. A cheap,
env-agnostic view of that part: the steps in which the achieved goal (the object, in Fetch) changed by at least a
threshold. In FetchPush and FetchPickAndPlace the object moves only when the robot moves it (or it is still sliding or
falling afterwards), so "moved" is a proxy of influence there; in FetchRotTable the table moves it too, which is why
it is a proxy and not a label. These functions compare the share of moved steps in replayed batches under the buffer's
episode priorities (or, for :class:`~sb3_cai.PrioritizedHerReplayBuffer`, its transition priorities) with the share
under uniform replay (SB3's ``HerReplayBuffer``: every stored transition equally likely), and correlate the scores
with the movement.
"""

from dataclasses import asdict, dataclass

import numpy as np
from stable_baselines3 import HerReplayBuffer

from sb3_cai.buffers import CAIHerReplayBuffer
from sb3_cai.episodes import EpisodeTable, episode_cells, scan_episodes
from sb3_cai.per import PrioritizedHerReplayBuffer

#: Distance the achieved goal must move in a step for the step to count as "moved" (the default of every diagnostic).
MOVED_THRESHOLD = 1e-3


class _FloatFields:
    """Mixin for the frozen dataclasses below whose fields are all numbers."""

    def as_dict(self) -> dict[str, float]:
        """:return: The fields as a plain dictionary (JSON-friendly)."""
        return {key: float(value) for key, value in asdict(self).items()}  # type: ignore[call-overload]  # subclasses are dataclasses


@dataclass(frozen=True)
class ReplayDiagnostics(_FloatFields):
    """
    Where the replay of a buffer goes, measured against "the achieved goal moved in this step".

    :param n_episodes: Valid finished episodes (the ones that can be sampled).
    :param n_transitions: Their transitions.
    :param moved_threshold: A step counts as moved when ``‖achieved_goal(t+1) − achieved_goal(t)‖ ≥`` this.
    :param moved_step_share: Share of the transitions that moved (= their share in uniformly replayed batches).
    :param moved_episode_share: Share of the episodes with at least one moved step.
    :param replay_moved_step_share: Expected share of moved steps in a batch sampled with the buffer's priorities
        (episode by priority, then a step uniformly within it); equals ``moved_step_share`` for ``"uniform"``.
    :param replay_moved_episode_mass: Sampling mass on episodes with at least one moved step.
    :param enrichment: ``replay_moved_step_share / moved_step_share``: how many times more often than uniform replay
        the batches hold a moved step (1 for uniform replay; NaN when nothing moved).
    :param mean_age: Mean age of the transitions in uniformly replayed batches, in environment steps (rows of the
        buffer written since the transition's episode started).
    :param replay_mean_age: The same under the buffer's priorities (large: the replay dwells on old episodes).
    :param top10_mass: Sampling mass of the 10 most likely episodes.
    :param top10_moved_steps: Mean number of moved steps in those 10 episodes.
    :param score_moved_spearman: Spearman correlation of episode scores with the episodes' numbers of moved steps
        (NaN without scores or without variation).
    :param score_moved_roc_auc: ROC-AUC of the transition scores for telling moved from unmoved steps (NaN without
        scores or when only one class occurs).
    """

    n_episodes: int
    n_transitions: int
    moved_threshold: float
    moved_step_share: float
    moved_episode_share: float
    replay_moved_step_share: float
    replay_moved_episode_mass: float
    enrichment: float
    mean_age: float
    replay_mean_age: float
    top10_mass: float
    top10_moved_steps: float
    score_moved_spearman: float
    score_moved_roc_auc: float


def _check_her_buffer(buffer: object) -> None:
    """Raise ``TypeError`` unless ``buffer`` is a ``HerReplayBuffer`` (which includes :class:`~sb3_cai.CAIHerReplayBuffer`)."""
    if not isinstance(buffer, HerReplayBuffer):
        raise TypeError(f"buffer must be a HerReplayBuffer or CAIHerReplayBuffer, got {type(buffer).__name__}")


def moved_steps(buffer: HerReplayBuffer, threshold: float = MOVED_THRESHOLD) -> np.ndarray:
    """
    Per storage cell, whether the achieved goal moved by at least ``threshold`` from ``observations`` to
    ``next_observations``.

    :param buffer: A ``HerReplayBuffer`` (or :class:`~sb3_cai.CAIHerReplayBuffer`).
    :param threshold: Distance in achieved-goal units (metres in Fetch), > 0.
    :return: Boolean array (buffer_size, n_envs); cells that hold no finished episode's transition are ``False``.
    """
    _check_her_buffer(buffer)
    if not np.isfinite(threshold) or threshold <= 0:
        raise ValueError(f"threshold must be a finite distance > 0, got {threshold!r}")
    change = buffer.next_observations["achieved_goal"] - buffer.observations["achieved_goal"]
    distance = np.linalg.norm(change.reshape(buffer.buffer_size, buffer.n_envs, -1).astype(np.float64), axis=-1)
    return (distance >= threshold) & (buffer.ep_length > 0)


def episode_sums(values: np.ndarray, start_rows: np.ndarray, env_indices: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """
    Sum of ``values`` over each episode's cells ``start, start + 1, …, start + length − 1`` (modulo the buffer size).

    :param values: Array (buffer_size, n_envs).
    :param start_rows: First row of each episode.
    :param env_indices: Column of each episode.
    :param lengths: Number of transitions of each episode, each >= 1 (at most buffer_size).
    :return: Float array of the episodes' sums.
    """
    lengths = np.asarray(lengths, dtype=np.int64)
    if lengths.size == 0:
        return np.zeros(0, dtype=np.float64)
    rows, cols = episode_cells(start_rows, env_indices, lengths, values.shape[0])
    return np.add.reduceat(values[rows, cols].astype(np.float64), np.cumsum(lengths) - lengths)


def _episode_table(buffer: HerReplayBuffer) -> EpisodeTable:
    """The valid finished episodes of any HER buffer: the CAI buffer's own table (with scores), else the storage scan."""
    return buffer.episode_scores() if isinstance(buffer, CAIHerReplayBuffer) else scan_episodes(buffer)


def _episode_ages(buffer: HerReplayBuffer, start_rows: np.ndarray) -> np.ndarray:
    """Rows written since each episode started (itself included): 1 for the newest, larger for older ones."""
    return (buffer.pos - 1 - start_rows) % buffer.buffer_size + 1


def _sampling_mass(
    buffer: HerReplayBuffer, start_rows: np.ndarray, env_indices: np.ndarray, lengths: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """
    Per finished episode (table order), its sampling mass under uniform replay and under the buffer's priorities;
    and, for PER (which draws cells by their own priority, not an episode and then a step uniformly within it), the
    probability of every cell (``None`` for the other buffers).
    """
    # Upstream HER sampling: every stored transition is equally likely, i.e. episodes in proportion to their length.
    uniform = lengths / lengths.sum()
    if isinstance(buffer, CAIHerReplayBuffer) and buffer.prioritization != "uniform":
        return uniform, np.asarray(buffer.episode_priorities(), dtype=np.float64), None
    if isinstance(buffer, PrioritizedHerReplayBuffer):
        cells = buffer.sampling_probabilities()
        return uniform, episode_sums(cells, start_rows, env_indices, lengths), cells
    return uniform, uniform, None


def replay_diagnostics(
    buffer: HerReplayBuffer, moved_threshold: float = MOVED_THRESHOLD, with_scores: bool = True
) -> ReplayDiagnostics:
    """
    Measure how the buffer's sampling distribution relates to the steps in which the achieved goal moved.

    :param buffer: A :class:`~sb3_cai.CAIHerReplayBuffer` (its scores and priorities are read, nothing is changed),
        a :class:`~sb3_cai.PrioritizedHerReplayBuffer` (PER: its transition priorities, no scores) or a plain
        ``HerReplayBuffer`` (uniform replay, no scores: the baseline's figures).
    :param moved_threshold: See :func:`moved_steps`.
    :param with_scores: Also correlate the scores with the movement (Spearman, ROC-AUC); ``False`` leaves both NaN
        and keeps the call cheap enough to log after every model-training round.
    :return: The figures, see :class:`ReplayDiagnostics`.
    """
    moved = moved_steps(buffer, moved_threshold)
    start_rows, env_indices, lengths, scores, _ = _episode_table(buffer)
    if start_rows.shape[0] == 0:
        raise ValueError("The buffer holds no finished episode to diagnose")
    moved_counts = episode_sums(moved, start_rows, env_indices, lengths)
    n_transitions = int(lengths.sum())
    moved_share = float(moved_counts.sum() / n_transitions)
    uniform, priorities, cell_mass = _sampling_mass(buffer, start_rows, env_indices, lengths)
    if cell_mass is None:  # an episode by its mass, then a step uniformly within it
        replay_share = float(np.sum(priorities * moved_counts / lengths))
    else:
        replay_share = float(np.sum(cell_mass[moved]))
    ages = _episode_ages(buffer, start_rows)
    top = np.argsort(-priorities, kind="stable")[:10]
    scored = ~np.isnan(scores)
    spearman = auc = float("nan")
    if with_scores and scored.sum() > 1 and np.ptp(scores[scored]) > 0 and np.ptp(moved_counts[scored]) > 0:
        from scipy import stats

        spearman = float(stats.spearmanr(scores[scored], moved_counts[scored]).statistic)
    if with_scores and isinstance(buffer, CAIHerReplayBuffer):
        from sklearn.metrics import roc_auc_score

        transition_scores = np.asarray(buffer.transition_scores)
        has_score = (buffer.ep_length > 0) & ~np.isnan(transition_scores)
        labels = moved[has_score]
        if labels.any() and not labels.all():
            auc = float(roc_auc_score(labels, transition_scores[has_score]))
    return ReplayDiagnostics(
        n_episodes=int(start_rows.shape[0]),
        n_transitions=n_transitions,
        moved_threshold=float(moved_threshold),
        moved_step_share=moved_share,
        moved_episode_share=float(np.mean(moved_counts > 0)),
        replay_moved_step_share=replay_share,
        replay_moved_episode_mass=float(priorities[moved_counts > 0].sum()),
        enrichment=replay_share / moved_share if moved_share > 0 else float("nan"),
        mean_age=float(np.sum(uniform * ages)),
        replay_mean_age=float(np.sum(priorities * ages)),
        top10_mass=float(priorities[top].sum()),
        top10_moved_steps=float(moved_counts[top].mean()),
        score_moved_spearman=spearman,
        score_moved_roc_auc=auc,
    )


@dataclass(frozen=True)
class GoalRiseDiagnostics(_FloatFields):
    """
    How much replay goes to the episodes in which one coordinate of the achieved goal rose: in Fetch (achieved goal =
    the object's position, last axis = height) the episodes in which the robot lifted the object, the skill that
    FetchPickAndPlace's goals in the air need and FetchPush never asks for.

    :param n_episodes: Valid finished episodes.
    :param rise_threshold: An episode counts as risen when the coordinate went at least this far above its value at the
        episode's first step (at any later step).
    :param axis: The achieved-goal coordinate.
    :param risen_episode_share: Share of the episodes that rose (= their share of the transitions when all episodes have
        the same length, i.e. their mass under uniform HER replay).
    :param uniform_risen_mass: Their sampling mass under uniform replay (every stored transition equally likely).
    :param replay_risen_mass: Their sampling mass under the buffer's episode priorities.
    :param top_decile_mass: Sampling mass of the 10 % most likely episodes (0.1 for uniform replay of equal lengths).
    :param top_decile_risen_share: Share of risen episodes among those 10 % (NaN with fewer than 10 episodes).
    """

    n_episodes: int
    rise_threshold: float
    axis: int
    risen_episode_share: float
    uniform_risen_mass: float
    replay_risen_mass: float
    top_decile_mass: float
    top_decile_risen_share: float


def episode_goal_rise(buffer: HerReplayBuffer, axis: int = -1) -> np.ndarray:
    """
    Per valid finished episode (in the order of the buffer's episode table), how far one achieved-goal coordinate rose
    above its value at the episode's first step: ``max_t next_achieved_goal[t, axis] − achieved_goal[0, axis]``.

    :param buffer: A ``HerReplayBuffer`` (or :class:`~sb3_cai.CAIHerReplayBuffer`).
    :param axis: The achieved-goal coordinate (negative values count from the end).
    :return: Float array, one value per episode (≥ 0 once the coordinate does not fall; can be negative).
    """
    _check_her_buffer(buffer)
    start_rows, env_indices, lengths, _, _ = _episode_table(buffer)
    return _goal_rise(buffer, axis, start_rows, env_indices, lengths)


def _goal_rise(
    buffer: HerReplayBuffer, axis: int, start_rows: np.ndarray, env_indices: np.ndarray, lengths: np.ndarray
) -> np.ndarray:
    """:func:`episode_goal_rise` for the given episodes (from :func:`_episode_table`)."""
    goal_dim = buffer.observations["achieved_goal"].shape[-1]
    if not -goal_dim <= axis < goal_dim:
        raise ValueError(f"axis {axis} is out of range for a {goal_dim}-dim achieved goal")
    if start_rows.shape[0] == 0:
        return np.zeros(0, dtype=np.float64)
    rows, cols = episode_cells(start_rows, env_indices, lengths, buffer.buffer_size)
    achieved = buffer.observations["achieved_goal"].reshape(buffer.buffer_size, buffer.n_envs, goal_dim)
    next_achieved = buffer.next_observations["achieved_goal"].reshape(buffer.buffer_size, buffer.n_envs, goal_dim)
    highest = np.maximum.reduceat(next_achieved[rows, cols, axis].astype(np.float64), np.cumsum(lengths) - lengths)
    return highest - achieved[start_rows, env_indices, axis].astype(np.float64)


def goal_rise_diagnostics(buffer: HerReplayBuffer, rise_threshold: float = 0.02, axis: int = -1) -> GoalRiseDiagnostics:
    """
    Sampling mass on the episodes in which an achieved-goal coordinate rose (Fetch: the object was lifted), under
    uniform replay and under the buffer's priorities.

    :param buffer: A :class:`~sb3_cai.CAIHerReplayBuffer` (its priorities are read, nothing is changed), a
        :class:`~sb3_cai.PrioritizedHerReplayBuffer` (an episode's mass: its transitions' probabilities) or a plain
        ``HerReplayBuffer`` (uniform replay).
    :param rise_threshold: See :class:`GoalRiseDiagnostics`; finite and > 0 (Fetch default: 2 cm).
    :param axis: See :func:`episode_goal_rise`.
    :return: The figures, see :class:`GoalRiseDiagnostics`.
    """
    if not np.isfinite(rise_threshold) or rise_threshold <= 0:
        raise ValueError(f"rise_threshold must be a finite distance > 0, got {rise_threshold!r}")
    _check_her_buffer(buffer)
    start_rows, env_indices, lengths, _, _ = _episode_table(buffer)
    rise = _goal_rise(buffer, axis, start_rows, env_indices, lengths)
    if rise.shape[0] == 0:
        raise ValueError("The buffer holds no finished episode to diagnose")
    uniform, priorities, _ = _sampling_mass(buffer, start_rows, env_indices, lengths)
    risen = rise >= rise_threshold
    n_top = rise.shape[0] // 10
    top = np.argsort(-priorities, kind="stable")[:n_top]
    return GoalRiseDiagnostics(
        n_episodes=int(rise.shape[0]),
        rise_threshold=float(rise_threshold),
        axis=int(axis),
        risen_episode_share=float(risen.mean()),
        uniform_risen_mass=float(uniform[risen].sum()),
        replay_risen_mass=float(priorities[risen].sum()),
        top_decile_mass=float(priorities[top].sum()) if n_top else float("nan"),
        top_decile_risen_share=float(risen[top].mean()) if n_top else float("nan"),
    )


@dataclass(frozen=True)
class ActionSaturation(_FloatFields):
    """
    How often the stored actions sit at the bounds of the action space: the symptom of a saturated DDPG actor (its
    tanh output pinned at ±1, so that exploration noise is clipped away), which the paper's action L2 penalty prevents.

    The stored actions are what was executed, in SB3's scaled units ([−1, 1] for a Box): policy actions plus noise,
    clipped, and uniform random ones (``random_eps``), which are at a bound with probability ≈ 0.

    :param n_transitions: Transitions measured.
    :param bound_share: Share of action components within ``tolerance`` of −1 or +1.
    :param mean_abs_action: Mean absolute action component (0.5 for uniform random actions).
    """

    n_transitions: int
    bound_share: float
    mean_abs_action: float


def action_saturation(
    buffer: HerReplayBuffer, newest_episodes: int | None = None, tolerance: float = 1e-3
) -> ActionSaturation:
    """
    Share of stored action components at the bounds (±1 in SB3's scaled units) and mean ``|a|``.

    :param buffer: A ``HerReplayBuffer`` (or :class:`~sb3_cai.CAIHerReplayBuffer`) of a Box action space.
    :param newest_episodes: Only the newest this many finished episodes (by the row they started at); ``None``: all.
    :param tolerance: Distance to ±1 that counts as at the bound, in ``[0, 1)``.
    :return: See :class:`ActionSaturation`.
    """
    _check_her_buffer(buffer)
    if not 0 <= tolerance < 1:
        raise ValueError(f"tolerance must be in [0, 1), got {tolerance!r}")
    if newest_episodes is not None and newest_episodes < 1:
        raise ValueError(f"newest_episodes must be a positive integer or None, got {newest_episodes!r}")
    start_rows, env_indices, lengths, _, _ = _episode_table(buffer)
    if start_rows.shape[0] == 0:
        raise ValueError("The buffer holds no finished episode to diagnose")
    if newest_episodes is not None:
        keep = np.argsort(_episode_ages(buffer, start_rows), kind="stable")[:newest_episodes]
        start_rows, env_indices, lengths = start_rows[keep], env_indices[keep], lengths[keep]
    rows, cols = episode_cells(start_rows, env_indices, lengths, buffer.buffer_size)
    actions = np.abs(buffer.actions[rows, cols].astype(np.float64))
    return ActionSaturation(
        n_transitions=int(rows.shape[0]),
        bound_share=float(np.mean(actions >= 1.0 - tolerance)),
        mean_abs_action=float(actions.mean()),
    )
