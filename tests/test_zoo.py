"""sb3-cai with rl-baselines3-zoo: the ``sb3_cai.zoo.<preset>`` hyperparameter modules and end-to-end zoo runs.

The zoo runs go through ``python -m rl_zoo3.train`` in a subprocess, as a user would run them.
"""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from stable_baselines3 import HerReplayBuffer
from stable_baselines3.common.save_util import load_from_pkl, load_from_zip_file
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from sb3_cai.buffers import CAIHerReplayBuffer
from sb3_cai.callbacks import ActiveExplorationCallback, CAIModelTrainingCallback
from sb3_cai.components import uses_cai_model
from sb3_cai.config import ConfigError
from sb3_cai.ebp import EnergyHerReplayBuffer
from sb3_cai.presets import PRESETS, make_config
from sb3_cai.schedule import CAITrainingSchedule
from sb3_cai.training import episode_length
from sb3_cai.wrappers import CAIBonusWrapper
from sb3_cai.zoo import NO_ZOO_MODULE, ZOO_ENVS, zoo_hyperparams

pytest.importorskip("rl_zoo3")

ENV = "OneDSlide-v0"
TRAINING = "sb3_cai.callbacks.CAIModelTrainingCallback"
EXPLORATION = "sb3_cai.callbacks.ActiveExplorationCallback"
DIAGNOSTICS = "sb3_cai.callbacks.CAIDiagnosticsCallback"
BONUS = "sb3_cai.wrappers.CAIBonusWrapper"


def module_name(preset: str) -> str:
    return "sb3_cai.zoo." + preset.replace("-", "_")


def zoo_eval(expression: str) -> Any:
    """Evaluate a hyperparameter string where the zoo does: in its ``exp_manager`` module's globals."""
    import rl_zoo3.exp_manager

    return eval(expression, dict(vars(rl_zoo3.exp_manager)))


def callbacks_of(params: dict[str, Any]) -> dict[str, dict[str, Any]]:
    entries = [entry if isinstance(entry, dict) else {entry: {}} for entry in params.get("callback", [])]
    return {name: kwargs for entry in entries for name, kwargs in entry.items()}


# --------------------------------------------------------------------------------------------- the modules


#: The presets with a zoo module.
ZOO_PRESETS = [preset for preset in PRESETS if preset not in NO_ZOO_MODULE]


def test_per_has_no_zoo_module_and_says_why() -> None:
    assert NO_ZOO_MODULE == ("her-per",)
    with pytest.raises(ModuleNotFoundError):
        importlib.import_module(module_name("her-per"))
    with pytest.raises(ConfigError, match="PER algorithms"):
        zoo_hyperparams("her-per")


def test_ebp_module_builds_the_energy_buffer() -> None:
    params = importlib.import_module("sb3_cai.zoo.her_ebp").hyperparams
    for env_id in ZOO_ENVS:
        assert zoo_eval(params[env_id]["replay_buffer_class"]) is EnergyHerReplayBuffer
        kwargs = zoo_eval(params[env_id]["replay_buffer_kwargs"])
        assert kwargs["clip_energy"] == 0.5 and kwargs["g"] == 9.81 and kwargs["mass"] == 1.0
        assert kwargs["delta_t"] == (0.1 if env_id == ENV else None)  # None: the Fetch env's dt (0.04)
        assert TRAINING not in callbacks_of(params[env_id])


