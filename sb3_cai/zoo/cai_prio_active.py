"""rl-baselines3-zoo hyperparameters of the ``cai-prio-active`` preset (``-conf sb3_cai.zoo.cai_prio_active``)."""

from sb3_cai.zoo import zoo_hyperparams

hyperparams = zoo_hyperparams("cai-prio-active")
