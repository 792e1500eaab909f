"""First crossings of a success threshold beside the crossings that hold, per run and per arm of sample-efficiency studies.

A single evaluation of 100 test episodes at or above 50 % can be noise: the next one may fall back below. For every
run this script reports, beside the first evaluation at or above each threshold (``common.episodes_to_reach``), the
first episode from which the success rate *stays* at or above it for ``--evaluations`` (3) evaluations in a row
(``common.episodes_to_stay``), and whether the run ended before its budget and why, as far as its files tell:

- ``budget``: it reached the ``episodes`` of its ``config.yaml``;
- ``stop_at_success``: its ``config.yaml`` sets ``eval.stop_at_success`` and its last ``eval.stop_consecutive``
  evaluations reached it (the runner ends such a run there), or its ``state.json`` marks the stop;
- ``stopped``: it ended earlier for a reason its files do not record (stopped by hand, a sitting's end, ...);
- ``unknown``: no ``config.yaml`` (rows from a success CSV), so the budget is not known.

A "stays from" cell is ``–`` when no run of evaluations held; ``– (stopped at N)`` when the run ended while the
success rate was at or above the threshold but fewer than ``--evaluations`` evaluations after it got there (the run
cannot show whether it holds); ``– (not held by N)`` when it crossed and fell back below. Per arm, the median over
the seeds; a seed that did not get there enters as its lower bound (the start of a streak cut off by the run's end,
else its last evaluated episode), and a median that depends on such a seed is written ``≥ N``.

Inputs are study directories (``runs/<ENV>_<ARM>_s<SEED>/results.csv`` and ``config.yaml``; any folder below with
a ``results.csv`` counts), single run directories, or success CSVs of ``sample_efficiency.py`` (``preset, seed,
episode, success``: runs whose folders are gone)::

    python benchmarks/crossings.py results/sample_efficiency_pickandplace
    python benchmarks/crossings.py results/sample_efficiency_paper_ddpg results/sample_efficiency_fast_seeds \\
        --env FetchPush-v4 --json /tmp/fetchpush_crossings.json
    python benchmarks/crossings.py results/sample_efficiency/OneDSlide-v0_success.csv --env OneDSlide-v0
    python benchmarks/crossings.py results/default_run/runs results/default_run/screening  # sb3-cai train --run-name s0

``--budget N`` compares arms at one budget: every run is read up to episode ``N`` (a run that got past it "was cut at
the common budget"; one that ended earlier says where, "stopped at 4,600 of 7,000"), e.g. the replay baselines and
the paper's procedure at 7,000 episodes, the shortest run among them::

    python benchmarks/crossings.py results/sample_efficiency_pickandplace results/replay_baselines_pickandplace \
        results/paper_procedure_pickandplace --env FetchPickAndPlace-v4 --budget 7000
"""

from __future__ import annotations

import argparse
import csv
import json
import re
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from common import episodes_to_reach, episodes_to_stay, marked_stopped_at_success, reached_stop_at_success

#: ``<ENV>_<ARM>_s<SEED>``: the env id has no underscore (a ``module:`` prefix is not part of the folder name).
RUN_NAME = re.compile(r"^(?P<env>[^_]+)_(?P<arm>.+)_s(?P<seed>\d+)$")
#: ``<ENV>_success.csv`` of ``sample_efficiency.py``.
SUCCESS_CSV = re.compile(r"^(?P<env>.+)_success\.csv$")


