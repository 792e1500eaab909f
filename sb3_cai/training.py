"""Build and run one training run from a configuration: envs, agent, CAI components, evaluation, checkpoints.

This module wires sb3-cai's public components together on SB3's DDPG (or TD3/SAC/TQC) exactly as a user would by
hand; the CLI (:mod:`sb3_cai.cli`) is a thin layer over :func:`train` and :func:`resume`.

A run directory holds::

    config.yaml           the effective configuration (preset + env settings + overrides)
    results.csv / .json   evaluation rows: episode, timesteps, success_rate, mean_return, wall_time_s
    results_dropped.csv   (after a resume) rows evaluated after the last checkpoint of an interrupted run
    tb/                   TensorBoard event files (SB3's rollout/, train/, eval/ and sb3-cai's cai/ tags)
    checkpoint/           the last complete checkpoint: manifest.json (written last) and model.zip, vecnormalize.pkl,
                          cai_model.pt, replay_buffer.pkl, random_state.json, state.json (see sb3_cai.checkpoints)
"""

from __future__ import annotations

import importlib
import shutil
import signal
import sys
import threading
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import DDPG, SAC, TD3, HerReplayBuffer
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv, VecNormalize

from sb3_cai.checkpoints import (
    CAI_MODEL_FILE,
    CHECKPOINT_DIR,
    MODEL_FILE,
    REPLAY_BUFFER_FILE,
    STOPPED_KEY,
    VEC_NORMALIZE_FILE,
    RunCheckpointCallback,
    load_vec_normalize,
    open_checkpoint,
    required_parts,
)
from sb3_cai.components import agent_algo, bonus_wrapper_kwargs, run_components
from sb3_cai.config import (
    DEFAULTS,
    Config,
    ConfigError,
    RunError,
    RunInterrupted,
    deep_update,
    load_yaml,
    save_yaml,
    validate_config,
)
from sb3_cai.evaluation import EpisodeEvalCallback, drop_results_after
from sb3_cai.presets import env_short_id
from sb3_cai.random_state import (
    ResetRecorder,
    observations_equal,
    own_generator,
    replay_vec_env_reset,
    restore_global_random_state,
    restore_vec_env_random_states,
    set_generator_state,
)

CONFIG_FILE = "config.yaml"
RESULTS_FILE = "results.csv"

#: The configuration a run was started with, kept beside the editable ``config.yaml`` (which a resume checks against it).
STARTED_CONFIG_FILE = ".config_started.yaml"

#: Keys of ``config.yaml`` that a resume may change: the budget, evaluation, checkpoints and display. Everything else
#: is fixed by the checkpoint (the agent, the buffer, the CAI model and their settings were made with it).
RESUMABLE_KEYS = ("episodes", "progress_bar", "eval", "checkpoint")


class InterruptCallback(BaseCallback):
    """Stops ``learn()`` at the next rollout start after SIGINT or SIGTERM, once the episode under way is stored and
    trained on, so that the checkpoint written there (:class:`~sb3_cai.checkpoints.RunCheckpointCallback`'s
    ``should_stop``) is exact; a second SIGINT aborts at once (Python's default ``KeyboardInterrupt``).

    :meth:`install` sets the handlers (main thread only), :meth:`uninstall` restores the previous ones.
    """

    def __init__(self) -> None:
        super().__init__(verbose=0)
        #: The signal received (``None``: none yet).
        self.signum: int | None = None
        #: Set at the first rollout start after a signal: training stops at the step after it.
        self.stopping = False
        self._previous: dict[int, Any] = {}

    def _handle(self, signum: int, frame: Any) -> None:
        if self.signum is None:
            self.signum = signum
            print(
                f"\nsb3-cai: {signal.Signals(signum).name} received: finishing the episode and writing a checkpoint "
                "(Ctrl-C again aborts without one)",
                file=sys.stderr,
            )
            signal.signal(signal.SIGINT, signal.default_int_handler)

    def install(self) -> None:
        """Handle SIGINT and SIGTERM (where this is the main thread; elsewhere nothing changes)."""
        if threading.current_thread() is not threading.main_thread():
            return
        for signum in (signal.SIGINT, signal.SIGTERM):
            self._previous[signum] = signal.signal(signum, self._handle)

    def uninstall(self) -> None:
        """Put the previous handlers back."""
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous.clear()

    def _on_rollout_start(self) -> None:
        self.stopping = self.signum is not None

    def _on_step(self) -> bool:
        return not self.stopping


