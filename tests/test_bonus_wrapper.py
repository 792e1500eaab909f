"""Tests of CAIBonusWrapper and of the scores the buffer hands to compute_reward."""

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from helpers import FloatBits
from stable_baselines3 import SAC
from stable_baselines3.common.envs import BitFlippingEnv
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv, VecNormalize

from sb3_cai import CAIBonusWrapper, CAIHerReplayBuffer

N_BITS = 4
LAMBDA, MAX_SCORE, REWARD_MAX = 0.2, 2.0, 0.0


def bitflip() -> BitFlippingEnv:
    return BitFlippingEnv(n_bits=N_BITS, continuous=True, max_steps=5)


def score_of(obs: np.ndarray) -> np.ndarray:
    """A known score of the raw observation, spanning below 0 .. above max_score so that both clips matter."""
    bits = np.asarray(obs, dtype=np.float64)
    return bits @ np.array([1.5, 0.9, 0.4, 0.2]) - 0.3


def expected_reward(next_ag: np.ndarray, goal: np.ndarray, obs: np.ndarray) -> np.ndarray:
    """Independent recomputation: inner compute_reward + λ·clip(score, 0, max) then min with reward_max."""
    extrinsic = bitflip().compute_reward(next_ag, goal, None).astype(np.float64)
    return np.minimum(REWARD_MAX, extrinsic + LAMBDA * np.clip(score_of(obs), 0.0, MAX_SCORE)).astype(np.float32)


def extrinsic_of(batch: Any) -> np.ndarray:
    """The inner env's reward of each sample of a batch (no bonus)."""
    next_ag = batch.next_observations["achieved_goal"].numpy()
    return bitflip().compute_reward(next_ag, batch.observations["desired_goal"].numpy(), None)


