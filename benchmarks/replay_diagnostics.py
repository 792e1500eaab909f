"""What the replay of finished runs was made of: moved-object steps under CAI priorities vs uniform HER replay.

Loads the replay buffer of each run's checkpoint (``RUN/checkpoint/replay_buffer.pkl``, as written by ``sb3-cai
train``) and reports :func:`sb3_cai.replay_diagnostics.replay_diagnostics`: the share of stored steps in which the
achieved goal (the object) moved, the share of such steps in batches sampled with the run's episode priorities, the
enrichment factor, the mean age of replayed transitions, the top-10 episodes, and how well the stored CAI scores
separate moved from unmoved steps; and :func:`sb3_cai.replay_diagnostics.action_saturation`: the share of the stored
(executed) action components at the bounds, over all stored episodes and over the newest 1,000 (a saturated DDPG
actor); and :func:`sb3_cai.replay_diagnostics.goal_rise_diagnostics`: the sampling mass on the episodes in which the
achieved goal rose (Fetch: the object was lifted by 2 cm or more) and on the 10 % most likely episodes.
Prints a table, optionally writes JSON and a bar plot (PNG).

    python benchmarks/replay_diagnostics.py results/sample_efficiency/runs/FetchPush-v4_* \
        --json results/sample_efficiency/FetchPush-v4_replay.json --plot docs/_static/replay_fetchpush.png
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from stable_baselines3.common.save_util import load_from_pkl

from sb3_cai.replay_diagnostics import action_saturation, goal_rise_diagnostics, replay_diagnostics

BUFFER_FILE = Path("checkpoint") / "replay_buffer.pkl"
#: Episodes of the "newest" action-saturation figure.
NEWEST_EPISODES = 1_000


def diagnose_runs(
    run_dirs: list[Path], moved_threshold: float, rise_threshold: float = 0.02, rise_axis: int = -1
) -> dict[str, dict[str, float]]:
    """
    Diagnose the checkpointed buffer of every run directory that has one.

    :param run_dirs: Run directories (others, e.g. log files, are skipped).
    :param moved_threshold: See :func:`sb3_cai.replay_diagnostics.moved_steps`.
    :param rise_threshold: See :func:`sb3_cai.replay_diagnostics.goal_rise_diagnostics` (Fetch: the object lifted by
        this many metres); its figures are stored with the prefix ``rise_``.
    :param rise_axis: The achieved-goal coordinate of the rise (Fetch: -1, the height).
    :return: Run name -> figures, plus the checkpoint's episode count as ``episodes_done``.
    """
    results: dict[str, dict[str, float]] = {}
    for run_dir in sorted(run_dirs):
        path = run_dir / BUFFER_FILE
        if not path.is_file():
            continue
        buffer = load_from_pkl(path)
        figures = replay_diagnostics(buffer, moved_threshold).as_dict()
        for prefix, newest in (("actions_", None), ("newest_actions_", NEWEST_EPISODES)):
            saturation = action_saturation(buffer, newest_episodes=newest).as_dict()
            figures.update({f"{prefix}{key}": value for key, value in saturation.items()})
        rise = goal_rise_diagnostics(buffer, rise_threshold, rise_axis).as_dict()
        figures.update({f"rise_{key}": value for key, value in rise.items()})
        state = run_dir / "checkpoint" / "state.json"
        if state.is_file():
            figures["episodes_done"] = float(json.loads(state.read_text())["episodes_done"])
        results[run_dir.name] = figures
    if not results:
        raise FileNotFoundError(f"None of the {len(run_dirs)} paths holds {BUFFER_FILE}")
    return results


def format_table(results: dict[str, dict[str, float]]) -> str:
    """:return: A Markdown table of the main figures, one row per run."""
    lines = [
        "| run | episodes | moved steps: stored | in replay | enrichment | replay mass on moved episodes | "
        "mean age, uniform / replay (steps) | top-10 mass | score vs moved: Spearman / ROC-AUC | "
        f"actions at a bound: all / newest {NEWEST_EPISODES} episodes | mean abs(action), newest | "
        "risen (lifted) episodes: stored / replay mass | top-10 % mass (risen share) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, f in results.items():
        lines.append(
            f"| {name} | {f.get('episodes_done', f['n_episodes']):.0f} | {f['moved_step_share']:.3f} | "
            f"{f['replay_moved_step_share']:.3f} | {f['enrichment']:.1f}× | {f['replay_moved_episode_mass']:.2f} | "
            f"{f['mean_age']:.0f} / {f['replay_mean_age']:.0f} | {f['top10_mass']:.3f} | "
            f"{f['score_moved_spearman']:.2f} / {f['score_moved_roc_auc']:.3f} | "
            f"{f['actions_bound_share']:.3f} / {f['newest_actions_bound_share']:.3f} | "
            f"{f['newest_actions_mean_abs_action']:.2f} | "
            f"{f['rise_risen_episode_share']:.3f} / {f['rise_replay_risen_mass']:.3f} | "
            f"{f['rise_top_decile_mass']:.2f} ({f['rise_top_decile_risen_share']:.3f}) |"
        )
    return "\n".join(lines)


def plot(results: dict[str, dict[str, float]], path: Path) -> None:
    """Bar plot: share of moved-object steps among stored transitions and in replayed batches, per run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results)
    x = np.arange(len(names))
    stored = [results[n]["moved_step_share"] for n in names]
    replayed = [results[n]["replay_moved_step_share"] for n in names]
    fig, ax = plt.subplots(figsize=(1.6 * len(names) + 2.5, 3.6))
    ax.bar(x - 0.2, stored, 0.4, label="stored (= uniform HER replay)")
    ax.bar(x + 0.2, replayed, 0.4, label="replayed with the run's priorities")
    ax.set_xticks(x, names, rotation=20, ha="right", fontsize=8)
    ax.set_ylabel("share of steps where the object moved")
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", type=Path, nargs="+", help="run directories (with checkpoint/replay_buffer.pkl)")
    parser.add_argument("--moved-threshold", type=float, default=1e-3, help="achieved-goal change counted as moved")
    parser.add_argument("--rise-threshold", type=float, default=0.02, help="achieved-goal rise counted as lifted")
    parser.add_argument("--rise-axis", type=int, default=-1, help="achieved-goal coordinate of the rise (Fetch: height)")
    parser.add_argument("--json", type=Path, default=None, help="write the figures here")
    parser.add_argument("--plot", type=Path, default=None, help="write a bar plot (PNG) here")
    args = parser.parse_args()
    runs = [path for path in args.runs if path.is_dir()]
    results = diagnose_runs(runs, args.moved_threshold, args.rise_threshold, args.rise_axis)
    print(format_table(results))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=1))
    if args.plot:
        plot(results, args.plot)


if __name__ == "__main__":
    main()
