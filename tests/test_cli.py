"""Tests of the ``sb3-cai`` command line: presets, config output, errors, tiny training runs and resuming.

Training runs are tiny (5 warm-up episodes, 30 model minibatches per round, 32-unit networks) and run in-process
through :func:`sb3_cai.cli.main` except where the entry point itself is under test.
"""

from __future__ import annotations

import json
import os
import pickle
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import gymnasium_robotics  # noqa: F401  (imported here: its one-time import notice on stderr must not land in a captured error)
import numpy as np
import pytest
import torch as th
import yaml
from helpers import TINY_RUN_OVERRIDES
from stable_baselines3 import HerReplayBuffer
from stable_baselines3.common.save_util import load_from_pkl, load_from_zip_file
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from torch import nn
from torch.nn.utils import parametrize

from sb3_cai import cli, training
from sb3_cai import evaluation as evaluation_module
from sb3_cai.buffers import CAIHerReplayBuffer
from sb3_cai.callbacks import ActiveExplorationCallback, CAIDiagnosticsCallback, CAIModelTrainingCallback
from sb3_cai.components import training_callback_kwargs
from sb3_cai.config import DEFAULTS, ConfigError, parse_overrides
from sb3_cai.ebp import EnergyHerReplayBuffer
from sb3_cai.evaluation import RESULT_FIELDS, read_results
from sb3_cai.influence import CAIModel
from sb3_cai.per import PrioritizedDDPG, PrioritizedHerReplayBuffer
from sb3_cai.presets import DEFAULT_RUN, PRESETS, make_config
from sb3_cai.training import STOPPED_KEY
from sb3_cai.wrappers import CAIBonusWrapper

REPO = Path(__file__).resolve().parents[1]
ENV = "OneDSlide-v0"

TINY = TINY_RUN_OVERRIDES


def tiny_args(*extra: str) -> list[str]:
    """``--set`` arguments of :data:`TINY` plus ``--no-progress-bar``, followed by ``extra``."""
    args = ["--no-progress-bar"]
    for item in TINY:
        args += ["--set", item]
    return [*args, *extra]


def run_cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    """Run ``sb3-cai ARGV`` in-process; return (exit code, stdout, stderr)."""
    code = cli.main(argv)
    out, err = capsys.readouterr()
    return code, out, err


# --------------------------------------------------------------------------------------------- presets and config


