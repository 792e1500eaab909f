"""benchmarks/bench_model_training.py: float32, fused Adam and bfloat16 training compared on a set with known influence."""

import json
from pathlib import Path

import numpy as np
from helpers import load_benchmark


def test_smoke_report_compares_the_variants(tmp_path: Path) -> None:
    bench = load_benchmark("bench_model_training")
    report = bench.main(["--smoke", "--json", str(tmp_path / "report.json"), "--profile", "bfloat16-fused"])
    assert json.loads((tmp_path / "report.json").read_text())["speed"].keys() == report["speed"].keys()
    speed = report["speed"]
    assert set(speed) == {"float32", "float32-fused", "bfloat16-fused"}
    assert speed["float32"]["speedup_vs_float32"] == 1.0
    assert all(row["ms_per_minibatch"] > 0 and np.isfinite(row["speedup_vs_float32"]) for row in speed.values())
    quality = report["quality"]
    assert set(quality) == {"float32", "float32-fused", "bfloat16-fused", "float32-seed1"}
    # The synthetic set's influence (the action moves the target exactly where obs[0] > 0) is found by every variant.
    assert all(row["roc_auc"] > 0.9 for row in quality.values()), quality
    # Fused Adam is the same update up to rounding: the same model, so (almost) the same priorities.
    assert quality["float32-fused"]["vs_float32"]["tv_distance"] < 0.02
    assert abs(quality["float32-fused"]["heldout_nll"] - quality["float32"]["heldout_nll"]) < 0.01
    assert all(np.isfinite(row["heldout_nll"]) for row in quality.values())


def test_synthetic_labels_are_the_moved_steps() -> None:
    bench = load_benchmark("bench_model_training")
    data = bench.synthetic_data(50, seed=1)
    assert data.obs.shape == (1000, 25) and data.delta.shape == (1000, 3) and data.n_episodes == 50
    # Where obs[0] <= 0 only the 1e-4 noise moves the target (below the 1 mm threshold except in the far tail).
    assert data.moved[data.obs[:, 0] <= 0].mean() < 0.01
    assert data.moved[data.obs[:, 0] > 0].mean() > 0.9


def test_profile_lists_the_matrix_products() -> None:
    bench = load_benchmark("bench_model_training")
    table = bench.profile_variant(bench.synthetic_data(10), "float32", batches=3, batch_size=32)
    assert "aten::addmm" in table or "aten::mm" in table
