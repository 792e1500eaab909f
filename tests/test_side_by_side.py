"""benchmarks/side_by_side.py: per-episode wall clock over the common window, against hand-computed values."""

from pathlib import Path

import pytest
from helpers import load_benchmark
from torch.utils.tensorboard import SummaryWriter

T0 = 1_800_000_000.0


def write_run(path: Path, evaluations: list[tuple[float, float]], rounds: list[tuple[float, float, float]] = ()) -> None:
    """Events of a run: (wall offset, episodes) at evaluations; (wall offset, train s, rescore s) per CAI round."""
    writer = SummaryWriter(str(path / "tb" / "run_1"))
    for offset, episodes in evaluations:
        writer.add_scalar("eval/train_episodes", episodes, global_step=int(episodes * 50), walltime=T0 + offset)
    for offset, train, rescore in rounds:
        writer.add_scalar("cai/val_nll", -train, walltime=T0 + offset)
        writer.add_scalar("cai/train_seconds", train, walltime=T0 + offset)
        writer.add_scalar("cai/rescore_seconds", rescore, walltime=T0 + offset)
        writer.add_scalar("cai/n_batches", 1000, walltime=T0 + offset)
    writer.close()


def test_common_window_rates_and_split(tmp_path: Path) -> None:
    bench = load_benchmark("side_by_side")
    # HER: 200 episodes every 100 s from t = 0 to 1,000 (2 episodes / s).
    write_run(tmp_path / "her", [(100.0 * i, 200.0 * i) for i in range(11)])
    # CAI: starts later (first evaluation at t = 300), 200 episodes every 200 s until t = 1,300; rounds inside and outside.
    write_run(
        tmp_path / "cai",
        [(300.0 + 200.0 * i, 200.0 * (i + 1)) for i in range(6)],
        rounds=[(250.0, 99.0, 99.0), (400.0, 30.0, 10.0), (800.0, 50.0, 20.0), (1200.0, 99.0, 99.0)],
    )
    result = bench.compare([tmp_path / "her", tmp_path / "cai"])
    assert result["window"] == [T0 + 300.0, T0 + 1000.0] and result["seconds"] == pytest.approx(700.0)
    her, cai = result["runs"]["her"], result["runs"]["cai"]
    assert her["episodes_in_window"] == pytest.approx(1400.0) and her["seconds_per_episode"] == pytest.approx(0.5)
    # CAI at t = 1,000 is between its evaluations at 900 (800 episodes) and 1,100 (1,000): 900 episodes.
    assert cai["first_episode"] == pytest.approx(200.0) and cai["last_episode"] == pytest.approx(900.0)
    assert cai["seconds_per_episode"] == pytest.approx(1.0) and cai["ratio"] == pytest.approx(2.0)
    assert cai["rounds"] == 2 and cai["minibatches"] == 2000
    assert cai["model_seconds_per_episode"] == pytest.approx(80.0 / 700.0)
    assert cai["rescore_seconds_per_episode"] == pytest.approx(30.0 / 700.0)
    assert cai["median_val_nll"] == pytest.approx(-40.0) and cai["worst_val_nll"] == pytest.approx(-30.0)
    assert "rounds" not in her
    assert "2.00×" in bench.format_table(result)


def test_runs_that_never_overlap_raise(tmp_path: Path) -> None:
    bench = load_benchmark("side_by_side")
    write_run(tmp_path / "a", [(0.0, 0.0), (100.0, 200.0)])
    write_run(tmp_path / "b", [(200.0, 0.0), (300.0, 200.0)])
    with pytest.raises(ValueError, match="never ran at the same time"):
        bench.compare([tmp_path / "a", tmp_path / "b"])
    write_run(tmp_path / "c", [(0.0, 0.0)])
    with pytest.raises(ValueError, match="at least two evaluations"):
        bench.compare([tmp_path / "a", tmp_path / "c"])


def test_cpu_seconds_per_episode_count_the_worker_and_survive_a_resume(tmp_path: Path) -> None:
    """Main-process CPU from the cumulative ``eval/process_cpu_seconds`` (which a resumed run starts again), plus the
    CPU seconds of the pipelined rounds' worker that took effect inside the window."""
    bench = load_benchmark("side_by_side")
    write_run(tmp_path / "her", [(100.0 * i, 100.0 * i) for i in range(11)])  # 1 episode / s from t = 0 to 1,000
    writer = SummaryWriter(str(tmp_path / "her" / "tb" / "run_2"))
    for i in range(11):  # 0.5 CPU s per wall s
        writer.add_scalar("eval/process_cpu_seconds", 50.0 * i, walltime=T0 + 100.0 * i)
    writer.close()
    write_run(tmp_path / "cai", [(100.0 * i, 50.0 * i) for i in range(11)])  # 0.5 episodes / s
    writer = SummaryWriter(str(tmp_path / "cai" / "tb" / "run_2"))
    # 0.8 CPU s per wall s; the process restarts at t = 600 (a resume): its count starts from 0 again.
    for i in range(11):
        writer.add_scalar("eval/process_cpu_seconds", 80.0 * i if i <= 5 else 80.0 * (i - 6), walltime=T0 + 100.0 * i)
    for offset, cpu in ((150.0, 40.0), (550.0, 60.0), (1500.0, 99.0)):  # the last one is after the window
        writer.add_scalar("cai/worker_cpu_seconds", cpu, walltime=T0 + offset)
        writer.add_scalar("cai/wait_seconds", cpu / 10, walltime=T0 + offset)
        for tag in ("cai/train_seconds", "cai/rescore_seconds", "cai/n_batches"):
            writer.add_scalar(tag, 1.0, walltime=T0 + offset)
    writer.close()
    result = bench.compare([tmp_path / "her", tmp_path / "cai"])
    her, cai = result["runs"]["her"], result["runs"]["cai"]
    assert her["cpu_seconds_per_episode"] == pytest.approx(500.0 / 1000.0)
    assert her["worker_cpu_seconds_per_episode"] == 0.0
    # Main: 80 CPU s per 100 s except across the restart (600 -> 0 between t = 500 and 600): 9 × 80 = 720 s, plus
    # the worker's 100 s, over 500 episodes.
    assert cai["cpu_seconds_per_episode"] == pytest.approx((720.0 + 100.0) / 500.0)
    assert cai["worker_cpu_seconds_per_episode"] == pytest.approx(100.0 / 500.0)
    assert cai["wait_seconds_per_episode"] == pytest.approx(10.0 / 500.0)
    assert "1.640 (0.200)" in bench.format_table(result)
