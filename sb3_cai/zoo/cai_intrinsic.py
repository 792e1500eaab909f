"""rl-baselines3-zoo hyperparameters of the ``cai-intrinsic`` preset (``-conf sb3_cai.zoo.cai_intrinsic``)."""

from sb3_cai.zoo import zoo_hyperparams

hyperparams = zoo_hyperparams("cai-intrinsic")
