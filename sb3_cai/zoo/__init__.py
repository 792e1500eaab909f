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
"""

from __future__ import annotations

from typing import Any

from sb3_cai.config import Config, ConfigError
from sb3_cai.presets import (
    bonus_wrapper_kwargs,
    exploration_callback_kwargs,
    make_config,
    training_callback_kwargs,
    uses_cai_model,
    uses_regularized_ddpg,
)

#: What the zoo dicts change relative to the presets: plain SB3 DDPG (see the module docstring).
ZOO_OVERRIDES: dict[str, Any] = {"agent": {"action_l2_penalty": 0.0, "q_target_clip": None}}

#: The envs that get hyperparameters (FetchRotTable and 1D-Slide need ``--gym-packages cai_envs``).
ZOO_ENVS: dict[str, int] = {
    "FetchPush-v4": 50,
    "FetchPickAndPlace-v4": 50,
    "FetchRotTable-v0": 50,
    "OneDSlide-v0": 30,
}


def zoo_env_hyperparams(config: Config, horizon: int) -> dict[str, Any]:
    """The zoo's hyperparameter entry of one env for an effective sb3-cai configuration.

    :param config: A configuration from :func:`sb3_cai.presets.make_config`.
    :param horizon: The env's episode length.
    """
    if uses_regularized_ddpg(config):
        raise ConfigError(
            "agent.action_l2_penalty / agent.q_target_clip need sb3_cai.RegularizedDDPG, which rl-zoo3's fixed --algo "
            "table cannot load; train such runs with `sb3-cai train`"
        )
    agent, her, cai = config["agent"], config["her"], config["cai"]
    n_sampled_goal = her["n_sampled_goal"] if her["enabled"] else 0
    buffer_kwargs = f"n_sampled_goal={n_sampled_goal}, goal_selection_strategy={her['goal_selection_strategy']!r}"
    if uses_cai_model(config):
        # The class name keeps "HerReplayBuffer" in it: the zoo's enjoy script checks for that substring.
        buffer_class = "importlib.import_module('sb3_cai').CAIHerReplayBuffer"
        buffer_kwargs += f", prioritization={cai['prioritization']!r}, alpha={cai['alpha']!r}"
    else:
        buffer_class = "HerReplayBuffer"
    params: dict[str, Any] = {
        "n_timesteps": config["episodes"] * horizon,
        "policy": "MultiInputPolicy",
        "learning_rate": agent["learning_rate"],
        "buffer_size": agent["buffer_size"],
        "batch_size": agent["batch_size"],
        "gamma": agent["gamma"],
        "tau": agent["tau"],
        "learning_starts": agent["warmup_episodes"] * horizon,
        "train_freq": [1, "episode"],
        "gradient_steps": agent["gradient_steps"],
        "noise_type": "normal",
        "noise_std": agent["action_noise_sigma"],
        "policy_kwargs": f"dict(net_arch={list(agent['net_arch'])!r})",
        "replay_buffer_class": buffer_class,
        "replay_buffer_kwargs": f"dict({buffer_kwargs})",
        "monitor_kwargs": "dict(info_keywords=('is_success',))",
    }
    if agent["norm_obs"]:
        params["normalize"] = f"dict(norm_obs=True, norm_reward=False, clip_obs={agent['clip_obs']!r})"
    bonus = bonus_wrapper_kwargs(config)
    if bonus is not None:
        params["env_wrapper"] = [{"sb3_cai.wrappers.CAIBonusWrapper": bonus}]
    callbacks: list[dict[str, Any]] = []
    if uses_cai_model(config):
        callbacks.append({"sb3_cai.callbacks.CAIModelTrainingCallback": training_callback_kwargs(config)})
    exploration = exploration_callback_kwargs(config)
    if exploration is not None:
        callbacks.append({"sb3_cai.callbacks.ActiveExplorationCallback": exploration})
    if callbacks:
        params["callback"] = callbacks
    return params


def zoo_hyperparams(preset: str) -> dict[str, dict[str, Any]]:
    """The zoo hyperparameter dict of a preset: one entry per env of :data:`ZOO_ENVS`, with :data:`ZOO_OVERRIDES`.

    :param preset: One of :data:`sb3_cai.presets.PRESETS`.
    """
    configs = {env_id: make_config(preset, env_id, ZOO_OVERRIDES) for env_id in ZOO_ENVS}
    return {env_id: zoo_env_hyperparams(configs[env_id], horizon) for env_id, horizon in ZOO_ENVS.items()}
