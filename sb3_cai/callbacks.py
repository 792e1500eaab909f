"""SB3 callbacks that run CAI inside ``learn()``: model rounds and rescoring, diagnostics, and active action selection.

- :class:`CAIModelTrainingCallback` holds the forward model, its trainer and the scorer; it reads the schedule
  (:class:`~sb3_cai.schedule.CAITrainingSchedule`), asks the trainer for a round
  (:meth:`~sb3_cai.influence.trainer.CAIModelTrainer.train_round`), rescores the buffer, hands the scorer to the
  buffer (new episodes are scored when stored) and logs ``cai/*`` metrics.
- :class:`CAIDiagnosticsCallback` (optional) adds what is not needed to train: the online ROC-AUC / AP against
  ground-truth labels, score and priority histograms and what the replay is made of.
- :class:`ActiveExplorationCallback` executes, with probability ε per env, the candidate action with the largest
  per-action CAI contribution (and optionally a uniform random action with its own ε), through an instance-level
  hook that ``model.save()`` never sees (:mod:`sb3_cai.exploration`).

Both work with their defaults in one list, ``callback=[CAIModelTrainingCallback(), ActiveExplorationCallback()]``:
the exploration callback finds the scorer on ``model.replay_buffer.score_fn`` once the first round has attached it.
"""

import json
import os
import time
from collections import deque
from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from sb3_cai.buffers import CAIHerReplayBuffer
from sb3_cai.config import CAISettings, check_exploration_probabilities, check_round_lag, check_setting
from sb3_cai.exploration import SampleActionHook
from sb3_cai.influence.model import CAIModel
from sb3_cai.influence.pipeline import PendingRound, PipelinedRounds
from sb3_cai.influence.scorer import CAIScorer
from sb3_cai.influence.trainer import CAIModelTrainer, RoundSettings
from sb3_cai.random_state import generator_state, own_generator, set_generator_state
from sb3_cai.replay_diagnostics import MOVED_THRESHOLD, replay_diagnostics
from sb3_cai.schedule import CAITrainingSchedule

__all__ = ["ActionScorer", "ActiveExplorationCallback", "CAIDiagnosticsCallback", "CAIModelTrainingCallback"]

#: Version of the file written by :meth:`CAIModelTrainingCallback.save`.
_STATE_FORMAT = 2
#: Counters added after the first files of this format were written: a file that lacks one loads it as 0.
_LATER_COUNTERS = ("wait_seconds", "worker_cpu_seconds", "rescored_transitions")
#: The counters of :class:`CAIModelTrainingCallback` that its file keeps (ints and floats).
_COUNTERS = (
    "n_episodes",
    "n_rounds",
    "last_full_rescore_episodes",
    "train_seconds",
    "rescore_seconds",
    *_LATER_COUNTERS,
)


@runtime_checkable
class ActionScorer(Protocol):
    """What active exploration needs from a scorer (``CAIScorer`` satisfies it)."""

    def sample_actions(self, n_states: int) -> np.ndarray: ...

    def action_scores(self, obs: np.ndarray, candidates: np.ndarray) -> np.ndarray: ...


def _raw_observation(model: OffPolicyAlgorithm) -> np.ndarray:
    """
    The unnormalized ``observation`` entry of the current observation of every env (the state the next action is
    taken from): ``_last_original_obs`` under ``VecNormalize`` (SB3 keeps the raw one there), else ``_last_obs``.
    The forward model is trained on raw buffer observations, so it must score raw ones too.
    """
    obs = model._last_original_obs if model._vec_normalize_env is not None else model._last_obs
    assert isinstance(obs, dict), "CAI needs a Dict observation with an 'observation' entry"
    return np.asarray(obs["observation"], dtype=np.float32).reshape(model.n_envs, -1)


def resolve_cai_device(device: str | th.device | None) -> str | th.device | None:
    """The device the CAI model is put on: ``"auto"`` is CUDA where a GPU is available and ``None`` (the model stays
    where it is built, on the CPU) elsewhere; any other value as it is.

    :param device: ``"auto"``, a torch device (or its name) or ``None``
    """
    if isinstance(device, str) and device == "auto":
        return "cuda" if th.cuda.is_available() else None
    return device