def algorithm_class(name: str) -> type[OffPolicyAlgorithm]:
    """The SB3 / sb3-contrib class for an algorithm name.

    :param name: ``ddpg``, ``td3``, ``sac`` or ``tqc``.
    """
    if name == "tqc":
        from sb3_contrib import TQC

        return TQC
    classes: dict[str, type[OffPolicyAlgorithm]] = {"ddpg": DDPG, "td3": TD3, "sac": SAC}
    if name not in classes:
        raise ConfigError(f"Unknown algorithm {name!r}; choose one of ddpg, td3, sac, tqc")
    return classes[name]


def agent_class(config: Config) -> type[OffPolicyAlgorithm]:
    """The class that trains (and resumes) a run: :func:`algorithm_class` of ``config["algo"]``, or
    :class:`~sb3_cai.ddpg.RegularizedDDPG` for DDPG with ``agent.action_l2_penalty`` or ``agent.q_target_clip`` set.

    :param config: The run configuration.
    """
    return _agent_class(agent_algo(config))


def _agent_class(algo: str) -> type[OffPolicyAlgorithm]:
    if algo == "regularized_ddpg":
        from sb3_cai.ddpg import RegularizedDDPG

        return RegularizedDDPG
    if algo.startswith("per_"):
        from sb3_cai.per import PER_ALGORITHMS

        base = algo.removeprefix("per_")
        if base not in PER_ALGORITHMS:
            raise ConfigError(f"replay.prioritization='per' has no {base!r} algorithm; use ddpg, td3 or sac")
        return PER_ALGORITHMS[base]
    return algorithm_class(algo)


def ensure_env_registered(env_id: str) -> str:
    """Make sure ``env_id`` can be made: register gymnasium-robotics' and cai_envs' environments.

    An id with a ``module:`` prefix (``"cai_envs:FetchRotTable-v0"``, as ``gym.make`` accepts it) imports the module,
    which must register the id.

    :param env_id: A gymnasium id, possibly with a ``module:`` prefix.
    :return: The registered id without the module prefix (what ``gym.spec`` looks up).
    """
    if ":" in env_id:
        module, bare_id = env_id.split(":", 1)
        try:
            importlib.import_module(module)
        except ImportError as error:
            raise ConfigError(f"Environment {env_id!r}: cannot import module {module!r} ({error})") from error
        if bare_id not in gym.registry:
            raise ConfigError(f"Unknown environment {env_id!r}: importing {module!r} did not register {bare_id!r}")
        return bare_id
    import cai_envs  # noqa: F401  (registers on import)

    if env_id not in gym.registry:
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
    if env_id not in gym.registry:
        raise ConfigError(f"Unknown environment {env_id!r}: not registered by gymnasium, gymnasium-robotics or cai_envs")
    return env_id


def episode_length(env_id: str) -> int:
    """The time limit of a registered env (HER needs fixed-length, never-terminating episodes).

    :param env_id: A registered gymnasium id.
    """
    spec = gym.spec(ensure_env_registered(env_id))
    if spec.max_episode_steps is None:
        raise ConfigError(f"Environment {env_id!r} has no time limit (max_episode_steps); HER needs one")
    return int(spec.max_episode_steps)


def make_env_factory(env_id: str, seed: int, config: Config | None = None) -> Callable[[], gym.Env]:
    """A picklable factory for one training or evaluation env.

    :param env_id: The gymnasium id.
    :param seed: Seed of this sub-env (applied by the VecEnv at the first reset).
    :param config: The run configuration; when given and ``cai.bonus`` is on, the env is wrapped in
        :class:`~sb3_cai.wrappers.CAIBonusWrapper` (training env only; evaluation envs get ``None``).
    """
    return _EnvFactory(env_id, bonus_wrapper_kwargs(config) if config is not None else None)


