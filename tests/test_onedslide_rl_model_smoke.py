"""Smoke test of benchmarks/onedslide_rl_model.py (tiny random-policy data, tiny models)."""

import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "onedslide_rl_model.py"


def test_onedslide_rl_model_smoke() -> None:
    result = subprocess.run([sys.executable, str(SCRIPT), "--smoke"], capture_output=True, text=True, timeout=300, check=False)
    assert result.returncode == 0, result.stdout + result.stderr
    rows = [line.split() for line in result.stdout.splitlines()[1:] if line.strip()]
    assert [(int(r[0]), r[2]) for r in rows] == [
        (20, "fetch-rl-4x256-tanh"),
        (20, "slide-4x128-relu-sn"),
        (60, "fetch-rl-4x256-tanh"),
        (60, "slide-4x128-relu-sn"),
    ]
    for row in rows:
        auc, ap = float(row[4]), float(row[5])
        assert 0.0 <= auc <= 1.0 and 0.0 < ap <= 1.0
