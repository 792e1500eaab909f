"""Sample-efficiency runner: train presets × seeds (× envs) as Ray tasks and compare their success curves.

Each run is an ordinary ``sb3-cai train`` run (the paper's evaluation protocol: deterministic test episodes every
``eval.every_episodes`` training episodes, success of the final step) in ``OUT/runs/<ENV>_<PRESET>_s<SEED>``. A run
that already has a checkpoint is resumed, so the whole study continues across sittings: start the same command
again. When all runs have stopped (finished or interrupted), the script collects, for each env, the ``results.csv``
of every run of the env under ``OUT/runs`` — the arms and seeds of this command first, then any others a study run
in pieces left there — into
``OUT/<ENV>_success.csv`` (columns preset, seed, episode, success), plots mean ± std curves to ``OUT/<ENV>_success.png``
and writes ``OUT/<ENV>_summary.json`` / ``.md``: episodes to reach 50 % and 80 % success per seed and preset (or the
success at the budget), the episode from which success stays there for three evaluations in a row, which runs stopped
before the budget and why (``eval.stop_at_success``, or unfinished), the CAI/HER ratio, and the wall-clock split
(model training and rescoring seconds from the ``cai/`` TensorBoard tags; the rest is the agent and the env). A run
without event files (``results/`` keeps none) keeps those figures from the folder's earlier summary as long as it has
not trained further, so that a committed study can be summarized again.

Example (two cores, three seeds each of two presets, 3,000 episodes)::

    python benchmarks/sample_efficiency.py --env FetchPush-v4 --presets her cai-prio --seeds 0 1 2 --episodes 3000 \
        --out results/sample_efficiency --workers 2

Each run is a Ray task (``pip install 'sb3-cai[ray]'``) that starts or resumes it with ``sb3-cai train`` in a
subprocess, which dies with its task. By default the study starts a local Ray instance with ``--workers`` ×
``--threads`` CPUs (``--workers`` runs at a time); ``--address`` joins a Ray cluster instead (``ray start --head`` on
one machine, ``ray start --address HEAD:6379`` on the others): ``OUT`` must then be on a filesystem every machine
sees at the same path, since the runs write their checkpoints and results there (docs/studies.md). A task that dies
(a lost node, a killed worker, a training process killed or stopped by SIGTERM) is started again, up to
``--retries`` times, and resumes the run from its last checkpoint. Ctrl-C (or SIGTERM to the runner) stops the
study: every run finishes its episode and writes a checkpoint first (Ctrl-C again: at once); the exit status is 130.

A variant of a preset is an arm of its own, with a name, a preset and overrides, e.g.
``--arm cai-prio-a0.5 cai-prio cai.alpha=0.5`` (run directories ``<ENV>_cai-prio-a0.5_s<SEED>``); arms are compared
with the first preset like presets are.

With ``--set eval.stop_at_success=0.8`` a run ends once it reaches 80 % test success (the CAI arms of a study
whose budget is sized for HER); the runner counts such a run as finished.

The exit status is 1 when a run failed (its log is ``OUT/runs/<run>.log``; the summary of the others is still
written). When no run of an env has an evaluation yet, that env is not summarized: the script stops with an error
and leaves its summary files in ``OUT`` as they are (with ``--summarize-only`` too, so that a wrong ``--out`` cannot
overwrite a study's summary with an empty one).

``--compare STUDY_DIR ARM ...`` puts arms of another study into the summary beside this study's, read from that
study's folder (nothing of them is run or copied), first in the tables and the plot, so the first compared arm is the
baseline of the ratios: e.g. the replay baselines against the HER and CAI runs of the main FetchPickAndPlace study::

    python benchmarks/sample_efficiency.py --env FetchPickAndPlace-v4 --presets her-ebp her-per --summarize-only \
        --out results/replay_baselines_pickandplace --compare results/sample_efficiency_pickandplace her cai-prio-es

``--smoke`` runs a tiny version in about a minute (used by the test suite).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from common import episodes_to_reach, episodes_to_stay, marked_stopped_at_success, reached_stop_at_success, read_scalars

from sb3_cai.checkpoints import CHECKPOINT_DIR, settle_checkpoint
from sb3_cai.evaluation import read_results
from sb3_cai.presets import env_short_id
from sb3_cai.training import STOPPED_KEY

SMOKE_OVERRIDES = [
    "agent.warmup_episodes=4",
    "agent.gradient_steps=2",
    "agent.net_arch=[32, 32]",
    "cai.hidden_sizes=[32, 32]",
    "cai.first_round=6",
    "cai.train_every=4",
    "cai.schedule=[[0, 20, 0.0]]",
    "eval.every_episodes=4",
    "eval.n_episodes=3",
    "checkpoint.every_episodes=4",
]


def run_name(env_id: str, preset: str, seed: int) -> str:
    """The run directory name used by ``sb3-cai train`` (``ENV_PRESET_sSEED``).

    :param env_id: Gymnasium id.
    :param preset: Preset name.
    :param seed: Seed.
    """
    return f"{env_short_id(env_id)}_{preset}_s{seed}"


def found_runs(env_id: str, runs_dir: Path) -> dict[str, list[int]]:
    """The run directories of one env already in ``runs_dir``: arm name -> sorted seeds.

    A study is often run in pieces (one arm or seed per sitting); its summary covers every run found, not only the
    arms and seeds of the last command.

    :param env_id: Gymnasium id.
    :param runs_dir: Parent folder of the run directories.
    """
    pattern = re.compile(rf"{re.escape(env_short_id(env_id))}_(?P<arm>.+)_s(?P<seed>\d+)")
    found: dict[str, set[int]] = {}
    if runs_dir.is_dir():
        for path in runs_dir.iterdir():
            match = pattern.fullmatch(path.name)
            if match and path.is_dir():
                found.setdefault(match["arm"], set()).add(int(match["seed"]))
    return {arm: sorted(seeds) for arm, seeds in sorted(found.items())}


def study_arms_and_seeds(env_id: str, names: list[str], seeds: list[int], runs_dir: Path) -> tuple[list[str], list[int]]:
    """The arms and seeds a summary covers: the requested ones (the first arm stays the baseline of the ratios), then
    every other arm and seed found in ``runs_dir`` (see :func:`found_runs`).

    :param env_id: Gymnasium id.
    :param names: Requested arm names, baseline first.
    :param seeds: Requested seeds.
    :param runs_dir: Parent folder of the run directories.
    """
    found = found_runs(env_id, runs_dir)
    arms = list(names) + [arm for arm in found if arm not in names]
    all_seeds = sorted(set(seeds).union(*found.values()))
    return arms, all_seeds


def parse_arm(values: list[str]) -> tuple[str, str, list[str]]:
    """``[NAME, PRESET, KEY=VALUE, ...]`` from ``--arm`` into ``(name, preset, overrides)``.

    :param values: The words after ``--arm``.
    """
    if len(values) < 2 or any("=" not in item for item in values[2:]) or "=" in values[0] or "/" in values[0]:
        raise SystemExit(f"--arm takes NAME PRESET [KEY=VALUE ...] with a plain NAME; got {' '.join(values)!r}")
    return values[0], values[1], list(values[2:])


def compared_arms(env_id: str, compare: list[list[str]], names: list[str]) -> tuple[list[str], list[int], dict[str, Path]]:
    """The arms that ``--compare STUDY ARM ...`` takes from other studies' folders, for the summary only.

    :param env_id: Gymnasium id.
    :param compare: The words after each ``--compare``: a study folder (the ``--out`` of another study), then arms.
    :param names: The arms of this study, which a compared arm must not repeat.
    :return: The compared arms in order, the seeds of their runs, and arm -> the runs folder they are in.
    :raises SystemExit: on a malformed ``--compare``, a repeated arm, or an arm with no run of ``env_id`` there.
    """
    arms: list[str] = []
    seeds: set[int] = set()
    arm_dirs: dict[str, Path] = {}
    for values in compare:
        if len(values) < 2:
            raise SystemExit(f"--compare takes STUDY_DIR ARM [ARM ...]; got {' '.join(values)!r}")
        runs_dir = Path(values[0]) / "runs"
        found = found_runs(env_id, runs_dir)
        for arm in values[1:]:
            if arm in names or arm in arm_dirs:
                raise SystemExit(f"--compare: arm {arm!r} is given twice (in this study or another --compare)")
            if arm not in found:
                raise SystemExit(f"--compare: no run of arm {arm!r} on {env_id} in {runs_dir}")
            arms.append(arm)
            seeds.update(found[arm])
            arm_dirs[arm] = runs_dir
    return arms, sorted(seeds), arm_dirs


#: Test hook (fault injection): ``RUN=task`` or ``RUN=run`` entries, comma-separated. Once the named run has written
#: a checkpoint in this attempt, its task SIGKILLs its own process (``task``: what a lost node or a killed Ray worker
#: looks like) or the training process (``run``: what the OOM killer does); once per study folder (a
#: ``<run>.killed`` marker in ``OUT/runs``), so that the retry runs undisturbed.
KILL_ENV = "SB3_CAI_STUDY_KILL"

#: Exit codes of ``sb3-cai train`` after SIGINT / SIGTERM (checkpoint written, see docs/cli.md): the run was stopped
#: from outside, not failed, so the task is retried like a killed one (unless the study asked it to stop).
SIGNAL_EXIT_CODES = (128 + signal.SIGINT, 128 + signal.SIGTERM)

#: The exit code of a run that the study stopped (Ctrl-C, SIGTERM), and of the study then: the shell's for SIGINT.
INTERRUPTED = 128 + signal.SIGINT

#: Seconds between two looks of a task at its training process and at the study's stop file.
POLL_S = 0.5

#: What a study's tasks run: ``python -c BOOTSTRAP PARENT_PID train ...``. The training process dies with its task
#: (Linux's parent-death signal): a retried task must never find the previous attempt still writing the run
#: directory. Set in the child itself, not with ``preexec_fn``, which is unsafe in a process with threads (a Ray
#: worker has many); a parent that died before the signal was set is caught by comparing the parent pid. A Ray worker
#: blocks SIGINT and a child inherits its signal mask: unblocked, so that SIGINT stops a run as it does in a terminal.
BOOTSTRAP = (
    "import ctypes, os, signal, sys\n"
    "signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})\n"
    "parent = int(sys.argv.pop(1))\n"
    "if sys.platform.startswith('linux'):\n"
    "    ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG\n"
    "if os.getppid() != parent:\n"
    "    sys.exit('sb3-cai: the study task that started this run is gone')\n"
    "from sb3_cai.cli import main\n"
    "sys.exit(main(sys.argv[1:]))\n"
)


class RunKilled(RuntimeError):
    """The training process of a run was killed or stopped by a signal: the task is retried and resumes the run."""


def launch_command(
    env_id: str,
    arm: tuple[str, str, list[str]],
    seed: int,
    episodes: int,
    runs_dir: Path,
    overrides: list[str],
    threads: int,
) -> list[str] | None:
    """The ``sb3-cai train`` arguments that continue a run: ``--resume`` when it has a checkpoint, else a fresh start
    (a run directory that was started but never checkpointed is emptied first); ``None`` when the run is finished.

    A save that a kill interrupted after its manifest was written is completed first (what ``--resume`` would do),
    so that a run whose only checkpoint was being moved into place is resumed rather than started again.

    :param env_id: Gymnasium id.
    :param arm: ``(name, preset, overrides of this arm)``; a plain preset is ``(preset, preset, [])``.
    :param seed: Seed.
    :param episodes: Total budget in episodes.
    :param runs_dir: Parent folder of the run directories.
    :param overrides: ``KEY=VALUE`` overrides for every new run (the arm's own come after them).
    :param threads: torch threads of the run.
    """
    arm_name, preset, arm_overrides = arm
    name = run_name(env_id, arm_name, seed)
    run_dir = runs_dir / name
    settle_checkpoint(run_dir / CHECKPOINT_DIR)
    state_file = run_dir / CHECKPOINT_DIR / "state.json"
    if state_file.is_file():
        state = json.loads(state_file.read_text())
        if state["episodes_done"] >= episodes:
            return None
        if STOPPED_KEY in state:  # finished: it reached its eval.stop_at_success
            print(f"skipping {name}: stopped at success at episode {state['episodes_done']}", flush=True)
            return None
        return ["train", "--no-progress-bar", "--resume", str(run_dir), "--episodes", str(episodes)]
    if (run_dir / "config.yaml").exists():  # started but never checkpointed: start again
        for path in sorted(run_dir.rglob("*"), reverse=True):
            path.unlink() if path.is_file() else path.rmdir()
    command = ["train", "--no-progress-bar", "--preset", preset, "--env", env_id, "--seed", str(seed)]
    command += ["--episodes", str(episodes), "--log-dir", str(runs_dir), "--run-name", name]
    command += ["--set", f"torch_threads={threads}"]
    for item in [*overrides, *arm_overrides]:
        command += ["--set", item]
    return command


def launch(
    env_id: str,
    arm: tuple[str, str, list[str]],
    seed: int,
    episodes: int,
    runs_dir: Path,
    overrides: list[str],
    threads: int,
    study_file: Path | None = None,
    stop_file: Path | None = None,
) -> int:
    """Train (or resume) one run in a subprocess, the body of a study's Ray task; returns its exit code. Output goes to
    ``<run>.log``.

    Once ``stop_file`` exists (the driver writes it when the study is interrupted) the task stops its run: a run not
    started yet is not started, a running one gets SIGTERM (it finishes its episode and writes a checkpoint); the task
    then returns :data:`INTERRUPTED`. The file is looked at before the training process is started and every
    :data:`POLL_S` seconds while it runs, so a stop request is never lost, whenever it comes.

    :param env_id: Gymnasium id.
    :param arm: ``(name, preset, overrides of this arm)``; a plain preset is ``(preset, preset, [])``.
    :param seed: Seed.
    :param episodes: Total budget in episodes.
    :param runs_dir: Parent folder of the run directories (absolute: a task runs in another process, maybe on another
        machine).
    :param overrides: ``KEY=VALUE`` overrides for every new run (the arm's own come after them).
    :param threads: torch threads of the run.
    :param study_file: A file the driver wrote in ``runs_dir``; a task that cannot see it runs on a machine that does
        not share the study's filesystem, and fails (exit code 2) instead of training into a folder nobody reads.
    :param stop_file: The study's stop request (see above); ``None``: none.
    :raises RunKilled: when the training process was killed or stopped by a signal (the task is then retried and
        resumes the run from its checkpoint).
    """
    name = run_name(env_id, arm[0], seed)
    if study_file is not None and not study_file.is_file():
        print(
            f"{name}: {study_file} is not visible on {socket.gethostname()}: a study on several machines needs its "
            "--out folder on a filesystem they share, at the same path",
            file=sys.stderr,
            flush=True,
        )
        return 2
    if _stop_requested(stop_file):  # the study stopped before this task started: leave the run as it is
        return INTERRUPTED
    command = launch_command(env_id, arm, seed, episodes, runs_dir, overrides, threads)
    if command is None:
        return 0
    before = _checkpoint_episode(runs_dir / name)
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    with (runs_dir / f"{name}.log").open("a") as log:
        log.write(f"\n# {time.strftime('%Y-%m-%d %H:%M:%S')} {socket.gethostname()}: sb3-cai {' '.join(command)}\n")
        log.flush()
        child = subprocess.Popen(
            [sys.executable, "-c", BOOTSTRAP, str(os.getpid()), *command], stdout=log, stderr=subprocess.STDOUT, env=env
        )
        try:
            code, stopped = _wait(child, _kill_hook(name, runs_dir), runs_dir / name, before, stop_file)
        except BaseException:
            # Anything else that ends this task (an exception, a ray.cancel from outside): the run finishes its
            # episode and writes a checkpoint, as after a Ctrl-C in a terminal; the next study resumes it.
            _terminate(child)
            raise
    if stopped and (code < 0 or code in SIGNAL_EXIT_CODES):  # stopped by the study, not killed: no retry
        return INTERRUPTED
    if code < 0 or code in SIGNAL_EXIT_CODES:
        how = f"signal {signal.Signals(-code).name}" if code < 0 else f"exit code {code} after a signal"
        raise RunKilled(f"{name}: the training process was stopped ({how})")
    return code


def _checkpoint_episode(run_dir: Path) -> int:
    """The episode of a run's current checkpoint (-1: none, or one being moved into place)."""
    try:
        return int(json.loads((run_dir / CHECKPOINT_DIR / "state.json").read_text())["episodes_done"])
    except (OSError, ValueError, KeyError):
        return -1


def _kill_hook(name: str, runs_dir: Path) -> str | None:
    """What :data:`KILL_ENV` kills for this run, once per study folder: ``"task"``, ``"run"`` or ``None``."""
    entries = dict(item.split("=", 1) for item in os.environ.get(KILL_ENV, "").split(",") if "=" in item)
    if entries.get(name) not in ("task", "run") or (runs_dir / f"{name}.killed").exists():
        return None
    return entries[name]


def _wait(
    child: subprocess.Popen[bytes], kill: str | None, run_dir: Path, before: int, stop_file: Path | None = None
) -> tuple[int, bool]:
    """Wait for the training process: its exit code, and whether the study asked it to stop (SIGTERM once
    ``stop_file`` exists). With the :data:`KILL_ENV` hook, kill as it says once a checkpoint newer than ``before`` is
    in place.

    The wait polls with ``os.waitpid(WNOHANG)``, not ``Popen.wait``: an exception raised inside ``Popen.wait(timeout)``
    (the ``KeyboardInterrupt`` that ``ray.cancel`` raises between two Python instructions) can land just after it took
    its internal lock and before the ``try`` that releases it, and every later wait on the process then blocks for
    ever.
    """
    stopping = False
    while True:
        if not stopping and _stop_requested(stop_file):
            _send(child, signal.SIGTERM)  # once: a second SIGTERM would not change what the run does
            stopping = True
        code = _exit_code(child)
        if code is not None:
            return code, stopping
        if kill is not None and _checkpoint_episode(run_dir) > before:
            (run_dir.parent / f"{run_dir.name}.killed").write_text(kill)
            os.kill(os.getpid() if kill == "task" else child.pid, signal.SIGKILL)
            kill = None
        time.sleep(0.05 if kill is not None else POLL_S)


def _stop_requested(stop_file: Path | None) -> bool:
    """Whether the study's stop file exists (an unreadable shared folder counts as no request: the next look decides)."""
    try:
        return stop_file is not None and stop_file.exists()
    except OSError:
        return False


def _exit_code(child: subprocess.Popen[bytes]) -> int | None:
    """The exit code of the training process once it ended (``-N``: killed by signal N), reaping it; else ``None``."""
    if child.returncode is None:
        pid, status = os.waitpid(child.pid, os.WNOHANG)
        if pid == 0:
            return None
        child.returncode = os.waitstatus_to_exitcode(status)
    return child.returncode


def _send(child: subprocess.Popen[bytes], signum: int) -> None:
    """Send a signal to the training process unless it has been reaped (its pid may belong to another process then)."""
    if child.returncode is None:
        with contextlib.suppress(ProcessLookupError):  # ended, not reaped yet
            os.kill(child.pid, signum)


def _terminate(child: subprocess.Popen[bytes]) -> None:
    """SIGTERM to the training process and wait until it has written its checkpoint and ended."""
    _send(child, signal.SIGTERM)
    while child.returncode is None:
        try:
            _, status = os.waitpid(child.pid, 0)
        except ChildProcessError:  # reaped already (an exception came between the reaping and its exit code)
            child.returncode = -signal.SIGTERM
        else:
            child.returncode = os.waitstatus_to_exitcode(status)


def claim_run(lock: Path) -> str | None:
    """Take the lock file of a run (it holds this process's pid and host name).

    :param lock: The lock file's path.
    :return: ``None`` when this process now holds the lock, else who holds it (a lock left by a process of this
        machine that no longer runs is taken over; one of another machine cannot be checked and counts as held).
    """
    host = socket.gethostname()
    while True:
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            try:
                words = lock.read_text().split()  # "PID HOST"; a runner before Ray studies wrote "PID"
                pid, holder_host = int(words[0]), words[1] if len(words) > 1 else host
            except (OSError, ValueError, IndexError):
                pid, holder_host = 0, host
            if holder_host != host:
                return f"runner process {pid} on {holder_host} (remove the lock if that runner is gone)"
            if pid > 0 and pid != os.getpid() and _process_alive(pid):
                return f"runner process {pid}"
            lock.unlink(missing_ok=True)  # stale (or our own from an earlier call): take it over
            continue
        with os.fdopen(fd, "w") as handle:
            handle.write(f"{os.getpid()} {host}")
        return None


def _process_alive(pid: int) -> bool:
    """Whether a process with this pid exists (signal 0 checks without sending anything)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@dataclass(frozen=True)
class Job:
    """One run of a study.

    :param env_id: Gymnasium id.
    :param arm: ``(name, preset, overrides)``.
    :param seed: Seed.
    """

    env_id: str
    arm: tuple[str, str, list[str]]
    seed: int

    @property
    def name(self) -> str:
        """The run directory's name."""
        return run_name(self.env_id, self.arm[0], self.seed)


@dataclass(frozen=True)
class RayOptions:
    """Where and how a study's tasks run.

    :param address: A Ray cluster to join (``ray.init(address=...)``, e.g. ``auto`` or ``ray://head:10001``); ``None``
        starts a local Ray instance for the study.
    :param workers: Runs at a time on the local instance (ignored on a cluster, whose CPUs decide).
    :param threads: torch threads of each run, also the CPUs its task asks Ray for.
    :param retries: How often a task that died is started again (each resumes the run from its checkpoint).
    """

    address: str | None
    workers: int
    threads: int
    retries: int


def run_study(jobs: list[Job], episodes: int, runs_dir: Path, overrides: list[str], options: RayOptions) -> list[int]:
    """Train (or resume) every run of a study, each as a Ray task; returns the exit codes in the order of ``jobs``.

    The driver (this process) claims each run's ``<run>.lock`` first and holds it until the study ends, retries
    included: a run that another live runner holds is skipped (exit code 0; a run started by hand with ``sb3-cai
    train`` holds no lock and is not protected).

    :param jobs: The runs.
    :param episodes: Total budget of every run, in episodes.
    :param runs_dir: Parent folder of the run directories.
    :param overrides: ``KEY=VALUE`` overrides for every new run.
    :param options: Where and how the tasks run.
    """
    runs_dir = runs_dir.resolve()
    runs_dir.mkdir(parents=True, exist_ok=True)
    codes = [0] * len(jobs)
    claimed: list[Path] = []
    try:
        todo = []
        for index, job in enumerate(jobs):
            lock = runs_dir / f"{job.name}.lock"
            holder = claim_run(lock)
            if holder is not None:
                # Another runner trains it now; starting it here would wipe its directory if it has no checkpoint yet.
                print(f"skipping {job.name}: {holder} is training it ({lock})", flush=True)
                continue
            claimed.append(lock)
            todo.append(index)
        if todo:
            results = _run_on_ray([jobs[i] for i in todo], episodes, runs_dir, overrides, options)
            for index, code in zip(todo, results, strict=True):
                codes[index] = code
    finally:
        for lock in claimed:
            lock.unlink(missing_ok=True)
    return codes


def _run_on_ray(jobs: list[Job], episodes: int, runs_dir: Path, overrides: list[str], options: RayOptions) -> list[int]:
    """One Ray task per job (see :func:`run_study`); a Ctrl-C cancels them, and each run writes a checkpoint first."""
    try:
        import ray
        import ray.exceptions
    except ImportError:
        raise SystemExit("the study runner needs Ray: pip install 'sb3-cai[ray]' (or pip install ray)") from None
    if options.address is None:
        ray.init(address="local", num_cpus=options.workers * options.threads, include_dashboard=False)
    else:
        ray.init(address=options.address)
    # The task's code travels with it (benchmarks/ is a folder of scripts, not installed on the cluster's machines).
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    study_id = uuid.uuid4().hex
    study_file, stop_file = runs_dir / f".study-{study_id}", runs_dir / f".stop-{study_id}"
    study_file.write_text(f"{os.getpid()} {socket.gethostname()}\n")
    task: Any = ray.remote(launch).options(num_cpus=options.threads, max_retries=options.retries, retry_exceptions=[RunKilled])
    refs: list[Any] = []
    names: dict[Any, str] = {}
    codes: dict[Any, int] = {}
    # SIGTERM (a batch system ending the driver's job, `timeout`) stops the study as Ctrl-C does: Python's default
    # would end the driver at once, the local Ray instance with it, and the runs without a checkpoint. Set after
    # ray.init, which sets a SIGTERM handler of its own, and before the first task exists.
    previous = {signum: signal.signal(signum, _raise_keyboard_interrupt) for signum in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            for job in jobs:
                ref = task.remote(
                    job.env_id, job.arm, job.seed, episodes, runs_dir, overrides, options.threads, study_file, stop_file
                )
                refs.append(ref)
                names[ref] = job.name
            _collect(ray, refs, names, codes)
        except KeyboardInterrupt:
            # The stop request is a file that every task looks at before it starts its run and while the run trains,
            # not a ray.cancel: a cancel is one KeyboardInterrupt raised wherever the task happens to be (inside
            # Popen.wait it can leave the task waiting for ever) and none reaches a task that has not started yet.
            stop_file.write_text(f"{os.getpid()} {socket.gethostname()}\n")
            running = len(refs) - len(codes)
            print(f"\ninterrupted: {running} runs write a checkpoint and stop (Ctrl-C again: at once)", flush=True)
            try:
                _collect(ray, refs, names, codes)
            except KeyboardInterrupt:  # again: kill the tasks' workers, and their runs with them
                print("stopped at once: the runs resume from their last regular checkpoints", flush=True)
                for ref in refs:
                    if ref not in codes:
                        ray.cancel(ref, force=True)
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        study_file.unlink(missing_ok=True)
        stop_file.unlink(missing_ok=True)
        ray.shutdown()
    # A job whose task was never submitted (a signal came while the tasks were submitted) did not start either.
    return [codes.get(ref, INTERRUPTED) for ref in refs] + [INTERRUPTED] * (len(jobs) - len(refs))


def _collect(ray: Any, refs: list[Any], names: dict[Any, str], codes: dict[Any, int]) -> None:
    """Wait for the tasks of ``refs`` not in ``codes`` yet and put their exit codes there, as they finish.

    The wait comes back to Python every second: a signal's handler runs only between two Python instructions.
    """
    pending = [ref for ref in refs if ref not in codes]
    while pending:
        done, pending = ray.wait(pending, num_returns=1, timeout=1.0)
        for ref in done:
            codes[ref] = _task_code(ray, ref, names[ref])


def _raise_keyboard_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def _task_code(ray: Any, ref: Any, name: str) -> int:
    """A finished task's exit code: :data:`INTERRUPTED` when the study stopped it (or it was cancelled), 1 when it failed
    for good (its retries spent)."""
    try:
        code = int(ray.get(ref))
    except ray.exceptions.TaskCancelledError:
        code = INTERRUPTED
    except ray.exceptions.RayError as error:
        print(f"{name}: failed after its retries: {str(error).strip().splitlines()[-1]}", flush=True)
        return 1
    if code == INTERRUPTED:
        print(f"{name}: stopped (resumes from its checkpoint at the next start)", flush=True)
        return INTERRUPTED
    print(f"{name}: exit code {code}", flush=True)
    return code


def has_event_files(run_dir: Path) -> bool:
    """Whether the run folder still has TensorBoard events (``results/`` keeps none)."""
    return any((run_dir / "tb").glob("*"))


def time_split(run_dir: Path) -> dict[str, float | None]:
    """Seconds spent in CAI model training and rescoring (sums of the ``cai/`` TensorBoard scalars) and in total.

    A run folder without TensorBoard events (the committed ``results/`` keeps none) gives ``None`` for the split:
    unknown, not zero.

    :param run_dir: The run directory.
    """
    rows = read_results(run_dir)
    total_s = rows[-1]["wall_time_s"] if rows else float("nan")
    if not has_event_files(run_dir):
        return {"model_train_s": None, "rescore_s": None, "total_s": total_s, "agent_and_env_s": None}
    scalars = read_scalars(run_dir, ("cai/train_seconds", "cai/rescore_seconds"))
    model_train_s = float(scalars["cai/train_seconds"][:, 1].sum())
    rescore_s = float(scalars["cai/rescore_seconds"][:, 1].sum())
    return {
        "model_train_s": model_train_s,
        "rescore_s": rescore_s,
        "total_s": total_s,
        "agent_and_env_s": total_s - model_train_s - rescore_s,
    }


#: ``cai/`` TensorBoard scalars summarised per run by :func:`cai_diagnostics`: (tag, key, reduction).
DIAGNOSTIC_TAGS = (
    ("cai/roc_auc", "online_roc_auc", "mean"),
    ("cai/average_precision", "online_ap", "mean"),
    ("cai/top10_priority_mass", "top10_priority_mass", "last"),
    ("cai/top1pct_priority_mass", "top1pct_priority_mass", "last"),
)


def cai_diagnostics(run_dir: Path) -> dict[str, float | None]:
    """How good the CAI model was and how peaked the priorities were: the mean over model rounds of the online ROC-AUC
    and average precision of the scores against the env's labels (where it has them) and the last round's sampling
    share of the top 10 / top 1 % episodes. ``None`` where a run logged no such tag (e.g. the HER baseline).

    :param run_dir: The run directory.
    """
    scalars = read_scalars(run_dir, tuple(tag for tag, _, _ in DIAGNOSTIC_TAGS))
    out: dict[str, float | None] = {}
    for tag, key, reduction in DIAGNOSTIC_TAGS:
        series = scalars[tag][:, 1]
        out[key] = None if not series.size else float(np.mean(series) if reduction == "mean" else series[-1])
    return out


#: Per-seed figures that only a run's TensorBoard events give (:func:`time_split`, :func:`cai_diagnostics`).
TENSORBOARD_KEYS = (
    "model_train_s",
    "rescore_s",
    "agent_and_env_s",
    *(key for _, key, _ in DIAGNOSTIC_TAGS),
)


def earlier_tensorboard_figures(summary_json: Path) -> dict[tuple[str, int], dict[str, Any]]:
    """The per-seed entries of an earlier summary, to keep what only TensorBoard events gave once they are gone.

    ``results/`` keeps no event files, so summarizing committed runs again would turn their model-training time and
    online diagnostics into "unknown"; :func:`summarize` takes them from here instead, for a run whose last evaluated
    episode is still the one the earlier summary saw (a run trained further has new figures nobody has read).

    :param summary_json: ``<ENV>_summary.json`` of the folder (missing or unreadable: none).
    :return: (arm, seed) -> that seed's earlier entry.
    """
    try:
        earlier = json.loads(summary_json.read_text())
    except (OSError, ValueError):
        return {}
    return {
        (arm, int(seed)): entry
        for arm, arm_entry in (earlier.get("presets") or {}).items()
        for seed, entry in (arm_entry.get("seeds") or {}).items()
    }


def _keep_earlier_figures(figures: dict[str, Any], earlier: dict[str, Any] | None, run_dir: Path) -> None:
    """Fill the TensorBoard figures of a run without event files from its earlier entry (see
    :func:`earlier_tensorboard_figures`), and say so in ``tensorboard_figures``."""
    if earlier is None or has_event_files(run_dir):
        return
    if earlier.get("episodes_trained") != figures["episodes_trained"]:
        return
    kept = [key for key in TENSORBOARD_KEYS if figures.get(key) is None and earlier.get(key) is not None]
    for key in kept:
        figures[key] = earlier[key]
    if kept:
        figures["tensorboard_figures"] = "from the earlier summary (the run's event files are not kept)"


class NoEvaluationsError(ValueError):
    """None of the runs to summarize has an evaluation yet."""


#: Consecutive evaluations at or above a threshold that count as staying there (``stays ≥ 50 % from``).
STAY_EVALUATIONS = 3


def stop_reason(run_dir: Path, rows: list[dict[str, float]], episodes: int | None = None) -> dict[str, Any]:
    """Where a run's evaluations end and whether it stopped before its budget, and why.

    ``stop_reason`` is ``"stop_at_success"`` when the run's ``config.yaml`` has an ``eval.stop_at_success`` and the run
    ended because of it (its checkpoint says so, or, where no checkpoint is kept as under ``results/``, its last
    ``eval.stop_consecutive`` evaluations reached it); ``"unfinished"`` for a run that stopped early otherwise
    (interrupted, failed, or still training); ``None`` for a run that reached its budget.

    :param run_dir: The run directory.
    :param rows: Its result rows, in order (at least one).
    :param episodes: The study's budget in episodes; ``None``: the run's own (``episodes`` of its ``config.yaml``).
    """
    try:
        config = yaml.safe_load((run_dir / "config.yaml").read_text()) or {}
    except OSError:
        config = {}
    budget = episodes if episodes is not None else config.get("episodes")
    last = rows[-1]["episode"]
    stopped_early = budget is not None and last < budget
    reason = None
    if stopped_early:
        reason = "unfinished"
        evaluation = config.get("eval") or {}
        threshold, consecutive = evaluation.get("stop_at_success"), int(evaluation.get("stop_consecutive") or 1)
        if threshold is not None and (
            marked_stopped_at_success(run_dir) or reached_stop_at_success(rows, threshold, consecutive)
        ):
            reason = "stop_at_success"
    return {"last_evaluated_episode": last, "stopped_early": stopped_early, "stop_reason": reason}


def summarize(
    env_id: str,
    presets: list[str],
    seeds: list[int],
    runs_dir: Path,
    out: Path,
    episodes: int | None = None,
    arm_dirs: dict[str, Path] | None = None,
) -> dict[str, Any]:
    """Collect the runs into a CSV, a plot and a summary (JSON and Markdown).

    Per seed: the first evaluated episode with success ≥ 50 % / 80 % (``episodes_to_50`` / ``_80``), the first from
    which it stays there for :data:`STAY_EVALUATIONS` evaluations in a row (``episodes_to_stay_50`` / ``_80``), the
    last evaluated episode and whether and why the run stopped before its budget (:func:`stop_reason`); per preset the
    medians (``None`` unless every seed has a value).

    :param env_id: Gymnasium id.
    :param presets: Preset names (the first is the baseline of the ratios).
    :param seeds: Seeds.
    :param runs_dir: Parent folder of the run directories.
    :param out: Output folder.
    :param episodes: The study's budget in episodes, against which a run stopped early; ``None``: each run's own.
    :param arm_dirs: Arms whose runs are in another folder than ``runs_dir`` (``--compare``): arm -> that folder.
    :raises NoEvaluationsError: when none of the runs has an evaluation yet; nothing in ``out`` is written then, so an
        earlier summary there is kept.
    """
    env_name = env_short_id(env_id)
    arm_dirs = arm_dirs or {}

    def run_dir(preset: str, seed: int) -> Path:
        return arm_dirs.get(preset, runs_dir) / run_name(env_id, preset, seed)

    curves = {preset: {seed: read_results(run_dir(preset, seed)) for seed in seeds} for preset in presets}
    if not any(rows for per_seed in curves.values() for rows in per_seed.values()):
        raise NoEvaluationsError(
            f"no evaluations of {env_id} for arms {presets} and seeds {seeds} in {runs_dir}: nothing to"
            " summarize (is --out the study's folder?); the summary files there are left as they are"
        )
    with (out / f"{env_name}_success.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["preset", "seed", "episode", "success"])
        for preset, per_seed in curves.items():
            for seed, rows in per_seed.items():
                for row in rows:
                    writer.writerow([preset, seed, int(row["episode"]), row["success_rate"]])
    earlier = earlier_tensorboard_figures(out / f"{env_name}_summary.json")
    summary: dict[str, Any] = {"env": env_id, "presets": {}}
    for preset in presets:
        entry: dict[str, Any] = {"seeds": {}}
        for seed, rows in curves[preset].items():
            if not rows:
                continue  # not started (yet): not counted as a seed
            entry["seeds"][seed] = {
                "episodes_trained": rows[-1]["episode"],
                "final_success": rows[-1]["success_rate"],
                "episodes_to_50": episodes_to_reach(rows, 0.5),
                "episodes_to_80": episodes_to_reach(rows, 0.8),
                "episodes_to_stay_50": episodes_to_stay(rows, 0.5, STAY_EVALUATIONS),
                "episodes_to_stay_80": episodes_to_stay(rows, 0.8, STAY_EVALUATIONS),
                **stop_reason(run_dir(preset, seed), rows, episodes),
                **time_split(run_dir(preset, seed)),
                **cai_diagnostics(run_dir(preset, seed)),
            }
            _keep_earlier_figures(entry["seeds"][seed], earlier.get((preset, seed)), run_dir(preset, seed))
        for key in ("episodes_to_50", "episodes_to_80", "episodes_to_stay_50", "episodes_to_stay_80"):
            values = [s[key] for s in entry["seeds"].values()]
            entry[f"median_{key}"] = float(np.median(values)) if values and all(v is not None for v in values) else None
        finals = [s["final_success"] for s in entry["seeds"].values() if s["final_success"] is not None]
        entry["mean_final_success"] = float(np.mean(finals)) if finals else None
        totals = [s["total_s"] for s in entry["seeds"].values() if np.isfinite(s["total_s"])]
        entry["median_wall_s"] = float(np.median(totals)) if totals else None
        for _, key, _ in DIAGNOSTIC_TAGS:
            found = [s[key] for s in entry["seeds"].values() if s[key] is not None]
            entry[f"mean_{key}"] = float(np.mean(found)) if found else None
        summary["presets"][preset] = entry
    baseline = summary["presets"][presets[0]]
    for preset in presets[1:]:
        entry = summary["presets"][preset]
        for key in ("median_episodes_to_50", "median_episodes_to_80"):
            ours, theirs = entry[key], baseline[key]
            entry[f"{key}_speedup_vs_{presets[0]}"] = theirs / ours if ours and theirs else None
        if entry["median_wall_s"] and baseline["median_wall_s"]:
            entry[f"wall_ratio_vs_{presets[0]}"] = entry["median_wall_s"] / baseline["median_wall_s"]
    (out / f"{env_name}_summary.json").write_text(json.dumps(summary, indent=1))
    plot_curves(curves, env_name, out / f"{env_name}_success.png")
    (out / f"{env_name}_summary.md").write_text(summary_markdown(summary))
    return summary


def plot_curves(curves: dict[str, dict[int, list[dict[str, float]]]], title: str, path: Path) -> None:
    """Mean ± std success over seeds per preset, on the evaluated episodes that all seeds reached.

    :param curves: preset -> seed -> result rows.
    :param title: Plot title.
    :param path: PNG file.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for preset, runs in curves.items():
        series = [rows for rows in runs.values() if rows]
        if not series:
            continue
        n = min(len(rows) for rows in series)
        episodes = np.array([row["episode"] for row in series[0][:n]])
        success = np.array([[row["success_rate"] for row in rows[:n]] for rows in series])
        mean, std = success.mean(axis=0), success.std(axis=0)
        ax.plot(episodes, mean, label=f"{preset} (n={len(series)})")
        ax.fill_between(episodes, np.clip(mean - std, 0, 1), np.clip(mean + std, 0, 1), alpha=0.25)
    ax.set_xlabel("training episodes")
    ax.set_ylabel("test success rate (final step)")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:  # no curve yet (no run has evaluated): no legend
        ax.legend(loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def summary_markdown(summary: dict[str, Any]) -> str:
    """A Markdown table of a summary.

    :param summary: The output of :func:`summarize`.
    """

    def fmt(value: Any) -> str:
        if value is None:
            return "–"
        return f"{value:.2f}" if isinstance(value, float) and not float(value).is_integer() else f"{value:g}"

    lines = [
        f"### {summary['env']}",
        "",
        "| preset | seeds | episodes trained | mean final success | median episodes to 50 % | stays ≥ 50 % from | "
        "to 80 % | stays ≥ 80 % from | stopped early | median wall s | online ROC-AUC / AP | top-10 episodes' share |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for preset, entry in summary["presets"].items():
        trained = [s["episodes_trained"] for s in entry["seeds"].values()]
        # A range while the seeds stand at different episodes (a study still running), else the one number.
        episodes = fmt(float(min(trained)) if trained else None)
        if trained and max(trained) != min(trained):
            episodes = f"{fmt(float(min(trained)))}–{fmt(float(max(trained)))}"
        # Which seeds stopped before the budget, where, and why ("at success": eval.stop_at_success ended them).
        early = [
            f"s{seed} at {fmt(float(s['last_evaluated_episode']))}"
            + (" (at success)" if s.get("stop_reason") == "stop_at_success" else "")
            for seed, s in entry["seeds"].items()
            if s.get("stopped_early")
        ]
        lines.append(
            f"| {preset} | {len(entry['seeds'])} | {episodes} | "
            f"{fmt(entry['mean_final_success'])} | {fmt(entry['median_episodes_to_50'])} | "
            f"{fmt(entry.get('median_episodes_to_stay_50'))} | {fmt(entry['median_episodes_to_80'])} | "
            f"{fmt(entry.get('median_episodes_to_stay_80'))} | {', '.join(early) or '–'} | {fmt(entry['median_wall_s'])} | "
            f"{fmt(entry['mean_online_roc_auc'])} / {fmt(entry['mean_online_ap'])} | "
            f"{fmt(entry['mean_top10_priority_mass'])} |"
        )
    return "\n".join(lines) + "\n"


#: ``--episodes`` when not given.
DEFAULT_EPISODES = 3_000


def main(argv: list[str] | None = None) -> int:
    """Command line of the runner.

    :param argv: Arguments (default ``sys.argv[1:]``).
    """
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", nargs="+", default=["FetchPush-v4"], help="one or more envs, each summarized apart")
    parser.add_argument(
        "--presets", nargs="*", default=["her", "cai-prio"], help="the first is the baseline; none: only the --arm variants"
    )
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument(
        "--episodes",
        type=int,
        default=None,
        help="budget of every run (default 3000; with --summarize-only: each run's own, to tell which stopped early)",
    )
    parser.add_argument("--out", default="results/sample_efficiency")
    parser.add_argument(
        "--workers", type=int, default=os.cpu_count() or 1, help="parallel runs of the local Ray instance (one per core)"
    )
    parser.add_argument("--threads", type=int, default=1, help="torch threads per run (the CPUs its task asks Ray for)")
    parser.add_argument(
        "--address", default=None, help="join this Ray cluster (e.g. auto, or HEAD_IP:6379) instead of a local instance"
    )
    parser.add_argument(
        "--retries", type=int, default=3, help="restarts of a run whose task died (each resumes from its checkpoint)"
    )
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override for every new run")
    parser.add_argument(
        "--arm",
        nargs="+",
        action="append",
        default=[],
        metavar="NAME PRESET KEY=VALUE",
        help="a named variant of a preset, e.g. --arm cai-prio-a0.5 cai-prio cai.alpha=0.5",
    )
    parser.add_argument(
        "--compare",
        nargs="+",
        action="append",
        default=[],
        metavar="STUDY_DIR ARM",
        help="also summarize these arms' runs from another study's folder (first in the tables and the plot: the"
        " first compared arm is then the baseline of the ratios); nothing of them is run",
    )
    parser.add_argument("--summarize-only", action="store_true", help="only collect the existing runs")
    parser.add_argument("--smoke", action="store_true", help="tiny sizes, about a minute")
    args = parser.parse_args(argv)
    overrides = list(args.set)
    if args.smoke:
        args.episodes = min(args.episodes or 12, 12)
        args.seeds = args.seeds[:2]
        overrides = SMOKE_OVERRIDES + overrides
    out = Path(args.out)
    runs_dir = out / "runs"
    out.mkdir(parents=True, exist_ok=True)
    arms: list[tuple[str, str, list[str]]] = [(preset, preset, []) for preset in args.presets] + [
        parse_arm(values) for values in args.arm
    ]
    names = [arm[0] for arm in arms]
    if not names:
        raise SystemExit("nothing to run: give --presets and/or --arm")
    if len(set(names)) != len(names):
        raise SystemExit(f"arm names must be unique, got {names}")
    envs = list(dict.fromkeys(args.env))
    jobs = [Job(env_id, arm, seed) for env_id in envs for seed in args.seeds for arm in arms]
    failed = interrupted = False
    if not args.summarize_only:
        start = time.time()
        options = RayOptions(args.address, args.workers, args.threads, args.retries)
        codes = run_study(jobs, args.episodes or DEFAULT_EPISODES, runs_dir, overrides, options)
        print(f"{len(jobs)} runs, exit codes {codes}, {time.time() - start:.0f} s")
        interrupted = INTERRUPTED in codes
        failed = any(code not in (0, INTERRUPTED) for code in codes)
        if failed:
            print(f"some runs failed: see the logs in {runs_dir}; the exit status says so", file=sys.stderr)
        if interrupted:
            print("the study was interrupted: start the same command again to resume it", file=sys.stderr)
    errors = []
    for env_id in envs:
        summary_arms, summary_seeds = study_arms_and_seeds(env_id, names, args.seeds, runs_dir)
        if summary_arms != names or summary_seeds != sorted(args.seeds):
            print(f"the {env_id} summary covers every run found in {runs_dir}: arms {summary_arms}, seeds {summary_seeds}")
        other_arms, other_seeds, arm_dirs = compared_arms(env_id, args.compare, summary_arms)
        summary_seeds = sorted(set(summary_seeds).union(other_seeds))
        try:
            summary = summarize(
                env_id, other_arms + summary_arms, summary_seeds, runs_dir, out, args.episodes, arm_dirs=arm_dirs
            )
        except NoEvaluationsError as error:
            errors.append(str(error))  # the other envs are still summarized
            continue
        print(summary_markdown(summary))
    if errors:
        raise SystemExit("\n".join(errors))
    return 1 if failed else INTERRUPTED if interrupted else 0


if __name__ == "__main__":
    sys.exit(main())
