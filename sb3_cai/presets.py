"""The paper's runs as named presets over one configuration schema.

Every preset is DDPG + HER with the base settings of the paper's Table S3 (as far as SB3 DDPG has them) plus a
choice of CAI components (spec §3):

============================  ==============  =====  ======  =====================================
preset                        prioritization  bonus  active  notes
============================  ==============  =====  ======  =====================================
``her``                       uniform         no     no      the baseline (random ε 0.3)
``cai-prio``                  rank            no     no      the paper's largest single gain
``cai-prio-fast``             rank            no     no      ``cai-prio`` with cheap model rounds
``cai-prio-es``               rank            no     no      ``cai-prio``, rounds stopped early
``cai-bonus``                 uniform         yes    no
``cai-active``                uniform         no     yes     random ε off (0) in active runs
``cai-prio-bonus``            rank            yes    no
``cai-prio-active``           rank            no     yes
``cai-all``                   rank            yes    yes
``cai-all-es``                rank            yes    yes     ``cai-all``, rounds stopped early
``cai-intrinsic``             uniform         yes    no      no HER, bonus-only reward
============================  ==============  =====  ======  =====================================

Environment-specific settings (FetchRotTable's learning rate, γ and polyak; the model's target scale) are applied
on top of the preset, and the user's overrides on top of both.
"""

from __future__ import annotations

import copy
import math
from typing import Any

from sb3_cai.config import Config, ConfigError, deep_update
from sb3_cai.influence.trainer import PRECISIONS

#: The default model-training schedule of the paper (spec §3): ``[first_episode, n_minibatches, recent_fraction]``
#: per phase; training stops at ``schedule_end``.
PAPER_SCHEDULE: list[list[float]] = [
    [0, 40_000, 0.0],
    [200, 10_000, 0.0],
    [1_200, 10_000, 0.25],
    [5_200, 5_000, 0.25],
]

BASE_CONFIG: Config = {
    "preset": "her",
    "env": "OneDSlide-v0",
    "seed": 0,
    "episodes": 20_000,
    "algo": "ddpg",
    "n_envs": 1,
    "torch_threads": 1,
    "progress_bar": True,
    "agent": {
        "learning_rate": 1e-3,
        "gamma": 0.98,
        "tau": 0.05,
        "batch_size": 256,
        "gradient_steps": 20,
        "buffer_size": 500_000,
        "warmup_episodes": 200,
        "action_noise_sigma": 0.2,
        "random_eps": 0.3,
        "net_arch": [256, 256, 256],
        "norm_obs": True,
        "clip_obs": 5.0,
        # The paper's DDPG also has these two (Table S3: 1.0 and [-1/(1-γ), 0]); SB3's DDPG has neither. Off here (plain
        # SB3 DDPG, e.g. on 1D-Slide, which has no RL runs in the paper); the Fetch env settings turn them on
        # (PAPER_DDPG_REGULARISERS). Setting either trains sb3_cai.ddpg.RegularizedDDPG.
        "action_l2_penalty": 0.0,
        "q_target_clip": None,  # null, "sparse" (= [-1/(1-γ), 0]) or [low, high]
        "device": "auto",
    },
    "her": {
        "enabled": True,
        "n_sampled_goal": 4,
        "goal_selection_strategy": "future",
    },
    "cai": {
        "prioritization": "uniform",
        "alpha": 1.0,
        "bonus": False,
        "bonus_scale": 0.2,
        "max_score": 2.0,
        "reward_max": 0.0,
        "extrinsic_scale": 1.0,
        "active": False,
        "active_eps": 0.3,
        "n_candidates": 32,
        "n_actions": 32,
        "target_scale": 1.0,
        "hidden_sizes": [256, 256, 256, 256],
        "activation": "tanh",
        "input_norm": True,
        "spectral_norm_hidden": False,
        "min_var": 1e-8,
        "max_var": 200.0,
        "model_lr": 8e-4,
        "model_batch_size": 500,
        "model_precision": "float32",
        "model_fused_adam": False,
        "train_every": 100,
        "first_round": 200,
        "schedule": copy.deepcopy(PAPER_SCHEDULE),
        "schedule_end": 10_200,
        "recent_episodes": 100,
        "early_stopping": False,
        "validation_every": 1_000,
        "validate_first": False,
        "restore_best": False,
        "validation_size": 5_000,
        "patience": 2,
        "min_delta": 0.01,
        "rescore_newest_only": None,
    },
    "eval": {
        "every_episodes": 200,
        "n_episodes": 100,
        # Stop training once this many evaluations in a row reached this success rate (null: train the whole budget).
        "stop_at_success": None,
        "stop_consecutive": 1,
    },
    "checkpoint": {
        "every_episodes": 1_000,
        "save_buffer": True,
    },
}

