"""``benchmarks/default_run.py``: the clear-learning criterion and the summary, on hand-made runs."""

import json
from pathlib import Path

import pytest
import yaml
from helpers import load_benchmark

from sb3_cai.presets import DEFAULT_RUN, make_config

default_run = load_benchmark("default_run")


def write_run(folder: Path, seed: int, success: list[float]) -> None:
    """A run folder with the default run's config and one evaluation row per 100 episodes."""
    run_dir = folder / f"s{seed}"
    run_dir.mkdir(parents=True)
    config = make_config(overrides={**DEFAULT_RUN, "seed": seed})
    (run_dir / "config.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
    rows = ["episode,timesteps,success_rate,mean_return,wall_time_s"]
    rows += [f"{100 * (i + 1)},{3000 * (i + 1)}.0,{s},-25.0,{10.0 * (i + 1)}" for i, s in enumerate(success)]
    (run_dir / "results.csv").write_text("\n".join(rows) + "\n")


def test_criterion_and_summary(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    # Seed 0 learns; seed 1's best (0.6 at episode 200) is inside the warm-up, so it does not count; seed 2 ends low.
    write_run(runs, 0, [0.0, 0.0, 0.2, 0.55, 0.3])
    write_run(runs, 1, [0.0, 0.6, 0.1, 0.45, 0.4])
    write_run(runs, 2, [0.0, 0.0, 0.9, 0.8, 0.25])
    loaded = {run["seed"]: run for run in default_run.load_runs(tmp_path, runs)}
    assert [loaded[s]["best_after_warmup"] for s in (0, 1, 2)] == [0.55, 0.45, 0.9]
    assert [loaded[s]["clear_learning"] for s in (0, 1, 2)] == [True, False, False]
    assert loaded[0]["wall_ms_per_episode"] == pytest.approx(1000 * 50.0 / 500)

    default_run.summarize(tmp_path)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["all_seeds_clear_learning"] is False
    best = [0.55, 0.45, 0.9]
    mean = sum(best) / 3
    std = (sum((b - mean) ** 2 for b in best) / 3) ** 0.5
    assert summary["best_after_warmup_mean_std"] == [round(mean, 3), round(std, 3)]
    assert (tmp_path / "success.png").stat().st_size > 0 and "| 1 |" in (tmp_path / "summary.md").read_text()
