"""Learning progress as every algorithm reports it: the return of each finished episode
against the environment steps collected so far."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray


@dataclass
class LearningCurve:
    """Episodes in the order they finished."""

    steps: list[int] = field(default_factory=list)
    """Environment steps collected when each episode ended (cumulative)."""
    returns: list[float] = field(default_factory=list)
    """Undiscounted episode returns."""

    def add(self, total_steps: int, episode_return: float) -> None:
        self.steps.append(int(total_steps))
        self.returns.append(float(episode_return))

    def shifted(self, steps: int) -> LearningCurve:
        """The same episodes with ``steps`` more environment steps before them (steps spent
        elsewhere, such as a model's training data)."""
        return LearningCurve([s + steps for s in self.steps], list(self.returns))

    def smoothed(self, window: int = 5) -> NDArray[np.float64]:
        """Mean of the last ``window`` episode returns at each episode, shape ``(E,)``."""
        r = np.asarray(self.returns, dtype=np.float64)
        cumulative = np.concatenate([[0.0], np.cumsum(r)])
        counts = np.minimum(np.arange(1, len(r) + 1), window)
        ends = np.arange(1, len(r) + 1)
        return np.asarray((cumulative[ends] - cumulative[ends - counts]) / counts)

    def steps_to(self, threshold: float, window: int = 5) -> int | None:
        """Environment steps until the mean of the last ``window`` returns first reaches
        ``threshold`` (at least ``window`` episodes needed), or ``None`` if it never did."""
        smooth = self.smoothed(window)
        for k in range(window - 1, len(smooth)):
            if smooth[k] >= threshold:
                return self.steps[k]
        return None

    def value_at(self, steps: NDArray[np.float64], window: int = 5) -> NDArray[np.float64]:
        """The smoothed return of the last episode finished by each of ``steps`` (NaN before
        the first episode), shape ``(K,)``: puts curves of different algorithms on one grid."""
        smooth = self.smoothed(window)
        index = np.searchsorted(np.asarray(self.steps), steps, side="right") - 1
        return np.where(index >= 0, smooth[np.maximum(index, 0)], np.nan)
