"""benchmarks/crossings.py: first crossings beside crossings that hold, how runs ended, medians over seeds."""

import json
from pathlib import Path

import pytest
from helpers import load_benchmark

crossings = load_benchmark("crossings")


def write_run(
    study: Path, name: str, success: list[float], episodes: int = 2_000, stop_at_success: float | None = None
) -> Path:
    """A run folder with evaluations every 200 episodes and a ``config.yaml`` with its budget."""
    run_dir = study / "runs" / name
    run_dir.mkdir(parents=True)
    rows = "".join(f"{200 * (i + 1)},{10_000 * (i + 1)},{s},-40.0,{i}.0\n" for i, s in enumerate(success))
    (run_dir / "results.csv").write_text("episode,timesteps,success_rate,mean_return,wall_time_s\n" + rows)
    stop = "null" if stop_at_success is None else stop_at_success
    (run_dir / "config.yaml").write_text(
        f"preset: x\nepisodes: {episodes}\neval:\n  every_episodes: 200\n  stop_at_success: {stop}\n  stop_consecutive: 1\n"
    )
    return run_dir


@pytest.fixture
def study(tmp_path: Path) -> Path:
    study = tmp_path / "study"
    # her s0: crosses 50 % once at 600 and falls back; holds from 1,200; ran its budget.
    write_run(study, "Env-v0_her_s0", [0.1, 0.2, 0.55, 0.3, 0.4, 0.5, 0.6, 0.7, 0.5, 0.45])
    # her s1: never reaches 50 %, stopped by hand at 1,000 of 2,000.
    write_run(study, "Env-v0_her_s1", [0.0, 0.1, 0.2, 0.3, 0.4])
    # cai-all s0: 50 % holds from 400; 80 % reached at 1,000 and the run ends there (stop_at_success 0.8).
    write_run(study, "Env-v0_cai-all_s0", [0.2, 0.5, 0.6, 0.7, 0.85], stop_at_success=0.8)
    # cai-all s1: 50 % at 800, only two evaluations before its end at 1,000 (stopped by hand).
    write_run(study, "Env-v0_cai-all_s1", [0.1, 0.2, 0.3, 0.5, 0.9])
    return study


def test_crossings_per_run(study: Path) -> None:
    runs = {(run.arm, run.seed): run for run in crossings.collect([study])}
    assert sorted(runs) == [("cai-all", 0), ("cai-all", 1), ("her", 0), ("her", 1)]
    her0 = crossings.report_run(runs["her", 0], (0.5, 0.8), 3)
    assert (her0.last_episode, her0.end, her0.end_text) == (2_000, "budget", "ran its budget of 2,000")
    half, high = her0.crossings
    assert (half.first, half.stays, half.status) == (600, 1_200, "held")
    assert (high.first, high.stays, high.status) == (None, None, "never")
    her1 = crossings.report_run(runs["her", 1], (0.5,), 3)
    assert (her1.end, her1.end_text) == ("stopped", "stopped at 1,000 of 2,000")
    assert her1.crossings[0].status == "never" and her1.crossings[0].lower_bound == 1_000
    cai0 = crossings.report_run(runs["cai-all", 0], (0.5, 0.8), 3)
    assert cai0.end == "stop_at_success"
    assert cai0.end_text == "stopped at 1,000 of 2,000: eval.stop_at_success=0.8"
    assert (cai0.crossings[0].first, cai0.crossings[0].stays) == (400, 400)
    assert (cai0.crossings[1].first, cai0.crossings[1].status, cai0.crossings[1].lower_bound) == (1_000, "open", 1_000)
    cai1 = crossings.report_run(runs["cai-all", 1], (0.5,), 3)
    assert (cai1.crossings[0].first, cai1.crossings[0].status, cai1.crossings[0].lower_bound) == (800, "open", 800)
    # The same evaluations with 2 in a row: the 50 % crossing at 800 holds.
    assert crossings.report_run(runs["cai-all", 1], (0.5,), 2).crossings[0].stays == 800
    # A crossing that fell back below at the run's end.
    fell = crossings.crossing([{"episode": 200, "success_rate": 0.6}, {"episode": 400, "success_rate": 0.2}], 0.5, 3)
    assert (fell.first, fell.stays, fell.status, fell.lower_bound) == (200, None, "not_held", 400)


