"""The run configuration: one typed schema of every setting and its default, with typed, validated overrides.

A run is described by plain data (a nested dictionary, saved next to the run as ``config.yaml``). Its shape and
defaults are the frozen dataclasses below, one per section — :class:`RunSettings` with :class:`AgentSettings`,
:class:`HerSettings`, :class:`CAISettings`, :class:`EvalSettings` and :class:`CheckpointSettings` — and this is the
only place a default is written down: the CAI components (buffer, bonus wrapper, callbacks, model, trainer,
schedule) take their signature defaults from these classes, and the presets (:mod:`sb3_cai.presets`) are pure
override data on top of :data:`DEFAULTS`. Users override any leaf with ``section.key=value`` on the command line or
with a YAML file of the same shape; every override is checked against the defaults: an unknown key or a value of the
wrong type is an error that names the key, never a silently ignored setting.

This module imports neither torch nor SB3 (``sb3-cai presets`` and ``sb3-cai config`` stay fast).
"""

from __future__ import annotations

import copy
import functools
import math
import signal
from collections.abc import Callable, Iterable, Mapping
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import yaml

Config = dict[str, Any]

#: Arithmetic of the CAI model's training forward pass: ``"float32"`` (the paper), ``"bfloat16"`` (autocast), or
#: ``"auto"`` (bfloat16 where the device computes it natively; see :func:`sb3_cai.influence.trainer.resolve_precision`).
PRECISIONS = ("float32", "bfloat16", "auto")

#: Hidden activations of the CAI forward model, by name (:data:`sb3_cai.influence.model.ACTIVATIONS` maps them).
ACTIVATIONS = ("elu", "gelu", "leaky_relu", "relu", "silu", "tanh")

#: Episode prioritizations of :class:`~sb3_cai.buffers.CAIHerReplayBuffer` (``uniform``: upstream's sampling).
PRIORITIZATIONS = ("rank", "proportional", "uniform")

#: Replay prioritizations of the agent's HER buffer other than CAI's (``none``: SB3's uniform sampling or the CAI
#: buffer's): ``per``, prioritized experience replay (:class:`~sb3_cai.per.PrioritizedHerReplayBuffer`), ``ebp``,
#: energy-based episode prioritization (:class:`~sb3_cai.ebp.EnergyHerReplayBuffer`).
REPLAY_PRIORITIZATIONS = ("none", "per", "ebp")

#: The paper's model-training schedule (spec §3): ``(first_episode, n_minibatches, recent_fraction)`` per phase;
#: training stops at :attr:`CAISettings.schedule_end`.
PAPER_SCHEDULE: tuple[tuple[int, int, float], ...] = (
    (0, 40_000, 0.0),
    (200, 10_000, 0.0),
    (1_200, 10_000, 0.25),
    (5_200, 5_000, 0.25),
)


# ------------------------------------------------------------------------------------------------ rules


@dataclass(frozen=True)
class Rule:
    """A range or choice rule of one setting; :func:`check_setting` applies it.

    :param ok: whether a value is allowed (``None`` is always allowed where the default is ``None``-able)
    :param expected: what is allowed, for messages (``"> 0"``, ``"one of ..."``)
    """

    ok: Callable[[Any], bool]
    expected: str


def setting(default: Any, rule: Rule) -> Any:
    """A dataclass field with its default and its :class:`Rule` (kept in the field's metadata).

    :param default: the default (immutable: tuples for lists)
    :param rule: what values are allowed
    """
    return field(default=default, metadata={"rule": rule})


def _at_least(low: int) -> Rule:
    return Rule(lambda v: v >= low, f">= {low}")


_positive = Rule(lambda v: v > 0, "> 0")
_success_rate = Rule(
    lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and 0 < v <= 1, "null or a success rate in (0, 1]"
)
_probability = Rule(lambda v: 0 <= v <= 1, "in [0, 1]")
_unit_open_low = Rule(lambda v: 0 < v <= 1, "in (0, 1]")


_positive_number = Rule(
    lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0,
    "null or a finite number > 0",
)


