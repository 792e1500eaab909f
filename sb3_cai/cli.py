"""The ``sb3-cai`` command line (also ``python -m sb3_cai``).

``sb3-cai train`` trains one preset on one env and seed (see :mod:`sb3_cai.presets`); ``sb3-cai presets`` lists the
presets; ``sb3-cai config`` prints the effective configuration of a preset without training.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import Any

import yaml

from sb3_cai.config import DEFAULTS, Config, ConfigError, RunError, RunInterrupted, deep_update, load_yaml, parse_overrides
from sb3_cai.presets import DEFAULT_RUN, PRESETS, make_config


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``sb3-cai``."""
    parser = argparse.ArgumentParser(prog="sb3-cai", description="Causal Action Influence (CAI) for Stable-Baselines3")
    commands = parser.add_subparsers(dest="command", required=True)

    train = commands.add_parser("train", help="train one preset on one env and seed")
    add_run_arguments(train)
    train.add_argument("--log-dir", default="runs", help="parent folder of run directories (default: runs)")
    train.add_argument("--run-name", default=None, help="run directory name (default: ENV_PRESET_sSEED)")
    train.add_argument("--resume", default=None, metavar="RUN_DIR", help="continue a checkpointed run")
    train.add_argument("--no-progress-bar", action="store_true", help="no progress bar (e.g. in batch jobs)")
    train.add_argument("-v", "--verbose", action="count", default=1, help="print evaluation results")

    config = commands.add_parser("config", help="print the effective configuration (YAML) and exit")
    add_run_arguments(config)

    commands.add_parser("presets", help="list the presets")
    return parser


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments shared by ``train`` and ``config``.

    :param parser: The sub-command parser.
    """
    parser.add_argument("--preset", default=None, help=f"one of {', '.join(PRESETS)} (default {DEFAULTS['preset']})")
    parser.add_argument("--env", default=None, help=f"gymnasium id (default {DEFAULTS['env']})")
    parser.add_argument("--seed", type=int, default=None, help=f"random seed (default {DEFAULTS['seed']})")
    parser.add_argument("--episodes", type=int, default=None, help="training episodes (default: the env's budget)")
    parser.add_argument("--algo", default=None, help="ddpg (default), td3, sac or tqc")
    parser.add_argument("--n-envs", type=int, default=None, help=f"parallel training envs (default {DEFAULTS['n_envs']})")
    parser.add_argument("--config", action="append", default=[], metavar="YAML", help="YAML file(s) of overrides")
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override one value, e.g. agent.learning_rate=3e-4"
    )


def config_from_args(args: argparse.Namespace) -> Config:
    """The effective configuration: preset, env settings, YAML files, ``--set`` overrides, then explicit flags.

    :param args: Parsed arguments of ``train`` or ``config``.
    """
    overrides: Config = {}
    for path in args.config:
        overrides = deep_update(overrides, load_yaml(path), strict=False)
    overrides = deep_update(overrides, parse_overrides(args.set), strict=False)
    flags: dict[str, Any] = {"seed": args.seed, "episodes": args.episodes, "algo": args.algo, "n_envs": args.n_envs}
    overrides.update({key: value for key, value in flags.items() if value is not None})
    no_arguments = args.preset is None and args.env is None and args.episodes is None and "episodes" not in overrides
    preset = args.preset or overrides.pop("preset", None)
    env_id = args.env or overrides.pop("env", None)
    if no_arguments:
        # The no-argument default is a short demonstration run, not the paper's 20,000-episode budget.
        overrides = deep_update(DEFAULT_RUN, overrides, strict=False)
    return make_config(preset, env_id, overrides)


def _run_flags(args: argparse.Namespace) -> dict[str, Any]:
    """The run-defining arguments of ``train`` other than ``--episodes`` (which a resume may extend)."""
    names = ("preset", "env", "seed", "algo", "n_envs", "config", "set", "run_name")
    return {f"--{name.replace('_', '-')}": getattr(args, name) not in (None, []) for name in names}


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``sb3-cai`` console script.

    :param argv: Arguments (default: ``sys.argv[1:]``).
    :return: The exit code.
    """
    args = build_parser().parse_args(argv)
    try:
        if args.command == "presets":
            for name, changes in PRESETS.items():
                print(f"{name:16s} {yaml.safe_dump(changes, default_flow_style=True, width=float('inf')).strip()}")
            return 0
        from sb3_cai import training

        if args.command == "config":
            config = config_from_args(args)
            training.ensure_env_registered(config["env"])
            print(yaml.safe_dump(config, sort_keys=False), end="")
            return 0
        if args.resume is not None:
            ignored = [flag for flag, value in _run_flags(args).items() if value]
            if ignored:
                raise ConfigError(
                    f"--resume continues the saved configuration; {', '.join(ignored)} cannot change it (only --episodes)"
                )
            extra = {"episodes": args.episodes} if args.episodes is not None else {}
            run_dir = training.resume(args.resume, progress_bar=not args.no_progress_bar, verbose=args.verbose, **extra)
        else:
            config = config_from_args(args)
            if args.no_progress_bar:
                config["progress_bar"] = False
            run_dir = training.train(config, log_dir=args.log_dir, run_name=args.run_name, verbose=args.verbose)
        print(f"run finished: {run_dir}")
        return 0
    except RunInterrupted as stop:
        print(f"sb3-cai: {stop}; resume with: sb3-cai train --resume {stop.run_dir}", file=sys.stderr)
        return stop.exit_code
    except KeyboardInterrupt:
        print("sb3-cai: aborted (a second Ctrl-C): nothing written since the last checkpoint", file=sys.stderr)
        return 130
    except (ConfigError, RunError) as error:
        # One line: the first names the problem (the errors of damaged files from torch or pickle run on for a page).
        lines = str(error).strip().splitlines() or [type(error).__name__]
        print(f"sb3-cai: error: {lines[0]}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
