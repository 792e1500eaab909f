"""Pipelined model rounds (``cai.pipeline``): a round's model training and the rescoring of the buffer run in a worker
process while the agent keeps collecting and training in the main process; the new weights and scores take effect a
fixed number of episodes after the round started (``cai.round_lag``), waiting for the worker only if it is not done.

- **A process, not a thread**: a round is thousands of small minibatches whose Python overhead would hold the GIL
  against the agent's own loop.
- **A lag in episodes, not in time**: the hand-over point does not depend on how fast the machine is, so a run gives
  the same results on any machine, and a checkpoint can say exactly when a round in flight takes effect.
- **No copy of the buffer per round**: the worker keeps a :class:`ReplayMirror` of what model training reads (the
  ``observation``, the achieved goals before and after, the action, and the episode table); a round sends only the
  episodes finished since the last one (:func:`replay_delta`) and the current table.
- **The same random streams as a synchronous round**: the trainer's generators travel with the request and come back
  with the result; the rescoring draws its candidate actions from the scorer's stream where the synchronous rescore
  would, and the main process skips its generator past those draws (``bit_generator.advance``), so its later draws
  (scoring new episodes, active exploration) do not repeat them. With lag 0 a pipelined run equals the synchronous
  one exactly.

:func:`run_round` is the round itself, a pure function of a :class:`RoundRequest` and the mirror;
:class:`RoundWorker` runs it in a spawned process; :class:`PipelinedRounds` is the main process's side (start a round,
put it into effect when it is due), which :class:`~sb3_cai.callbacks.CAIModelTrainingCallback` drives.
"""

import contextlib
import json
import multiprocessing as mp
import time
import traceback
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any

import numpy as np
import torch as th

from sb3_cai.buffers import call_score_fn
from sb3_cai.config import CAISettings
from sb3_cai.episodes import EpisodeTable, episode_cells
from sb3_cai.influence.model import CAIModel
from sb3_cai.influence.scorer import CAIScorer
from sb3_cai.influence.trainer import CAIModelTrainer, RoundSettings
from sb3_cai.random_state import generator_state, set_generator_state

__all__ = [
    "HandOver",
    "PendingRound",
    "PipelinedRounds",
    "ReplayDelta",
    "ReplayMirror",
    "RoundRequest",
    "RoundResult",
    "RoundWorker",
    "replay_delta",
    "run_round",
]


@dataclass
class ReplayDelta:
    """
    What the mirror needs to become the buffer's training view: the episode table (oldest first, with the finishing
    numbers) and the write position, plus the transitions of the episodes finished since the last delta.

    :param buffer_size: rows of the buffer's storage
    :param n_envs: columns of the storage
    :param pos: the buffer's write position (the recency of episodes is counted from it)
    :param table: the buffer's episode table (``start_rows``, ``env_indices``, ``lengths``, ``episode_ids``)
    :param rows: storage rows of the new transitions
    :param envs: storage columns of the new transitions
    :param data: ``observation``, ``achieved_goal``, ``next_achieved_goal`` and ``actions`` at those cells
    """

    buffer_size: int
    n_envs: int
    pos: int
    table: dict[str, np.ndarray]
    rows: np.ndarray
    envs: np.ndarray
    data: dict[str, np.ndarray]


def replay_delta(buffer: Any, since_id: int) -> ReplayDelta:
    """
    The delta that brings a mirror which holds the episodes up to finishing number ``since_id`` up to date.

    :param buffer: a :class:`~sb3_cai.buffers.CAIHerReplayBuffer`
    :param since_id: highest finishing number the mirror holds (-1: an empty mirror)
    """
    table = buffer.episode_scores()
    new = table.episode_ids > since_id
    rows, envs = episode_cells(table.start_rows[new], table.env_indices[new], table.lengths[new], buffer.buffer_size)
    data = {
        "observation": buffer.observations["observation"][rows, envs],
        "achieved_goal": buffer.observations["achieved_goal"][rows, envs],
        "next_achieved_goal": buffer.next_observations["achieved_goal"][rows, envs],
        "actions": buffer.actions[rows, envs],
    }
    columns = {name: np.array(getattr(table, name)) for name in ("start_rows", "env_indices", "lengths", "episode_ids")}
    return ReplayDelta(int(buffer.buffer_size), int(buffer.n_envs), int(buffer.pos), columns, rows, envs, data)


