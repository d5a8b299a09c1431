"""Figures tests measure and report without asserting on them (request counts, run
times, latencies): ``tests/conftest.py`` prints them in pytest's terminal summary, where
a ``print`` would be captured away on success."""

from __future__ import annotations

import os

FIGURES: list[str] = []


def report(line: str) -> None:
    """Add one line to the summary, with the machine's load beside it."""
    FIGURES.append(f"{line} (load {os.getloadavg()[0]:.1f})")
