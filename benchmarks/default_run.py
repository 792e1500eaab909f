"""Seeds of the default run (``sb3-cai train`` with no arguments): collect, summarize and plot.

The default run was chosen so that every seed shows *clear learning*, defined before the runs were looked at: the
best evaluation after the warm-up episodes reaches at least ``BEST_MIN`` success and the last evaluation at least
``LAST_MIN`` (the random warm-up policy scores about 0.04 on 1D-Slide). This script checks that criterion on the
committed runs and draws their success curves, so the page's figures can be regenerated from the CSVs alone.

Two steps::

    # copy config.yaml and results.csv of finished runs (and the CPU time of `/usr/bin/time -v -o RUN.time`)
    python benchmarks/default_run.py collect /tmp/study/runs/default/s0 ... --out results/default_run
    # summary.md, summary.json and success.png from results/default_run/runs/*/results.csv
    python benchmarks/default_run.py summarize --out results/default_run

``collect`` keeps nothing that can be regenerated (no TensorBoard files, logs or checkpoints). It names each run
``s<SEED>`` after the seed in its ``config.yaml``; the CPU time read from a ``<run dir>.time`` file next to the run
(the output of ``/usr/bin/time -v``) goes to ``timings.csv``.
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import shutil
from pathlib import Path
from typing import Any

import yaml

#: The criterion of clear learning: best evaluation after the warm-up and last evaluation, per seed.
BEST_MIN = 0.5
LAST_MIN = 0.3

#: The settings that the summary names (``section.key``).
SALIENT_SETTINGS = (
    "cai.prioritization",
    "cai.alpha",
    "agent.action_l2_penalty",
    "agent.q_target_clip",
    "eval.every_episodes",
    "eval.n_episodes",
)

#: What the timing columns mean.
TIMING_NOTE = (
    "Wall s: the run's own clock at its last evaluation, on a 2-core machine shared with other work (two runs at a "
    "time, each with one torch thread), so it overstates an idle machine's time; CPU s: user + system seconds of the "
    "run (`/usr/bin/time -v`), close to the wall time the run takes alone on an idle core."
)

TIMING_FIELDS = ("seed", "cpu_user_s", "cpu_system_s", "elapsed_s", "max_rss_kb")


def parse_time_v(path: Path) -> dict[str, float]:
    """User, system and elapsed seconds and the peak memory from the output of ``/usr/bin/time -v``.

    :param path: The file ``/usr/bin/time -v -o`` wrote.
    """
    text = path.read_text()
    values: dict[str, float] = {}
    patterns = {
        "cpu_user_s": r"User time \(seconds\): ([\d.]+)",
        "cpu_system_s": r"System time \(seconds\): ([\d.]+)",
        "max_rss_kb": r"Maximum resident set size \(kbytes\): (\d+)",
    }
    for key, pattern in patterns.items():
        match = re.search(pattern, text)
        if match:
            values[key] = float(match.group(1))
    match = re.search(r"Elapsed \(wall clock\) time \(h:mm:ss or m:ss\): ([\d:.]+)", text)
    if match:
        seconds = 0.0
        for part in match.group(1).split(":"):
            seconds = 60 * seconds + float(part)
        values["elapsed_s"] = seconds
    return values


def collect(run_dirs: list[Path], out: Path, arm: str | None = None) -> None:
    """Copy each run's ``config.yaml`` and ``results.csv`` to ``out/runs/s<SEED>`` and its CPU time to ``timings.csv``.

    :param run_dirs: Finished (or stopped) ``sb3-cai train`` run directories.
    :param out: The study folder.
    :param arm: A screened candidate's name: its runs go to ``out/screening/<arm>/s<SEED>`` (no timings).
    """
    if arm is not None:
        for run_dir in run_dirs:
            seed = int(yaml.safe_load((run_dir / "config.yaml").read_text())["seed"])
            target = out / "screening" / arm / f"s{seed}"
            target.mkdir(parents=True, exist_ok=True)
            for name in ("config.yaml", "results.csv"):
                shutil.copyfile(run_dir / name, target / name)
        return
    timings: dict[int, dict[str, Any]] = {}
    timings_path = out / "timings.csv"
    if timings_path.exists():
        with timings_path.open() as file:
            timings = {int(row["seed"]): row for row in csv.DictReader(file)}
    for run_dir in run_dirs:
        seed = int(yaml.safe_load((run_dir / "config.yaml").read_text())["seed"])
        target = out / "runs" / f"s{seed}"
        target.mkdir(parents=True, exist_ok=True)
        for name in ("config.yaml", "results.csv"):
            shutil.copyfile(run_dir / name, target / name)
        time_file = run_dir.with_name(run_dir.name + ".time")
        if time_file.exists():
            timings[seed] = {"seed": seed, **parse_time_v(time_file)}
    if timings:
        with timings_path.open("w", newline="") as file:
            writer = csv.DictWriter(file, fieldnames=TIMING_FIELDS)
            writer.writeheader()
            for seed in sorted(timings):
                writer.writerow({key: timings[seed].get(key, "") for key in TIMING_FIELDS})


def load_runs(out: Path, folder: Path) -> list[dict[str, Any]]:
    """Per seed: its evaluations, best after the warm-up, last, wall time and whether it shows clear learning.

    :param out: The study folder (``timings.csv`` there).
    :param folder: The folder of the runs (``s<SEED>`` each).
    """
    timings: dict[int, dict[str, str]] = {}
    if (out / "timings.csv").exists():
        with (out / "timings.csv").open() as file:
            timings = {int(row["seed"]): row for row in csv.DictReader(file)}
    runs = []
    for run_dir in sorted(folder.iterdir(), key=lambda path: int(path.name.lstrip("s"))):
        config = yaml.safe_load((run_dir / "config.yaml").read_text())
        with (run_dir / "results.csv").open() as file:
            rows = list(csv.DictReader(file))
        episodes = [int(row["episode"]) for row in rows]
        success = [float(row["success_rate"]) for row in rows]
        after_warmup = [s for e, s in zip(episodes, success, strict=True) if e > config["agent"]["warmup_episodes"]]
        best, last = max(after_warmup), success[-1]
        wall = float(rows[-1]["wall_time_s"])
        run: dict[str, Any] = {
            "seed": int(config["seed"]),
            "episodes": episodes,
            "success": success,
            "best_after_warmup": best,
            "last": last,
            "clear_learning": best >= BEST_MIN and last >= LAST_MIN,
            "wall_s": round(wall, 1),
            "wall_ms_per_episode": round(1000 * wall / episodes[-1], 1),
        }
        timing = timings.get(run["seed"], {})
        if timing.get("cpu_user_s"):
            run["cpu_s"] = round(float(timing["cpu_user_s"]) + float(timing["cpu_system_s"]), 1)
        run["config"] = config
        runs.append(run)
    return runs


def differences(config: dict[str, Any], reference: dict[str, Any]) -> str:
    """The settings in which a saved run's configuration differs from a reference run's (the seed aside).

    :param config: A saved ``config.yaml``.
    :param reference: The ``config.yaml`` of a default run.
    """
    changes = [f"preset {config['preset']}"] if config["preset"] != reference["preset"] else []
    for section, values in config.items():
        if isinstance(values, dict):
            changes += [f"{section}.{key}={value}" for key, value in values.items() if reference[section].get(key) != value]
        elif section not in ("seed", "preset") and reference.get(section) != values:
            changes.append(f"{section}={values}")
    return " ".join(changes) or "none"


def lookup(config: dict[str, Any], key: str) -> Any:
    """A nested value by its dotted name.

    :param config: A configuration.
    :param key: E.g. ``"cai.alpha"``.
    """
    value: Any = config
    for part in key.split("."):
        value = value[part]
    return value


def mean_std(values: list[float]) -> tuple[float, float]:
    """The mean and the population standard deviation.

    :param values: At least one value.
    """
    mean = sum(values) / len(values)
    return mean, (sum((value - mean) ** 2 for value in values) / len(values)) ** 0.5


def summarize(out: Path) -> None:
    """Write ``summary.json``, ``summary.md`` and ``success.png`` for the runs under ``out/runs``.

    :param out: The study folder.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = load_runs(out, out / "runs")
    config = yaml.safe_load((out / "runs" / f"s{runs[0]['seed']}" / "config.yaml").read_text())
    best_mean, best_std = mean_std([run["best_after_warmup"] for run in runs])
    last_mean, last_std = mean_std([run["last"] for run in runs])
    summary = {
        "env": config["env"],
        "preset": config["preset"],
        "episodes": config["episodes"],
        "settings": {key: lookup(config, key) for key in SALIENT_SETTINGS},
        "criterion": f"best evaluation after episode {config['agent']['warmup_episodes']} >= {BEST_MIN} "
        f"and last evaluation >= {LAST_MIN}, every seed",
        "all_seeds_clear_learning": all(run["clear_learning"] for run in runs),
        "best_after_warmup_mean_std": [round(best_mean, 3), round(best_std, 3)],
        "last_mean_std": [round(last_mean, 3), round(last_std, 3)],
        "runs": runs,
    }
    for run in runs:
        del run["config"]
    screening = {}
    if (out / "screening").exists():
        for arm in sorted((out / "screening").iterdir()):
            screening[arm.name] = load_runs(out, arm)
            for run in screening[arm.name]:
                run["differences"] = differences(run.pop("config"), config)
        summary["screening"] = screening
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")

    episodes = runs[0]["episodes"]
    header = "| seed | " + " | ".join(str(e) for e in episodes) + " | best | last | clear | wall s | CPU s |"
    lines = [
        f"### Default run: {config['preset']} on {config['env']}, {config['episodes']} episodes, {len(runs)} seeds",
        "",
        f"Test success (deterministic policy, {config['eval']['n_episodes']} episodes) at each evaluation. "
        f"Clear learning: {summary['criterion']}.",
        "",
        header,
        "|" + "---|" * (len(episodes) + 6),
    ]
    for run in runs:
        cells = [f"{s:.2f}" for s in run["success"]]
        clear = "yes" if run["clear_learning"] else "no"
        lines.append(
            f"| {run['seed']} | " + " | ".join(cells) + f" | {run['best_after_warmup']:.2f} | {run['last']:.2f} | {clear} "
            f"| {run['wall_s']:.0f} | {run.get('cpu_s', float('nan')):.0f} |"
        )
    lines += [
        "",
        f"Best after warm-up {best_mean:.2f} ± {best_std:.2f}, last {last_mean:.2f} ± {last_std:.2f} (mean ± std over seeds).",
        "",
        "Settings: " + ", ".join(f"`{key}={value}`" for key, value in summary["settings"].items()) + ".",
        "",
        TIMING_NOTE,
        "",
    ]
    if screening:
        lines += ["Screened candidates (runs under `screening/`; a run stopped early ends before the budget):", ""]
        lines += ["| candidate | differs from the default in | seed | success at each evaluation | best | last |"]
        lines += ["|---|---|---|---|---|---|"]
        for arm, arm_runs in screening.items():
            for run in arm_runs:
                stopped = f" (stopped at {run['episodes'][-1]})" if run["episodes"][-1] < config["episodes"] else ""
                curve = " ".join(f"{e}:{s:.2f}" for e, s in zip(run["episodes"], run["success"], strict=True))
                lines.append(
                    f"| {arm} | `{run['differences']}` | {run['seed']} | {curve} | {run['best_after_warmup']:.2f} | "
                    f"{run['last']:.2f}{stopped} |"
                )
        lines.append("")
    (out / "summary.md").write_text("\n".join(lines))

    figure, axes = plt.subplots(figsize=(6.4, 4.0))
    for run in runs:
        axes.plot(run["episodes"], run["success"], marker="o", markersize=3, label=f"seed {run['seed']}")
    axes.axvline(config["agent"]["warmup_episodes"], color="grey", linestyle=":", linewidth=1, label="end of warm-up")
    for level, name in ((BEST_MIN, "best"), (LAST_MIN, "last")):
        axes.axhline(level, color="grey", linestyle="--", linewidth=0.8)
        axes.annotate(f"{name} >= {level}", (0, level), xycoords=("axes fraction", "data"), fontsize=7, color="grey")
    axes.set_xlabel("training episode")
    axes.set_ylabel("test success rate")
    axes.set_ylim(-0.02, 1.02)
    settings = ", ".join(f"{key.split('.')[-1]}={value}" for key, value in list(summary["settings"].items())[1:4])
    axes.set_title(f"{config['preset']} on {config['env']}, {len(runs)} seeds ({settings})", fontsize=9)
    axes.grid(alpha=0.3)
    axes.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(out / "success.png", dpi=120)


def main() -> None:
    """Command line: ``collect RUN_DIR... --out OUT`` or ``summarize --out OUT``."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("command", choices=("collect", "summarize"))
    parser.add_argument("run_dirs", nargs="*", type=Path, help="finished run directories (collect)")
    parser.add_argument("--out", type=Path, default=Path("results/default_run"))
    parser.add_argument("--arm", default=None, help="collect: a screened candidate's name (runs go to screening/ARM)")
    args = parser.parse_args()
    if args.command == "collect":
        collect(args.run_dirs, args.out, args.arm)
    summarize(args.out)


if __name__ == "__main__":
    main()
