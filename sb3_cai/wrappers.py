"""
The CAI exploration bonus as a goal-env wrapper whose ``compute_reward`` reads scores from the infos.

See ``docs/bonus.md``. Why ``compute_reward`` and not ``step()``: with HER, ~80 % of the sampled rewards are
recomputed by the replay buffer through ``env.env_method("compute_reward", next_achieved_goal, goal, infos)``,
which never sees a reward returned by ``step()``. :class:`sb3_cai.CAIHerReplayBuffer` therefore puts each
sample's current CAI score into those infos (``{"cai_score": score}``), for relabeled and real samples alike.
"""

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from sb3_cai.buffers import SCORE_INFO_KEY
from sb3_cai.config import CAISettings, check_setting


def _check_finite(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a real number, got {value!r}")
    if not np.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return float(value)


class CAIBonusWrapper(gym.Wrapper):
    """
    Add the CAI exploration bonus to a goal env's ``compute_reward`` (Seitzer et al., NeurIPS 2021, Sec. 3)::

        reward' = min(reward_max, extrinsic_scale * r + bonus_scale * clip(cai_score, 0, max_score))

    where ``r`` is the wrapped env's ``compute_reward`` and ``cai_score`` comes from the info dict(s) passed to
    ``compute_reward`` (a list/array of dicts when batched, as HER calls it). Infos without ``"cai_score"`` count as
    a score of 0; when *no* info carries a score (an evaluation call, ``step()``, a plain ``HerReplayBuffer``), the
    wrapped env's reward is returned unchanged. ``step()`` is untouched: it returns the extrinsic reward, so
    Monitor and ``rollout/ep_rew_mean`` log extrinsic returns, and the replay buffer stores extrinsic rewards.

    The wrapper exposes ``cai_bonus_enabled = True``, which :class:`sb3_cai.CAIHerReplayBuffer` looks up through
    the VecEnv to decide to pass scores (and to recompute the rewards of real samples). Place it anywhere in the
    wrapper stack as long as no wrapper *above* it defines ``compute_reward`` itself: SB3's ``env_method`` resolves
    the method on the outermost wrapper that defines it (``get_wrapper_attr``). Monitor, TimeLimit and the
    wrappers of ``gym.make`` define none, so ``Monitor(CAIBonusWrapper(gym.make(...)))`` and
    ``make_vec_env(..., wrapper_class=CAIBonusWrapper)`` both work.

    :param env: A goal env with a vectorized ``compute_reward(achieved_goal, desired_goal, info)``
        (Fetch, ``BitFlippingEnv``, 1D-Slide)
    :param bonus_scale: λ >= 0, weight of the clipped score (paper: 0.2)
    :param max_score: Upper clip of the score, > 0 (paper: 2)
    :param reward_max: Upper bound of the shaped reward (paper: 0, so that sparse -1/0 rewards keep the critic's
        range (-1/(1-γ), 0))
    :param extrinsic_scale: Weight of the extrinsic reward; 0.0 gives a bonus-only (intrinsic) reward
    """

    #: Read by CAIHerReplayBuffer (through VecEnv.get_attr) to hand scores to compute_reward.
    cai_bonus_enabled: bool = True

    def __init__(
        self,
        env: gym.Env,
        bonus_scale: float = CAISettings.bonus_scale,
        max_score: float = CAISettings.max_score,
        reward_max: float = CAISettings.reward_max,
        extrinsic_scale: float = CAISettings.extrinsic_scale,
    ):
        super().__init__(env)
        self.bonus_scale = _check_finite("bonus_scale", bonus_scale)
        self.max_score = _check_finite("max_score", max_score)
        for name, value in (("bonus_scale", self.bonus_scale), ("max_score", self.max_score)):
            check_setting(CAISettings, name, value)
        self.reward_max = _check_finite("reward_max", reward_max)
        self.extrinsic_scale = _check_finite("extrinsic_scale", extrinsic_scale)
        if self.bonus_scale < 0:
            raise ValueError(f"bonus_scale must be >= 0, got {bonus_scale!r}")
        if self.max_score <= 0:
            raise ValueError(f"max_score must be > 0, got {max_score!r}")
        try:
            inner = env.get_wrapper_attr("compute_reward")
        except AttributeError:
            inner = None
        if not callable(inner):
            raise ValueError(
                f"CAIBonusWrapper needs a goal env with a compute_reward(achieved_goal, desired_goal, info) method; "
                f"{env!r} has none"
            )

    def compute_reward(self, achieved_goal: Any, desired_goal: Any, info: Any) -> Any:
        """
        The wrapped env's reward, plus the bonus when the info dict(s) carry ``"cai_score"``.

        :param achieved_goal: Achieved goal(s), batched along the first axis or single
        :param desired_goal: Desired goal(s), same layout
        :param info: A dict, a sequence/array of dicts (one per sample), or None
        :return: Reward(s) with the wrapped env's dtype where it is a float type
        """
        reward = self.env.get_wrapper_attr("compute_reward")(achieved_goal, desired_goal, info)
        scores = self._scores_from_info(info)
        if scores is None:
            return reward
        reward_arr = np.asarray(reward)
        bonus = self.bonus_scale * np.clip(scores, 0.0, self.max_score)
        shaped = np.minimum(self.reward_max, self.extrinsic_scale * reward_arr.astype(np.float64) + bonus)
        dtype = reward_arr.dtype if np.issubdtype(reward_arr.dtype, np.floating) else np.dtype(np.float64)
        shaped = np.asarray(shaped, dtype=dtype)
        return shaped[()] if shaped.ndim == 0 else shaped

    @staticmethod
    def _scores_from_info(info: Any) -> np.ndarray | float | None:
        """Scores from one info dict or a batch of them; None when no info carries a score."""
        if info is None:
            return None
        if isinstance(info, dict):
            if SCORE_INFO_KEY not in info:
                return None
            score = float(info[SCORE_INFO_KEY])
            return 0.0 if np.isnan(score) else score
        if isinstance(info, (Sequence, np.ndarray)) and not isinstance(info, (str, bytes)):
            found = False
            values = np.zeros(len(info), dtype=np.float64)
            for i, item in enumerate(info):
                if isinstance(item, dict) and SCORE_INFO_KEY in item:
                    values[i] = float(item[SCORE_INFO_KEY])
                    found = True
            if not found:
                return None
            return np.nan_to_num(values, nan=0.0)
        return None
