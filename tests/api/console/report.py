"""Figures the console tests measure and report without asserting (printed in pytest's
terminal summary by the console conftest)."""

from __future__ import annotations

FIGURES: list[str] = []
