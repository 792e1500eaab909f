"""Kill a tiny run with SIGKILL at many moments, resume it, and compare it with the uninterrupted run.

Each trial starts ``python -m sb3_cai train`` (cai-all on OneDSlide-v0: 20 episodes, a checkpoint every 5, CAI rounds
from episode 10, VecNormalize, the replay buffer saved), kills it, then runs ``sb3-cai train --resume`` to the end.
Kills fall at every step of checkpoint writing (through the test hook ``SB3_CAI_KILL_AT_CHECKPOINT_STEP`` of
:mod:`sb3_cai.checkpoints`: after each part is half written, after it is written, after the manifest is half written
and written, after each rename of the commit) and at random times (SIGKILL from outside). Every outcome is one of

- **exact**: the resumed run (or, when the kill came after the last checkpoint, the run as it is) equals the
  uninterrupted run bit for bit: evaluation rows, every tensor of ``model.zip``, the replay buffer, the CAI model with
  its optimizer and generators, the normalization statistics, the random state and the counters;
- **refused**: the resume stopped with exit code 2 and one line saying that there is no checkpoint yet (the kill came
  before the first checkpoint was complete);
- **wrong**: anything else (a resume that differs, a traceback, or a refusal of a damaged checkpoint, which a kill
  must never leave). It must be 0.

    python benchmarks/kill_resume.py                           # every checkpoint step (70), 20 random-time kills
    python benchmarks/kill_resume.py --saves 2,4 --random 16   # every step of the 2nd and the last save (36), 16 random
    python benchmarks/kill_resume.py --smoke                   # 3 kills
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import json
import os
import pickle
import signal
import subprocess
import sys
import tempfile
import time
import zipfile
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

from sb3_cai.checkpoints import CHECKPOINT_DIR, KILL_AT_STEP_ENV, STEP_LOG_ENV

#: The tiny run: CAI rounds at episodes 10, 15, 20; evaluations at 10 and 20; checkpoints at 5, 10, 15 and 20.
EPISODES = 20
RUN_ARGS = [
    "--preset", "cai-all", "--env", "OneDSlide-v0", "--episodes", str(EPISODES), "--no-progress-bar",
    *[arg for item in [
        "agent.warmup_episodes=5", "agent.gradient_steps=2", "agent.batch_size=64", "agent.net_arch=[32, 32]",
        "cai.hidden_sizes=[32, 32]", "cai.schedule=[[0, 30, 0.0]]", "cai.first_round=10", "cai.train_every=5",
        "cai.n_actions=8", "cai.n_candidates=8", "cai.model_batch_size=128", "eval.every_episodes=10",
        "eval.n_episodes=2", "checkpoint.every_episodes=5", "torch_threads=1",
    ] for arg in ("--set", item)],
]  # fmt: skip
#: A refusal that a kill may cause: there is no (complete) checkpoint yet.
NO_CHECKPOINT = ("has no checkpoint to resume from", "is not a run directory")
RUN_NAME = "run"


def child_env(**extra: str) -> dict[str, str]:
    """The environment of a child run: one thread per library, so that runs are comparable bit for bit."""
    return {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", **extra}


def train_command(log_dir: Path, episodes: int = EPISODES) -> list[str]:
    """``python -m sb3_cai train`` of the tiny run into ``log_dir/run``.

    :param log_dir: The log dir.
    :param episodes: The budget.
    """
    args = [arg if arg != str(EPISODES) else str(episodes) for arg in RUN_ARGS]
    return [sys.executable, "-m", "sb3_cai", "train", *args, "--log-dir", str(log_dir), "--run-name", RUN_NAME]


def reference_run(work: Path, episodes: int = EPISODES, in_process: bool = False) -> dict[str, Any]:
    """The uninterrupted run, with the names of its checkpoint steps (in order) and its duration once started.

    :param work: A scratch folder.
    :param episodes: The budget.
    :param in_process: Run it in this process (faster; the same run bit for bit) instead of a child process.
    :return: ``{"run_dir", "episodes", "steps", "seconds", "snapshot"}``.
    """
    log = work / "steps.log"
    log.unlink(missing_ok=True)
    command = train_command(work / "reference", episodes)
    run_dir = work / "reference" / RUN_NAME
    if in_process:
        from sb3_cai import cli

        os.environ[STEP_LOG_ENV] = str(log)
        try:
            with contextlib.redirect_stdout(io.StringIO()):
                started = time.time()
                code = cli.main(command[3:])
        finally:
            del os.environ[STEP_LOG_ENV]
    else:
        process = subprocess.Popen(command, env=child_env(**{STEP_LOG_ENV: str(log)}), stdout=subprocess.DEVNULL)
        started = _wait_for_start(process, run_dir)
        code = process.wait()
    if code != 0:
        raise RuntimeError(f"the uninterrupted run failed (exit {code})")
    steps = [line.split(" ", 1)[1] for line in log.read_text().splitlines()]
    seconds = time.time() - started
    return {"run_dir": run_dir, "episodes": episodes, "steps": steps, "seconds": seconds, "snapshot": snapshot(run_dir)}


def _wait_for_start(process: subprocess.Popen[Any], run_dir: Path) -> float:
    """Wait until the run has written its configuration (the imports and checks are done); the time it did."""
    while not (run_dir / "config.yaml").exists() and process.poll() is None:
        time.sleep(0.01)
    return time.time()


def resume(run_dir: Path, in_process: bool = False) -> tuple[int, str]:
    """``sb3-cai train --resume run_dir``: its exit code and standard error.

    :param run_dir: The run directory.
    :param in_process: Call :func:`sb3_cai.cli.main` in this process (faster) instead of a child process.
    """
    argv = ["train", "--resume", str(run_dir), "--no-progress-bar"]
    if in_process:
        from sb3_cai import cli

        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            code = cli.main(argv)
        return code, err.getvalue()
    result = subprocess.run(
        [sys.executable, "-m", "sb3_cai", *argv], capture_output=True, text=True, env=child_env(), check=False
    )
    return result.returncode, result.stderr


def snapshot(run_dir: Path) -> dict[str, Any]:
    """What must be equal bit for bit between two runs: evaluation rows (without wall clock), every tensor of
    ``model.zip``, every array of the replay buffer, the CAI model's state (without its timers), the normalization
    statistics, the random state and the counters.

    :param run_dir: A run directory with a checkpoint.
    """
    checkpoint = run_dir / CHECKPOINT_DIR
    with open(run_dir / "results.csv") as handle:
        rows = [row[:4] for row in csv.reader(handle)]
    with zipfile.ZipFile(checkpoint / "model.zip") as archive:
        tensors = {
            name: th.load(io.BytesIO(archive.read(name)), weights_only=True)
            for name in archive.namelist()
            if name.endswith(".pth")
        }
    with open(checkpoint / "replay_buffer.pkl", "rb") as handle:
        buffer = pickle.load(handle)
    arrays = {key: value for key, value in vars(buffer).items() if isinstance(value, (np.ndarray, dict, int, float))}
    with open(checkpoint / "vecnormalize.pkl", "rb") as handle:
        norm = pickle.load(handle)
    statistics = {key: (rms.mean, rms.var, rms.count) for key, rms in norm.obs_rms.items()}
    cai = th.load(checkpoint / "cai_model.pt", weights_only=True)
    cai["counters"] = {key: value for key, value in cai["counters"].items() if not key.endswith("_seconds")}
    state = json.loads((checkpoint / "state.json").read_text())
    state.pop("saved_at")
    random_state = json.loads((checkpoint / "random_state.json").read_text())
    return {
        "results": rows,
        "model": tensors,
        "buffer": arrays,
        "norm": statistics,
        "cai": cai,
        "state": state,
        "random": random_state,
    }


def same(first: Any, second: Any) -> bool:
    """Exact equality of nested dicts, lists, tensors and arrays (NaN equals NaN; dtypes must agree).

    :param first: A value.
    :param second: Another.
    """
    if isinstance(first, dict) and isinstance(second, dict):
        return first.keys() == second.keys() and all(same(first[key], second[key]) for key in first)
    if isinstance(first, (list, tuple)) and isinstance(second, (list, tuple)):
        return len(first) == len(second) and all(same(a, b) for a, b in zip(first, second, strict=True))
    if isinstance(first, th.Tensor) and isinstance(second, th.Tensor):
        return first.dtype == second.dtype and first.shape == second.shape and bool(th.equal(first, second))
    if isinstance(first, np.ndarray) and isinstance(second, np.ndarray):
        return first.dtype == second.dtype and bool(np.array_equal(first, second, equal_nan=first.dtype.kind in "fc"))
    if isinstance(first, float) and isinstance(second, float) and np.isnan(first) and np.isnan(second):
        return True
    return type(first) is type(second) and bool(first == second)


def trial(
    work: Path,
    reference: dict[str, Any],
    step: int | None = None,
    delay: float | None = None,
    in_process_resume: bool = False,
) -> dict[str, Any]:
    """One kill and its resume.

    :param work: A fresh scratch folder for this trial.
    :param reference: :func:`reference_run`.
    :param step: Kill at this checkpoint step (1-based, see ``reference["steps"]``), by the process itself.
    :param delay: Kill this many seconds after the run has started (its configuration written), from outside.
    :param in_process_resume: Resume in this process (see :func:`resume`).
    :return: ``{"outcome": "exact" | "refused" | "wrong" | "not killed", "detail", "step" and "name" | "delay"}``.
    """
    extra = {KILL_AT_STEP_ENV: str(step)} if step is not None else {}
    process = subprocess.Popen(
        train_command(work, reference["episodes"]),
        env=child_env(**extra),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    run_dir = work / RUN_NAME
    if delay is not None:
        started = _wait_for_start(process, run_dir)
        with contextlib.suppress(subprocess.TimeoutExpired):
            process.wait(timeout=max(0.0, started + delay - time.time()))
        if process.poll() is None:
            process.send_signal(signal.SIGKILL)
    _, child_err = process.communicate()
    where: dict[str, Any] = {"step": step, "name": reference["steps"][step - 1]} if step is not None else {"delay": delay}
    if process.returncode == 0:  # the kill came too late (a random time after the end, a step it never reached)
        same_run = same(snapshot(run_dir), reference["snapshot"])
        return {"outcome": "not killed" if same_run else "wrong", "detail": "finished" if same_run else "differs", **where}
    if process.returncode != -signal.SIGKILL:
        return {"outcome": "wrong", "detail": f"the run failed (exit {process.returncode}): {child_err[-300:]}", **where}
    code, err = resume(run_dir, in_process=in_process_resume)
    # A clear refusal: exit 2 and one line "sb3-cai: error: ..." (warnings of libraries may come before it).
    last_line = err.strip().splitlines()[-1] if err.strip() else ""
    clear = code == 2 and "Traceback" not in err and last_line.startswith("sb3-cai: error: ")
    if clear and any(text in last_line for text in NO_CHECKPOINT):
        return {"outcome": "refused", "detail": last_line, **where}
    if code == 0 or (clear and "already trained" in last_line):
        equal = same(snapshot(run_dir), reference["snapshot"])
        detail = "resumed" if code == 0 else "complete before the kill"
        return {"outcome": "exact" if equal else "wrong", "detail": detail if equal else f"{detail}, but differs", **where}
    return {"outcome": "wrong", "detail": f"resume exit {code}: {err[-300:]}", **where}


def plan(reference: dict[str, Any], saves: list[int] | None = None, smoke: bool = False) -> list[int]:
    """The checkpoint steps to kill at: every step of the chosen saves (1-based; ``None``: all; in ``--smoke``: the
    half-written replay buffer of the second save and the manifest of the first)."""
    names = reference["steps"]
    if smoke:
        return [_nth(names, "replay_buffer.pkl half written", 2), _nth(names, "manifest.json written", 1)]
    save_of_step = np.cumsum([name == "folder made" for name in names])  # each save starts by making its folder
    return [step for step in range(1, len(names) + 1) if saves is None or save_of_step[step - 1] in saves]


def timed_run(work: Path, episodes: int = EPISODES) -> float:
    """Seconds an uninterrupted run takes from its start (configuration written) to its end, measured now: the times
    of the random kills are drawn over it, under the load they will meet.

    :param work: A fresh scratch folder.
    :param episodes: The budget.
    """
    process = subprocess.Popen(train_command(work, episodes), env=child_env(), stdout=subprocess.DEVNULL)
    started = _wait_for_start(process, work / RUN_NAME)
    if process.wait() != 0:
        raise RuntimeError(f"the uninterrupted run failed (exit {process.returncode})")
    return time.time() - started


def _nth(names: list[str], name: str, n: int) -> int:
    """The 1-based step number of the ``n``-th step called ``name``."""
    return [index + 1 for index, step in enumerate(names) if step == name][n - 1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--random", type=int, default=20, help="kills at random times (default 20)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random times")
    parser.add_argument("--out", type=Path, default=None, help="write the figures and every trial as JSON here")
    parser.add_argument("--episodes", type=int, default=EPISODES, help=f"the run's budget (default {EPISODES})")
    parser.add_argument("--saves", type=str, default=None, help="kill at the steps of these saves only, e.g. 2,4")
    parser.add_argument("--in-process-resume", action="store_true", help="resume in this process (faster)")
    parser.add_argument("--smoke", action="store_true", help="3 kills (2 at checkpoint steps, 1 at a random time)")
    args = parser.parse_args()
    n_random = 1 if args.smoke else args.random
    trials: list[dict[str, Any]] = []

    def run(kill: dict[str, Any]) -> None:
        result = trial(work / f"trial_{len(trials)}", reference, **kill, in_process_resume=args.in_process_resume)
        trials.append(result)
        where = f"step {result['step']:>2} ({result['name']})" if "step" in result else f"at {result['delay']:.2f} s"
        print(f"{len(trials):>3}  {where:<48} {result['outcome']:<10} {result['detail']}", flush=True)

    with tempfile.TemporaryDirectory(prefix="kill_resume_") as scratch:
        work = Path(scratch)
        reference = reference_run(work, args.episodes)
        print(f"uninterrupted run: {len(reference['steps'])} checkpoint steps")
        for step in plan(reference, [int(save) for save in args.saves.split(",")] if args.saves else None, args.smoke):
            run({"step": step})
        if n_random:
            # Timed now, under the load the random kills will meet (the step kills' runs may have met another).
            seconds = timed_run(work / "timing", args.episodes)
            print(f"random kills over the {seconds:.1f} s of an uninterrupted run started now")
            for delay in np.random.default_rng(args.seed).uniform(0.0, seconds, n_random):
                run({"delay": float(delay)})
    counts = Counter(result["outcome"] for result in trials)
    figures: dict[str, Any] = {key: counts.get(key, 0) for key in ("exact", "refused", "wrong")}
    figures = {"kills": sum(figures.values()), **figures, "not_killed": counts.get("not killed", 0)}
    figures["exact_details"] = dict(Counter(r["detail"] for r in trials if r["outcome"] == "exact"))
    print(json.dumps(figures))
    if args.out is not None:
        args.out.write_text(json.dumps({"figures": figures, "trials": trials}, indent=1))
    if figures["wrong"]:
        sys.exit(1)


if __name__ == "__main__":
    main()
