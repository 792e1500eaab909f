"""rl-baselines3-zoo hyperparameters of the ``her`` preset (``-conf sb3_cai.zoo.her``)."""

from sb3_cai.zoo import zoo_hyperparams

hyperparams = zoo_hyperparams("her")