@pytest.mark.parametrize("preset", ZOO_PRESETS)
def test_preset_module_matches_the_preset(preset: str) -> None:
    hyperparams = importlib.import_module(module_name(preset)).hyperparams
    assert set(hyperparams) == set(ZOO_ENVS)
    for env_id in ZOO_ENVS:
        horizon = episode_length(env_id)
        assert horizon == {"OneDSlide-v0": 30}.get(env_id, 50)  # the env specs' time limits
        config = make_config(preset, env_id)
        params = hyperparams[env_id]
        agent, cai = config["agent"], config["cai"]
        assert params["n_timesteps"] == config["episodes"] * horizon
        assert params["learning_starts"] == 200 * horizon
        for key in ("learning_rate", "gamma", "tau"):
            assert params[key] == agent[key], key
        assert (params["batch_size"], params["gradient_steps"], params["train_freq"]) == (256, 20, [1, "episode"])
        assert (params["noise_type"], params["noise_std"]) == ("normal", 0.2)
        assert zoo_eval(params["policy_kwargs"]) == {"net_arch": [256, 256, 256]}
        assert zoo_eval(params["normalize"]) == {"norm_obs": True, "norm_reward": False, "clip_obs": 5.0}
        assert zoo_eval(params["monitor_kwargs"]) == {"info_keywords": ("is_success",)}

        buffer_class = zoo_eval(params["replay_buffer_class"])
        buffer_kwargs = zoo_eval(params["replay_buffer_kwargs"])
        assert "HerReplayBuffer" in buffer_class.__name__  # the zoo's enjoy script looks for it
        assert buffer_kwargs["n_sampled_goal"] == (0 if preset == "cai-intrinsic" else 4)
        assert buffer_kwargs["goal_selection_strategy"] == "future"
        callbacks = callbacks_of(params)
        if uses_cai_model(config):
            assert buffer_class is CAIHerReplayBuffer
            assert buffer_kwargs["prioritization"] == cai["prioritization"]
            training = callbacks[TRAINING]
            assert training["model_kwargs"]["target_scale"] == (1.0 if env_id == ENV else 50.0)
            assert training["model_kwargs"]["hidden_sizes"] == cai["hidden_sizes"]
            schedule = CAITrainingSchedule.from_dict(training["schedule"])
            assert schedule.phases == CAITrainingSchedule.from_phases(cai["schedule"]).phases
            assert (schedule.first_round, schedule.train_every, schedule.end) == (200, 100, 10_200)
            assert isinstance(CAIModelTrainingCallback(**training).schedule, CAITrainingSchedule)  # plain data works
        else:
            assert buffer_class is (EnergyHerReplayBuffer if preset == "her-ebp" else HerReplayBuffer)
            assert TRAINING not in callbacks
        exploration = callbacks[EXPLORATION]
        assert exploration["eps"] == (0.3 if cai["active"] else 0.0)
        assert exploration["random_eps"] == agent["random_eps"]
        ActiveExplorationCallback(**exploration)
        if cai["bonus"]:
            (wrapper,) = params["env_wrapper"]
            assert wrapper[BONUS]["bonus_scale"] == 0.2 and wrapper[BONUS]["max_score"] == 2.0
        else:
            assert "env_wrapper" not in params
    if preset == "cai-intrinsic":
        assert hyperparams[ENV]["env_wrapper"][0][BONUS]["extrinsic_scale"] == 0.0


def test_module_details_of_some_presets() -> None:
    cai_all = importlib.import_module("sb3_cai.zoo.cai_all").hyperparams["FetchPush-v4"]
    assert list(callbacks_of(cai_all)) == [TRAINING, DIAGNOSTICS, EXPLORATION]
    assert callbacks_of(cai_all)[EXPLORATION]["random_eps"] == 0.0
    assert BONUS in cai_all["env_wrapper"][0]
    her = importlib.import_module("sb3_cai.zoo.her").hyperparams["FetchPush-v4"]
    assert her["replay_buffer_class"] == "HerReplayBuffer"
    assert list(callbacks_of(her)) == [EXPLORATION]  # random ε 0.3, which SB3's DDPG lacks
    rot_table = importlib.import_module("sb3_cai.zoo.cai_prio").hyperparams["FetchRotTable-v0"]
    assert (rot_table["learning_rate"], rot_table["gamma"], rot_table["tau"]) == (3e-4, 0.95, 0.01)
    assert callbacks_of(rot_table)[TRAINING]["model_kwargs"]["hidden_sizes"] == [386, 386, 386, 386]


# --------------------------------------------------------------------------------------------- end to end


