"""Run the three cost benchmarks and regenerate the measured-performance page of the docs, in one command.

Runs, one after the other (never side by side, so that they do not disturb each other), each as its own process:

1. ``bench_scoring.py`` on all cores and on one thread (CAI scoring vs a same-FLOP matmul workload);
2. ``bench_labels.py`` pinned to one core (exact influence labels vs plain steps, with and without the probe cut-off);
3. ``bench_overhead.py`` pinned to one core (DDPG + HER vs DDPG + CAI, split into agent, model and rescoring time);

stores their JSON under ``--json-dir`` and writes ``--page`` (default ``docs/performance_results.md``) with the tables,
the commands, the machine (CPU model, cores, load average before and after each benchmark) and the package versions.

Usage::

    python benchmarks/performance_report.py                     # everything, about 40 minutes on an idle 2-core box
    python benchmarks/performance_report.py --only scoring labels
    python benchmarks/performance_report.py --render-only       # rebuild the page from the stored JSON
    python benchmarks/performance_report.py --smoke --json-dir /tmp/p --page /tmp/p/page.md   # seconds (tests)
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import shutil
import subprocess
import sys
from importlib import metadata
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
BENCHMARKS = ("scoring", "labels", "overhead")


def cpu_model() -> str:
    """The CPU model name from ``/proc/cpuinfo`` (or ``platform.processor()``)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine() -> str:
    """CPU model, logical CPUs and OS of this machine, as the page names it."""
    return f"{cpu_model()}, {os.cpu_count()} logical CPUs, {platform.system()} {platform.machine()}"


def load_average() -> float:
    """The 1-minute load average (``nan`` where the OS has none)."""
    try:
        return os.getloadavg()[0]
    except OSError:
        return float("nan")


def commands(smoke: bool) -> dict[str, list[tuple[str, list[str], bool]]]:
    """Per benchmark: ``(key, arguments, pin to one core)`` of each run."""
    if smoke:
        return {
            "scoring": [("scoring_all", ["--smoke"], False)],
            "labels": [("labels", ["--smoke"], True)],
            "overhead": [("overhead", ["--smoke"], True)],
        }
    return {
        "scoring": [
            ("scoring_all", ["--n-states", "8192", "--repeats", "5"], False),
            ("scoring_one", ["--n-states", "8192", "--repeats", "5", "--threads", "1"], False),
        ],
        "labels": [("labels", ["--episodes", "20"], True)],
        "overhead": [("overhead", ["--episodes", "400", "--arms", "her", "cai", "cai-fast"], True)],
    }


SCRIPTS = {"scoring": "bench_scoring.py", "labels": "bench_labels.py", "overhead": "bench_overhead.py"}


def run_benchmark(name: str, key: str, arguments: list[str], pin: bool, json_dir: Path) -> dict[str, Any]:
    """Run one benchmark process; return its JSON plus the command line, wall time and load averages."""
    out = json_dir / f"{key}.json"
    command = [sys.executable, str(HERE / SCRIPTS[name]), *arguments, "--json", str(out)]
    if pin and shutil.which("taskset"):
        command = ["taskset", "-c", "0", *command]
    env = dict(os.environ)
    if pin:
        env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    load_before = load_average()
    start = datetime.datetime.now()
    print(f"[{start:%H:%M:%S}] {' '.join(command)}", flush=True)
    subprocess.run(command, check=True, env=env)
    wall = (datetime.datetime.now() - start).total_seconds()
    data = json.loads(out.read_text())
    printable = ["python" if part == sys.executable else part for part in command if not part.startswith(str(json_dir))]
    data["_run"] = {
        "command": " ".join(p.replace(str(HERE.parent) + "/", "") for p in printable if p != "--json"),
        "wall_s": wall,
        "load_before": load_before,
        "load_after": load_average(),
        "date": f"{start:%Y-%m-%d %H:%M}",
        "machine": machine(),
        "versions": versions(),
    }
    out.write_text(json.dumps(data, indent=1))
    return data


