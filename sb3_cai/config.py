"""Run configuration: a nested dictionary of hyperparameters with typed, validated overrides.

The configuration of a run is plain data (so that it can be saved next to the run as YAML and compared between runs).
Defaults come from :mod:`sb3_cai.presets`; users override any leaf with ``section.key=value`` on the command line or
with a YAML file of the same shape. Every override is checked against the defaults: an unknown key or a value of the
wrong type is an error that names the key, never a silently ignored setting.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import yaml

Config = dict[str, Any]

#: Keys whose default is a value but that also accept ``null`` (``None``): ``cai.schedule_end: null`` never stops
#: training the model. Every other key with a non-``None`` default refuses ``null``.
NULLABLE_KEYS = frozenset({"cai.schedule_end"})

#: Keys that take values of several types (``agent.q_target_clip``: ``null``, ``"sparse"`` or ``[low, high]``). An env's
#: settings may give them a value of one type; an override of another type is still accepted and checked by
#: :func:`sb3_cai.presets.validate_config`.
ANY_TYPE_KEYS = frozenset({"agent.q_target_clip"})


class ConfigError(ValueError):
    """A bad configuration key or value (the message names it)."""


class RunError(RuntimeError):
    """A run that cannot start or resume: an unwritable log dir, an existing run, a missing or corrupt checkpoint."""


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
