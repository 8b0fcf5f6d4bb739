"""Deft's Pyro modules keep their parameters to themselves, and leave Pyro's global setting
as the caller had it."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from pathlib import Path

import pyro
import pytest
import torch
from pyro.nn import PyroModule, PyroParam
from torch.distributions import constraints

from sysid.gp import LocalParamModule

REPO = Path(__file__).resolve().parents[3]


class Scaled(LocalParamModule):
    scale: torch.Tensor

    def __init__(self, scale: float) -> None:
        super().__init__()
        self.scale = PyroParam(  # type: ignore[assignment]
            torch.tensor(scale, dtype=torch.float64), constraints.positive
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        assert pyro.settings.get("module_local_params")
        return (self.scale * x).detach()


class GlobalScaled(PyroModule):
    scale: torch.Tensor

    def __init__(self, scale: float) -> None:
        super().__init__()
        self.scale = PyroParam(  # type: ignore[assignment]
            torch.tensor(scale, dtype=torch.float64), constraints.positive
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (self.scale * x).detach()


def test_two_modules_of_one_class_keep_their_own_values() -> None:
    one, two = Scaled(2.0), Scaled(3.0)
    x = torch.tensor(1.0, dtype=torch.float64)
    assert [float(one(x)), float(two(x)), float(one(x))] == pytest.approx([2.0, 3.0, 2.0])
    assert pyro.settings.get("module_local_params") is False
    # the hazard the scoping guards against: under Pyro's default the second module reads the
    # first one's value through the global store, by name
    first, second = GlobalScaled(2.0), GlobalScaled(3.0)
    assert [float(first(x)), float(second(x))] == pytest.approx([2.0, 2.0])


def test_the_setting_is_on_in_every_concurrent_call_and_off_after_the_last() -> None:
    modules = [Scaled(float(i + 1)) for i in range(8)]
    failures: list[BaseException] = []

    def call(module: Scaled, expected: float) -> None:
        try:
            for _ in range(200):
                assert float(module(torch.tensor(1.0))) == pytest.approx(expected)
        except BaseException as error:  # reported by the main thread
            failures.append(error)

    threads = [threading.Thread(target=call, args=(m, i + 1.0)) for i, m in enumerate(modules)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert not failures, failures[0]
    assert pyro.settings.get("module_local_params") is False


def test_models_leave_the_callers_setting_as_it_was() -> None:
    code = """
import pyro
import sysid.gp, sysid.msgp, sysid.narx, sysid.prssm, sysid.estimators, policies.pilco_pid
assert pyro.settings.get("module_local_params") is False, "set at import"
import pandas as pd
from sysid import Dataset, PRSSM
from sysid.data.synthetic import generate
data = generate(3, seed=0)
train = Dataset.from_frame(pd.DataFrame({"u": data.u_train[:200], "y": data.y_train[:200]}),
                           ["u"], ["y"], dt=1.0, history=(2, 2))
for callers in (False, True):
    pyro.settings.set(module_local_params=callers)
    PRSSM.for_dataset(train, seed=1, num_steps=2).fit(train)
    assert pyro.settings.get("module_local_params") is callers, callers
print("ok")
"""
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO,
        env=os.environ.copy(), timeout=300,
    )  # fmt: skip
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr[-3000:]
