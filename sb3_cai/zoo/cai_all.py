"""rl-baselines3-zoo hyperparameters of the ``cai-all`` preset (``-conf sb3_cai.zoo.cai_all``)."""

from sb3_cai.zoo import zoo_hyperparams

hyperparams = zoo_hyperparams("cai-all")