def _one_of(*choices: str, ignore_case: bool = False) -> Rule:
    def ok(value: Any) -> bool:
        return isinstance(value, str) and (value.lower() if ignore_case else value) in choices

    return Rule(ok, f"one of {', '.join(choices)}")


@dataclass(frozen=True)
class AgentSettings:
    """``agent``: the SB3 off-policy algorithm, with the paper's DDPG + HER base settings (Table S3).

    :param learning_rate: actor and critic learning rate
    :param gamma: discount factor
    :param tau: polyak coefficient of the target networks
    :param batch_size: minibatch size of the agent's updates
    :param gradient_steps: updates per collected episode (per episode of every sub-env)
    :param buffer_size: replay buffer capacity in transitions
    :param warmup_episodes: episodes of uniform random actions before learning starts
    :param action_noise_sigma: Gaussian action noise (DDPG, TD3)
    :param random_eps: probability of a uniform random action per step (the paper's random ε)
    :param net_arch: hidden layers of actor and critic
    :param norm_obs: ``VecNormalize`` on observations
    :param clip_obs: clip of normalized observations
    :param action_l2_penalty: the paper's actor action L2 penalty (Table S3: 1.0); SB3's DDPG has none, so 0 here
        and on in the Fetch env settings; any value > 0 trains :class:`~sb3_cai.ddpg.RegularizedDDPG`
    :param q_target_clip: ``null``, ``"sparse"`` (= ``[-1/(1-γ), 0]``, the paper's) or ``[low, high]``
    :param device: torch device of the agent (``"auto"``: SB3's choice)
    """

    learning_rate: float = setting(1e-3, _positive)
    gamma: float = setting(0.98, _unit_open_low)
    tau: float = setting(0.05, _unit_open_low)
    batch_size: int = setting(256, _at_least(1))
    gradient_steps: int = setting(20, _at_least(1))
    buffer_size: int = setting(500_000, _at_least(1))
    warmup_episodes: int = setting(200, _at_least(1))
    action_noise_sigma: float = setting(0.2, _at_least(0))
    random_eps: float = setting(0.3, _probability)
    net_arch: tuple[int, ...] = (256, 256, 256)
    norm_obs: bool = True
    clip_obs: float = setting(5.0, _positive)
    action_l2_penalty: float = setting(0.0, _at_least(0))
    q_target_clip: Any = None
    device: str = "auto"


@dataclass(frozen=True)
class HerSettings:
    """``her``: SB3's hindsight relabeling.

    :param enabled: relabel goals (off: the buffer keeps the real goals only)
    :param n_sampled_goal: virtual transitions per real one
    :param goal_selection_strategy: ``future``, ``final`` or ``episode``
    """

    enabled: bool = True
    n_sampled_goal: int = setting(4, _at_least(0))
    goal_selection_strategy: str = setting("future", _one_of("future", "final", "episode"))


