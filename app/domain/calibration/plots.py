"""Reliability diagrams (PNG) and the paper's Table I (markdown).

``curves`` everywhere is ``{model name: {condition: (levels (L,), observed (L,))}}``;
``ece`` is ``{model name: {condition: ECE as a fraction}}``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: servers and CI have no display

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from app.domain.types import FloatArray  # noqa: E402

Curves = Mapping[str, Mapping[str, tuple[FloatArray, FloatArray]]]


def reliability_diagram(
    curves: Curves,
    path: str | Path,
    *,
    title: str | None = None,
    ece: Mapping[str, Mapping[str, float]] | None = None,
) -> Path:
    """Expected c vs observed p_c, one panel per model side by side, one line per condition.

    Parameters
    ----------
    curves : model -> condition -> (levels, observed)
    path : PNG file to write (parent folders are created)
    title : figure title
    ece : optional model -> condition -> ECE, shown in the legend

    Returns
    -------
    path : the written file
    """
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, len(curves), figsize=(4.2 * len(curves), 4.2), squeeze=False)
    for ax, (model, by_condition) in zip(axes[0], curves.items(), strict=True):
        ax.plot([0, 1], [0, 1], color="0.6", linestyle="--", linewidth=1, label="ideal")
        for condition, (levels, observed) in by_condition.items():
            label = condition
            if ece is not None and condition in ece.get(model, {}):
                label = f"{condition} (ECE {100 * ece[model][condition]:.1f} %)"
            ax.plot(np.asarray(levels), np.asarray(observed), marker="o", markersize=3, label=label)
        ax.set(xlim=(0, 1), ylim=(0, 1), xlabel="expected confidence c", title=model)
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", fontsize=8)
    axes[0][0].set_ylabel("observed confidence $\\hat p_c$")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def ece_table_markdown(
    ece: Mapping[str, Mapping[str, float]],
    conditions: Sequence[str] | None = None,
    *,
    first_header: str = "Sensor error model",
) -> str:
    """Table I of the paper: rows = models, columns = conditions, ECE in percent.

    A condition a model was not evaluated on is shown as "-".
    """
    if conditions is None:
        seen: dict[str, None] = {}
        for by_condition in ece.values():
            seen.update(dict.fromkeys(by_condition))
        conditions = list(seen)
    lines = [
        "| " + " | ".join([first_header, *conditions]) + " |",
        "|" + "|".join(["---"] + [":---:"] * len(conditions)) + "|",
    ]
    for model, by_condition in ece.items():
        cells = [f"{100 * by_condition[c]:.2f}%" if c in by_condition else "-" for c in conditions]
        lines.append("| " + " | ".join([model, *cells]) + " |")
    return "\n".join(lines) + "\n"
