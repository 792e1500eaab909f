"""
Energy-based prioritization (EBP, Zhao & Tresp, CoRL 2018) of the HER buffer, the CAI paper's EBP baseline.

EBP samples an episode in proportion to the energy its object gained: per transition the object's potential energy
(its height above where it started) plus its kinetic energy, the first entry that energy and the rest its successive
differences, each clipped to ``[0, clip]``; the trajectory energy is their sum. Then HER's relabeling is unchanged.
It needs only the achieved goals, which on the Fetch tasks are the object's position.

It is built on the episode machinery of :class:`~sb3_cai.buffers.CAIHerReplayBuffer` (:class:`EnergyHerReplayBuffer`
is a small subclass): a transition's clipped energy is stored as its "score", an episode's score is the sum of its
transitions' (the trajectory energy), and the ``proportional`` mode with α = 1 samples episodes with probability
``∝ energy + 1e-6`` (:data:`~sb3_cai.priorities.PROPORTIONAL_EPS`) and a step uniformly inside, exactly EBP's
sampling. Bookkeeping across wrap-around, ``n_envs > 1``, pickling and the episode table come with it unchanged; only
where the scores come from differs (the stored achieved goals, when an episode finishes, instead of a score function).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.her.goal_selection_strategy import GoalSelectionStrategy

from sb3_cai.buffers import CAIHerReplayBuffer
from sb3_cai.config import ReplaySettings, check_setting
from sb3_cai.episodes import episode_cells


def transition_energies(
    positions: np.ndarray,
    delta_t: float,
    g: float = ReplaySettings.ebp_g,
    mass: float = ReplaySettings.ebp_mass,
    clip_energy: float = ReplaySettings.ebp_clip,
) -> np.ndarray:
    """
    EBP's clipped energy of each transition of one trajectory.

    With positions ``x_0 … x_T`` of the object (``T`` transitions): ``E_t = m·g·(z_t − z_0) + ½·m·|x_t − x_{t−1}|² / Δt²``
    for ``t = 1 … T`` (``z`` the third coordinate; no potential term when the positions have fewer than three), and the
    transition energies ``clip(E_1)``, ``clip(E_t − E_{t−1})`` for ``t ≥ 2``, each clipped to ``[0, clip_energy]``.

    :param positions: Object positions, shape (T + 1, d)
    :param delta_t: Time between two positions
    :param g: Gravity
    :param mass: Mass of the object
    :param clip_energy: Upper clip of each transition's energy
    :return: float64 energies, shape (T,); their sum is the trajectory energy
    """
    positions = np.asarray(positions, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[0] < 2:
        raise ValueError(f"positions must have shape (T + 1, d) with T >= 1, got {positions.shape}")
    velocity = np.diff(positions, axis=0) / delta_t
    kinetic = 0.5 * mass * np.sum(velocity**2, axis=1)
    potential = mass * g * (positions[1:, 2] - positions[0, 2]) if positions.shape[1] >= 3 else np.zeros_like(kinetic)
    energy = potential + kinetic
    transitions = np.concatenate((energy[:1], np.diff(energy)))
    return np.clip(transitions, 0.0, clip_energy)


def env_delta_t(env: VecEnv | None) -> float:
    """
    The ``dt`` of the training env's steps (MuJoCo envs: timestep × frame skip, 0.04 s on Fetch), read through
    ``VecEnv.get_attr`` (which finds it beneath wrappers).

    :param env: The training VecEnv
    """
    value = env.get_attr("dt", indices=[0])[0] if env is not None and env.has_attr("dt") else None
    if value is None:
        raise ValueError(
            "EnergyHerReplayBuffer needs the env's time step: the env has no attribute 'dt' (or it is None), so pass "
            "delta_t (replay.ebp_delta_t)"
        )
    delta_t = float(value)
    check_setting(ReplaySettings, "ebp_delta_t", delta_t)
    return delta_t


class EnergyHerReplayBuffer(CAIHerReplayBuffer):
    """
    ``HerReplayBuffer`` whose episodes are sampled in proportion to their trajectory energy (EBP, see the module
    docstring), then a step uniformly inside, then HER relabeling as upstream.

    An episode is given its energies when it finishes (and after loading, truncated episodes too); until the first
    episode finishes the buffer samples like upstream. ``transition_scores`` holds each transition's clipped energy,
    ``episode_scores()`` the trajectory energies.

    :param buffer_size: Max number of transitions (over all envs), as for ``HerReplayBuffer``
    :param observation_space: A goal-conditioned ``spaces.Dict``; ``achieved_goal`` must hold the object's position
    :param action_space: Action space
    :param env: The training VecEnv (for ``compute_reward`` and, without ``delta_t``, its ``dt``)
    :param device: PyTorch device
    :param n_envs: Number of parallel environments
    :param optimize_memory_usage: Not supported by ``HerReplayBuffer``
    :param handle_timeout_termination: Treat time-limit truncation as non-terminal
    :param n_sampled_goal: Virtual transitions per real one
    :param goal_selection_strategy: ``"future"`` (EBP's), ``"final"`` or ``"episode"``
    :param copy_info_dict: Store infos and pass them to ``compute_reward``
    :param clip_energy: Clip of each transition's energy (EBP: 0.5)
    :param delta_t: Time step of the env (``None``: the env's ``dt``)
    :param g: Gravity
    :param mass: Mass of the object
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
        clip_energy: float = ReplaySettings.ebp_clip,
        delta_t: float | None = ReplaySettings.ebp_delta_t,
        g: float = ReplaySettings.ebp_g,
        mass: float = ReplaySettings.ebp_mass,
    ):
        for name, value in (("ebp_clip", clip_energy), ("ebp_delta_t", delta_t), ("ebp_g", g), ("ebp_mass", mass)):
            check_setting(ReplaySettings, name, value)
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
            prioritization="proportional",  # episodes in proportion to their energy (α = 1)
            alpha=1.0,
        )
        self.clip_energy, self.g, self.mass = float(clip_energy), float(g), float(mass)
        self.delta_t = float(delta_t) if delta_t is not None else env_delta_t(env)

    def set_score_fn(self, score_fn: Any) -> None:
        """EBP's scores are energies from the stored goals: no score function can be attached."""
        if score_fn is not None:
            raise TypeError("EnergyHerReplayBuffer computes its scores from the achieved goals; it takes no score_fn")
        super().set_score_fn(None)

    def _score_pending_episodes(self) -> None:
        """The energies of the episodes finished by the last ``add()`` (or truncated when loading)."""
        pending, self._pending_episodes = self._pending_episodes, []
        if not pending:
            return
        starts, envs = np.array(pending, dtype=np.int64).T
        lengths = self.ep_length[starts, envs].astype(np.int64)
        keep = lengths > 0
        self.set_energies(starts[keep], envs[keep], lengths[keep])

    def set_energies(self, starts: np.ndarray, envs: np.ndarray, lengths: np.ndarray) -> None:
        """
        Compute and store the transition energies of whole stored episodes from their achieved goals.

        :param starts: First row of each episode
        :param envs: Column of each episode
        :param lengths: Transitions of each episode
        """
        if starts.shape[0] == 0:
            return
        rows, cols = episode_cells(starts, envs, lengths, self.buffer_size)
        goals = self.observations["achieved_goal"][rows, cols]
        next_goals = self.next_observations["achieved_goal"][rows, cols]
        energies = np.empty(rows.shape[0], dtype=np.float32)
        begin = 0
        for length in lengths.tolist():
            end = begin + length
            # x_0 is the first achieved goal of the episode, x_1 … x_T the achieved goals after each step.
            positions = np.concatenate((goals[begin : begin + 1], next_goals[begin:end]))
            energies[begin:end] = transition_energies(positions, self.delta_t, self.g, self.mass, self.clip_energy)
            begin = end
        self._book.set_scores(starts, envs, lengths, energies)

    def rescore(self, score_fn: Any = None, batch_size: int | None = None, newest_episodes: int | None = None) -> int:
        """Recompute the energies of every stored finished episode (e.g. after changing ``delta_t``); returns the
        number of transitions scored. The arguments of :meth:`CAIHerReplayBuffer.rescore` are not used."""
        table = self.episode_scores()
        self.set_energies(table.start_rows, table.env_indices, table.lengths)
        return int(table.lengths.sum())
