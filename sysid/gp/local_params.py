"""Pyro modules that keep their parameters to themselves, without changing Pyro for anyone else.

Pyro keeps a :class:`~pyro.nn.PyroModule`'s parameters in its global param store, by name,
unless the global setting ``module_local_params`` is on; two models of the same class (one
per dataset, seed or output) would then share values through the store. Pyro reads that
setting when a module is constructed (its context) and while it runs (``__call__``), and
nowhere else: a parameter read outside a call is its constrained value either way.
:class:`LocalParamModule` turns the setting on for exactly those moments and puts the
caller's value back when the last of them ends. Jobs run in thread pools, so the switch is
counted across threads under a lock: while any Deft module is being built or called the
setting is on; otherwise it is whatever the caller set.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import pyro
from pyro.nn import PyroModule

_lock = threading.Lock()
_active = 0
_callers_value = False


@contextmanager
def local_params() -> Iterator[None]:
    """``module_local_params`` on inside the block, the caller's value after the last block."""
    global _active, _callers_value
    with _lock:
        if _active == 0:
            _callers_value = pyro.settings.get("module_local_params")
            pyro.settings.set(module_local_params=True)
        _active += 1
    try:
        yield
    finally:
        with _lock:
            _active -= 1
            if _active == 0:
                pyro.settings.set(module_local_params=_callers_value)


class LocalParamModule(PyroModule):
    """A :class:`~pyro.nn.PyroModule` whose parameters live in the module (the base of every
    Pyro module in Deft)."""

    def __init__(self, name: str = "") -> None:
        with local_params():
            super().__init__(name)

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        with local_params():
            return super().__call__(*args, **kwargs)
