"""rl-baselines3-zoo hyperparameters of the ``cai-prio-bonus`` preset (``-conf sb3_cai.zoo.cai_prio_bonus``)."""

from sb3_cai.zoo import zoo_hyperparams

hyperparams = zoo_hyperparams("cai-prio-bonus")
