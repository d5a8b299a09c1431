from __future__ import annotations

from pathlib import Path

import numpy as np

from app.domain.calibration.plots import ece_table_markdown, reliability_diagram


def test_reliability_diagram_writes_a_png(tmp_path: Path) -> None:
    c = np.linspace(0.05, 0.95, 19)
    curves = {
        "Gaussian": {"sunny": (c, c), "night": (c, np.clip(c + 0.1, 0, 1))},
        "GMM": {"sunny": (c, c), "night": (c, np.clip(c + 0.05, 0, 1))},
    }
    ece = {"Gaussian": {"sunny": 0.0, "night": 0.1}, "GMM": {"sunny": 0.0, "night": 0.05}}
    out = reliability_diagram(
        curves, tmp_path / "plots" / "reliability.png", title="held-out", ece=ece
    )
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(data) > 10_000


def test_ece_table_in_the_papers_format() -> None:
    ece = {
        "Gaussian": {"sunny": 0.067, "night": 0.1198, "snow": 0.028},
        "GMM": {"sunny": 0.0577, "night": 0.097},
    }
    table = ece_table_markdown(ece, ["sunny", "night", "snow"])
    assert table == (
        "| Sensor error model | sunny | night | snow |\n"
        "|---|:---:|:---:|:---:|\n"
        "| Gaussian | 6.70% | 11.98% | 2.80% |\n"
        "| GMM | 5.77% | 9.70% | - |\n"
    )
    assert (
        ece_table_markdown(ece).splitlines()[0] == "| Sensor error model | sunny | night | snow |"
    )
