"""sb3-cai's components on plain SB3, without the CLI: DDPG + CAI prioritization, bonus and active exploration.

On 1D-Slide (``OneDSlide-v0``), this script

1. wraps the env in ``CAIBonusWrapper`` (the exploration bonus, applied to sampled batches, relabeled ones too),
2. trains DDPG with a ``CAIHerReplayBuffer`` (episodes sampled by the rank of their CAI score) and the two callbacks:
   ``CAIModelTrainingCallback`` on a schedule sized for a short run, and ``ActiveExplorationCallback``,
3. evaluates the success rate, reads the buffer's episode scores,
4. saves model, normalization statistics, replay buffer and CAI model, loads them back and continues training.

    python examples/plain_api.py                    # about 300 episodes
    python examples/plain_api.py --smoke            # seconds
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cai_envs  # noqa: F401  (registers OneDSlide-v0)
import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import DDPG
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize, sync_envs_normalization

from sb3_cai import ActiveExplorationCallback, CAIBonusWrapper, CAIHerReplayBuffer, CAIModelTrainingCallback
from sb3_cai.evaluation import evaluate_final_success
from sb3_cai.schedule import CAITrainingSchedule

ENV_ID = "OneDSlide-v0"
HORIZON = 30  # OneDSlide-v0's time limit


def make_env(bonus: bool) -> VecNormalize:
    """A one-env VecEnv of 1D-Slide with observation normalization; the training env carries the CAI bonus.

    :param bonus: Wrap in ``CAIBonusWrapper`` (training env); evaluation envs get no bonus.
    """

    def factory() -> gym.Env:
        env = gym.make(ENV_ID)
        if bonus:
            env = CAIBonusWrapper(env, bonus_scale=0.2, max_score=2.0)  # reward' = min(0, r + 0.2·clip(CAI, 0, 2))
        return Monitor(env, info_keywords=("is_success",))

    return VecNormalize(DummyVecEnv([factory]), norm_obs=True, norm_reward=False, clip_obs=5.0, training=bonus)


def main(argv: list[str] | None = None) -> None:
    """Train, evaluate, inspect, save, load, continue."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=300)
    parser.add_argument("--out", default="plain_api_run", help="folder for the saved files")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--smoke", action="store_true", help="a few seconds: 16 episodes, tiny networks")
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    smoke = args.smoke
    episodes = 16 if smoke else args.episodes
    warmup = 5 if smoke else 50
    net = [32, 32] if smoke else [256, 256]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    env = make_env(bonus=True)
    model = DDPG(
        "MultiInputPolicy",
        env,
        replay_buffer_class=CAIHerReplayBuffer,
        replay_buffer_kwargs=dict(n_sampled_goal=4, goal_selection_strategy="future"),  # rank prioritization, α = 1
        learning_starts=warmup * HORIZON,
        train_freq=(1, "episode"),
        gradient_steps=2 if smoke else 20,
        batch_size=64 if smoke else 256,
        learning_rate=1e-3,
        gamma=0.98,
        tau=0.05,
        action_noise=NormalActionNoise(np.zeros(1), 0.2 * np.ones(1)),
        policy_kwargs=dict(net_arch=net),
        seed=args.seed,
    )

    # The paper trains the model every 100 episodes from episode 199 on; a short run needs a smaller schedule:
    # the first round after the warm-up (a long one), then a shorter round every `train_every` episodes.
    first_round = 10 if smoke else warmup
    schedule = CAITrainingSchedule.from_phases(
        [[0, 30 if smoke else 2_000, 0.0], [first_round + 1, 20 if smoke else 300, 0.0]],
        first_round=first_round,
        train_every=5 if smoke else 25,
        end=None,
        batch_size=128 if smoke else 500,
    )
    training = CAIModelTrainingCallback(
        schedule=schedule,
        # target_scale 1 on 1D-Slide: Δ object position as it is (Fetch: 50)
        model_kwargs=dict(hidden_sizes=(32, 32) if smoke else (128, 128, 128), target_scale=1.0),
        scorer_kwargs=dict(n_actions=8 if smoke else 32),
        seed=args.seed,
    )
    exploration = ActiveExplorationCallback(eps=0.3, n_candidates=8 if smoke else 32, seed=args.seed)
    model.learn(episodes * HORIZON, callback=[training, exploration])

    eval_env = make_env(bonus=False)
    sync_envs_normalization(env, eval_env)
    success, mean_return = evaluate_final_success(model, eval_env, n_episodes=5 if smoke else 50)
    print(f"after {training.n_episodes} episodes and {training.n_rounds} CAI rounds:", end=" ")
    print(f"eval success {success:.2f}, return {mean_return:.1f}")
    print(f"active actions: {exploration.active_share:.2f} of the steps after warm-up")

    # The buffer's episode table: one entry per stored episode, oldest first, with its CAI score (sum over its steps).
    buffer = model.replay_buffer
    assert isinstance(buffer, CAIHerReplayBuffer)
    table = buffer.episode_scores()
    priorities = buffer.episode_priorities()
    top = np.argsort(-table.scores)[:3]
    for i in top:
        print(f"episode {table.episode_ids[i]:4d}: score {table.scores[i]:6.2f}, sampled with p = {priorities[i]:.3f}")
    stats = buffer.score_stats()
    print(f"top 1% of episodes get {stats['top1pct_priority_mass']:.0%} of the samples (uniform: 1%)")

    # Save everything a later run needs ...
    model.save(out / "model.zip")
    model.save_replay_buffer(out / "replay_buffer.pkl")
    training.save(out / "cai_model.pt")
    env.save(str(out / "vecnormalize.pkl"))
    env.close()

    # ... and load it back: the buffer keeps its scores, the CAI model its weights and its place in the schedule.
    env = VecNormalize.load(str(out / "vecnormalize.pkl"), make_env(bonus=True).venv)
    model = DDPG.load(out / "model.zip", env=env)
    model.load_replay_buffer(out / "replay_buffer.pkl")
    training = CAIModelTrainingCallback().load(out / "cai_model.pt")
    loaded = model.replay_buffer
    assert isinstance(loaded, CAIHerReplayBuffer)
    assert np.array_equal(loaded.episode_scores().scores, table.scores)
    print(f"loaded: {loaded.n_episodes} episodes with their scores, CAI model at episode {training.n_episodes}")
    more = 5 if smoke else 25
    model.learn(
        more * HORIZON, callback=[training, ActiveExplorationCallback(eps=0.3, seed=args.seed)], reset_num_timesteps=False
    )
    print(f"continued to episode {training.n_episodes} ({training.n_rounds} CAI rounds); files in {out}/")


if __name__ == "__main__":
    main()
