"""Smoke test of benchmarks/bench_active_exploration.py and the share it reports."""

import re

from helpers import has_cxx_compiler, run_benchmark_smoke


def test_bench_active_exploration_smoke() -> None:
    out = run_benchmark_smoke("bench_active_exploration.py").stdout
    step = re.search(r"OneDSlide-v0: env step (\d+) µs", out)
    assert step is not None and int(step.group(1)) >= 0
    decisions = re.findall(r"n_envs (\d+): active decision (\d+) µs = ([\d.]+) × the env steps; at ε = 0.3 ([\d.]+) %", out)
    assert [n for n, *_ in decisions] == ["1", "4"]
    compiled = re.findall(r"n_envs (\d+), compiled: active decision (\d+) µs = ([\d.]+) × .*\(compiled in ([\d.]+) s", out)
    if has_cxx_compiler():
        assert [n for n, *_ in compiled] == ["1", "4"]
    else:  # said, not left out silently
        assert not compiled and "compiled: not measured" in out
    for _, _, ratio, share in decisions:
        # share = ε·d / (env + ε·d) with d / env = ratio: the printed figures agree with each other.
        expected = 100 * 0.3 * float(ratio) / (1 + 0.3 * float(ratio))
        assert abs(float(share) - expected) < 0.2
