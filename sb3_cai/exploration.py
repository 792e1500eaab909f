"""Choosing the executed action of an SB3 off-policy algorithm from a callback, without leaking into ``save()``.

SB3 has no hook for a callback to choose the action: ``collect_rollouts`` calls ``self._sample_action(...)`` and
stores the ``buffer_action`` it returns. :class:`SampleActionHook` installs, on one model instance only,

- an instance attribute ``_sample_action`` that calls the class's method and then lets a callback replace the actions
  of some envs (the replay buffer thus stores the action actually executed), and
- an instance attribute ``_excluded_save_params`` that returns the class's list plus these two names, because
  ``BaseAlgorithm.save()`` pickles ``self.__dict__`` minus the excluded names: without it, the closure (and through it
  the callback, the scorer and its torch model) would be pickled into every zip, and ``load()`` would restore a stale
  closure. With it, a zip saved during training (e.g. by ``CheckpointCallback``) is identical in content to a plain
  model's and loads with plain ``DDPG.load``.

:meth:`SampleActionHook.uninstall` restores the instance exactly (the class's methods show through again).
"""

from collections.abc import Callable

import numpy as np
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

__all__ = ["ActionOverride", "SampleActionHook"]

#: ``override(scaled_action, n_envs) -> None or new scaled actions``. Receives the scaled actions SB3 chose
#: (``(n_envs, action_dim)`` in [-1, 1], after noise) and returns the scaled actions to execute and store.
ActionOverride = Callable[[np.ndarray, int], np.ndarray | None]

_PATCHED_NAMES = ("_sample_action", "_excluded_save_params")
_MISSING = object()


class SampleActionHook:
    """
    Installs an action override on one off-policy model instance (see the module docstring).

    :param model: the algorithm whose collected actions are overridden (only this instance is touched)
    :param override: called after SB3's own choice, outside the warm-up phase; it may return replacement
        scaled actions, which become both the executed (unscaled) action and the stored buffer action
    """

    def __init__(self, model: OffPolicyAlgorithm, override: ActionOverride) -> None:
        self.model = model
        self.override = override
        self._previous: dict[str, object] = {}
        self.installed = False

    def install(self) -> None:
        """Put the instance-level ``_sample_action`` and ``_excluded_save_params`` in place (idempotent)."""
        if self.installed:
            return
        model = self.model
        self._previous = {name: model.__dict__.get(name, _MISSING) for name in _PATCHED_NAMES}
        # Whatever the instance resolves to now (the class method, or another hook's wrapper) is chained.
        inner_sample_action = model._sample_action
        inner_excluded = model._excluded_save_params
        override = self.override

        def _sample_action(
            learning_starts: int, action_noise: ActionNoise | None = None, n_envs: int = 1
        ) -> tuple[np.ndarray, np.ndarray]:
            action, buffer_action = inner_sample_action(learning_starts, action_noise, n_envs)
            # Warm-up actions (uniform, from SB3) are left alone, as are discrete actions (no CAI for them).
            if model.num_timesteps < learning_starts and not (model.use_sde and model.use_sde_at_warmup):
                return action, buffer_action
            new_scaled = override(buffer_action, n_envs)
            if new_scaled is None:
                return action, buffer_action
            new_scaled = np.asarray(new_scaled, dtype=buffer_action.dtype).reshape(buffer_action.shape)
            return model.policy.unscale_action(new_scaled), new_scaled

        def _excluded_save_params() -> list[str]:
            return [*inner_excluded(), *_PATCHED_NAMES]

        model.__dict__["_sample_action"] = _sample_action
        model.__dict__["_excluded_save_params"] = _excluded_save_params
        self.installed = True

    def uninstall(self) -> None:
        """Restore the instance attributes to what they were before :meth:`install` (idempotent)."""
        if not self.installed:
            return
        for name, value in self._previous.items():
            if value is _MISSING:
                self.model.__dict__.pop(name, None)
            else:
                self.model.__dict__[name] = value
        self._previous = {}
        self.installed = False


def patched_attribute_names() -> tuple[str, ...]:
    """:return: the instance attribute names :class:`SampleActionHook` adds (for tests and debugging)."""
    return _PATCHED_NAMES
