"""The schema of :mod:`sb3_cai.config` is the one source of defaults and rules.

Each component's signature default is the schema's, a rule of the schema refuses the same values in the config and in
the component, and the configuration commands run without torch.
"""

import inspect
import subprocess
import sys
from typing import Any

import pytest

from sb3_cai.config import DEFAULTS, PAPER_SCHEDULE, CAISettings, ConfigError, EvalSettings, validate_config
from sb3_cai.presets import PRESETS, make_config

#: (component, parameter) -> the schema setting its default must be.
SIGNATURE_DEFAULTS: list[tuple[str, str, str, Any]] = [
    ("sb3_cai.buffers:CAIHerReplayBuffer", "alpha", "alpha", CAISettings),
    ("sb3_cai.wrappers:CAIBonusWrapper", "bonus_scale", "bonus_scale", CAISettings),
    ("sb3_cai.wrappers:CAIBonusWrapper", "max_score", "max_score", CAISettings),
    ("sb3_cai.wrappers:CAIBonusWrapper", "reward_max", "reward_max", CAISettings),
    ("sb3_cai.wrappers:CAIBonusWrapper", "extrinsic_scale", "extrinsic_scale", CAISettings),
    ("sb3_cai.callbacks:ActiveExplorationCallback", "eps", "active_eps", CAISettings),
    ("sb3_cai.callbacks:CAIModelTrainingCallback", "rescore_newest_only", "rescore_newest_only", CAISettings),
    ("sb3_cai.callbacks:CAIModelTrainingCallback", "device", "device", CAISettings),
    ("sb3_cai.influence.scorer:CAIScorer", "n_actions", "n_actions", CAISettings),
    ("sb3_cai.influence.scorer:CAIScorer", "compile_actions", "active_compile", CAISettings),
    ("sb3_cai.influence.model:CAIModel", "hidden_sizes", "hidden_sizes", CAISettings),
    ("sb3_cai.influence.model:CAIModel", "activation", "activation", CAISettings),
    ("sb3_cai.influence.model:CAIModel", "input_norm", "input_norm", CAISettings),
    ("sb3_cai.influence.model:CAIModel", "spectral_norm_hidden", "spectral_norm_hidden", CAISettings),
    ("sb3_cai.influence.model:CAIModel", "min_var", "min_var", CAISettings),
    ("sb3_cai.influence.model:CAIModel", "max_var", "max_var", CAISettings),
    ("sb3_cai.influence.model:CAIModel", "target_scale", "target_scale", CAISettings),
    ("sb3_cai.influence.trainer:CAIModelTrainer", "lr", "model_lr", CAISettings),
    ("sb3_cai.influence.trainer:CAIModelTrainer", "batch_size", "model_batch_size", CAISettings),
    ("sb3_cai.influence.trainer:CAIModelTrainer", "precision", "model_precision", CAISettings),
    ("sb3_cai.influence.trainer:CAIModelTrainer", "fused", "model_fused_adam", CAISettings),
    ("sb3_cai.influence.trainer:RoundSettings", "early_stopping", "early_stopping", CAISettings),
    ("sb3_cai.influence.trainer:RoundSettings", "validation_every", "validation_every", CAISettings),
    ("sb3_cai.influence.trainer:RoundSettings", "validate_first", "validate_first", CAISettings),
    ("sb3_cai.influence.trainer:RoundSettings", "restore_best", "restore_best", CAISettings),
    ("sb3_cai.influence.trainer:RoundSettings", "validation_size", "validation_size", CAISettings),
    ("sb3_cai.influence.trainer:RoundSettings", "patience", "patience", CAISettings),
    ("sb3_cai.influence.trainer:RoundSettings", "min_delta", "min_delta", CAISettings),
    ("sb3_cai.schedule:CAITrainingSchedule", "first_round", "first_round", CAISettings),
    ("sb3_cai.schedule:CAITrainingSchedule", "train_every", "train_every", CAISettings),
    ("sb3_cai.schedule:CAITrainingSchedule", "end", "schedule_end", CAISettings),
    ("sb3_cai.schedule:CAITrainingSchedule", "batch_size", "model_batch_size", CAISettings),
    ("sb3_cai.schedule:CAITrainingSchedule", "recent_episodes", "recent_episodes", CAISettings),
    ("sb3_cai.evaluation:EpisodeEvalCallback", "eval_every", "every_episodes", EvalSettings),
    ("sb3_cai.evaluation:EpisodeEvalCallback", "n_eval_episodes", "n_episodes", EvalSettings),
    ("sb3_cai.evaluation:EpisodeEvalCallback", "stop_at_success", "stop_at_success", EvalSettings),
    ("sb3_cai.evaluation:EpisodeEvalCallback", "stop_consecutive", "stop_consecutive", EvalSettings),
]


def resolve(target: str) -> Any:
    import importlib

    module, name = target.split(":")
    return getattr(importlib.import_module(module), name)


@pytest.mark.parametrize(("target", "parameter", "setting", "settings"), SIGNATURE_DEFAULTS)
def test_component_defaults_are_the_schemas(target: str, parameter: str, setting: str, settings: type) -> None:
    default = inspect.signature(resolve(target)).parameters[parameter].default
    assert default == getattr(settings, setting)
    section = {CAISettings: "cai", EvalSettings: "eval"}[settings]
    assert DEFAULTS[section][setting] == (list(default) if isinstance(default, tuple) else default)


