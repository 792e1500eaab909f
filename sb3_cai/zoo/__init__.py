"""rl-baselines3-zoo hyperparameters for DDPG with sb3-cai's presets.

Each preset has a module here whose ``hyperparams`` dict the zoo reads with ``-conf``::

    python -m rl_zoo3.train --algo ddpg --env FetchRotTable-v0 --gym-packages cai_envs -conf sb3_cai.zoo.cai_prio

The dicts are built from :mod:`sb3_cai.presets`, so the zoo and ``sb3-cai train`` run the same settings. Values
that the zoo ``eval()``s (``replay_buffer_class``, ``replay_buffer_kwargs``, ``policy_kwargs``, ``normalize``,
``monitor_kwargs``) are strings that only use names of the zoo's own module (``importlib``, ``dict``), because the
zoo evaluates them there, where sb3-cai is not imported. Callbacks and the bonus wrapper load by dotted name.

One difference to ``sb3-cai train``: the zoo trains SB3's own DDPG. Its fixed ``--algo`` table cannot load
:class:`sb3_cai.RegularizedDDPG`, so the Fetch settings' action L2 penalty and Q-target clip
(:data:`sb3_cai.presets.PAPER_DDPG_REGULARISERS`) are turned off in these dicts (:data:`ZOO_OVERRIDES`) — the zoo
runs are SB3 DDPG + HER with the CAI components, like ``sb3-cai train --set agent.action_l2_penalty=0 --set
agent.q_target_clip=null``.

The PER preset (``her-per``) has no module: PER needs an algorithm that hands its TD errors to the buffer and weights
its critic loss (:mod:`sb3_cai.per`), which the zoo's SB3 DDPG does not; :func:`zoo_env_hyperparams` refuses it.
EBP (``her-ebp``) is a buffer only and has its module.
"""

from __future__ import annotations

from typing import Any

from sb3_cai.components import run_components
from sb3_cai.config import Config, ConfigError
from sb3_cai.presets import make_config

#: What the zoo dicts change relative to the presets: plain SB3 DDPG (see the module docstring).
ZOO_OVERRIDES: dict[str, Any] = {"agent": {"action_l2_penalty": 0.0, "q_target_clip": None}}

#: The envs that get hyperparameters (FetchRotTable and 1D-Slide need ``--gym-packages cai_envs``); their episode
#: lengths come from their gymnasium specs.
ZOO_ENVS: tuple[str, ...] = ("FetchPush-v4", "FetchPickAndPlace-v4", "FetchRotTable-v0", "OneDSlide-v0")


def zoo_env_hyperparams(config: Config, horizon: int) -> dict[str, Any]:
    """The zoo's hyperparameter entry of one env for an effective sb3-cai configuration (from
    :func:`sb3_cai.components.run_components`, as ``sb3-cai train`` builds it), written in the zoo's format.

    :param config: A configuration from :func:`sb3_cai.presets.make_config`.
    :param horizon: The env's episode length.
    """
    components = run_components(config, horizon)
    if components.algo == "regularized_ddpg":
        raise ConfigError(
            "agent.action_l2_penalty / agent.q_target_clip need sb3_cai.RegularizedDDPG, which rl-zoo3's fixed --algo "
            "table cannot load; train such runs with `sb3-cai train`"
        )
    if components.algo.startswith("per_"):
        raise ConfigError(
            "replay.prioritization='per' needs sb3_cai's PER algorithms (they hand the TD errors to the buffer), which "
            "rl-zoo3's fixed --algo table cannot load; train such runs with `sb3-cai train`"
        )
    agent = components.agent_kwargs
    buffer_kwargs = ", ".join(f"{key}={value!r}" for key, value in components.buffer_kwargs.items())
    # The class name keeps "HerReplayBuffer" in it: the zoo's enjoy script checks for that substring.
    buffer_class = components.buffer
    if buffer_class != "HerReplayBuffer":
        buffer_class = f"importlib.import_module('sb3_cai').{buffer_class}"
    params: dict[str, Any] = {
        "n_timesteps": config["episodes"] * horizon,
        "policy": "MultiInputPolicy",
        **{key: agent[key] for key in ("learning_rate", "buffer_size", "batch_size", "gamma", "tau", "learning_starts")},
        "train_freq": list(agent["train_freq"]),
        "gradient_steps": agent["gradient_steps"],
    }
    if components.action_noise_sigma is not None:
        params.update(noise_type="normal", noise_std=components.action_noise_sigma)
    params.update(
        policy_kwargs=f"dict(net_arch={agent['policy_kwargs']['net_arch']!r})",
        replay_buffer_class=buffer_class,
        replay_buffer_kwargs=f"dict({buffer_kwargs})",
        monitor_kwargs="dict(info_keywords=('is_success',))",
    )
    if config["agent"]["norm_obs"]:
        params["normalize"] = f"dict(norm_obs=True, norm_reward=False, clip_obs={config['agent']['clip_obs']!r})"
    if components.bonus_kwargs is not None:
        params["env_wrapper"] = [{"sb3_cai.wrappers.CAIBonusWrapper": components.bonus_kwargs}]
    callbacks: list[dict[str, Any] | str] = []
    if components.training_kwargs is not None:
        callbacks.append({"sb3_cai.callbacks.CAIModelTrainingCallback": components.training_kwargs})
        callbacks.append("sb3_cai.callbacks.CAIDiagnosticsCallback")  # as sb3-cai train logs them
    if components.exploration_kwargs is not None:
        callbacks.append({"sb3_cai.callbacks.ActiveExplorationCallback": components.exploration_kwargs})
    if callbacks:
        params["callback"] = callbacks
    return params


#: Presets without a zoo module (see the module docstring).
NO_ZOO_MODULE: tuple[str, ...] = ("her-per",)


def zoo_hyperparams(preset: str) -> dict[str, dict[str, Any]]:
    """The zoo hyperparameter dict of a preset: one entry per env of :data:`ZOO_ENVS`, with :data:`ZOO_OVERRIDES`.

    :param preset: One of :data:`sb3_cai.presets.PRESETS`.
    """
    from sb3_cai.training import episode_length

    return {
        env_id: zoo_env_hyperparams(make_config(preset, env_id, ZOO_OVERRIDES), episode_length(env_id)) for env_id in ZOO_ENVS
    }
