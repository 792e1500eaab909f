"""
Sampling cost of prioritized experience replay for HER (``PrioritizedHerReplayBuffer``) against SB3's uniform
``HerReplayBuffer`` and the CAI buffer (rank prioritization with scores set), on full, Fetch-sized buffers.

    python benchmarks/bench_per_sampling.py [--episodes 10000] [--episode-length 50] [--batch-size 256]
        [--repeats 300] [--rounds 3] [--json out.json] [--smoke]

Each buffer holds ``--episodes`` episodes of ``--episode-length`` steps with FetchPickAndPlace's observation sizes
(25-dim observation, 3-dim goals, 4-dim actions) and sparse rewards; the PER buffer's priorities are set from random
TD errors first (as after training) and the CAI buffer's scores with a trivial score function. Printed (and written
with ``--json``): the median time, over alternating rounds, of ``sample(batch_size)`` of each, of PER's
``update_priorities`` for one batch, and of a PER gradient step's buffer work (sample + update). ``--smoke`` runs a
tiny version in seconds.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from bench_buffer_sampling import OBS_DIM, FetchLikeGoalEnv, fill, median_time
from stable_baselines3 import HerReplayBuffer
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_cai import CAIHerReplayBuffer, PrioritizedHerReplayBuffer


def run(episodes: int, episode_length: int, batch_size: int, repeats: int, rounds: int = 3) -> dict[str, Any]:
    """Build and fill the three buffers, time them; the figures in seconds by name (each the median of ``rounds``
    alternating rounds' medians of ``repeats`` calls)."""
    size = episodes * episode_length
    space, act = FetchLikeGoalEnv.observation_space, FetchLikeGoalEnv.action_space
    venv = DummyVecEnv([FetchLikeGoalEnv])
    upstream = HerReplayBuffer(size, space, act, venv)
    cai = CAIHerReplayBuffer(size, space, act, venv, prioritization="rank")
    per = PrioritizedHerReplayBuffer(size, space, act, venv)
    start = time.perf_counter()
    for buffer in (upstream, cai, per):
        fill(buffer, episodes, episode_length)  # the same seed: the same episodes in each
    fill_s = time.perf_counter() - start
    weights = np.random.default_rng(1).normal(size=OBS_DIM)
    cai.rescore(lambda obs: np.abs(obs @ weights))
    rng = np.random.default_rng(2)
    per.update_priorities(np.arange(size), rng.exponential(size=size))  # as after training: all priorities distinct
    np.random.seed(0)
    batch = per.sample(batch_size)
    errors = rng.exponential(size=batch_size)

    def per_step() -> None:
        data = per.sample(batch_size)
        per.update_priorities(data.cells, errors)

    calls: dict[str, Callable[[], object]] = {
        "HerReplayBuffer (uniform)": lambda: upstream.sample(batch_size),
        "CAIHerReplayBuffer (rank, cached CDF)": lambda: cai.sample(batch_size),
        "PrioritizedHerReplayBuffer sample": lambda: per.sample(batch_size),
        "PrioritizedHerReplayBuffer update_priorities": lambda: per.update_priorities(batch.cells, errors),
        "PrioritizedHerReplayBuffer sample + update": per_step,
    }
    # Alternating rounds, so that a change of the machine's speed during the run hits every call alike.
    rounds_s: dict[str, list[float]] = {name: [] for name in calls}
    for _ in range(rounds):
        for name, call in calls.items():
            rounds_s[name].append(median_time(call, repeats, warmup=1))
    return {
        "episodes": episodes,
        "episode_length": episode_length,
        "transitions": size,
        "batch_size": batch_size,
        "repeats": repeats,
        "rounds": rounds,
        "fill_seconds_all_three": fill_s,
        "median_seconds": {name: float(np.median(values)) for name, values in rounds_s.items()},
        "rounds_seconds": rounds_s,
    }


def main(argv: list[str] | None = None) -> None:
    """Command line, see the module docstring.

    :param argv: Arguments (default: ``sys.argv[1:]``).
    """
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=10_000)
    parser.add_argument("--episode-length", type=int, default=50)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=300)
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds of every measurement")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures to this file")
    parser.add_argument("--smoke", action="store_true", help="a tiny run (100 episodes, 20 repeats) that checks it works")
    args = parser.parse_args(argv)
    if args.smoke:
        args.episodes, args.repeats, args.rounds = 100, 20, 1
    result = run(args.episodes, args.episode_length, args.batch_size, args.repeats, args.rounds)
    print(
        f"sample(batch_size={result['batch_size']}) on {result['episodes']} episodes ({result['transitions']} "
        f"transitions), median of {result['rounds']} alternating rounds of {result['repeats']} calls (filling the "
        f"three buffers took "
        f"{result['fill_seconds_all_three']:.1f} s):"
    )
    upstream = result["median_seconds"]["HerReplayBuffer (uniform)"]
    for name, seconds in result["median_seconds"].items():
        print(f"  {name:<48s} {seconds * 1e3:8.3f} ms  ({seconds / upstream:5.2f}x uniform)")
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
        print(f"written to {args.json}")


if __name__ == "__main__":
    main()