@dataclass(frozen=True)
class CAISettings:
    """``cai``: the CAI components. Each key is a parameter of the component named in brackets, whose signature takes
    its default from here.

    :param prioritization: ``uniform`` (no CAI buffer), ``rank`` or ``proportional`` [CAIHerReplayBuffer]
    :param alpha: priority exponent [CAIHerReplayBuffer]
    :param bonus: add the exploration bonus [CAIBonusWrapper]
    :param bonus_scale: λ of the bonus ``λ·clip(CAI, 0, max_score)`` [CAIBonusWrapper]
    :param max_score: clip of the score in the bonus [CAIBonusWrapper]
    :param reward_max: upper clip of task reward + bonus [CAIBonusWrapper]
    :param extrinsic_scale: factor on the task reward [CAIBonusWrapper]
    :param active: active action selection [ActiveExplorationCallback]
    :param active_eps: probability of an active action per step [ActiveExplorationCallback ``eps``]
    :param n_candidates: candidate actions per active decision [ActiveExplorationCallback]
    :param active_compile: fuse each active decision's model query and KL estimate with ``torch.compile`` (the same
        values up to rounding; compiles for seconds at the first decision; needs a C++ compiler on the CPU)
        [CAIScorer ``compile_actions``]
    :param n_actions: K, action samples in the CAI estimate [CAIScorer]
    :param target_scale: factor on Δ achieved goal, the model's target [CAIModel]
    :param hidden_sizes: hidden layers of the forward model [CAIModel]
    :param activation: hidden activation [CAIModel]
    :param input_norm: BatchNorm on the model's inputs [CAIModel]
    :param spectral_norm_hidden: spectral norm on hidden layers [CAIModel]
    :param min_var: lower bound of the predicted variance [CAIModel]
    :param max_var: upper bound of the predicted variance [CAIModel]
    :param model_lr: Adam learning rate [CAIModelTrainer ``lr``]
    :param model_batch_size: minibatch size [CAITrainingSchedule ``batch_size``]
    :param model_precision: one of :data:`PRECISIONS` [CAIModelTrainer ``precision``]
    :param model_fused_adam: Adam's fused implementation [CAIModelTrainer ``fused``]
    :param train_every: episodes between rounds [CAITrainingSchedule]
    :param first_round: finished episodes at the first round [CAITrainingSchedule]
    :param schedule: ``[first_episode, n_minibatches, recent_fraction]`` rows [CAITrainingSchedule ``phases``]
    :param schedule_end: first episode index without training (``null``: never stop) [CAITrainingSchedule ``end``]
    :param recent_episodes: size of the "recent" pool of the schedule [CAITrainingSchedule]
    :param early_stopping: stop a round when the held-out NLL stops improving [RoundSettings]
    :param validation_every: minibatches between validation checks [RoundSettings]
    :param validate_first: check the held-out NLL before a round's first minibatch too [RoundSettings]
    :param restore_best: end a round with its best check's weights [RoundSettings]
    :param validation_size: transitions in the validation slice [RoundSettings]
    :param patience: checks without improvement before stopping [RoundSettings]
    :param min_delta: improvement of the validation NLL that counts [RoundSettings]
    :param rescore_newest_only: rescore only the newest this many episodes between full rescores (``null``: always
        everything, the paper) [CAIModelTrainingCallback]
    :param device: torch device of the CAI model, its trainer and scorer, independent of the agent's (``auto``: CUDA
        where available, else the CPU) [CAIModelTrainingCallback]
    :param pipeline: run model rounds in a worker process while the agent goes on (``false``: the paper's
        synchronous rounds) [CAIModelTrainingCallback]
    :param round_lag: with ``pipeline``, finished episodes from a round's start to its taking effect, below
        ``train_every`` [CAIModelTrainingCallback]
    :param worker_threads: with ``pipeline``, torch threads of the round worker (1: one core)
        [CAIModelTrainingCallback]
    """

    prioritization: str = setting("uniform", _one_of(*PRIORITIZATIONS))
    alpha: float = setting(1.0, _positive)
    bonus: bool = False
    bonus_scale: float = setting(0.2, _at_least(0))
    max_score: float = setting(2.0, _positive)
    reward_max: float = 0.0
    extrinsic_scale: float = 1.0
    active: bool = False
    active_eps: float = setting(0.3, _probability)
    n_candidates: int = setting(32, _at_least(2))
    active_compile: bool = False
    n_actions: int = setting(32, _at_least(2))
    target_scale: float = setting(1.0, _positive)
    hidden_sizes: tuple[int, ...] = (256, 256, 256, 256)
    activation: str = setting("tanh", _one_of(*ACTIVATIONS, ignore_case=True))
    input_norm: bool = True
    spectral_norm_hidden: bool = False
    min_var: float = 1e-8
    max_var: float = 200.0
    model_lr: float = setting(8e-4, _positive)
    model_batch_size: int = setting(500, _at_least(2))  # the model's input BatchNorm needs batch statistics
    model_precision: str = setting("float32", _one_of(*PRECISIONS))
    model_fused_adam: bool = False
    train_every: int = setting(100, _at_least(1))
    first_round: int = setting(200, _at_least(1))
    schedule: tuple[tuple[int, int, float], ...] = PAPER_SCHEDULE
    schedule_end: int | None = setting(10_200, _at_least(0))
    recent_episodes: int = setting(100, _at_least(1))
    early_stopping: bool = False
    validation_every: int = setting(1_000, _at_least(1))
    validate_first: bool = False
    restore_best: bool = False
    validation_size: int = setting(5_000, _at_least(1))
    patience: int = setting(2, _at_least(1))
    min_delta: float = setting(0.01, _at_least(0))
    rescore_newest_only: int | None = None
    device: str = "auto"
    pipeline: bool = False
    round_lag: int = setting(90, _at_least(0))
    worker_threads: int = setting(1, _at_least(1))


