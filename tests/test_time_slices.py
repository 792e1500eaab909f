"""benchmarks/time_slices.py: runs take turns on the machine; progress and CPU are charged to the turn they happen in."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import load_benchmark

bench = load_benchmark("time_slices")


def test_steps_in_slices_counts_from_the_last_event_before_the_first_slice() -> None:
    Slice = bench.Slice
    # Events (wall, timesteps) of a run that ran in [10, 20] and [30, 40] and was stopped in between.
    progress = np.array([[5.0, 100.0], [9.0, 150.0], [12.0, 200.0], [19.0, 300.0], [31.0, 350.0], [39.5, 500.0]])
    slices = [Slice(10.0, 20.0, 1.0), Slice(30.0, 40.0, 1.0)]
    # From the count at the last event before t = 10 (150) to the last event up to t = 40 (500).
    assert bench.steps_in_slices(progress, slices) == 350.0
    assert bench.steps_in_slices(progress, slices[1:]) == 500.0 - 300.0
    assert bench.steps_in_slices(progress[2:], slices) == 0.0  # nothing known before the first slice
    assert bench.steps_in_slices(progress[:2], slices) == 0.0  # no progress during the slices


def test_measure_divides_slice_time_and_cpu_by_the_episodes(tmp_path: Path) -> None:
    from torch.utils.tensorboard import SummaryWriter

    t0 = 1_800_000_000.0
    writer = SummaryWriter(str(tmp_path / "tb" / "run_1"))
    for offset, steps in ((0.0, 1_000), (55.0, 3_000), (100.0, 6_000), (190.0, 8_000)):
        writer.add_scalar(bench.PROGRESS_TAG, 50.0, global_step=steps, walltime=t0 + offset)
    writer.close()
    (tmp_path / "results.csv").write_text("episode,timesteps,success_rate,mean_return,wall_time_s\n200,10000.0,0,-50,1\n")
    slices = [bench.Slice(t0 + 50.0, t0 + 110.0, 30.0), bench.Slice(t0 + 150.0, t0 + 200.0, 20.0)]
    figures = bench.measure(tmp_path, slices)
    episodes = (8_000 - 1_000) / 50  # 50 timesteps per episode
    assert figures["episodes"] == pytest.approx(episodes)
    assert figures["seconds_per_episode"] == pytest.approx(110.0 / episodes)
    assert figures["cpu_seconds_per_episode"] == pytest.approx(50.0 / episodes)


def test_group_cpu_seconds_counts_live_and_reaped_members(tmp_path: Path) -> None:
    # A group whose leader burns 0.6 CPU s in a child it waits for, then 0.6 s itself, then says so and sleeps.
    done = tmp_path / "done"
    burn = "import time\nend = time.process_time() + 0.6\nwhile time.process_time() < end: pass\n"
    code = (
        f"import pathlib, subprocess, sys, time\nsubprocess.run([sys.executable, '-c', {burn!r}])\n{burn}"
        f"pathlib.Path({str(done)!r}).touch()\ntime.sleep(60)\n"
    )
    process = subprocess.Popen([sys.executable, "-c", code], start_new_session=True)
    try:
        deadline = time.time() + 60
        while time.time() < deadline and not done.exists():
            time.sleep(0.05)
        total = bench.group_cpu_seconds(process.pid)
        assert 1.2 <= total <= 1.2 + 1.0  # two burns plus two interpreter start-ups
        time.sleep(0.5)  # asleep now: the count stays
        assert bench.group_cpu_seconds(process.pid) == pytest.approx(total, abs=0.05)
        assert bench.group_cpu_seconds(os.getpgid(0)) > 0  # this test's own group
    finally:
        os.killpg(process.pid, signal.SIGKILL)
        process.wait()


def test_runs_take_turns_and_a_stopped_run_makes_no_progress(tmp_path: Path) -> None:
    runs = bench._smoke_runs(tmp_path)
    # 6 s turns: under a heavy load (other tests, other processes) a smoke CAI run's model round can fill a shorter
    # measured turn without finishing an episode.
    turns = bench.run_slices(runs, slice_seconds=6.0, rounds=3, budget=100_000, log_dir=tmp_path)
    # stopped by SIGTERM after writing a checkpoint: the CLI's exit status 128 + 15
    assert [turn.process.returncode for turn in turns] == [143, 143]
    for turn in turns:
        assert "stopped after episode" in (tmp_path / f"{turn.run_dir.name}.log").read_text()
        assert len(turn.slices) == 3
    for turn in turns:
        progress = bench.read_scalars(turn.run_dir, (bench.PROGRESS_TAG,), steps=True)[bench.PROGRESS_TAG]
        for other in turns:
            if other is turn:
                continue
            for stopped in other.slices:  # while the other run had the machine, this one wrote nothing
                inside = (progress[:, 0] > stopped.start + 0.2) & (progress[:, 0] < stopped.end - 0.2)
                assert not inside.any(), f"{turn.run_dir.name} progressed during {other.run_dir.name}'s turn"
    result = bench.report(turns, warmup=1)
    her, cai = result["runs"]["smoke_her"], result["runs"]["smoke_cai-prio"]
    for figures in (her, cai):
        # how many episodes 12 s hold depends on the load (other tests run alongside): only that it is measured
        assert figures["episodes"] > 0 and figures["slices"] == 2
        assert figures["slice_seconds"] == pytest.approx(12.0, abs=0.5)
        assert figures["seconds_per_episode"] == pytest.approx(figures["slice_seconds"] / figures["episodes"])
        assert 0 < figures["cpu_seconds_per_episode"] < 3 * figures["seconds_per_episode"]
    assert her["ratio"] == 1.0
    assert cai["ratio"] == pytest.approx(cai["seconds_per_episode"] / her["seconds_per_episode"])
