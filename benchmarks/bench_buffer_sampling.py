"""
Micro-benchmark of CAIHerReplayBuffer.sample() against SB3's HerReplayBuffer on a full, Fetch-sized buffer.

    python benchmarks/bench_buffer_sampling.py [--episodes 10000] [--episode-length 50] [--batch-size 256]

Prints median sample() times side by side: upstream HerReplayBuffer, CAI "uniform", CAI "rank" and
"proportional" with the cached CDF (the steady state: priorities only change when an episode finishes or the
buffer is rescored), "rank" with the priorities rebuilt before every call (the worst case: what happens on the first
sample after an episode finished or a rescore), the time of one priority rebuild, of the one-off full
storage scan done after unpickling, and of one full rescore with a trivial numpy score function.
"""

import argparse
import time
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3 import HerReplayBuffer
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_cai import CAIHerReplayBuffer

OBS_DIM, GOAL_DIM, ACT_DIM = 25, 3, 4  # FetchPickAndPlace sizes


class FetchLikeGoalEnv(gym.Env):
    """Only the spaces and a vectorized compute_reward (sparse -1/0, 5 cm threshold, as Fetch)."""

    observation_space = spaces.Dict(
        {
            "observation": spaces.Box(-np.inf, np.inf, shape=(OBS_DIM,), dtype=np.float64),
            "achieved_goal": spaces.Box(-np.inf, np.inf, shape=(GOAL_DIM,), dtype=np.float64),
            "desired_goal": spaces.Box(-np.inf, np.inf, shape=(GOAL_DIM,), dtype=np.float64),
        }
    )
    action_space = spaces.Box(-1, 1, shape=(ACT_DIM,), dtype=np.float32)

    def compute_reward(self, achieved_goal: np.ndarray, desired_goal: np.ndarray, _info: Any) -> np.ndarray:
        return -(np.linalg.norm(achieved_goal - desired_goal, axis=-1) > 0.05).astype(np.float32)


def fill(buffer: HerReplayBuffer, n_episodes: int, length: int, seed: int = 0) -> None:
    """Add ``n_episodes`` random episodes to ``buffer``, step by step (its own bookkeeping runs); one seed, one data."""
    rng = np.random.default_rng(seed)
    goal = np.zeros((1, GOAL_DIM))
    action = np.zeros((1, ACT_DIM), dtype=np.float32)
    for _ in range(n_episodes):
        obs_traj = rng.normal(size=(length + 1, 1, OBS_DIM))
        ag_traj = rng.normal(scale=0.1, size=(length + 1, 1, GOAL_DIM))
        for t in range(length):
            obs = {"observation": obs_traj[t], "achieved_goal": ag_traj[t], "desired_goal": goal}
            next_obs = {"observation": obs_traj[t + 1], "achieved_goal": ag_traj[t + 1], "desired_goal": goal}
            done = np.array([t == length - 1])
            buffer.add(obs, next_obs, action, np.array([-1.0]), done, [{}])


def median_time(fn: Callable[[], Any], repeats: int, warmup: int = 0) -> float:
    """Median wall-clock seconds of ``repeats`` calls of ``fn``, after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=10_000)
    parser.add_argument("--episode-length", type=int, default=50)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=200)
    args = parser.parse_args()

    size = args.episodes * args.episode_length
    space, act = FetchLikeGoalEnv.observation_space, FetchLikeGoalEnv.action_space
    venv = DummyVecEnv([FetchLikeGoalEnv])
    upstream = HerReplayBuffer(size, space, act, venv)
    cai = CAIHerReplayBuffer(size, space, act, venv, prioritization="rank")
    start = time.perf_counter()
    for buffer in (upstream, cai):
        fill(buffer, args.episodes, args.episode_length)
    print(f"filled 2 buffers of {args.episodes} episodes x {args.episode_length} steps in {time.perf_counter() - start:.1f} s")

    weights = np.random.default_rng(1).normal(size=OBS_DIM)

    def score_fn(obs: np.ndarray) -> np.ndarray:
        return np.abs(obs @ weights)

    rescore_s = median_time(lambda: cai.rescore(score_fn), 3)

    def rebuild() -> None:
        cai._book.invalidate()
        cai.episode_priorities()

    rebuild_s = median_time(rebuild, 20)

    def full_scan() -> None:
        cai._book.invalidate(rescan=True)
        cai.episode_priorities()

    full_scan_s = median_time(full_scan, 5)

    def sample_rebuilt() -> None:
        cai._book.invalidate()
        cai.sample(args.batch_size)

    rows: list[tuple[str, float]] = [
        ("HerReplayBuffer (upstream)", median_time(lambda: upstream.sample(args.batch_size), args.repeats))
    ]
    for mode in ("uniform", "rank", "proportional"):
        cai.prioritization = mode
        cai._book.invalidate()
        cai.sample(args.batch_size)  # warm the cache
        rows.append(
            (f"CAIHerReplayBuffer {mode!r} (cached CDF)", median_time(lambda: cai.sample(args.batch_size), args.repeats))
        )
    cai.prioritization = "rank"
    rows.append(("CAIHerReplayBuffer 'rank', rebuilt every call", median_time(sample_rebuilt, max(20, args.repeats // 5))))

    print(
        f"\nsample(batch_size={args.batch_size}) on {args.episodes} episodes ({size} transitions), median of {args.repeats}:"
    )
    for name, seconds in rows:
        print(f"  {name:<48s} {seconds * 1e3:8.3f} ms")
    print(f"  {'priority rebuild alone (episode table + ranks + CDF)':<48s} {rebuild_s * 1e3:8.3f} ms")
    print(f"  {'full storage scan + rebuild (once, after loading)':<48s} {full_scan_s * 1e3:8.3f} ms")
    print(f"  {'rescore(all transitions, trivial numpy score_fn)':<48s} {rescore_s * 1e3:8.3f} ms")
    stats = cai.score_stats()
    top1, top10 = stats["top1pct_priority_mass"], stats["top10_priority_mass"]
    print(f"\nrank priorities: the top 1 % of episodes hold {top1:.1%} of the sampling mass, the top 10 hold {top10:.1%}")


if __name__ == "__main__":
    main()