@dataclass(frozen=True)
class ReplaySettings:
    """``replay``: the paper's replay baselines, prioritized experience replay (PER, Schaul et al. 2016) and
    energy-based prioritization (EBP, Zhao & Tresp 2018) of the HER buffer (supplementary Tables S3 and S5). Each key
    is a parameter of the component named in brackets, whose signature takes its default from here.

    :param prioritization: ``none``, ``per`` or ``ebp`` (one of :data:`REPLAY_PRIORITIZATIONS`); ``per`` and ``ebp``
        replace the CAI components (``cai.prioritization: uniform``, no bonus, no active exploration)
    :param per_alpha: priority exponent α of ``p = (|δ| + ε)^α`` [PrioritizedHerReplayBuffer ``alpha``]
    :param per_beta: importance-sampling exponent β at the start [PrioritizedHerReplayBuffer ``beta``]
    :param per_beta_episodes: finished episodes over which β grows linearly to 1 [PrioritizedHerReplayBuffer
        ``beta_episodes``]
    :param per_eps: ε of ``p = (|δ| + ε)^α``, keeps every priority above 0 [PrioritizedHerReplayBuffer ``eps``]
    :param ebp_clip: clip of each transition's energy (difference) [EnergyHerReplayBuffer ``clip_energy``]
    :param ebp_delta_t: Δt of the env's steps in the kinetic energy (``null``: the env's ``dt``, 0.04 s on Fetch)
        [EnergyHerReplayBuffer ``delta_t``]
    :param ebp_g: gravity of the potential energy [EnergyHerReplayBuffer ``g``]
    :param ebp_mass: the object's mass [EnergyHerReplayBuffer ``mass``]
    """

    prioritization: str = setting("none", _one_of(*REPLAY_PRIORITIZATIONS))
    per_alpha: float = setting(0.6, _positive)
    per_beta: float = setting(0.4, _probability)
    per_beta_episodes: int = setting(20_000, _at_least(1))
    per_eps: float = setting(1e-6, _positive)
    ebp_clip: float = setting(0.5, _positive)
    ebp_delta_t: float | None = setting(None, _positive_number)
    ebp_g: float = setting(9.81, _at_least(0))
    ebp_mass: float = setting(1.0, _positive)


@dataclass(frozen=True)
class EvalSettings:
    """``eval``: deterministic test episodes during training.

    :param every_episodes: training episodes between evaluations
    :param n_episodes: test episodes per evaluation (0: none)
    :param stop_at_success: stop once ``stop_consecutive`` evaluations in a row reached this success rate
        (``null``: train the whole budget)
    :param stop_consecutive: evaluations in a row for ``stop_at_success``
    """

    every_episodes: int = setting(200, _at_least(1))
    n_episodes: int = setting(100, _at_least(0))
    stop_at_success: float | None = setting(None, _success_rate)
    stop_consecutive: int = setting(1, _at_least(1))


@dataclass(frozen=True)
class CheckpointSettings:
    """``checkpoint``: what is saved to resume.

    :param every_episodes: training episodes between checkpoints (and one at the end)
    :param save_buffer: save the replay buffer too (needed to resume without losing data)
    """

    every_episodes: int = setting(1_000, _at_least(1))
    save_buffer: bool = True


