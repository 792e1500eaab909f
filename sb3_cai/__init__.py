"""sb3-cai: Causal Action Influence (CAI) for Stable-Baselines3."""

from sb3_cai.version import __version__

__all__ = ["__version__"]
