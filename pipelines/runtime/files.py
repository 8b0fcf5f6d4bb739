"""Files written whole or not at all."""

from __future__ import annotations

import os
import uuid
from pathlib import Path


def write_text(path: Path, text: str, *, sync: bool = False) -> Path:
    """Write ``text`` to a temporary file beside ``path``, then rename it over ``path``: a
    reader, a crash or a concurrent writer leaves the old file or a new one, never part of
    one. ``sync`` puts the bytes on disk before the rename (a file that must outlive a power
    cut, such as a benchmark's partial results)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}-{uuid.uuid4().hex[:8]}.tmp")
    try:
        with tmp.open("w", encoding="utf-8") as file:
            file.write(text)
            if sync:
                file.flush()
                os.fsync(file.fileno())
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
    return path
