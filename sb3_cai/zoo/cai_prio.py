"""rl-baselines3-zoo hyperparameters of the ``cai-prio`` preset (``-conf sb3_cai.zoo.cai_prio``)."""

from sb3_cai.zoo import zoo_hyperparams

hyperparams = zoo_hyperparams("cai-prio")
