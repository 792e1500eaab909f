"""Wall clock per training episode of runs that shared the machine, over the window in which all of them ran.

Runs of the sample-efficiency study share the 2 vCPUs, and they start and stop at different times, so their own
averages are taken under different loads. This script reads each run's TensorBoard events (``eval/train_episodes``:
the episode count at each evaluation with its wall-clock time; all ``tb/run_*`` folders, so resumed runs count whole)
and compares the runs over the **common window** — from the latest first evaluation to the earliest last one — where
every run shared the machine with the same others: seconds per training episode (evaluation included, the same
protocol in every arm), its ratio to the first run, and for CAI runs the model-training and rescoring seconds of the
rounds inside the window (``cai/train_seconds``, ``cai/rescore_seconds``, ``cai/n_batches``, ``cai/model_unchanged``)
and, with early stopping, the held-out NLL of the model each round ended with (``cai/val_nll``: median and worst).

    python benchmarks/side_by_side.py results/sample_efficiency_paper_ddpg/runs/FetchPush-v4_her_s2 \\
        results/sample_efficiency_paper_ddpg/runs/FetchPush-v4_cai-prio-es_s2 \\
        results/sample_efficiency_paper_ddpg/runs/FetchPush-v4_cai-prio-fast_s0
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
from common import read_scalars

EPISODES_TAG = "eval/train_episodes"
CPU_TAG = "eval/process_cpu_seconds"
ROUND_TAGS = (
    "cai/train_seconds",
    "cai/rescore_seconds",
    "cai/n_batches",
    "cai/model_unchanged",
    "cai/val_nll",
    "cai/wait_seconds",
    "cai/worker_cpu_seconds",
)


def cpu_seconds_between(cpu: np.ndarray, start: float, end: float) -> float:
    """CPU seconds a process spent between two wall times, from its cumulative ``eval/process_cpu_seconds`` (rows wall,
    seconds), linear between evaluations; a resumed run starts its count again, so only increases are summed."""
    times = np.concatenate(([start], cpu[(cpu[:, 0] > start) & (cpu[:, 0] < end), 0], [end]))
    values = np.interp(times, cpu[:, 0], cpu[:, 1])
    return float(np.clip(np.diff(values), 0.0, None).sum())


def episodes_at(progress: np.ndarray, wall_time: float) -> float:
    """Training episodes done at ``wall_time``, linear between the evaluations of ``progress`` (rows wall, episodes)."""
    return float(np.interp(wall_time, progress[:, 0], progress[:, 1]))


def compare(run_dirs: list[Path]) -> dict[str, Any]:
    """
    Seconds per episode of every run over the common window, the ratio to the first run, and the CAI split.

    :param run_dirs: Run directories; the first is the reference of the ratios.
    :return: ``{"window": [start, end], "seconds": ..., "runs": {name: figures}}`` (wall times in seconds since the epoch).
    """
    for run_dir in run_dirs:
        if not any((run_dir / "tb").glob("*")):
            raise FileNotFoundError(f"{run_dir} has no TensorBoard folder tb/*")
    scalars = {run_dir.name: read_scalars(run_dir, (EPISODES_TAG, CPU_TAG, *ROUND_TAGS)) for run_dir in run_dirs}
    for name, tags in scalars.items():
        if len(tags[EPISODES_TAG]) < 2:
            raise ValueError(f"{name}: needs at least two evaluations ({EPISODES_TAG}) to measure a rate")
    start = max(tags[EPISODES_TAG][0, 0] for tags in scalars.values())
    end = min(tags[EPISODES_TAG][-1, 0] for tags in scalars.values())
    if end <= start:
        raise ValueError("the runs never ran at the same time (no common window between their evaluations)")
    runs: dict[str, dict[str, float]] = {}
    for name, tags in scalars.items():
        progress = tags[EPISODES_TAG]
        episodes = episodes_at(progress, end) - episodes_at(progress, start)
        figures = {
            "episodes_in_window": episodes,
            "first_episode": episodes_at(progress, start),
            "last_episode": episodes_at(progress, end),
            "seconds_per_episode": (end - start) / episodes if episodes > 0 else float("inf"),
        }
        inside = {tag: rows[(rows[:, 0] >= start) & (rows[:, 0] <= end)] for tag, rows in tags.items() if tag in ROUND_TAGS}
        if len(tags[CPU_TAG]) >= 2 and episodes > 0:
            # The main process's CPU, plus a pipelined run's worker (the rounds that took effect in the window).
            main_cpu = cpu_seconds_between(tags[CPU_TAG], start, end)
            worker_cpu = float(inside["cai/worker_cpu_seconds"][:, 1].sum()) if len(tags["cai/worker_cpu_seconds"]) else 0.0
            figures["cpu_seconds_per_episode"] = (main_cpu + worker_cpu) / episodes
            figures["worker_cpu_seconds_per_episode"] = worker_cpu / episodes
        if len(tags["cai/train_seconds"]):
            figures["rounds"] = float(len(inside["cai/train_seconds"]))
            figures["model_seconds_per_episode"] = inside["cai/train_seconds"][:, 1].sum() / episodes
            figures["rescore_seconds_per_episode"] = inside["cai/rescore_seconds"][:, 1].sum() / episodes
            figures["minibatches"] = float(inside["cai/n_batches"][:, 1].sum())
            if len(tags["cai/model_unchanged"]):
                figures["unchanged_rounds"] = float(inside["cai/model_unchanged"][:, 1].sum())
            if len(tags["cai/wait_seconds"]):
                figures["wait_seconds_per_episode"] = inside["cai/wait_seconds"][:, 1].sum() / episodes
            if len(inside["cai/val_nll"]):
                figures["median_val_nll"] = float(np.median(inside["cai/val_nll"][:, 1]))
                figures["worst_val_nll"] = float(inside["cai/val_nll"][:, 1].max())
        runs[name] = figures
    reference = runs[run_dirs[0].name]["seconds_per_episode"]
    for figures in runs.values():
        figures["ratio"] = figures["seconds_per_episode"] / reference
    return {"window": [start, end], "seconds": end - start, "runs": runs}


def format_table(result: dict[str, Any]) -> str:
    """A Markdown table of :func:`compare`'s result."""
    lines = [
        f"common window: {result['seconds']:.0f} s",
        "",
        "| run | episodes in the window | s per episode | ratio | CPU s per episode (worker) | model s / episode | "
        "rescoring s / episode | waited for the worker s / episode | rounds (minibatches, unchanged with "
        "restore_best) | held-out NLL of the kept model: median / worst |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, f in result["runs"].items():
        cai = "rounds" in f
        model = f"{f['model_seconds_per_episode']:.3f}" if cai else "–"
        rescore = f"{f['rescore_seconds_per_episode']:.3f}" if cai else "–"
        unchanged = f", {f['unchanged_rounds']:.0f}" if "unchanged_rounds" in f else ""
        rounds = f"{f['rounds']:.0f} ({f['minibatches']:,.0f}{unchanged})" if cai else "–"
        val = f"{f['median_val_nll']:.2f} / {f['worst_val_nll']:.2f}" if "median_val_nll" in f else "–"
        cpu = "–"
        if "cpu_seconds_per_episode" in f:
            worker = f" ({f['worker_cpu_seconds_per_episode']:.3f})" if f["worker_cpu_seconds_per_episode"] > 0 else ""
            cpu = f"{f['cpu_seconds_per_episode']:.3f}{worker}"
        wait = f"{f['wait_seconds_per_episode']:.3f}" if "wait_seconds_per_episode" in f else "–"
        lines.append(
            f"| {name} | {f['first_episode']:,.0f}–{f['last_episode']:,.0f} | {f['seconds_per_episode']:.3f} | "
            f"{f['ratio']:.2f}× | {cpu} | {model} | {rescore} | {wait} | {rounds} | {val} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path, help="run directories; the first is the reference")
    parser.add_argument("--json", type=Path, help="write the figures here")
    args = parser.parse_args(argv)
    result = compare(args.runs)
    print(format_table(result))
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
