"""Random-number state that a checkpoint saves so that a resumed run draws the same numbers as an uninterrupted one.

A training run draws from several streams: NumPy's global RNG (HER goal sampling, prioritized replay, action noise),
torch's (stochastic policies), Python's ``random``, the action space's generator (warm-up actions), each env's
``np_random`` (initial states and goals) and the own generators of the CAI components. SB3 reseeds the global ones
from the run's seed when it loads an agent, so without this module a resumed run would replay the random numbers
of its first episodes.

Everything here is plain JSON (the bit-generator states are dicts of Python ints, the legacy NumPy and torch states
are converted to lists), so that a checkpoint's ``random_state.json`` can be read without unpickling anything.
"""

from __future__ import annotations

import copy
import random
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs

#: Key of the ``reset`` record: the seed passed to the last reset (``None`` when unseeded).
SEED_KEY = "seed"
#: Key of the ``reset`` record: the env's bit-generator state just before the last reset.
STATE_KEY = "bit_generator_state"


def own_generator(owner: object) -> np.random.Generator | None:
    """The NumPy generator an object keeps as its ``rng`` attribute (sb3-cai's scorer, trainer and exploration
    callback do), or ``None`` when it has none (``owner`` may be ``None``).

    :param owner: The object.
    """
    rng = getattr(owner, "rng", None)
    return rng if isinstance(rng, np.random.Generator) else None


def generator_state(rng: np.random.Generator) -> dict[str, Any]:
    """A copy of a NumPy generator's bit-generator state (a JSON-compatible dict).

    :param rng: The generator.
    """
    return copy.deepcopy(dict(rng.bit_generator.state))


def set_generator_state(rng: np.random.Generator, state: dict[str, Any]) -> None:
    """Put a state taken with :func:`generator_state` back into a generator of the same kind.

    :param rng: The generator to change.
    :param state: The saved state.
    :raises ValueError: When the state belongs to another bit generator (e.g. MT19937 into PCG64).
    """
    expected = type(rng.bit_generator).__name__
    if not isinstance(state, dict) or state.get("bit_generator") != expected:
        found = state.get("bit_generator") if isinstance(state, dict) else type(state).__name__
        raise ValueError(f"Saved random state is for bit generator {found!r}, this generator uses {expected!r}")
    rng.bit_generator.state = copy.deepcopy(state)


def capture_global_random_state() -> dict[str, Any]:
    """The state of NumPy's legacy global RNG, Python's ``random`` and torch's CPU (and CUDA, if present) generators."""
    legacy = np.random.get_state(legacy=True)
    assert isinstance(legacy, tuple)  # legacy=True: (name, keys, pos, has_gauss, cached_gaussian)
    name, keys, pos, has_gauss, cached_gaussian = legacy
    python_version, python_internal, python_gauss = random.getstate()
    state: dict[str, Any] = {
        "numpy": [name, keys.tolist(), int(pos), int(has_gauss), float(cached_gaussian)],
        "python": [python_version, list(python_internal), python_gauss],
        "torch": th.get_rng_state().tolist(),
    }
    if th.cuda.is_available():
        state["torch_cuda"] = [s.tolist() for s in th.cuda.get_rng_state_all()]
    return state


