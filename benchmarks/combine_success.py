"""Combine the success CSVs of several sample-efficiency studies of one env into one table and one plot.

``sample_efficiency.py`` rebuilds its CSV from the run folders under ``OUT/runs``; runs whose folders are gone (an
earlier machine) survive only in the CSVs it wrote then. This script merges such CSVs (columns ``preset, seed,
episode, success``) — e.g. seeds 0 and 1 of one study with seed 2 of a later one — and writes

- ``OUT/<name>_success.csv``: all rows, sorted;
- ``OUT/<name>_success.png``: every run as a thin line and, per preset, the mean over the seeds at the episodes that
  all its seeds reached;
- ``OUT/<name>_runs.md``: per run the episodes trained, the success every ``--every`` episodes, the mean over the
  evaluations in ``--window`` and the first evaluation at ≥ 20 % / ≥ 50 %.

Usage::

    python benchmarks/combine_success.py results/sample_efficiency/FetchPush-v4_success.csv \\
        results/sample_efficiency_fetchpush_s2/FetchPush-v4_success.csv --name FetchPush-v4 \\
        --out results/sample_efficiency_fetchpush_combined
    # --relabel CSV PRESET NAME renames one study's arm, e.g. a `her` run with other agent settings
"""

import argparse
import csv
from collections import defaultdict
from pathlib import Path

import numpy as np
from common import episodes_to_reach

Curves = dict[str, dict[int, dict[int, float]]]  # preset -> seed -> episode -> success


def read_curves(paths: list[Path], relabel: dict[tuple[str, str], str] | None = None) -> Curves:
    """The rows of several success CSVs; the same (preset, seed, episode) in two files must agree.

    :param paths: CSV files written by ``sample_efficiency.py``.
    :param relabel: ``(file, preset) -> new name``, for arms that share a preset name across studies (e.g. ``her``
        with other agent settings); ``file`` as given in ``paths``.
    """
    relabel = relabel or {}
    unknown = {file for file, _ in relabel} - {str(path) for path in paths}
    if unknown:
        raise SystemExit(f"--relabel names files that are not among the inputs: {sorted(unknown)}")
    curves: Curves = defaultdict(lambda: defaultdict(dict))
    for path in paths:
        with path.open(newline="") as handle:
            reader = csv.DictReader(handle)
            if reader.fieldnames is None or not {"preset", "seed", "episode", "success"} <= set(reader.fieldnames):
                raise SystemExit(f"{path}: expected the columns preset, seed, episode, success; got {reader.fieldnames}")
            for row in reader:
                preset, seed, episode, success = row["preset"], int(row["seed"]), int(row["episode"]), float(row["success"])
                preset = relabel.get((str(path), preset), preset)
                if not 0.0 <= success <= 1.0:
                    raise SystemExit(f"{path}: success {success} of {preset} seed {seed} at {episode} is not in [0, 1]")
                known = curves[preset][seed].get(episode)
                if known is not None and known != success:
                    raise SystemExit(
                        f"{path}: {preset} seed {seed} at episode {episode} is {success} here but {known} in an earlier file"
                    )
                curves[preset][seed][episode] = success
    return {
        preset: {seed: dict(sorted(rows.items())) for seed, rows in sorted(seeds.items())} for preset, seeds in curves.items()
    }


def runs_table(curves: Curves, every: int, window: tuple[int, int]) -> str:
    """Markdown table, one row per run (see the module docstring)."""
    last = max(max(rows) for seeds in curves.values() for rows in seeds.values())
    marks = list(range(every, last + 1, every))
    lines = [
        f"| arm | seed | episodes trained | success at {', '.join(f'{m:,}' for m in marks)} | "
        f"mean over {window[0]:,}–{window[1]:,} | best | first ≥ 20 % / ≥ 50 % |",
        "|---|---|---|---|---|---|---|",
    ]
    for preset, seeds in curves.items():
        for seed, rows in seeds.items():
            at = " / ".join(f"{rows[m]:.2f}" if m in rows else "–" for m in marks)
            inside = [success for episode, success in rows.items() if window[0] <= episode <= window[1]]
            mean = f"{np.mean(inside):.3f}" if inside else "–"
            evaluations = [{"episode": episode, "success_rate": success} for episode, success in rows.items()]
            reach = [episodes_to_reach(evaluations, threshold) for threshold in (0.2, 0.5)]
            reach_text = " / ".join(f"{int(r):,}" if r is not None else "–" for r in reach)
            lines.append(f"| {preset} | {seed} | {max(rows):,} | {at} | {mean} | {max(rows.values()):.2f} | {reach_text} |")
    return "\n".join(lines) + "\n"


def plot(curves: Curves, title: str, path: Path) -> None:
    """Thin line per run, thick line per preset for the mean over the seeds at the episodes all of them reached."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.0, 4.2))
    for index, (preset, seeds) in enumerate(curves.items()):
        color = f"C{index}"
        for rows in seeds.values():
            ax.plot(list(rows), list(rows.values()), color=color, alpha=0.35, linewidth=0.9)
        common = sorted(set.intersection(*(set(rows) for rows in seeds.values())))
        mean = [np.mean([rows[e] for rows in seeds.values()]) for e in common]
        ax.plot(
            common,
            mean,
            color=color,
            linewidth=2.2,
            label=f"{preset}: mean of {len(seeds)} seed{'s' if len(seeds) > 1 else ''} (thin: each seed)",
        )
    ax.set_xlabel("training episodes")
    ax.set_ylabel("test success rate (final step)")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("csv", type=Path, nargs="+", help="success CSVs of sample_efficiency.py")
    parser.add_argument("--name", required=True, help="file-name stem and plot title, e.g. the env id")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument(
        "--relabel",
        nargs=3,
        action="append",
        default=[],
        metavar=("CSV", "PRESET", "NAME"),
        help="call PRESET's rows of CSV NAME (arms of two studies that share a preset name)",
    )
    parser.add_argument("--every", type=int, default=1_000, help="table columns every this many episodes")
    parser.add_argument("--window", type=int, nargs=2, default=(5_200, 7_000), metavar=("FIRST", "LAST"))
    args = parser.parse_args(argv)
    if args.every < 1 or args.window[0] > args.window[1]:
        raise SystemExit("--every must be >= 1 and --window FIRST <= LAST")
    curves = read_curves(args.csv, {(file, preset): name for file, preset, name in args.relabel})
    if not curves:
        raise SystemExit("the CSVs hold no rows")
    args.out.mkdir(parents=True, exist_ok=True)
    with (args.out / f"{args.name}_success.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["preset", "seed", "episode", "success"])
        for preset, seeds in curves.items():
            for seed, rows in seeds.items():
                writer.writerows([preset, seed, episode, success] for episode, success in rows.items())
    plot(curves, args.name, args.out / f"{args.name}_success.png")
    table = runs_table(curves, args.every, tuple(args.window))
    (args.out / f"{args.name}_runs.md").write_text(table)
    print(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