@dataclass(frozen=True)
class RunSettings:
    """The whole configuration of a run.

    :param preset: the preset the run was made from (``sb3-cai train``'s default preset)
    :param env: gymnasium id (``sb3-cai train``'s default env)
    :param seed: random seed
    :param episodes: training budget in episodes (the env settings of :mod:`sb3_cai.presets` may change it)
    :param algo: ``ddpg``, ``td3``, ``sac`` or ``tqc``
    :param n_envs: parallel training envs
    :param torch_threads: torch's intra-op threads
    :param progress_bar: SB3's progress bar
    """

    preset: str = "cai-prio"
    env: str = "OneDSlide-v0"
    seed: int = setting(0, Rule(lambda v: 0 <= v < 2**32, "in [0, 2**32)"))  # numpy's seeds
    episodes: int = setting(20_000, _at_least(1))
    algo: str = setting("ddpg", _one_of("ddpg", "td3", "sac", "tqc"))
    n_envs: int = setting(1, _at_least(1))
    torch_threads: int = setting(1, _at_least(1))
    progress_bar: bool = True
    agent: AgentSettings = field(default_factory=AgentSettings)
    her: HerSettings = field(default_factory=HerSettings)
    cai: CAISettings = field(default_factory=CAISettings)
    replay: ReplaySettings = field(default_factory=ReplaySettings)
    eval: EvalSettings = field(default_factory=EvalSettings)
    checkpoint: CheckpointSettings = field(default_factory=CheckpointSettings)


def _as_plain_data(value: Any) -> Any:
    """Tuples (immutable dataclass defaults) as lists, recursively: the form YAML files and overrides use."""
    if isinstance(value, dict):
        return {key: _as_plain_data(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_as_plain_data(item) for item in value]
    return value


#: Every default of a run as plain data (the schema of :func:`deep_update`'s strict mode).
DEFAULTS: Config = _as_plain_data(asdict(RunSettings()))

#: Keys whose default is a value but that also accept ``null`` (``None``): ``cai.schedule_end: null`` never stops
#: training the model. Every other key with a non-``None`` default refuses ``null``.
NULLABLE_KEYS = frozenset({"cai.schedule_end"})

#: Keys that take values of several types (``agent.q_target_clip``: ``null``, ``"sparse"`` or ``[low, high]``). An env's
#: settings may give them a value of one type; an override of another type is still accepted and checked by
#: :func:`validate_config`.
ANY_TYPE_KEYS = frozenset({"agent.q_target_clip"})


class ConfigError(ValueError):
    """A bad configuration key or value (the message names it)."""


class RunError(RuntimeError):
    """A run that cannot start or resume: an unwritable log dir, an existing run, a missing or corrupt checkpoint."""


class RunInterrupted(Exception):  # not an error: the run stopped on request, with a checkpoint
    """A run stopped by SIGINT or SIGTERM after writing a checkpoint.

    :param signum: the signal
    :param run_dir: the run directory (resume it with ``sb3-cai train --resume run_dir``)
    :param episodes_done: episodes trained when it stopped (those of the checkpoint)
    """

    def __init__(self, signum: int, run_dir: Path, episodes_done: int) -> None:
        self.signum, self.run_dir, self.episodes_done = signum, run_dir, episodes_done
        name = signal.Signals(signum).name
        super().__init__(f"{name}: stopped after episode {episodes_done} with a checkpoint")

    @property
    def exit_code(self) -> int:
        """The shell's convention for a process ended by a signal: 128 + its number (130 for SIGINT, 143 for SIGTERM)."""
        return 128 + self.signum


def deep_update(base: Config, updates: Mapping[str, Any], *, strict: bool = True, _prefix: str = "") -> Config:
    """Return a copy of ``base`` with ``updates`` applied leaf by leaf.

    :param base: The configuration to update (not modified).
    :param updates: A nested mapping of the same shape as ``base``.
    :param strict: Refuse keys that ``base`` does not have and values whose type does not match the default.
    :return: The updated copy.
    """
    result = copy.deepcopy(base)
    for key, value in updates.items():
        path = f"{_prefix}{key}"
        if key not in result:
            if strict:
                raise ConfigError(f"Unknown configuration key {path!r}; valid keys here: {sorted(result)}")
            result[key] = copy.deepcopy(value)
            continue
        default = result[key]
        if isinstance(default, dict):
            if not isinstance(value, Mapping):
                raise ConfigError(f"Configuration key {path!r} is a section; got {value!r}")
            result[key] = deep_update(default, value, strict=strict, _prefix=f"{path}.")
        else:
            result[key] = coerce_value(path, default, value) if strict else copy.deepcopy(value)
    return result


def _coerce_float(path: str, value: Any) -> float:
    """A finite float from a number or from a numeric string (YAML 1.1, i.e. PyYAML, reads ``3e-4`` as a string)."""
    if isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            raise ConfigError(f"Configuration key {path!r} expects a number; got {value!r}") from None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"Configuration key {path!r} expects a number; got {value!r}")
    if not math.isfinite(value):
        raise ConfigError(f"Configuration key {path!r} expects a finite number; got {value!r}")
    return float(value)


