"""
CAI-prioritized Hindsight Experience Replay buffer.

See ``docs/buffer.md`` for the user guide. The buffer knows scores and a score function (a plain callable on
numpy arrays), never a torch model: the influence core computes scores, the training callback attaches the
scorer with :meth:`CAIHerReplayBuffer.set_score_fn` and calls :meth:`CAIHerReplayBuffer.rescore`. The score
bookkeeping and the episode table live in :class:`sb3_cai.episodes.EpisodeScoreBook`, the priority math in
:mod:`sb3_cai.priorities`; the class itself only overrides the upstream hooks that need them.
"""

import copy
from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.type_aliases import DictReplayBufferSamples
from stable_baselines3.common.vec_env import VecEnv, VecNormalize
from stable_baselines3.her.goal_selection_strategy import GoalSelectionStrategy
from stable_baselines3.her.her_replay_buffer import HerReplayBuffer

from sb3_cai.config import CAISettings
from sb3_cai.episodes import EpisodeScoreBook, EpisodeTable, episode_cells
from sb3_cai.priorities import sample_from_cdf, validate_prioritization

#: A score function maps a batch of raw ``observation`` arrays, shape ``(N, *obs_shape)``, to CAI scores, shape (N,).
ScoreFn = Callable[[np.ndarray], Any]

#: Name of the attribute a training env exposes (e.g. :class:`sb3_cai.CAIBonusWrapper`) to ask for scores in the
#: infos handed to ``compute_reward``. Looked up with ``VecEnv.has_attr``/``get_attr`` (``get_wrapper_attr`` semantics).
BONUS_ATTR = "cai_bonus_enabled"
#: Key under which each sample's CAI score is put into the info dicts passed to ``compute_reward``.
SCORE_INFO_KEY = "cai_score"

_REQUIRED_KEYS = ("observation", "achieved_goal", "desired_goal")


def _is_int_at_least(value: Any, minimum: int) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, np.integer)) and bool(value >= minimum)


def _check_goal_space(observation_space: spaces.Space) -> None:
    """Raise ``ValueError`` unless ``observation_space`` is a goal-conditioned ``spaces.Dict``."""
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


def score_infos(scores: np.ndarray, stored_infos: np.ndarray | None = None) -> list[dict[str, Any]]:
    """
    Info dicts that hand each sample's score to ``compute_reward`` under :data:`SCORE_INFO_KEY`.

    :param scores: One score per sample
    :param stored_infos: The samples' stored info dicts (``copy_info_dict=True``), deep-copied as upstream does
        (``compute_reward`` may modify them) before the score is added; ``None``: fresh dicts
    :return: One dict per sample
    """
    if stored_infos is None:
        return [{SCORE_INFO_KEY: score} for score in scores.tolist()]
    infos = list(copy.deepcopy(stored_infos))
    for info, score in zip(infos, scores.tolist(), strict=True):
        info[SCORE_INFO_KEY] = score
    return infos


def call_score_fn(score_fn: ScoreFn, observations: np.ndarray, batch_size: int) -> np.ndarray:
    """
    Scores of ``observations`` from ``score_fn``, called on chunks of ``batch_size``, checked.

    :param score_fn: See :data:`ScoreFn`; may return a numpy array, a list or a torch tensor (on any device), of
        shape (n,) or (n, 1)
    :param observations: Raw observations, shape ``(N, *obs_shape)``
    :param batch_size: Observations per call
    :return: float32 scores, shape (N,); raises ``ValueError`` naming the problem (wrong shape, NaN or inf, or
        a value beyond the float32 range, which would be stored as inf)
    """
    n = observations.shape[0]
    out = np.empty(n, dtype=np.float32)
    for begin in range(0, n, batch_size):
        chunk = observations[begin : begin + batch_size]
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
        with np.errstate(over="ignore"):  # an overflow is reported below, with the value, instead of warned about
            scores = values.astype(np.float32)
        # Scores are stored as float32: a finite value that rounds to inf there would make sums, ranks and stats inf/NaN.
        bad = ~np.isfinite(scores)
        if bad.any():
            raise ValueError(
                f"score_fn returned {int(bad.sum())} score(s) out of {expected} beyond the float32 range the buffer "
                f"stores scores in (about ±{float(np.finfo(np.float32).max):.2g}), "
                f"first at batch position {int(np.flatnonzero(bad)[0])}: {values[bad][0]}"
            )
        out[begin : begin + expected] = scores
    return out


