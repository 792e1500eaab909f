"""cai_envs: goal environments with exact ground-truth influence labels for sb3-cai.

Importing this package registers ``OneDSlide-v0``, ``FetchRotTable-v0`` and ``FetchRotTableDense-v0`` with gymnasium
(string entry points, so that subprocess workers resolve them too). ``gym.make("cai_envs:FetchRotTable-v0")`` imports
the package first, so no explicit import is needed. The heavy modules (MuJoCo) load only when an env is made or a
public name is first used.
"""

from typing import Any

import gymnasium

__all__ = ["FetchRotTableEnv", "InfluenceLabelWrapper", "OneDSlideEnv", "register_envs"]

#: Environment id -> (entry point, max_episode_steps, kwargs)
ENV_SPECS: dict[str, tuple[str, int, dict[str, Any]]] = {
    "OneDSlide-v0": ("cai_envs.one_d_slide:OneDSlideEnv", 30, {}),
    "FetchRotTable-v0": ("cai_envs.fetch_rot_table:FetchRotTableEnv", 50, {"reward_type": "sparse"}),
    "FetchRotTableDense-v0": ("cai_envs.fetch_rot_table:FetchRotTableEnv", 50, {"reward_type": "dense"}),
}

_LAZY_NAMES = {
    "OneDSlideEnv": "cai_envs.one_d_slide",
    "FetchRotTableEnv": "cai_envs.fetch_rot_table",
    "InfluenceLabelWrapper": "cai_envs.influence_labels",
}


def register_envs() -> None:
    """Register every cai_envs environment with gymnasium; calling it again is a no-op."""
    for env_id, (entry_point, max_episode_steps, kwargs) in ENV_SPECS.items():
        if env_id in gymnasium.registry:
            continue
        gymnasium.register(id=env_id, entry_point=entry_point, max_episode_steps=max_episode_steps, kwargs=kwargs)


def __getattr__(name: str) -> Any:
    if name in _LAZY_NAMES:
        import importlib

        return getattr(importlib.import_module(_LAZY_NAMES[name]), name)
    raise AttributeError(f"module 'cai_envs' has no attribute {name!r}")


register_envs()
