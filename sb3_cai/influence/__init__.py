"""The influence core: KL-to-mixture estimates, the Gaussian forward model, the scorer and the trainer.

The paper's math is written once in :mod:`sb3_cai.influence.model` (the forward model) and
:mod:`sb3_cai.influence.kl` (the KL bounds); :mod:`sb3_cai.influence.fast` holds the equivalent, faster forms that
the scorer runs. This package knows tensors and models, never SB3 algorithms; the replay-buffer helpers in
:mod:`sb3_cai.influence.buffer_data` are duck-typed on the arrays of an SB3 ``HerReplayBuffer``.
"""

from sb3_cai.influence.buffer_data import gather_transitions, newest_episode_transition_indices, valid_transition_indices
from sb3_cai.influence.kl import KL_APPROXIMATIONS, cai_from_gaussians, gaussian_entropy, kl_to_mixture
from sb3_cai.influence.model import CAIModel, gaussian_nll
from sb3_cai.influence.scorer import CAIScorer
from sb3_cai.influence.trainer import PRECISIONS, CAIModelTrainer, has_native_bfloat16, resolve_precision, supports_fused_adam

__all__ = [
    "KL_APPROXIMATIONS",
    "PRECISIONS",
    "CAIModel",
    "CAIModelTrainer",
    "CAIScorer",
    "cai_from_gaussians",
    "gather_transitions",
    "gaussian_entropy",
    "gaussian_nll",
    "has_native_bfloat16",
    "kl_to_mixture",
    "newest_episode_transition_indices",
    "resolve_precision",
    "supports_fused_adam",
    "valid_transition_indices",
]
