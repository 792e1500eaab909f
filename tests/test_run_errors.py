"""Runs that fail safe: bad starts, edited configs on resume, and SIGINT / SIGTERM during training.

Every bad start exits 2 with one line naming the problem and leaves nothing that blocks the same command; a resume
checks ``config.yaml`` with the schema and against the configuration the run was started with; a signal ends the run
with a checkpoint from which it resumes exactly as the uninterrupted run.
"""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from helpers import TINY_RUN_OVERRIDES

from sb3_cai import cli
from sb3_cai.training import STARTED_CONFIG_FILE

ENV = "OneDSlide-v0"


def tiny(*extra: str) -> list[str]:
    """``--set`` arguments of the tiny test run, ``--no-progress-bar``, then ``extra``."""
    args = ["--no-progress-bar"]
    for item in TINY_RUN_OVERRIDES:
        args += ["--set", item]
    return [*args, *extra]


def run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    """``sb3-cai ARGV`` in-process: (exit code, stderr)."""
    code = cli.main(argv)
    return code, capsys.readouterr().err


# --------------------------------------------------------------------------------------------- bad starts


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--env", "Pendulum-v1"], "'Pendulum-v1' is not goal-conditioned"),
        (["--env", "CartPole-v1"], "'CartPole-v1' is not goal-conditioned"),
        (["--set", "agent.net_arch=[-3]"], "agent.net_arch=[-3] must be a list of positive integers"),
        (["--set", "agent.net_arch=[]"], "agent.net_arch=[] must be a list of positive integers"),
        (["--seed", "-1"], "seed=-1 is out of range"),
        (["--set", "agent.device=tpu"], "agent.device='tpu' is not a torch device"),
        (["--set", "cai.device=tpu"], "cai.device='tpu' is not a torch device"),
        (["--set", "agent.buffer_size=10"], "agent.buffer_size=10 holds less than one episode"),
        (["--n-envs", "2", "--set", "agent.buffer_size=45"], "agent.buffer_size=45 holds less than one episode of each env"),
        (["--set", "cai.max_var=0.5"], "cai.max_var=0.5 is out of range"),
        (["--set", "cai.model_batch_size=1"], "cai.model_batch_size=1 is out of range"),
        (["--set", "cai.n_candidates=1"], "cai.n_candidates=1 is out of range"),
        (
            ["--set", "cai.active_eps=0.6", "--set", "agent.random_eps=0.6"],
            "cai.active_eps=0.6 + agent.random_eps=0.6 = 1.2 exceeds 1",
        ),
    ],
)
def test_bad_start_is_one_line_and_leaves_nothing(
    argv: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # The bad value last: a later --set wins over the tiny run's own.
    command = ["train", "--preset", "cai-all", "--log-dir", str(tmp_path), "--episodes", "2", *tiny(), *argv]
    for _ in range(2):  # the same command again says the same, not "already holds a run"
        code, err = run(command, capsys)
        assert code == 2, err
        assert err.startswith("sb3-cai: error: ") and err.count("\n") == 1, err
        assert message in err, err
        assert list(tmp_path.iterdir()) == []


def test_action_space_is_checked_for_goal_envs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A goal-conditioned env with a Discrete action space (SB3's BitFlippingEnv) is refused before anything is made."""
    import gymnasium as gym
    from stable_baselines3.common.envs import BitFlippingEnv

    gym.register("TestBitFlipping-v0", entry_point=lambda: BitFlippingEnv(n_bits=4), max_episode_steps=4)
    try:
        code, err = run(["train", "--env", "TestBitFlipping-v0", "--log-dir", str(tmp_path), *tiny()], capsys)
    finally:
        gym.registry.pop("TestBitFlipping-v0")
    assert code == 2 and "has a Discrete action space" in err and err.count("\n") == 1, err
    assert list(tmp_path.iterdir()) == []


def test_failure_while_training_before_the_first_checkpoint_leaves_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """An error inside ``learn()`` before any checkpoint removes the run directory it made (nothing to resume)."""
    from stable_baselines3 import DDPG

    def broken_train(self: DDPG, gradient_steps: int, batch_size: int = 100) -> None:
        raise RuntimeError("boom")

    monkeypatch.setattr(DDPG, "train", broken_train)
    with pytest.raises(RuntimeError, match="boom"):
        cli.main(["train", "--preset", "her", "--log-dir", str(tmp_path), "--episodes", "12", *tiny()])
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------------------------- config edits on resume


@pytest.fixture(scope="module")
def stopped_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny ``cai-prio`` run of 10 episodes with its checkpoint at 10."""
    log_dir = tmp_path_factory.mktemp("runs")
    assert cli.main(["train", "--preset", "cai-prio", "--episodes", "10", "--log-dir", str(log_dir), *tiny()]) == 0
    return log_dir / f"{ENV}_cai-prio_s0"


def edited_copy(run_dir: Path, tmp_path: Path, edit: dict[str, dict[str, object] | object]) -> Path:
    import shutil

    target = tmp_path / run_dir.name
    shutil.copytree(run_dir, target)
    config = yaml.safe_load((target / "config.yaml").read_text())
    for key, value in edit.items():
        section, _, leaf = key.rpartition(".")
        (config[section] if section else config)[leaf] = value
    (target / "config.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
    return target


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        ({"eval.n_episode": 5}, "Unknown configuration key 'eval.n_episode'"),
        ({"eval.n_episodes": -5}, "eval.n_episodes=-5 is out of range"),
        ({"eval.every_episodes": "often"}, "'eval.every_episodes' expects an integer"),
        ({"agent.learning_rate": "fast"}, "'agent.learning_rate' expects a number"),
        ({"agent.learning_rate": 3e-4}, "agent.learning_rate changed from 0.001 to 0.0003"),
        ({"agent.gradient_steps": 7}, "agent.gradient_steps changed from 2 to 7"),
        ({"cai.alpha": 0.5}, "cai.alpha changed from 1.0 to 0.5"),
        ({"seed": 3}, "seed changed from 0 to 3"),
    ],
)
def test_resume_checks_the_edited_config(
    stopped_run: Path, tmp_path: Path, edit: dict[str, object], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    run_dir = edited_copy(stopped_run, tmp_path, edit)
    before = sorted(p.name for p in run_dir.rglob("*"))
    code, err = run(["train", "--resume", str(run_dir), "--episodes", "12"], capsys)
    assert code == 2, err
    assert err.startswith("sb3-cai: error: ") and err.count("\n") == 1, err
    assert message in err and "config.yaml" in err, err
    assert sorted(p.name for p in run_dir.rglob("*")) == before  # nothing written


def test_resume_applies_the_keys_that_may_change(
    stopped_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Evaluation and checkpoint settings may change: the resumed run evaluates with the edited ones."""
    run_dir = edited_copy(stopped_run, tmp_path, {"eval.every_episodes": 5, "checkpoint.every_episodes": 5})
    code, err = run(["train", "--resume", str(run_dir), "--episodes", "15"], capsys)
    assert code == 0, err
    episodes = [int(line.split(",")[0]) for line in (run_dir / "results.csv").read_text().splitlines()[1:]]
    assert episodes == [10, 15]
    started = yaml.safe_load((run_dir / STARTED_CONFIG_FILE).read_text())
    assert started["eval"]["every_episodes"] == 10  # what the run was started with stays on record


# --------------------------------------------------------------------------------------------- signals


#: The signal tests' run: one checkpoint at the end only, evaluations every 5 episodes, and enough gradient steps per
#: episode that the run is still going when the signal comes, also on a fast machine.
SIGNAL_RUN = ("--set", "checkpoint.every_episodes=1000", "--set", "eval.every_episodes=5", "--set", "agent.gradient_steps=50")


def signal_run_argv(log_dir: Path, episodes: int) -> list[str]:
    argv = ["train", "--preset", "cai-prio", "--episodes", str(episodes), "--log-dir", str(log_dir)]
    return argv + tiny(*SIGNAL_RUN)


def start_run(log_dir: Path, episodes: int, slow: bool = False) -> subprocess.Popen[str]:
    argv = signal_run_argv(log_dir, episodes)
    if slow:
        argv += ["--set", "agent.gradient_steps=5000"]  # seconds per episode: both signals come within one
    return subprocess.Popen(
        [sys.executable, "-m", "sb3_cai", *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )


def wait_for_rows(results: Path, n_rows: int, process: subprocess.Popen[str], timeout: float = 240.0) -> None:
    """Wait until ``results.csv`` has ``n_rows`` evaluation rows (the run is then past its warm-up)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if results.is_file() and len(results.read_text().splitlines()) - 1 >= n_rows:
            return
        assert process.poll() is None, process.communicate()
        time.sleep(0.2)
    process.kill()
    raise AssertionError("the run did not get far enough in time")


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_signal_writes_a_checkpoint_and_the_resume_is_the_uninterrupted_run(
    signum: int, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """SIGINT / SIGTERM in the middle of a run: the episode under way is finished, a checkpoint written, the exit code
    is 128 + the signal and the message says how to resume; the resumed run's results equal an uninterrupted run's."""
    interrupted = tmp_path / "interrupted"
    process = start_run(interrupted, episodes=25)
    run_dir = interrupted / f"{ENV}_cai-prio_s0"
    wait_for_rows(run_dir / "results.csv", 1, process)
    process.send_signal(signum)
    _, err = process.communicate(timeout=240)
    assert process.returncode == 128 + signum, err
    assert f"resume with: sb3-cai train --resume {run_dir}" in err
    assert signal.Signals(signum).name in err
    assert (run_dir / "checkpoint").is_dir()

    code, err = run(["train", "--resume", str(run_dir)], capsys)
    assert code == 0, err
    straight = tmp_path / "straight"
    assert cli.main(signal_run_argv(straight, 25)) == 0

    def rows(path: Path) -> list[list[str]]:
        return [line.split(",")[:4] for line in (path / "results.csv").read_text().splitlines()]

    assert rows(run_dir) == rows(straight / f"{ENV}_cai-prio_s0")


def test_second_ctrl_c_aborts_at_once(tmp_path: Path) -> None:
    # Slow episodes (many gradient steps), so that both signals arrive within one episode.
    process = start_run(tmp_path, episodes=2_000, slow=True)
    wait_for_rows(tmp_path / f"{ENV}_cai-prio_s0" / "results.csv", 1, process)
    process.send_signal(signal.SIGINT)
    time.sleep(0.3)
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=60)
    assert process.returncode == 130, err
    assert "aborted" in err
