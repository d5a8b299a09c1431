"""Filter-evaluation artifacts: the paper's Table II in markdown and trajectory PNGs."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from app.storage.atomic import atomic_write_json  # noqa: E402

LEVEL_KEYS = ("0.68", "0.95", "0.997")
METHOD_NAMES = {
    "baseline+spf": "Baseline+SPF",
    "gaussian+spf": "Gaussian+SPF",
    "baseline+gsf": "Baseline+GSF",
    "gmm+gsf": "GMM+GSF",
    "gaussian+spf:independent": "Gaussian+SPF, fixes independent (paper)",
    "gmm+gsf:independent": "GMM+GSF, fixes independent (paper)",
}


def _num(x: float | None, fmt: str, scale: float = 1.0) -> str:
    """A number for the table; n/a where nothing was scored (no fix at all)."""
    return "n/a" if x is None else fmt.format(scale * x)


def table_markdown(report: dict[str, Any], corrupt: str | None) -> str:
    """Rows: methods; per query traversal: d_err (m) and credibility 68/95/99.7 (%)."""
    queries = list(report)
    head = "| Method | " + " | ".join(
        f"{q} ({report[q]['measurement']['condition']}) d_err (m) | cov-credibility (%)"
        for q in queries
    )
    lines = [
        f"Measurements{' with ' + corrupt + ' corruption' if corrupt else ''} — mean measurement error: "
        + " / ".join(_num(report[q]["measurement"]["mean_error_m"], "{:.2f} m") for q in queries),
        "",
        head + " |",
        "|---|" + "---:|---|" * len(queries),
        _fixes_row(report, queries),
        *_method_rows(report, queries, _figures),
    ]
    return "\n".join(lines) + "\n" + _intervals_markdown(report, queries)


def _fixes_row(report: dict[str, Any], queries: list[str]) -> str:
    """The raw fixes as a row: their mean error over the frames d_err scores."""
    cells = (_num(report[q]["measurement"]["mean_error_m"], "{:.2f}") + " | " for q in queries)
    return "| Raw fixes (mean error) | " + " | ".join(cells) + " |"


def _figures(r: dict[str, Any]) -> str:
    cred = " / ".join(_num(r["credibility"][c], "{:.1f}", 100.0) for c in LEVEL_KEYS)
    return f"{_num(r['d_err_m'], '{:.2f}')} | {cred}"


def _intervals(r: dict[str, Any]) -> str:
    cred = " / ".join(_span(r["credibility_ci"][c], "{:.0f}", 100.0) for c in LEVEL_KEYS)
    return f"{_span(r['d_err_ci_m'], '{:.2f}')} | {cred}"


def _method_rows(
    report: dict[str, Any], queries: list[str], cell: Callable[[dict[str, Any]], str]
) -> list[str]:
    """One row per method every query has, ``cell`` giving its two columns per query."""
    return [
        f"| {name} | " + " | ".join(cell(report[q][key]) for q in queries) + " |"
        for key, name in METHOD_NAMES.items()
        if all(key in report[q] for q in queries)
    ]


def _span(ci: list[float] | None, fmt: str, scale: float = 1.0) -> str:
    return "n/a" if ci is None else f"{fmt.format(scale * ci[0])}-{fmt.format(scale * ci[1])}"


def _intervals_markdown(report: dict[str, Any], queries: list[str]) -> str:
    """95 % intervals of the same figures (reports from before they existed: none)."""
    first = {q: next((r for r in report[q].values() if "d_err_ci_m" in r), None) for q in queries}
    if any(r is None for r in first.values()):
        return ""
    blocks = ", ".join(f"{q} {r['bootstrap_block']}" for q, r in first.items() if r)
    lines = [
        "",
        "95 % intervals: circular block bootstrap over runs of ~30 s of consecutive frames "
        f"(frames per run: {blocks}); a track's errors persist, so its frames are not "
        "independent draws.",
        "",
        "| Method | " + " | ".join(f"{q} d_err (m) | cov-credibility (%)" for q in queries) + " |",
        "|---|" + "---:|---|" * len(queries),
        *_method_rows(report, queries, _intervals),
    ]
    return "\n".join(lines) + "\n"


def _ellipse(mean: np.ndarray, cov: np.ndarray, k2: float) -> np.ndarray:
    w, v = np.linalg.eigh(cov)
    t = np.linspace(0, 2 * np.pi, 40)
    circle = np.stack([np.cos(t), np.sin(t)], axis=1)
    return mean + (circle * np.sqrt(np.maximum(w, 0) * k2)) @ v.T


def trajectory_png(path: Path, run: Any, runs: list[Any], title: str) -> None:
    fig, axes = plt.subplots(1, len(runs), figsize=(4.5 * len(runs), 4.5), squeeze=False)
    for ax, fr in zip(axes[0], runs, strict=True):
        ax.plot(run.true_xy[:, 0], run.true_xy[:, 1], color="0.2", lw=1, label="truth")
        ok = run.ok
        ax.scatter(run.fix_xy[ok, 0], run.fix_xy[ok, 1], s=3, color="tab:orange", label="fixes")
        if run.corrupted.any():
            c = run.corrupted & ok
            ax.scatter(run.fix_xy[c, 0], run.fix_xy[c, 1], s=6, color="tab:red", label="corrupted")
        s = fr.started
        ax.plot(fr.mean_xy[s, 0], fr.mean_xy[s, 1], color="tab:blue", lw=1, label="posterior mean")
        ax.set_title(f"{METHOD_NAMES.get(fr.method, fr.method)}")
        ax.set_aspect("equal")
        ax.legend(fontsize=7, loc="best")
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_filter_artifacts(
    report: dict[str, Any], tracks: dict[str, Any], out_dir: Path, bundle: Any, corrupt: str | None
) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    tag = corrupt or "clean"
    (out_dir / f"filters_{tag}.md").write_text(table_markdown(report, corrupt))
    atomic_write_json(out_dir / f"filters_{tag}.json", report)
    for q, (run, runs) in tracks.items():
        trajectory_png(
            out_dir / f"trajectory_{q}_{tag}.png", run, runs, f"{bundle.manifest.name}: {q} ({tag})"
        )
