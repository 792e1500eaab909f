"""Checkpoints of a run: what is saved to resume it exactly, how a set of files is made complete, and loading it back.

A checkpoint is a set of parts: ``model.zip`` (SB3), ``vecnormalize.pkl``, ``cai_model.pt`` (the CAI training
callback's state), ``replay_buffer.pkl`` (optional), ``random_state.json`` (see :mod:`sb3_cai.random_state`) and
``state.json`` (episode counter), plus ``manifest.json``, which names every part with its size and SHA-256 and the
episode the set belongs to. The set is atomic:

1. the parts go into a fresh folder ``checkpoint.next/``, each flushed to disk;
2. ``manifest.json`` is written last (through a temporary name): a folder with a manifest is complete;
3. ``checkpoint/`` is renamed to ``checkpoint.prev/``, ``checkpoint.next/`` to ``checkpoint/``, and only then is
   ``checkpoint.prev/`` removed.

So the previous complete checkpoint stays until the new one is complete, and a kill at any instant leaves one:
``checkpoint/``, or ``checkpoint.next/`` once its manifest is written; :func:`open_checkpoint` (and the next save)
finish such a save first (:func:`settle_checkpoint`). :func:`open_checkpoint` verifies the set against its manifest
and the parts the run's configuration needs (:func:`required_parts`), and refuses a partial, mixed or corrupt set
with a message that names the part.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

from sb3_cai.components import uses_cai_model
from sb3_cai.config import Config, RunError
from sb3_cai.evaluation import EpisodeEvalCallback
from sb3_cai.random_state import (
    capture_global_random_state,
    generator_state,
    own_generator,
    vec_env_random_states,
    vec_env_reset_records,
)

CHECKPOINT_DIR = "checkpoint"
#: The folder a checkpoint is written into before it becomes ``checkpoint/`` (``CHECKPOINT_DIR + NEXT_SUFFIX``).
NEXT_SUFFIX = ".next"
#: The folder the previous checkpoint is moved to while the new one takes its place.
PREV_SUFFIX = ".prev"
#: Written last: the parts of the set with their sizes and checksums, and the episode it belongs to.
MANIFEST_FILE = "manifest.json"
#: Version of the manifest's layout.
MANIFEST_FORMAT = 1
MODEL_FILE = "model.zip"
VEC_NORMALIZE_FILE = "vecnormalize.pkl"
CAI_MODEL_FILE = "cai_model.pt"
REPLAY_BUFFER_FILE = "replay_buffer.pkl"
STATE_FILE = "state.json"
#: The checkpoint file with the random-number state (see :mod:`sb3_cai.random_state`).
RANDOM_STATE_FILE = "random_state.json"
#: The key of ``state.json`` that marks a run stopped by ``eval.stop_at_success`` (``{"success_rate", "episode"}``).
STOPPED_KEY = "stopped_at_success"

#: Test hook (fault injection): the process SIGKILLs itself at this step of its checkpoint writing (counted from 1
#: over all saves of the process). At a step named ``... half written`` the part (or the manifest) is first cut to
#: half its length: what a kill during its write leaves on disk.
KILL_AT_STEP_ENV = "SB3_CAI_KILL_AT_CHECKPOINT_STEP"
#: Test hook: append ``<step> <name>`` for every step of checkpoint writing to this file.
STEP_LOG_ENV = "SB3_CAI_CHECKPOINT_STEP_LOG"


class RunCheckpointCallback(BaseCallback):
    """Save everything needed to resume every ``every_episodes`` training episodes (and at the end of training).

    Each checkpoint is a complete set in ``checkpoint_dir`` (see the module docstring): written into a fresh folder,
    marked complete by its ``manifest.json`` and moved into place, so that the previous checkpoint stays until the
    new one is complete.

    A checkpoint falls due at the step that finishes its episode, but is written at the start of the next rollout:
    by then SB3 has stored that step's transition and run the episode's gradient updates, so the checkpoint holds the
    whole episode and a resumed run continues exactly where an uninterrupted one would.

    :param checkpoint_dir: The folder of the current checkpoint (``run/checkpoint``).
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
        """Write a complete checkpoint now; it replaces the current one only once it is complete."""
        self._due = False
        start = time.time()
        settle_checkpoint(self.checkpoint_dir)
        writer = _SetWriter(_sibling(self.checkpoint_dir, NEXT_SUFFIX))
        writer.part(MODEL_FILE, self.model.save)
        vec_normalize = self.model.get_vec_normalize_env()
        if vec_normalize is not None:
            writer.part(VEC_NORMALIZE_FILE, vec_normalize.save)
        if self.cai_callback is not None:
            writer.part(CAI_MODEL_FILE, self.cai_callback.save)  # type: ignore[attr-defined]
        if self.save_buffer:
            model = self.model
            assert isinstance(model, OffPolicyAlgorithm)
            writer.part(REPLAY_BUFFER_FILE, model.save_replay_buffer)
        random_state = json.dumps(self.random_state())
        writer.part(RANDOM_STATE_FILE, lambda path: Path(path).write_text(random_state))
        state: dict[str, Any] = {
            "episodes_done": self.episodes_done,
            "num_timesteps": self.model.num_timesteps,
            "saved_at": time.time(),
        }
        if self.evaluation is not None and self.evaluation.stopped:  # so that a resume does not go on blindly
            state[STOPPED_KEY] = {"success_rate": self.evaluation.stop_at_success, "episode": self.episodes_done}
        writer.part(STATE_FILE, lambda path: Path(path).write_text(json.dumps(state)))
        writer.finish(self.episodes_done)
        _make_current(writer.folder, self.checkpoint_dir)
        self.logger.record("time/checkpoint_s", time.time() - start)