class _EnvFactory:
    """Callable that builds one env (a class rather than a closure, so that SubprocVecEnv pickles it by reference)."""

    def __init__(self, env_id: str, bonus_kwargs: dict[str, float] | None) -> None:
        self.env_id = env_id
        self.bonus_kwargs = bonus_kwargs

    def __call__(self) -> gym.Env:
        ensure_env_registered(self.env_id)
        env: gym.Env = gym.make(self.env_id)
        env = Monitor(env, info_keywords=("is_success",))
        if self.bonus_kwargs is not None:
            from sb3_cai.wrappers import CAIBonusWrapper

            env = CAIBonusWrapper(env, **self.bonus_kwargs)
        return ResetRecorder(env)  # outermost: it sees the VecEnv's reset calls as they are made


def make_vec_env(config: Config, *, evaluation: bool = False) -> VecEnv:
    """The training (or evaluation) VecEnv of a run, with VecNormalize when ``agent.norm_obs`` is on.

    :param config: The run configuration.
    :param evaluation: Build the evaluation env: no bonus, one sub-env, normalization statistics frozen (they are
        synced from the training env before each evaluation).
    """
    n_envs = 1 if evaluation else config["n_envs"]
    seed = config["seed"] + (10_000 if evaluation else 0)
    factories = [make_env_factory(config["env"], seed + i, None if evaluation else config) for i in range(n_envs)]
    venv: VecEnv = SubprocVecEnv(factories) if n_envs > 1 else DummyVecEnv(factories)
    venv.seed(seed)
    if config["agent"]["norm_obs"]:
        venv = VecNormalize(
            venv, norm_obs=True, norm_reward=False, clip_obs=config["agent"]["clip_obs"], training=not evaluation
        )
    return venv


def build_agent(config: Config, env: VecEnv, tensorboard_log: str | None) -> OffPolicyAlgorithm:
    """The SB3 agent of a run: DDPG + a HER buffer (SB3's, CAI's, PER's or EBP's) with the paper's base settings
    (spec §3, Table S3).

    :param config: The run configuration.
    :param env: The training VecEnv.
    :param tensorboard_log: TensorBoard folder (``None`` disables it).
    """
    components = run_components(config, episode_length(config["env"]))
    replay_buffer_class: type[HerReplayBuffer] = HerReplayBuffer
    if components.buffer != HerReplayBuffer.__name__:
        import sb3_cai

        replay_buffer_class = getattr(sb3_cai, components.buffer)
    kwargs: dict[str, Any] = {
        **components.agent_kwargs,
        "replay_buffer_class": replay_buffer_class,
        "replay_buffer_kwargs": components.buffer_kwargs,
        "tensorboard_log": tensorboard_log,
        "verbose": 0,
    }
    if components.action_noise_sigma is not None:
        assert env.action_space.shape is not None, "DDPG/TD3 need a Box action space"
        action_dim = int(np.prod(env.action_space.shape))
        kwargs["action_noise"] = NormalActionNoise(np.zeros(action_dim), components.action_noise_sigma * np.ones(action_dim))
    return _agent_class(components.algo)("MultiInputPolicy", env, **kwargs)


def build_cai_callbacks(config: Config) -> tuple[BaseCallback | None, BaseCallback | None, BaseCallback | None]:
    """The CAI model-training callback with its diagnostics (when the config uses the model) and the exploration
    callback.

    :param config: The run configuration.
    :return: ``(training_callback, diagnostics_callback, exploration_callback)``; any may be ``None``.
    """
    from sb3_cai.callbacks import ActiveExplorationCallback, CAIDiagnosticsCallback, CAIModelTrainingCallback

    components = run_components(config, episode_length(config["env"]))
    training_callback: CAIModelTrainingCallback | None = None
    diagnostics: BaseCallback | None = None
    if components.training_kwargs is not None:
        training_callback = CAIModelTrainingCallback(**components.training_kwargs, seed=config["seed"])
        diagnostics = CAIDiagnosticsCallback(training_callback)
    exploration_callback: BaseCallback | None = None
    if components.exploration_kwargs is not None:
        exploration_callback = ActiveExplorationCallback(**components.exploration_kwargs, seed=config["seed"] + 1)
    return training_callback, diagnostics, exploration_callback


