"""Pieces shared by several test modules (importable because pytest puts this folder on ``sys.path``)."""

import hashlib
import importlib
import json
import subprocess
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

#: The repository's ``benchmarks/`` folder (scripts, not a package).
BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
# The scripts import their shared helpers with ``from common import ...``, which works when a script runs as
# ``python benchmarks/<script>.py`` because Python puts the script's folder on ``sys.path``; the same here.
if str(BENCHMARKS) not in sys.path:
    sys.path.insert(0, str(BENCHMARKS))


def has_cxx_compiler() -> bool:
    """Whether ``torch.compile``'s CPU backend (inductor) finds a C++ compiler here (``cai.active_compile`` needs one)."""
    from torch._inductor import cpp_builder

    try:
        cpp_builder.get_cpp_compiler()
    except Exception:  # inductor's InvalidCxxCompiler, or anything else that means "none usable"
        return False
    return True


#: Marks a test that compiles with inductor on the CPU.
needs_cxx = pytest.mark.skipif(not has_cxx_compiler(), reason="torch.compile's inductor needs a C++ compiler")


def load_benchmark(name: str) -> ModuleType:
    """Import ``benchmarks/<name>.py`` as module ``name`` (``common`` for the scripts' shared helpers).

    :param name: The file name without ``.py``.
    """
    return importlib.import_module(name)


def run_benchmark_smoke(script: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    """Run ``benchmarks/<script> --smoke`` in a subprocess (from the repository root) and fail on a non-zero exit."""
    result = subprocess.run(
        [sys.executable, str(BENCHMARKS / script), "--smoke"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=BENCHMARKS.parent,
        env=env,
        check=False,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    return result


#: ``--set`` overrides that make a 1D-Slide run take seconds: CAI rounds at episodes 10, 15, 20, ... of 30 minibatches
#: each; evaluation and checkpoints every 10 episodes.
TINY_RUN_OVERRIDES = [
    "agent.warmup_episodes=5",
    "agent.gradient_steps=2",
    "agent.batch_size=64",
    "agent.net_arch=[32, 32]",
    "cai.hidden_sizes=[32, 32]",
    "cai.schedule=[[0, 30, 0.0]]",
    "cai.first_round=10",
    "cai.train_every=5",
    "cai.n_actions=8",
    "cai.n_candidates=8",
    "cai.model_batch_size=128",
    "eval.every_episodes=10",
    "eval.n_episodes=2",
    "checkpoint.every_episodes=10",
]


class FloatBits(gym.ObservationWrapper):
    """BitFlippingEnv with float Box observations, which VecNormalize requires (it defines no compute_reward)."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.observation_space = spaces.Dict(
            {key: spaces.Box(0.0, 1.0, shape=space.shape, dtype=np.float32) for key, space in env.observation_space.items()}
        )

    def observation(self, observation: dict) -> dict:
        return {key: np.asarray(value, dtype=np.float32) for key, value in observation.items()}


def bit_env() -> FloatBits:
    """A 4-bit continuous BitFlippingEnv with float observations (episodes of 4 steps)."""
    from stable_baselines3.common.envs import BitFlippingEnv

    return FloatBits(BitFlippingEnv(n_bits=4, continuous=True, max_steps=4))


def make_bit_flipping_agent(cls: type, buffer_cls: type | None = None, seed: int = 0, **kwargs: Any) -> Any:
    """A small HER agent of ``cls`` (DDPG, TD3, SAC or a subclass) on :func:`bit_env`: 40 warm-up steps, 4 updates of
    32 per episode, 16 × 16 networks (SAC keeps its default ones).

    :param cls: the algorithm
    :param buffer_cls: the replay buffer class (``None``: SB3's ``HerReplayBuffer``)
    :param seed: the agent's seed
    :param kwargs: further keyword arguments of ``cls``
    """
    from stable_baselines3 import SAC, HerReplayBuffer

    extra = {} if issubclass(cls, SAC) else {"policy_kwargs": {"net_arch": [16, 16]}}
    return cls(
        "MultiInputPolicy",
        bit_env(),
        replay_buffer_class=HerReplayBuffer if buffer_cls is None else buffer_cls,
        replay_buffer_kwargs={"n_sampled_goal": 4, "goal_selection_strategy": "future"},
        learning_starts=40,
        batch_size=32,
        gradient_steps=4,
        train_freq=(1, "episode"),
        gamma=0.9,
        seed=seed,
        device="cpu",
        **extra,
        **kwargs,
    )


def rewrite_part(checkpoint: Path, name: str, content: bytes | None) -> None:
    """Replace a part of a checkpoint and its entry in ``manifest.json`` (size, SHA-256), as if the checkpoint had been
    written so: the set is consistent and only what the part holds is wrong; ``None`` removes the part and its entry.

    :param checkpoint: The checkpoint folder.
    :param name: The part's file name.
    :param content: The new content.
    """
    manifest_path = checkpoint / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    if content is None:
        (checkpoint / name).unlink()
        del manifest["parts"][name]
    else:
        (checkpoint / name).write_bytes(content)
        manifest["parts"][name] = {"bytes": len(content), "sha256": hashlib.sha256(content).hexdigest()}
    manifest_path.write_text(json.dumps(manifest))