class ReplayMirror:
    """
    The worker's copy of what model training reads from a HER buffer, with the attributes the trainer uses
    (``observations``, ``next_observations``, ``actions``, ``ep_start``, ``ep_length``, ``pos``, ``buffer_size``,
    ``episode_scores()``), laid out like the buffer so that a round on the mirror draws the same minibatches as one on
    the buffer. Cells outside the table's episodes may hold stale data; their ``ep_length`` is 0, so nothing reads them.
    """

    def __init__(self) -> None:
        self.buffer_size = 0
        self.n_envs = 0
        self.pos = 0
        self.observations: dict[str, np.ndarray] = {}
        self.next_observations: dict[str, np.ndarray] = {}
        self.actions = np.zeros((0, 0, 0))
        self.ep_start = np.zeros((0, 0), dtype=np.int64)
        self.ep_length = np.zeros((0, 0), dtype=np.int64)
        empty = np.zeros(0, dtype=np.int64)
        self._table = EpisodeTable(empty, empty, empty, np.zeros(0), empty)
        #: Highest finishing number held (-1: empty).
        self.max_id = -1

    def _allocate(self, delta: ReplayDelta) -> None:
        shape = (delta.buffer_size, delta.n_envs)

        def like(array: np.ndarray) -> np.ndarray:
            return np.zeros(shape + array.shape[1:], dtype=array.dtype)  # pages are only touched where written

        data = delta.data
        self.buffer_size, self.n_envs = delta.buffer_size, delta.n_envs
        self.observations = {"observation": like(data["observation"]), "achieved_goal": like(data["achieved_goal"])}
        # Training reads only the next achieved goal; the key check of gather_transitions wants "observation" too.
        self.next_observations = {
            "observation": self.observations["observation"],
            "achieved_goal": like(data["next_achieved_goal"]),
        }
        self.actions = like(data["actions"])
        self.ep_start = np.zeros(shape, dtype=np.int64)
        self.ep_length = np.zeros(shape, dtype=np.int64)

    def update(self, delta: ReplayDelta) -> None:
        """Write the delta's transitions and take over its table and write position.

        :param delta: from :func:`replay_delta` with this mirror's :attr:`max_id`
        """
        if (self.buffer_size, self.n_envs) != (delta.buffer_size, delta.n_envs):
            self._allocate(delta)
        rows, envs, data = delta.rows, delta.envs, delta.data
        self.observations["observation"][rows, envs] = data["observation"]
        self.observations["achieved_goal"][rows, envs] = data["achieved_goal"]
        self.next_observations["achieved_goal"][rows, envs] = data["next_achieved_goal"]
        self.actions[rows, envs] = data["actions"]
        table = delta.table
        starts, env_indices, lengths = table["start_rows"], table["env_indices"], table["lengths"]
        cell_rows, cell_envs = episode_cells(starts, env_indices, lengths, self.buffer_size)
        # The buffer's validity rule (ep_length > 0 exactly on the cells of intact finished episodes), rebuilt.
        self.ep_length[:] = 0
        self.ep_length[cell_rows, cell_envs] = np.repeat(lengths, lengths)
        self.ep_start[cell_rows, cell_envs] = np.repeat(starts, lengths)
        self.pos = delta.pos
        ids = table["episode_ids"]
        self._table = EpisodeTable(starts, env_indices, lengths, np.full(len(ids), np.nan), ids)
        if len(ids):
            self.max_id = max(self.max_id, int(ids.max()))

    def episode_scores(self) -> EpisodeTable:
        """The episode table of the last update, oldest first (no scores: training does not read them)."""
        return self._table