# ---------------------------------------------------------------------------------------------- the wrapper alone


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"bonus_scale": -0.1}, "bonus_scale must be >= 0"),
        ({"bonus_scale": float("nan")}, "bonus_scale must be finite"),
        ({"max_score": 0.0}, "max_score must be > 0"),
        ({"max_score": float("inf")}, "max_score must be finite"),
        ({"reward_max": float("inf")}, "reward_max must be finite"),
        ({"extrinsic_scale": float("nan")}, "extrinsic_scale must be finite"),
        ({"bonus_scale": "0.2"}, "bonus_scale must be a real number"),
    ],
)
def test_bad_arguments(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        CAIBonusWrapper(bitflip(), **kwargs)


def test_needs_a_goal_env() -> None:
    with pytest.raises(ValueError, match="compute_reward"):
        CAIBonusWrapper(gym.make("CartPole-v1"))


@pytest.mark.parametrize("info", [None, {}, {"other": 1}])
def test_identical_to_inner_without_scores(info: Any) -> None:
    rng = np.random.default_rng(0)
    achieved = rng.integers(0, 2, size=(64, N_BITS))
    desired = np.ones((64, N_BITS))
    wrapped = CAIBonusWrapper(bitflip(), bonus_scale=0.5, extrinsic_scale=0.0, reward_max=-3.0)
    inner = bitflip()
    batched_info = None if info is None else [dict(info) for _ in range(64)]
    got = wrapped.compute_reward(achieved, desired, batched_info)
    want = inner.compute_reward(achieved, desired, batched_info)
    assert got.dtype == want.dtype
    np.testing.assert_array_equal(got, want)
    assert wrapped.compute_reward(achieved[0], desired[0], info) == inner.compute_reward(achieved[0], desired[0], info)


def test_bonus_formula_batched_and_single() -> None:
    rng = np.random.default_rng(1)
    achieved = rng.integers(0, 2, size=(200, N_BITS))
    desired = np.ones((200, N_BITS))
    scores = rng.uniform(-1.0, 4.0, size=200)
    infos = np.array([{"cai_score": float(s)} for s in scores])  # an array of dicts, as copy_info_dict gives
    env = CAIBonusWrapper(bitflip())
    extrinsic = bitflip().compute_reward(achieved, desired, None)
    got = env.compute_reward(achieved, desired, infos)
    want = np.minimum(0.0, extrinsic + 0.2 * np.clip(scores, 0.0, 2.0)).astype(np.float32)
    assert got.dtype == np.float32 and got.shape == (200,)
    np.testing.assert_allclose(got, want, rtol=1e-6)
    assert (got <= 0.0).all()
    assert ((got > -1.0) & (got < 0.0)).any()  # the bonus is visible
    # A single transition with one info dict: the inner env's shape (BitFlippingEnv returns shape (1,)).
    single = env.compute_reward(achieved[0], desired[0], {"cai_score": 1.0})
    assert np.shape(single) == np.shape(bitflip().compute_reward(achieved[0], desired[0], None))
    assert float(np.asarray(single).item()) == pytest.approx(min(0.0, float(extrinsic[0]) + 0.2))
    # Missing or NaN scores in a batch give no bonus for that sample.
    partial = env.compute_reward(achieved[:3], desired[:3], [{"cai_score": 5.0}, {}, {"cai_score": float("nan")}])
    np.testing.assert_allclose(partial, np.minimum(0.0, extrinsic[:3] + np.array([0.4, 0.0, 0.0])))


def test_extrinsic_scale_and_reward_max() -> None:
    achieved = np.array([[1, 1, 1, 1], [0, 1, 1, 1]])
    desired = np.ones((2, N_BITS))
    infos = [{"cai_score": 1.0}, {"cai_score": 3.0}]
    bonus_only = CAIBonusWrapper(bitflip(), bonus_scale=0.5, extrinsic_scale=0.0, reward_max=1.0)
    np.testing.assert_allclose(bonus_only.compute_reward(achieved, desired, infos), [0.5, 1.0])
    capped = CAIBonusWrapper(bitflip(), bonus_scale=0.5, extrinsic_scale=2.0, reward_max=-0.5)
    np.testing.assert_allclose(capped.compute_reward(achieved, desired, infos), [-0.5, -1.0])


def test_step_returns_the_extrinsic_reward() -> None:
    inner, wrapped = bitflip(), Monitor(CAIBonusWrapper(bitflip()))
    inner.reset(seed=3)
    wrapped.reset(seed=3)
    rng = np.random.default_rng(3)
    returns = []
    for _ in range(40):
        action = rng.uniform(-1, 1, size=N_BITS).astype(np.float32)
        _, r_inner, term_inner, trunc_inner, _ = inner.step(action)
        _, r_wrapped, term, trunc, info = wrapped.step(action)
        assert r_wrapped == r_inner and term == term_inner and trunc == trunc_inner
        if term or trunc:
            returns.append(info["episode"]["r"])
            inner.reset(seed=4)
            wrapped.reset(seed=4)
    assert returns and all(float(r).is_integer() for r in returns)  # Monitor logs extrinsic (-1/0) returns


@pytest.mark.parametrize("order", ["monitor_outside", "monitor_inside", "make_vec_env"])
def test_env_method_reaches_the_bonus_in_any_wrapper_order(order: str) -> None:
    from stable_baselines3.common.env_util import make_vec_env

    if order == "monitor_outside":
        venv: VecEnv = DummyVecEnv([lambda: Monitor(CAIBonusWrapper(bitflip()))])
    elif order == "monitor_inside":
        venv = DummyVecEnv([lambda: CAIBonusWrapper(Monitor(bitflip()))])
    else:
        venv = make_vec_env(bitflip, n_envs=2, wrapper_class=CAIBonusWrapper)
    venv = VecNormalize(venv, norm_obs=False, norm_reward=False)  # forwards has_attr/get_attr/env_method
    assert venv.has_attr("cai_bonus_enabled") and venv.get_attr("cai_bonus_enabled", indices=[0]) == [True]
    achieved, desired = np.zeros((2, N_BITS)), np.ones((2, N_BITS))
    rewards = venv.env_method("compute_reward", achieved, desired, [{"cai_score": 1.0}, {}], indices=[0])[0]
    np.testing.assert_allclose(rewards, [-0.8, -1.0])
    plain = DummyVecEnv([lambda: Monitor(bitflip())])
    assert not plain.has_attr("cai_bonus_enabled")


# ---------------------------------------------------------------------------------------------- through the buffer


def collect(env: VecEnv, steps: int, **buffer_kwargs: Any) -> CAIHerReplayBuffer:
    """Fill a CAIHerReplayBuffer with random-policy data through SB3's own rollout loop (no training)."""
    model = SAC(
        "MultiInputPolicy",
        env,
        buffer_size=4_000,
        learning_starts=10_000,
        replay_buffer_class=CAIHerReplayBuffer,
        replay_buffer_kwargs=buffer_kwargs,
        policy_kwargs=dict(net_arch=[8]),
        seed=0,
    )
    model.learn(steps)
    buffer = model.replay_buffer
    assert isinstance(buffer, CAIHerReplayBuffer)
    return buffer


def make_env(kind: str, n_envs: int) -> VecEnv:
    def make() -> gym.Env:
        env: gym.Env = bitflip()
        if kind == "vecnormalize":
            env = FloatBits(env)
        return CAIBonusWrapper(Monitor(env), bonus_scale=LAMBDA, max_score=MAX_SCORE, reward_max=REWARD_MAX)

    fns = [make for _ in range(n_envs)]
    if kind == "subproc":
        return SubprocVecEnv(fns, start_method="fork")
    venv: VecEnv = DummyVecEnv(fns)
    if kind == "vecnormalize":
        venv = VecNormalize(venv, norm_obs=True, norm_reward=False)
    return venv


@pytest.mark.parametrize(
    "kind, n_envs, prioritization, copy_info_dict",
    [
        ("dummy", 1, "rank", False),
        ("dummy", 2, "rank", False),
        ("dummy", 2, "uniform", False),
        ("dummy", 1, "proportional", True),
        ("vecnormalize", 2, "rank", False),
        ("subproc", 2, "rank", False),
    ],
)
def test_both_halves_of_a_batch_carry_the_bonus(kind: str, n_envs: int, prioritization: str, copy_info_dict: bool) -> None:
    env = make_env(kind, n_envs)
    try:
        buffer = collect(env, 300, prioritization=prioritization, copy_info_dict=copy_info_dict)
        # Before any score: rewards are the inner env's, exactly as upstream.
        batch = buffer.sample(512)
        np.testing.assert_array_equal(
            batch.rewards.numpy()[:, 0],
            bitflip().compute_reward(
                batch.next_observations["achieved_goal"].numpy(), batch.observations["desired_goal"].numpy(), None
            ),
        )
        buffer.set_score_fn(score_of)
        buffer.rescore()
        batch_size = 1000
        batch = buffer.sample(batch_size)  # env=None: raw observations, to recompute the scores independently
        obs = batch.observations["observation"].numpy()
        next_ag = batch.next_observations["achieved_goal"].numpy()
        goal = batch.observations["desired_goal"].numpy()
        got = batch.rewards.numpy()[:, 0]
        want = expected_reward(next_ag, goal, obs)
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)
        assert (got <= REWARD_MAX).all()
        # The check has teeth: in each half (real first, then relabeled) the bonus changes many rewards.
        extrinsic = bitflip().compute_reward(next_ag, goal, None)
        n_real = batch_size - int(buffer.her_ratio * batch_size)
        for half in (slice(0, n_real), slice(n_real, batch_size)):
            assert np.mean(np.abs(got[half] - extrinsic[half]) > 1e-3) > 0.3
        if copy_info_dict:
            assert all("cai_score" not in info for info in buffer.infos.ravel())  # stored infos untouched
        if kind == "vecnormalize":
            # norm_reward=False: the normalizing env changes the observations, not the shaped rewards.
            np.random.seed(5)
            raw = buffer.sample(256)
            np.random.seed(5)
            normalized = buffer.sample(256, env=env)  # type: ignore[arg-type]
            np.testing.assert_array_equal(raw.rewards.numpy(), normalized.rewards.numpy())
            assert not np.array_equal(raw.observations["observation"].numpy(), normalized.observations["observation"].numpy())
    finally:
        env.close()