def test_presets_lists_every_preset(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run_cli(["presets"], capsys)
    assert code == 0
    names = [line.split()[0] for line in out.strip().splitlines()]
    assert names == list(PRESETS)
    assert "prioritization: rank" in out.splitlines()[names.index("cai-prio")]


@pytest.mark.parametrize("preset", list(PRESETS))
def test_config_output_is_yaml_equal_to_make_config(preset: str, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run_cli(["config", "--preset", preset, "--env", ENV], capsys)
    assert code == 0
    assert yaml.safe_load(out) == make_config(preset, ENV)


def test_config_overrides_files_and_flags(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    override_file = tmp_path / "my.yaml"
    override_file.write_text("agent:\n  gradient_steps: 40\n  learning_rate: 3.0e-4\neval:\n  n_episodes: 7\n")
    argv = ["config", "--preset", "cai-all", "--env", "FetchPush-v4", "--seed", "3", "--episodes", "11"]
    argv += ["--config", str(override_file), "--set", "agent.gradient_steps=5", "--set", "cai.hidden_sizes=[64, 64]"]
    code, out, _ = run_cli(argv, capsys)
    assert code == 0
    expected = make_config(
        "cai-all",
        "FetchPush-v4",
        {
            "seed": 3,
            "episodes": 11,
            "agent": {"gradient_steps": 5, "learning_rate": 3e-4},  # --set wins over the file
            "eval": {"n_episodes": 7},
            "cai": {"hidden_sizes": [64, 64]},
        },
    )
    config = yaml.safe_load(out)
    assert config == expected
    assert config["cai"]["target_scale"] == 50.0  # the env's setting survives the overrides


@pytest.mark.parametrize(
    ("env_id", "hidden", "activation", "input_norm", "sn_hidden", "var_range"),
    [
        ("OneDSlide-v0", [128] * 4, nn.ReLU, False, True, (1e-6, 5.0)),  # Table S1's 1D-Slide network
        ("FetchPush-v4", [256] * 4, nn.Tanh, True, False, (1e-8, 200.0)),  # the RL network of the paper
        ("FetchRotTable-v0", [386] * 4, nn.Tanh, True, False, (1e-8, 200.0)),
    ],
)
def test_env_model_architecture_reaches_the_model(
    env_id: str, hidden: list[int], activation: type, input_norm: bool, sn_hidden: bool, var_range: tuple[float, float]
) -> None:
    """The env's forward-model settings travel from the configuration to the CAIModel the callback builds."""
    kwargs = training_callback_kwargs(make_config("cai-prio", env_id))["model_kwargs"]
    model = CAIModel(4, 2, 3, **kwargs)
    linears = [m for m in model.modules() if isinstance(m, nn.Linear)]
    assert [layer.out_features for layer in linears[: len(hidden)]] == hidden
    assert sum(isinstance(m, activation) for m in model.modules()) == len(hidden)
    assert (model.input_norm is not None) is input_norm
    assert [parametrize.is_parametrized(layer) for layer in linears[: len(hidden)]] == [sn_hidden] * len(hidden)
    assert (model.min_var, model.max_var) == var_range


def test_exponent_notation_in_set_is_a_number(capsys: pytest.CaptureFixture[str]) -> None:
    """PyYAML reads ``3e-4`` (no dot) as a string; ``--set`` must still take it as the number the help shows."""
    code, out, err = run_cli(["config", "--set", "agent.learning_rate=3e-4", "--set", "cai.min_var=1e-6"], capsys)
    assert code == 0, err
    config = yaml.safe_load(out)
    assert config["agent"]["learning_rate"] == 3e-4
    assert config["cai"]["min_var"] == 1e-6


def test_config_without_arguments_is_the_short_default_run(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run_cli(["config"], capsys)
    assert code == 0
    config = yaml.safe_load(out)
    assert config == make_config(overrides=DEFAULT_RUN)
    assert (config["preset"], config["env"]) == (DEFAULTS["preset"], DEFAULTS["env"]) == ("cai-prio", "OneDSlide-v0")
    # The measured default (docs/results_sample_efficiency.md, "The default run"), written out.
    assert (config["episodes"], config["cai"]["prioritization"], config["cai"]["alpha"]) == (1_000, "rank", 0.5)
    assert (config["agent"]["action_l2_penalty"], config["agent"]["q_target_clip"]) == (1.0, "sparse")
    assert (config["eval"]["every_episodes"], config["eval"]["n_episodes"]) == (100, 100)
    # An override on top of the default run wins.
    _, out, _ = run_cli(["config", "--set", "cai.alpha=0.7"], capsys)
    assert yaml.safe_load(out)["cai"]["alpha"] == 0.7 and yaml.safe_load(out)["episodes"] == 1_000
    # With an explicit preset the budget is the env's.
    _, out, _ = run_cli(["config", "--preset", "her"], capsys)
    assert yaml.safe_load(out)["episodes"] == 3_000


#: The table of docs/presets.md: prioritization, bonus, active exploration, random ε, HER relabeling.
PRESET_TABLE: dict[str, tuple[str, bool, bool, float, bool]] = {
    "her": ("uniform", False, False, 0.3, True),
    "cai-prio": ("rank", False, False, 0.3, True),
    "cai-prio-fast": ("rank", False, False, 0.3, True),
    "cai-prio-es": ("rank", False, False, 0.3, True),
    "cai-bonus": ("uniform", True, False, 0.3, True),
    "cai-active": ("uniform", False, True, 0.0, True),
    "cai-prio-bonus": ("rank", True, False, 0.3, True),
    "cai-prio-active": ("rank", False, True, 0.0, True),
    "cai-all": ("rank", True, True, 0.0, True),
    "cai-all-es": ("rank", True, True, 0.0, True),
    "cai-all-es-pipe": ("rank", True, True, 0.0, True),
    "cai-intrinsic": ("uniform", True, False, 0.3, False),
    "her-per": ("uniform", False, False, 0.3, True),
    "her-ebp": ("uniform", False, False, 0.3, True),
}

#: ``replay.prioritization`` of the presets that set it (the others: ``none``), and how docs/presets.md names it.
REPLAY_PRESETS = {"her-per": "per", "her-ebp": "ebp"}
REPLAY_DOC_NAMES = {"per": "PER", "ebp": "EBP"}


#: ``cai`` keys added to sb3-cai after the runs of tests/data/preset_runs were saved, with their defaults.
ADDED_SINCE_THE_RUNS = {"device": "auto", "pipeline": False, "round_lag": 90, "active_compile": False, "worker_threads": 1}


def model_round_settings(config: dict[str, Any]) -> tuple[Any, ...]:
    """How the model-training callback built from ``config`` ends and rescores a round: early stopping, validation
    interval, check before the round, restore the best weights, newest-episodes rescoring, trainer precision / Adam."""
    kwargs = training_callback_kwargs(config)
    rounds = tuple(
        kwargs["round_settings"][key] for key in ("early_stopping", "validation_every", "validate_first", "restore_best")
    )
    return (*rounds, kwargs["rescore_newest_only"], kwargs["trainer_kwargs"])


def test_cai_prio_fast_is_cai_prio_with_the_cheap_model_rounds_of_the_fetchpush_runs() -> None:
    """``cai-prio-fast`` is the ``--arm cai-prio-fast cai-prio ...`` of the FetchPush runs in the results page (their
    saved config), except that it asks for bfloat16 model training only where the hardware has it (``"auto"``; the
    runs' Xeon has AVX-512 BF16 and named bfloat16), and the model-training callback it builds gets those settings."""
    fast = make_config("cai-prio-fast", "FetchPush-v4")
    arm = make_config(
        "cai-prio",
        "FetchPush-v4",
        {
            "cai": {
                "early_stopping": True,
                "validation_every": 500,
                "validate_first": True,
                "restore_best": True,
                "rescore_newest_only": 1000,
                "model_precision": "auto",
                "model_fused_adam": True,
            }
        },
    )
    assert fast["preset"] == "cai-prio-fast"
    assert {**fast, "preset": "cai-prio"} == arm
    run_dir = REPO / "tests" / "data" / "preset_runs" / "FetchPush-v4_cai-prio-fast_s0"
    saved = yaml.safe_load((run_dir / "config.yaml").read_text())
    assert {**saved["cai"], **ADDED_SINCE_THE_RUNS} == {**fast["cai"], "model_precision": "bfloat16"}
    assert model_round_settings(fast) == (True, 500, True, True, 1000, {"lr": 8e-4, "precision": "auto", "fused": True})
    # The paper's own preset keeps the paper's procedure.
    paper = make_config("cai-prio", "FetchPush-v4")
    assert model_round_settings(paper) == (
        False,
        1000,
        False,
        False,
        None,
        {"lr": 8e-4, "precision": "float32", "fused": False},
    )


@pytest.mark.parametrize(("preset", "arm_of"), [("cai-prio-es", "cai-prio"), ("cai-all-es", "cai-all")])
def test_es_presets_are_the_arms_of_the_fetchpickandplace_runs(preset: str, arm_of: str) -> None:
    """``cai-prio-es`` / ``cai-all-es`` are the ``--arm NAME PRESET cai.early_stopping=true cai.rescore_newest_only=1000``
    runs of the results page: the same configuration as those runs' saved config.yaml, apart from the run's own keys,
    and the model-training callback gets the paper's rounds with early stopping."""
    config = make_config(preset, "FetchPickAndPlace-v4")
    assert config["preset"] == preset
    arm = make_config(arm_of, "FetchPickAndPlace-v4", {"cai": {"early_stopping": True, "rescore_newest_only": 1000}})
    assert {**config, "preset": arm_of} == arm
    run_dir = REPO / "tests" / "data" / "preset_runs" / f"FetchPickAndPlace-v4_{preset}_s0"
    saved = yaml.safe_load((run_dir / "config.yaml").read_text())
    for section in ("agent", "her", "cai", "eval"):
        added = ADDED_SINCE_THE_RUNS if section == "cai" else {}
        assert {**saved[section], **added} == config[section], section
    assert model_round_settings(config) == (
        True,
        1000,
        False,
        False,
        1000,
        {"lr": 8e-4, "precision": "float32", "fused": False},
    )


def test_preset_table_matches_the_docs() -> None:
    assert set(PRESET_TABLE) == set(PRESETS)
    rows = {}
    for line in (REPO / "docs" / "presets.md").read_text().splitlines():
        match = re.match(r"\| `([a-z-]+)` \| (.*?) \| (.*?) \| (.*?) \|", line)
        if match and match.group(1) in PRESETS:
            rows[match.group(1)] = match.groups()[1:]
    assert set(rows) == set(PRESETS)
    for preset, (prioritization, bonus, active, _, _) in PRESET_TABLE.items():
        doc_prio, doc_bonus, doc_active = rows[preset]
        replay = REPLAY_PRESETS.get(preset)
        assert doc_prio.startswith(REPLAY_DOC_NAMES[replay] if replay else prioritization), preset
        assert (doc_bonus != "–") == bonus, preset
        assert (doc_active != "–") == active, preset


@pytest.mark.parametrize("preset", list(PRESETS))
def test_preset_effective_configuration_and_components(preset: str) -> None:
    """Each preset's configuration and the components the runner builds from it follow docs/presets.md."""
    prioritization, bonus, active, random_eps, her = PRESET_TABLE[preset]
    config = make_config(preset, ENV, {"agent": {"net_arch": [8]}, "cai": {"hidden_sizes": [8]}})
    assert config["cai"]["prioritization"] == prioritization
    assert config["cai"]["bonus"] is bonus
    assert config["cai"]["active"] is active
    assert config["agent"]["random_eps"] == random_eps
    assert config["her"]["enabled"] is her
    if preset == "cai-intrinsic":
        assert config["cai"]["extrinsic_scale"] == 0.0

    env = training.make_vec_env(config)
    try:
        agent = training.build_agent(config, env, tensorboard_log=None)
        buffer = agent.replay_buffer
        uses_cai = prioritization != "uniform" or bonus or active
        replay = REPLAY_PRESETS.get(preset, "none")
        assert config["replay"]["prioritization"] == replay
        expected_buffer = {"per": PrioritizedHerReplayBuffer, "ebp": EnergyHerReplayBuffer}.get(
            replay, CAIHerReplayBuffer if uses_cai else HerReplayBuffer
        )
        assert type(buffer) is expected_buffer
        if replay == "per":
            assert isinstance(agent, PrioritizedDDPG)
        assert buffer.n_sampled_goal == (4 if her else 0)  # type: ignore[union-attr]
        if uses_cai:
            assert buffer.prioritization == prioritization  # type: ignore[union-attr]
        assert env.has_attr("cai_bonus_enabled") is bonus  # what the buffer looks up to hand scores to the reward
        assert agent.learning_starts == 200 * 30
        assert (agent.gamma, agent.tau, agent.batch_size, agent.gradient_steps) == (0.98, 0.05, 256, 20)
        assert np.allclose(agent.action_noise._sigma, 0.2)  # type: ignore[union-attr]
    finally:
        env.close()
    assert _has_wrapper(training.make_env_factory(ENV, 0, config)(), CAIBonusWrapper) is bonus
    assert not _has_wrapper(training.make_env_factory(ENV, 0, None)(), CAIBonusWrapper)  # evaluation: no bonus

    training_callback, diagnostics, exploration = training.build_cai_callbacks(config)
    assert isinstance(training_callback, CAIModelTrainingCallback) is uses_cai
    assert isinstance(diagnostics, CAIDiagnosticsCallback) is uses_cai
    assert isinstance(exploration, ActiveExplorationCallback)
    assert exploration.eps == (0.3 if active else 0.0)
    assert exploration.random_eps == random_eps


def _has_wrapper(env: Any, wrapper: type) -> bool:
    while hasattr(env, "env"):
        if isinstance(env, wrapper):
            return True
        env = env.env
    return False


# --------------------------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--preset", "nope"], "Unknown preset 'nope'"),
        (["--env", "NoSuchEnv-v0"], "Unknown environment 'NoSuchEnv-v0'"),
        (["--env", "cai_envs:NoSuchEnv-v0"], "importing 'cai_envs' did not register 'NoSuchEnv-v0'"),
        (["--env", "no_such_module:FetchRotTable-v0"], "cannot import module 'no_such_module'"),
        (["--set", "agent.no_such_key=1"], "agent.no_such_key"),
        (["--set", "nosection.key=1"], "nosection"),
        (["--set", "agent.learning_rate=fast"], "'agent.learning_rate' expects a number"),
        (["--set", "agent.learning_rate=nan"], "'agent.learning_rate' expects a finite number"),
        (["--set", "cai.min_var=0"], "cai.min_var=0.0 is out of range"),
        (["--set", "cai.max_var=1e-9"], "cai.max_var=1e-09 is out of range"),
        (["--set", "cai.input_norm=3"], "'cai.input_norm' expects true/false"),
        (["--set", "agent.gradient_steps=2.5"], "'agent.gradient_steps' expects an integer"),
        (["--set", "cai.bonus=3"], "'cai.bonus' expects true/false"),
        (["--set", "agent.learning_rate=null"], "'agent.learning_rate'"),
        (["--set", "agent.gamma=1.5"], "agent.gamma=1.5 is out of range"),
        (["--set", "cai.active_eps=-0.1"], "cai.active_eps=-0.1 is out of range"),
        (["--episodes", "0"], "episodes=0 is out of range"),
        (["--algo", "ppo"], "algo='ppo'"),
        (["--set", "cai.schedule=[[5, 30, 0.0]]"], "cai.schedule"),
        (["--set", "cai.rescore_newest_only=many"], "cai.rescore_newest_only"),
        (["--set", "cai.activation=sigmoidish"], "cai.activation"),
        (["--set", "cai.validation_every=0"], "cai.validation_every=0 is out of range"),
        (["--set", "cai.validate_first=1"], "cai.validate_first' expects true/false"),
        (["--set", "cai.min_delta=-0.5"], "cai.min_delta=-0.5 is out of range"),
        (["--set", "noequals"], "noequals"),
    ],
)
def test_bad_input_is_a_clear_error(argv: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for command in ("config", "train"):
        extra = ["--log-dir", str(tmp_path)] if command == "train" else []
        code, out, err = run_cli([command, *argv, *extra], capsys)
        assert code == 2, (command, out, err)
        assert message in err, err
        assert err.startswith("sb3-cai: error: ") and err.count("\n") == 1  # one line, no traceback
    assert list(tmp_path.iterdir()) == []  # no run directory left behind


def test_missing_config_file_is_an_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run_cli(["config", "--config", str(tmp_path / "absent.yaml")], capsys)
    assert code == 2 and "absent.yaml" in err
    (tmp_path / "bad.yaml").write_text("agent: [unclosed\n")
    code, _, err = run_cli(["config", "--config", str(tmp_path / "bad.yaml")], capsys)
    assert code == 2 and "bad.yaml" in err and "not valid YAML" in err


def test_unwritable_log_dir(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    regular_file = tmp_path / "a_file"
    regular_file.write_text("not a folder")
    code, _, err = run_cli(["train", *tiny_args("--episodes", "2", "--log-dir", str(regular_file / "runs"))], capsys)
    assert code == 2
    assert "Cannot write to the log dir" in err and "a_file" in err


# --------------------------------------------------------------------------------------------- a tiny run


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny ``cai-all`` run of 20 episodes (CAI rounds at episodes 10, 15, 20; checkpoints at 10 and 20)."""
    log_dir = tmp_path_factory.mktemp("runs")
    argv = ["train", "--preset", "cai-all", "--env", ENV, "--episodes", "20", "--log-dir", str(log_dir), *tiny_args()]
    assert cli.main(argv) == 0
    return log_dir / f"{ENV}_cai-all_s0"


def copy_run(run_dir: Path, tmp_path: Path) -> Path:
    """A private copy of a run directory (tests that change or extend it must not touch the shared one)."""
    target = tmp_path / run_dir.name
    shutil.copytree(run_dir, target)
    return target


def test_run_directory_contents(trained_run: Path) -> None:
    assert yaml.safe_load((trained_run / "config.yaml").read_text()) == make_config(
        "cai-all", ENV, {"episodes": 20, "progress_bar": False, **_tiny_overrides()}
    )
    checkpoint = trained_run / "checkpoint"
    names = {"model.zip", "vecnormalize.pkl", "cai_model.pt", "replay_buffer.pkl", "state.json"}
    assert names <= {path.name for path in checkpoint.iterdir()}
    assert not [path for path in checkpoint.iterdir() if ".tmp" in path.name]  # atomic writes leave nothing behind
    state = json.loads((checkpoint / "state.json").read_text())
    assert state["episodes_done"] == 20 and state["num_timesteps"] == 20 * 30
    lines = (trained_run / "results.csv").read_text().splitlines()
    assert lines[0] == "episode,timesteps,success_rate,mean_return,wall_time_s"
    assert [line.split(",")[0] for line in lines[1:]] == ["10", "20"]
    assert len(json.loads((trained_run / "results.json").read_text())) == 2
    assert [path.name for path in (trained_run / "tb").iterdir()] == ["run_1"]


def _tiny_overrides() -> dict[str, Any]:
    return parse_overrides(TINY)


def test_existing_run_dir_needs_resume(trained_run: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["train", "--preset", "cai-all", "--env", ENV, "--episodes", "20", "--log-dir", str(trained_run.parent)]
    before = (trained_run / "config.yaml").read_text()
    code, _, err = run_cli([*argv, *tiny_args()], capsys)
    assert code == 2
    assert "already holds a run" in err and "--resume" in err
    assert (trained_run / "config.yaml").read_text() == before


def test_resume_refuses_run_flags(trained_run: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run_cli(["train", "--resume", str(trained_run), "--set", "agent.gradient_steps=3"], capsys)
    assert code == 2 and "--set" in err


def test_resume_within_the_budget_is_an_error(trained_run: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run_cli(["train", "--resume", str(trained_run), "--no-progress-bar"], capsys)
    assert code == 2 and "already trained 20 of 20 episodes" in err


def _corrupt_model_zip(checkpoint: Path) -> None:
    path = checkpoint / "model.zip"
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda c: shutil.rmtree(c), "has no checkpoint"),
        (lambda c: (c / "state.json").unlink(), "state.json"),
        (_corrupt_model_zip, "model.zip"),
        (lambda c: (c / "model.zip").write_bytes(b""), "model.zip"),
        (lambda c: (c / "state.json").write_text("{not json"), "state.json"),
        (lambda c: (c / "state.json").write_text('{"num_timesteps": 3}'), "state.json"),
        (lambda c: (c / "cai_model.pt").write_bytes(os.urandom(256)), "cai_model.pt"),
        (lambda c: (c / "cai_model.pt").unlink(), "cai_model.pt"),
        (lambda c: (c / "vecnormalize.pkl").write_bytes(b"garbage"), "vecnormalize.pkl"),
        (lambda c: (c / "replay_buffer.pkl").write_bytes(b"garbage"), "replay_buffer.pkl"),
    ],
    ids=[
        "no-checkpoint",
        "no-state",
        "truncated-model",
        "empty-model",
        "garbage-state",
        "state-without-counter",
        "garbage-cai-model",
        "no-cai-model",
        "garbage-vecnormalize",
        "garbage-buffer",
    ],
)
def test_missing_or_corrupt_checkpoint(
    damage: Any, message: str, trained_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run_dir = copy_run(trained_run, tmp_path)
    damage(run_dir / "checkpoint")
    code, _, err = run_cli(["train", "--resume", str(run_dir), "--episodes", "25", "--no-progress-bar"], capsys)
    assert code == 2, err
    assert message in err, err
    assert err.startswith("sb3-cai: error: ") and err.count("\n") == 1


def test_resume_of_a_folder_that_is_no_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run_cli(["train", "--resume", str(tmp_path / "nothing")], capsys)
    assert code == 2 and "is not a run directory" in err


def test_resume_of_a_run_saved_before_new_keys(
    trained_run: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """A config.yaml written by an older sb3-cai lacks keys added since: they take their defaults, the rest is kept."""
    run_dir = copy_run(trained_run, tmp_path)
    saved = yaml.safe_load((run_dir / "config.yaml").read_text())
    for key in ("validation_every", "validation_size", "patience", "min_delta", "validate_first"):
        del saved["cai"][key]
    saved["cai"]["n_actions"] = 6  # a saved value that differs from the default must survive
    (run_dir / "config.yaml").write_text(yaml.safe_dump(saved))
    (run_dir / training.STARTED_CONFIG_FILE).unlink()  # older runs kept no copy of their starting configuration
    seen: dict[str, Any] = {}
    original_learn = training._learn

    def spy(config: Any, run_dir_: Path, agent: Any, cai_callbacks: Any, **kwargs: Any) -> None:
        seen.update(config=config, callback=cai_callbacks[0])
        original_learn(config, run_dir_, agent, cai_callbacks, **kwargs)

    monkeypatch.setattr(training, "_learn", spy)
    code, _, err = run_cli(["train", "--resume", str(run_dir), "--episodes", "25", "--no-progress-bar"], capsys)
    assert code == 0, err
    assert seen["config"]["cai"]["validation_every"] == 1_000 and seen["config"]["cai"]["patience"] == 2
    assert seen["callback"].round_settings.validation_every == 1_000 and seen["callback"].scorer_kwargs["n_actions"] == 6
    assert seen["callback"].round_settings.validate_first is False  # runs from before the key keep their behaviour
    assert json.loads((run_dir / "checkpoint" / "state.json").read_text())["episodes_done"] == 25


def test_resume_after_an_interruption_keeps_one_row_per_evaluation(
    trained_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Rows evaluated after the checkpoint (the run was killed before its next one) move aside; none appear twice."""
    run_dir = copy_run(trained_run, tmp_path)
    before = read_results(run_dir)
    assert [row["episode"] for row in before] == [10, 20]
    stale = {"episode": 30, "timesteps": 900.0, "success_rate": 0.123, "mean_return": -7.0, "wall_time_s": 99.0}
    with (run_dir / "results.csv").open("a") as handle:  # as if episode 30 was evaluated, then the run was killed
        handle.write(",".join(str(stale[key]) for key in RESULT_FIELDS) + "\n")
    code, out, err = run_cli(["train", "--resume", str(run_dir), "--episodes", "30", "--no-progress-bar"], capsys)
    assert code == 0, err
    assert "moved 1 evaluation row(s)" in out
    after = read_results(run_dir)
    assert [row["episode"] for row in after] == [10, 20, 30]
    assert after[:2] == before and after[2]["success_rate"] != stale["success_rate"]
    assert json.loads((run_dir / "results.json").read_text()) == after
    assert read_results(run_dir / "results_dropped.csv") == [stale]


def _nan_equal(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True))


def test_resume_loses_nothing(
    trained_run: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    run_dir = copy_run(trained_run, tmp_path)
    checkpoint = run_dir / "checkpoint"
    saved = tmp_path / "saved_checkpoint"
    shutil.copytree(checkpoint, saved)
    results_before = (run_dir / "results.csv").read_text()
    events_before = {path.name for path in (run_dir / "tb" / "run_1").iterdir()}

    # What the resumed run starts from, captured when training.resume hands everything to the learning loop.
    start: dict[str, Any] = {}
    original_learn = training._learn

    def spy(config: Any, run_dir_: Path, agent: Any, cai_callbacks: Any, **kwargs: Any) -> None:
        training_callback = cai_callbacks[0]
        buffer, norm = agent.replay_buffer, agent.get_vec_normalize_env()
        start.update(
            agent=agent,
            callback=training_callback,
            episodes_done=kwargs["episodes_done"],
            num_timesteps=agent.num_timesteps,
            policy={key: value.clone() for key, value in agent.policy.state_dict().items()},
            obs_rms={key: (rms.mean.copy(), rms.var.copy(), rms.count) for key, rms in norm.obs_rms.items()},
            buffer_size=buffer.size(),
            transition_scores=np.array(buffer.transition_scores),
            episode_scores=np.array(buffer.episode_scores().scores),
            cai_weights={key: value.clone() for key, value in training_callback.cai_model.state_dict().items()},
            cai_episodes=training_callback.n_episodes,
            cai_rounds=training_callback.n_rounds,
        )
        original_learn(config, run_dir_, agent, cai_callbacks, **kwargs)

    monkeypatch.setattr(training, "_learn", spy)
    code, _, err = run_cli(["train", "--resume", str(run_dir), "--episodes", "30", "--no-progress-bar"], capsys)
    assert code == 0, err

    # The agent's weights, the counters and the normalization statistics are the checkpoint's.
    _, saved_params, _ = load_from_zip_file(saved / "model.zip", device="cpu")
    assert start["episodes_done"] == 20 and start["num_timesteps"] == 20 * 30
    saved_policy = saved_params["policy"]
    assert set(start["policy"]) == set(saved_policy)
    for key, value in saved_policy.items():
        assert th.equal(start["policy"][key], value), key
    with open(saved / "vecnormalize.pkl", "rb") as handle:
        saved_norm = pickle.load(handle)
    for key, rms in saved_norm.obs_rms.items():
        mean, var, count = start["obs_rms"][key]
        assert np.array_equal(mean, rms.mean) and np.array_equal(var, rms.var) and count == rms.count, key

    # The replay buffer with its CAI scores is the saved one.
    saved_buffer = load_from_pkl(saved / "replay_buffer.pkl")
    assert isinstance(saved_buffer, CAIHerReplayBuffer)
    assert start["buffer_size"] == saved_buffer.size() == 20 * 30
    assert np.isfinite(saved_buffer.episode_scores().scores).all()
    assert _nan_equal(start["transition_scores"], saved_buffer.transition_scores)
    assert _nan_equal(start["episode_scores"], saved_buffer.episode_scores().scores)

    # The CAI model continues: saved weights and counters at the start, two more rounds (25, 30) after.
    saved_cai = th.load(saved / "cai_model.pt", weights_only=True)
    for key, value in saved_cai["model_state"].items():
        assert th.equal(start["cai_weights"][key], value), key
    assert start["cai_episodes"] == saved_cai["counters"]["n_episodes"] == 20
    assert start["cai_rounds"] == saved_cai["counters"]["n_rounds"] == 3
    callback = start["callback"]
    assert callback.n_episodes == 30 and callback.n_rounds == 5
    final_cai = th.load(checkpoint / "cai_model.pt", weights_only=True)
    assert final_cai["counters"]["n_episodes"] == 30 and final_cai["counters"]["n_rounds"] == 5
    steps_before = [state["step"] for state in saved_cai["optimizer_state"]["state"].values()]
    steps_after = [state["step"] for state in final_cai["optimizer_state"]["state"].values()]
    assert [float(a) - float(b) for a, b in zip(steps_after, steps_before, strict=True)] == [2 * 30.0] * len(steps_before)

    # The agent kept training, and the buffer grew by the new episodes.
    assert start["agent"].num_timesteps == 30 * 30
    assert load_from_pkl(checkpoint / "replay_buffer.pkl").size() == 30 * 30
    assert json.loads((checkpoint / "state.json").read_text())["episodes_done"] == 30

    # results.csv keeps its rows and gains one; TensorBoard continues the same run directory at the saved step.
    results_after = (run_dir / "results.csv").read_text()
    assert results_after.startswith(results_before)
    assert [line.split(",")[0] for line in results_after.splitlines()[1:]] == ["10", "20", "30"]
    assert len(json.loads((run_dir / "results.json").read_text())) == 3
    assert [path.name for path in (run_dir / "tb").iterdir()] == ["run_1"]
    new_events = {path.name for path in (run_dir / "tb" / "run_1").iterdir()} - events_before
    assert len(new_events) == 1
    accumulator = EventAccumulator(str(run_dir / "tb" / "run_1" / new_events.pop()))
    accumulator.Reload()
    assert min(event.step for event in accumulator.Scalars("rollout/ep_rew_mean")) > 20 * 30
    assert [event.step for event in accumulator.Scalars("eval/success_rate")] == [30 * 30]
    assert [event.value for event in accumulator.Scalars("cai/round")] == [4.0, 5.0]


# --------------------------------------------------------------------------------------------- entry point, envs, algos


def _assert_finished(run_dir: Path, episodes: int) -> dict[str, Any]:
    state = json.loads((run_dir / "checkpoint" / "state.json").read_text())
    assert state["episodes_done"] == episodes
    assert (run_dir / "results.csv").read_text().splitlines()[-1].startswith(f"{episodes},")
    return state


def test_python_dash_m_entry_point(tmp_path: Path) -> None:
    argv = [sys.executable, "-m", "sb3_cai", "train", "--preset", "her", "--episodes", "6", "--log-dir", str(tmp_path)]
    argv += tiny_args("--set", "eval.every_episodes=6", "--run-name", "entry")
    result = subprocess.run(argv, capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert result.returncode == 0, result.stderr[-3000:]
    assert "run finished" in result.stdout
    _assert_finished(tmp_path / "entry", 6)
    result = subprocess.run([sys.executable, "-m", "sb3_cai", "train", "--preset", "nope"], capture_output=True, text=True)
    assert result.returncode == 2 and "Unknown preset" in result.stderr


def test_two_envs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["train", "--preset", "cai-prio", "--n-envs", "2", "--episodes", "12", "--log-dir", str(tmp_path)]
    code, _, err = run_cli([*argv, *tiny_args("--set", "eval.every_episodes=6")], capsys)
    assert code == 0, err
    run_dir = tmp_path / f"{ENV}_cai-prio_s0"
    state = _assert_finished(run_dir, 12)
    assert state["num_timesteps"] == 12 * 30  # counted over both envs
    cai = th.load(run_dir / "checkpoint" / "cai_model.pt", weights_only=True)
    assert cai["counters"]["n_episodes"] == 12 and cai["counters"]["n_rounds"] == 1  # round at 10 (crossed at 10)
    buffer = load_from_pkl(run_dir / "checkpoint" / "replay_buffer.pkl")
    assert buffer.n_envs == 2 and buffer.n_episodes == 12


def test_sac(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["train", "--preset", "cai-prio", "--algo", "sac", "--episodes", "10", "--log-dir", str(tmp_path)]
    code, _, err = run_cli([*argv, *tiny_args()], capsys)
    assert code == 0, err
    run_dir = tmp_path / f"{ENV}_cai-prio_s0"
    _assert_finished(run_dir, 10)
    data, params, _ = load_from_zip_file(run_dir / "checkpoint" / "model.zip", device="cpu")
    assert data["num_timesteps"] == 10 * 30
    assert "ent_coef_optimizer" in params  # a SAC checkpoint
    assert data["replay_buffer_class"] is CAIHerReplayBuffer


@pytest.mark.parametrize(
    ("env_id", "steps"), [("cai_envs:FetchRotTable-v0", 50), ("FetchRotTable-v0", 50), ("cai_envs:OneDSlide-v0", 30)]
)
def test_module_prefixed_env_ids_resolve(env_id: str, steps: int) -> None:
    """``module:id`` (the form ``gym.make`` accepts and the docs show) gives the same time limit as the bare id."""
    from sb3_cai import training

    assert training.ensure_env_registered(env_id) == env_id.split(":", 1)[-1]
    assert training.episode_length(env_id) == steps


# --------------------------------------------------------------------------------------------- stopping at success


def test_stop_at_success_ends_the_run_after_enough_evaluations_in_a_row(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """Scripted success rates 0.9, 0.2, 0.85, 0.95, ...: with ``stop_at_success=0.8`` and 2 in a row the run stops
    at the 4th evaluation (episode 40 of a 100-episode budget), checkpointed and marked; a resume refuses to go on
    until the threshold is raised, then trains on and stops again at the next 2 evaluations that reach it."""
    script = iter([0.9, 0.2, 0.85, 0.95, 0.5, 0.99, 0.97, 0.1])

    def scripted(model: Any, env: Any, n_episodes: int) -> tuple[float, float]:
        return next(script), -1.0

    monkeypatch.setattr(evaluation_module, "evaluate_final_success", scripted)
    argv = ["train", "--preset", "her", "--env", ENV, "--episodes", "100", "--log-dir", str(tmp_path)]
    extra = ["--set", "eval.stop_at_success=0.8", "--set", "eval.stop_consecutive=2"]
    code, out, err = run_cli([*argv, *tiny_args(*extra)], capsys)
    assert code == 0, err
    run_dir = tmp_path / f"{ENV}_her_s0"
    assert [row["episode"] for row in read_results(run_dir)] == [10, 20, 30, 40]
    assert "stopping at episode 40" in out
    state = json.loads((run_dir / "checkpoint" / "state.json").read_text())
    assert state["episodes_done"] == 40 and state["num_timesteps"] == 40 * 30
    assert state[STOPPED_KEY] == {"success_rate": 0.8, "episode": 40}
    # Same threshold: resuming would stop at once; the error says what to change.
    code, _, err = run_cli(["train", "--resume", str(run_dir), "--no-progress-bar"], capsys)
    assert code == 2 and "stop_at_success" in err and "episode 40" in err
    config_path = run_dir / "config.yaml"
    config = yaml.safe_load(config_path.read_text())
    config["eval"]["stop_at_success"] = 0.96
    config_path.write_text(yaml.safe_dump(config))
    code, _, err = run_cli(["train", "--resume", str(run_dir), "--no-progress-bar"], capsys)
    assert code == 0, err
    # 0.5 at 50, 0.99 at 60, 0.97 at 70: the 2nd in a row at >= 0.96 ends it at 70.
    assert [row["episode"] for row in read_results(run_dir)] == [10, 20, 30, 40, 50, 60, 70]
    state = json.loads((run_dir / "checkpoint" / "state.json").read_text())
    assert state["episodes_done"] == 70 and state[STOPPED_KEY] == {"success_rate": 0.96, "episode": 70}


@pytest.mark.parametrize("value", [0, 1.5, -0.1, True, "high"])
def test_stop_at_success_out_of_range_is_an_error(value: Any) -> None:
    with pytest.raises(ConfigError, match=r"eval\.stop_at_success"):
        make_config("her", ENV, {"eval": {"stop_at_success": value}})
    with pytest.raises(ConfigError, match=r"eval\.stop_consecutive"):
        make_config("her", ENV, {"eval": {"stop_at_success": 0.5, "stop_consecutive": 0}})
    with pytest.raises(ConfigError, match="needs evaluations"):
        make_config("her", ENV, {"eval": {"stop_at_success": 0.5, "n_episodes": 0}})
