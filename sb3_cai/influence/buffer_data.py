"""Read model-training data out of an SB3 ``HerReplayBuffer``, duck-typed on its arrays.

The functions only use the attributes ``observations`` and ``next_observations`` (dicts of arrays of shape
``(buffer_size, n_envs, ...)`` with keys ``"observation"`` and ``"achieved_goal"``), ``actions``, ``ep_start`` and
``ep_length`` (``(buffer_size, n_envs)`` integers), ``pos`` and ``buffer_size``, so they also work on subclasses
(the CAI buffer) and on look-alikes in tests, without importing SB3.

Validity follows ``HerReplayBuffer``: a transition is valid when its episode is finished and not partly overwritten,
i.e. ``ep_length > 0`` (the buffer sets the length of an episode to 0 as soon as it starts overwriting it, and only
writes the length when the episode ends). Episodes may wrap around the end of the storage; the episode table comes
from :mod:`sb3_cai.episodes`.
"""

from typing import Any

import numpy as np

from sb3_cai.episodes import episode_cells, her_episode_arrays, scan_episodes


def valid_transition_indices(buffer: Any) -> tuple[np.ndarray, np.ndarray]:
    """
    Storage indices of every transition that belongs to a finished, intact episode.

    :param buffer: A ``HerReplayBuffer`` (or anything with its arrays).
    :return: ``(rows, envs)``, two int64 arrays of equal length, sorted by ``rows * n_envs + envs``.
    """
    _, ep_length = her_episode_arrays(buffer)
    rows, envs = np.nonzero(ep_length > 0)
    return rows.astype(np.int64), envs.astype(np.int64)


def finished_episodes(buffer: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """
    The finished, intact episodes of the buffer, newest first.

    Recency is the row of an episode's last transition counted backwards from the write position ``pos`` (modulo the
    storage size, so it is correct after wrap-around); all envs write the same row at the same time, so episodes of
    different envs compare directly. Episodes that end on the same row are ordered by env index.

    :param buffer: A ``HerReplayBuffer`` (or anything with its arrays).
    :return: ``(start_rows, envs, lengths, age)``: the row of each episode's first transition, its env, its number of
        transitions, and how many rows ago it ended (0 = the last written row), sorted by ``(age, env)``.
    """
    table = scan_episodes(buffer)
    buffer_size = np.asarray(buffer.ep_length).shape[0]
    end_rows = (table.start_rows + table.lengths - 1) % buffer_size
    age = (int(buffer.pos) - 1 - end_rows) % buffer_size
    order = np.lexsort((table.env_indices, age))
    return table.start_rows[order], table.env_indices[order], table.lengths[order], age[order].astype(np.int64)


def newest_episode_transition_indices(buffer: Any, n_episodes: int) -> tuple[np.ndarray, np.ndarray]:
    """
    Storage indices of all transitions of the ``n_episodes`` most recently finished episodes, counted across envs.

    Used to put extra training weight on fresh data, which the current policy produced and the model has seen least.

    :param buffer: A ``HerReplayBuffer`` (or anything with its arrays).
    :param n_episodes: Number of episodes; if fewer are stored, all of them are used.
    :return: ``(rows, envs)``, two int64 arrays, episode after episode (newest first), in time order inside each.
    """
    if not isinstance(n_episodes, (int, np.integer)) or n_episodes < 1:
        raise ValueError(f"n_episodes must be a positive integer, got {n_episodes!r}")
    start_rows, envs, lengths, _ = finished_episodes(buffer)
    return episode_cells(
        start_rows[:n_episodes], envs[:n_episodes], lengths[:n_episodes], np.asarray(buffer.ep_length).shape[0]
    )


def gather_transitions(buffer: Any, rows: np.ndarray, envs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    The model-training triples of the given transitions.

    :param buffer: A ``HerReplayBuffer`` (or anything with its arrays).
    :param rows: Storage rows, shape (B,).
    :param envs: Env indices, shape (B,).
    :return: ``(obs, actions, delta_goal)`` with ``obs = observations["observation"]``, the stored actions and
        ``delta_goal = next_observations["achieved_goal"] − observations["achieved_goal"]`` (unscaled), each (B, ·).
    """
    rows, envs = np.asarray(rows), np.asarray(envs)
    if rows.shape != envs.shape or rows.ndim != 1:
        raise ValueError(f"rows and envs must be 1-D arrays of the same length, got shapes {rows.shape} and {envs.shape}")
    observations, next_observations = buffer.observations, buffer.next_observations
    if not isinstance(observations, dict) or not isinstance(next_observations, dict):
        raise TypeError("buffer must store dict observations (a HerReplayBuffer over a goal-conditioned env)")
    for key in ("observation", "achieved_goal"):
        if key not in observations or key not in next_observations:
            raise ValueError(f"buffer observations have no {key!r} key (keys: {sorted(observations)})")
    obs = observations["observation"][rows, envs]
    actions = buffer.actions[rows, envs]
    # Subtract in floating point: integer goals (e.g. uint8 bits) would wrap around.
    goal = observations["achieved_goal"][rows, envs]
    float_dtype = np.result_type(goal.dtype, np.float32)
    delta_goal = next_observations["achieved_goal"][rows, envs].astype(float_dtype) - goal.astype(float_dtype)
    n = len(rows)
    return obs.reshape(n, -1), actions.reshape(n, -1), delta_goal.reshape(n, -1)
