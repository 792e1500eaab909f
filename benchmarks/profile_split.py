"""Where a run's time goes: sampled stacks of whole ``sb3-cai train`` runs, split into the agent's work and CAI's.

The pipelined rounds move a round's model training and rescoring out of the agent's process; what they can gain
depends on how much of a CAI run is the agent's own work (env steps, the actor and critic updates, replay sampling,
active actions, the bonus, scoring new episodes) next to HER's. This script runs each preset once under
`py-spy <https://github.com/benfred/py-spy>`_ (``py-spy record --format raw``, a sampling profiler that reads the
process from outside, pausing it briefly for each sample), sorts every sampled stack of the main thread into one category by
the frames it contains (the first matching category in :data:`CATEGORIES`), and prints the seconds and shares of
each, with every run's ``learn()`` and its agent's side (``learn()`` without the model rounds and the waits for
the round worker) against the first run's (HER's) ``learn()``. Start-up (imports, building the agent) and other
threads are reported apart and left out.

    pip install py-spy
    python benchmarks/profile_split.py --env FetchPickAndPlace-v4 --presets her cai-all-es cai-all-es-pipe \\
        --episodes 500 --set "cai.schedule=[[0, 300, 0.0]]" --json results/performance/profile_split.json

Small rounds (``cai.schedule``) keep the run short; the agent's side does not depend on the rounds' size, and the
rounds' own cost is measured by ``bench_round_devices.py``. Sampled seconds are wall clock: run it on an idle
machine, or read only the shares and ratios. Each run's wall clock per training episode (from 50 episodes after its
warm-up on, model rounds included) comes from its TensorBoard ``rollout/`` dumps. ``--from-raw NAME=FILE ...``
splits existing raw files instead (with the runs of ``--out/runs/NAME`` where they exist).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path
from typing import Any

import yaml
from common import read_scalars
from performance_report import machine

#: ``(category, frame markers)``: a stack belongs to the first category one of whose markers is in one of its frames.
#: Order matters: a model round runs inside a callback inside ``learn()``, the bonus inside replay sampling inside
#: the agent's update; with ``cai.pipeline`` a round is only sent (its work is in the worker, another process) and
#: handed over, with a wait for the worker if it has not finished.
CATEGORIES: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("waiting for the worker", ("PipelinedRounds.collect ",)),
    ("round hand-over", ("CAIModelTrainingCallback._hand_over ",)),
    ("sending a round to the worker", ("CAIModelTrainingCallback._start_round ",)),
    ("model rounds", ("CAIModelTrainingCallback.train_round ",)),
    ("active exploration", ("ActiveExplorationCallback._override",)),
    ("bonus", ("CAIBonusWrapper.",)),
    ("replay sampling", ("ReplayBuffer.sample ", "ReplayBuffer.sample(")),
    ("actor and critic updates", ("TD3.train ",)),
    ("policy action", ("OffPolicyAlgorithm._sample_action ",)),
    ("env step", ("VecEnv.step ",)),
    ("storing transitions (CAI: scoring new episodes)", ("OffPolicyAlgorithm._store_transition ",)),
)
#: The frame of the training loop: stacks of the main thread without it are start-up or shut-down.
LEARN_FRAME = "OffPolicyAlgorithm.learn "
#: Categories that are CAI's model work (or the wait for it), not the agent's.
MODEL_CATEGORIES = ("model rounds", "waiting for the worker")


def classify(stack: str) -> str:
    """The category of one sampled stack (frames joined by ``;``, outermost first, as py-spy's raw format writes).

    :param stack: The stack.
    :return: A category of :data:`CATEGORIES`, ``"other (in learn)"``, ``"start-up and shut-down"`` or
        ``"other threads"``.
    """
    frames = stack.split(";")
    if frames[0].startswith("_bootstrap "):  # threading.Thread's entry: TensorBoard's writer, torch's, ...
        return "other threads"
    if not any(LEARN_FRAME in frame for frame in frames):
        return "start-up and shut-down"
    for name, markers in CATEGORIES:
        if any(marker in frame for frame in frames for marker in markers):
            return name
    return "other (in learn)"


def split(raw: Path, rate: float) -> dict[str, Any]:
    """Seconds per category of a py-spy raw file.

    :param raw: ``py-spy record --format raw`` output: one ``stack count`` per line.
    :param rate: The sampling rate it was recorded at (samples per second).
    :raises ValueError: on a line that is not ``stack count``.
    """
    counts: Counter[str] = Counter()
    for number, line in enumerate(raw.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        stack, _, count = line.rpartition(" ")
        if not count.isdigit():
            raise ValueError(f"{raw}:{number}: expected 'stack count', got {line[:80]!r}")
        # An empty stack: a sample that found no Python frame (a thread starting or ending).
        counts[classify(stack) if stack.strip() else "other threads"] += int(count)
    seconds = {name: counts[name] / rate for name in [*(c for c, _ in CATEGORIES), "other (in learn)"]}
    learn_s = sum(seconds.values())
    model_s = sum(seconds[name] for name in MODEL_CATEGORIES)
    return {
        "learn_s": learn_s,
        "agent_side_s": learn_s - model_s,
        "seconds": seconds,
        "shares": {name: value / learn_s if learn_s else 0.0 for name, value in seconds.items()},
        "start_up_s": counts["start-up and shut-down"] / rate,
        "other_threads_s": counts["other threads"] / rate,
    }


def seconds_per_episode(run_dir: Path, after: int = 50) -> float | None:
    """Wall clock per training episode of a run from its TensorBoard ``rollout/`` dumps, from ``after`` episodes past
    its warm-up (``agent.warmup_episodes`` of its ``config.yaml``) on, model rounds included; ``None`` without a
    ``config.yaml`` or without two dumps there.

    :param run_dir: The run's folder (``config.yaml`` and ``tb/`` inside).
    :param after: Episodes past the warm-up before the window starts.
    """
    config_path = run_dir / "config.yaml"
    if not config_path.is_file():
        return None
    warmup = int((yaml.safe_load(config_path.read_text()) or {}).get("agent", {}).get("warmup_episodes", 0))
    tag = "rollout/ep_len_mean"
    steps = read_scalars(run_dir, (tag,), steps=True)[tag]
    lengths = read_scalars(run_dir, (tag,))[tag]
    if len(steps) < 2 or not len(lengths) or lengths[-1, 1] <= 0:
        return None
    episode_steps = lengths[-1, 1]
    window = steps[steps[:, 1] / episode_steps >= warmup + after]
    if len(window) < 2:
        return None
    first, last = window[0], window[-1]
    return float((last[0] - first[0]) / ((last[1] - first[1]) / episode_steps))


def compare(splits: dict[str, dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Every run's ``learn()`` and agent's side against the first run's ``learn()``.

    :param splits: Run name -> :func:`split`, the baseline first.
    """
    baseline = next(iter(splits.values()))["learn_s"]
    return {
        name: {"learn_vs_first": entry["learn_s"] / baseline, "agent_side_vs_first": entry["agent_side_s"] / baseline}
        for name, entry in splits.items()
    }


def table(splits: dict[str, dict[str, Any]]) -> str:
    """Markdown table: one column per run, seconds and shares per category, then the ratios."""
    names = list(splits)
    lines = ["| category | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for category in splits[names[0]]["seconds"]:
        cells = [f"{s['seconds'][category]:.1f} s ({100 * s['shares'][category]:.1f} %)" for s in splits.values()]
        lines.append(f"| {category} | " + " | ".join(cells) + " |")
    ratios = compare(splits)
    lines.append("| `learn()` | " + " | ".join(f"{s['learn_s']:.1f} s" for s in splits.values()) + " |")
    per_episode = [s.get("s_per_training_episode") for s in splits.values()]
    lines.append("| s per training episode | " + " | ".join("–" if v is None else f"{v:.3f}" for v in per_episode) + " |")
    lines.append("| `learn()` vs the first | " + " | ".join(f"{r['learn_vs_first']:.2f}×" for r in ratios.values()) + " |")
    lines.append(
        "| agent's side (without model rounds) vs the first | "
        + " | ".join(f"{r['agent_side_vs_first']:.2f}×" for r in ratios.values())
        + " |"
    )
    return "\n".join(lines) + "\n"


def record(preset: str, args: argparse.Namespace, out: Path) -> Path:
    """Run ``sb3-cai train --preset PRESET`` under ``py-spy record`` and return the raw file."""
    py_spy = shutil.which("py-spy")
    if py_spy is None:
        raise SystemExit("py-spy is not installed: pip install py-spy (or split existing files with --from-raw)")
    raw = out / f"{preset}.txt"
    command = [
        py_spy, "record", "--rate", str(args.rate), "--format", "raw", "--output", str(raw), "--",
        sys.executable, "-m", "sb3_cai", "train", "--preset", preset, "--env", args.env, "--seed", str(args.seed),
        "--episodes", str(args.episodes), "--log-dir", str(out / "runs"), "--run-name", preset,
        "--set", "progress_bar=false", "--set", "eval.n_episodes=0", "--set", f"torch_threads={args.threads}",
        "--set", f"checkpoint.every_episodes={args.episodes + 1}",
    ]  # fmt: skip
    for override in args.set:
        command += ["--set", override]
    print("$", " ".join(command), flush=True)
    subprocess.run(command, check=True)
    return raw


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="FetchPickAndPlace-v4")
    parser.add_argument("--presets", nargs="+", default=["her", "cai-all-es"], help="the first is the baseline")
    parser.add_argument("--episodes", type=int, default=500, help="per run, warm-up included")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads of each run")
    parser.add_argument("--rate", type=int, default=50, help="py-spy samples per second")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override for every run")
    parser.add_argument("--out", type=Path, default=Path("/tmp/profile_split"), help="raw files and run folders")
    parser.add_argument("--from-raw", nargs="+", metavar="NAME=FILE", help="split these raw files, run nothing")
    parser.add_argument("--json", type=Path, help="also write the split here")
    args = parser.parse_args(argv)
    if args.rate <= 0 or args.episodes < 1:
        raise SystemExit("--rate must be positive and --episodes at least 1")
    if args.from_raw:
        pairs = [item.partition("=") for item in args.from_raw]
        if any(not name or not path for name, _, path in pairs):
            raise SystemExit(f"--from-raw takes NAME=FILE pairs, got {args.from_raw}")
        raws = {name: Path(path) for name, _, path in pairs}
    else:
        args.out.mkdir(parents=True, exist_ok=True)
        raws = {preset: record(preset, args, args.out) for preset in args.presets}
    splits = {name: split(path, args.rate) for name, path in raws.items()}
    for name, entry in splits.items():  # recorded runs (or those of an earlier call with this --out)
        entry["s_per_training_episode"] = seconds_per_episode(args.out / "runs" / name)
    print(table(splits))
    if args.json is not None:
        payload = {
            "command": " ".join(sys.argv),
            "machine": machine(),
            "rate": args.rate,
            "runs": splits,
            "ratios": compare(splits),
        }
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(payload, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
