"""benchmarks/profile_split.py: sampled stacks sorted into the agent's work and CAI's, seconds and ratios."""

import json
from pathlib import Path

import pytest
from helpers import load_benchmark

profile_split = load_benchmark("profile_split")

MAIN = "<module> (sb3-cai:8);main (sb3_cai/cli.py:114)"
LEARN = MAIN + ";DDPG.learn (stable_baselines3/ddpg/ddpg.py:129);OffPolicyAlgorithm.learn (off_policy_algorithm.py:347)"
ROLLOUT = LEARN + ";OffPolicyAlgorithm.collect_rollouts (stable_baselines3/common/off_policy_algorithm.py:580)"
TRAIN = LEARN + ";HookedTD3.train (sb3_cai/ddpg.py:114)"
CALLBACK = ROLLOUT + ";CallbackList._on_rollout_end (stable_baselines3/common/callbacks.py:220)"


def write_raw(path: Path, counts: dict[str, int]) -> Path:
    path.write_text("".join(f"{stack} {count}\n" for stack, count in counts.items()))
    return path


def test_classify_takes_the_first_matching_category() -> None:
    classify = profile_split.classify
    # The bonus runs inside replay sampling inside the agent's update: it is counted as the bonus.
    sample = TRAIN + ";CAIHerReplayBuffer.sample (sb3_cai/buffers.py:200)"
    assert classify(sample) == "replay sampling"
    assert classify(sample + ";CAIBonusWrapper.compute_reward (sb3_cai/wrappers.py:98)") == "bonus"
    assert classify(TRAIN + ";Adam.step (torch/optim/adam.py:1)") == "actor and critic updates"
    assert classify(ROLLOUT + ";VecEnv.step (stable_baselines3/common/vec_env/base_vec_env.py:222)") == "env step"
    # A synchronous round, a pipelined round's hand-over and the wait for the worker inside it.
    assert classify(CALLBACK + ";CAIModelTrainingCallback.train_round (sb3_cai/callbacks.py:350)") == "model rounds"
    handover = CALLBACK + ";CAIModelTrainingCallback._hand_over (sb3_cai/callbacks.py:441)"
    assert classify(handover) == "round hand-over"
    assert classify(handover + ";PipelinedRounds.collect (sb3_cai/influence/pipeline.py:565)") == "waiting for the worker"
    assert classify(LEARN + ";something_else (x.py:1)") == "other (in learn)"
    assert classify(MAIN + ";build_agent (sb3_cai/training.py:10)") == "start-up and shut-down"
    assert classify("_bootstrap (threading.py:1002);_AsyncWriterThread._run (tensorboard/x.py:1)") == "other threads"


def test_split_seconds_shares_and_ratios(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    env = ROLLOUT + ";VecEnv.step (stable_baselines3/common/vec_env/base_vec_env.py:222)"
    her = write_raw(tmp_path / "her.txt", {TRAIN: 300, env: 100, MAIN + ";build_agent (t.py:1)": 40, " ": 0})
    rounds = CALLBACK + ";CAIModelTrainingCallback.train_round (sb3_cai/callbacks.py:350)"
    cai = write_raw(tmp_path / "cai.txt", {TRAIN: 310, env: 110, rounds: 180, "_bootstrap (threading.py:1)": 25})
    her_split = profile_split.split(her, 50)
    assert her_split["learn_s"] == pytest.approx(8.0)  # 400 samples at 50 per second; start-up left out
    assert her_split["start_up_s"] == pytest.approx(0.8)
    assert her_split["shares"]["actor and critic updates"] == pytest.approx(0.75)
    cai_split = profile_split.split(cai, 50)
    assert (cai_split["learn_s"], cai_split["agent_side_s"]) == (pytest.approx(12.0), pytest.approx(8.4))
    assert cai_split["other_threads_s"] == pytest.approx(0.5)
    ratios = profile_split.compare({"her": her_split, "cai": cai_split})
    assert ratios["cai"] == {"learn_vs_first": pytest.approx(1.5), "agent_side_vs_first": pytest.approx(1.05)}
    out = tmp_path / "split.json"
    assert profile_split.main(["--from-raw", f"her={her}", f"cai={cai}", "--out", str(tmp_path), "--json", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "| model rounds | 0.0 s (0.0 %) | 3.6 s (30.0 %) |" in lines
    assert "| agent's side (without model rounds) vs the first | 1.00× | 1.05× |" in lines
    assert json.loads(out.read_text())["ratios"]["cai"]["learn_vs_first"] == pytest.approx(1.5)


def test_bad_input(tmp_path: Path) -> None:
    bad = tmp_path / "bad.txt"
    bad.write_text(TRAIN + " many\n")
    with pytest.raises(ValueError, match=r"bad\.txt:1: expected 'stack count'"):
        profile_split.split(bad, 50)
    with pytest.raises(SystemExit, match="NAME=FILE"):
        profile_split.main(["--from-raw", "no-equals-sign"])


def test_seconds_per_training_episode(tmp_path: Path) -> None:
    """From SB3's ``rollout/`` dumps (timesteps, wall time): episodes of 50 steps, 0.5 s each after the warm-up."""
    from torch.utils.tensorboard import SummaryWriter

    run_dir = tmp_path / "runs" / "her"
    writer = SummaryWriter(str(run_dir / "tb" / "DDPG_1"))
    for episode in range(0, 500, 4):
        wall = 100.0 + (0.1 * episode if episode <= 200 else 20.0 + 0.5 * (episode - 200))  # warm-up is faster
        writer.add_scalar("rollout/ep_len_mean", 50.0, global_step=50 * episode, walltime=wall)
    writer.close()
    (run_dir / "config.yaml").write_text("agent:\n  warmup_episodes: 200\n")
    assert profile_split.seconds_per_episode(run_dir) == pytest.approx(0.5)  # from episode 250 on
    assert profile_split.seconds_per_episode(run_dir, after=10_000) is None  # no dumps in the window
    assert profile_split.seconds_per_episode(tmp_path / "missing") is None