def versions() -> str:
    """Versions of the packages the figures depend on."""
    parts = [f"Python {platform.python_version()}"]
    for package in ("torch", "stable-baselines3", "mujoco", "gymnasium-robotics", "numpy"):
        try:
            parts.append(f"{package} {metadata.version(package)}")
        except metadata.PackageNotFoundError:
            parts.append(f"{package} (not installed)")
    return ", ".join(parts)


def _run_line(data: dict[str, Any]) -> str:
    run = data["_run"]
    return (
        f"`{run['command']}` — {run['date']}, {run['wall_s']:.0f} s, load average {run['load_before']:.2f} before / "
        f"{run['load_after']:.2f} after; {run.get('machine', 'machine not recorded')}"
        + (f"; {run['versions']}" if "versions" in run else "")
    )


def scoring_section(runs: dict[str, dict[str, Any]]) -> list[str]:
    lines = ["## Scoring", "", "Target: ≥ 75 % of the same-FLOP matmul throughput (all cores).", ""]
    lines += [
        "With several threads the scorer runs whole chunks side by side (one torch thread each) and the matmul "
        "baseline is the faster of chunk threads and torch's intra-op threads; the last two columns give both ways.",
        "",
        "| threads | obs_dim | scorer states/s | matmul states/s (GFLOP/s) | achieved / matmul | 500k transitions "
        "| chunk threads: scorer / matmul | intra-op threads: scorer / matmul |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for key in ("scoring_all", "scoring_one"):
        if key not in runs:
            continue
        for r in runs[key]["results"]:
            if "matmul_chunk_threads_states_per_s" in r:
                chunk_cells = f"{r['scorer_states_per_s']:,.0f} / {r['matmul_chunk_threads_states_per_s']:,.0f}"
                intra_cells = f"{r['scorer_intra_op_states_per_s']:,.0f} / {r['matmul_intra_op_states_per_s']:,.0f}"
            else:
                chunk_cells = intra_cells = "–"
            lines.append(
                f"| {runs[key]['threads']} | {r['obs_dim']} | {r['scorer_states_per_s']:,.0f} | "
                f"{r['matmul_states_per_s']:,.0f} ({r['matmul_gflops']:.0f}) | {r['ratio']:.1%} | "
                f"{r['seconds_per_500k']:.0f} s | {chunk_cells} | {intra_cells} |"
            )
    lines.append("")
    lines += [f"- {_run_line(runs[key])}" for key in ("scoring_all", "scoring_one") if key in runs]
    return [*lines, ""]


def labels_section(data: dict[str, Any]) -> list[str]:
    lines = ["## Labelling", "", "Target: ≤ 10 ms per labelled step on one core. CPU time of the benchmark thread.", ""]
    lines += [
        "| env | plain step ms (median) | labelled step ms (median / mean) | mean labelled / plain | "
        "without cut-off ms (mean) | probe steps per labelled step (without cut-off) | positives | screened |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for env_id, r in data["results"].items():
        lines.append(
            f"| {env_id} | {r['plain_cpu_ms']:.2f} | {r['label_cpu_ms']:.2f} / **{r['label_cpu_mean_ms']:.2f}** | "
            f"{r['label_cpu_mean_ms'] / r['plain_cpu_ms']:.1f}× | {r['uncut_cpu_mean_ms']:.2f} | "
            f"{r['probe_substeps_per_step']:.2f} ({r['uncut_substeps_per_step']:.2f}) | "
            f"{r['positive_rate']:.2%} | {r['screened']:.1%} |"
        )
    return [*lines, "", f"- {_run_line(data)}", ""]


def overhead_section(data: dict[str, Any]) -> list[str]:
    lines = ["## Training overhead", "", "Target: ≤ 1.3× plain DDPG + HER (at equal sample efficiency). One core.", ""]
    lines += [
        "| arm | episodes | mean s / episode | median s / episode | process CPU s | agent updates s | model training s | "
        "rescoring s | other s | mean ratio | median ratio | CPU ratio | s per agent update vs her | "
        "mean ratio on her's clock |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    ratios = data.get("ratios", {})
    for arm in ["her", *ratios]:
        r, ratio = data[arm], ratios.get(arm)
        ratio_cells = (
            f"{ratio['mean']:.2f}× | {ratio['median']:.2f}× | {ratio['cpu']:.2f}× | "
            f"{ratio.get('host_speed_factor', float('nan')):.2f} | **{ratio.get('mean_on_her_clock', float('nan')):.2f}×**"
            if ratio
            else "1 | 1 | 1 | 1 | 1"
        )
        lines.append(
            f"| {arm} | {r['episodes']} | {r['mean_episode_seconds']:.3f} | {r['median_episode_seconds']:.3f} | "
            f"{r['cpu_seconds']:.0f} | {r['agent_update_seconds']:.0f} | {r['model_train_seconds']:.0f} | "
            f"{r['rescore_seconds']:.0f} | {r['other_seconds']:.0f} | {ratio_cells} |"
        )
    projection = data.get("projection")
    if projection:
        lines += [
            "",
            f"Projected over a whole run of {projection['budget_episodes']:,} episodes from the unit costs measured above "
            "(seconds per agent update, per env episode, per model minibatch, per rescored transition, each arm put on "
            "the her arm's clock by its seconds per agent update; the schedule's rounds and buffer sizes; "
            "`project_full_budget` in `bench_overhead.py`):",
            "",
            "| arm | hours | agent updates h | model training h | rescoring h | other h | ratio to her |",
            "|---|---|---|---|---|---|---|",
        ]
        for arm, p in projection["arms"].items():
            lines.append(
                f"| {arm} | {p['total_s'] / 3600:.1f} | {p['agent_s'] / 3600:.1f} | {p['model_s'] / 3600:.1f} | "
                f"{p['rescore_s'] / 3600:.1f} | {p['other_s'] / 3600:.1f} | **{p['ratio']:.2f}×** |"
            )
    return [*lines, "", f"- {_run_line(data)}", ""]


def render(json_dir: Path, page: Path) -> None:
    """Write the page from the JSON files found in ``json_dir``."""
    runs = {path.stem: json.loads(path.read_text()) for path in sorted(json_dir.glob("*.json"))}
    if not runs:
        raise SystemExit(f"no benchmark results in {json_dir}: run without --render-only first")
    lines = [
        "# Performance: measured",
        "",
        "Generated by `python benchmarks/performance_report.py` — do not edit by hand; what the benchmarks measure and how",
        "to read them is on the [performance page](performance.md).",
        "",
        "Each command line below names the machine it ran on (benchmarks run at different times may come from",
        f"different machines). Rendered on {machine()}; {versions()}.",
        "",
    ]
    if "scoring_all" in runs or "scoring_one" in runs:
        lines += scoring_section(runs)
    if "labels" in runs:
        lines += labels_section(runs["labels"])
    if "overhead" in runs:
        lines += overhead_section(runs["overhead"])
    page.parent.mkdir(parents=True, exist_ok=True)
    page.write_text("\n".join(lines).rstrip() + "\n")
    print(f"wrote {page}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", nargs="+", choices=BENCHMARKS, default=list(BENCHMARKS))
    parser.add_argument("--json-dir", type=Path, default=HERE.parent / "results" / "performance")
    parser.add_argument("--page", type=Path, default=HERE.parent / "docs" / "performance_results.md")
    parser.add_argument("--render-only", action="store_true", help="only rebuild the page from the stored JSON")
    parser.add_argument("--smoke", action="store_true", help="each benchmark's smoke size (seconds)")
    args = parser.parse_args(argv)
    args.json_dir.mkdir(parents=True, exist_ok=True)
    if not args.render_only:
        plan = commands(args.smoke)
        for name in args.only:
            for key, arguments, pin in plan[name]:
                run_benchmark(name, key, arguments, pin, args.json_dir)
    render(args.json_dir, args.page)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