def test_tables_cells_and_medians(study: Path, capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    out = tmp_path / "crossings.json"
    assert crossings.main([str(study), "--json", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "| Env-v0 | her | 0 | 2,000 | 0.45 | 600 | 1,200 | – | – | ran its budget of 2,000 |" in lines
    assert (
        "| Env-v0 | cai-all | 0 | 1,000 | 0.85 | 400 | 400 | 1,000 | – (stopped at 1,000) | "
        "stopped at 1,000 of 2,000: eval.stop_at_success=0.8 |"
    ) in lines
    assert (
        "| Env-v0 | cai-all | 1 | 1,000 | 0.90 | 800 | – (stopped at 1,000) | 1,000 | – (stopped at 1,000) | "
        "stopped at 1,000 of 2,000 |" in lines
    )
    # Medians of two seeds: cai-all 50 % first (400, 800) -> 600; stays (400, open from 800) -> at least 600.
    cai = next(line for line in lines if line.startswith("| Env-v0 | cai-all | 0, 1 |"))
    assert cai.startswith("| Env-v0 | cai-all | 0, 1 | 600 | ≥ 600 | 1,000 | ≥ 1,000 | s0: stopped at 1,000")
    her = next(line for line in lines if line.startswith("| Env-v0 | her | 0, 1 |"))
    assert her == "| Env-v0 | her | 0, 1 | ≥ 800 | ≥ 1,100 | ≥ 1,500 | ≥ 1,500 | s1: stopped at 1,000 of 2,000 |"
    payload = json.loads(out.read_text())
    assert payload["evaluations"] == 3 and len(payload["runs"]) == 4
    assert payload["arms"][0]["medians"][0] == {"threshold": 0.5, "first": "600", "stays": "≥ 600"}


def test_median_cell() -> None:
    assert crossings.median_cell([(4_000, True), (4_400, True), (4_000, True)]) == "4,000"
    # An unreached seed above the median does not change it; one that could move it makes it a lower bound.
    assert crossings.median_cell([(2_600, True), (2_400, True), (9_000, False)]) == "2,600"
    assert crossings.median_cell([(5_000, True), (4_600, False), (4_600, False)]) == "≥ 4,600"
    assert crossings.median_cell([(3_400, False), (5_800, True), (6_000, True), (6_600, False)]) == "≥ 5,900"
    assert crossings.median_cell([]) == "–"


def test_success_csv_relabel_and_duplicates(study: Path, tmp_path: Path) -> None:
    csv_path = tmp_path / "Env-v0_success.csv"
    csv_path.write_text("preset,seed,episode,success\nher,0,100,0.6\nher,0,200,0.7\nher,0,300,0.9\nher,5,100,0.0\n")
    with pytest.raises(SystemExit, match="her seed 0 is in both"):
        crossings.collect([study, csv_path])
    runs = crossings.collect([study, csv_path], {(str(csv_path), "her"): "her-old"}, env="mod:Env-v0", arms=["her-old"])
    assert [(run.arm, run.seed) for run in runs] == [("her-old", 0), ("her-old", 5)]
    report = crossings.report_run(runs[0], (0.5,), 3)
    assert (report.crossings[0].stays, report.end, report.end_text) == (100, "unknown", "stopped at 300 (budget not recorded)")
    with pytest.raises(SystemExit, match="not among the inputs"):
        crossings.collect([study], {(str(csv_path), "her"): "x"})
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit, match=r"no run folders with a results\.csv"):
        crossings.collect([tmp_path / "empty"])


def test_resumed_past_its_config_budget(tmp_path: Path) -> None:
    run_dir = write_run(tmp_path, "Env-v0_her_s0", [0.0] * 6, episodes=600)
    run = crossings.read_source(run_dir)[0]
    assert run.end() == ("budget", "ran to 1,200 (its config.yaml says 600)")


def test_run_folders_named_by_sb3_cai_train(tmp_path: Path) -> None:
    for parent, seed in (("runs", 0), ("screening/prio-reg", 1)):
        run_dir = tmp_path / parent / f"s{seed}"
        run_dir.mkdir(parents=True)
        (run_dir / "results.csv").write_text("episode,success_rate\n100,0.6\n200,0.7\n300,0.9\n")
        (run_dir / "config.yaml").write_text(f"preset: cai-prio\nenv: cai_envs:OneDSlide-v0\nseed: {seed}\nepisodes: 300\n")
    runs = crossings.collect([tmp_path])
    assert [(run.env, run.arm, run.seed, run.end()[0]) for run in runs] == [
        ("OneDSlide-v0", "cai-prio", 0, "budget"),
        ("OneDSlide-v0", "prio-reg", 1, "budget"),
    ]


def test_common_budget(study: Path, capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    runs = {(run.arm, run.seed): run for run in crossings.collect([study])}
    # her s0 cut at 800: its 50 % crossing at 600 fell back at 800, and the 1,200 hold lies past the budget.
    her0 = crossings.report_run(crossings.cut_at(runs["her", 0], 800), (0.5,), 3)
    assert (her0.last_episode, her0.last_success, her0.end, her0.end_text) == (
        800,
        0.3,
        "budget",
        "cut at the common budget of 800",
    )
    assert (her0.crossings[0].first, her0.crossings[0].status) == (600, "not_held")
    # her s1 ended at 1,000 (stopped by hand): against a common budget of 1,600 it ended early, said so.
    her1 = crossings.cut_at(runs["her", 1], 1_600)
    assert her1.end() == ("stopped", "stopped at 1,000 of 1,600")
    # A run that ended at success keeps that reason; one cut exactly at its last evaluation counts as cut.
    assert crossings.cut_at(runs["cai-all", 0], 1_600).end()[0] == "stop_at_success"
    assert crossings.cut_at(runs["cai-all", 1], 1_000).end() == ("budget", "cut at the common budget of 1,000")
    # A budget shorter than a run's own counts against it even when the run ran its own to the end.
    short = crossings.cut_at(crossings.read_source(write_run(tmp_path, "Env-v0_x_s0", [0.0] * 3, episodes=600))[0], 900)
    assert short.end() == ("budget", "ran its budget of 600")
    with pytest.raises(SystemExit, match="no evaluation at or before --budget 100"):
        crossings.cut_at(runs["her", 0], 100)
    out = tmp_path / "budget.json"
    assert crossings.main([str(study), "--budget", "800", "--arms", "her", "--json", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "| Env-v0 | her | 1 | 800 | 0.30 | – | – | – | – | cut at the common budget of 800 |" in lines
    # Medians at the budget: her s0 first at 600, s1 not by 800 (above 600, so the median is a lower bound).
    assert "| Env-v0 | her | 0, 1 | ≥ 700 | ≥ 800 | ≥ 800 | ≥ 800 | – |" in lines
    assert json.loads(out.read_text())["budget"] == 800
    with pytest.raises(SystemExit, match="--budget must be a positive number"):
        crossings.main([str(study), "--budget", "0"])