@dataclass
class RoundRequest:
    """
    Everything a round needs besides the mirror: the model and trainer as they are, the round's size and mix, what to
    rescore, and the data delta.

    :param model_kwargs: :meth:`~sb3_cai.influence.model.CAIModel.get_constructor_kwargs`
    :param model_state: the model's ``state_dict`` (on the CPU)
    :param trainer_kwargs: :meth:`~sb3_cai.influence.trainer.CAIModelTrainer.replica_kwargs`
    :param optimizer_state: Adam's ``state_dict`` (on the CPU)
    :param trainer_rng_states: states of the trainer's minibatch and pool generators
    :param n_updates: the trainer's update counter
    :param n_batches: minibatches of the round (the schedule's)
    :param recent_fraction: share of each minibatch from the newest episodes
    :param recent_episodes: size of the recent pool
    :param settings: early stopping and what a round keeps
    :param rescore_first: table position from which episodes are rescored after training (``None``: no rescoring)
    :param skip_rescore_if_unchanged: do not rescore when the round leaves the model unchanged
    :param scorer_kwargs: :meth:`~sb3_cai.influence.scorer.CAIScorer.replica_kwargs`
    :param scorer_rng_state: the scorer's generator where the rescoring starts drawing
    :param score_batch_size: observations per scorer call (the buffer's ``score_batch_size``)
    :param device: torch device of the round
    :param delta: the data delta for the worker's mirror
    """

    model_kwargs: dict[str, Any]
    model_state: dict[str, th.Tensor]
    trainer_kwargs: dict[str, Any]
    optimizer_state: dict[str, Any]
    trainer_rng_states: dict[str, Any]
    n_updates: int
    n_batches: int
    recent_fraction: float
    recent_episodes: int
    settings: RoundSettings
    rescore_first: int | None
    skip_rescore_if_unchanged: bool
    scorer_kwargs: dict[str, Any]
    scorer_rng_state: dict[str, Any]
    score_batch_size: int
    device: str
    delta: ReplayDelta


@dataclass
class RoundResult:
    """
    What a round hands back: the trained model and trainer state, the round's metrics and the new scores.

    :param model_state: the trained model's ``state_dict`` (on the CPU)
    :param optimizer_state: Adam's ``state_dict`` after the round (on the CPU)
    :param trainer_rng_states: the trainer's generators after the round
    :param n_updates: the trainer's update counter after the round
    :param fit: the trainer's round metrics (``model_nll``, ``n_batches``, ...)
    :param train_seconds: wall clock of the training in the worker
    :param rescore_seconds: wall clock of the rescoring in the worker
    :param cpu_seconds: CPU seconds the worker spent on the round (its own process time)
    :param rescored: the rescored episodes (``start_rows``, ``env_indices``, ``lengths``, ``episode_ids``); empty
        when nothing was rescored
    :param scores: their transition scores (float32), episode after episode
    :param torch_threads: torch threads the worker ran the round with
    """

    model_state: dict[str, th.Tensor]
    optimizer_state: dict[str, Any]
    trainer_rng_states: dict[str, Any]
    n_updates: int
    fit: dict[str, float]
    train_seconds: float
    rescore_seconds: float
    cpu_seconds: float
    rescored: dict[str, np.ndarray] = field(default_factory=dict)
    scores: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.float32))
    torch_threads: int = 1

    @property
    def did_rescore(self) -> bool:
        """Whether the round rescored (it does not when the model came back unchanged)."""
        return bool(self.rescored)

    def to_state(self) -> dict[str, Any]:
        """The result as tensors and plain data (for a checkpoint loadable with ``weights_only=True``)."""
        return {
            "model_state": self.model_state,
            "optimizer_state": self.optimizer_state,
            "trainer_rng_states": self.trainer_rng_states,
            "n_updates": self.n_updates,
            "fit": dict(self.fit),
            "seconds": [self.train_seconds, self.rescore_seconds, self.cpu_seconds],
            "rescored": {name: th.from_numpy(np.ascontiguousarray(a)) for name, a in self.rescored.items()},
            "scores": th.from_numpy(np.ascontiguousarray(self.scores)),
            "torch_threads": self.torch_threads,
        }

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> "RoundResult":
        """:param state: the output of :meth:`to_state`"""
        train_seconds, rescore_seconds, cpu_seconds = state["seconds"]
        return cls(
            state["model_state"],
            state["optimizer_state"],
            state["trainer_rng_states"],
            int(state["n_updates"]),
            dict(state["fit"]),
            float(train_seconds),
            float(rescore_seconds),
            float(cpu_seconds),
            {name: tensor.numpy() for name, tensor in state["rescored"].items()},
            state["scores"].numpy(),
            int(state.get("torch_threads", 1)),  # not in the checkpoints of earlier versions, which used one
        )