def restore_global_random_state(state: dict[str, Any]) -> None:
    """Restore what :func:`capture_global_random_state` took.

    CUDA states are restored only when the same number of devices is present (a run moved to another machine keeps
    its freshly seeded CUDA generators).

    :param state: The saved state.
    """
    name, keys, pos, has_gauss, cached_gaussian = state["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached_gaussian))
    python_version, python_internal, python_gauss = state["python"]
    random.setstate((python_version, tuple(python_internal), python_gauss))
    th.set_rng_state(th.tensor(state["torch"], dtype=th.uint8))
    cuda = state.get("torch_cuda")
    if cuda is not None and th.cuda.is_available() and len(cuda) == th.cuda.device_count():
        th.cuda.set_rng_state_all([th.tensor(s, dtype=th.uint8) for s in cuda])


class ResetRecorder(gym.Wrapper):
    """Remember how the last ``reset`` was drawn, so that a resumed run can draw the same initial state again.

    Before each ``reset`` the wrapper stores the seed passed to it and a copy of the env's ``np_random`` state. A
    checkpoint saves that record; :meth:`prepare_replay` puts it back so that the next ``reset()`` (called without a
    seed, as a VecEnv does) returns the same observation as the recorded one, provided the env's reset depends only on
    ``np_random`` (true of the gymnasium and gymnasium-robotics envs and of sb3-cai's own).

    :param env: The env to wrap.
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        #: ``{SEED_KEY, STATE_KEY}`` of the last reset, ``None`` before the first.
        self.last_reset: dict[str, Any] | None = None
        self._replay_seed: int | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        if seed is None and self._replay_seed is not None:
            seed = self._replay_seed
        self._replay_seed = None
        self.last_reset = {SEED_KEY: seed, STATE_KEY: generator_state(self.np_random)}
        return self.env.reset(seed=seed, options=options)

    def random_state(self) -> dict[str, Any]:
        """The env's current ``np_random`` state (see :func:`generator_state`)."""
        return generator_state(self.np_random)

    def set_random_state(self, state: dict[str, Any]) -> None:
        """Set the env's ``np_random`` state (taken with :meth:`random_state`).

        :param state: The saved state.
        """
        set_generator_state(self.np_random, state)

    def prepare_replay(self, record: dict[str, Any]) -> None:
        """Make the next ``reset()`` draw what the recorded one drew: the same seed, or the same generator state.

        :param record: A :attr:`last_reset` record.
        """
        if record.get(SEED_KEY) is not None:
            self._replay_seed = int(record[SEED_KEY])
        else:
            self.set_random_state(record[STATE_KEY])


def _innermost(venv: VecEnv) -> VecEnv:
    """The VecEnv under all VecEnv wrappers (VecNormalize etc.): resets through it change no statistics."""
    while isinstance(venv, VecEnvWrapper):
        venv = venv.venv
    return venv


def _recorded(venv: VecEnv, attr: str) -> list[Any] | None:
    """``attr`` of every sub-env's :class:`ResetRecorder`, or ``None`` when the sub-envs are not wrapped in one."""
    try:
        return list(_innermost(venv).get_attr(attr))
    except AttributeError:
        return None


def vec_env_reset_records(venv: VecEnv) -> list[dict[str, Any] | None] | None:
    """The :attr:`ResetRecorder.last_reset` record of every sub-env (``None`` without recorders).

    :param venv: The VecEnv (VecEnv wrappers such as VecNormalize are looked through).
    """
    return _recorded(venv, "last_reset")


def replay_vec_env_reset(venv: VecEnv, records: list[dict[str, Any]]) -> VecEnvObs:
    """Bring a freshly built VecEnv to the state its recorded last resets left it in, and return their observations.

    The sub-envs are reset once to use up the seeds the VecEnv was built with, then reset again with the recorded
    seeds or generator states. Both resets bypass VecEnv wrappers, so VecNormalize's statistics stay as loaded.

    :param venv: The VecEnv, built as the recorded one was (same envs, same order), not yet stepped.
    :param records: :func:`vec_env_reset_records` of the recorded VecEnv.
    :return: The raw (unnormalized) observations of the replayed resets.
    :raises ValueError: When the records do not fit the VecEnv.
    """
    inner = _innermost(venv)
    if len(records) != inner.num_envs or any(record is None for record in records):
        raise ValueError(f"Need one reset record per sub-env ({inner.num_envs}), got {records!r:.200}")
    inner.reset()
    for index, record in enumerate(records):
        inner.env_method("prepare_replay", record, indices=[index])
    return inner.reset()


def vec_env_random_states(venv: VecEnv) -> list[dict[str, Any]] | None:
    """Every sub-env's current ``np_random`` state; ``None`` before the first reset or without recorders.

    :param venv: The VecEnv (VecEnv wrappers are looked through).
    """
    records = _recorded(venv, "last_reset")
    if records is None or any(record is None for record in records):
        return None  # a fresh env applies its seed at the first reset, as the recorded one would have
    return list(_innermost(venv).env_method("random_state"))


def restore_vec_env_random_states(venv: VecEnv, states: list[dict[str, Any]]) -> None:
    """Put saved :func:`vec_env_random_states` back into a freshly built VecEnv (which is reset once first, to use
    up its construction seeds; the next reset then draws from the restored states).

    :param venv: The VecEnv, built as the saved one was.
    :param states: The saved states.
    :raises ValueError: When the number of states does not match the sub-envs.
    """
    inner = _innermost(venv)
    if len(states) != inner.num_envs:
        raise ValueError(f"Need one random state per sub-env ({inner.num_envs}), got {len(states)}")
    inner.reset()
    for index, state in enumerate(states):
        inner.env_method("set_random_state", state, indices=[index])


def observations_equal(first: VecEnvObs | None, second: VecEnvObs | None) -> bool:
    """Exact equality of two VecEnv observations (arrays, or dicts of arrays with the same keys).

    :param first: An observation.
    :param second: Another.
    """
    if isinstance(first, dict) and isinstance(second, dict):
        return first.keys() == second.keys() and all(np.array_equal(first[key], second[key]) for key in first)
    if isinstance(first, np.ndarray) and isinstance(second, np.ndarray):
        return np.array_equal(first, second)
    return False