#: Cheaper model rounds than the paper's schedule (docs/performance.md): held-out NLL checked every 500 minibatches,
#: the first check before the round, early stopping (patience 2) that keeps the best check's weights, so a round that
#: improves nothing leaves the model unchanged and skips the rescore; newest-1,000-episode rescoring between full
#: rescores; fused Adam, and bfloat16 autocast where the CPU or GPU computes bfloat16 natively (``"auto"``: float32
#: elsewhere, where autocast would emulate it and be slower) for the model's minibatches. On FetchPush (3 seeds) it
#: reached 50 % success in about as many episodes as ``cai-prio`` with plain early stopping, at about 1.1x HER's wall
#: clock per episode (docs/results_sample_efficiency.md). Merge it into any CAI preset's ``cai`` section to make that
#: preset cheap.
FAST_MODEL_TRAINING: Config = {
    "early_stopping": True,
    "validation_every": 500,
    "validate_first": True,
    "restore_best": True,
    "rescore_newest_only": 1_000,
    "model_precision": "auto",
    "model_fused_adam": True,
}

#: The paper's model rounds (its schedule of minibatches, float32, plain Adam) that end early once the held-out NLL,
#: checked every 1,000 minibatches, stopped improving (patience 2; the last weights are kept), with the newest 1,000
#: episodes rescored between full rescores. These are the ``cai-prio-es`` / ``cai-all-es`` runs of the results page:
#: on FetchPickAndPlace prioritization with them reached 50 % success in 2.2x fewer episodes than HER, where the cheap
#: rounds of :data:`FAST_MODEL_TRAINING` did not beat HER (docs/results_sample_efficiency.md). Merge it into any CAI
#: preset's ``cai`` section.
EARLY_STOPPED_MODEL_TRAINING: Config = {
    "early_stopping": True,
    "rescore_newest_only": 1_000,
}

#: What each preset changes relative to :data:`BASE_CONFIG`.
PRESETS: dict[str, Config] = {
    "her": {},
    "cai-prio": {"cai": {"prioritization": "rank"}},
    "cai-prio-fast": {"cai": {"prioritization": "rank", **FAST_MODEL_TRAINING}},
    "cai-prio-es": {"cai": {"prioritization": "rank", **EARLY_STOPPED_MODEL_TRAINING}},
    "cai-bonus": {"cai": {"bonus": True}},
    "cai-active": {"cai": {"active": True}, "agent": {"random_eps": 0.0}},
    "cai-prio-bonus": {"cai": {"prioritization": "rank", "bonus": True}},
    "cai-prio-active": {"cai": {"prioritization": "rank", "active": True}, "agent": {"random_eps": 0.0}},
    "cai-all": {"cai": {"prioritization": "rank", "bonus": True, "active": True}, "agent": {"random_eps": 0.0}},
    "cai-all-es": {
        "cai": {"prioritization": "rank", "bonus": True, "active": True, **EARLY_STOPPED_MODEL_TRAINING},
        "agent": {"random_eps": 0.0},
    },
    # Bonus-only reward in [0, λ·max_score]: the cap at 0 that protects the sparse task reward would zero it, so it is lifted.
    "cai-intrinsic": {"cai": {"bonus": True, "extrinsic_scale": 0.0, "reward_max": 1.0}, "her": {"enabled": False}},
}