@dataclass
class Run:
    """One run's evaluations and what its files say about its budget.

    :param env: Env id (as in the folder name).
    :param arm: Preset or arm name.
    :param seed: Seed.
    :param rows: ``{"episode", "success_rate"}`` per evaluation, in order.
    :param source: Where the rows came from.
    :param budget: ``episodes`` of its ``config.yaml`` (``None``: not known).
    :param stop_at_success: ``eval.stop_at_success`` of its ``config.yaml``.
    :param stop_consecutive: ``eval.stop_consecutive`` of its ``config.yaml``.
    :param marked_stopped: Its checkpoint's ``state.json`` marks a stop at success.
    :param cut_at_budget: Set by :func:`cut_at` on a run that went past a common budget: that budget.
    """

    env: str
    arm: str
    seed: int
    rows: list[dict[str, float]]
    source: str
    budget: int | None = None
    stop_at_success: float | None = None
    stop_consecutive: int = 1
    marked_stopped: bool = False
    cut_at_budget: int | None = None

    @property
    def last_episode(self) -> int:
        """The last evaluated training episode."""
        return int(self.rows[-1]["episode"])

    def end(self) -> tuple[str, str]:
        """``(kind, text)``: why the run ended where it did (see the module docstring)."""
        if self.cut_at_budget is not None:
            return "budget", f"cut at the common budget of {self.cut_at_budget:,}"
        if self.budget is None:
            return "unknown", f"stopped at {self.last_episode:,} (budget not recorded)"
        if self.last_episode == self.budget:
            return "budget", f"ran its budget of {self.budget:,}"
        if self.last_episode > self.budget:
            # A run resumed with a larger --episodes keeps the config.yaml it was started with.
            return "budget", f"ran to {self.last_episode:,} (its config.yaml says {self.budget:,})"
        stopped = self.stop_at_success is not None and (
            self.marked_stopped or reached_stop_at_success(self.rows, self.stop_at_success, self.stop_consecutive)
        )
        if stopped:
            return (
                "stop_at_success",
                f"stopped at {self.last_episode:,} of {self.budget:,}: eval.stop_at_success={self.stop_at_success:g}",
            )
        return "stopped", f"stopped at {self.last_episode:,} of {self.budget:,}"


@dataclass
class Crossing:
    """A run's first crossing of one threshold and the episode from which it holds.

    :param threshold: Success rate in [0, 1].
    :param first: First evaluated episode at or above it (``None``: never).
    :param stays: First episode from which ``evaluations`` evaluations in a row are at or above it (``None``: none).
    :param status: ``held``, ``never`` (not reached), ``open`` (the run ended inside a streak shorter than
        ``evaluations``) or ``not_held`` (crossed and fell back).
    :param lower_bound: For a run that did not hold: the earliest episode the hold could start at if the run went on
        (the open streak's start, else the last evaluated episode).
    :param last_episode: The run's last evaluated episode.
    """

    threshold: float
    first: int | None
    stays: int | None
    status: str
    lower_bound: int | None = None
    last_episode: int | None = None


@dataclass
class RunReport:
    """What :func:`report_run` finds for one run."""

    env: str
    arm: str
    seed: int
    last_episode: int
    budget: int | None
    end: str
    end_text: str
    last_success: float = float("nan")
    crossings: list[Crossing] = field(default_factory=list)


def cut_at(run: Run, budget: int) -> Run:
    """The run as if it had been given ``budget`` episodes: its evaluations after that episode are dropped.

    A run that got past ``budget`` counts as having run its budget; one that ended earlier keeps the reason it ended
    there, now read against ``budget`` ("stopped at 4,600 of 7,000"), so that arms compare at one budget.

    :param run: The run.
    :param budget: The common budget in episodes.
    """
    rows = [row for row in run.rows if row["episode"] <= budget]
    if not rows:
        raise SystemExit(f"{run.source}: {run.arm} seed {run.seed} has no evaluation at or before --budget {budget:,}")
    if run.last_episode >= budget:
        return replace(run, rows=rows, budget=budget, cut_at_budget=budget)
    return replace(run, rows=rows, budget=min(run.budget or budget, budget))


def crossing(rows: list[dict[str, float]], threshold: float, evaluations: int) -> Crossing:
    """First crossing and hold of ``threshold`` in ``rows`` (see :class:`Crossing`).

    :param rows: A run's evaluations, in order.
    :param threshold: Success rate in [0, 1].
    :param evaluations: Evaluations in a row that make a crossing hold.
    """
    first = episodes_to_reach(rows, threshold)
    stays = episodes_to_stay(rows, threshold, evaluations)
    last = int(rows[-1]["episode"])
    if stays is not None:
        return Crossing(threshold, int(first) if first is not None else None, int(stays), "held", None, last)
    if first is None:
        return Crossing(threshold, None, None, "never", last, last)
    streak = 0
    for row in reversed(rows):
        if row["success_rate"] < threshold:
            break
        streak += 1
    if streak > 0:
        return Crossing(threshold, int(first), None, "open", int(rows[-streak]["episode"]), last)
    return Crossing(threshold, int(first), None, "not_held", last, last)