class CAIModelTrainingCallback(BaseCallback):
    """
    Trains the CAI forward model from the replay buffer on a schedule and rescores the buffer after each round.

    The model is built from the env on the first ``learn()`` unless one is given (or loaded with :meth:`load`):
    ``obs_dim`` from ``observation_space["observation"]``, ``action_dim`` from the action space and ``target_dim`` from
    ``achieved_goal``. Actions are the buffer's scaled actions in [-1, 1], so the scorer's candidates are drawn from
    ``Box(-1, 1)`` (the executed action is unscaled from them), which equals the env's space on Fetch and 1D-Slide.

    Episodes are counted over all envs from ``dones`` in ``_on_step``; a round fires in ``_on_rollout_end`` (after SB3
    stored the rollout's transitions, before the agent's ``train()``), so the episode that triggered it is in the buffer.
    The round itself is the trainer's (:meth:`~sb3_cai.influence.trainer.CAIModelTrainer.train_round`: minibatch mix,
    early stopping, restoring the best weights). After the first round the scorer is attached to the buffer
    (``buffer.set_score_fn``): new episodes are then scored when stored, and :class:`ActiveExplorationCallback` finds it
    there. Before it, the buffer samples uniformly.

    Logged under ``cai/`` (SB3 logger, so TensorBoard shows them): ``model_nll``, ``model_mse`` (train),
    ``val_nll``/``val_mse`` (with early stopping), ``last_val_nll``/``kept_batches``/``model_unchanged`` (with
    ``restore_best``), ``n_batches``, ``round``, ``episodes``, ``train_seconds``, ``rescore_seconds``, ``n_rescored``,
    ``score_mean``/``score_p50``/``score_p90``/``score_p99``/``score_max`` and ``top1pct_priority_mass`` (sampling
    mass of the top 1 % episodes). :class:`CAIDiagnosticsCallback` adds more.

    :param cai_model: forward model to train; built from the env when ``None`` (``model`` is SB3's algorithm here)
    :param scorer: scorer over ``cai_model``; built when ``None`` (``scorer_kwargs``)
    :param trainer: trainer of ``cai_model``; built when ``None`` (``trainer_kwargs``)
    :param schedule: when and how much to train; the paper's when ``None``; a dict is read with
        :meth:`CAITrainingSchedule.from_dict` (the form rl-zoo3 and YAML files pass)
    :param model_kwargs: arguments of a built :class:`~sb3_cai.influence.model.CAIModel` (``hidden_sizes``,
        ``activation``, ``target_scale``, ...)
    :param scorer_kwargs: arguments of a built :class:`~sb3_cai.influence.scorer.CAIScorer` (``n_actions``, ...)
    :param trainer_kwargs: arguments of a built :class:`~sb3_cai.influence.trainer.CAIModelTrainer` (``lr``,
        ``precision``, ``fused``, ...); the minibatch size comes from the schedule
    :param round_settings: early stopping and what a round keeps (:class:`~sb3_cai.influence.trainer.RoundSettings`
        or a dict of its fields); ``None``: the full rounds of the paper
    :param rescore_newest_only: rescore only the newest this many episodes after a round, except every
        ``full_rescore_every`` episodes (and on the first round) when the whole buffer is rescored; ``None``: always
        rescore everything (the paper). The supplementary reports newest 1,000 / full every 1,000 at small loss
    :param full_rescore_every: episodes between full rescores when ``rescore_newest_only`` is set
    :param device: torch device of a built or loaded model and of a built scorer and trainer (``None``: theirs, the
        CPU for a built model; ``"auto"``: CUDA where available, else the CPU; see :func:`resolve_cai_device`)
    :param pipeline: run each round's training and rescoring in a worker process while the agent goes on
        (:mod:`sb3_cai.influence.pipeline`); the round takes effect ``round_lag`` episodes after it started, and
        :meth:`train_round` returns before it is done. ``False``: the paper's synchronous rounds
    :param round_lag: with ``pipeline``, the finished episodes between the start of a round and the moment its weights
        and scores take effect (the agent waits there for the worker if it is not done); smaller than the schedule's
        ``train_every``. With 0 a pipelined run equals a synchronous one
    :param worker_threads: with ``pipeline``, torch threads of the worker (1: one core; more where the machine has
        cores the agent does not use): intra-op threads for its training, chunks side by side for its rescoring. A
        run repeats itself with the same value; float results may differ between values
    :param seed: seed of a built scorer and trainer
    :param verbose: 1 prints one line per round
    """

    def __init__(
        self,
        cai_model: CAIModel | None = None,
        scorer: CAIScorer | None = None,
        trainer: CAIModelTrainer | None = None,
        schedule: CAITrainingSchedule | dict[str, Any] | None = None,
        model_kwargs: dict[str, Any] | None = None,
        scorer_kwargs: dict[str, Any] | None = None,
        trainer_kwargs: dict[str, Any] | None = None,
        round_settings: RoundSettings | dict[str, Any] | None = None,
        rescore_newest_only: int | None = CAISettings.rescore_newest_only,
        full_rescore_every: int = 1_000,
        device: str | th.device | None = CAISettings.device,
        pipeline: bool = CAISettings.pipeline,
        round_lag: int = CAISettings.round_lag,
        worker_threads: int = CAISettings.worker_threads,
        seed: int | None = None,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose=verbose)
        device = resolve_cai_device(device)
        check_setting(CAISettings, "round_lag", round_lag)
        check_setting(CAISettings, "worker_threads", worker_threads)
        if scorer is not None and cai_model is None:
            cai_model = scorer.model  # type: ignore[assignment]
        if trainer is not None and cai_model is None:
            cai_model = trainer.model  # type: ignore[assignment]
        self.cai_model = cai_model
        self.scorer = scorer
        self.trainer = trainer
        if isinstance(schedule, dict):  # plain data, as rl-zoo3 and YAML configs pass it
            schedule = CAITrainingSchedule.from_dict(schedule)
        self.schedule = schedule if schedule is not None else CAITrainingSchedule.paper()
        self.model_kwargs = dict(model_kwargs or {})
        self.scorer_kwargs = dict(scorer_kwargs or {})
        self.trainer_kwargs = dict(trainer_kwargs or {})
        if isinstance(round_settings, dict):
            round_settings = RoundSettings(**round_settings)
        self.round_settings = round_settings if round_settings is not None else RoundSettings()
        self.rescore_newest_only = rescore_newest_only
        self.full_rescore_every = int(full_rescore_every)
        self.device = device
        self.pipeline = bool(pipeline)
        self.round_lag = int(round_lag)
        if self.pipeline:
            check_round_lag(self.round_lag, self.schedule.train_every)
        self.seed = seed

        #: Finished episodes seen (over all envs, across ``learn()`` calls and resumes).
        self.n_episodes = 0
        #: Training rounds done (0: the model is untrained and not attached to the buffer).
        self.n_rounds = 0
        #: Episode count at the last full rescore (for ``rescore_newest_only``).
        self.last_full_rescore_episodes = 0
        #: Cumulative seconds spent training the model and rescoring (for overhead measurements).
        self.train_seconds = 0.0
        self.rescore_seconds = 0.0
        #: Cumulative seconds the agent waited for pipelined rounds at their hand-over, and the worker's CPU seconds.
        self.wait_seconds = 0.0
        self.worker_cpu_seconds = 0.0
        #: Cumulative transitions rescored after rounds (for overhead measurements).
        self.rescored_transitions = 0
        #: Metrics of the last round (the values logged under ``cai/``).
        self.last_round_metrics: dict[str, float] = {}
        self._episodes_at_last_check = 0
        self._pending_optimizer_state: dict[str, Any] | None = None
        self._pending_rng_states: dict[str, Any] = {}
        #: State of companions saved with this callback (name -> a function giving it), see :meth:`register_state`.
        self._state_providers: dict[str, Callable[[], dict[str, Any]]] = {}
        #: What :meth:`load` read for the companions (each takes its own entry).
        self.loaded_companion_state: dict[str, dict[str, Any]] = {}
        #: The main process's side of pipelined rounds (the worker and the round that has not taken effect yet).
        self.pipelined = PipelinedRounds(self.round_lag, int(worker_threads))

    def register_state(self, name: str, provide: Callable[[], dict[str, Any]]) -> None:
        """Save a companion's state in this callback's file (:class:`CAIDiagnosticsCallback`'s window of labelled
        states), so that a checkpoint holds it; after :meth:`load` the companion finds it in
        :attr:`loaded_companion_state`.

        :param name: the companion's key
        :param provide: returns the state (tensors and plain data, for ``weights_only`` loading)
        """
        self._state_providers[name] = provide

    @property
    def pending_round(self) -> PendingRound | None:
        """The pipelined round that started and has not taken effect yet (``None`` with synchronous rounds)."""
        return self.pipelined.pending

    # ------------------------------------------------------------------ setup

    @property
    def buffer(self) -> CAIHerReplayBuffer:
        """The algorithm's replay buffer (checked to be a :class:`~sb3_cai.buffers.CAIHerReplayBuffer`)."""
        buffer = getattr(self.model, "replay_buffer", None)
        if not isinstance(buffer, CAIHerReplayBuffer):
            raise TypeError(
                f"{type(self).__name__} needs the model's replay buffer to be a CAIHerReplayBuffer "
                f"(pass replay_buffer_class=CAIHerReplayBuffer), got {type(buffer).__name__}"
            )
        return buffer

    def _check_spaces(self) -> tuple[int, int, int]:
        obs_space = self.model.observation_space
        if not isinstance(obs_space, spaces.Dict) or not {"observation", "achieved_goal"} <= set(obs_space.spaces):
            raise TypeError(
                f"{type(self).__name__} needs a Dict observation space with 'observation' and 'achieved_goal' entries "
                f"(a goal-conditioned env), got {obs_space}"
            )
        action_space = self.model.action_space
        if not isinstance(action_space, spaces.Box):
            raise TypeError(f"CAI needs a continuous (Box) action space, got {action_space}")
        obs_dim = int(np.prod(obs_space["observation"].shape))  # type: ignore[arg-type]
        target_dim = int(np.prod(obs_space["achieved_goal"].shape))  # type: ignore[arg-type]
        action_dim = int(np.prod(action_space.shape))
        return obs_dim, action_dim, target_dim

    def build(self) -> None:
        """Create whatever of model, scorer and trainer is missing (called on ``learn()``; needs ``self.model``)."""
        obs_dim, action_dim, target_dim = self._check_spaces()
        if self.cai_model is None:
            self.cai_model = CAIModel(obs_dim, action_dim, target_dim, **self.model_kwargs)
            # It rests in eval mode: scoring (every stored episode, every active action) then switches nothing; a
            # round puts it in training mode and back (every use sets the mode it needs, so results do not change).
            self.cai_model.eval()
            if self.device is not None:
                self.cai_model.to(self.device)
        dims = (self.cai_model.obs_dim, self.cai_model.action_dim, self.cai_model.target_dim)
        if dims != (obs_dim, action_dim, target_dim):
            raise ValueError(
                f"The CAI model's (obs_dim, action_dim, target_dim) = {dims} do not match the env's "
                f"{(obs_dim, action_dim, target_dim)}"
            )
        if self.scorer is None:
            # Candidates live in the buffer's scaled action space, the space the model is trained on.
            unit_box = spaces.Box(-1.0, 1.0, shape=(action_dim,), dtype=np.float32)
            self.scorer = CAIScorer(self.cai_model, unit_box, seed=self.seed, device=self.device, **self.scorer_kwargs)
        if self.trainer is None:
            kwargs = {"batch_size": self.schedule.batch_size, **self.trainer_kwargs}
            self.trainer = CAIModelTrainer(self.cai_model, device=self.device, seed=self.seed, **kwargs)
            if self._pending_optimizer_state is not None:
                self.trainer.load_optimizer_state(self._pending_optimizer_state)
        self._pending_optimizer_state = None
        for name, rng in self._generators().items():
            if name in self._pending_rng_states:
                set_generator_state(rng, self._pending_rng_states.pop(name))
        if self.pipeline:
            # The worker rebuilds both from their arguments, and skipping the rescoring draws needs PCG64's advance().
            if not isinstance(self.cai_model, CAIModel) or not isinstance(self.scorer, CAIScorer):
                raise TypeError("pipeline=True needs a CAIModel and a CAIScorer (the worker process rebuilds them)")
            if not hasattr(self.scorer.rng.bit_generator, "advance"):
                raise TypeError("pipeline=True needs a scorer generator that can advance() (NumPy's default PCG64)")

    def _generators(self) -> dict[str, np.random.Generator]:
        """The generators of the scorer and the trainer (where they have them)."""
        generators: dict[str, np.random.Generator] = {}
        for name, owner in (("scorer", self.scorer), ("trainer", self.trainer)):
            rng = own_generator(owner)
            if rng is not None:
                generators[name] = rng
        pool_rng = getattr(self.trainer, "pool_rng", None)
        if isinstance(pool_rng, np.random.Generator):
            generators["trainer_pool"] = pool_rng
        return generators

    def _init_callback(self) -> None:
        self._check_spaces()  # fail early with a clear message: spaces first, they are the likelier mistake
        _ = self.buffer
        self.build()

    def _on_training_start(self) -> None:
        self._episodes_at_last_check = self.n_episodes
        if self.pipeline:
            self.pipelined.open()
        if self.n_rounds > 0:
            # Resumed (or a second learn()): the model is trained, so the buffer scores with it.
            assert self.scorer is not None
            buffer = self.buffer
            buffer.set_score_fn(self.scorer)
            if buffer.n_episodes > 0 and not buffer.has_scores:
                self._timed_rescore(full=True)

    def _on_step(self) -> bool:
        dones = self.locals.get("dones")
        if dones is not None:
            self.n_episodes += int(np.sum(dones))
        return True

    def _on_rollout_end(self) -> None:
        before, self._episodes_at_last_check = self._episodes_at_last_check, self.n_episodes
        self._hand_over_if_due()
        if self.schedule.round_due(before, self.n_episodes):
            self.train_round()
            self._hand_over_if_due()  # round_lag 0

    def _on_training_end(self) -> None:
        # The worker lives as long as learn(); a round in flight is finished now and takes effect when it is due.
        self.pipelined.close()

    # ------------------------------------------------------------------ rounds

    def train_round(self) -> dict[str, float]:
        """
        Run one training round for the current episode count (as the schedule says), then rescore and log.
        Called by the callback itself; public so that a round can be forced (e.g. after loading a buffer). With
        ``pipeline`` the round is only started here (in the worker); it takes effect ``round_lag`` episodes later.

        :return: the round's metrics (also in :attr:`last_round_metrics`); empty when the schedule says no training
            or the round was started in the worker
        """
        assert self.trainer is not None and self.scorer is not None
        episode_index = max(self.n_episodes - 1, 0)
        n_batches = self.schedule.n_batches(episode_index)
        if n_batches == 0:
            return {}
        if self.pipeline:
            self._start_round(episode_index, n_batches)
            return {}
        buffer = self.buffer
        start = time.perf_counter()
        fit = self.trainer.train_round(
            buffer,
            n_batches,
            recent_fraction=self.schedule.recent_fraction(episode_index),
            recent_episodes=self.schedule.recent_episodes,
            settings=self.round_settings,
        )
        train_seconds = time.perf_counter() - start
        self.train_seconds += train_seconds
        self.n_rounds += 1

        buffer.set_score_fn(self.scorer)
        unchanged = bool(fit.get("model_unchanged", 0.0)) and self.n_rounds > 1
        n_rescored, rescore_seconds = (0, 0.0) if unchanged else self._timed_rescore(self._full_rescore_due(self.n_rounds))
        return self._record_round(episode_index, fit, train_seconds, rescore_seconds, n_rescored)

    def _full_rescore_due(self, round_number: int) -> bool:
        """Whether round ``round_number`` (1: the first) rescores the whole buffer now."""
        return (
            self.rescore_newest_only is None
            or round_number == 1
            or self.n_episodes - self.last_full_rescore_episodes >= self.full_rescore_every
        )

    def _record_round(
        self,
        episode_index: int,
        fit: dict[str, float],
        train_seconds: float,
        rescore_seconds: float,
        n_rescored: int,
        extra: dict[str, float] | None = None,
    ) -> dict[str, float]:
        """Log a finished round's metrics under ``cai/`` and keep them in :attr:`last_round_metrics`."""
        metrics: dict[str, float] = {
            "round": float(self.n_rounds),
            "episodes": float(self.n_episodes),
            "train_seconds": train_seconds,
            "rescore_seconds": rescore_seconds,
            "n_rescored": float(n_rescored),
            **(extra or {}),
            **{k: float(v) for k, v in fit.items()},
            **{key: float(value) for key, value in self.buffer.score_stats().items() if np.isfinite(value)},
        }
        self.last_round_metrics = metrics
        for key, value in metrics.items():
            self.logger.record(f"cai/{key}", value)
        if self.verbose >= 1:
            print(
                f"CAI round {self.n_rounds} at episode {episode_index}: {fit.get('n_batches', 0.0):.0f} batches, "
                f"nll {metrics.get('model_nll', float('nan')):.3f}, train {train_seconds:.1f}s, rescore {rescore_seconds:.1f}s"
            )
        return metrics

    # ------------------------------------------------------------------ pipelined rounds

    def _start_round(self, episode_index: int, n_batches: int) -> None:
        """Send the round to the worker with the decisions a synchronous round would make now (it will be number
        ``n_rounds + 1``); it takes effect ``round_lag`` episodes later (see :meth:`_hand_over_if_due`)."""
        assert self.trainer is not None and isinstance(self.scorer, CAIScorer) and isinstance(self.cai_model, CAIModel)
        if self.pending_round is not None:  # several envs can cross the next round before the last one was due
            self._hand_over()
        full = self._full_rescore_due(self.n_rounds + 1)
        self.pipelined.start(
            self.cai_model,
            self.trainer,
            self.scorer,
            self.buffer,
            self.n_episodes,
            n_batches=n_batches,
            recent_fraction=self.schedule.recent_fraction(episode_index),
            recent_episodes=self.schedule.recent_episodes,
            settings=self.round_settings,
            rescore_newest=None if full else self.rescore_newest_only,
            first_round=self.n_rounds == 0,
        )

    def _hand_over_if_due(self) -> None:
        if self.pipelined.due(self.n_episodes):
            self._hand_over()

    def _hand_over(self) -> None:
        """Put the pending round into effect (:meth:`PipelinedRounds.hand_over`), count and log it."""
        assert self.trainer is not None and isinstance(self.scorer, CAIScorer) and isinstance(self.cai_model, CAIModel)
        handed = self.pipelined.hand_over(self.cai_model, self.trainer, self.scorer, self.buffer)
        pending, result = handed.pending, handed.pending.result
        assert result is not None
        self.n_rounds += 1
        if result.did_rescore and pending.full:
            self.last_full_rescore_episodes = pending.submitted_episodes
        rescore_seconds = result.rescore_seconds + handed.main_rescore_seconds
        self.rescored_transitions += handed.n_rescored
        self.train_seconds += result.train_seconds
        self.rescore_seconds += rescore_seconds
        self.wait_seconds += handed.wait_seconds
        self.worker_cpu_seconds += result.cpu_seconds
        extra = {
            "started_episodes": float(pending.submitted_episodes),
            "wait_seconds": handed.wait_seconds,
            "worker_cpu_seconds": result.cpu_seconds,
        }
        self._record_round(
            max(pending.submitted_episodes - 1, 0), result.fit, result.train_seconds, rescore_seconds, handed.n_rescored, extra
        )

    def _timed_rescore(self, full: bool) -> tuple[int, float]:
        start = time.perf_counter()
        buffer = self.buffer
        if full:
            n = buffer.rescore(self.scorer)
            self.last_full_rescore_episodes = self.n_episodes
        else:
            n = buffer.rescore(self.scorer, newest_episodes=self.rescore_newest_only)
        seconds = time.perf_counter() - start
        self.rescore_seconds += seconds
        self.rescored_transitions += int(n)
        return int(n), seconds

    # ------------------------------------------------------------------ persistence

    def save(self, path: str | os.PathLike) -> None:
        """
        Write what resuming needs next to the SB3 zip (e.g. ``run/model.zip`` + ``run/cai_model.pt``): the model's
        constructor arguments and weights (BatchNorm statistics included), the optimizer state, the schedule and the
        position in it (episode counter, rounds, last full rescore) and the states of the scorer's and the trainer's
        generators, so that a resumed run draws the same candidates and minibatches as an uninterrupted one. The
        replay buffer (with its scores) is saved by SB3's ``model.save_replay_buffer``.

        A pipelined round that started and has not taken effect is saved with its result (this waits for the worker
        if it is still running), so that a resumed run puts it into effect at the same episode.

        :param path: file to write (``torch.save`` format, loadable with ``weights_only=True``)
        """
        if self.cai_model is None:
            raise RuntimeError("Nothing to save: the CAI model is built on the first learn() (or pass cai_model=...)")
        optimizer = getattr(self.trainer, "optimizer", None)
        if self.pending_round is not None and self.pending_round.result is None:
            self.pipelined.collect()  # a round in flight is saved with its result, which takes effect when it is due
        state = {
            "format": _STATE_FORMAT,
            "model_kwargs": self.cai_model.get_constructor_kwargs(),
            "model_state": self.cai_model.state_dict(),
            "optimizer_state": optimizer.state_dict() if optimizer is not None else self._pending_optimizer_state,
            "schedule": self.schedule.to_dict(),
            "counters": {name: getattr(self, name) for name in _COUNTERS},
            "pending_round": self.pending_round.to_state() if self.pending_round is not None else None,
            # JSON: the bit-generator states hold 128-bit integers, which weights_only loading does not accept.
            "rng_states": json.dumps({name: generator_state(rng) for name, rng in self._generators().items()}),
            "companions": {name: provide() for name, provide in self._state_providers.items()},
        }
        th.save(state, path)

    def load(self, path: str | os.PathLike, load_schedule: bool = True) -> "CAIModelTrainingCallback":
        """
        Restore a file written by :meth:`save` into this callback, replacing its model (a fresh model, scorer and
        trainer are built on the next ``learn()``, the optimizer state restored into the trainer). Training then
        continues from the saved episode counter with the saved weights.

        :param path: file written by :meth:`save`
        :param load_schedule: also restore the saved schedule (else keep this callback's)
        :return: this callback
        """
        state = th.load(path, map_location="cpu", weights_only=True)
        if state.get("format") != _STATE_FORMAT:
            raise ValueError(f"{path} is not a CAIModelTrainingCallback state file (format {state.get('format')!r})")
        model = CAIModel.from_kwargs(state["model_kwargs"])
        model.load_state_dict(state["model_state"])
        if self.device is not None:
            model.to(self.device)
        self.cai_model, self.scorer, self.trainer = model, None, None
        self._pending_optimizer_state = state["optimizer_state"]
        self._pending_rng_states = json.loads(state["rng_states"])
        self.loaded_companion_state = dict(state.get("companions", {}))
        if load_schedule:
            self.schedule = CAITrainingSchedule.from_dict(state["schedule"])
        counters = state["counters"]
        missing = [name for name in _COUNTERS if name not in counters and name not in _LATER_COUNTERS]
        if missing:
            raise ValueError(f"{path} lacks the counters {', '.join(missing)}: it is not a complete state file")
        for name in _COUNTERS:  # each keeps the type it has (int or float)
            setattr(self, name, type(getattr(self, name))(counters.get(name, 0)))
        pending = state.get("pending_round")
        self.pipelined.pending = PendingRound.from_state(pending) if pending is not None else None
        self._episodes_at_last_check = self.n_episodes
        return self


