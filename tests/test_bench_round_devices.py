"""Smoke test of benchmarks/bench_round_devices.py: the per-episode figures follow from the measured unit costs."""

from pathlib import Path

import pytest
import torch as th
from helpers import load_benchmark


def test_round_devices_smoke_figures_agree_with_each_other(tmp_path: Path) -> None:
    bench = load_benchmark("bench_round_devices")
    out = tmp_path / "round.json"
    argv = ["--smoke", "--minibatches-per-episode", "10", "--transitions-per-episode", "300", "--agent-seconds", "0.5"]
    report = bench.main([*argv, "--json", str(out)])
    assert out.is_file()
    # cuda is measured where torch sees a GPU and skipped (not an error) elsewhere
    assert sorted(report["devices"]) == (["cpu", "cuda"] if th.cuda.is_available() else ["cpu"])
    for figures in report["devices"].values():
        assert figures["ms_per_minibatch"] > 0 and figures["us_per_transition"] > 0
        round_s = 10 * figures["ms_per_minibatch"] / 1e3 + 300 * figures["us_per_transition"] / 1e6
        assert figures["round_s_per_episode"] == pytest.approx(round_s)
        assert figures["pipelined_bound_s_per_episode"] == pytest.approx(max(0.5, round_s))
        assert figures["synchronous_s_per_episode"] == pytest.approx(0.5 + round_s)


def test_round_devices_reports_the_precision_each_device_trained_in() -> None:
    bench = load_benchmark("bench_round_devices")
    from sb3_cai.influence.trainer import resolve_precision

    report = bench.main(["--smoke", "--devices", "cpu", "--precision", "auto", "--fused-adam"])
    cpu = report["devices"]["cpu"]
    # "auto" is bfloat16 only where the CPU has it natively: the report says which one this machine used
    assert cpu["precision"] == resolve_precision("auto", "cpu") and cpu["fused_adam"] is True
    assert bench.main(["--smoke", "--devices", "cpu"])["devices"]["cpu"]["precision"] == "float32"
