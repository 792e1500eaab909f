"""rl-baselines3-zoo hyperparameters of the ``her-ebp`` preset (``-conf sb3_cai.zoo.her_ebp``)."""

from sb3_cai.zoo import zoo_hyperparams

hyperparams = zoo_hyperparams("her-ebp")
