"""Checkpoints of a run: what is saved to resume it exactly, and loading it back.

A checkpoint folder (``run/checkpoint/``) holds ``model.zip`` (SB3), ``vecnormalize.pkl``, ``cai_model.pt`` (the CAI
training callback's state), ``replay_buffer.pkl`` (optional), ``random_state.json`` (see :mod:`sb3_cai.random_state`)
and ``state.json`` (episode counter).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

from sb3_cai.config import RunError
from sb3_cai.evaluation import EpisodeEvalCallback
from sb3_cai.random_state import (
    capture_global_random_state,
    generator_state,
    own_generator,
    vec_env_random_states,
    vec_env_reset_records,
)

CHECKPOINT_DIR = "checkpoint"
STATE_FILE = "state.json"
#: The checkpoint file with the random-number state (see :mod:`sb3_cai.random_state`).
RANDOM_STATE_FILE = "random_state.json"
#: The key of ``state.json`` that marks a run stopped by ``eval.stop_at_success`` (``{"success_rate", "episode"}``).
STOPPED_KEY = "stopped_at_success"


class RunCheckpointCallback(BaseCallback):
    """Save everything needed to resume every ``every_episodes`` training episodes (and at the end of training).

    Files go to ``checkpoint_dir``: ``model.zip`` (SB3), ``vecnormalize.pkl``, ``cai_model.pt`` (the CAI
    training callback's state), ``replay_buffer.pkl`` (optional), ``random_state.json`` (see
    :mod:`sb3_cai.random_state`) and ``state.json`` (episode counter), each written to a temporary name and renamed,
    so that an interrupted save never leaves a half-written checkpoint behind.

    A checkpoint falls due at the step that finishes its episode, but is written at the start of the next rollout:
    by then SB3 has stored that step's transition and run the episode's gradient updates, so the checkpoint holds the
    whole episode and a resumed run continues exactly where an uninterrupted one would.

    :param checkpoint_dir: The folder.
    :param every_episodes: Training episodes between checkpoints.
    :param save_buffer: Also save the replay buffer (large, but needed to resume without losing data).
    :param cai_callback: The CAI model-training callback whose state to save (``None`` when the run has none).
    :param episodes_done: Episodes already trained (when resuming).
    :param evaluation: The run's evaluation callback: once it has stopped training at its ``stop_at_success``,
        ``state.json`` records that under :data:`STOPPED_KEY` (``{"success_rate", "episode"}``); its env's random
        state is saved too.
    :param exploration: The run's active-exploration callback, whose generator's state is saved (``None``: none).
    :param should_stop: Called at each rollout start: ``True`` when training is about to stop there (an interrupted
        run, see :class:`sb3_cai.training.InterruptCallback`); the checkpoint is then written and is the run's last.
    """

    def __init__(
        self,
        checkpoint_dir: str | Path,
        every_episodes: int,
        save_buffer: bool = True,
        cai_callback: BaseCallback | None = None,
        episodes_done: int = 0,
        evaluation: EpisodeEvalCallback | None = None,
        exploration: BaseCallback | None = None,
        should_stop: Callable[[], bool] | None = None,
    ) -> None:
        super().__init__(verbose=0)
        self.checkpoint_dir = Path(checkpoint_dir)
        self.every_episodes = every_episodes
        self.save_buffer = save_buffer
        self.cai_callback = cai_callback
        self.episodes_done = episodes_done
        self.evaluation = evaluation
        self.exploration = exploration
        self.should_stop = should_stop
        self._next = (episodes_done // every_episodes + 1) * every_episodes
        self._due = False
        self._final_written = False

    def _on_step(self) -> bool:
        self.episodes_done += int(np.sum(self.locals["dones"]))
        if self.episodes_done >= self._next:
            self._next = (self.episodes_done // self.every_episodes + 1) * self.every_episodes
            self._due = True  # written at the next rollout start, once the step is stored and trained on
        return True

    def _on_training_start(self) -> None:
        self._final_written = False

    def _on_rollout_start(self) -> None:
        stopping = self.evaluation is not None and self.evaluation.stop_pending
        stopping = stopping or (self.should_stop is not None and self.should_stop())
        if self._due or stopping:
            self.save()
            # A stopped run takes one more step (not stored) before learn() returns: this checkpoint is its last.
            self._final_written = stopping

    def _on_training_end(self) -> None:
        if not self._final_written:
            self.save()

    def random_state(self) -> dict[str, Any]:
        """What ``random_state.json`` holds: the global generators, the action space's, each training sub-env's
        last reset, the evaluation env's generators and the exploration callback's."""
        env = self.model.get_env()
        assert env is not None
        state: dict[str, Any] = {
            "global": capture_global_random_state(),
            "action_space": generator_state(self.model.action_space.np_random),
            "train_env_resets": vec_env_reset_records(env),
            "eval_env": vec_env_random_states(self.evaluation.eval_env) if self.evaluation is not None else None,
        }
        rng = own_generator(self.exploration)
        state["exploration"] = generator_state(rng) if rng is not None else None
        return state

    def save(self) -> None:
        """Write a complete checkpoint now."""
        self._due = False
        self.checkpoint_dir.mkdir(parents=True, exist_ok=True)
        start = time.time()
        _atomic(self.checkpoint_dir / "model.zip", lambda tmp: self.model.save(tmp))
        vec_normalize = self.model.get_vec_normalize_env()
        if vec_normalize is not None:
            _atomic(self.checkpoint_dir / "vecnormalize.pkl", lambda tmp: vec_normalize.save(tmp))
        if self.cai_callback is not None:
            _atomic(self.checkpoint_dir / "cai_model.pt", lambda tmp: self.cai_callback.save(tmp))  # type: ignore[union-attr]
        if self.save_buffer:
            model = self.model
            assert isinstance(model, OffPolicyAlgorithm)
            _atomic(self.checkpoint_dir / "replay_buffer.pkl", lambda tmp: model.save_replay_buffer(tmp))
        random_state = json.dumps(self.random_state())
        _atomic(self.checkpoint_dir / RANDOM_STATE_FILE, lambda tmp: Path(tmp).write_text(random_state))
        state: dict[str, Any] = {
            "episodes_done": self.episodes_done,
            "num_timesteps": self.model.num_timesteps,
            "saved_at": time.time(),
        }
        if self.evaluation is not None and self.evaluation.stopped:  # so that a resume does not go on blindly
            state[STOPPED_KEY] = {"success_rate": self.evaluation.stop_at_success, "episode": self.episodes_done}
        _atomic(self.checkpoint_dir / STATE_FILE, lambda tmp: Path(tmp).write_text(json.dumps(state)))
        self.logger.record("time/checkpoint_s", time.time() - start)


def _atomic(path: Path, write: Callable[[str], Any]) -> None:
    """Write ``path`` through a temporary file in the same folder and rename it into place.

    :param path: The final file.
    :param write: Writes the content to the given temporary path.
    """
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    write(str(tmp))
    os.replace(tmp, path)


def _load_random_state(checkpoint: Path, verbose: int) -> dict[str, Any] | None:
    """``random_state.json`` of a checkpoint; ``None`` (with a note) for checkpoints written before it existed."""
    path = checkpoint / RANDOM_STATE_FILE
    if not path.is_file():
        if verbose:
            print(f"{path} is missing (a checkpoint of an older sb3-cai): the resumed run draws new random numbers")
        return None
    try:
        state = json.loads(path.read_text())
        if not isinstance(state, dict) or not {"global", "action_space"} <= state.keys():
            raise ValueError("expected an object with 'global' and 'action_space'")
    except ValueError as error:
        raise RunError(f"Corrupt random state {str(path)!r}: {error}") from error
    return state


def _load_vec_normalize(path: Path, venv: VecEnv) -> VecNormalize:
    if not path.is_file():
        raise RunError(f"Checkpoint has no normalization statistics ({path} is missing)")
    try:
        return VecNormalize.load(str(path), venv)
    except Exception as error:
        raise RunError(f"Corrupt normalization statistics {str(path)!r}: {error}") from error
