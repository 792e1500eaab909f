"""Small helpers shared by the scorer and the trainer."""

from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

import torch as th
from torch import nn


@contextmanager
def module_mode(module: nn.Module, training: bool, submodules: list[nn.Module] | None = None) -> Iterator[None]:
    """
    Put ``module`` (all submodules) in training or eval mode, and afterwards restore each submodule's own previous
    mode, even on error. Scoring must use BatchNorm's running statistics, but the caller's mode must survive it.

    :param module: The module.
    :param training: ``True`` for training mode, ``False`` for eval mode.
    :param submodules: ``list(module.modules())`` when the caller keeps it (walking the tree is a real cost per call
        for a tiny batch); ``None``: walked here
    """
    modes = [(m, m.training) for m in (module.modules() if submodules is None else submodules)]
    if all(was_training == training for _, was_training in modes):
        yield  # already so: module.train() walks every submodule, a real cost for a tiny batch (an active action)
        return
    module.train(training)
    try:
        yield
    finally:
        for m, was_training in modes:
            m.training = was_training


@contextmanager
def single_torch_thread_pool(n_workers: int) -> Iterator[ThreadPoolExecutor]:
    """
    A thread pool whose workers run torch with one intra-op thread each (work split by the caller, not by torch).

    A worker's ``torch.set_num_threads(1)`` also changes the number that torch reports process-wide, so the caller's
    setting is put back when the pool is left, also on error.

    :param n_workers: Worker threads.
    """
    process_threads = th.get_num_threads()
    try:
        with ThreadPoolExecutor(n_workers, initializer=th.set_num_threads, initargs=(1,)) as pool:
            yield pool
    finally:
        th.set_num_threads(process_threads)
