"""Smoke test of benchmarks/performance_report.py: every benchmark at smoke size, then the generated page."""

import json
import re
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "performance_report.py"


def test_performance_report_smoke(tmp_path: Path) -> None:
    page = tmp_path / "page.md"
    command = [sys.executable, str(SCRIPT), "--smoke", "--json-dir", str(tmp_path / "json"), "--page", str(page)]
    result = subprocess.run(command, capture_output=True, text=True, timeout=600, check=False)
    assert result.returncode == 0, result.stdout + result.stderr
    text = page.read_text()
    for heading in ("## Scoring", "## Labelling", "## Training overhead"):
        assert heading in text
    # Every table row carries measured numbers, and the page states the machine and the commands.
    assert re.search(r"\| 1 \| 25 \| [\d,]+ \| [\d,]+ \(\d+\) \| [\d.]+% \|", text)
    assert "FetchPush-v4" in text and "| her |" in text and "| cai |" in text
    assert "python benchmarks/bench_labels.py --smoke" in text
    for script in ("bench_scoring.py", "bench_labels.py", "bench_overhead.py"):  # each run line names its machine
        assert re.search(rf"python benchmarks/{script} --smoke` — .*; .+, \d+ logical CPUs, .+; Python 3", text), script
    stored = json.loads((tmp_path / "json" / "labels.json").read_text())
    assert stored["results"]["FetchPush-v4"]["label_cpu_mean_ms"] > 0
    # --render-only rebuilds the same page from the stored JSON.
    page.unlink()
    again = subprocess.run([*command, "--render-only"], capture_output=True, text=True, timeout=120, check=False)
    assert again.returncode == 0, again.stderr
    assert page.read_text() == text
