"""
Prioritized experience replay (PER, Schaul et al., ICLR 2016) for SB3's Hindsight Experience Replay, the CAI paper's
``HER + PER`` baseline (supplementary Table S5: α 0.6, β linearly from 0.4 to 1.0).

Two halves meet at a small seam (``docs/buffer.md``, "Prioritized experience replay (PER)"):

- the buffer, :class:`PrioritizedHerReplayBuffer`: a ``HerReplayBuffer`` whose ``sample()`` draws storage cells
  ``(row, env)`` from a sum tree in proportion to their priorities and hands them to upstream's
  ``_get_real_samples`` / ``_get_virtual_samples`` (so HER relabeling is untouched); the batch it returns,
  :class:`PrioritizedReplayBufferSamples`, carries each sample's importance-sampling weight and the cell it came from;
- the algorithm, :class:`PrioritizedReplayMixin`: it overrides the ``critic_loss(current_qs, target, data)`` hook of
  the TD3/DDPG loop (:class:`sb3_cai.ddpg.HookedTD3`) and of the one copied SAC loop (:class:`PrioritizedSAC`):
  weighted squared TD errors, and ``|δ|`` handed back with :meth:`PrioritizedHerReplayBuffer.update_priorities`.

Why the batch carries the cells rather than the buffer remembering its last sample: the priorities of a batch are
then written to exactly the cells it was drawn from whatever else sampled the buffer in between (a diagnostics
callback, a second call of ``sample()``), and a batch from any other buffer (no ``weights``) simply trains unweighted.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.type_aliases import TensorDict
from stable_baselines3.common.utils import polyak_update
from stable_baselines3.common.vec_env import VecEnv, VecNormalize
from stable_baselines3.her.goal_selection_strategy import GoalSelectionStrategy
from stable_baselines3.her.her_replay_buffer import HerReplayBuffer

from sb3_cai.config import ReplaySettings, check_setting
from sb3_cai.ddpg import HookedTD3, RegularizedDDPG, mse_critic_loss

# ------------------------------------------------------------------------------------------------ segment trees


class SegmentTree:
    """
    A complete binary tree over ``capacity`` leaves in one numpy array (root at index 1, leaves from ``size``), each
    inner node the ``op`` (sum or min) of its two children. Updates and lookups take arrays of leaves: the parents of
    all changed leaves are recomputed level by level from their children (never accumulated), O(k log n) for k
    leaves, and sums carry no drift.

    :param capacity: Number of leaves (>= 1)
    :param op: ``"sum"`` or ``"min"``
    """

    def __init__(self, capacity: int, op: str = "sum"):
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        if op not in ("sum", "min"):
            raise ValueError(f"op must be 'sum' or 'min', got {op!r}")
        self.capacity = int(capacity)
        self.op = op
        self.size = 1 << max(int(capacity - 1).bit_length(), 0)  # leaves in the complete tree: a power of two
        self.neutral = 0.0 if op == "sum" else np.inf
        self.tree = np.full(2 * self.size, self.neutral, dtype=np.float64)

    @property
    def root(self) -> float:
        """Sum (or min) of all leaves."""
        return float(self.tree[1])

    @property
    def leaves(self) -> np.ndarray:
        """Read-only view of the ``capacity`` leaf values."""
        view = self.tree[self.size : self.size + self.capacity].view()
        view.flags.writeable = False
        return view

    def update(self, indices: np.ndarray, values: np.ndarray | float) -> None:
        """
        Set leaves ``indices`` to ``values`` (with repeated indices, the last value wins) and refresh their ancestors.

        :param indices: Leaf indices in [0, capacity)
        :param values: New values, one per index (broadcast from a scalar)
        """
        indices = np.asarray(indices, dtype=np.int64).ravel()
        if indices.size == 0:
            return
        values = np.broadcast_to(np.asarray(values, dtype=np.float64), indices.shape)
        # The last occurrence of each index wins, as in a loop of single assignments.
        last = indices.size - 1 - np.unique(indices[::-1], return_index=True)[1]
        nodes = indices[last] + self.size
        self.tree[nodes] = values[last]
        combine = np.add if self.op == "sum" else np.minimum
        # All changed leaves are on one level, so are their ancestors; a repeated ancestor gets the same value twice.
        nodes >>= 1
        while nodes[0] >= 1:
            self.tree[nodes] = combine(self.tree[2 * nodes], self.tree[2 * nodes + 1])
            nodes >>= 1

    def find_prefix(self, mass: np.ndarray) -> np.ndarray:
        """
        (Sum tree.) For each ``mass`` in [0, root), the leaf ``i`` with ``sum(leaves[:i]) <= mass < sum(leaves[:i+1])``,
        all descents in one vectorised pass per level. A subtree of zero sum is never entered, so round-off cannot
        return a leaf of priority 0.

        :param mass: Values in [0, root)
        :return: int64 leaf indices
        """
        if self.op != "sum":
            raise TypeError("find_prefix needs a sum tree")
        mass = np.array(mass, dtype=np.float64, copy=True).ravel()
        nodes = np.ones(mass.shape, dtype=np.int64)
        while nodes[0] < self.size:  # all nodes are on the same level
            left = 2 * nodes
            left_sum = self.tree[left]
            go_left = (mass < left_sum) | (self.tree[left + 1] <= 0.0)
            mass = np.where(go_left, mass, mass - left_sum)
            nodes = np.where(go_left, left, left + 1)
        return np.minimum(nodes - self.size, self.capacity - 1)


# ------------------------------------------------------------------------------------------------ the buffer


class PrioritizedReplayBufferSamples(NamedTuple):
    """
    A batch of :class:`PrioritizedHerReplayBuffer`: the fields of SB3's ``DictReplayBufferSamples`` (same names and
    order, so SB3's ``train()`` loops read it unchanged), plus:

    :param weights: Importance-sampling weight of each sample, shape (B, 1), in (0, 1]
    :param cells: Flat storage cell ``row * n_envs + env`` each sample came from, shape (B,), int64, in batch order
        (a relabeled sample's cell is that of the stored transition it relabels)
    """

    observations: TensorDict
    actions: th.Tensor
    next_observations: TensorDict
    dones: th.Tensor
    rewards: th.Tensor
    discounts: th.Tensor | None
    weights: th.Tensor
    cells: np.ndarray


def beta_schedule(finished_episodes: int, beta: float, beta_episodes: int) -> float:
    """
    The IS exponent after ``finished_episodes`` episodes: linear from ``beta`` to 1 over ``beta_episodes``, then 1.

    :param finished_episodes: Episodes finished so far (all envs)
    :param beta: Initial exponent
    :param beta_episodes: Episodes to reach 1
    """
    return beta + (1.0 - beta) * min(1.0, finished_episodes / beta_episodes)


class PrioritizedHerReplayBuffer(HerReplayBuffer):
    """
    ``HerReplayBuffer`` with proportional prioritized replay over its transitions (Schaul et al., 2016).

    Each storage cell ``(row, env)`` has a priority ``p``; ``sample()`` draws cells i.i.d. with probability
    ``P = p / Σp`` from a sum tree (O(log n) per draw, one vectorised descent per batch), then a relabeled or real
    sample of each exactly as upstream does. New transitions get the running maximum priority; the algorithm writes
    ``p = (|δ| + eps)^alpha`` back for the cells of a batch (:meth:`update_priorities`), a relabeled sample's TD error
    going to the stored transition it came from. A cell of an unfinished or overwritten episode (``ep_length == 0``)
    is held at priority 0 in the tree, so it is never drawn; its priority is kept aside and enters the tree when its
    episode finishes. Importance-sampling weights ``w = (N·P)^-beta / max w`` (N = sampleable transitions, the max
    over all of them, as in Schaul et al.) are ``(p / p_min)^-beta``; beta grows linearly from ``beta`` to 1 over
    ``beta_episodes`` finished episodes. Trees, priorities and the episode count are pickled with the buffer
    (``save_replay_buffer`` / ``load_replay_buffer``, the run checkpoints).

    :param buffer_size: Max number of transitions (over all envs), as for ``HerReplayBuffer``
    :param observation_space: Observation space (a goal-conditioned ``spaces.Dict``)
    :param action_space: Action space
    :param env: The training VecEnv, used for ``compute_reward``
    :param device: PyTorch device
    :param n_envs: Number of parallel environments
    :param optimize_memory_usage: Not supported by ``HerReplayBuffer``
    :param handle_timeout_termination: Treat time-limit truncation as non-terminal
    :param n_sampled_goal: Virtual transitions per real one
    :param goal_selection_strategy: ``"future"``, ``"final"`` or ``"episode"``
    :param copy_info_dict: Store infos and pass them to ``compute_reward``
    :param alpha: Priority exponent (Table S5: 0.6)
    :param beta: Initial IS exponent (Table S5: 0.4)
    :param beta_episodes: Finished episodes over which beta reaches 1 (Table S5: 20,000)
    :param eps: Added to ``|δ|`` so that no transition's priority becomes 0
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Dict,
        action_space: spaces.Space,
        env: VecEnv | None,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        n_sampled_goal: int = 4,
        goal_selection_strategy: GoalSelectionStrategy | str = "future",
        copy_info_dict: bool = False,
        alpha: float = ReplaySettings.per_alpha,
        beta: float = ReplaySettings.per_beta,
        beta_episodes: int = ReplaySettings.per_beta_episodes,
        eps: float = ReplaySettings.per_eps,
    ):
        for name, value in (("per_alpha", alpha), ("per_beta", beta), ("per_beta_episodes", beta_episodes), ("per_eps", eps)):
            check_setting(ReplaySettings, name, value)
        super().__init__(
            buffer_size,
            observation_space,
            action_space,
            env,  # type: ignore[arg-type]
            device=device,
            n_envs=n_envs,
            optimize_memory_usage=optimize_memory_usage,
            handle_timeout_termination=handle_timeout_termination,
            n_sampled_goal=n_sampled_goal,
            goal_selection_strategy=goal_selection_strategy,
            copy_info_dict=copy_info_dict,
        )
        self.alpha, self.beta0, self.beta_episodes, self.eps = float(alpha), float(beta), int(beta_episodes), float(eps)
        n_cells = self.buffer_size * self.n_envs
        self._sum_tree = SegmentTree(n_cells, "sum")
        self._min_tree = SegmentTree(n_cells, "min")  # +inf where a cell is not sampleable
        #: The priority of every cell, also of cells not sampleable yet (their episode is under way).
        self.priorities = np.zeros((self.buffer_size, self.n_envs), dtype=np.float64)
        self.max_priority = 1.0
        self.n_finished_episodes = 0
        self._n_valid = 0

    # ------------------------------------------------------------------ public read access

    @property
    def beta(self) -> float:
        """The current IS exponent (:func:`beta_schedule` of the finished episodes)."""
        return beta_schedule(self.n_finished_episodes, self.beta0, self.beta_episodes)

    @property
    def n_sampleable(self) -> int:
        """Transitions that can be drawn (those of finished, intact episodes)."""
        return self._n_valid

    def sampling_probabilities(self) -> np.ndarray:
        """``P`` of every cell, shape (buffer_size, n_envs): 0 where not sampleable."""
        leaves = np.asarray(self._sum_tree.leaves).reshape(self.buffer_size, self.n_envs)
        total = self._sum_tree.root
        return leaves / total if total > 0 else np.zeros_like(leaves)

    # ------------------------------------------------------------------ the trees

    def _cells(self, rows: np.ndarray, env_indices: np.ndarray | int) -> np.ndarray:
        return np.asarray(rows, dtype=np.int64) * self.n_envs + np.asarray(env_indices, dtype=np.int64)

    def _set_sampleable(self, cells: np.ndarray, priorities: np.ndarray | None) -> None:
        """Put ``cells`` in the trees at ``priorities`` (``None``: take them out, priority 0 / +inf)."""
        was = np.asarray(self._sum_tree.leaves)[cells] > 0
        if priorities is None:
            self._sum_tree.update(cells, 0.0)
            self._min_tree.update(cells, np.inf)
            self._n_valid -= int(np.unique(cells[was]).size)
        else:
            self._n_valid += int(np.unique(cells[~was]).size)
            self._sum_tree.update(cells, priorities)
            self._min_tree.update(cells, priorities)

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
        # Upstream add() zeroes the length of every old episode with a cell in this row (from the row on, which is
        # all of it: a row is reached at an episode's first cell first); their cells leave the trees with it.
        row = self.pos
        for env_idx in np.flatnonzero(self.ep_length[row] > 0):
            end = int(self.ep_start[row, env_idx] + self.ep_length[row, env_idx])
            self._set_sampleable(self._cells(np.arange(row, end) % self.buffer_size, int(env_idx)), None)
        self.priorities[row] = self.max_priority  # sampleable once its episode finishes
        super().add(obs, next_obs, action, reward, done, infos)

    def _compute_episode_length(self, env_idx: int) -> None:
        """Upstream bookkeeping of a finished (or truncated) episode; its cells enter the trees and beta advances."""
        start = int(self._current_ep_start[env_idx])
        super()._compute_episode_length(env_idx)
        length = int(self.ep_length[start, env_idx])
        rows = np.arange(start, start + length) % self.buffer_size
        self._set_sampleable(self._cells(rows, env_idx), self.priorities[rows, env_idx])
        self.n_finished_episodes += 1

    # ------------------------------------------------------------------ sampling and priorities

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> PrioritizedReplayBufferSamples:  # type: ignore[override]
        """
        Draw ``batch_size`` cells by priority, split like upstream into the first ``int(her_ratio * batch_size)``
        relabeled samples and the remaining real ones (the batch is real samples first, as upstream's).

        :param batch_size: Number of transitions
        :param env: VecNormalize to normalize observations and rewards with (as upstream)
        :return: The samples with their IS weights and cells
        """
        total = self._sum_tree.root
        if not total > 0:
            raise RuntimeError(
                "PrioritizedHerReplayBuffer: unable to sample before the end of the first episode; choose "
                "learning_starts greater than the episode length"
            )
        cells = self._sum_tree.find_prefix(np.random.random(batch_size) * total)
        batch_indices, env_indices = np.divmod(cells, self.n_envs)
        nb_virtual = int(self.her_ratio * batch_size)
        real = self._get_real_samples(batch_indices[nb_virtual:], env_indices[nb_virtual:], env)
        virtual = self._get_virtual_samples(batch_indices[:nb_virtual], env_indices[:nb_virtual], env)
        cells = np.concatenate((cells[nb_virtual:], cells[:nb_virtual]))  # the batch's order: real, then virtual
        weights = self.importance_weights(cells)
        return PrioritizedReplayBufferSamples(
            observations={key: th.cat((real.observations[key], virtual.observations[key])) for key in virtual.observations},
            actions=th.cat((real.actions, virtual.actions)),
            next_observations={
                key: th.cat((real.next_observations[key], virtual.next_observations[key])) for key in virtual.next_observations
            },
            dones=th.cat((real.dones, virtual.dones)),
            rewards=th.cat((real.rewards, virtual.rewards)),
            discounts=None,
            weights=self.to_torch(weights.astype(np.float32).reshape(-1, 1)),
            cells=cells,
        )

    def importance_weights(self, cells: np.ndarray) -> np.ndarray:
        """
        ``w = (N·P)^-beta / max w`` of sampleable cells, computed as ``(p / p_min)^-beta`` (the max weight is that of
        the least likely sampleable transition).

        :param cells: Flat cells, sampleable
        :return: float64 weights in (0, 1]
        """
        p = np.asarray(self._sum_tree.leaves)[cells]
        return (p / self._min_tree.root) ** (-self.beta)

    def update_priorities(self, cells: np.ndarray, td_errors: np.ndarray) -> None:
        """
        Set the priorities of the given cells to ``(|td_error| + eps)^alpha`` and raise the running maximum.
        Cells that stopped being sampleable since they were drawn keep out of the trees (their new priority is
        dropped with them when they are overwritten).

        :param cells: Flat cells of a batch (``PrioritizedReplayBufferSamples.cells``); repeats: the last one wins
        :param td_errors: One TD error per cell
        """
        cells = np.asarray(cells, dtype=np.int64).ravel()
        errors = np.asarray(td_errors, dtype=np.float64).ravel()
        if cells.shape != errors.shape:
            raise ValueError(f"need one TD error per cell: {cells.shape[0]} cells, {errors.shape[0]} errors")
        if not np.isfinite(errors).all():
            raise ValueError("update_priorities got a non-finite TD error (NaN or inf): the critic diverged")
        priorities = (np.abs(errors) + self.eps) ** self.alpha
        self.priorities.reshape(-1)[cells] = priorities
        valid = np.asarray(self._sum_tree.leaves)[cells] > 0
        self._set_sampleable(cells[valid], priorities[valid])
        if priorities.size:
            self.max_priority = max(self.max_priority, float(priorities.max()))