class CAIDiagnosticsCallback(BaseCallback):
    """
    What a user may want to see of CAI but training does not need, logged under ``cai/`` after each model round of
    ``training`` (put this callback after it in the list):

    - ``roc_auc`` / ``average_precision`` of the current scorer against a ground-truth "the agent has influence in
      s_t" label, where infos carry ``label_key`` (e.g. :class:`cai_envs.InfluenceLabelWrapper`), over the newest
      ``label_window`` labelled states;
    - TensorBoard histograms ``score_hist`` / ``priority_hist`` (``log_histograms``);
    - what the replay is made of (:func:`~sb3_cai.replay_diagnostics.replay_diagnostics`): ``replay_goal_moved_share``
      (expected share of sampled steps in which the achieved goal moved by at least ``moved_threshold``),
      ``goal_moved_share`` (the same for uniform replay), ``replay_goal_moved_enrichment`` (their ratio) and
      ``replay_mean_age``.

    None of it changes what training draws: the scorer's generator is put back after scoring the labelled states.

    :param training: the run's model-training callback; ``None``: the one in the same callback list, found on the first
        step (the form rl-zoo3's callback lists need)
    :param label_key: info key of the ground-truth label
    :param label_window: how many recent labelled states are kept and scored after each round
    :param log_histograms: record score and priority histograms (TensorBoard only)
    :param moved_threshold: distance that counts as "the achieved goal moved"; ``None`` switches the replay
        diagnostics off
    :param verbose: verbosity level
    """

    def __init__(
        self,
        training: CAIModelTrainingCallback | None = None,
        label_key: str = "has_influence",
        label_window: int = 10_000,
        log_histograms: bool = True,
        moved_threshold: float | None = MOVED_THRESHOLD,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose=verbose)
        if moved_threshold is not None and not (np.isfinite(moved_threshold) and moved_threshold > 0):
            raise ValueError(f"moved_threshold must be a finite distance > 0 or None, got {moved_threshold!r}")
        self.training: CAIModelTrainingCallback | None = None
        if training is not None:
            self._attach(training)
        self.label_key = label_key
        self.log_histograms = log_histograms
        self.moved_threshold = moved_threshold
        #: Metrics of the last round (the values logged under ``cai/``).
        self.last_metrics: dict[str, float] = {}
        self._rounds_seen = 0
        self._labelled_obs: deque[np.ndarray] = deque(maxlen=label_window)
        self._labels: deque[bool] = deque(maxlen=label_window)

    def _attach(self, training: CAIModelTrainingCallback) -> None:
        self.training = training
        training.register_state("diagnostics", self._window_state)

    def _window_state(self) -> dict[str, Any]:
        """The window of labelled states (saved with the training callback, so that a resumed run scores the same)."""
        return {
            "labelled_obs": th.from_numpy(np.stack(self._labelled_obs)) if self._labelled_obs else th.empty(0),
            "labels": th.tensor(list(self._labels), dtype=th.bool),
        }

    def _on_training_start(self) -> None:
        self._rounds_seen = self.training.n_rounds if self.training is not None else 0
        saved = self.training.loaded_companion_state.pop("diagnostics", None) if self.training is not None else None
        if saved is not None and len(saved["labels"]) > 0:
            self._labelled_obs.clear()
            self._labels.clear()
            self._labelled_obs.extend(saved["labelled_obs"].numpy())
            self._labels.extend(bool(label) for label in saved["labels"].tolist())

    def _find_training(self) -> CAIModelTrainingCallback:
        """The model-training callback in the same callback list (SB3 passes the list in the rollout's locals)."""
        pending = [self.locals.get("callback")]
        while pending:
            callback = pending.pop()
            if isinstance(callback, CAIModelTrainingCallback):
                return callback
            pending.extend(getattr(callback, "callbacks", []))
        raise TypeError(f"{type(self).__name__} needs a CAIModelTrainingCallback in the same callback list (or pass it)")

    def _on_step(self) -> bool:
        if self.training is None:
            self._attach(self._find_training())
            assert self.training is not None
            self._rounds_seen = self.training.n_rounds
        infos = self.locals.get("infos")
        if infos and any(self.label_key in info for info in infos):
            # Still the step's start state: SB3 updates _last_obs after on_step (in _store_transition).
            obs = _raw_observation(self.model)  # type: ignore[arg-type]
            for i, info in enumerate(infos):
                if self.label_key in info:
                    self._labelled_obs.append(obs[i].copy())
                    self._labels.append(bool(info[self.label_key]))
        return True

    def _on_rollout_end(self) -> None:
        if self.training is None or self.training.n_rounds == self._rounds_seen:
            return
        self._rounds_seen = self.training.n_rounds
        metrics = {**self._replay_metrics(), **self._label_metrics()}
        self.last_metrics = metrics
        for key, value in metrics.items():
            self.logger.record(f"cai/{key}", value)

    def _replay_metrics(self) -> dict[str, float]:
        assert self.training is not None
        buffer = self.training.buffer
        metrics: dict[str, float] = {}
        if self.moved_threshold is not None and buffer.n_episodes > 0:
            replay = replay_diagnostics(buffer, self.moved_threshold, with_scores=False)
            metrics["goal_moved_share"] = replay.moved_step_share
            metrics["replay_goal_moved_share"] = replay.replay_moved_step_share
            if np.isfinite(replay.enrichment):
                metrics["replay_goal_moved_enrichment"] = replay.enrichment
            metrics["replay_mean_age"] = replay.replay_mean_age
        if self.log_histograms:
            exclude = ("stdout", "log", "json", "csv")
            scores = np.asarray(buffer.transition_scores)[buffer.ep_length > 0]
            scores = scores[np.isfinite(scores)]
            if scores.size > 0:
                self.logger.record("cai/score_hist", th.as_tensor(scores), exclude=exclude)
            priorities = np.asarray(buffer.episode_priorities())
            if priorities.size > 0:
                self.logger.record("cai/priority_hist", th.as_tensor(np.array(priorities)), exclude=exclude)
        return metrics

    def _label_metrics(self) -> dict[str, float]:
        labels = np.asarray(self._labels, dtype=bool)
        scorer = self.training.scorer if self.training is not None else None
        if scorer is None or labels.size == 0 or labels.all() or not labels.any():
            return {}  # ROC-AUC and AP need both classes
        from sklearn.metrics import average_precision_score, roc_auc_score

        # A diagnostic must not change what training draws: the scorer's generator is put back afterwards.
        rng = own_generator(scorer)
        saved = generator_state(rng) if rng is not None else None
        scores = np.asarray(scorer(np.stack(self._labelled_obs)), dtype=np.float64)
        if rng is not None and saved is not None:
            set_generator_state(rng, saved)
        return {
            "roc_auc": float(roc_auc_score(labels, scores)),
            "average_precision": float(average_precision_score(labels, scores)),
        }