def coerce_value(path: str, default: Any, value: Any) -> Any:
    """Check ``value`` against the type of ``default`` (ints are accepted for floats; ``None`` defaults and the keys in
    :data:`ANY_TYPE_KEYS` accept anything; ``null`` is refused unless the default is ``None`` or the key is in
    :data:`NULLABLE_KEYS`).

    :param path: Dotted key, for error messages.
    :param default: The default value whose type is expected.
    :param value: The candidate value.
    :return: The value, converted where the conversion is lossless (int -> float, list -> tuple shape kept as list).
    """
    if default is None or path in ANY_TYPE_KEYS:
        return value
    if value is None:
        if path in NULLABLE_KEYS:
            return None
        raise ConfigError(f"Configuration key {path!r} expects a value like {default!r}; got null")
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"Configuration key {path!r} expects true/false; got {value!r}")
        return value
    if isinstance(default, float):
        return _coerce_float(path, value)
    if isinstance(default, int):
        if isinstance(value, bool) or not (isinstance(value, int) or (isinstance(value, float) and value.is_integer())):
            raise ConfigError(f"Configuration key {path!r} expects an integer; got {value!r}")
        return int(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(f"Configuration key {path!r} expects a string; got {value!r}")
        return value
    if isinstance(default, (list, tuple)):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"Configuration key {path!r} expects a list; got {value!r}")
        return list(value)
    return value


def parse_overrides(items: Iterable[str]) -> Config:
    """Parse ``section.key=value`` strings (values in YAML syntax) into a nested mapping.

    :param items: Strings such as ``"agent.learning_rate=3e-4"`` or ``"cai.hidden_sizes=[128, 128]"``.
    :return: The nested mapping of overrides.
    """
    overrides: Config = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"Override {item!r} is not of the form section.key=value")
        dotted, raw = item.split("=", 1)
        keys = dotted.strip().split(".")
        if not all(keys):
            raise ConfigError(f"Override {item!r} has an empty key")
        try:
            value = yaml.safe_load(raw)
        except yaml.YAMLError as error:
            raise ConfigError(f"Override {item!r}: cannot parse the value: {error}") from error
        node = overrides
        for key in keys[:-1]:
            node = node.setdefault(key, {})
            if not isinstance(node, dict):
                raise ConfigError(f"Override {item!r} conflicts with another override of {key!r}")
        node[keys[-1]] = value
    return overrides