# ------------------------------------------------------------------------------------------ writing a complete set


class _FaultHook:
    """The test hooks :data:`KILL_AT_STEP_ENV` and :data:`STEP_LOG_ENV` (read at each step, so that a test can set
    them in a child process's environment); the step counter runs over all saves of the process."""

    def __init__(self) -> None:
        self.steps = 0

    def step(self, name: str, torn: Path | None = None) -> None:
        """One step of checkpoint writing has been done.

        :param name: What was just done (for the step log).
        :param torn: The file just written, cut to half its length before the kill when the kill falls here.
        """
        self.steps += 1
        log = os.environ.get(STEP_LOG_ENV)
        if log:
            with open(log, "a") as handle:
                handle.write(f"{self.steps} {name}\n")
        if os.environ.get(KILL_AT_STEP_ENV) == str(self.steps):
            if torn is not None:
                with open(torn, "r+b") as handle:
                    handle.truncate(os.path.getsize(torn) // 2)
            os.kill(os.getpid(), signal.SIGKILL)


_fault_hook = _FaultHook()


class _SetWriter:
    """Writes the parts of one checkpoint into a fresh folder, then its manifest.

    :param folder: The folder (removed first if a save that was interrupted left it).
    """

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.parts: dict[str, dict[str, Any]] = {}
        if folder.exists():
            shutil.rmtree(folder)
        folder.mkdir(parents=True)
        _fault_hook.step("folder made")

    def part(self, name: str, write: Callable[[str], Any]) -> None:
        """Write one part, flush it to disk and note its size and checksum.

        :param name: The file name.
        :param write: Writes the content to the given path.
        """
        path = self.folder / name
        write(str(path))
        _fault_hook.step(f"{name} half written", torn=path)
        self.parts[name] = {"bytes": path.stat().st_size, "sha256": _sha256(path, sync=True)}
        _fault_hook.step(f"{name} written")

    def finish(self, episode: int) -> None:
        """Write ``manifest.json``, which makes the set complete.

        :param episode: The episode the checkpoint belongs to.
        """
        manifest = {"format": MANIFEST_FORMAT, "episode": episode, "parts": self.parts}
        tmp = self.folder / f".{MANIFEST_FILE}.tmp"
        tmp.write_text(json.dumps(manifest, indent=1))
        _fault_hook.step(f"{MANIFEST_FILE} half written", torn=tmp)
        _sha256(tmp, sync=True)
        os.replace(tmp, self.folder / MANIFEST_FILE)
        _sync_folder(self.folder)
        _fault_hook.step(f"{MANIFEST_FILE} written")


def _make_current(complete: Path, current: Path) -> None:
    """Put a complete set in the place of the current one; the current one is removed only after that."""
    previous = _sibling(current, PREV_SUFFIX)
    if previous.exists():
        shutil.rmtree(previous)
    had_current = current.exists()
    if had_current:
        os.rename(current, previous)
        _fault_hook.step("current checkpoint moved aside")
    os.rename(complete, current)
    _sync_folder(current.parent)
    _fault_hook.step("new checkpoint in place")
    if had_current:
        shutil.rmtree(previous)
        _fault_hook.step("previous checkpoint removed")


def settle_checkpoint(checkpoint_dir: Path) -> None:
    """Finish what a killed save left: a complete ``checkpoint.next/`` (the kill fell after its manifest was written)
    becomes the current checkpoint, as the save would have made it; then an incomplete ``checkpoint.next/`` and a
    leftover ``checkpoint.prev/`` are removed.

    :param checkpoint_dir: The folder of the current checkpoint.
    """
    fresh, previous = _sibling(checkpoint_dir, NEXT_SUFFIX), _sibling(checkpoint_dir, PREV_SUFFIX)
    if (fresh / MANIFEST_FILE).is_file():
        _make_current(fresh, checkpoint_dir)
    if checkpoint_dir.exists():  # complete: only a complete set is ever renamed to it
        for leftover in (fresh, previous):
            if leftover.exists():
                shutil.rmtree(leftover)


def _sibling(folder: Path, suffix: str) -> Path:
    return folder.with_name(folder.name + suffix)


def _sha256(path: Path, sync: bool = False) -> str:
    """The file's SHA-256 (hex); with ``sync``, also flush the file to disk."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
        if sync:
            os.fsync(handle.fileno())
    return digest.hexdigest()


def _sync_folder(folder: Path) -> None:
    """Flush a folder's entries (new names, renames) to disk where the platform allows it."""
    try:
        descriptor = os.open(folder, os.O_RDONLY)
    except OSError:  # e.g. Windows, where folders cannot be opened
        return
    try:
        os.fsync(descriptor)
    except OSError:
        pass
    finally:
        os.close(descriptor)


# ------------------------------------------------------------------------------------------ opening and verifying


def required_parts(config: Config) -> dict[str, str]:
    """The parts a run's checkpoint must have, each with the reason (for the message when one is missing).

    :param config: The run configuration.
    """
    required = {name: "every checkpoint" for name in (MODEL_FILE, RANDOM_STATE_FILE, STATE_FILE)}
    if config["agent"]["norm_obs"]:
        required[VEC_NORMALIZE_FILE] = "agent.norm_obs: true"
    if uses_cai_model(config):
        required[CAI_MODEL_FILE] = "the run's CAI model (cai.prioritization, cai.bonus or cai.active)"
    if config["checkpoint"]["save_buffer"]:
        required[REPLAY_BUFFER_FILE] = "checkpoint.save_buffer: true"
    return required


@dataclass(frozen=True)
class Checkpoint:
    """A verified checkpoint: every part its manifest names is there, with the size and checksum it was written
    with, and every part the run needs is among them.

    :param folder: Its folder.
    :param episode: Training episodes it holds.
    :param parts: The names of its parts.
    :param state: The content of ``state.json``.
    :param random_state: The content of ``random_state.json``.
    """

    folder: Path
    episode: int
    parts: frozenset[str]
    state: dict[str, Any]
    random_state: dict[str, Any]

    def path(self, name: str) -> Path:
        """The path of a part (:class:`RunError` when the checkpoint has none of that name).

        :param name: The part's file name.
        """
        if name not in self.parts:
            raise RunError(f"Checkpoint {str(self.folder)!r} has no {name}")
        return self.folder / name

    def has(self, name: str) -> bool:
        """Whether the checkpoint has this part.

        :param name: The part's file name.
        """
        return name in self.parts


def open_checkpoint(checkpoint_dir: str | Path, required: Mapping[str, str]) -> Checkpoint:
    """The current checkpoint of a run, verified: its manifest, every part it names (present, of the recorded size
    and SHA-256), the parts the run needs, and ``state.json`` and ``random_state.json`` read. A kill between the two
    renames of a save is finished first (:func:`settle_checkpoint`).

    :param checkpoint_dir: The folder of the current checkpoint (``run/checkpoint``).
    :param required: The parts the run needs, with the reason for each (:func:`required_parts`).
    :raises RunError: With one line naming the problem: no checkpoint, an incomplete one (no manifest), a part that
        is missing, of the wrong size or checksum (written partly, damaged or from another checkpoint), a part the
        run needs that the checkpoint lacks, or a state that does not parse.
    """
    folder = Path(checkpoint_dir)
    settle_checkpoint(folder)
    run_dir = str(folder.parent)
    if not folder.is_dir():
        raise RunError(
            f"Run {run_dir!r} has no checkpoint to resume from ({folder} is missing: the run stopped before its first "
            "checkpoint was complete); remove the run directory to start it anew"
        )
    manifest_path = folder / MANIFEST_FILE
    if not manifest_path.is_file():
        raise RunError(
            f"Checkpoint {str(folder)!r} is incomplete or was written by an older sb3-cai: it has no {MANIFEST_FILE}, "
            "the file that marks a complete checkpoint"
        )
    try:
        manifest = json.loads(manifest_path.read_text())
        if not isinstance(manifest, dict) or manifest.get("format") != MANIFEST_FORMAT:
            raise ValueError(f"expected an object with format {MANIFEST_FORMAT}")
        episode, parts = manifest["episode"], manifest["parts"]
        if not isinstance(episode, int) or not isinstance(parts, dict):
            raise ValueError("expected an integer 'episode' and an object 'parts'")
        for name, entry in parts.items():
            if Path(name).name != name or not isinstance(entry, dict) or not {"bytes", "sha256"} <= entry.keys():
                raise ValueError(f"bad entry for part {name!r}")
    except (ValueError, KeyError) as error:
        raise RunError(f"Corrupt checkpoint manifest {str(manifest_path)!r}: {error}") from error
    for name, reason in required.items():
        if name not in parts:
            raise RunError(f"Checkpoint {str(folder)!r} has no {name}, which {reason} requires; refusing to resume without it")
    for name, entry in parts.items():
        _verify_part(folder / name, entry)
    state = _read_state(folder / STATE_FILE, episode)
    random_state = _read_random_state(folder / RANDOM_STATE_FILE)
    return Checkpoint(folder, episode, frozenset(parts), state, random_state)


def _verify_part(path: Path, entry: dict[str, Any]) -> None:
    if not path.is_file():
        raise RunError(f"Checkpoint part {str(path)!r} is missing (named in {MANIFEST_FILE})")
    size = path.stat().st_size
    if size != entry["bytes"]:
        raise RunError(
            f"Checkpoint part {str(path)!r} has {size} bytes, {MANIFEST_FILE} says {entry['bytes']} "
            "(written partly, damaged or from another checkpoint)"
        )
    if _sha256(path) != entry["sha256"]:
        raise RunError(
            f"Checkpoint part {str(path)!r} does not match its checksum in {MANIFEST_FILE} "
            "(damaged or from another checkpoint)"
        )


def _read_state(path: Path, episode: int) -> dict[str, Any]:
    """``state.json``, which must count the manifest's episode."""
    try:
        state = json.loads(path.read_text())
        if not isinstance(state, dict):
            raise ValueError("expected an object")
        episodes_done = int(state["episodes_done"])
    except (ValueError, KeyError, TypeError) as error:
        raise RunError(f"Corrupt checkpoint state {str(path)!r}: {error}") from error
    if episodes_done != episode:
        raise RunError(
            f"Checkpoint state {str(path)!r} is of episode {episodes_done}, its {MANIFEST_FILE} of episode {episode}"
        )
    return state


def _read_random_state(path: Path) -> dict[str, Any]:
    """``random_state.json``."""
    try:
        state = json.loads(path.read_text())
        if not isinstance(state, dict) or not {"global", "action_space"} <= state.keys():
            raise ValueError("expected an object with 'global' and 'action_space'")
    except ValueError as error:
        raise RunError(f"Corrupt random state {str(path)!r}: {error}") from error
    return state


def load_vec_normalize(path: Path, venv: VecEnv) -> VecNormalize:
    """The normalization statistics of a checkpoint around a fresh VecEnv.

    :param path: ``vecnormalize.pkl`` of a verified checkpoint.
    :param venv: The VecEnv to wrap.
    """
    try:
        return VecNormalize.load(str(path), venv)
    except Exception as error:
        raise RunError(f"Corrupt normalization statistics {str(path)!r}: {error}") from error