class ActiveExplorationCallback(BaseCallback):
    """
    During training, replaces the policy's action per env with probability ``eps`` by the candidate with the largest
    per-action CAI contribution, and with probability ``random_eps`` by a uniform random action (spec §3, "Active
    action selection"). One uniform draw per env and step from the callback's own generator decides: ``u < eps`` is
    active, ``eps <= u < eps + random_eps`` random, else the policy's action (with SB3's action noise, which thus
    applies to policy actions only). Warm-up steps (``num_timesteps < learning_starts``) are SB3's uniform ones.

    Candidates: ``n_candidates`` uniform actions in the scaled space [-1, 1] (the space the model is trained on),
    drawn by the scorer (``scorer.sample_actions``) when ``n_candidates`` is ``None``, else by this callback's
    generator; the state is the raw ``observation`` (``_last_original_obs`` under ``VecNormalize``). The replay
    buffer stores the executed action. ``predict()`` and evaluation are untouched.

    The scorer is ``scorer`` when given, else ``model.replay_buffer.score_fn`` once it is set (by
    :class:`CAIModelTrainingCallback` after its first round); until then active slots keep the policy's action.
    With ``eps=0`` no scorer is needed: ``ActiveExplorationCallback(eps=0.0, random_eps=0.3)`` is the paper's random
    ε for DDPG, which SB3 lacks.

    The hook lives on the model instance only while ``learn()`` runs and is excluded from ``model.save()``
    (see :mod:`sb3_cai.exploration`): checkpoints taken during training are plain SB3 zips.

    Logged: ``cai/active_action_share`` and ``cai/random_action_share`` (means over post-warm-up env steps).

    :param eps: probability of an active (CAI-argmax) action per env and step
    :param random_eps: probability of a uniform random action per env and step (``eps + random_eps <= 1``)
    :param scorer: object with ``sample_actions`` and ``action_scores`` (a :class:`~sb3_cai.influence.scorer.CAIScorer`);
        ``None``: found on the replay buffer
    :param n_candidates: K candidates per active decision; ``None``: the scorer's own ``sample_actions`` (its K)
    :param seed: seed of the callback's generator (Bernoulli draws, random actions, own candidates)
    :param verbose: verbosity level
    """

    def __init__(
        self,
        eps: float = CAISettings.active_eps,
        random_eps: float = 0.0,
        scorer: ActionScorer | None = None,
        n_candidates: int | None = None,
        seed: int | None = None,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose=verbose)
        check_exploration_probabilities(eps, random_eps)
        check_setting(CAISettings, "n_candidates", n_candidates)  # one candidate would be no choice at all
        self.eps = float(eps)
        self.random_eps = float(random_eps)
        self.scorer = scorer
        self.n_candidates = n_candidates
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self._hook: SampleActionHook | None = None
        #: Post-warm-up env steps decided, and how many of them were active / random.
        self.n_decisions = 0
        self.n_active = 0
        self.n_random = 0

    def _init_callback(self) -> None:
        if not isinstance(self.model, OffPolicyAlgorithm):
            raise TypeError(f"{type(self).__name__} needs an off-policy algorithm, got {type(self.model).__name__}")
        if not isinstance(self.model.action_space, spaces.Box):
            raise TypeError(f"Active exploration needs a continuous (Box) action space, got {self.model.action_space}")

    def _on_training_start(self) -> None:
        assert isinstance(self.model, OffPolicyAlgorithm)
        self._hook = SampleActionHook(self.model, self._override)
        self._hook.install()

    def _on_training_end(self) -> None:
        if self._hook is not None:
            self._hook.uninstall()
            self._hook = None

    def _on_step(self) -> bool:
        return True

    @property
    def active_scorer(self) -> ActionScorer | None:
        """The scorer active actions use now: the given one, else the buffer's ``score_fn`` if it can score actions."""
        if self.scorer is not None:
            return self.scorer
        score_fn = getattr(getattr(self.model, "replay_buffer", None), "score_fn", None)
        return score_fn if isinstance(score_fn, ActionScorer) else None

    def _override(self, scaled_action: np.ndarray, n_envs: int) -> np.ndarray | None:
        """Choose per env between the policy's (given) action, an active and a random one; returns scaled actions."""
        u = self.rng.random(n_envs)
        active = u < self.eps
        rand = (u >= self.eps) & (u < self.eps + self.random_eps)
        scorer = self.active_scorer if active.any() else None
        if scorer is None:
            active[:] = False
        self.n_decisions += n_envs
        self.n_active += int(active.sum())
        self.n_random += int(rand.sum())
        self.logger.record_mean("cai/active_action_share", float(active.mean()))
        self.logger.record_mean("cai/random_action_share", float(rand.mean()))
        if not (active.any() or rand.any()):
            return None
        new = np.array(scaled_action, dtype=np.float32, copy=True).reshape(n_envs, -1)
        if rand.any():
            new[rand] = self.rng.uniform(-1.0, 1.0, size=(int(rand.sum()), new.shape[1]))
        if active.any():
            assert scorer is not None
            new[active] = self.select_active(scorer, _raw_observation(self.model)[active])  # type: ignore[arg-type]
        return new

    def select_active(self, scorer: ActionScorer, obs: np.ndarray) -> np.ndarray:
        """
        The argmax-contribution candidate for each state.

        :param scorer: scorer with ``sample_actions`` / ``action_scores``
        :param obs: raw observations, ``(N, obs_dim)``
        :return: chosen scaled actions, ``(N, action_dim)``
        """
        n = obs.shape[0]
        if self.n_candidates is None:
            candidates = np.asarray(scorer.sample_actions(n), dtype=np.float32)
        else:
            action_dim = int(np.prod(self.model.action_space.shape))  # type: ignore[arg-type]
            candidates = self.rng.uniform(-1.0, 1.0, size=(n, self.n_candidates, action_dim)).astype(np.float32)
        contributions = np.asarray(scorer.action_scores(obs, candidates))
        best = np.argmax(contributions, axis=1)
        return candidates[np.arange(n), best]

    @property
    def active_share(self) -> float:
        """Share of post-warm-up env steps that executed an active action."""
        return self.n_active / max(self.n_decisions, 1)

    @property
    def random_share(self) -> float:
        """Share of post-warm-up env steps that executed a uniform random action."""
        return self.n_random / max(self.n_decisions, 1)
