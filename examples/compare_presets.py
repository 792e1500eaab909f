"""Compare presets over seeds: train each (preset, seed) in its own process, then plot success-rate curves.

Every run is a normal ``sb3-cai train`` run (:func:`sb3_cai.training.train`) with its own run directory under
``--log-dir``; the plot reads each run's ``results.csv`` and draws the mean over seeds with the min-max spread.
Runs that already finished are reused and interrupted ones resumed, so a second call only re-plots.

    python examples/compare_presets.py --presets her cai-prio --seeds 3 --episodes 600 --out compare.png
    python examples/compare_presets.py --smoke          # seconds: tiny networks and schedule
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from sb3_cai.evaluation import read_results

#: Overrides of ``--smoke``: a run of a few seconds (5 warm-up episodes, CAI rounds of 30 minibatches).
SMOKE_OVERRIDES = [
    "agent.warmup_episodes=5",
    "agent.gradient_steps=2",
    "agent.batch_size=64",
    "agent.net_arch=[32, 32]",
    "cai.hidden_sizes=[32, 32]",
    "cai.schedule=[[0, 30, 0.0]]",
    "cai.first_round=6",
    "cai.train_every=4",
    "cai.n_actions=8",
    "eval.every_episodes=4",
    "eval.n_episodes=2",
    "checkpoint.every_episodes=4",
]


def run_one(preset: str, env_id: str, seed: int, episodes: int, overrides: list[str], log_dir: str) -> str:
    """Train (or finish, or reuse) one run; executed in a worker process.

    :param preset: The preset name.
    :param env_id: The gymnasium id.
    :param seed: The seed.
    :param episodes: Training episodes.
    :param overrides: ``section.key=value`` strings, as for ``sb3-cai train --set``.
    :param log_dir: Parent folder of the run directories.
    :return: The run directory.
    """
    import torch as th

    from sb3_cai import training
    from sb3_cai.config import parse_overrides
    from sb3_cai.presets import make_config

    th.set_num_threads(1)
    config = make_config(preset, env_id, {**parse_overrides(overrides), "seed": seed, "episodes": episodes})
    config["progress_bar"] = False
    run_dir = Path(log_dir) / f"{preset}_s{seed}"
    if (run_dir / "config.yaml").exists():
        done = read_results(run_dir)
        if done and done[-1]["episode"] >= episodes:
            return str(run_dir)  # finished before: reuse it
        return str(training.resume(run_dir, episodes=episodes, progress_bar=False, verbose=0))
    return str(training.train(config, log_dir=log_dir, run_name=run_dir.name, verbose=0))


def plot(runs: dict[str, list[Path]], out: Path, title: str) -> None:
    """Success rate over training episodes: mean over seeds, shaded min-max.

    :param runs: Preset name -> its run directories.
    :param out: The PNG to write.
    :param title: The figure title.
    """
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for preset, run_dirs in runs.items():
        curves = [read_results(run_dir) for run_dir in run_dirs]
        n = min(len(curve) for curve in curves)
        episodes = np.array([row["episode"] for row in curves[0][:n]])
        success = np.array([[row["success_rate"] for row in curve[:n]] for curve in curves])
        (line,) = ax.plot(episodes, success.mean(0), label=f"{preset} ({len(curves)} seeds)")
        ax.fill_between(episodes, success.min(0), success.max(0), color=line.get_color(), alpha=0.2)
    ax.set(xlabel="training episodes", ylabel="evaluation success rate", ylim=(-0.02, 1.02), title=title)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left")
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    """Parse arguments, train the runs in parallel, plot them."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--presets", nargs="+", default=["her", "cai-prio"])
    parser.add_argument("--env", default="OneDSlide-v0")
    parser.add_argument("--seeds", type=int, default=3, help="seeds 0 .. N-1 of each preset")
    parser.add_argument("--episodes", type=int, default=None, help="training episodes (default: the env's budget)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override, as for sb3-cai train")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="runs at once (default: CPU count)")
    parser.add_argument("--log-dir", default="runs/compare")
    parser.add_argument("--out", default="compare_presets.png")
    parser.add_argument("--smoke", action="store_true", help="a few seconds: 12 episodes, 1 seed, tiny networks")
    args = parser.parse_args(argv)
    overrides = list(args.set)
    if args.smoke:
        args.episodes, args.seeds, overrides = 12, 1, SMOKE_OVERRIDES + overrides
    if args.episodes is None:
        from sb3_cai.presets import make_config

        args.episodes = make_config(args.presets[0], args.env)["episodes"]
    log_dir = Path(args.log_dir) / args.env

    jobs: dict[tuple[str, int], Any] = {}
    # "spawn": a fresh interpreter per worker (no fork of a process that already holds torch threads).
    with ProcessPoolExecutor(max_workers=args.workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        for preset in args.presets:
            for seed in range(args.seeds):
                jobs[preset, seed] = pool.submit(run_one, preset, args.env, seed, args.episodes, overrides, str(log_dir))
        runs: dict[str, list[Path]] = {preset: [] for preset in args.presets}
        for (preset, seed), job in jobs.items():
            run_dir = Path(job.result())
            final = read_results(run_dir)[-1]
            print(f"{preset:>16} seed {seed}: success {final['success_rate']:.2f} after {final['episode']:.0f} episodes")
            runs[preset].append(run_dir)
    plot(runs, Path(args.out), f"{args.env}: {args.seeds} seeds, {args.episodes} episodes")
    print(f"saved {args.out}")


if __name__ == "__main__":
    main()
