"""From a configuration to the components of a run and their keyword arguments: the one place that turns a config
into SB3 and sb3-cai arguments, used by ``sb3-cai train`` (:mod:`sb3_cai.training`) and by the rl-zoo3 modules
(:mod:`sb3_cai.zoo`) alike.

Everything here is plain data (names and keyword arguments, no classes), so this module imports neither torch nor SB3.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from sb3_cai.config import Config, ConfigError

#: The ``cai`` keys of a model round's settings (:class:`~sb3_cai.influence.trainer.RoundSettings`).
ROUND_KEYS = (
    "early_stopping",
    "validation_every",
    "validate_first",
    "restore_best",
    "validation_size",
    "patience",
    "min_delta",
)


@dataclass(frozen=True)
class RunComponents:
    """What a run is made of, as plain data.

    :param algo: ``ddpg``, ``td3``, ``sac``, ``tqc``, ``regularized_ddpg`` (:class:`~sb3_cai.ddpg.RegularizedDDPG`),
        or with PER ``per_ddpg``, ``per_td3``, ``per_sac`` (:data:`sb3_cai.per.PER_ALGORITHMS`)
    :param agent_kwargs: keyword arguments of the algorithm other than policy, env, replay buffer and action noise
    :param action_noise_sigma: standard deviation of Gaussian action noise (``None``: the algorithm has none)
    :param cai_buffer: the replay buffer is :class:`~sb3_cai.buffers.CAIHerReplayBuffer` (else SB3's
        ``HerReplayBuffer``)
    :param buffer_kwargs: keyword arguments of the replay buffer
    :param buffer: the replay buffer's class name (one of :data:`BUFFER_CLASSES`)
    :param bonus_kwargs: of :class:`~sb3_cai.wrappers.CAIBonusWrapper` (``None``: no bonus)
    :param training_kwargs: of :class:`~sb3_cai.callbacks.CAIModelTrainingCallback` (``None``: no CAI model)
    :param exploration_kwargs: of :class:`~sb3_cai.callbacks.ActiveExplorationCallback` (``None``: none)
    """

    algo: str
    agent_kwargs: dict[str, Any]
    action_noise_sigma: float | None
    cai_buffer: bool
    buffer_kwargs: dict[str, Any]
    bonus_kwargs: dict[str, float] | None
    training_kwargs: dict[str, Any] | None
    exploration_kwargs: dict[str, Any] | None
    buffer: str = "HerReplayBuffer"


#: The replay buffer of each ``replay.prioritization`` (``none``: SB3's, or CAI's when the CAI model is used); all but
#: SB3's are exported by :mod:`sb3_cai`.
BUFFER_CLASSES = {
    "her": "HerReplayBuffer",
    "cai": "CAIHerReplayBuffer",
    "per": "PrioritizedHerReplayBuffer",
    "ebp": "EnergyHerReplayBuffer",
}


def run_components(config: Config, horizon: int) -> RunComponents:
    """The components of a run and their keyword arguments (the paper's base settings, spec §3, Table S3).

    :param config: A configuration from :func:`~sb3_cai.presets.make_config`.
    :param horizon: The env's episode length.
    """
    agent, n_envs = config["agent"], config["n_envs"]
    buffer_kwargs: dict[str, Any] = {
        "n_sampled_goal": config["her"]["n_sampled_goal"] if config["her"]["enabled"] else 0,
        "goal_selection_strategy": config["her"]["goal_selection_strategy"],
    }
    if uses_cai_model(config):
        buffer_kwargs.update(prioritization=config["cai"]["prioritization"], alpha=config["cai"]["alpha"])
    buffer_kwargs.update(replay_buffer_kwargs(config))
    agent_kwargs: dict[str, Any] = {
        "learning_rate": agent["learning_rate"],
        "buffer_size": agent["buffer_size"],
        "learning_starts": agent["warmup_episodes"] * horizon,
        "batch_size": agent["batch_size"],
        "tau": agent["tau"],
        "gamma": agent["gamma"],
        # One round of updates per collected episode (per episode of every sub-env when n_envs > 1).
        "train_freq": (1, "episode") if n_envs == 1 else (horizon, "step"),
        "gradient_steps": agent["gradient_steps"] * n_envs,
        "policy_kwargs": {"net_arch": list(agent["net_arch"])},
        "seed": config["seed"],
        "device": agent["device"],
    }
    if uses_regularized_ddpg(config):
        agent_kwargs.update(action_l2_penalty=agent["action_l2_penalty"], q_target_clip=q_target_clip_bounds(config))
    return RunComponents(
        algo=agent_algo(config),
        agent_kwargs=agent_kwargs,
        action_noise_sigma=agent["action_noise_sigma"] if config["algo"] in ("ddpg", "td3") else None,
        cai_buffer=uses_cai_model(config),
        buffer_kwargs=buffer_kwargs,
        bonus_kwargs=bonus_wrapper_kwargs(config),
        training_kwargs=training_callback_kwargs(config) if uses_cai_model(config) else None,
        exploration_kwargs=exploration_callback_kwargs(config),
        buffer=BUFFER_CLASSES[buffer_kind(config)],
    )


def buffer_kind(config: Config) -> str:
    """Which replay buffer a run uses: ``per`` or ``ebp`` (``replay.prioritization``), ``cai`` (the CAI model is used)
    or ``her`` (SB3's ``HerReplayBuffer``).

    :param config: A full configuration.
    """
    mode = config["replay"]["prioritization"]
    if mode != "none":
        return str(mode)
    return "cai" if uses_cai_model(config) else "her"


def replay_buffer_kwargs(config: Config) -> dict[str, Any]:
    """The keyword arguments of the PER or EBP buffer that come from the ``replay`` section (empty for the others).

    :param config: A full configuration.
    """
    replay, mode = config["replay"], config["replay"]["prioritization"]
    if mode == "per":
        return {
            "alpha": replay["per_alpha"],
            "beta": replay["per_beta"],
            "beta_episodes": replay["per_beta_episodes"],
            "eps": replay["per_eps"],
        }
    if mode == "ebp":
        return {
            "clip_energy": replay["ebp_clip"],
            "delta_t": replay["ebp_delta_t"],
            "g": replay["ebp_g"],
            "mass": replay["ebp_mass"],
        }
    return {}


def agent_algo(config: Config) -> str:
    """The algorithm that trains a run: ``config["algo"]``, ``regularized_ddpg`` for DDPG with the paper's
    regularisers (:class:`~sb3_cai.ddpg.RegularizedDDPG`), or ``per_<algo>`` with PER (the algorithm hands the TD
    errors to the buffer and weights its critic loss, :mod:`sb3_cai.per`; ``per_ddpg`` takes the regularisers).

    :param config: A full configuration.
    """
    if config["replay"]["prioritization"] == "per":
        return f"per_{config['algo']}"
    return "regularized_ddpg" if uses_regularized_ddpg(config) else config["algo"]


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

    :param config: A configuration from :func:`~sb3_cai.presets.make_config`.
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
            "target_scale": cai["target_scale"],
        },
        "scorer_kwargs": {"n_actions": cai["n_actions"], "compile_actions": cai["active_compile"]},
        "trainer_kwargs": {"lr": cai["model_lr"], "precision": cai["model_precision"], "fused": cai["model_fused_adam"]},
        "round_settings": {key: cai[key] for key in ROUND_KEYS},
        "rescore_newest_only": cai["rescore_newest_only"],
        "device": cai["device"],
        "pipeline": cai["pipeline"],
        "round_lag": cai["round_lag"],
        "worker_threads": cai["worker_threads"],
    }


def exploration_callback_kwargs(config: Config) -> dict[str, Any] | None:
    """Keyword arguments of :class:`~sb3_cai.callbacks.ActiveExplorationCallback` (``None``: no exploration callback,
    i.e. neither active exploration nor random ε).

    :param config: A configuration from :func:`~sb3_cai.presets.make_config`.
    """
    cai = config["cai"]
    active_eps = cai["active_eps"] if cai["active"] else 0.0
    if active_eps == 0 and config["agent"]["random_eps"] == 0:
        return None
    return {"eps": active_eps, "random_eps": config["agent"]["random_eps"], "n_candidates": cai["n_candidates"]}


def bonus_wrapper_kwargs(config: Config) -> dict[str, float] | None:
    """Keyword arguments of :class:`~sb3_cai.wrappers.CAIBonusWrapper` (``None`` when the bonus is off).

    :param config: A configuration from :func:`~sb3_cai.presets.make_config`.
    """
    cai = config["cai"]
    if not cai["bonus"]:
        return None
    return {key: cai[key] for key in ("bonus_scale", "max_score", "reward_max", "extrinsic_scale")}
