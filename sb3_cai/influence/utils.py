"""Small helpers shared by the scorer and the trainer."""

from collections.abc import Iterator
from contextlib import contextmanager

from torch import nn


@contextmanager
def module_mode(module: nn.Module, training: bool) -> Iterator[None]:
    """
    Put ``module`` (all submodules) in training or eval mode, and afterwards restore each submodule's own previous
    mode, even on error. Scoring must use BatchNorm's running statistics, but the caller's mode must survive it.

    :param module: The module.
    :param training: ``True`` for training mode, ``False`` for eval mode.
    """
    modes = [(m, m.training) for m in module.modules()]
    module.train(training)
    try:
        yield
    finally:
        for m, was_training in modes:
            m.training = was_training
