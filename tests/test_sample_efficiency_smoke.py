"""Smoke test of the sample-efficiency runner (benchmarks/sample_efficiency.py): two tiny runs, then the summary."""

import csv
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from helpers import BENCHMARKS, load_benchmark

from sb3_cai.training import STOPPED_KEY

SCRIPT = BENCHMARKS / "sample_efficiency.py"


def test_sample_efficiency_smoke(tmp_path: Path) -> None:
    out = tmp_path / "se"
    command = [sys.executable, str(SCRIPT), "--env", "OneDSlide-v0", "--smoke", "--seeds", "0", "--out", str(out)]
    command += ["--arm", "prio-a0.5", "cai-prio", "cai.alpha=0.5"]
    result = subprocess.run(command, capture_output=True, text=True, timeout=600, check=False)
    assert result.returncode == 0, result.stdout + result.stderr
    with (out / "OneDSlide-v0_success.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    # 12 smoke episodes, evaluated every 4: episodes 4, 8, 12 for each of the two presets and the arm.
    assert sorted({(r["preset"], int(r["episode"])) for r in rows}) == sorted(
        (preset, episode) for preset in ("her", "cai-prio", "prio-a0.5") for episode in (4, 8, 12)
    )
    arm_config = yaml.safe_load((out / "runs" / "OneDSlide-v0_prio-a0.5_s0" / "config.yaml").read_text())
    assert (arm_config["preset"], arm_config["cai"]["alpha"]) == ("cai-prio", 0.5)
    assert all(0.0 <= float(r["success"]) <= 1.0 for r in rows)
    summary = json.loads((out / "OneDSlide-v0_summary.json").read_text())
    cai = summary["presets"]["cai-prio"]["seeds"]["0"]
    her = summary["presets"]["her"]["seeds"]["0"]
    assert cai["model_train_s"] > 0.0 and cai["rescore_s"] > 0.0  # the CAI run trained its model and rescored
    assert her["model_train_s"] == 0.0  # the baseline has no model
    assert summary["presets"]["prio-a0.5"]["seeds"]["0"]["model_train_s"] > 0.0
    assert (out / "OneDSlide-v0_success.png").stat().st_size > 1000
    # A second call resumes nothing (budget reached) and only re-summarizes.
    again = subprocess.run(command, capture_output=True, text=True, timeout=600, check=False)
    assert again.returncode == 0, again.stdout + again.stderr
    with (out / "runs" / "OneDSlide-v0_her_s0" / "results.csv").open() as handle:
        assert len(list(csv.DictReader(handle))) == 3
    # A summary of one arm still covers the whole study found in OUT/runs (the named arm first, the baseline).
    (out / "runs" / "OneDSlide-v0_her_s7.log").write_text("not a run directory\n")
    (out / "runs" / "FetchPush-v4_her_s0").mkdir()  # another env's run
    partial = [sys.executable, str(SCRIPT), "--env", "OneDSlide-v0", "--presets", "cai-prio", "--seeds", "0"]
    again = subprocess.run([*partial, "--out", str(out), "--summarize-only"], capture_output=True, text=True, check=False)
    assert again.returncode == 0, again.stdout + again.stderr
    summary = json.loads((out / "OneDSlide-v0_summary.json").read_text())
    assert list(summary["presets"]) == ["cai-prio", "her", "prio-a0.5"]
    assert all(list(entry["seeds"]) == ["0"] for entry in summary["presets"].values())
    with (out / "OneDSlide-v0_success.csv").open() as handle:
        assert len(list(csv.DictReader(handle))) == 9


def test_a_run_in_progress_is_not_restarted_by_a_second_runner(tmp_path: Path) -> None:
    bench = load_benchmark("sample_efficiency")
    runs = tmp_path / "runs"
    name = bench.run_name("OneDSlide-v0", "her", 0)
    run_dir = runs / name
    run_dir.mkdir(parents=True)
    (run_dir / "config.yaml").write_text("started, no checkpoint yet\n")  # what a runner would wipe and restart
    lock = runs / f"{name}.lock"
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    host = socket.gethostname()
    options = bench.RayOptions(address=None, workers=1, threads=1, retries=0)
    try:
        lock.write_text(str(other.pid))  # the format of the runner before Ray studies: a pid alone
        assert bench.claim_run(lock) == f"runner process {other.pid}"
        lock.write_text(f"{other.pid} {host}")
        assert bench.claim_run(lock) == f"runner process {other.pid}"
        # every run of the study is held elsewhere: nothing is launched (not even Ray), nothing is touched
        assert bench.run_study([bench.Job("OneDSlide-v0", ("her", "her", []), 0)], 5, runs, [], options) == [0]
        assert (run_dir / "config.yaml").read_text() == "started, no checkpoint yet\n"
        assert lock.read_text() == f"{other.pid} {host}"  # the other runner's lock is left alone
    finally:
        other.kill()
        other.wait()
    # The holder is gone: the lock is stale and is taken over (and then released by this process).
    assert bench.claim_run(lock) is None
    assert lock.read_text() == f"{os.getpid()} {host}"
    # A lock of another machine cannot be checked: it counts as held, and the message says what to do.
    lock.write_text(f"{os.getpid()} elsewhere.example")
    assert (
        bench.claim_run(lock) == f"runner process {os.getpid()} on elsewhere.example (remove the lock if that runner is gone)"
    )
    lock.unlink()


def test_a_run_stopped_at_success_is_finished_for_the_runner(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A checkpoint marked by ``eval.stop_at_success`` is not resumed (the resume would refuse), however large the
    budget; an unmarked checkpoint below the budget is, and one at the budget is finished."""
    bench = load_benchmark("sample_efficiency")
    runs = tmp_path / "runs"
    name = bench.run_name("OneDSlide-v0", "cai-prio", 0)
    (runs / name / "checkpoint").mkdir(parents=True)
    state = {"episodes_done": 400, "num_timesteps": 12_000, STOPPED_KEY: {"success_rate": 0.8, "episode": 400}}
    (runs / name / "checkpoint" / "state.json").write_text(json.dumps(state))
    arm = ("cai-prio", "cai-prio", [])
    assert bench.launch_command("OneDSlide-v0", arm, 0, 3000, runs, [], 1) is None
    assert "stopped at success at episode 400" in capsys.readouterr().out
    del state[STOPPED_KEY]
    (runs / name / "checkpoint" / "state.json").write_text(json.dumps(state))
    command = bench.launch_command("OneDSlide-v0", arm, 0, 3000, runs, [], 1)
    assert command == ["train", "--no-progress-bar", "--resume", str(runs / name), "--episodes", "3000"]
    assert bench.launch_command("OneDSlide-v0", arm, 0, 400, runs, [], 1) is None


def test_a_checkpoint_killed_while_moved_into_place_is_resumed_not_restarted(tmp_path: Path) -> None:
    """A kill between a checkpoint's manifest and its rename leaves it in ``checkpoint.next/``: the runner completes
    the save (as ``--resume`` would) and resumes, instead of taking the run for never checkpointed and wiping it."""
    bench = load_benchmark("sample_efficiency")
    runs = tmp_path / "runs"
    run_dir = runs / bench.run_name("OneDSlide-v0", "her", 0)
    (run_dir / "checkpoint.next").mkdir(parents=True)
    (run_dir / "config.yaml").write_text("preset: her\n")
    (run_dir / "checkpoint.next" / "state.json").write_text(json.dumps({"episodes_done": 10, "num_timesteps": 300}))
    (run_dir / "checkpoint.next" / "manifest.json").write_text(json.dumps({"episode": 10, "parts": {}}))
    command = bench.launch_command("OneDSlide-v0", ("her", "her", []), 0, 20, runs, [], 1)
    assert command is not None and "--resume" in command
    assert (run_dir / "checkpoint" / "state.json").is_file() and (run_dir / "config.yaml").is_file()
    # without a manifest the set is incomplete: the run has no checkpoint and starts again from an empty directory
    other = runs / bench.run_name("OneDSlide-v0", "her", 1)
    (other / "checkpoint.next").mkdir(parents=True)
    (other / "config.yaml").write_text("preset: her\n")
    command = bench.launch_command("OneDSlide-v0", ("her", "her", []), 1, 20, runs, ["eval.n_episodes=5"], 1)
    assert command is not None and "--preset" in command and command[-2:] == ["--set", "eval.n_episodes=5"]
    assert list(other.iterdir()) == []


def test_summary_table_shows_the_range_of_episodes_while_seeds_differ() -> None:
    script = load_benchmark("sample_efficiency")
    seed = dict.fromkeys(("final_success", "episodes_to_50", "episodes_to_80"), None)
    entry = dict.fromkeys(
        (
            "mean_final_success",
            "median_episodes_to_50",
            "median_episodes_to_80",
            "median_wall_s",
            "mean_online_roc_auc",
            "mean_online_ap",
            "mean_top10_priority_mass",
        ),
        None,
    )
    summary = {
        "env": "E",
        "presets": {
            "her": {**entry, "seeds": {"0": {**seed, "episodes_trained": 10000}, "1": {**seed, "episodes_trained": 10000}}},
            "cai": {**entry, "seeds": {"0": {**seed, "episodes_trained": 5600}, "1": {**seed, "episodes_trained": 400}}},
        },
    }
    table = script.summary_markdown(summary)
    assert "| her | 2 | 10000 |" in table and "| cai | 2 | 400–5600 |" in table


def test_arms_alone_are_a_study_and_nothing_is_an_error(tmp_path: Path) -> None:
    bench = load_benchmark("sample_efficiency")
    out = tmp_path / "se"
    common = ["--env", "OneDSlide-v0", "--seeds", "0", "--out", str(out), "--summarize-only"]
    arm = ["--presets", "--arm", "prio-a0.5", "cai-prio", "cai.alpha=0.5"]
    # no run has an evaluation yet: a summary of nothing is refused, and an earlier summary is not overwritten
    out.mkdir()
    (out / "OneDSlide-v0_summary.md").write_text("earlier summary")
    with pytest.raises(SystemExit, match=r"no evaluations of OneDSlide-v0 for arms \['prio-a0.5'\] and seeds \[0\]"):
        bench.main([*arm, *common])
    assert (out / "OneDSlide-v0_summary.md").read_text() == "earlier summary"
    # one evaluation of the arm alone makes it a study of its own
    run_dir = out / "runs" / "OneDSlide-v0_prio-a0.5_s0"
    run_dir.mkdir(parents=True)
    (run_dir / "results.csv").write_text("episode,timesteps,success_rate,mean_return,wall_time_s\n4,120,0.5,-10.0,3.0\n")
    assert bench.main([*arm, *common]) == 0
    summary = json.loads((out / "OneDSlide-v0_summary.json").read_text())
    assert list(summary["presets"]) == ["prio-a0.5"]
    assert summary["presets"]["prio-a0.5"]["seeds"]["0"]["final_success"] == 0.5
    # a run folder without TensorBoard events (as committed under results/): the time split is unknown, not zero
    seed_0 = summary["presets"]["prio-a0.5"]["seeds"]["0"]
    assert seed_0["total_s"] == 3.0
    assert seed_0["model_train_s"] is None and seed_0["rescore_s"] is None and seed_0["agent_and_env_s"] is None
    with pytest.raises(SystemExit, match="nothing to run"):
        bench.main(["--presets", *common])


def test_found_runs_parses_run_directories_of_one_env(tmp_path: Path) -> None:
    bench = load_benchmark("sample_efficiency")
    for name in ("OneDSlide-v0_cai-prio-a0.5_s12", "OneDSlide-v0_her_s0", "OneDSlide-v0_her_s2", "OneDSlide-v01_her_s3"):
        (tmp_path / name).mkdir()
    (tmp_path / "OneDSlide-v0_her_s1.log").write_text("")
    (tmp_path / "OneDSlide-v0_her_s4.lock").write_text("")
    assert bench.found_runs("cai_envs:OneDSlide-v0", tmp_path) == {"cai-prio-a0.5": [12], "her": [0, 2]}
    assert bench.study_arms_and_seeds("OneDSlide-v0", ["x"], [5], tmp_path) == (["x", "cai-prio-a0.5", "her"], [0, 2, 5, 12])
    assert bench.found_runs("OneDSlide-v0", tmp_path / "missing") == {}


def test_failed_runs_set_the_exit_status_and_never_overwrite_a_summary(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    bench = load_benchmark("sample_efficiency")
    out = tmp_path / "se"
    out.mkdir()
    (out / "OneDSlide-v0_summary.md").write_text("earlier summary")
    codes = {"her": 0, "cai-prio": 1}
    monkeypatch.setattr(bench, "run_study", lambda jobs, *rest: [codes[job.arm[0]] for job in jobs])
    command = ["--env", "OneDSlide-v0", "--presets", "her", "cai-prio", "--seeds", "0", "--out", str(out), "--episodes", "4"]
    # every run "ran" but none left an evaluation: no summary of nothing, the earlier one stays
    with pytest.raises(SystemExit, match=r"no evaluations of OneDSlide-v0 for arms \['her', 'cai-prio'\]"):
        bench.main(command)
    assert (out / "OneDSlide-v0_summary.md").read_text() == "earlier summary"
    # the baseline has an evaluation, the CAI run failed: the summary is written and the exit status is 1
    run_dir = out / "runs" / "OneDSlide-v0_her_s0"
    run_dir.mkdir(parents=True)
    (run_dir / "results.csv").write_text("episode,timesteps,success_rate,mean_return,wall_time_s\n4,120,0.25,-10.0,3.0\n")
    assert bench.main(command) == 1
    summary = json.loads((out / "OneDSlide-v0_summary.json").read_text())
    assert summary["presets"]["her"]["seeds"]["0"]["final_success"] == 0.25
    assert summary["presets"]["cai-prio"]["seeds"] == {}
    codes["cai-prio"] = 0
    assert bench.main(command) == 0


def test_a_study_of_several_envs_is_summarized_per_env(tmp_path: Path) -> None:
    bench = load_benchmark("sample_efficiency")
    out = tmp_path / "se"
    header = "episode,timesteps,success_rate,mean_return,wall_time_s\n"
    for env_id, success in (("OneDSlide-v0", 0.5), ("FetchPush-v4", 0.75)):
        run_dir = out / "runs" / bench.run_name(env_id, "her", 0)
        run_dir.mkdir(parents=True)
        (run_dir / "results.csv").write_text(header + f"4,120,{success},-10.0,3.0\n")
    command = ["--env", "OneDSlide-v0", "FetchPush-v4", "--presets", "her", "--seeds", "0", "--out", str(out)]
    assert bench.main([*command, "--summarize-only"]) == 0
    for env_id, success in (("OneDSlide-v0", 0.5), ("FetchPush-v4", 0.75)):
        summary = json.loads((out / f"{env_id}_summary.json").read_text())
        assert (summary["env"], summary["presets"]["her"]["seeds"]["0"]["final_success"]) == (env_id, success)
    # an env without evaluations is an error naming it; the others are still summarized
    (out / "FetchPush-v4_summary.json").unlink()
    with pytest.raises(SystemExit, match=r"no evaluations of FetchPickAndPlace-v4 for arms \['her'\]"):
        bench.main(["--env", "FetchPickAndPlace-v4", "FetchPush-v4", *command[3:], "--summarize-only"])
    assert (out / "FetchPush-v4_summary.json").is_file() and not (out / "FetchPickAndPlace-v4_summary.json").exists()


def _hand_made_run(
    runs: Path, name: str, successes: dict[int, float], stop_at_success: float | None = None, consecutive: int = 1
) -> Path:
    """A run directory with a ``config.yaml`` (a 100-episode budget) and a ``results.csv`` of these evaluations."""
    run_dir = runs / name
    run_dir.mkdir(parents=True)
    config = {"episodes": 100, "eval": {"stop_at_success": stop_at_success, "stop_consecutive": consecutive}}
    (run_dir / "config.yaml").write_text(yaml.safe_dump(config))
    lines = ["episode,timesteps,success_rate,mean_return,wall_time_s"]
    lines += [f"{episode},{episode * 50},{success},-10.0,{episode / 10}" for episode, success in successes.items()]
    (run_dir / "results.csv").write_text("\n".join(lines) + "\n")
    return run_dir


def test_summary_says_from_when_success_stays_and_which_runs_stopped_early_and_why(tmp_path: Path) -> None:
    bench = load_benchmark("sample_efficiency")
    runs, out = tmp_path / "runs", tmp_path
    # reaches 50 % at 20 but drops at 30; stays from 40 (40, 50, 60); 80 % at 60, dropped at 70, stays from 80
    curve = (0.2, 0.6, 0.4, 0.6, 0.7, 0.9, 0.7, 0.85, 0.9, 0.95)
    _hand_made_run(runs, "OneDSlide-v0_her_s0", dict(zip(range(10, 101, 10), curve, strict=True)))
    _hand_made_run(runs, "OneDSlide-v0_her_s1", {20: 0.5, 40: 0.55, 60: 0.6})  # interrupted at 60 of 100
    # ended by eval.stop_at_success=0.8 (two evaluations in a row) at 30; no checkpoint kept (as under results/)
    _hand_made_run(runs, "OneDSlide-v0_cai-prio_s0", {10: 0.5, 20: 0.8, 30: 0.9}, stop_at_success=0.8, consecutive=2)
    # has a stop_at_success but did not reach it: stopped otherwise
    _hand_made_run(runs, "OneDSlide-v0_cai-prio_s1", {10: 0.3, 20: 0.6, 30: 0.5}, stop_at_success=0.9)
    # the checkpoint says it stopped at success
    run_dir = _hand_made_run(runs, "OneDSlide-v0_cai-prio_s2", {10: 0.2, 20: 0.6}, stop_at_success=0.5)
    (run_dir / "checkpoint").mkdir()
    (run_dir / "checkpoint" / "state.json").write_text(json.dumps({"episodes_done": 20, STOPPED_KEY: {"episode": 20}}))
    summary = bench.summarize("OneDSlide-v0", ["her", "cai-prio"], [0, 1, 2], runs, out, 100)
    her, cai = summary["presets"]["her"], summary["presets"]["cai-prio"]
    seeds = {key: (her["seeds"][0][key], her["seeds"][1][key]) for key in ("episodes_to_50", "episodes_to_stay_50")}
    assert seeds == {"episodes_to_50": (20, 20), "episodes_to_stay_50": (40, 20)}
    assert (her["seeds"][0]["episodes_to_80"], her["seeds"][0]["episodes_to_stay_80"]) == (60, 80)
    assert her["seeds"][1]["episodes_to_stay_80"] is None
    assert (her["median_episodes_to_stay_50"], her["median_episodes_to_stay_80"]) == (30.0, None)
    assert (her["median_episodes_to_50"], her["median_episodes_to_80"]) == (20.0, None)
    stops = {
        (preset, seed): (entry["last_evaluated_episode"], entry["stopped_early"], entry["stop_reason"])
        for preset, preset_entry in summary["presets"].items()
        for seed, entry in preset_entry["seeds"].items()
    }
    assert stops == {
        ("her", 0): (100, False, None),
        ("her", 1): (60, True, "unfinished"),
        ("cai-prio", 0): (30, True, "stop_at_success"),
        ("cai-prio", 1): (30, True, "unfinished"),
        ("cai-prio", 2): (20, True, "stop_at_success"),
    }
    # two evaluations at ≥ 80 % before the stop: reached, but not for three evaluations in a row
    assert (cai["seeds"][0]["episodes_to_80"], cai["seeds"][0]["episodes_to_stay_80"]) == (20, None)
    assert cai["seeds"][0]["episodes_to_stay_50"] == 10 and cai["median_episodes_to_stay_50"] is None
    saved = json.loads((out / "OneDSlide-v0_summary.json").read_text())
    assert saved["presets"]["cai-prio"]["seeds"]["0"]["stop_reason"] == "stop_at_success"
    table = (out / "OneDSlide-v0_summary.md").read_text().splitlines()
    header = [cell.strip() for cell in table[2].split("|")[1:-1]]
    assert header[4:9] == ["median episodes to 50 %", "stays ≥ 50 % from", "to 80 %", "stays ≥ 80 % from", "stopped early"]
    her_row = [cell.strip() for cell in table[4].split("|")[1:-1]]
    assert her_row[:9] == ["her", "2", "60–100", "0.77", "20", "30", "–", "–", "s1 at 60"]
    cai_row = [cell.strip() for cell in table[5].split("|")[1:-1]]
    assert cai_row[8] == "s0 at 30 (at success), s1 at 30, s2 at 20 (at success)"
    # without the study's budget each run's own (config.yaml) decides
    again = bench.summarize("OneDSlide-v0", ["her"], [0, 1], runs, out)
    assert [entry["stopped_early"] for entry in again["presets"]["her"]["seeds"].values()] == [False, True]


def test_compare_summarizes_arms_of_another_study_first_without_running_them(tmp_path: Path) -> None:
    bench = load_benchmark("sample_efficiency")
    header = "episode,timesteps,success_rate,mean_return,wall_time_s\n"
    main_study, replay = tmp_path / "main", tmp_path / "replay"
    # the other study: HER (seeds 0, 1; crosses 50 % at 8 in seed 0) and a CAI arm; this study: one EBP seed
    for study, arm, seed, successes in (
        (main_study, "her", 0, (0.25, 0.5)),
        (main_study, "her", 1, (0.0, 0.25)),
        (main_study, "cai-prio-es", 0, (0.5, 0.75)),
        (replay, "her-ebp", 0, (0.25, 0.25)),
    ):
        run_dir = study / "runs" / bench.run_name("OneDSlide-v0", arm, seed)
        run_dir.mkdir(parents=True)
        rows = "".join(f"{4 * (i + 1)},{120 * (i + 1)},{s},-10.0,{3.0 * (i + 1)}\n" for i, s in enumerate(successes))
        (run_dir / "results.csv").write_text(header + rows)
    command = ["--env", "OneDSlide-v0", "--presets", "her-ebp", "--seeds", "0", "--out", str(replay), "--summarize-only"]
    assert bench.main([*command, "--compare", str(main_study), "her", "cai-prio-es"]) == 0
    summary = json.loads((replay / "OneDSlide-v0_summary.json").read_text())
    # compared arms first (HER the baseline of the ratios), their seeds found in their own folder
    assert list(summary["presets"]) == ["her", "cai-prio-es", "her-ebp"]
    assert sorted(summary["presets"]["her"]["seeds"]) == ["0", "1"]
    assert summary["presets"]["her"]["seeds"]["0"]["episodes_to_50"] == 8
    assert summary["presets"]["cai-prio-es"]["seeds"]["0"]["episodes_to_50"] == 4
    assert summary["presets"]["her-ebp"]["seeds"]["0"]["final_success"] == 0.25
    with (replay / "OneDSlide-v0_success.csv").open() as handle:
        assert {row["preset"] for row in csv.DictReader(handle)} == {"her", "cai-prio-es", "her-ebp"}
    # nothing was written into the other study's folder
    assert sorted(p.name for p in main_study.iterdir()) == ["runs"]
    # malformed or ambiguous comparisons are one-line errors
    with pytest.raises(SystemExit, match="--compare takes STUDY_DIR ARM"):
        bench.main([*command, "--compare", str(main_study)])
    with pytest.raises(SystemExit, match="arm 'her-ebp' is given twice"):
        bench.main([*command, "--compare", str(replay), "her-ebp"])
    with pytest.raises(SystemExit, match="no run of arm 'her-per' on OneDSlide-v0"):
        bench.main([*command, "--compare", str(main_study), "her-per"])


def test_summarizing_again_keeps_what_only_the_event_files_gave(tmp_path: Path) -> None:
    bench = load_benchmark("sample_efficiency")
    runs, out = tmp_path / "runs", tmp_path
    _hand_made_run(runs, "OneDSlide-v0_cai-prio_s0", {10: 0.2, 20: 0.6})
    _hand_made_run(runs, "OneDSlide-v0_cai-prio_s1", {10: 0.3, 20: 0.4})
    first = bench.summarize("OneDSlide-v0", ["cai-prio"], [0, 1], runs, out)
    assert all(first["presets"]["cai-prio"]["seeds"][seed]["model_train_s"] is None for seed in (0, 1))
    # as if the first summary had read event files that are gone now
    path = out / "OneDSlide-v0_summary.json"
    saved = json.loads(path.read_text())
    for seed, train_s in (("0", 12.5), ("1", 7.0)):
        saved["presets"]["cai-prio"]["seeds"][seed].update(model_train_s=train_s, rescore_s=1.5, online_roc_auc=0.9)
    path.write_text(json.dumps(saved))
    # seed 1 trained further since: its earlier figures belong to a shorter run and are not taken
    with (runs / "OneDSlide-v0_cai-prio_s1" / "results.csv").open("a") as results:
        results.write("30,1500,0.7,-10.0,3.0\n")
    again = bench.summarize("OneDSlide-v0", ["cai-prio"], [0, 1], runs, out)
    seed0, seed1 = again["presets"]["cai-prio"]["seeds"][0], again["presets"]["cai-prio"]["seeds"][1]
    assert (seed0["model_train_s"], seed0["rescore_s"], seed0["online_roc_auc"]) == (12.5, 1.5, 0.9)
    assert seed0["tensorboard_figures"].startswith("from the earlier summary")
    assert again["presets"]["cai-prio"]["mean_online_roc_auc"] == 0.9  # the arm's figures follow the seed's
    assert (seed1["model_train_s"], seed1["online_roc_auc"]) == (None, None) and "tensorboard_figures" not in seed1
    # a run that has event files again reads them, never the earlier summary
    (runs / "OneDSlide-v0_cai-prio_s0" / "tb").mkdir()
    (runs / "OneDSlide-v0_cai-prio_s0" / "tb" / "events.out.tfevents.0").write_bytes(b"")
    third = bench.summarize("OneDSlide-v0", ["cai-prio"], [0, 1], runs, out)
    assert third["presets"]["cai-prio"]["seeds"][0]["online_roc_auc"] is None
