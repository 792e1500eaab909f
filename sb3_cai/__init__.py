"""sb3-cai: Causal Action Influence (CAI) for Stable-Baselines3."""

import importlib
from typing import Any

from sb3_cai.version import __version__

# Public name -> module that defines it (resolved on first use while the package grows).
_PUBLIC_NAMES = {
    "CAIModel": "sb3_cai.influence.model",
    "CAIScorer": "sb3_cai.influence.scorer",
    "CAIModelTrainer": "sb3_cai.influence.trainer",
    "CAIHerReplayBuffer": "sb3_cai.buffers",
    "CAIBonusWrapper": "sb3_cai.wrappers",
    "CAIModelTrainingCallback": "sb3_cai.callbacks",
    "ActiveExplorationCallback": "sb3_cai.callbacks",
    "CAIDiagnosticsCallback": "sb3_cai.callbacks",
    "RegularizedDDPG": "sb3_cai.ddpg",
    "HookedTD3": "sb3_cai.ddpg",
    "PrioritizedHerReplayBuffer": "sb3_cai.per",
    "PrioritizedReplayMixin": "sb3_cai.per",
    "PrioritizedDDPG": "sb3_cai.per",
    "PrioritizedTD3": "sb3_cai.per",
    "PrioritizedSAC": "sb3_cai.per",
    "EnergyHerReplayBuffer": "sb3_cai.ebp",
}

__all__ = ["__version__", *sorted(_PUBLIC_NAMES)]


def __getattr__(name: str) -> Any:
    if name in _PUBLIC_NAMES:
        return getattr(importlib.import_module(_PUBLIC_NAMES[name]), name)
    raise AttributeError(f"module 'sb3_cai' has no attribute {name!r}")
