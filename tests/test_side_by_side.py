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