#: The paper's two DDPG terms that SB3's DDPG lacks (Table S3): action L2 penalty 1 and Q targets clipped to
#: [−1/(1−γ), 0]. Part of the Fetch env settings: without them DDPG + HER stayed at the trivial success level on
#: FetchPush for 10,000 episodes where with them it learned (docs/results_sample_efficiency.md). They belong to DDPG:
#: with another ``algo`` they are dropped unless set explicitly (see :func:`make_config`).
PAPER_DDPG_REGULARISERS: Config = {"action_l2_penalty": 1.0, "q_target_clip": "sparse"}

#: Environment-specific settings (spec §3 and §4); keys are env ids without the ``module:`` prefix.
ENV_SETTINGS: dict[str, Config] = {
    # The paper has no RL runs on 1D-Slide: its schedule is scaled down to the env's size (30-step episodes, a 4-dim
    # state), so that the model costs about as much as the agent, and the model is the paper's 1D-Slide network
    # (Table S1: 4 x 128 ReLU, spectral norm, no input normalisation, variance in [1e-6, 5]). The Fetch network
    # (4 x 256 Tanh, input BatchNorm) detects 1D-Slide influence far worse from a few hundred episodes (ROC-AUC 0.74-0.97,
    # AP 0.10-0.35 against 0.99 / 0.65-0.90, docs/results_sample_efficiency.md).
    "OneDSlide-v0": {
        "episodes": 3_000,
        "cai": {
            "target_scale": 1.0,
            "schedule": [[0, 3_000, 0.0], [200, 500, 0.0], [1_200, 500, 0.25]],
            "hidden_sizes": [128, 128, 128, 128],
            "activation": "relu",
            "input_norm": False,
            "spectral_norm_hidden": True,
            "min_var": 1e-6,
            "max_var": 5.0,
        },
    },
    "FetchPush-v4": {"agent": PAPER_DDPG_REGULARISERS, "cai": {"target_scale": 50.0}},
    "FetchPickAndPlace-v4": {"agent": PAPER_DDPG_REGULARISERS, "cai": {"target_scale": 50.0}},
    "FetchRotTable-v0": {
        "agent": {**PAPER_DDPG_REGULARISERS, "learning_rate": 3e-4, "gamma": 0.95, "tau": 0.01},
        "cai": {"target_scale": 50.0, "hidden_sizes": [386, 386, 386, 386]},
        "episodes": 30_000,
    },
    "FetchRotTableDense-v0": {
        "agent": {**PAPER_DDPG_REGULARISERS, "learning_rate": 3e-4, "gamma": 0.95, "tau": 0.01},
        "cai": {"target_scale": 50.0, "hidden_sizes": [386, 386, 386, 386]},
        "episodes": 30_000,
    },
}


def uses_cai_model(config: Config) -> bool:
    """Whether a configuration needs the CAI forward model (any of prioritization, bonus, active exploration).

    :param config: A full configuration.
    """
    cai = config["cai"]
    return cai["prioritization"] != "uniform" or bool(cai["bonus"]) or bool(cai["active"])


def requests_ddpg_regularisers(config: Config) -> bool:
    """Whether ``agent.action_l2_penalty`` or ``agent.q_target_clip`` is set (whatever the algorithm).

    :param config: A full configuration.
    """
    agent = config["agent"]
    return agent["action_l2_penalty"] > 0 or agent["q_target_clip"] is not None


def uses_regularized_ddpg(config: Config) -> bool:
    """Whether a configuration trains :class:`~sb3_cai.ddpg.RegularizedDDPG`: DDPG with the paper's regularisers.

    :param config: A full configuration.
    """
    return config["algo"] == "ddpg" and requests_ddpg_regularisers(config)


