"""The one error type for bad input data."""

from __future__ import annotations

from pathlib import Path


class DataError(ValueError):
    """Input data that cannot be ingested; the message names the file and the problem."""

    def __init__(self, source: str | Path, problem: str) -> None:
        self.source = str(source)
        self.problem = problem
        super().__init__(f"{self.source}: {problem}")

    def __reduce__(self) -> tuple[type[DataError], tuple[str, str]]:
        # Pickle by the constructor's arguments (Prefect serializes task exceptions).
        return (type(self), (self.source, self.problem))