def test_norm_reward_scales_the_shaped_reward() -> None:
    venv = DummyVecEnv([lambda: CAIBonusWrapper(FloatBits(bitflip())) for _ in range(2)])
    env = VecNormalize(venv, norm_obs=False, norm_reward=True)
    buffer = collect(env, 300)
    buffer.rescore(score_of)
    np.random.seed(7)
    raw = buffer.sample(400)
    np.random.seed(7)
    normalized = buffer.sample(400, env=env)
    np.testing.assert_allclose(normalized.rewards.numpy(), env.normalize_reward(raw.rewards.numpy()), rtol=1e-6)
    assert (normalized.rewards.numpy() <= 0.0).all()  # VecNormalize divides by a std (no shift): the cap holds


def test_no_bonus_wrapper_means_no_scores_in_rewards() -> None:
    env = DummyVecEnv([bitflip])
    buffer = collect(env, 200, score_fn=score_of)
    assert buffer.has_scores and not buffer._env_wants_scores()
    batch = buffer.sample(500)
    np.testing.assert_array_equal(
        batch.rewards.numpy()[:, 0],
        bitflip().compute_reward(
            batch.next_observations["achieved_goal"].numpy(), batch.observations["desired_goal"].numpy(), None
        ),
    )


def test_learn_with_bonus_logs_extrinsic_returns() -> None:
    env = make_env("dummy", 1)
    model = SAC(
        "MultiInputPolicy",
        env,
        buffer_size=2_000,
        learning_starts=20,
        batch_size=32,
        replay_buffer_class=CAIHerReplayBuffer,
        policy_kwargs=dict(net_arch=[8]),
        seed=0,
    )
    model.replay_buffer.set_score_fn(score_of)  # type: ignore[union-attr]
    model.learn(150)
    returns = [info["r"] for info in model.ep_info_buffer]
    assert returns and all(float(r).is_integer() and -5 <= r <= 0 for r in returns)
