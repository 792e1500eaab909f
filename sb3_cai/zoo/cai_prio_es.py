"""rl-baselines3-zoo hyperparameters of the ``cai-prio-es`` preset (``-conf sb3_cai.zoo.cai_prio_es``)."""

from sb3_cai.zoo import zoo_hyperparams

hyperparams = zoo_hyperparams("cai-prio-es")
