"""The in-place exp that Deft's compiled (numba) loops call from object mode.

numba's own exp is scalar. torch's (SLEEF) is vectorized for AVX2 and AVX-512 alike:
measured on this project's 2-core AMD EPYC (AVX2) machine, 2.1 ns per double against
numpy's 5.5 (numpy vectorizes the float64 exp only for AVX-512). Results differ from
numpy's by at most an ulp or so.
"""

from __future__ import annotations

from typing import Any

import torch
from numpy.typing import NDArray


def exp_in_place(values: NDArray[Any]) -> None:
    """``values <- exp(values)`` for a numpy array of any layout."""
    tensor = torch.from_numpy(values)
    torch.exp(tensor, out=tensor)