def report_run(run: Run, thresholds: tuple[float, ...], evaluations: int) -> RunReport:
    """Crossings of every threshold and how the run ended.

    :param run: The run.
    :param thresholds: Success rates in [0, 1].
    :param evaluations: Evaluations in a row that make a crossing hold.
    """
    kind, text = run.end()
    return RunReport(
        run.env,
        run.arm,
        run.seed,
        run.last_episode,
        run.budget,
        kind,
        text,
        float(run.rows[-1]["success_rate"]),
        [crossing(run.rows, threshold, evaluations) for threshold in thresholds],
    )


def _read_results(path: Path) -> list[dict[str, float]]:
    with path.open(newline="") as handle:
        reader = csv.DictReader(handle)
        if reader.fieldnames is None or not {"episode", "success_rate"} <= set(reader.fieldnames):
            raise SystemExit(f"{path}: expected the columns episode and success_rate; got {reader.fieldnames}")
        rows = [{"episode": float(row["episode"]), "success_rate": float(row["success_rate"])} for row in reader]
    return sorted(rows, key=lambda row: row["episode"])


def read_run_dir(run_dir: Path) -> Run | None:
    """A run folder with ``results.csv`` (``None`` without evaluations).

    The env, arm and seed come from the folder name ``<ENV>_<ARM>_s<SEED>`` (the runner's); a folder named otherwise
    (``s0`` of ``sb3-cai train --run-name s0``) takes the env and seed from its ``config.yaml`` and the arm from the
    folder above it, or the preset when that folder is ``runs``.

    :param run_dir: The run folder.
    """
    results = run_dir / "results.csv"
    if not results.is_file():
        return None
    rows = _read_results(results)
    if not rows:
        return None
    config_path = run_dir / "config.yaml"
    config = (yaml.safe_load(config_path.read_text()) or {}) if config_path.is_file() else {}
    match = RUN_NAME.match(run_dir.name)
    if match is not None:
        run = Run(match["env"], match["arm"], int(match["seed"]), rows, str(run_dir))
    elif {"env", "seed"} <= set(config):
        arm = str(config.get("preset")) if run_dir.parent.name == "runs" else run_dir.parent.name
        run = Run(str(config["env"]).split(":")[-1], arm, int(config["seed"]), rows, str(run_dir))
    else:
        return None
    if config:
        evaluation = config.get("eval", {}) or {}
        run.budget = int(config["episodes"]) if config.get("episodes") is not None else None
        run.stop_at_success = evaluation.get("stop_at_success")
        run.stop_consecutive = int(evaluation.get("stop_consecutive", 1))
    run.marked_stopped = marked_stopped_at_success(run_dir)
    return run


def read_success_csv(path: Path) -> list[Run]:
    """The runs of a success CSV of ``sample_efficiency.py`` (columns ``preset, seed, episode, success``).

    :param path: ``<ENV>_success.csv``.
    """
    match = SUCCESS_CSV.match(path.name)
    env = match["env"] if match is not None else path.stem
    runs: dict[tuple[str, int], list[dict[str, float]]] = {}
    with path.open(newline="") as handle:
        reader = csv.DictReader(handle)
        if reader.fieldnames is None or not {"preset", "seed", "episode", "success"} <= set(reader.fieldnames):
            raise SystemExit(f"{path}: expected the columns preset, seed, episode, success; got {reader.fieldnames}")
        for row in reader:
            key = (row["preset"], int(row["seed"]))
            runs.setdefault(key, []).append({"episode": float(row["episode"]), "success_rate": float(row["success"])})
    return [Run(env, arm, seed, sorted(rows, key=lambda row: row["episode"]), str(path)) for (arm, seed), rows in runs.items()]


def read_source(path: Path) -> list[Run]:
    """The runs of a study directory, a run directory or a success CSV.

    :param path: A directory (every folder below it with a ``results.csv`` is a run) or a success CSV.
    """
    if path.is_file():
        return read_success_csv(path)
    if not path.is_dir():
        raise SystemExit(f"{path}: no such file or directory")
    run_dirs = sorted({results.parent for results in path.rglob("results.csv")})
    runs = [run for run_dir in run_dirs if (run := read_run_dir(run_dir)) is not None]
    if not runs:
        raise SystemExit(f"{path}: no run folders with a results.csv")
    return runs