# ------------------------------------------------------------------------------------------------ the algorithms


class PrioritizedReplayMixin:
    """
    The algorithm's half of PER: a ``critic_loss(current_qs, target, data)`` hook that, for a batch with IS weights,
    returns ``Σ_critics mean(w · (Q − target)²)`` and hands ``|δ|`` (the mean over the critics of
    ``|Q − target|``) to the buffer's ``update_priorities``. Any other batch trains with the plain loss. Mix it in
    before a class whose update loop calls the hook (:class:`sb3_cai.ddpg.HookedTD3` and its subclasses,
    :class:`PrioritizedSAC`).
    """

    replay_buffer: Any

    def critic_loss(self, current_qs: tuple[th.Tensor, ...], target: th.Tensor, data: Any) -> th.Tensor:
        """
        :param current_qs: Each critic's Q(s, a), shape (B, 1)
        :param target: The TD target, shape (B, 1), without gradient
        :param data: The batch
        :return: The critic loss
        """
        weights = getattr(data, "weights", None)
        if weights is None:
            return mse_critic_loss(current_qs, target)
        errors = [q - target for q in current_qs]
        loss = sum((weights * error.pow(2)).mean() for error in errors)
        assert isinstance(loss, th.Tensor)
        td = th.stack([error.detach().abs() for error in errors]).mean(dim=0)
        self.replay_buffer.update_priorities(data.cells, td.reshape(-1).cpu().numpy())
        return loss


