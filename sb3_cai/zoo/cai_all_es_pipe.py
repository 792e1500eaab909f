"""rl-baselines3-zoo hyperparameters of the ``cai-all-es-pipe`` preset (``-conf sb3_cai.zoo.cai_all_es_pipe``)."""

from sb3_cai.zoo import zoo_hyperparams

hyperparams = zoo_hyperparams("cai-all-es-pipe")
