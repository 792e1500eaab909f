"""When the CAI forward model is trained, for how many minibatches, and on which data.

The paper (spec §3, "Model training schedule") trains the model in rounds: the first when 200 episodes are stored
(episode index 199), then every 100 episodes, with fewer minibatches and a growing share of the newest episodes as
training goes on, and no training (and no rescoring) from episode 10,200 on. :class:`CAITrainingSchedule` holds that
table with every number configurable; :meth:`CAITrainingSchedule.paper` is the published one.
"""

from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

from sb3_cai.config import PAPER_SCHEDULE, CAISettings, check_setting

__all__ = ["CAITrainingSchedule", "TrainingPhase"]


@dataclass(frozen=True)
class TrainingPhase:
    """
    One row of the schedule: from ``start_episode`` on (until the next phase starts), every training round runs
    ``n_batches`` minibatches, a share ``recent_fraction`` of each minibatch drawn from the newest episodes.

    :param start_episode: first episode index (0-based, counted over all envs) that belongs to this phase
    :param n_batches: minibatches per round; 0 means "no training and no rescoring" in this phase
    :param recent_fraction: share of each minibatch drawn from the newest ``recent_episodes`` episodes of the
        schedule (the rest uniformly over the whole buffer); 0 is plain uniform sampling
    """

    start_episode: int
    n_batches: int
    recent_fraction: float = 0.0

    def __post_init__(self) -> None:
        if self.start_episode < 0:
            raise ValueError(f"start_episode must be >= 0, got {self.start_episode}")
        if self.n_batches < 0:
            raise ValueError(f"n_batches must be >= 0, got {self.n_batches}")
        if not 0.0 <= self.recent_fraction <= 1.0:
            raise ValueError(f"recent_fraction must be in [0, 1], got {self.recent_fraction}")


def _paper_phases() -> tuple[TrainingPhase, ...]:
    return tuple(TrainingPhase(*phase) for phase in PAPER_SCHEDULE)


@dataclass(frozen=True)
class CAITrainingSchedule:
    """
    The model-training schedule, indexed by episode index (the 0-based index of the episode that just finished,
    counted over all envs: with two envs finishing together, the counter advances by two).

    A round fires when the number of finished episodes reaches ``first_round``, ``first_round + train_every``, ...
    (with several envs, when that number is crossed). The round's size comes from the phase containing the index of
    the last finished episode. Defaults are the paper's (spec §3): rounds at episode indices 199, 299, ...; 40,000
    minibatches of 500 in the first, 10,000 uniform until index 1199, 10,000 with 25 % from the newest 100 episodes
    until 5199, 5,000 until 10,199, and nothing from 10,200 on.

    :param phases: the rows of the table, sorted by ``start_episode``, the first starting at 0; accepts
        :class:`TrainingPhase` objects or ``(start_episode, n_batches, recent_fraction)`` sequences (the form the
        presets use)
    :param first_round: number of finished episodes at which the first round fires (200: episode index 199)
    :param train_every: episodes between rounds
    :param end: first episode index with no training and no rescoring (``None``: never stop)
    :param batch_size: minibatch size of model training
    :param recent_episodes: how many of the newest episodes ``recent_fraction`` refers to
    """

    phases: tuple[TrainingPhase, ...] = field(default_factory=_paper_phases)
    first_round: int = CAISettings.first_round
    train_every: int = CAISettings.train_every
    end: int | None = CAISettings.schedule_end
    batch_size: int = CAISettings.model_batch_size
    recent_episodes: int = CAISettings.recent_episodes

    def __post_init__(self) -> None:
        phases = tuple(
            p if isinstance(p, TrainingPhase) else TrainingPhase(int(p[0]), int(p[1]), float(p[2])) for p in self.phases
        )
        object.__setattr__(self, "phases", phases)
        if not phases or phases[0].start_episode != 0:
            raise ValueError("The first schedule phase must start at episode 0")
        starts = [p.start_episode for p in phases]
        if starts != sorted(set(starts)):
            raise ValueError(f"Schedule phases must have strictly increasing start episodes, got {starts}")
        # The rules of the schema's settings these fields come from (written once, in sb3_cai.config).
        for setting, value in (
            ("first_round", self.first_round),
            ("train_every", self.train_every),
            ("model_batch_size", self.batch_size),
            ("recent_episodes", self.recent_episodes),
            ("schedule_end", self.end),
        ):
            check_setting(CAISettings, setting, value)

    @classmethod
    def paper(cls) -> "CAITrainingSchedule":
        """The schedule of the paper's RL experiments (spec §3)."""
        return cls()

    @classmethod
    def from_phases(cls, phases: Iterable[Sequence[float] | TrainingPhase], **kwargs: Any) -> "CAITrainingSchedule":
        """
        Build a schedule from ``[start_episode, n_batches, recent_fraction]`` rows, e.g.
        :data:`sb3_cai.config.PAPER_SCHEDULE`.

        :param phases: the rows
        :param kwargs: the other fields of :class:`CAITrainingSchedule`
        """
        return cls(phases=tuple(phases), **kwargs)  # type: ignore[arg-type]

    def phase_at(self, episode_index: int) -> TrainingPhase | None:
        """
        :param episode_index: 0-based index of the last finished episode
        :return: the phase that contains it, or ``None`` when it is at or past ``end`` (training over)
        """
        if episode_index < 0:
            raise ValueError(f"episode_index must be >= 0, got {episode_index}")
        if self.end is not None and episode_index >= self.end:
            return None
        current = self.phases[0]
        for phase in self.phases:
            if phase.start_episode > episode_index:
                break
            current = phase
        return current

    def n_batches(self, episode_index: int) -> int:
        """:return: minibatches of a round at ``episode_index`` (0 when training is over or the phase is empty)."""
        phase = self.phase_at(episode_index)
        return 0 if phase is None else phase.n_batches

    def recent_fraction(self, episode_index: int) -> float:
        """:return: share of each minibatch drawn from the newest ``recent_episodes`` episodes at ``episode_index``."""
        phase = self.phase_at(episode_index)
        return 0.0 if phase is None else phase.recent_fraction

    def round_due(self, episodes_before: int, episodes_after: int) -> bool:
        """
        Whether a round fires when the number of finished episodes goes from ``episodes_before`` to
        ``episodes_after`` (several envs may finish at the same step, so thresholds are crossed, not hit).

        :param episodes_before: finished episodes at the previous check
        :param episodes_after: finished episodes now
        """
        if episodes_after <= episodes_before or episodes_after < self.first_round:
            return False

        # Number of thresholds (first_round + k * train_every, k >= 0) that are <= n
        def n_thresholds(n: int) -> int:
            return 0 if n < self.first_round else (n - self.first_round) // self.train_every + 1

        return n_thresholds(episodes_after) > n_thresholds(episodes_before)

    def round_episode_indices(self, n_episodes: int) -> list[int]:
        """
        :param n_episodes: total number of finished episodes
        :return: episode indices at which rounds fire (with one env), training or not, up to ``n_episodes``
        """
        return [n - 1 for n in range(self.first_round, n_episodes + 1, self.train_every)]

    def to_dict(self) -> dict[str, Any]:
        """:return: a plain, JSON-friendly dict (phases as lists), the inverse of :meth:`from_dict`."""
        data = asdict(self)
        data["phases"] = [[p.start_episode, p.n_batches, p.recent_fraction] for p in self.phases]
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "CAITrainingSchedule":
        """:param data: the output of :meth:`to_dict`"""
        data = dict(data)
        phases = data.pop("phases")
        return cls.from_phases(phases, **data)