def collect(
    sources: list[Path],
    relabel: dict[tuple[str, str], str] | None = None,
    env: str | None = None,
    arms: list[str] | None = None,
) -> list[Run]:
    """The runs of several sources; the same (env, arm, seed) twice is an error unless relabelled.

    :param sources: Study directories, run directories or success CSVs.
    :param relabel: ``(source, arm) -> new arm name`` (``source`` as given in ``sources``).
    :param env: Keep only this env (a ``module:`` prefix is dropped).
    :param arms: Keep only these arms (after relabelling), in this order.
    """
    relabel = relabel or {}
    unknown = {source for source, _ in relabel} - {str(path) for path in sources}
    if unknown:
        raise SystemExit(f"--relabel names sources that are not among the inputs: {sorted(unknown)}")
    env = env.split(":")[-1] if env is not None else None
    seen: dict[tuple[str, str, int], str] = {}
    runs: list[Run] = []
    for path in sources:
        for run in read_source(path):
            run.arm = relabel.get((str(path), run.arm), run.arm)
            if env is not None and run.env != env:
                continue
            if arms is not None and run.arm not in arms:
                continue
            key = (run.env, run.arm, run.seed)
            if key in seen:
                raise SystemExit(
                    f"{run.env} {run.arm} seed {run.seed} is in both {seen[key]} and {run.source}; "
                    "give one of them another name with --relabel"
                )
            seen[key] = run.source
            runs.append(run)
    order = {arm: index for index, arm in enumerate(arms or [])}
    return sorted(runs, key=lambda run: (run.env, order.get(run.arm, len(order)), run.arm, run.seed))


def median_cell(values: list[tuple[int, bool]]) -> str:
    """The median over seeds of ``(episode, reached)`` pairs; an unreached seed enters as its lower bound.

    The median of the lower bounds is a lower bound of the median; it is the median itself when putting every
    unreached seed at infinity gives the same value.

    :param values: Per seed the episode (or, not reached, the lower bound) and whether it was reached.
    :return: ``"4,000"``, or ``"≥ 4,000"`` when the median depends on seeds that did not get there, ``"–"`` if empty.
    """
    if not values:
        return "–"
    lower = float(np.median([episode for episode, _ in values]))
    upper = float(np.median([episode if reached else np.inf for episode, reached in values]))
    text = f"{lower:,.0f}"
    return text if upper == lower else f"≥ {text}"


def crossing_cell(item: Crossing, kind: str) -> str:
    """A "first" or "stays" cell of a run table.

    :param item: The run's crossing.
    :param kind: ``"first"`` or ``"stays"``.
    """
    if kind == "first":
        return f"{item.first:,}" if item.first is not None else "–"
    if item.status == "held":
        return f"{item.stays:,}"
    if item.status == "open":
        return f"– (stopped at {item.last_episode:,})"
    if item.status == "not_held":
        return f"– (not held by {item.last_episode:,})"
    return "–"


def _percent(threshold: float) -> str:
    return f"{threshold * 100:g} %"


def run_table(reports: list[RunReport], thresholds: tuple[float, ...], evaluations: int) -> str:
    """Markdown table, one row per run."""
    heads = []
    for threshold in thresholds:
        heads += [f"first ≥ {_percent(threshold)}", f"stays ≥ {_percent(threshold)} from ({evaluations} evaluations)"]
    lines = [
        "| env | arm | seed | last evaluated | success there | " + " | ".join(heads) + " | ended |",
        "|---|---|---|---|---|" + "---|" * len(heads) + "---|",
    ]
    for report in reports:
        cells = []
        for item in report.crossings:
            cells += [crossing_cell(item, "first"), crossing_cell(item, "stays")]
        lines.append(
            f"| {report.env} | {report.arm} | {report.seed} | {report.last_episode:,} | {report.last_success:.2f} | "
            + " | ".join(cells)
            + f" | {report.end_text} |"
        )
    return "\n".join(lines) + "\n"