def test_the_default_schedule_is_the_papers() -> None:
    from sb3_cai.schedule import CAITrainingSchedule

    assert [[p.start_episode, p.n_batches, p.recent_fraction] for p in CAITrainingSchedule().phases] == [
        list(row) for row in PAPER_SCHEDULE
    ]
    assert DEFAULTS["cai"]["schedule"] == [list(row) for row in PAPER_SCHEDULE]


@pytest.mark.parametrize(
    ("key", "value", "component", "kwargs"),
    [
        ("cai.alpha", 0.0, "sb3_cai.priorities:validate_prioritization", {"prioritization": "rank", "alpha": 0.0}),
        ("cai.n_actions", 1, None, None),
        ("cai.n_candidates", 1, "sb3_cai.callbacks:ActiveExplorationCallback", {"n_candidates": 1}),
        ("cai.active_eps", 1.5, "sb3_cai.callbacks:ActiveExplorationCallback", {"eps": 1.5}),
        ("cai.model_lr", -1.0, None, None),
        ("cai.validation_every", 0, "sb3_cai.influence.trainer:RoundSettings", {"validation_every": 0}),
        ("cai.patience", 0, "sb3_cai.influence.trainer:RoundSettings", {"patience": 0}),
        ("cai.train_every", 0, "sb3_cai.schedule:CAITrainingSchedule", {"train_every": 0}),
        ("eval.stop_consecutive", 0, None, None),
    ],
)
def test_one_rule_refuses_in_the_config_and_in_the_component(
    key: str, value: Any, component: str | None, kwargs: dict[str, Any] | None
) -> None:
    section, leaf = key.split(".")
    with pytest.raises(ConfigError, match=rf"{section}\.{leaf}={value!r} is out of range"):
        make_config("cai-all", "OneDSlide-v0", {section: {leaf: value}})
    if component is not None and kwargs is not None:
        with pytest.raises(ValueError, match="must be"):
            resolve(component)(**kwargs)


def test_every_preset_and_env_setting_validates() -> None:
    from sb3_cai.presets import ENV_SETTINGS

    for preset in PRESETS:
        for env_id in ENV_SETTINGS:
            validate_config(make_config(preset, env_id))


def test_configuration_commands_run_without_torch() -> None:
    code = (
        "import sys\n"
        "from sb3_cai import cli\n"
        "assert cli.main(['presets']) == 0\n"
        "from sb3_cai.presets import make_config\n"
        "from sb3_cai.components import run_components\n"
        "run_components(make_config('cai-all'), 30)\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
        "assert 'stable_baselines3' not in sys.modules, 'SB3 was imported'\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr


def test_cai_device_auto_is_cuda_where_available(monkeypatch: pytest.MonkeyPatch) -> None:
    """``cai.device`` is the CAI model's own: ``auto`` takes CUDA where there is a GPU, whatever the agent's device."""
    import torch as th

    from sb3_cai.callbacks import CAIModelTrainingCallback, resolve_cai_device
    from sb3_cai.components import run_components

    monkeypatch.setattr(th.cuda, "is_available", lambda: False)
    assert resolve_cai_device("auto") is None and CAIModelTrainingCallback().device is None
    monkeypatch.setattr(th.cuda, "is_available", lambda: True)
    assert resolve_cai_device("auto") == "cuda" and CAIModelTrainingCallback().device == "cuda"
    assert resolve_cai_device("cpu") == "cpu" and resolve_cai_device(None) is None
    config = make_config("cai-prio", "OneDSlide-v0", {"agent": {"device": "cpu"}, "cai": {"device": "cuda:1"}})
    training = run_components(config, 30).training_kwargs
    assert training is not None and training["device"] == "cuda:1"


@pytest.mark.skipif(not __import__("torch").cuda.is_available(), reason="needs CUDA")
def test_cai_rounds_run_on_cuda_beside_a_cpu_agent(tmp_path: Any) -> None:
    """With a GPU, ``cai.device=cuda`` trains and scores the CAI model there while the agent stays on the CPU."""
    import torch as th
    from helpers import TINY_RUN_OVERRIDES

    from sb3_cai import training
    from sb3_cai.config import parse_overrides

    overrides = parse_overrides([*TINY_RUN_OVERRIDES, "agent.device=cpu", "cai.device=cuda", "episodes=12"])
    config = make_config("cai-all", "OneDSlide-v0", overrides)
    callbacks = training.build_cai_callbacks(config)
    env = training.make_vec_env(config)
    agent = training.build_agent(config, env, tensorboard_log=None)
    agent.learn(12 * 30, callback=[cb for cb in callbacks if cb is not None])
    model = callbacks[0].cai_model  # type: ignore[union-attr]
    assert next(model.parameters()).device.type == "cuda" and agent.device.type == "cpu"
    assert callbacks[0].n_rounds >= 1 and th.isfinite(th.as_tensor(agent.replay_buffer.transition_scores)).any()
