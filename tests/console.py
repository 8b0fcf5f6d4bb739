"""What a CLI printed, read as a user reads it."""

from __future__ import annotations


def unboxed(output: str) -> str:
    """The text of rich's output with its panel borders and line wraps removed, words
    separated by single spaces (a usage error's message wraps inside a box)."""
    lines = (line.strip("│╭╮╰╯─ ") for line in output.splitlines())
    return " ".join(" ".join(lines).split())
