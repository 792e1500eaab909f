"""benchmarks/schedule_equivalence.py: the priority comparison against closed forms, and a smoke run."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import BENCHMARKS, load_benchmark

SCRIPT = BENCHMARKS / "schedule_equivalence.py"


def test_compare_priorities_closed_form() -> None:
    bench = load_benchmark("schedule_equivalence")
    # Rank priorities with alpha 1 over 3 episodes: (1, 1/2, 1/3) / (11/6) = (6, 3, 2) / 11.
    # Reversing the order swaps the first and last probability: TV = (|6 - 2| + |2 - 6|) / 22 = 4/11.
    out = bench.compare_priorities(np.array([3.0, 2.0, 1.0]), np.array([1.0, 2.0, 3.0]), top=1)
    assert out["tv_distance"] == pytest.approx(4 / 11)
    assert out["spearman"] == pytest.approx(-1.0)
    assert out["top_overlap"] == 0.0
    # A monotone transformation of the scores keeps every rank: same distribution, same top set.
    scores = np.random.default_rng(0).normal(size=50)
    same = bench.compare_priorities(scores, np.exp(3 * scores) + 1)
    assert same["tv_distance"] == pytest.approx(0.0, abs=1e-12)
    assert same["spearman"] == pytest.approx(1.0)
    assert same["top_overlap"] == 1.0
    # Swapping the two best episodes moves (1 - 1/2) / H_50 of the mass each way.
    swapped = scores.copy()
    first, second = np.argsort(-scores)[:2]
    swapped[first], swapped[second] = scores[second], scores[first]
    harmonic = np.sum(1.0 / np.arange(1, 51))
    assert bench.compare_priorities(scores, swapped)["tv_distance"] == pytest.approx(0.5 / harmonic)
    with pytest.raises(ValueError, match="same length"):
        bench.compare_priorities(np.ones(3), np.ones(4))


def test_schedule_equivalence_smoke(tmp_path: Path) -> None:
    out = tmp_path / "equivalence.json"
    command = [sys.executable, str(SCRIPT), "--smoke", "--json", str(out)]
    result = subprocess.run(command, capture_output=True, text=True, timeout=300, check=False)
    assert result.returncode == 0, result.stdout + result.stderr
    stored = json.loads(out.read_text())
    rounds = stored["rounds"]
    # Smoke schedule: rounds at episodes 2, 4, 6 and 8; 60 minibatches before episode 4, 30 after.
    assert [r["episodes"] for r in rounds] == [2, 4, 6, 8]
    assert [r["full"]["n_batches"] for r in rounds] == [60, 60, 30, 30]
    assert [r["full-seed1"]["n_batches"] for r in rounds] == [60, 60, 30, 30]
    for r in rounds:
        assert r["transitions"] == 50 * r["episodes"]
        assert 0 < r["early"]["n_batches"] <= r["full"]["n_batches"]
        for key in ("early_vs_full", "full-seed1_vs_full", "full_rescored_vs_full"):
            assert 0.0 <= r[key]["tv_distance"] <= 1.0
            assert -1.0 <= r[key]["spearman"] <= 1.0
