"""Smoke runs of the examples (``--smoke``: seconds each), as a user runs them: a fresh interpreter in a scratch folder."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def run_example(name: str, args: list[str], cwd: Path) -> str:
    """Run ``examples/NAME ARGS`` in ``cwd``; return its stdout (fails the test on a non-zero exit)."""
    env = {**os.environ, "MPLBACKEND": "Agg", "OMP_NUM_THREADS": "1"}
    result = subprocess.run(
        [sys.executable, str(EXAMPLES / name), *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=600
    )
    assert result.returncode == 0, f"{name} failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result.stdout


def assert_png(path: Path) -> None:
    assert path.is_file(), path
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert path.stat().st_size > 5_000  # a drawn figure, not an empty canvas


def test_plain_api(tmp_path: Path) -> None:
    out = run_example("plain_api.py", ["--smoke", "--out", "saved"], tmp_path)
    assert "eval success" in out and "CAI rounds" in out
    assert "sampled with p =" in out and "top 1% of episodes" in out
    assert "loaded: 16 episodes with their scores, CAI model at episode 16" in out
    assert "continued to episode 21" in out
    for name in ("model.zip", "replay_buffer.pkl", "cai_model.pt", "vecnormalize.pkl"):
        assert (tmp_path / "saved" / name).is_file(), name


def test_compare_presets(tmp_path: Path) -> None:
    out = run_example("compare_presets.py", ["--smoke", "--workers", "2", "--log-dir", "runs", "--out", "cmp.png"], tmp_path)
    assert "her seed 0: success" in out and "cai-prio seed 0: success" in out
    assert_png(tmp_path / "cmp.png")
    for preset in ("her", "cai-prio"):
        rows = (tmp_path / "runs" / "OneDSlide-v0" / f"{preset}_s0" / "results.csv").read_text().splitlines()
        assert [row.split(",")[0] for row in rows[1:]] == ["4", "8", "12"]
    # A second call reuses the finished runs and only plots.
    again = run_example("compare_presets.py", ["--smoke", "--log-dir", "runs", "--out", "cmp2.png"], tmp_path)
    assert "after 12 episodes" in again
    assert_png(tmp_path / "cmp2.png")


def test_cai_over_time(tmp_path: Path) -> None:
    out = run_example("cai_over_time.py", ["--smoke", "--model", "m.pt", "--out", "slide.png"], tmp_path)
    assert "states with influence" in out and "trained 50 minibatches" in out
    assert_png(tmp_path / "slide.png")
    assert (tmp_path / "m.pt").is_file()
    again = run_example("cai_over_time.py", ["--smoke", "--model", "m.pt", "--out", "slide2.png"], tmp_path)
    assert "loaded the model from m.pt" in again
    assert_png(tmp_path / "slide2.png")


@pytest.mark.slow  # MuJoCo with counterfactual probes: about 15 s of CPU
def test_cai_over_time_fetch(tmp_path: Path) -> None:
    pytest.importorskip("gymnasium_robotics")
    args = ["--smoke", "--env", "FetchPickAndPlace-v4", "--episodes", "4", "--batches", "20", "--out", "fetch.png"]
    out = run_example("cai_over_time.py", args, tmp_path)
    if "skipping" in out:
        pytest.skip("cai_envs.InfluenceLabelWrapper is not available")
    assert "states with influence" in out
    assert_png(tmp_path / "fetch.png")
