"""Forward-model training arithmetic: float32 (the paper) vs fused Adam vs bfloat16 autocast — speed and what is learned.

``CAIModelTrainer(precision=..., fused=...)`` (config keys ``cai.model_precision``, ``cai.model_fused_adam``) can train
the model with Adam's fused update and with bfloat16 matrix products under ``torch.autocast`` (float32 weights, Adam
state and loss). This script measures both sides of that choice:

* **speed** — the variants train the same model (same architecture, same initial weights) on the same minibatches,
  one after the other in interleaved repeats, in one process with ``torch.set_num_threads(--threads)``; it prints the
  median milliseconds per minibatch and the ratio to float32;
* **quality** — each variant trains a fresh model of the same architecture from model seed 0 for ``--batches``
  minibatches, and float32 once more from model seed 1 (the yardstick: how much two equally good trainings differ).
  Every 20th episode is held out. Reported: held-out NLL (evaluated in float32), ROC-AUC / AP of the CAI scores of the
  held-out steps against "the achieved goal moved by ≥ 1 mm" (in FetchPush only the robot moves the block, so this is
  a cheap influence proxy), and how differently the episode scores would prioritize (rank-α = 1 total-variation
  distance, Spearman, top-10 overlap) compared with float32 seed 0.

Data: ``--run DIR`` reads the checkpointed replay buffer (``DIR/checkpoint/replay_buffer.pkl``) and the model
architecture (``DIR/checkpoint/cai_model.pt``) of an ``sb3-cai train`` run with a CAI preset; without it (and with
``--smoke``) a synthetic set of FetchPush's sizes in which the action moves the target only where the first
observation feature is positive (the RL model, 4 × 256 Tanh, either way). Examples::

    python benchmarks/bench_model_training.py --run results/sample_efficiency_paper_ddpg/runs/FetchPush-v4_cai-prio-es_s0 \\
        --json results/performance/model_training.json
    python benchmarks/bench_model_training.py --no-quality --profile bfloat16-fused   # speed only, synthetic data
    python benchmarks/bench_model_training.py --smoke        # seconds; run by the test suite
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from common import compare_priorities
from gymnasium import spaces
from sklearn.metrics import average_precision_score, roc_auc_score

from sb3_cai.episodes import episode_cells
from sb3_cai.influence import CAIModel, CAIModelTrainer, CAIScorer, buffer_data
from sb3_cai.replay_diagnostics import moved_steps

#: (name, precision, fused Adam)
VARIANTS: list[tuple[str, str, bool]] = [
    ("float32", "float32", False),
    ("float32-fused", "float32", True),
    ("bfloat16-fused", "bfloat16", True),
]
HOLDOUT_EVERY = 20
MOVED_THRESHOLD = 1e-3


@dataclass
class Dataset:
    """Transitions with their episode index (oldest first) and the influence proxy."""

    obs: np.ndarray
    actions: np.ndarray
    delta: np.ndarray
    moved: np.ndarray
    episode_of: np.ndarray
    model_kwargs: dict[str, Any]

    @property
    def n_episodes(self) -> int:
        return int(self.episode_of.max()) + 1


def load_run(run_dir: Path) -> Dataset:
    """
    The valid transitions of a run's checkpointed ``CAIHerReplayBuffer`` and its model's constructor arguments.

    :param run_dir: Run directory of ``sb3-cai train`` with a checkpoint of a CAI preset.
    """
    from stable_baselines3.common.save_util import load_from_pkl

    buffer = load_from_pkl(run_dir / "checkpoint" / "replay_buffer.pkl")
    table = buffer.episode_scores()
    rows, envs = episode_cells(table.start_rows, table.env_indices, table.lengths, buffer.buffer_size)
    obs, actions, delta = buffer_data.gather_transitions(buffer, rows, envs)
    moved = moved_steps(buffer, MOVED_THRESHOLD)[rows, envs]
    episode_of = np.repeat(np.arange(len(table.lengths)), table.lengths)
    kwargs = th.load(run_dir / "checkpoint" / "cai_model.pt", map_location="cpu", weights_only=True)["model_kwargs"]
    return Dataset(obs, actions, delta, moved, episode_of, kwargs)


def synthetic_data(n_episodes: int, seed: int = 0, horizon: int = 20) -> Dataset:
    """
    A set with known influence and FetchPush's sizes (25 observation, 4 action, 3 target dimensions):
    ``Δ = 0.02 · a[:3]`` where ``obs[0] > 0`` (plus noise), pure noise elsewhere.

    :param n_episodes: Episodes of ``horizon`` steps.
    :param seed: Data seed.
    :param horizon: Steps per episode.
    """
    rng = np.random.default_rng(seed)
    n = n_episodes * horizon
    obs = rng.normal(size=(n, 25)).astype(np.float32)
    actions = rng.uniform(-1, 1, size=(n, 4)).astype(np.float32)
    influence = obs[:, 0] > 0
    delta = (rng.normal(scale=1e-4, size=(n, 3)) + influence[:, None] * 0.02 * actions[:, :3]).astype(np.float32)
    moved = np.linalg.norm(delta, axis=1) >= MOVED_THRESHOLD
    kwargs = CAIModel(obs_dim=25, action_dim=4, target_dim=3, target_scale=50.0).get_constructor_kwargs()
    return Dataset(obs, actions, delta, moved, np.repeat(np.arange(n_episodes), horizon), kwargs)


def make_trainer(data: Dataset, precision: str, fused: bool, model_seed: int, batch_size: int) -> CAIModelTrainer:
    """A fresh model of the data's architecture (initial weights from ``model_seed``) and its trainer."""
    th.manual_seed(model_seed)
    model = CAIModel.from_kwargs(data.model_kwargs)
    return CAIModelTrainer(model, batch_size=batch_size, seed=model_seed, precision=precision, fused=fused)


