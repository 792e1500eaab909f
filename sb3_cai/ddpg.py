"""DDPG with the two regularisers of the paper's agent that SB3's DDPG lacks: an action L2 penalty and a Q-target clip.

The CAI paper's DDPG + HER (supplementary Table S3, the reference implementation's ``DDPGAgent``) adds
``action_l2_penalty · mean(π(s)²)`` to the actor loss and clamps the TD target ``r + γ Q'(s', π'(s'))`` to
``[−1/(1−γ), 0]`` (``[−50, 0]`` at γ = 0.98: the range of returns of a sparse −1/0 reward). Everything else — one
critic, no target-policy smoothing, Polyak averaging after every gradient step — is SB3's DDPG, and with both options
off :class:`RegularizedDDPG` trains exactly like :class:`stable_baselines3.DDPG` (tested bit for bit).

Both terms are overrides of hooks of :class:`HookedTD3`, SB3's TD3/DDPG update loop (copied once, here) with the TD
target, the critic loss and the actor loss as methods; prioritized replay (:mod:`sb3_cai.per`) overrides the critic
loss hook the same way.
"""

import math
from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import DDPG, TD3
from stable_baselines3.common.utils import polyak_update
from torch.nn import functional as F


def sparse_return_bounds(gamma: float) -> tuple[float, float]:
    """
    The range ``[−1/(1−γ), 0]`` of discounted returns of a reward in ``{−1, 0}``, the paper's Q-target clip.

    :param gamma: Discount factor in (0, 1).
    :return: ``(low, high)``.
    """
    if not 0.0 < gamma < 1.0:
        raise ValueError(f"gamma must be in (0, 1) for a finite return range, got {gamma!r}")
    return -1.0 / (1.0 - gamma), 0.0


def mse_critic_loss(current_qs: tuple[th.Tensor, ...], target: th.Tensor) -> th.Tensor:
    """
    ``Σ_critics mean((Q − target)²)``: SB3's critic loss of TD3/DDPG (and, halved, of SAC).

    :param current_qs: Each critic's Q(s, a), shape (B, 1).
    :param target: The TD target, shape (B, 1).
    """
    loss = sum(F.mse_loss(q, target) for q in current_qs)
    assert isinstance(loss, th.Tensor)
    return loss


class HookedTD3(TD3):
    """
    SB3's TD3 whose update loop calls three hooks in place of its inline terms: :meth:`td_target`, :meth:`critic_loss`
    and :meth:`actor_loss`. With the defaults it trains exactly like SB3's TD3 (and, under :class:`RegularizedDDPG`
    with its options off, like SB3's DDPG): same operations, same random draws. The loop is SB3's TD3 ``train()``
    (2.9), copied once here; :class:`RegularizedDDPG` and the PER algorithms (:mod:`sb3_cai.per`) override hooks only.

    :param args: Positional arguments of :class:`stable_baselines3.TD3`.
    :param kwargs: Keyword arguments of :class:`stable_baselines3.TD3`.
    """

    def td_target(self, rewards: th.Tensor, dones: th.Tensor, discounts: th.Tensor | float, next_q: th.Tensor) -> th.Tensor:
        """
        ``r + (1 − done) · γ · Q'(s', π'(s'))``.

        :param rewards: Rewards, shape (B, 1).
        :param dones: Termination flags (timeouts already excluded by the buffer), shape (B, 1).
        :param discounts: γ, or per-sample discounts of n-step replay.
        :param next_q: Target critic's values of the next states and the target actor's actions, shape (B, 1).
        """
        return rewards + (1 - dones) * discounts * next_q

    def critic_loss(self, current_qs: tuple[th.Tensor, ...], target: th.Tensor, data: Any) -> th.Tensor:
        """
        The critic loss of a batch: :func:`mse_critic_loss` (SB3's); :class:`sb3_cai.per.PrioritizedReplayMixin`
        weights it and hands the TD errors to the buffer.

        :param current_qs: Each critic's Q(s, a), shape (B, 1).
        :param target: The TD target (:meth:`td_target`), shape (B, 1), without gradient.
        :param data: The sampled batch (a PER batch carries ``weights`` and ``cells``).
        """
        return mse_critic_loss(current_qs, target)

    def actor_loss(self, observations: Any) -> tuple[th.Tensor, th.Tensor]:
        """
        ``−mean Q(s, π(s))``.

        :param observations: A batch of (normalised) observations.
        :return: ``(loss, penalty)``, the penalty a term of the loss logged alone (0 here).
        """
        return -self.critic.q1_forward(observations, self.actor(observations)).mean(), th.zeros(())

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        """SB3's TD3/DDPG update loop with :meth:`td_target`, :meth:`critic_loss` and :meth:`actor_loss`."""
        self.policy.set_training_mode(True)
        self._update_learning_rate([self.actor.optimizer, self.critic.optimizer])
        actor_losses: list[float] = []
        critic_losses: list[float] = []
        penalties: list[float] = []
        for _ in range(gradient_steps):
            self._n_updates += 1
            data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            discounts = data.discounts if data.discounts is not None else self.gamma
            with th.no_grad():
                # DDPG sets target_policy_noise to 0; kept general like SB3's loop (same random draws).
                noise = data.actions.clone().data.normal_(0, self.target_policy_noise)
                noise = noise.clamp(-self.target_noise_clip, self.target_noise_clip)
                next_actions = (self.actor_target(data.next_observations) + noise).clamp(-1, 1)
                next_q = th.cat(self.critic_target(data.next_observations, next_actions), dim=1)
                next_q, _ = th.min(next_q, dim=1, keepdim=True)
                target = self.td_target(data.rewards, data.dones, discounts, next_q)
            current = self.critic(data.observations, data.actions)
            critic_loss = self.critic_loss(current, target, data)
            critic_losses.append(critic_loss.item())
            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()

            if self._n_updates % self.policy_delay == 0:
                actor_loss, penalty = self.actor_loss(data.observations)
                actor_losses.append(actor_loss.item())
                penalties.append(float(penalty.detach()))
                self.actor.optimizer.zero_grad()
                actor_loss.backward()
                self.actor.optimizer.step()
                polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
                polyak_update(self.actor.parameters(), self.actor_target.parameters(), self.tau)
                polyak_update(self.critic_batch_norm_stats, self.critic_batch_norm_stats_target, 1.0)
                polyak_update(self.actor_batch_norm_stats, self.actor_batch_norm_stats_target, 1.0)

        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        if actor_losses:
            self.logger.record("train/actor_loss", np.mean(actor_losses))
            if isinstance(self, RegularizedDDPG):  # the term exists only there
                self.logger.record("train/action_l2_penalty", np.mean(penalties))
        self.logger.record("train/critic_loss", np.mean(critic_losses))