@dataclass
class PendingRound:
    """
    A round that started and has not taken effect yet: when it started and takes effect, what it rescores, where the
    scorer's generator stood, and (once the worker is done, or a checkpoint waited for it) its result.

    :param submitted_episodes: finished episodes when the round started
    :param due_episodes: finished episodes at which it takes effect
    :param newest_id: finishing number of the newest episode the round saw (-1: none)
    :param full: whether it rescored the whole buffer (else the newest episodes)
    :param scorer_state_before: the scorer's generator where the rescoring draws start
    :param scorer_state_after: the scorer's generator after the main process skipped those draws
    :param result: the round's result, ``None`` while the worker runs it
    """

    submitted_episodes: int
    due_episodes: int
    newest_id: int
    full: bool
    scorer_state_before: dict[str, Any]
    scorer_state_after: dict[str, Any]
    result: RoundResult | None = None

    def to_state(self) -> dict[str, Any]:
        """Tensors and plain data (generator states as JSON: their 128-bit integers do not load with ``weights_only``)."""
        assert self.result is not None, "take the result of a round in flight before saving it"
        result = self.result.to_state()
        result["trainer_rng_states"] = json.dumps(result["trainer_rng_states"])
        return {
            "episodes": [self.submitted_episodes, self.due_episodes, self.newest_id],
            "full": self.full,
            "scorer_states": json.dumps([self.scorer_state_before, self.scorer_state_after]),
            "result": result,
        }

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> "PendingRound":
        """:param state: the output of :meth:`to_state`"""
        submitted, due, newest = (int(value) for value in state["episodes"])
        before, after = json.loads(state["scorer_states"])
        result = dict(state["result"])
        result["trainer_rng_states"] = json.loads(result["trainer_rng_states"])
        return cls(submitted, due, newest, bool(state["full"]), before, after, RoundResult.from_state(result))