def q_target_clip_bounds(config: Config) -> tuple[float, float] | None:
    """``agent.q_target_clip`` as ``(low, high)``: ``"sparse"`` means ``[−1/(1−γ), 0]`` at the run's γ.

    :param config: A full configuration.
    """
    clip = config["agent"]["q_target_clip"]
    if clip is None:
        return None
    if clip == "sparse":
        from sb3_cai.ddpg import sparse_return_bounds

        try:
            return sparse_return_bounds(config["agent"]["gamma"])
        except ValueError as error:
            raise ConfigError(f'agent.q_target_clip="sparse": {error}') from error
    if (
        not isinstance(clip, (list, tuple))
        or len(clip) != 2
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in clip)
        or not clip[0] < clip[1]
    ):
        raise ConfigError(
            f'Configuration value agent.q_target_clip={clip!r}: use null, "sparse" or [low, high] with low < high'
        )
    return float(clip[0]), float(clip[1])


def training_callback_kwargs(config: Config) -> dict[str, Any]:
    """Keyword arguments of :class:`~sb3_cai.callbacks.CAIModelTrainingCallback` for a configuration, as plain data
    (the schedule as the dict form of :class:`~sb3_cai.schedule.CAITrainingSchedule`), so that the zoo can save them.

    :param config: A configuration from :func:`make_config`.
    """
    cai = config["cai"]
    return {
        "schedule": {
            "phases": [list(phase) for phase in cai["schedule"]],
            "first_round": cai["first_round"],
            "train_every": cai["train_every"],
            "end": cai["schedule_end"],
            "batch_size": cai["model_batch_size"],
            "recent_episodes": cai["recent_episodes"],
        },
        "model_kwargs": {
            "hidden_sizes": list(cai["hidden_sizes"]),
            "activation": cai["activation"],
            "input_norm": cai["input_norm"],
            "spectral_norm_hidden": cai["spectral_norm_hidden"],
            "min_var": cai["min_var"],
            "max_var": cai["max_var"],
        },
        "target_scale": cai["target_scale"],
        "n_actions": cai["n_actions"],
        "learning_rate": cai["model_lr"],
        "early_stopping": cai["early_stopping"],
        "validation_every": cai["validation_every"],
        "validate_first": cai["validate_first"],
        "restore_best": cai["restore_best"],
        "validation_size": cai["validation_size"],
        "patience": cai["patience"],
        "min_delta": cai["min_delta"],
        "rescore_newest_only": cai["rescore_newest_only"],
        "trainer_kwargs": {"precision": cai["model_precision"], "fused": cai["model_fused_adam"]},
    }


def exploration_callback_kwargs(config: Config) -> dict[str, Any] | None:
    """Keyword arguments of :class:`~sb3_cai.callbacks.ActiveExplorationCallback` (``None``: no exploration callback,
    i.e. neither active exploration nor random ε).

    :param config: A configuration from :func:`make_config`.
    """
    cai = config["cai"]
    active_eps = cai["active_eps"] if cai["active"] else 0.0
    if active_eps == 0 and config["agent"]["random_eps"] == 0:
        return None
    return {"eps": active_eps, "random_eps": config["agent"]["random_eps"], "n_candidates": cai["n_candidates"]}


def bonus_wrapper_kwargs(config: Config) -> dict[str, float] | None:
    """Keyword arguments of :class:`~sb3_cai.wrappers.CAIBonusWrapper` (``None`` when the bonus is off).

    :param config: A configuration from :func:`make_config`.
    """
    cai = config["cai"]
    if not cai["bonus"]:
        return None
    return {key: cai[key] for key in ("bonus_scale", "max_score", "reward_max", "extrinsic_scale")}


def env_short_id(env_id: str) -> str:
    """The env id without a ``module:`` prefix (``"cai_envs:OneDSlide-v0"`` -> ``"OneDSlide-v0"``).

    :param env_id: A gymnasium id.
    """
    return env_id.split(":", 1)[-1]