def check_startable(config: Config) -> None:
    """Everything about a configuration that can only be checked against the env, torch or SB3 (the schema checks the
    rest): a registered goal-conditioned env with a time limit and a Box action space, a torch device, a replay buffer
    that holds an episode. Raises :class:`ConfigError` with one line naming the problem; called before a run
    directory is made, so that a bad start leaves nothing behind.

    :param config: The run configuration.
    """
    horizon = episode_length(config["env"])
    env = gym.make(ensure_env_registered(config["env"]))
    try:
        obs_space, action_space = env.observation_space, env.action_space
        keys = {"observation", "achieved_goal", "desired_goal"}
        if not isinstance(obs_space, gym.spaces.Dict) or not keys <= set(obs_space.spaces):
            raise ConfigError(
                f"Environment {config['env']!r} is not goal-conditioned: HER needs a Dict observation with "
                f"'observation', 'achieved_goal' and 'desired_goal', got {type(obs_space).__name__}"
            )
        if not isinstance(action_space, gym.spaces.Box):
            raise ConfigError(
                f"Environment {config['env']!r} has a {type(action_space).__name__} action space; "
                "DDPG, TD3, SAC and TQC need a continuous (Box) one"
            )
        if not callable(getattr(env.unwrapped, "compute_reward", None)):
            raise ConfigError(f"Environment {config['env']!r} has no compute_reward(achieved_goal, desired_goal, info)")
    finally:
        env.close()
    for key in ("agent", "cai"):
        device = config[key]["device"]
        if device != "auto":
            try:
                th.device(device)
            except RuntimeError:
                message = f"Configuration value {key}.device={device!r} is not a torch device (auto, cpu, cuda, ...)"
                raise ConfigError(message) from None
    if config["agent"]["buffer_size"] < config["n_envs"] * horizon:
        raise ConfigError(
            f"Configuration value agent.buffer_size={config['agent']['buffer_size']} holds less than one episode of each "
            f"env ({config['n_envs']} x {horizon} steps)"
        )


def _prepare_run_dir(log_dir: str | Path, run_name: str) -> Path:
    run_dir = Path(log_dir) / run_name
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        probe = run_dir / ".write_test"
        probe.write_text("ok")
        probe.unlink()
    except OSError as error:
        raise RunError(f"Cannot write to the log dir {str(run_dir)!r}: {error}") from error
    if (run_dir / CONFIG_FILE).exists():
        raise RunError(
            f"Run directory {str(run_dir)!r} already holds a run; continue it with --resume {run_dir} or pick --run-name"
        )
    return run_dir


def default_run_name(config: Config) -> str:
    """``ENV_PRESET_sSEED`` (env id without a module prefix).

    :param config: The run configuration.
    """
    return f"{env_short_id(config['env'])}_{config['preset']}_s{config['seed']}"