class PrioritizedDDPG(PrioritizedReplayMixin, RegularizedDDPG):
    """DDPG (with the paper's optional regularisers of :class:`~sb3_cai.ddpg.RegularizedDDPG`) trained with PER;
    use it with :class:`PrioritizedHerReplayBuffer`. With another buffer it trains exactly like its base."""


class PrioritizedTD3(PrioritizedReplayMixin, HookedTD3):
    """SB3's TD3 trained with PER (the TD3 loop of :class:`~sb3_cai.ddpg.HookedTD3`); use it with
    :class:`PrioritizedHerReplayBuffer`. With another buffer it trains exactly like SB3's TD3."""


class PrioritizedSAC(PrioritizedReplayMixin, SAC):
    """
    SB3's SAC trained with PER; use it with :class:`PrioritizedHerReplayBuffer`.

    SB3's ``SAC.train`` computes its critic loss inline, so :meth:`train` is a copy of it (SB3 2.9) whose only change
    is ``0.5 · critic_loss(...)`` (the hook) in place of ``0.5 · Σ mse``; this is the one copied loop of sb3-cai.
    With a buffer without IS weights it trains exactly like SB3's SAC (tested bit for bit).
    """

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        """SB3's SAC update loop with the :meth:`critic_loss` hook."""
        self.policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers += [self.ent_coef_optimizer]
        self._update_learning_rate(optimizers)
        ent_coef_losses, ent_coefs = [], []
        actor_losses, critic_losses = [], []
        for gradient_step in range(gradient_steps):
            data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)
            discounts = data.discounts if data.discounts is not None else self.gamma
            if self.use_sde:
                self.actor.reset_noise()
            actions_pi, log_prob = self.actor.action_log_prob(data.observations)
            log_prob = log_prob.reshape(-1, 1)
            ent_coef_loss = None
            if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
                ent_coef = th.exp(self.log_ent_coef.detach())
                assert isinstance(self.target_entropy, float)
                ent_coef_loss = -(self.log_ent_coef * (log_prob + self.target_entropy).detach()).mean()
                ent_coef_losses.append(ent_coef_loss.item())
            else:
                ent_coef = self.ent_coef_tensor
            ent_coefs.append(ent_coef.item())
            if ent_coef_loss is not None and self.ent_coef_optimizer is not None:
                self.ent_coef_optimizer.zero_grad()
                ent_coef_loss.backward()
                self.ent_coef_optimizer.step()
            with th.no_grad():
                next_actions, next_log_prob = self.actor.action_log_prob(data.next_observations)
                next_q = th.cat(self.critic_target(data.next_observations, next_actions), dim=1)
                next_q, _ = th.min(next_q, dim=1, keepdim=True)
                next_q = next_q - ent_coef * next_log_prob.reshape(-1, 1)
                target = data.rewards + (1 - data.dones) * discounts * next_q
            current = self.critic(data.observations, data.actions)
            critic_loss = 0.5 * self.critic_loss(current, target, data)
            critic_losses.append(critic_loss.item())
            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()
            q_values_pi = th.cat(self.critic(data.observations, actions_pi), dim=1)
            min_qf_pi, _ = th.min(q_values_pi, dim=1, keepdim=True)
            actor_loss = (ent_coef * log_prob - min_qf_pi).mean()
            actor_losses.append(actor_loss.item())
            self.actor.optimizer.zero_grad()
            actor_loss.backward()
            self.actor.optimizer.step()
            if gradient_step % self.target_update_interval == 0:
                polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
                polyak_update(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/ent_coef", np.mean(ent_coefs))
        self.logger.record("train/actor_loss", np.mean(actor_losses))
        self.logger.record("train/critic_loss", np.mean(critic_losses))
        if len(ent_coef_losses) > 0:
            self.logger.record("train/ent_coef_loss", np.mean(ent_coef_losses))


#: The PER algorithm of each ``algo`` name (TQC has none).
PER_ALGORITHMS: dict[str, type] = {"ddpg": PrioritizedDDPG, "td3": PrioritizedTD3, "sac": PrioritizedSAC}

__all__ = [
    "PER_ALGORITHMS",
    "PrioritizedDDPG",
    "PrioritizedHerReplayBuffer",
    "PrioritizedReplayBufferSamples",
    "PrioritizedReplayMixin",
    "PrioritizedSAC",
    "PrioritizedTD3",
    "SegmentTree",
    "beta_schedule",
]