def measure_speed(data: Dataset, batches: int, repeats: int, batch_size: int) -> dict[str, dict[str, float]]:
    """
    Milliseconds per minibatch of every variant: the same initial weights and minibatch stream, interleaved repeats.

    :param data: Training data.
    :param batches: Minibatches per timed repeat.
    :param repeats: Repeats per variant (after one untimed warm-up repeat).
    :param batch_size: Minibatch size.
    """
    train = data.episode_of % HOLDOUT_EVERY != 0
    arrays = (data.obs[train], data.actions[train], data.delta[train])
    times: dict[str, list[float]] = {name: [] for name, _, _ in VARIANTS}
    for repeat in range(repeats + 1):
        for name, precision, fused in VARIANTS:
            trainer = make_trainer(data, precision, fused, 0, batch_size)
            start = time.perf_counter()
            trainer.fit(*arrays, batches)
            if repeat > 0:
                times[name].append((time.perf_counter() - start) / batches * 1e3)
    base = float(np.median(times["float32"]))
    return {
        name: {"ms_per_minibatch": float(np.median(t)), "all_ms": t, "speedup_vs_float32": base / float(np.median(t))}
        for name, t in times.items()
    }


def profile_variant(data: Dataset, name: str, batches: int, batch_size: int, rows: int = 15) -> str:
    """
    Torch profiler table (self CPU time per operator) of ``batches`` minibatches of one variant.

    :param data: Training data.
    :param name: A name of :data:`VARIANTS`.
    :param batches: Profiled minibatches (after 10 untimed ones).
    :param batch_size: Minibatch size.
    :param rows: Operators listed.
    """
    from torch.profiler import ProfilerActivity, profile

    _, precision, fused = next(v for v in VARIANTS if v[0] == name)
    trainer = make_trainer(data, precision, fused, 0, batch_size)
    arrays = (data.obs, data.actions, data.delta)
    trainer.fit(*arrays, 10)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        trainer.fit(*arrays, batches)
    return str(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=rows))


def measure_quality(
    data: Dataset, batches: int, batch_size: int, score_episodes: int, n_actions: int
) -> dict[str, dict[str, Any]]:
    """
    Train each variant (model seed 0) and float32 with model seed 1, then evaluate on the held-out episodes.

    :param data: Training data.
    :param batches: Minibatches per model.
    :param batch_size: Minibatch size.
    :param score_episodes: Newest held-out-or-not episodes whose steps are scored for the priority comparison.
    :param n_actions: K of the scorer.
    """
    held = data.episode_of % HOLDOUT_EVERY == 0
    train = ~held
    scored = data.episode_of >= data.n_episodes - score_episodes
    starts = np.flatnonzero(np.diff(data.episode_of[scored], prepend=-1))
    action_space = spaces.Box(-1.0, 1.0, shape=(data.actions.shape[1],), dtype=np.float32)
    runs = [(name, precision, fused, 0) for name, precision, fused in VARIANTS] + [("float32-seed1", "float32", False, 1)]
    results: dict[str, dict[str, Any]] = {}
    episode_scores: dict[str, np.ndarray] = {}
    for name, precision, fused, model_seed in runs:
        trainer = make_trainer(data, precision, fused, model_seed, batch_size)
        start = time.perf_counter()
        fit = trainer.fit(data.obs[train], data.actions[train], data.delta[train], batches)
        seconds = time.perf_counter() - start
        held_out = trainer.evaluate(data.obs[held], data.actions[held], data.delta[held])
        scorer = CAIScorer(trainer.model, action_space, n_actions=n_actions, seed=0)
        held_scores = np.asarray(scorer(data.obs[held]), dtype=np.float64)
        labels = data.moved[held]
        both = 0 < labels.sum() < labels.size
        episode_scores[name] = np.add.reduceat(np.asarray(scorer(data.obs[scored]), dtype=np.float64), starts)
        results[name] = {
            "train_seconds": seconds,
            "train_nll": fit["nll"],
            "heldout_nll": held_out["nll"],
            "heldout_mse": held_out["mse"],
            "roc_auc": float(roc_auc_score(labels, held_scores)) if both else float("nan"),
            "average_precision": float(average_precision_score(labels, held_scores)) if both else float("nan"),
        }
    for name in results:
        if name != "float32":
            results[name]["vs_float32"] = compare_priorities(episode_scores["float32"], episode_scores[name])
    return results