def train(config: Config, log_dir: str | Path = "runs", run_name: str | None = None, verbose: int = 1) -> Path:
    """Train a run from scratch.

    A start that fails before the run's first checkpoint (a bad configuration, an error while building the agent or
    while training) removes what it wrote, so that the same command can be run again.

    :param config: The effective configuration (see :func:`sb3_cai.presets.make_config`).
    :param log_dir: Parent folder of run directories.
    :param run_name: Run directory name (default :func:`default_run_name`).
    :param verbose: Print evaluation results.
    :return: The run directory.
    """
    check_startable(config)
    run_name = run_name or default_run_name(config)
    existed = (Path(log_dir) / run_name).exists()
    run_dir = _prepare_run_dir(log_dir, run_name)
    try:
        save_yaml(config, run_dir / CONFIG_FILE)
        save_yaml(config, run_dir / STARTED_CONFIG_FILE)
        th.set_num_threads(config["torch_threads"])
        env = make_vec_env(config)
        agent = build_agent(config, env, tensorboard_log=str(run_dir / "tb"))
        _learn(config, run_dir, agent, build_cai_callbacks(config), episodes_done=0, verbose=verbose)
    except BaseException:
        if not (run_dir / CHECKPOINT_DIR).exists():
            _remove_failed_start(run_dir, existed)
        raise
    return run_dir


def _remove_failed_start(run_dir: Path, existed: bool) -> None:
    """Remove what a failed start wrote (all of a run directory it made; else only its config and results)."""
    if not existed:
        shutil.rmtree(run_dir, ignore_errors=True)
        return
    for name in (CONFIG_FILE, STARTED_CONFIG_FILE, RESULTS_FILE, "results.json"):
        (run_dir / name).unlink(missing_ok=True)


def resume_config(run_dir: Path, episodes: int | None = None, progress_bar: bool | None = None) -> Config:
    """The configuration a resume continues with: ``config.yaml`` as the user may have edited it, checked with the same
    schema and rules as a fresh start (an unknown key, a value of the wrong type or out of range is a
    :class:`ConfigError` naming it), and against the configuration the run was started with: only the keys of
    :data:`RESUMABLE_KEYS` may differ (the budget, evaluation, checkpoints, display); a change to anything else is
    refused, because the checkpoint's agent, buffer and CAI model were made with the saved values.

    :param run_dir: The run directory.
    :param episodes: New total budget in episodes (``--episodes``; default: the file's).
    :param progress_bar: Show SB3's progress bar (default: the file's).
    """
    path = run_dir / CONFIG_FILE
    try:
        # Keys added to sb3-cai after the run was saved take their defaults; the saved values are kept as they are.
        config = deep_update(DEFAULTS, load_yaml(path), strict=True)
        if episodes is not None:
            config["episodes"] = episodes
        if progress_bar is not None:
            config["progress_bar"] = progress_bar
        validate_config(config)
    except ConfigError as error:
        raise ConfigError(f"{path}: {error}") from None
    started = _started_config(run_dir)
    if started is not None:
        changed = [key for key in _leaf_keys(config) if key.split(".")[0] not in RESUMABLE_KEYS]
        changed = [key for key in changed if _leaf(config, key) != _leaf(started, key)]
        if changed:
            key = changed[0]
            raise ConfigError(
                f"{path}: {key} changed from {_leaf(started, key)!r} to {_leaf(config, key)!r}, but the checkpoint was "
                f"made with the former; a resume may change only {', '.join(RESUMABLE_KEYS)} (start a new run instead)"
            )
    return config


def _started_config(run_dir: Path) -> Config | None:
    """The configuration the run was started with (``None`` for runs saved before sb3-cai kept it)."""
    path = run_dir / STARTED_CONFIG_FILE
    return deep_update(DEFAULTS, load_yaml(path), strict=False) if path.is_file() else None


def _leaf_keys(config: Config, prefix: str = "") -> list[str]:
    keys: list[str] = []
    for key, value in config.items():
        keys += _leaf_keys(value, f"{prefix}{key}.") if isinstance(value, dict) else [f"{prefix}{key}"]
    return keys


def _leaf(config: Config, dotted: str) -> Any:
    for key in dotted.split("."):
        config = config[key]
    return config


