"""Reproducible work: seeded draws that leave the caller's generators as they were, and one
torch thread."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch


@contextmanager
def generators_restored() -> Iterator[None]:
    """Put back the states of torch's, numpy's and ``random``'s global generators when the
    block ends: code inside may seed them (a library that takes only a seed does), and code
    after it draws what it would have drawn without it."""
    import pyro.util

    saved = pyro.util.get_rng_state()
    try:
        yield
    finally:
        pyro.util.set_rng_state(saved)


@contextmanager
def seeded(seed: int) -> Iterator[None]:
    """Seed torch, numpy and ``random`` (as ``pyro.set_rng_seed``) for the block, then put
    back the states they had (:func:`generators_restored`): a fit draws the same numbers
    whatever ran before it."""
    import pyro.util

    with generators_restored():
        pyro.util.set_rng_seed(seed)
        yield


@contextmanager
def one_torch_thread() -> Iterator[None]:
    """Run a job on one torch thread, then restore the count: the sums of a multi-threaded
    kernel change with the thread count, and L-BFGS amplifies the last bits, so one thread
    keeps a job's numbers the same on every runner."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)
