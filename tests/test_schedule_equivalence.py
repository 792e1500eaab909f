"""benchmarks/schedule_equivalence.py: a smoke run (its priority comparison is tested in test_bench_common.py)."""

import json
import subprocess
import sys
from pathlib import Path

from helpers import BENCHMARKS

SCRIPT = BENCHMARKS / "schedule_equivalence.py"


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