def to_cpu(value: Any) -> Any:
    """``value`` with every tensor inside it (dicts, lists, tuples) moved to the CPU (for pickling across processes)."""
    if isinstance(value, th.Tensor):
        return value.detach().cpu()
    if isinstance(value, dict):
        return {key: to_cpu(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(to_cpu(item) for item in value)
    return value


def trainer_rng_states(trainer: CAIModelTrainer) -> dict[str, Any]:
    """The states of the trainer's minibatch and pool generators (they travel with a round and come back with it).

    :param trainer: the trainer
    """
    return {"trainer": generator_state(trainer.rng), "trainer_pool": generator_state(trainer.pool_rng)}


def load_trainer_state(
    trainer: CAIModelTrainer, optimizer_state: dict[str, Any], rng_states: dict[str, Any], n_updates: int
) -> None:
    """Put a trainer where a round left (or found) it: Adam's state, the generators and the update counter.

    :param trainer: the trainer to change
    :param optimizer_state: Adam's ``state_dict``
    :param rng_states: from :func:`trainer_rng_states`
    :param n_updates: the update counter
    """
    trainer.load_optimizer_state(optimizer_state)
    set_generator_state(trainer.rng, rng_states["trainer"])
    set_generator_state(trainer.pool_rng, rng_states["trainer_pool"])
    trainer.n_updates = n_updates


def run_round(request: RoundRequest, mirror: ReplayMirror) -> RoundResult:
    """
    One model round on the mirror: rebuild model and trainer from the request, train, rescore, return the state.

    :param request: the round
    :param mirror: the worker's mirror (updated with the request's delta here)
    """
    cpu_start = time.process_time()
    mirror.update(request.delta)
    model = CAIModel.from_kwargs(request.model_kwargs)
    model.load_state_dict(request.model_state)
    trainer = CAIModelTrainer(model, device=request.device, **request.trainer_kwargs)
    load_trainer_state(trainer, request.optimizer_state, request.trainer_rng_states, request.n_updates)

    start = time.perf_counter()
    fit = trainer.train_round(mirror, request.n_batches, request.recent_fraction, request.recent_episodes, request.settings)
    train_seconds = time.perf_counter() - start

    rescored: dict[str, np.ndarray] = {}
    scores = np.zeros(0, dtype=np.float32)
    start = time.perf_counter()
    unchanged = bool(fit.get("model_unchanged", 0.0)) and request.skip_rescore_if_unchanged
    if request.rescore_first is not None and not unchanged:
        table = mirror.episode_scores()
        first = request.rescore_first
        rescored = {
            "start_rows": table.start_rows[first:],
            "env_indices": table.env_indices[first:],
            "lengths": table.lengths[first:],
            "episode_ids": table.episode_ids[first:],
        }
        rows, envs = episode_cells(rescored["start_rows"], rescored["env_indices"], rescored["lengths"], mirror.buffer_size)
        # Chunks side by side, one torch thread each: the same per-chunk arithmetic, so the same scores, as on one.
        scorer = CAIScorer(model, n_threads=th.get_num_threads(), **request.scorer_kwargs)
        set_generator_state(scorer.rng, request.scorer_rng_state)
        scores = call_score_fn(scorer, mirror.observations["observation"][rows, envs], request.score_batch_size)
    rescore_seconds = time.perf_counter() - start
    return RoundResult(
        to_cpu(model.state_dict()),
        to_cpu(trainer.optimizer.state_dict()),
        trainer_rng_states(trainer),
        trainer.n_updates,
        fit,
        train_seconds,
        rescore_seconds,
        time.process_time() - cpu_start,
        rescored,
        scores,
        th.get_num_threads(),
    )


def _worker_main(connection: Connection, torch_threads: int) -> None:
    """The worker process: run the rounds it is sent on its mirror until told to stop (or the pipe closes)."""
    th.set_num_threads(torch_threads)
    mirror = ReplayMirror()
    while True:
        try:
            message = connection.recv()
        except EOFError:  # the main process is gone
            return
        if message is None:
            return
        try:
            connection.send(("ok", run_round(message, mirror)))
        except Exception:  # the main process raises it with the worker's traceback
            connection.send(("error", traceback.format_exc()))


class RoundWorker:
    """
    The main process's handle on the worker process: :meth:`submit` a round, :meth:`result` to wait for it. The worker
    keeps a :class:`ReplayMirror`; :attr:`mirror_id` is the newest finishing number it holds, so :func:`replay_delta`
    sends only what is new.

    The worker is a ``spawn``-ed process (safe with torch threads and CUDA); as with SB3's ``SubprocVecEnv``, a script
    that starts a run must guard its entry point with ``if __name__ == "__main__":``.

    :param torch_threads: torch's threads in the worker (1: the worker takes one core): intra-op threads for its
        training, and chunks scored side by side for its rescoring (:class:`~sb3_cai.influence.scorer.CAIScorer`
        ``n_threads``, whose scores do not depend on it).
    """

    def __init__(self, torch_threads: int = CAISettings.worker_threads) -> None:
        context = mp.get_context("spawn")
        self._connection, child = context.Pipe()
        self._process = context.Process(target=_worker_main, args=(child, torch_threads), daemon=True, name="cai-rounds")
        self._process.start()
        child.close()
        self.mirror_id = -1
        self._in_flight = False

    @property
    def in_flight(self) -> bool:
        """Whether a round was submitted and its result not yet taken."""
        return self._in_flight

    def submit(self, request: RoundRequest) -> None:
        """Send a round to the worker (one at a time).

        :param request: the round; its delta must start after :attr:`mirror_id`
        """
        if self._in_flight:
            raise RuntimeError("a model round is already in flight: take its result first")
        self._check_alive()
        self._connection.send(request)
        self._in_flight = True
        ids = request.delta.table["episode_ids"]
        if len(ids):
            self.mirror_id = max(self.mirror_id, int(ids.max()))

    def ready(self) -> bool:
        """Whether the round in flight has finished (never blocks)."""
        return self._in_flight and self._connection.poll()

    def result(self) -> RoundResult:
        """Wait for the round in flight and return its result.

        :raises RuntimeError: if the round failed in the worker (with its traceback) or the worker died
        """
        if not self._in_flight:
            raise RuntimeError("no model round in flight")
        while not self._connection.poll(1.0):
            self._check_alive()
        try:
            status, payload = self._connection.recv()
        except EOFError:
            self._check_alive()
            raise
        self._in_flight = False
        if status != "ok":
            raise RuntimeError(f"the CAI model round failed in the worker process:\n{payload}")
        return payload

    def _check_alive(self) -> None:
        if not self._process.is_alive():
            raise RuntimeError(
                f"the CAI model-round worker process died (exit code {self._process.exitcode}); "
                "resume the run from its last checkpoint"
            )

    def close(self) -> None:
        """Stop the worker (a round in flight is abandoned)."""
        if self._process.is_alive():
            with contextlib.suppress(BrokenPipeError, OSError):  # the worker may have gone since the check
                self._connection.send(None)
            self._process.join(timeout=10)
            if self._process.is_alive():
                self._process.terminate()
                self._process.join()
        self._connection.close()
        self._in_flight = False


@dataclass
class HandOver:
    """
    What putting a pipelined round into effect did (for the callback's counters and log).

    :param pending: the round, with its result
    :param wait_seconds: seconds the main process waited for the worker
    :param n_rescored: transitions that got new scores (the worker's and the episodes finished since the start)
    :param main_rescore_seconds: seconds the main process spent storing and rescoring
    """

    pending: PendingRound
    wait_seconds: float
    n_rescored: int
    main_rescore_seconds: float


class PipelinedRounds:
    """
    The main process's side of pipelined rounds: :meth:`start` sends a round to the worker with the state a
    synchronous round would start from; once :attr:`round_lag` more episodes have finished (:meth:`due`),
    :meth:`hand_over` puts its weights, trainer state and scores into effect, waiting for the worker if it is not done.

    :param round_lag: finished episodes between the start of a round and its hand-over
    :param torch_threads: torch's threads of the worker (:class:`RoundWorker`)
    """

    def __init__(self, round_lag: int, torch_threads: int = CAISettings.worker_threads) -> None:
        self.round_lag = round_lag
        self.torch_threads = torch_threads
        #: The round that started and has not taken effect yet (with its result once taken from the worker).
        self.pending: PendingRound | None = None
        self._worker: RoundWorker | None = None

    def open(self) -> None:
        """Start the worker process unless it runs (at the start of ``learn()``, so that it is up by the first round)."""
        if self._worker is None:
            self._worker = RoundWorker(self.torch_threads)

    def close(self) -> None:
        """Take the result of a round in flight (it still takes effect when it is due) and stop the worker."""
        if self.pending is not None and self.pending.result is None:
            self.collect()
        if self._worker is not None:
            self._worker.close()
            self._worker = None

    def due(self, n_episodes: int) -> bool:
        """Whether a pending round takes effect at ``n_episodes`` finished episodes.

        :param n_episodes: finished episodes so far
        """
        return self.pending is not None and n_episodes >= self.pending.due_episodes

    def collect(self) -> float:
        """Wait for the round in flight and keep its result in :attr:`pending`; returns the seconds waited."""
        assert self.pending is not None and self._worker is not None
        start = time.perf_counter()
        self.pending.result = self._worker.result()
        return time.perf_counter() - start

    def start(
        self,
        model: CAIModel,
        trainer: CAIModelTrainer,
        scorer: CAIScorer,
        buffer: Any,
        n_episodes: int,
        *,
        n_batches: int,
        recent_fraction: float,
        recent_episodes: int,
        settings: RoundSettings,
        rescore_newest: int | None,
        first_round: bool,
    ) -> None:
        """
        Send a round to the worker; it takes effect at ``n_episodes + round_lag`` finished episodes.

        :param model: the forward model as it is now
        :param trainer: its trainer (its state travels with the round)
        :param scorer: the scorer; its generator skips the draws the worker's rescoring makes
        :param buffer: the :class:`~sb3_cai.buffers.CAIHerReplayBuffer`
        :param n_episodes: finished episodes now
        :param n_batches: minibatches of the round
        :param recent_fraction: share of each minibatch from the newest episodes
        :param recent_episodes: size of the recent pool
        :param settings: early stopping and what a round keeps
        :param rescore_newest: rescore the newest this many episodes after training; ``None``: the whole buffer
        :param first_round: whether this is the model's first round (it rescores even if the model comes back unchanged)
        """
        if self.pending is not None:
            raise RuntimeError("a pipelined round is pending: hand it over first")
        self.open()
        assert self._worker is not None
        table = buffer.episode_scores()
        n_table = int(table.lengths.shape[0])
        first = 0 if rescore_newest is None else max(n_table - rescore_newest, 0)
        # The rescoring draws K candidates per state from the scorer's stream; the main process skips past them.
        rng = scorer.rng
        before = generator_state(rng)
        draws = int(table.lengths[first:].sum()) * scorer.n_actions * scorer.action_dim
        rng.bit_generator.advance(draws)  # type: ignore[attr-defined]  # PCG64 and its kin (checked by the callback)
        request = RoundRequest(
            model_kwargs=model.get_constructor_kwargs(),
            model_state=to_cpu(model.state_dict()),
            trainer_kwargs=trainer.replica_kwargs(),
            optimizer_state=to_cpu(trainer.optimizer.state_dict()),
            trainer_rng_states=trainer_rng_states(trainer),
            n_updates=trainer.n_updates,
            n_batches=n_batches,
            recent_fraction=recent_fraction,
            recent_episodes=recent_episodes,
            settings=settings,
            rescore_first=first,
            skip_rescore_if_unchanged=not first_round,
            scorer_kwargs=scorer.replica_kwargs(),
            scorer_rng_state=before,
            score_batch_size=buffer.score_batch_size,
            device=str(trainer.device),
            delta=replay_delta(buffer, self._worker.mirror_id),
        )
        self._worker.submit(request)
        newest_id = int(table.episode_ids[-1]) if n_table else -1
        full = rescore_newest is None
        self.pending = PendingRound(n_episodes, n_episodes + self.round_lag, newest_id, full, before, generator_state(rng))

    def hand_over(self, model: CAIModel, trainer: CAIModelTrainer, scorer: CAIScorer, buffer: Any) -> HandOver:
        """
        Put the pending round into effect: the model's weights, the trainer's state, the scorer on the buffer and the
        new scores (waiting for the worker if needed).

        :param model: the forward model (its weights are replaced)
        :param trainer: its trainer
        :param scorer: the scorer (attached to the buffer; it rescores the episodes finished since the round started)
        :param buffer: the :class:`~sb3_cai.buffers.CAIHerReplayBuffer`
        """
        pending = self.pending
        assert pending is not None, "no pipelined round is pending"
        wait_seconds = self.collect() if pending.result is None else 0.0
        result = pending.result
        assert result is not None
        self.pending = None
        model.load_state_dict(result.model_state)
        load_trainer_state(trainer, result.optimizer_state, result.trainer_rng_states, result.n_updates)
        buffer.set_score_fn(scorer)
        start = time.perf_counter()
        n_rescored = 0
        if result.did_rescore:
            rescored = result.rescored
            n_rescored = buffer.store_scores(
                rescored["start_rows"], rescored["env_indices"], rescored["lengths"], rescored["episode_ids"], result.scores
            )
            # Episodes finished since the round started were scored with the old model: rescore them with the new one.
            # Left with the old scores they would rank apart from the rest (a newer model scores higher as it learns)
            # and the newest data would be sampled too little until the next round.
            newer = int(np.count_nonzero(buffer.episode_scores().episode_ids > pending.newest_id))
            if newer > 0:
                n_rescored += buffer.rescore(scorer, newest_episodes=newer)
        elif generator_state(scorer.rng) == pending.scorer_state_after:
            # Nothing rescored and nothing drawn since the start: leave the stream where a synchronous round would.
            set_generator_state(scorer.rng, pending.scorer_state_before)
        return HandOver(pending, wait_seconds, int(n_rescored), time.perf_counter() - start)