def load_yaml(path: str | Path) -> Config:
    """Read a YAML configuration file (a mapping at the top).

    :param path: The file.
    :return: Its content.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"Configuration file {str(path)!r} does not exist")
    try:
        content = yaml.safe_load(path.read_text())
    except yaml.YAMLError as error:
        raise ConfigError(f"Configuration file {str(path)!r} is not valid YAML: {error}") from error
    if content is None:
        return {}
    if not isinstance(content, dict):
        raise ConfigError(f"Configuration file {str(path)!r} must hold a mapping at the top level")
    return content


def save_yaml(config: Config, path: str | Path) -> None:
    """Write a configuration as YAML.

    :param config: The configuration.
    :param path: The file to write.
    """
    Path(path).write_text(yaml.safe_dump(config, sort_keys=False))


_SECTIONS: dict[str, type] = {
    "agent": AgentSettings,
    "her": HerSettings,
    "cai": CAISettings,
    "replay": ReplaySettings,
    "eval": EvalSettings,
    "checkpoint": CheckpointSettings,
}


@functools.cache  # the schema is fixed: read each class's rules once (components check their arguments often)
def _rules(settings: type) -> dict[str, Rule]:
    return {f.name: f.metadata["rule"] for f in fields(settings) if "rule" in f.metadata}


def check_setting(settings: type, name: str, value: Any) -> None:
    """Apply a setting's :class:`Rule` to a component argument (the components call this, so that a rule is written
    once, here); raise ``ValueError`` naming the argument.

    :param settings: the schema class that holds the setting (e.g. :class:`CAISettings`)
    :param name: the setting's name
    :param value: the argument
    """
    rule = _rules(settings)[name]
    if value is not None and not rule.ok(value):
        raise ValueError(f"{name} must be {rule.expected}, got {value!r}")


def validate_config(config: Config) -> None:
    """Check the values of a full configuration that types alone do not constrain: every :class:`Rule` of the schema
    and the rules that involve several keys; raise :class:`ConfigError` naming the key.

    :param config: A full configuration.
    """
    checks = [(key, rule, config[key]) for key, rule in _rules(RunSettings).items()]
    for section, settings in _SECTIONS.items():
        checks += [(f"{section}.{key}", rule, config[section][key]) for key, rule in _rules(settings).items()]
    for key, rule, value in checks:
        if value is not None and not rule.ok(value):
            raise ConfigError(f"Configuration value {key}={value!r} is out of range (must be {rule.expected})")
    agent, cai = config["agent"], config["cai"]
    try:
        check_variance_range(cai["min_var"], cai["max_var"])
    except ValueError as error:
        key = "min_var" if not 0 < cai["min_var"] < 1 else "max_var"
        raise ConfigError(f"Configuration value cai.{key}={cai[key]!r} is out of range ({error})") from None
    from sb3_cai.components import q_target_clip_bounds, requests_ddpg_regularisers

    q_target_clip_bounds(config)  # raises on a malformed value
    if requests_ddpg_regularisers(config) and config["algo"] != "ddpg":
        raise ConfigError(
            f"agent.action_l2_penalty and agent.q_target_clip are the paper's DDPG settings; algo={config['algo']!r} "
            "does not support them (use algo=ddpg or leave them at 0 / null)"
        )
    for key in ("agent.net_arch", "cai.hidden_sizes"):
        section, leaf = key.split(".")
        try:
            check_layer_sizes(leaf, config[section][leaf])
        except ValueError:
            raise ConfigError(
                f"Configuration value {key}={config[section][leaf]!r} must be a list of positive integers"
            ) from None
    _validate_schedule(cai)
    try:
        check_stop_at_success(config["eval"]["stop_at_success"], config["eval"]["n_episodes"])
    except ValueError as error:
        raise ConfigError(str(error)) from None
    if cai["active"]:
        try:  # each value's own range is a schema rule checked above: what can fail here is their sum
            check_exploration_probabilities(cai["active_eps"], agent["random_eps"])
        except ValueError:
            total = cai["active_eps"] + agent["random_eps"]
            raise ConfigError(
                f"cai.active_eps={cai['active_eps']} + agent.random_eps={agent['random_eps']} = {total} exceeds 1 "
                "(both are per-step probabilities)"
            ) from None
    _validate_replay(config)
    newest = cai["rescore_newest_only"]
    if newest is not None and (isinstance(newest, bool) or not isinstance(newest, int) or newest < 1):
        raise ConfigError(f"Configuration value cai.rescore_newest_only={newest!r} must be null or a positive integer")
    try:
        if cai["pipeline"]:
            check_round_lag(cai["round_lag"], cai["train_every"])
    except ValueError as error:
        raise ConfigError(f"Configuration value cai.round_lag={cai['round_lag']!r}: {error}") from None
    if cai["bonus"] is False and cai["extrinsic_scale"] != 1.0:
        raise ConfigError("cai.extrinsic_scale only applies with cai.bonus=true")


def _validate_replay(config: Config) -> None:
    """``replay.prioritization`` replaces the CAI components, and PER needs an algorithm that hands back TD errors."""
    mode = config["replay"]["prioritization"]
    if mode == "none":
        return
    from sb3_cai.components import uses_cai_model

    if uses_cai_model(config):
        raise ConfigError(
            f"replay.prioritization={mode!r} replaces the CAI components: use it with cai.prioritization=uniform, "
            "cai.bonus=false and cai.active=false"
        )
    if mode == "per" and config["algo"] not in ("ddpg", "td3", "sac"):
        raise ConfigError(f"replay.prioritization='per' needs algo=ddpg, td3 or sac (got algo={config['algo']!r})")


def _validate_schedule(cai: Config) -> None:
    """``cai.schedule`` and its companions, checked by :class:`~sb3_cai.schedule.CAITrainingSchedule` itself."""
    schedule = cai["schedule"]
    if not schedule or any(not isinstance(phase, (list, tuple)) or len(phase) != 3 for phase in schedule):
        raise ConfigError("Configuration value cai.schedule must be a list of [first_episode, n_minibatches, recent_fraction]")
    from sb3_cai.schedule import CAITrainingSchedule  # pure Python

    try:
        CAITrainingSchedule.from_phases(schedule, first_round=cai["first_round"], end=cai["schedule_end"])
    except (TypeError, ValueError) as error:
        raise ConfigError(f"Configuration value cai.schedule={schedule!r}: {error}") from error


def check_layer_sizes(name: str, sizes: Any) -> None:
    """Hidden layer sizes: a non-empty sequence of positive integers (the rule of :class:`~sb3_cai.influence.model.CAIModel`
    and of ``cai.hidden_sizes`` / ``agent.net_arch``); raise ``ValueError``.

    :param name: the argument's name, for the message
    :param sizes: the sizes
    """
    ok = isinstance(sizes, (list, tuple)) and len(sizes) > 0
    ok = ok and all(isinstance(h, int) and not isinstance(h, bool) and h > 0 for h in sizes)
    if not ok:
        raise ValueError(f"{name} must be a non-empty sequence of positive integers, got {sizes!r}")


def check_variance_range(min_var: float, max_var: float) -> None:
    """The forward model's variance bounds: ``0 < min_var < 1 < max_var``, so that its initial variance 1 is reachable
    (the rule of :class:`~sb3_cai.influence.model.CAIModel` and of ``cai.min_var`` / ``cai.max_var``); raise ``ValueError``.

    :param min_var: lower bound of the predicted variance
    :param max_var: upper bound of the predicted variance
    """
    if not 0.0 < min_var < 1.0 < max_var:
        raise ValueError(
            f"need 0 < min_var < 1 < max_var so that the initial variance 1 is reachable, got {min_var}, {max_var}"
        )


def check_stop_at_success(stop_at_success: float | None, n_eval_episodes: int) -> None:
    """``stop_at_success`` needs evaluations (the rule of :class:`~sb3_cai.evaluation.EpisodeEvalCallback` and of
    ``eval.stop_at_success``); raise ``ValueError``.

    :param stop_at_success: the success rate that stops training, or ``None``
    :param n_eval_episodes: test episodes per evaluation
    """
    if stop_at_success is not None and n_eval_episodes < 1:
        raise ValueError("eval.stop_at_success needs evaluations (eval.n_episodes > 0)")


def check_round_lag(round_lag: int, train_every: int) -> None:
    """A pipelined round takes effect before the next one starts: ``round_lag < train_every`` (the rule of
    :class:`~sb3_cai.callbacks.CAIModelTrainingCallback` and of ``cai.round_lag`` / ``cai.train_every``); raise
    ``ValueError``.

    :param round_lag: finished episodes from a round's start to its taking effect
    :param train_every: episodes between rounds
    """
    if round_lag >= train_every:
        raise ValueError(
            f"round_lag={round_lag} must be smaller than train_every={train_every} (one round in flight at a time)"
        )


def check_exploration_probabilities(eps: float, random_eps: float) -> None:
    """Active and random actions are per-step probabilities of one draw: each in [0, 1] and together at most 1 (the
    rule of :class:`~sb3_cai.callbacks.ActiveExplorationCallback` and of ``cai.active_eps`` + ``agent.random_eps``);
    raise ``ValueError``.

    :param eps: probability of an active action
    :param random_eps: probability of a uniform random action
    """
    check_setting(CAISettings, "active_eps", eps)
    check_setting(AgentSettings, "random_eps", random_eps)
    if eps + random_eps > 1 + 1e-12:
        raise ValueError(f"eps={eps} + random_eps={random_eps} exceeds 1 (both are per-step probabilities)")
