"""rl-baselines3-zoo hyperparameters of the ``cai-active`` preset (``-conf sb3_cai.zoo.cai_active``)."""

from sb3_cai.zoo import zoo_hyperparams

hyperparams = zoo_hyperparams("cai-active")