def format_report(report: dict[str, Any]) -> str:
    """Markdown tables of a report."""
    lines = [f"machine: {report['machine']}, torch {report['torch']}, {report['threads']} thread(s)", ""]
    lines += ["| variant | ms per minibatch (median) | speed-up vs float32 |", "|---|---|---|"]
    for name, row in report["speed"].items():
        lines.append(f"| {name} | {row['ms_per_minibatch']:.2f} | {row['speedup_vs_float32']:.2f}× |")
    quality = report.get("quality")
    if quality:
        lines += [
            "",
            f"quality: {report['quality_batches']} minibatches per model, {report['transitions']} transitions "
            f"({report['episodes']} episodes, every {HOLDOUT_EVERY}th held out)",
            "",
            "| model | held-out NLL | ROC-AUC / AP vs moved | vs float32 seed 0: TV / Spearman / top-10 |",
            "|---|---|---|---|",
        ]
        for name, row in quality.items():
            versus = row.get("vs_float32")
            vs = f"{versus['tv_distance']:.2f} / {versus['spearman']:.2f} / {versus['top_overlap']:.0%}" if versus else "–"
            lines.append(
                f"| {name} | {row['heldout_nll']:.3f} | {row['roc_auc']:.3f} / {row['average_precision']:.3f} | {vs} |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", type=Path, help="run directory with a checkpointed CAI replay buffer")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--speed-batches", type=int, default=200, help="minibatches per timed repeat")
    parser.add_argument("--repeats", type=int, default=5, help="timed repeats per variant")
    parser.add_argument("--batches", type=int, default=3_000, help="minibatches per model of the quality comparison")
    parser.add_argument("--batch-size", type=int, default=500)
    parser.add_argument("--score-episodes", type=int, default=2_000, help="newest episodes of the priority comparison")
    parser.add_argument("--n-actions", type=int, default=32, help="K of the scorer")
    parser.add_argument("--no-quality", action="store_true", help="speed only")
    parser.add_argument("--profile", choices=[name for name, _, _ in VARIANTS], help="also print an operator profile")
    parser.add_argument("--smoke", action="store_true", help="tiny sizes, seconds")
    parser.add_argument("--json", type=Path, help="write the report here")
    args = parser.parse_args(argv)
    if args.smoke:
        args.speed_batches, args.repeats, args.batches, args.batch_size = 5, 1, 300, 64
    th.set_num_threads(args.threads)
    data = load_run(args.run) if args.run and not args.smoke else synthetic_data(60 if args.smoke else 2_000)
    report: dict[str, Any] = {
        "machine": f"{platform.processor() or platform.machine()}, {platform.node()}",
        "torch": th.__version__,
        "threads": args.threads,
        "run": str(args.run) if args.run else None,
        "transitions": len(data.obs),
        "episodes": data.n_episodes,
        "speed": measure_speed(data, args.speed_batches, args.repeats, args.batch_size),
    }
    if not args.no_quality:
        report["quality_batches"] = args.batches
        report["quality"] = measure_quality(data, args.batches, args.batch_size, args.score_episodes, args.n_actions)
    print(format_report(report))
    if args.profile:
        print(f"\nprofile of {args.speed_batches} minibatches, {args.profile}:")
        print(profile_variant(data, args.profile, args.speed_batches, args.batch_size))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=1))
    return report


if __name__ == "__main__":
    main()