def run_zoo(args: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    argv = [sys.executable, "-m", "rl_zoo3.train", "--algo", "ddpg", "--env", ENV, "--gym-packages", "cai_envs"]
    argv += ["--eval-freq", "-1", "--seed", "0", "--num-threads", "1", "--log-interval", "4", *args]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    result = subprocess.run(argv, cwd=cwd, capture_output=True, text=True, timeout=600, env=env)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-4000:]
    return result


def test_zoo_trains_with_a_preset_module(tmp_path: Path) -> None:
    """The module config, the eval()'d buffer class, the callbacks by dotted name; -params overrides a key."""
    args = ["-conf", "sb3_cai.zoo.cai_prio", "-n", "300", "-f", str(tmp_path / "logs"), "-params", "batch_size:128"]
    result = run_zoo(args, tmp_path)
    run = tmp_path / "logs" / "ddpg" / f"{ENV}_1"
    data, _, _ = load_from_zip_file(run / f"{ENV}.zip", device="cpu")
    assert data["replay_buffer_class"] is CAIHerReplayBuffer
    assert data["replay_buffer_kwargs"]["prioritization"] == "rank"
    assert data["batch_size"] == 128 and data["num_timesteps"] == 300
    assert (run / ENV / "vecnormalize.pkl").is_file()
    assert "CAIModelTrainingCallback" in (run / ENV / "config.yml").read_text()
    assert "Saving to" in result.stdout


TINY_CONFIG = """
from sb3_cai.presets import make_config
from sb3_cai.zoo import zoo_env_hyperparams

tiny = {
    "agent": {"warmup_episodes": 5, "gradient_steps": 2, "batch_size": 64, "net_arch": [32, 32], "buffer_size": 5_000},
    "cai": {
        "hidden_sizes": [32, 32], "schedule": [[0, 30, 0.0]], "first_round": 10, "train_every": 5,
        "n_actions": 8, "n_candidates": 8, "model_batch_size": 128,
    },
    "episodes": 20,
}
hyperparams = {"OneDSlide-v0": zoo_env_hyperparams(make_config("cai-all", "OneDSlide-v0", tiny), 30)}
"""


def test_zoo_runs_cai_rounds_with_a_tiny_config_file(tmp_path: Path) -> None:
    config_file = tmp_path / "tiny_cai_all.py"
    config_file.write_text(textwrap.dedent(TINY_CONFIG))
    logs, tb = tmp_path / "logs", tmp_path / "tb"
    run_zoo(["-conf", str(config_file), "-f", str(logs), "-tb", str(tb), "--save-replay-buffer"], tmp_path)
    run = logs / "ddpg" / f"{ENV}_1"
    data, _, _ = load_from_zip_file(run / f"{ENV}.zip", device="cpu")
    assert data["replay_buffer_class"] is CAIHerReplayBuffer
    assert data["num_timesteps"] == 20 * 30

    # The training callback ran its rounds (episodes 10, 15, 20): the saved buffer holds CAI scores.
    buffer = load_from_pkl(run / "replay_buffer.pkl")
    assert isinstance(buffer, CAIHerReplayBuffer)
    assert buffer.n_episodes == 20
    scores = buffer.episode_scores().scores
    assert np.isfinite(scores).all() and len(np.unique(scores)) > 1

    (events_dir,) = (tb / f"{ENV}").iterdir()
    events = EventAccumulator(str(events_dir), size_guidance={"scalars": 0})
    events.Reload()
    tags = set(events.Tags()["scalars"])
    assert {"cai/model_nll", "cai/round", "cai/active_action_share", "cai/roc_auc"} <= tags
    assert np.isfinite([event.value for event in events.Scalars("cai/model_nll")]).all()
    assert max(event.value for event in events.Scalars("cai/round")) >= 2
    assert max(event.value for event in events.Scalars("cai/active_action_share")) > 0.1  # cai-all: active ε 0.3
    assert CAIBonusWrapper.__name__ in (run / ENV / "config.yml").read_text()