class RegularizedDDPG(HookedTD3, DDPG):
    """
    SB3 DDPG with an optional action L2 penalty in the actor loss and an optional clip of the critic's TD target.

    Saved models load with :class:`RegularizedDDPG`; the two settings are saved with them.

    :param args: Positional arguments of :class:`stable_baselines3.DDPG` (policy, env, ...).
    :param action_l2_penalty: Weight ``λ ≥ 0`` of ``λ · mean(π(s)²)`` added to the actor loss, on the policy's
        actions in SB3's ``[−1, 1]`` scale (the paper: 1.0). 0 disables it.
    :param q_target_clip: ``(low, high)`` to clamp the TD target to, or ``None`` (no clip). The paper clips to
        :func:`sparse_return_bounds` of its γ.
    :param kwargs: Keyword arguments of :class:`stable_baselines3.DDPG`.
    """

    def __init__(
        self,
        *args: Any,
        action_l2_penalty: float = 0.0,
        q_target_clip: tuple[float, float] | None = None,
        **kwargs: Any,
    ) -> None:
        if isinstance(action_l2_penalty, bool) or not isinstance(action_l2_penalty, (int, float)):
            raise TypeError(f"action_l2_penalty must be a number, got {action_l2_penalty!r}")
        if not math.isfinite(action_l2_penalty) or action_l2_penalty < 0:
            raise ValueError(f"action_l2_penalty must be finite and >= 0, got {action_l2_penalty!r}")
        if q_target_clip is not None:
            if len(q_target_clip) != 2 or not all(math.isfinite(float(v)) for v in q_target_clip):
                raise ValueError(f"q_target_clip must be None or two finite numbers (low, high), got {q_target_clip!r}")
            if not float(q_target_clip[0]) < float(q_target_clip[1]):
                raise ValueError(f"q_target_clip needs low < high, got {q_target_clip!r}")
            q_target_clip = (float(q_target_clip[0]), float(q_target_clip[1]))
        self.action_l2_penalty = float(action_l2_penalty)
        self.q_target_clip = q_target_clip
        super().__init__(*args, **kwargs)

    def _setup_model(self) -> None:
        super()._setup_model()
        if self.q_target_clip is not None:  # a loaded model has it back from JSON as a list
            low, high = self.q_target_clip
            self.q_target_clip = (float(low), float(high))

    def td_target(self, rewards: th.Tensor, dones: th.Tensor, discounts: th.Tensor | float, next_q: th.Tensor) -> th.Tensor:
        """
        ``r + (1 − done) · γ · Q'(s', π'(s'))``, clamped to :attr:`q_target_clip` when one is set.

        :param rewards: Rewards, shape (B, 1).
        :param dones: Termination flags (timeouts already excluded by the buffer), shape (B, 1).
        :param discounts: γ, or per-sample discounts of n-step replay.
        :param next_q: Target critic's values of the next states and the target actor's actions, shape (B, 1).
        """
        target = rewards + (1 - dones) * discounts * next_q
        if self.q_target_clip is not None:
            target = target.clamp(*self.q_target_clip)
        return target

    def actor_loss(self, observations: Any) -> tuple[th.Tensor, th.Tensor]:
        """
        ``−mean Q(s, π(s)) + λ · mean(π(s)²)``.

        :param observations: A batch of (normalised) observations.
        :return: ``(loss, penalty)``, the penalty term alone for logging (0 when disabled).
        """
        actions = self.actor(observations)
        loss = -self.critic.q1_forward(observations, actions).mean()
        penalty = self.action_l2_penalty * actions.pow(2).mean() if self.action_l2_penalty > 0 else th.zeros(())
        return loss + penalty, penalty
