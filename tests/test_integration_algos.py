"""End to end: every off-policy algorithm with all sb3-cai components, then save/load and resumed training.

Each case runs ``learn()`` with :class:`CAIHerReplayBuffer` (rank priorities), :class:`CAIBonusWrapper` on the env,
:class:`CAIModelTrainingCallback` (tiny schedule and model) and :class:`ActiveExplorationCallback` (active and random
ε), saves model zip, replay buffer, VecNormalize statistics and the CAI model, loads all into fresh objects, and
trains on. Sizes are tiny so that the whole file stays fast on one core.
"""

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from sb3_contrib import TQC
from stable_baselines3 import DDPG, SAC, TD3
from stable_baselines3.common.envs import BitFlippingEnv
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv, VecNormalize

from sb3_cai.buffers import CAIHerReplayBuffer
from sb3_cai.callbacks import ActiveExplorationCallback, CAIModelTrainingCallback
from sb3_cai.exploration import patched_attribute_names
from sb3_cai.schedule import CAITrainingSchedule
from sb3_cai.wrappers import CAIBonusWrapper

# Loading a buffer saved mid-episode truncates that episode: expected here.
pytestmark = pytest.mark.filterwarnings("ignore:The last trajectory in the replay buffer will be truncated")

N_BITS = 4
MAX_STEPS = 8
ALGOS: list[type[OffPolicyAlgorithm]] = [DDPG, TD3, SAC, TQC]


class FloatBoxObs(gym.ObservationWrapper):
    """BitFlippingEnv's MultiBinary entries as float Boxes, which VecNormalize can normalize."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        spaces = env.observation_space.spaces  # type: ignore[attr-defined]
        self.observation_space = gym.spaces.Dict({key: gym.spaces.Box(0.0, 1.0, (N_BITS,), np.float32) for key in spaces})

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        return {key: np.asarray(value, dtype=np.float32) for key, value in observation.items()}


def make_bit_env() -> gym.Env:
    return FloatBoxObs(CAIBonusWrapper(BitFlippingEnv(n_bits=N_BITS, continuous=True, max_steps=MAX_STEPS)))


def make_fetch_env() -> gym.Env:
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    return CAIBonusWrapper(gym.make("FetchPush-v4"))


def make_vec(make: Any, n_envs: int, vec_normalize: bool, subproc: bool = False) -> VecEnv:
    vec_env: VecEnv = SubprocVecEnv([make] * n_envs, start_method="fork") if subproc else DummyVecEnv([make] * n_envs)
    return VecNormalize(vec_env, norm_obs=True, norm_reward=False, clip_obs=5.0) if vec_normalize else vec_env


def make_algo(algo: type[OffPolicyAlgorithm], env: VecEnv, episode_steps: int, seed: int = 0) -> OffPolicyAlgorithm:
    n_actions = int(np.prod(env.action_space.shape))  # type: ignore[arg-type]
    kwargs: dict[str, Any] = dict(
        replay_buffer_class=CAIHerReplayBuffer,
        replay_buffer_kwargs=dict(prioritization="rank"),
        learning_starts=2 * episode_steps * env.num_envs,
        batch_size=16,
        gradient_steps=1,
        train_freq=1,
        policy_kwargs=dict(net_arch=[16]),
        buffer_size=10_000,
        seed=seed,
    )
    if algo in (DDPG, TD3):
        kwargs["action_noise"] = NormalActionNoise(np.zeros(n_actions), 0.2 * np.ones(n_actions))
    if algo is TQC:
        kwargs["policy_kwargs"] = dict(net_arch=[16], n_quantiles=5)
    return algo("MultiInputPolicy", env, **kwargs)


def make_callbacks(target_scale: float = 1.0) -> tuple[CAIModelTrainingCallback, ActiveExplorationCallback]:
    schedule = CAITrainingSchedule(phases=[(0, 10, 0.0), (4, 10, 0.25)], first_round=2, train_every=2, end=None, batch_size=32)
    training = CAIModelTrainingCallback(
        schedule=schedule,
        model_kwargs=dict(hidden_sizes=(32, 32), target_scale=target_scale),
        scorer_kwargs=dict(n_actions=4),
        seed=0,
    )
    return training, ActiveExplorationCallback(eps=0.3, random_eps=0.2, seed=0)


def run_and_resume(
    tmp_path: Path,
    algo: type[OffPolicyAlgorithm],
    make: Any,
    n_envs: int,
    vec_normalize: bool,
    episode_steps: int,
    n_episodes: int,
    subproc: bool = False,
    target_scale: float = 1.0,
) -> None:
    env = make_vec(make, n_envs, vec_normalize, subproc)
    model = make_algo(algo, env, episode_steps)
    training, active = make_callbacks(target_scale)
    model.learn(n_episodes * episode_steps * n_envs, callback=[training, active])

    buffer = model.replay_buffer
    assert isinstance(buffer, CAIHerReplayBuffer)
    assert training.n_rounds >= 1 and buffer.has_scores and buffer.score_fn is training.scorer
    assert active.n_decisions > 0 and active.n_active > 0
    assert np.isfinite(training.last_round_metrics["model_nll"])
    for name in patched_attribute_names():
        assert name not in model.__dict__

    model.save(tmp_path / "model.zip")
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    training.save(tmp_path / "cai_model.pt")
    if vec_normalize:
        assert isinstance(env, VecNormalize)
        env.save(str(tmp_path / "vecnormalize.pkl"))
    env.close()

    new_env = make_vec(make, n_envs, False, subproc)
    if vec_normalize:
        new_env = VecNormalize.load(str(tmp_path / "vecnormalize.pkl"), new_env)
    resumed = algo.load(tmp_path / "model.zip", env=new_env)
    resumed.load_replay_buffer(tmp_path / "buffer.pkl")
    resumed_training = CAIModelTrainingCallback().load(tmp_path / "cai_model.pt")
    assert resumed_training.n_episodes == training.n_episodes
    resumed_active = ActiveExplorationCallback(eps=0.3, seed=1)
    rounds_before = resumed_training.n_rounds
    resumed.learn(4 * episode_steps * n_envs, callback=[resumed_training, resumed_active], reset_num_timesteps=False)
    assert resumed_training.n_rounds > rounds_before
    assert resumed_training.n_episodes > training.n_episodes
    assert resumed.replay_buffer.score_fn is resumed_training.scorer  # type: ignore[union-attr]
    new_env.close()


@pytest.mark.parametrize("vec_normalize", [False, True])
@pytest.mark.parametrize("n_envs", [1, 2])
@pytest.mark.parametrize("algo", ALGOS, ids=lambda a: a.__name__)
def test_all_components_bit_flipping(tmp_path: Path, algo: type[OffPolicyAlgorithm], n_envs: int, vec_normalize: bool) -> None:
    run_and_resume(tmp_path, algo, make_bit_env, n_envs, vec_normalize, episode_steps=MAX_STEPS, n_episodes=7)


def test_subproc_vec_env(tmp_path: Path) -> None:
    run_and_resume(tmp_path, DDPG, make_bit_env, 2, True, episode_steps=MAX_STEPS, n_episodes=7, subproc=True)


def test_fetch_push(tmp_path: Path) -> None:
    pytest.importorskip("gymnasium_robotics")
    run_and_resume(tmp_path, DDPG, make_fetch_env, 1, True, episode_steps=50, n_episodes=4, target_scale=50.0)
