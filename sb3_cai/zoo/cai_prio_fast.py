"""rl-baselines3-zoo hyperparameters of the ``cai-prio-fast`` preset (``-conf sb3_cai.zoo.cai_prio_fast``)."""

from sb3_cai.zoo import zoo_hyperparams

hyperparams = zoo_hyperparams("cai-prio-fast")
