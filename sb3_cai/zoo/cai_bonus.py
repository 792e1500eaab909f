"""rl-baselines3-zoo hyperparameters of the ``cai-bonus`` preset (``-conf sb3_cai.zoo.cai_bonus``)."""

from sb3_cai.zoo import zoo_hyperparams

hyperparams = zoo_hyperparams("cai-bonus")