def resume(run_dir: str | Path, episodes: int | None = None, progress_bar: bool = True, verbose: int = 1) -> Path:
    """Continue a checkpointed run with nothing lost: agent, normalization statistics, replay buffer with its
    scores, CAI model and optimizer, episode counters, the results file and the random-number state, so that the
    resumed run continues exactly as the uninterrupted one would (see :mod:`sb3_cai.random_state`).

    :param run_dir: The run directory written by :func:`train`.
    :param episodes: New total budget in episodes (default: the saved configuration's).
    :param progress_bar: Show SB3's progress bar.
    :param verbose: Print evaluation results.
    :return: The run directory.
    """
    run_dir = Path(run_dir)
    checkpoint = run_dir / CHECKPOINT_DIR
    if not (run_dir / CONFIG_FILE).is_file():
        raise RunError(f"{str(run_dir)!r} is not a run directory (no {CONFIG_FILE})")
    config = resume_config(run_dir, episodes=episodes, progress_bar=progress_bar)
    opened = open_checkpoint(checkpoint, required_parts(config))  # verified: complete, of one save, what the run needs
    state, episodes_done = opened.state, opened.episode
    stop = config["eval"]["stop_at_success"]
    if STOPPED_KEY in state and stop is not None and stop <= state[STOPPED_KEY]["success_rate"]:
        raise RunError(
            f"Run {str(run_dir)!r} stopped at episode {state[STOPPED_KEY]['episode']} because it reached "
            f"eval.stop_at_success={state[STOPPED_KEY]['success_rate']}; to train on, raise eval.stop_at_success "
            f"above that or set it to null in {str(run_dir / CONFIG_FILE)!r}"
        )
    # Evaluations made after the checkpoint belong to a trajectory that is about to be replayed anew.
    moved = drop_results_after(run_dir / RESULTS_FILE, episodes_done) if config["episodes"] > episodes_done else 0
    if moved and verbose:
        print(f"moved {moved} evaluation row(s) after the checkpoint's episode {episodes_done} to results_dropped.csv")
    th.set_num_threads(config["torch_threads"])
    env = make_vec_env(config)
    if isinstance(env, VecNormalize):
        env = load_vec_normalize(opened.path(VEC_NORMALIZE_FILE), env.venv)
    try:
        # force_reset=False keeps the saved first observation of the next episode; _continue_episode_start decides.
        agent = agent_class(config).load(
            opened.path(MODEL_FILE),
            env=env,
            tensorboard_log=str(run_dir / "tb"),
            device=config["agent"]["device"],
            force_reset=False,
        )
    except Exception as error:  # SB3 raises many types for a damaged zip
        raise RunError(f"Corrupt checkpoint {str(opened.path(MODEL_FILE))!r}: {error}") from error
    random_state = opened.random_state
    _continue_episode_start(agent, env, random_state)
    if opened.has(REPLAY_BUFFER_FILE):
        try:
            agent.load_replay_buffer(opened.path(REPLAY_BUFFER_FILE))
        except Exception as error:
            raise RunError(f"Corrupt replay buffer {str(opened.path(REPLAY_BUFFER_FILE))!r}: {error}") from error
    cai_callbacks = build_cai_callbacks(config)
    training_callback = cai_callbacks[0]
    if training_callback is not None:  # required_parts(config) made sure the checkpoint has its state
        try:
            training_callback.load(opened.path(CAI_MODEL_FILE))  # type: ignore[attr-defined]
        except Exception as error:
            raise RunError(f"Corrupt CAI model checkpoint {str(opened.path(CAI_MODEL_FILE))!r}: {error}") from error
    _learn(config, run_dir, agent, cai_callbacks, episodes_done=episodes_done, verbose=verbose, random_state=random_state)
    return run_dir