def arm_summaries(reports: list[RunReport]) -> list[dict[str, Any]]:
    """Per (env, arm): the seeds, medians of every crossing and the runs that ended before their budget."""
    groups: dict[tuple[str, str], list[RunReport]] = {}
    for report in reports:
        groups.setdefault((report.env, report.arm), []).append(report)
    summaries = []
    for (env, arm), members in groups.items():
        medians = []
        for index, threshold in enumerate(members[0].crossings):
            items = [member.crossings[index] for member in members]
            first = [(c.first, True) if c.first is not None else (int(c.lower_bound or 0), False) for c in items]
            stays = [(c.stays, True) if c.stays is not None else (int(c.lower_bound or 0), False) for c in items]
            medians.append({"threshold": threshold.threshold, "first": median_cell(first), "stays": median_cell(stays)})
        early = [f"s{m.seed}: {m.end_text}" for m in members if m.end != "budget"]
        summaries.append({"env": env, "arm": arm, "seeds": [m.seed for m in members], "medians": medians, "early": early})
    return summaries


def arm_table(reports: list[RunReport], thresholds: tuple[float, ...], evaluations: int) -> str:
    """Markdown table, one row per (env, arm): medians over the seeds."""
    heads = []
    for threshold in thresholds:
        heads += [f"first ≥ {_percent(threshold)}", f"stays ≥ {_percent(threshold)} from"]
    lines = [
        f"| env | arm | seeds | {' | '.join(heads)} | ended before the budget |",
        "|---|---|---|" + "---|" * len(heads) + "---|",
    ]
    for summary in arm_summaries(reports):
        cells = []
        for median in summary["medians"]:
            cells += [median["first"], median["stays"]]
        early = "; ".join(summary["early"]) or "–"
        seeds = ", ".join(str(seed) for seed in summary["seeds"])
        lines.append(f"| {summary['env']} | {summary['arm']} | {seeds} | {' | '.join(cells)} | {early} |")
    return (
        "\n".join(lines)
        + f"\n\nMedians over the seeds; stays: {evaluations} evaluations in a row; ≥: the median depends on seeds that"
        " did not get there (each such seed entered as its lower bound).\n"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("sources", type=Path, nargs="+", help="study directories, run directories or success CSVs")
    parser.add_argument("--env", help="only this env id")
    parser.add_argument("--arms", nargs="+", help="only these arms, in this order")
    parser.add_argument(
        "--relabel",
        nargs=3,
        action="append",
        default=[],
        metavar=("SOURCE", "ARM", "NAME"),
        help="call ARM's runs of SOURCE NAME (the same arm and seed in two studies)",
    )
    parser.add_argument("--thresholds", type=float, nargs="+", default=[0.5, 0.8])
    parser.add_argument("--evaluations", type=int, default=3, help="evaluations in a row that make a crossing hold")
    parser.add_argument(
        "--budget",
        type=int,
        help="compare at this common budget: every run read up to this episode (runs that ended earlier say so)",
    )
    parser.add_argument("--json", type=Path, help="also write the per-run and per-arm figures here")
    args = parser.parse_args(argv)
    if args.evaluations < 1 or not all(0.0 <= t <= 1.0 for t in args.thresholds):
        raise SystemExit("--evaluations must be >= 1 and every threshold in [0, 1]")
    if args.budget is not None and args.budget < 1:
        raise SystemExit(f"--budget must be a positive number of episodes, got {args.budget}")
    thresholds = tuple(args.thresholds)
    runs = collect(args.sources, {(s, a): n for s, a, n in args.relabel}, args.env, args.arms)
    if not runs:
        raise SystemExit("no runs left after --env / --arms")
    if args.budget is not None:
        runs = [cut_at(run, args.budget) for run in runs]
    reports = [report_run(run, thresholds, args.evaluations) for run in runs]
    print(run_table(reports, thresholds, args.evaluations))
    print(arm_table(reports, thresholds, args.evaluations))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        payload = {
            "evaluations": args.evaluations,
            "budget": args.budget,
            "runs": [asdict(report) for report in reports],
            "arms": arm_summaries(reports),
        }
        args.json.write_text(json.dumps(payload, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
