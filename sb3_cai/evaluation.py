"""Periodic evaluation counted in training episodes, with the paper's success measure.

The paper evaluates 100 deterministic test episodes every 200 training episodes and counts an episode as a success
when the ``is_success`` of its *final* step is true (supplementary, Table S3). SB3's ``EvalCallback`` counts calls
to ``step()`` rather than episodes and averages ``is_success`` over the episode ends it sees, so this module
provides a small episode-counted evaluator instead.
"""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3 import HerReplayBuffer
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnv, VecNormalize, sync_envs_normalization

from sb3_cai.config import EvalSettings, check_setting, check_stop_at_success
from sb3_cai.replay_diagnostics import action_saturation

RESULT_FIELDS = ("episode", "timesteps", "success_rate", "mean_return", "wall_time_s")


def _results_file(path: str | Path) -> Path:
    """The ``results.csv`` file itself, or the one inside a run directory."""
    path = Path(path)
    return path / "results.csv" if path.is_dir() else path


def _write_rows(path: Path, rows: list[dict[str, Any]], append: bool) -> None:
    """Write evaluation rows as CSV (appending, or replacing the file), with the header when the file is new."""
    new_file = not append or not path.exists()
    with path.open("a" if append else "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=RESULT_FIELDS)
        if new_file:
            writer.writeheader()
        writer.writerows(rows)


def read_results(path: str | Path) -> list[dict[str, Any]]:
    """The evaluation rows of a results CSV written by :class:`EpisodeEvalCallback` (empty if there is none yet).

    :param path: The ``results.csv`` file, or a run directory that holds one.
    :return: One dict per evaluation with the keys of :data:`RESULT_FIELDS` (``episode`` an int, the rest floats).
    """
    path = _results_file(path)
    if not path.is_file():
        return []
    with path.open() as handle:
        rows = list(csv.DictReader(handle))
    return [{key: int(row[key]) if key == "episode" else float(row[key]) for key in RESULT_FIELDS} for row in rows]


def drop_results_after(path: str | Path, episode: int, dropped_name: str = "results_dropped.csv") -> int:
    """Move the evaluation rows of episodes after ``episode`` out of a results CSV (and its JSON twin).

    A run stopped between two checkpoints has evaluations of a trajectory that resuming from the last checkpoint
    replays anew; left in place they would appear twice, from two different agents. They are appended to
    ``dropped_name`` beside the file (with the same columns), so nothing is lost.

    :param path: The ``results.csv`` file, or a run directory that holds one.
    :param episode: The checkpoint's episode count; rows with a larger ``episode`` are moved.
    :param dropped_name: File name, in the same folder, that receives the moved rows.
    :return: The number of rows moved.
    """
    path = _results_file(path)
    rows = read_results(path)
    kept = [row for row in rows if row["episode"] <= episode]
    dropped = [row for row in rows if row["episode"] > episode]
    if not dropped:
        return 0
    _write_rows(path.with_name(dropped_name), dropped, append=True)
    _write_rows(path, kept, append=False)
    path.with_suffix(".json").write_text(json.dumps(kept, indent=1))
    return len(dropped)


def evaluate_final_success(model: BaseAlgorithm, env: VecEnv, n_episodes: int) -> tuple[float, float]:
    """Run ``n_episodes`` deterministic episodes; return (final-step success rate, mean extrinsic return).

    :param model: The agent (``predict(deterministic=True)`` is used, so exploration callbacks are bypassed).
    :param env: The evaluation VecEnv (any number of sub-envs; episodes are counted across them).
    :param n_episodes: How many episodes to finish.
    """
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}")
    successes: list[float] = []
    returns: list[float] = []
    n_envs = env.num_envs
    # Ask each sub-env for its share so that the result does not favour short episodes.
    targets = np.array([(n_episodes + i) // n_envs for i in range(n_envs)], dtype=int)
    counts = np.zeros(n_envs, dtype=int)
    current_returns = np.zeros(n_envs)
    obs = env.reset()
    while (counts < targets).any():
        actions, _ = model.predict(obs, deterministic=True)  # type: ignore[arg-type]
        obs, rewards, dones, infos = env.step(actions)
        current_returns += rewards
        for i in range(n_envs):
            if dones[i]:
                if counts[i] < targets[i]:
                    successes.append(float(infos[i].get("is_success", 0.0)))
                    returns.append(float(current_returns[i]))
                    counts[i] += 1
                current_returns[i] = 0.0
    return float(np.mean(successes)), float(np.mean(returns))


class EpisodeEvalCallback(BaseCallback):
    """Evaluate every ``eval_every`` finished training episodes and append the result to a CSV and a JSON file.

    :param eval_env: The evaluation VecEnv. When the training env is a ``VecNormalize``, wrap this one in a
        ``VecNormalize(training=False, norm_reward=False)`` too: its statistics are synced before each evaluation.
    :param eval_every: Training episodes (counted across all training sub-envs) between evaluations.
    :param n_eval_episodes: Deterministic test episodes per evaluation.
    :param results_path: CSV file with columns ``episode, timesteps, success_rate, mean_return, wall_time_s``;
        rows are appended, so a resumed run continues the same file. A JSON twin (same name, ``.json``) is rewritten.
    :param episodes_done: Episodes already trained (when resuming), so the schedule continues where it stopped.
    :param stop_at_success: Stop training (``learn()`` returns) after an evaluation that makes ``stop_consecutive``
        evaluations in a row — those of the results file included — reach this success rate; ``None``: never stop.
        :attr:`stopped` says whether it happened. ``learn()`` returns at the first step after the evaluation's
        episode, once SB3 has stored its last transition and run its gradient updates (SB3 ends training only from
        a step's callback, so that step is taken and not stored).
    :param stop_consecutive: How many evaluations in a row must reach ``stop_at_success``.
    :param verbose: Print each evaluation.
    """

    def __init__(
        self,
        eval_env: VecEnv,
        eval_every: int = EvalSettings.every_episodes,
        n_eval_episodes: int = EvalSettings.n_episodes,
        results_path: str | Path | None = None,
        episodes_done: int = 0,
        stop_at_success: float | None = EvalSettings.stop_at_success,
        stop_consecutive: int = EvalSettings.stop_consecutive,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        for name, value in (
            ("every_episodes", eval_every),
            ("n_episodes", n_eval_episodes),
            ("stop_at_success", stop_at_success),
            ("stop_consecutive", stop_consecutive),
        ):
            check_setting(EvalSettings, name, value)
        check_stop_at_success(stop_at_success, n_eval_episodes)
        self.stop_at_success = stop_at_success
        self.stop_consecutive = stop_consecutive
        self.stopped = False
        #: True from the stopping evaluation until the step at which this callback ends ``learn()``.
        self.stop_pending = False
        self.eval_env = eval_env
        self.eval_every = eval_every
        self.n_eval_episodes = n_eval_episodes
        self.results_path = Path(results_path) if results_path is not None else None
        self.episodes_done = episodes_done
        self._next_eval = (episodes_done // eval_every + 1) * eval_every
        self.results: list[dict[str, Any]] = read_results(self.results_path) if self.results_path is not None else []
        # Wall time continues across a resume: it counts from the original start.
        self._start_time = time.time() - (self.results[-1]["wall_time_s"] if self.results else 0.0)

    def _on_training_start(self) -> None:
        self.stop_pending = False  # a stop at the very end of the previous learn() does not carry over

    def _on_step(self) -> bool:
        if self.stop_pending:
            self.stop_pending = False
            return False  # the step after the stopping evaluation: its episode is stored and trained on by now
        self.episodes_done += int(np.sum(self.locals["dones"]))
        if self.episodes_done >= self._next_eval and self.n_eval_episodes > 0:
            self._next_eval = (self.episodes_done // self.eval_every + 1) * self.eval_every
            self.evaluate()
            if self.success_reached():
                self.stopped = self.stop_pending = True
                if self.verbose:
                    print(
                        f"stopping at episode {self.episodes_done}: {self.stop_consecutive} evaluation(s) in a row "
                        f"reached success rate {self.stop_at_success}"
                    )
        return True

    def success_reached(self) -> bool:
        """Whether the newest ``stop_consecutive`` evaluations all reached ``stop_at_success`` (never without one)."""
        if self.stop_at_success is None or len(self.results) < self.stop_consecutive:
            return False
        return all(row["success_rate"] >= self.stop_at_success for row in self.results[-self.stop_consecutive :])

    def evaluate(self) -> dict[str, Any]:
        """Run one evaluation now, log it under ``eval/`` and append it to the results files.

        :return: The result row.
        """
        train_env = self.model.get_vec_normalize_env()
        if train_env is not None and isinstance(self.eval_env, VecNormalize):
            sync_envs_normalization(train_env, self.eval_env)
        success_rate, mean_return = evaluate_final_success(self.model, self.eval_env, self.n_eval_episodes)
        row = {
            "episode": self.episodes_done,
            "timesteps": float(self.num_timesteps),
            "success_rate": success_rate,
            "mean_return": mean_return,
            "wall_time_s": time.time() - self._start_time,
        }
        self.results.append(row)
        self.logger.record("eval/success_rate", success_rate)
        self.logger.record("eval/mean_reward", mean_return)
        self.logger.record("eval/train_episodes", self.episodes_done)
        # CPU seconds of this process so far (a benchmark's CPU per episode; a pipelined round's worker logs its own).
        self.logger.record("eval/process_cpu_seconds", time.process_time())
        self._record_action_saturation()
        self.logger.dump(self.num_timesteps)
        if self.verbose:
            print(f"episode {self.episodes_done}: success rate {success_rate:.3f}, mean return {mean_return:.2f}")
        self._write()
        return row

    def _record_action_saturation(self) -> None:
        """Log how many of the executed actions of the newest ``eval_every`` episodes sit at the action bounds (a
        saturated DDPG actor, see :func:`sb3_cai.replay_diagnostics.action_saturation`); HER buffers, Box actions only."""
        buffer = getattr(self.model, "replay_buffer", None)
        if not isinstance(buffer, HerReplayBuffer) or not isinstance(self.model.action_space, spaces.Box):
            return
        if not np.any(buffer.ep_length > 0):
            return
        saturation = action_saturation(buffer, newest_episodes=self.eval_every)
        self.logger.record("rollout/action_bound_share", saturation.bound_share)
        self.logger.record("rollout/mean_abs_action", saturation.mean_abs_action)

    def _write(self) -> None:
        if self.results_path is None:
            return
        self.results_path.parent.mkdir(parents=True, exist_ok=True)
        _write_rows(self.results_path, self.results[-1:], append=True)
        self.results_path.with_suffix(".json").write_text(json.dumps(self.results, indent=1))
