"""Smoke runs of the influence-detection benchmark and example at tiny sizes (every stage, a few seconds of compute)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(args: list[str], cwd: Path) -> str:
    env = dict(os.environ, MPLBACKEND="Agg", OMP_NUM_THREADS="1")
    result = subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, f"{args} failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result.stdout


def test_benchmark_smoke_every_stage_and_resume(tmp_path: Path) -> None:
    """Data (agent + labelled chunks), models, eval and report on 1D-Slide; a second run finds everything cached."""
    script = str(ROOT / "benchmarks" / "influence_detection.py")
    common = [
        "--env",
        "OneDSlide-v0",
        "--smoke",
        "--seeds",
        "1",
        "--out",
        str(tmp_path / "out"),
        "--cache",
        str(tmp_path / "cache"),
    ]
    _run([script, *common], cwd=tmp_path)
    out = tmp_path / "out" / "smoke" / "OneDSlide-v0"
    for name in ("summary.md", "summary.json", "metrics.json", "curves.png", "k_noise.png", "data_summary.json", "run.json"):
        assert (out / name).is_file(), name
    rows = json.loads((out / "metrics.json").read_text())
    methods = {r["method"] for r in rows}
    assert {"cai_k8", "cai_k16", "cai_k32", "cai_k64", "entropy", "contact_flag", "displacement"} <= methods
    # The displacement reference is ROC-AUC of ‖Δ achieved goal‖ of the cached test steps against their labels.
    from helpers import load_benchmark
    from sklearn.metrics import roc_auc_score

    bench = load_benchmark("influence_detection")
    cached = np.load(tmp_path / "cache" / "smoke" / "OneDSlide-v0" / "test_labels.npz")
    row = next(r for r in rows if r["method"] == "displacement" and r["subset"] == "all")
    assert row["roc_auc"] == pytest.approx(roc_auc_score(cached["label"], cached["displacement"]))
    assert (cached["displacement"] >= 0).all() and cached["displacement"].max() > 0
    # The moved / not-moved split covers every test step once, with each part's positive share.
    split = json.loads((out / "summary.json").read_text())["tables"]["moved_split"]
    moved = cached["displacement"] > bench.MOVED_THRESHOLD
    assert split["moved"]["share"] + split["not moved"]["share"] == pytest.approx(1.0)
    assert split["moved"]["share"] == pytest.approx(moved.mean())
    assert split["moved"]["positive_share"] == pytest.approx(cached["label"][moved].mean())
    assert {r["noise"] for r in rows} == {0.0, 0.05, 0.1, 0.2}
    data = json.loads((out / "data_summary.json").read_text())
    assert data["test"]["random"]["episodes"] > 0 and data["test"]["agent"]["episodes"] > 0
    models = sorted((tmp_path / "cache" / "smoke" / "OneDSlide-v0" / "models").glob("*.pt"))
    mtimes = [m.stat().st_mtime for m in models]
    # Resume: every stage is cached, so nothing is retrained.
    _run([script, *common, "--stages", "data,models,eval"], cwd=tmp_path)
    assert [m.stat().st_mtime for m in models] == mtimes


def test_example_runs(tmp_path: Path) -> None:
    """The user-facing example at tiny sizes writes its figure and prints both metrics."""
    png = tmp_path / "example.png"
    stdout = _run(
        [str(ROOT / "examples" / "influence_detection.py"), "--episodes", "10", "--batches", "5", "--out", str(png)], tmp_path
    )
    assert png.is_file()
    assert "CAI (K=64): ROC-AUC" in stdout and "predictive entropy: ROC-AUC" in stdout


def test_noise_on_inputs_keeps_the_target_clean() -> None:
    """``transitions``: state noise moves input and target together; input-only noise leaves the target exact."""
    from helpers import load_benchmark

    bench = load_benchmark("influence_detection")
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(3, 5, 4))  # 3 episodes, 4 steps + final state, goal = dimensions 1 and 2
    data = {
        "obs": obs,
        "achieved_goal": obs[..., [1, 2]],
        "actions": rng.uniform(-1, 1, size=(3, 4, 2)),
        "has_influence": np.zeros((3, 4), dtype=bool),
        "is_contact": np.zeros((3, 4), dtype=bool),
        "source": np.zeros(3, dtype=np.int64),
    }
    clean_delta = (obs[:, 1:, [1, 2]] - obs[:, :-1, [1, 2]]).reshape(12, 2)
    std = np.full(4, 0.5)
    clean = bench.transitions(data, [1, 2])
    states = bench.transitions(data, [1, 2], std, seed=3)
    inputs = bench.transitions(data, [1, 2], std, seed=3, noisy_target=False)
    np.testing.assert_allclose(clean["delta_goal"], clean_delta, rtol=1e-6)
    np.testing.assert_allclose(inputs["delta_goal"], clean_delta, rtol=1e-6)
    np.testing.assert_array_equal(inputs["obs"], states["obs"])  # the same noise draw on the inputs
    assert np.abs(inputs["obs"] - clean["obs"]).mean() > 0.2
    # With state noise the target is the difference of the noisy goal dimensions of consecutive inputs.
    noisy_obs = states["obs"].reshape(3, 4, 4)
    np.testing.assert_allclose(
        states["delta_goal"].reshape(3, 4, 2)[:, :-1], noisy_obs[:, 1:, [1, 2]] - noisy_obs[:, :-1, [1, 2]], atol=1e-6
    )


def test_data_stage_rejects_unknown_splits(tmp_path: Path) -> None:
    """``build_all(splits=...)`` names the split it does not know instead of building nothing."""
    from helpers import load_benchmark

    common = load_benchmark("common")
    plan = common.make_plan("FetchRotTable-v0", smoke=True)
    assert plan.goal_obs_index == [3, 4, 5] and plan.target_scale == 50.0
    with pytest.raises(ValueError, match=r"unknown splits \['tset'\]"):
        common.build_all(tmp_path, plan, stages=("data",), splits=("tset",))