class CAIHerReplayBuffer(HerReplayBuffer):
    """
    ``HerReplayBuffer`` whose episodes are sampled by Causal Action Influence (Seitzer et al., NeurIPS 2021).

    Each stored transition (s_t, a_t, s_{t+1}) carries the score CAI(s_t), computed by a score function from the
    raw ``observation`` entry of s_t; an episode's score is the sum over its transitions. ``sample()`` draws an
    episode with probability ``p_i ∝ rank_i^-alpha`` (rank 1 = highest score), then a step uniformly inside it,
    then hands the chosen ``(batch_indices, env_indices)`` to upstream's ``_get_real_samples`` and
    ``_get_virtual_samples``, so relabeling stays exactly HER's and ``train()`` of any off-policy algorithm (DDPG,
    TD3, SAC, TQC) is untouched.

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
        prioritization: str = "rank",  # a CAI buffer prioritizes; the run config's "uniform" means no CAI buffer
        alpha: float = CAISettings.alpha,
        score_fn: ScoreFn | None = None,
        score_batch_size: int = 4096,
        require_scores: bool = False,
    ):
        _check_goal_space(observation_space)
        validate_prioritization(prioritization, alpha)
        if not _is_int_at_least(score_batch_size, 1):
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
        self._book = EpisodeScoreBook(self.ep_start, self.ep_length)
        # Episodes finished during the current add() call, scored in one batch afterwards: (start_row, env_idx).
        self._pending_episodes: list[tuple[int, int]] = []
        self._bonus_enabled: bool | None = None  # cached answer of the env, see _env_wants_scores()
        self._relabeled_goals: np.ndarray | None = None  # the goals of the last _sample_goals() call

    # ------------------------------------------------------------------ score function and scoring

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

    def _score_episodes(
        self, score_fn: ScoreFn, starts: np.ndarray, envs: np.ndarray, lengths: np.ndarray, batch_size: int
    ) -> int:
        """Recompute the transition scores and episode sums of the given episodes; returns #transitions scored."""
        total = int(lengths.sum())
        if total > 0:
            rows, cols = episode_cells(starts, envs, lengths, self.buffer_size)
            scores = call_score_fn(score_fn, self.observations["observation"][rows, cols], batch_size)
            self._book.set_scores(starts, envs, lengths, scores)
        return total

    def rescore(
        self, score_fn: ScoreFn | None = None, batch_size: int | None = None, newest_episodes: int | None = None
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
        if not callable(fn):
            raise TypeError(f"score_fn must be callable, got {type(fn).__name__}")
        if newest_episodes is not None and not _is_int_at_least(newest_episodes, 0):
            raise ValueError(f"newest_episodes must be a non-negative integer or None, got {newest_episodes!r}")
        if batch_size is not None and not _is_int_at_least(batch_size, 1):
            raise ValueError(f"batch_size must be a positive integer or None, got {batch_size!r}")
        self._pending_episodes = []
        table = self.episode_scores()
        # The table is in finishing order: the newest episodes are last.
        first = 0 if newest_episodes is None else max(table.start_rows.shape[0] - int(newest_episodes), 0)
        starts, envs, lengths = table.start_rows[first:], table.env_indices[first:], table.lengths[first:]
        return self._score_episodes(
            fn, starts, envs, lengths, self.score_batch_size if batch_size is None else int(batch_size)
        )

    def store_scores(
        self, start_rows: np.ndarray, env_indices: np.ndarray, lengths: np.ndarray, episode_ids: np.ndarray, scores: np.ndarray
    ) -> int:
        """
        Store transition scores computed elsewhere (a pipelined model round's worker) for those of the given episodes
        that are still stored; episodes overwritten since are skipped.

        :param start_rows: First row of each episode
        :param env_indices: Column of each episode
        :param lengths: Transitions of each episode
        :param episode_ids: Finishing number of each episode (``episode_scores().episode_ids``), which tells an
            episode from a newer one stored at the same cell
        :param scores: float32 scores of their transitions, episode after episode
        :return: Number of transitions stored
        """
        starts, envs = np.asarray(start_rows, dtype=np.int64), np.asarray(env_indices, dtype=np.int64)
        lengths = np.asarray(lengths, dtype=np.int64)
        if scores.shape != (int(lengths.sum()),):
            raise ValueError(f"need one score per transition ({int(lengths.sum())}), got shape {scores.shape}")
        current = (self.ep_length[starts, envs] == lengths) & (self._book.episode_id_at_start[starts, envs] == episode_ids)
        if not current.any():
            return 0
        self._book.set_scores(starts[current], envs[current], lengths[current], scores[np.repeat(current, lengths)])
        return int(lengths[current].sum())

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
        self._book.overwrite_row(self.pos)  # before upstream zeroes the lengths of the episodes it overwrites
        super().add(obs, next_obs, action, reward, done, infos)
        self._score_pending_episodes()

    def _compute_episode_length(self, env_idx: int) -> None:
        """Upstream bookkeeping of a finished episode, plus its finishing number; it is scored after ``add()``."""
        episode_start = int(self._current_ep_start[env_idx])
        super()._compute_episode_length(env_idx)
        self._book.finish_episode(episode_start, env_idx)
        self._pending_episodes.append((episode_start, env_idx))

    def truncate_last_trajectory(self) -> None:
        """Upstream truncation (called by ``load_replay_buffer``); the truncated episodes are scored if possible."""
        super().truncate_last_trajectory()
        self._score_pending_episodes()

    def _score_pending_episodes(self) -> None:
        """Score the episodes finished by the last ``add()`` in one call of the score function."""
        pending, self._pending_episodes = self._pending_episodes, []
        if not pending or self._score_fn is None:
            return
        starts, envs = np.array(pending, dtype=np.int64).T
        lengths = self.ep_length[starts, envs]
        keep = lengths > 0
        self._score_episodes(self._score_fn, starts[keep], envs[keep], lengths[keep], self.score_batch_size)

    # ------------------------------------------------------------------ public read access

    @property
    def transition_scores(self) -> np.ndarray:
        """
        Read-only view (buffer_size, n_envs): cell ``[t, e]`` holds CAI(``observations["observation"][t, e]``); NaN
        where the cell is empty, belongs to an unfinished or overwritten episode, or is not scored yet.
        """
        view = self._book.transition_scores.view()
        view.flags.writeable = False
        return view

    def episode_scores(self) -> EpisodeTable:
        """Valid finished episodes, oldest first (finishing order), with their scores; the arrays are read-only."""
        return self._book.table()

    def episode_priorities(self) -> np.ndarray:
        """The sampling distribution over the episodes of :meth:`episode_scores` (same order); uniform while no
        episode has a score, or when ``prioritization="uniform"``."""
        return self._book.priorities(self.prioritization, self.alpha)[0]

    @property
    def has_scores(self) -> bool:
        """Whether at least one valid finished episode has a score (prioritized sampling is then active)."""
        return self._book.n_scored > 0

    @property
    def n_episodes(self) -> int:
        """Number of valid finished episodes (the ones that can be sampled)."""
        return int(self.episode_scores().start_rows.shape[0])

    def score_stats(self) -> dict[str, float]:
        """Score and priority summary for logging, see :meth:`sb3_cai.episodes.EpisodeScoreBook.stats`."""
        return self._book.stats(self.prioritization, self.alpha)

    # ------------------------------------------------------------------ sampling

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> DictReplayBufferSamples:  # type: ignore[override]
        """
        Sample a batch: upstream's own ``sample()`` until a score exists (or with ``prioritization="uniform"``),
        else an episode by priority, then a step uniformly inside it, split like upstream into the first
        ``int(her_ratio * batch_size)`` relabeled samples and the remaining real ones.

        :param batch_size: Number of transitions
        :param env: VecNormalize to normalize observations and rewards with (as upstream)
        :return: Samples
        """
        if self.prioritization == "uniform" or not self.has_scores:
            if self.require_scores and self.prioritization != "uniform":
                raise RuntimeError(
                    f"CAIHerReplayBuffer(prioritization={self.prioritization!r}, require_scores=True) has no CAI "
                    "score yet: attach a score function (set_score_fn) or call rescore() before sampling"
                )
            return super().sample(batch_size, env)
        table = self.episode_scores()
        episodes = sample_from_cdf(self._book.priorities(self.prioritization, self.alpha)[1], batch_size)
        offsets = np.random.randint(0, table.lengths[episodes])  # a step uniformly inside the episode
        batch_indices = (table.start_rows[episodes] + offsets) % self.buffer_size
        env_indices = table.env_indices[episodes]
        # Upstream's sample() draws its indices inline; the rest of it, which follows, has no hook of its own.
        nb_virtual = int(self.her_ratio * batch_size)
        real = self._get_real_samples(batch_indices[nb_virtual:], env_indices[nb_virtual:], env)
        virtual = self._get_virtual_samples(batch_indices[:nb_virtual], env_indices[:nb_virtual], env)
        return DictReplayBufferSamples(
            observations=_concatenate(real.observations, virtual.observations),
            actions=th.cat((real.actions, virtual.actions)),
            next_observations=_concatenate(real.next_observations, virtual.next_observations),
            dones=th.cat((real.dones, virtual.dones)),
            rewards=th.cat((real.rewards, virtual.rewards)),
        )

    # ------------------------------------------------------------------ scores into compute_reward

    def _env_wants_scores(self) -> bool:
        """
        Whether the training env applies a CAI bonus, i.e. exposes a truthy ``cai_bonus_enabled``; asked once per env
        through ``VecEnv.has_attr``/``get_attr``, which find it beneath Monitor and other wrappers, then cached.
        """
        if self.env is None:
            return False
        if self._bonus_enabled is None:
            self._bonus_enabled = bool(self.env.has_attr(BONUS_ATTR) and self.env.get_attr(BONUS_ATTR, indices=[0])[0])
        return self._bonus_enabled

    def _rewards_with_scores(
        self, batch_indices: np.ndarray, env_indices: np.ndarray, desired_goal: np.ndarray | None, env: VecNormalize | None
    ) -> th.Tensor | None:
        """
        With a bonus env and scores: the (normalized) rewards ``compute_reward(next achieved goal, desired_goal or the
        stored one, infos)`` whose infos carry each sample's current score (0 where unscored); else ``None``.
        """
        if len(batch_indices) == 0 or not self._env_wants_scores() or not self.has_scores:
            return None
        if desired_goal is None:
            desired_goal = self.observations["desired_goal"][batch_indices, env_indices]
        scores = np.nan_to_num(self._book.transition_scores[batch_indices, env_indices].astype(np.float64), nan=0.0)
        infos = score_infos(scores, self.infos[batch_indices, env_indices] if self.copy_info_dict else None)
        assert self.env is not None
        next_achieved_goal = self.next_observations["achieved_goal"][batch_indices, env_indices]
        per_env = self.env.env_method("compute_reward", next_achieved_goal, desired_goal, infos, indices=[0])
        rewards = np.asarray(per_env[0]).astype(np.float32).reshape(-1, 1)
        return self.to_torch(self._normalize_reward(rewards, env))

    def _get_real_samples(
        self, batch_indices: np.ndarray, env_indices: np.ndarray, env: VecNormalize | None = None
    ) -> DictReplayBufferSamples:
        """Upstream real samples; with a bonus env, rewards from ``compute_reward`` with the scores (stored ones are
        extrinsic, from ``step()``)."""
        data = super()._get_real_samples(batch_indices, env_indices, env)
        rewards = self._rewards_with_scores(batch_indices, env_indices, None, env)
        return data if rewards is None else data._replace(rewards=rewards)

    def _sample_goals(self, batch_indices: np.ndarray, env_indices: np.ndarray) -> np.ndarray:
        """Upstream goal sampling (same RNG use); the goals are kept for :meth:`_get_virtual_samples`."""
        self._relabeled_goals = super()._sample_goals(batch_indices, env_indices)
        return self._relabeled_goals

    def _get_virtual_samples(
        self, batch_indices: np.ndarray, env_indices: np.ndarray, env: VecNormalize | None = None
    ) -> DictReplayBufferSamples:
        """Upstream relabeled samples; with a bonus env, rewards computed again for the goals upstream drew, with the
        scores in the infos (upstream hands ``compute_reward`` infos it builds itself)."""
        data = super()._get_virtual_samples(batch_indices, env_indices, env)
        goals, self._relabeled_goals = self._relabeled_goals, None
        assert goals is not None, "upstream _get_virtual_samples() draws its goals with _sample_goals()"
        rewards = self._rewards_with_scores(batch_indices, env_indices, goals, env)
        return data if rewards is None else data._replace(rewards=rewards)

    # ------------------------------------------------------------------ env and pickling

    def set_env(self, env: VecEnv) -> None:
        """Set the env (after loading); the bonus detection is redone for it."""
        super().set_env(env)
        self._bonus_enabled = None

    def __getstate__(self) -> dict[str, Any]:
        """Upstream's state (without ``env``) without the score function (no torch model or closure in the pickle);
        the score book is kept, so priorities are identical after loading."""
        state = super().__getstate__()
        state.update(_score_fn=None, _bonus_enabled=None, _pending_episodes=[], _relabeled_goals=None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        """Restore; call ``set_env()`` (``load_replay_buffer`` does) and re-attach the score function."""
        if "_book" not in state:
            raise ValueError("This CAIHerReplayBuffer was pickled by a development version of sb3-cai: collect it again")
        super().__setstate__(state)
        self._book.attach(self.ep_start, self.ep_length)


def _concatenate(real: dict[str, th.Tensor], virtual: dict[str, th.Tensor]) -> dict[str, th.Tensor]:
    """Observations of a batch as upstream joins them: real samples first, then relabeled ones, key by key."""
    return {key: th.cat((real[key], virtual[key])) for key in virtual}