def make_config(preset: str, env_id: str | None = None, overrides: dict[str, Any] | None = None) -> Config:
    """Build the full configuration of a run: base settings, then the preset, the env's settings and the overrides.

    The env's settings may turn on the paper's DDPG regularisers (:data:`PAPER_DDPG_REGULARISERS`); when the
    overrides choose another ``algo`` (TD3, SAC, TQC have no such terms), they are turned off again unless the
    overrides set them too (then :func:`validate_config` rejects the combination with a clear error).

    :param preset: One of :data:`PRESETS`.
    :param env_id: The gymnasium id (default: the base config's env).
    :param overrides: A nested mapping of user overrides (validated against the schema).
    :return: The effective configuration.
    """
    if preset not in PRESETS:
        raise ConfigError(f"Unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
    config = deep_update(BASE_CONFIG, PRESETS[preset])
    config["preset"] = preset
    overrides = copy.deepcopy(overrides) if overrides else {}
    env_id = env_id or overrides.pop("env", None) or config["env"]
    config["env"] = env_id
    config = deep_update(config, ENV_SETTINGS.get(env_short_id(env_id), {}))
    if "preset" in overrides and overrides.pop("preset") != preset:
        raise ConfigError("The preset is chosen with --preset, not by an override")
    config = deep_update(config, overrides)
    if config["algo"] != "ddpg":
        for key in PAPER_DDPG_REGULARISERS:
            if key not in overrides.get("agent", {}):
                config["agent"][key] = copy.deepcopy(BASE_CONFIG["agent"][key])
    validate_config(config)
    return config


def validate_config(config: Config) -> None:
    """Check the values that types alone do not constrain; raise :class:`ConfigError` naming the key.

    :param config: A full configuration.
    """
    checks: list[tuple[str, bool]] = [
        ("episodes", config["episodes"] > 0),
        ("n_envs", config["n_envs"] >= 1),
        ("torch_threads", config["torch_threads"] >= 1),
        ("agent.learning_rate", config["agent"]["learning_rate"] > 0),
        ("agent.gamma", 0 < config["agent"]["gamma"] <= 1),
        ("agent.tau", 0 < config["agent"]["tau"] <= 1),
        ("agent.batch_size", config["agent"]["batch_size"] >= 1),
        ("agent.gradient_steps", config["agent"]["gradient_steps"] >= 1),
        ("agent.buffer_size", config["agent"]["buffer_size"] >= 1),
        ("agent.warmup_episodes", config["agent"]["warmup_episodes"] >= 1),
        ("agent.action_noise_sigma", config["agent"]["action_noise_sigma"] >= 0),
        ("agent.random_eps", 0 <= config["agent"]["random_eps"] <= 1),
        ("agent.clip_obs", config["agent"]["clip_obs"] > 0),
        ("agent.action_l2_penalty", config["agent"]["action_l2_penalty"] >= 0),
        ("her.n_sampled_goal", config["her"]["n_sampled_goal"] >= 0),
        ("her.goal_selection_strategy", config["her"]["goal_selection_strategy"] in ("future", "final", "episode")),
        ("cai.prioritization", config["cai"]["prioritization"] in ("rank", "proportional", "uniform")),
        ("cai.alpha", config["cai"]["alpha"] > 0),
        ("cai.bonus_scale", config["cai"]["bonus_scale"] >= 0),
        ("cai.max_score", config["cai"]["max_score"] > 0),
        ("cai.active_eps", 0 <= config["cai"]["active_eps"] <= 1),
        ("cai.n_candidates", config["cai"]["n_candidates"] >= 2),
        ("cai.n_actions", config["cai"]["n_actions"] >= 2),
        ("cai.target_scale", config["cai"]["target_scale"] > 0),
        ("cai.min_var", config["cai"]["min_var"] > 0),
        ("cai.max_var", config["cai"]["max_var"] > config["cai"]["min_var"]),
        ("cai.model_lr", config["cai"]["model_lr"] > 0),
        ("cai.model_batch_size", config["cai"]["model_batch_size"] >= 1),
        ("cai.model_precision", config["cai"]["model_precision"] in PRECISIONS),
        ("cai.train_every", config["cai"]["train_every"] >= 1),
        ("cai.first_round", config["cai"]["first_round"] >= 1),
        ("cai.schedule_end", config["cai"]["schedule_end"] is None or config["cai"]["schedule_end"] >= 0),
        ("cai.recent_episodes", config["cai"]["recent_episodes"] >= 1),
        ("cai.validation_every", config["cai"]["validation_every"] >= 1),
        ("cai.validation_size", config["cai"]["validation_size"] >= 1),
        ("cai.patience", config["cai"]["patience"] >= 1),
        ("cai.min_delta", config["cai"]["min_delta"] >= 0),
        ("eval.every_episodes", config["eval"]["every_episodes"] >= 1),
        ("eval.n_episodes", config["eval"]["n_episodes"] >= 0),
        ("eval.stop_consecutive", config["eval"]["stop_consecutive"] >= 1),
        ("checkpoint.every_episodes", config["checkpoint"]["every_episodes"] >= 1),
    ]
    for key, ok in checks:
        if not ok:
            section, _, leaf = key.rpartition(".")
            value = config[section][leaf] if section else config[key]
            raise ConfigError(f"Configuration value {key}={value!r} is out of range")
    if config["algo"] not in ("ddpg", "td3", "sac", "tqc"):
        raise ConfigError(f"Configuration value algo={config['algo']!r}: choose one of ddpg, td3, sac, tqc")
    q_target_clip_bounds(config)  # raises on a malformed value
    if requests_ddpg_regularisers(config) and config["algo"] != "ddpg":
        raise ConfigError(
            f"agent.action_l2_penalty and agent.q_target_clip are the paper's DDPG settings; algo={config['algo']!r} "
            "does not support them (use algo=ddpg or leave them at 0 / null)"
        )
    if not all(isinstance(h, int) and h > 0 for h in config["cai"]["hidden_sizes"]):
        raise ConfigError(f"Configuration value cai.hidden_sizes={config['cai']['hidden_sizes']!r} must be positive integers")
    schedule = config["cai"]["schedule"]
    if not schedule or any(not isinstance(phase, (list, tuple)) or len(phase) != 3 for phase in schedule):
        raise ConfigError("Configuration value cai.schedule must be a list of [first_episode, n_minibatches, recent_fraction]")
    from sb3_cai.schedule import CAITrainingSchedule  # pure Python: checks the phases as the callback will

    try:
        CAITrainingSchedule.from_phases(schedule, first_round=config["cai"]["first_round"], end=config["cai"]["schedule_end"])
    except (TypeError, ValueError) as error:
        raise ConfigError(f"Configuration value cai.schedule={schedule!r}: {error}") from error
    _validate_stop_at_success(config)
    newest = config["cai"]["rescore_newest_only"]
    if newest is not None and (isinstance(newest, bool) or not isinstance(newest, int) or newest < 1):
        raise ConfigError(f"Configuration value cai.rescore_newest_only={newest!r} must be null or a positive integer")
    for key in ("input_norm", "spectral_norm_hidden"):
        if not isinstance(config["cai"][key], bool):
            raise ConfigError(f"Configuration value cai.{key}={config['cai'][key]!r} must be true or false")
    activations = ("elu", "gelu", "leaky_relu", "relu", "silu", "tanh")  # sb3_cai.influence.model.ACTIVATIONS
    if config["cai"]["activation"].lower() not in activations:
        raise ConfigError(f"Configuration value cai.activation={config['cai']['activation']!r}: choose one of {activations}")
    if config["cai"]["active"] and config["cai"]["active_eps"] + config["agent"]["random_eps"] > 1:
        raise ConfigError(
            f"cai.active_eps + agent.random_eps = {config['cai']['active_eps'] + config['agent']['random_eps']} "
            "exceeds 1 (both are per-step probabilities)"
        )
    if config["cai"]["bonus"] is False and config["cai"]["extrinsic_scale"] != 1.0:
        raise ConfigError("cai.extrinsic_scale only applies with cai.bonus=true")


def _validate_stop_at_success(config: Config) -> None:
    """``eval.stop_at_success``: null or a success rate in (0, 1], and only with evaluations."""
    stop = config["eval"]["stop_at_success"]
    if stop is None:
        return
    if isinstance(stop, bool) or not isinstance(stop, (int, float)) or not 0 < stop <= 1:
        raise ConfigError(f"Configuration value eval.stop_at_success={stop!r} must be null or a success rate in (0, 1]")
    if config["eval"]["n_episodes"] == 0:
        raise ConfigError("eval.stop_at_success needs evaluations (eval.n_episodes > 0)")