def _continue_episode_start(agent: OffPolicyAlgorithm, env: VecEnv, random_state: dict[str, Any] | None) -> None:
    """Put the fresh env where the checkpointed one was: at the start of the episode whose first observation the
    agent saved, by replaying the recorded resets. Where that cannot be done exactly (no records, an env whose reset
    does not depend only on its generator, a checkpoint taken in the middle of a sub-env's episode), the agent's
    observation is dropped and SB3 starts a new episode, with a warning."""
    records = random_state.get("train_env_resets") if random_state is not None else None
    vec_normalize = agent.get_vec_normalize_env()
    saved_obs = agent._last_original_obs if vec_normalize is not None else agent._last_obs
    if records is not None and saved_obs is not None:
        try:
            obs = replay_vec_env_reset(env, records)
        except ValueError as error:  # records that do not fit the env (e.g. a sub-env that was never reset)
            obs, problem = None, str(error)
        else:
            problem = "its reset does not depend on np_random alone, or a sub-env was in the middle of an episode"
        if obs is not None and observations_equal(obs, saved_obs):
            if vec_normalize is not None and isinstance(obs, (np.ndarray, dict)):
                vec_normalize.old_obs = obs
            return
        warnings.warn(
            f"The env's recorded reset could not be replayed exactly ({problem}): the resumed run starts a new episode",
            stacklevel=3,
        )
    agent._last_obs = None  # SB3 then resets the env when learn() starts


def _learn(
    config: Config,
    run_dir: Path,
    agent: BaseAlgorithm,
    cai_callbacks: tuple[BaseCallback | None, BaseCallback | None, BaseCallback | None],
    episodes_done: int,
    verbose: int,
    random_state: dict[str, Any] | None = None,
) -> None:
    training_callback, diagnostics, exploration_callback = cai_callbacks
    horizon = episode_length(config["env"])
    remaining = config["episodes"] - episodes_done
    if remaining <= 0:
        raise RunError(
            f"Run {str(run_dir)!r} already trained {episodes_done} of {config['episodes']} episodes; pass a larger --episodes"
        )
    eval_env = make_vec_env(config, evaluation=True)
    if random_state is not None and random_state.get("eval_env") is not None:
        restore_vec_env_random_states(eval_env, random_state["eval_env"])
    evaluation = EpisodeEvalCallback(
        eval_env,
        eval_every=config["eval"]["every_episodes"],
        n_eval_episodes=config["eval"]["n_episodes"],
        results_path=run_dir / RESULTS_FILE,
        episodes_done=episodes_done,
        stop_at_success=config["eval"]["stop_at_success"],
        stop_consecutive=config["eval"]["stop_consecutive"],
        verbose=verbose,
    )
    interrupt = InterruptCallback()
    checkpoint = RunCheckpointCallback(
        run_dir / CHECKPOINT_DIR,
        every_episodes=config["checkpoint"]["every_episodes"],
        save_buffer=config["checkpoint"]["save_buffer"],
        cai_callback=training_callback,
        episodes_done=episodes_done,
        evaluation=evaluation,
        exploration=exploration_callback,
        should_stop=lambda: interrupt.stopping,
    )
    # The diagnostics right after the training callback: they read the round it has just run. The interrupt before
    # the checkpoint: at a rollout start it decides, then the checkpoint writes the run's last checkpoint.
    callbacks = [cb for cb in (training_callback, diagnostics, exploration_callback) if cb is not None]
    callbacks += [evaluation, interrupt, checkpoint]
    if random_state is not None:  # last: loading the agent reseeded the global generators from the run's seed
        restore_global_random_state(random_state["global"])
        set_generator_state(agent.action_space.np_random, random_state["action_space"])
        exploration_rng = own_generator(exploration_callback)
        if random_state.get("exploration") is not None and exploration_rng is not None:
            set_generator_state(exploration_rng, random_state["exploration"])
    interrupt.install()
    try:
        agent.learn(
            total_timesteps=remaining * horizon,
            callback=CallbackList(callbacks),
            progress_bar=config["progress_bar"],
            reset_num_timesteps=episodes_done == 0,
            tb_log_name="run",
        )
        # SB3 writes recorded values at its next dump; the last CAI round and checkpoint would otherwise be lost.
        agent.logger.dump(agent.num_timesteps)
    finally:
        interrupt.uninstall()
        eval_env.close()
        agent.get_env().close()  # type: ignore[union-attr]
    if interrupt.stopping and interrupt.signum is not None:  # a signal during the last episode changes nothing
        raise RunInterrupted(interrupt.signum, run_dir, checkpoint.episodes_done)
