"""The support flag's rate on held-out drives with the map's served error models, cheaply.

    .venv/bin/python bench/support_drives.py /work/data/issue15/fleet --alphas none,0.02,0.05

For every query traversal of the bundle, each fixed frame's support (the votes and the
inlier cue, ``app/pipeline/support.py``) from its cached pair runs against the database,
with the models of the bundle's CURRENT error-model version. A version fitted before the
inlier cue lacks its cell evidence and the map's pair offsets: they are computed here from
the same cached records (``fit.py`` does it at build time), nothing is refitted. Prints,
per alpha ("none": votes only), each drive's flagged share and by which cue it was widened.
Unlike ``bench/support_flag.py`` nothing is scored and each drive's own condition is
taken as the query's (not the classifier's estimate), so it runs in a few minutes.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.domain.error_model.fit import pair_ids, pair_offsets  # noqa: E402
from app.domain.error_model.groups import group_labels  # noqa: E402
from app.domain.error_model.support import n_kpm_support  # noqa: E402
from app.domain.error_model.traversal import TraversalErrorModel  # noqa: E402
from app.pipeline.modelbuild import Workspace  # noqa: E402
from app.pipeline.support import run_support  # noqa: E402
from app.storage.bundle import open_bundle  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("bundle", type=Path)
    p.add_argument("--alphas", default="none,0.05")
    args = p.parse_args()
    alphas = [None if a.lower() == "none" else float(a) for a in args.alphas.split(",")]
    t0 = time.perf_counter()
    b = open_bundle(args.bundle, require=("features", "index"))
    db = [t.name for t in b.manifest.traversals if t.role == "database"]
    queries = [t.name for t in b.manifest.traversals if t.role == "query"]
    ws = Workspace.open(b, db + queries)
    version = (b.error_models_dir / "CURRENT").read_text().strip()
    models = {t: TraversalErrorModel.from_json((b.error_models_dir / version / f"{t}.json")
                                               .read_text()) for t in db}  # fmt: skip
    if any("n_kpm_support" not in m.data for m in models.values()):
        win = ws.pair_records(db, source="winners").only_ok()
        labels = group_labels(win, models[db[0]].config.grouping)
        pid = pair_ids(win)
        offsets = pair_offsets(ws.pair_records(db, source="pairs"))
        for t, m in models.items():
            own = win.db_traversal == t
            cues = {str(g): n_kpm_support(win.n_kpm[own & (labels == g)], pid[own & (labels == g)])
                    for g in np.unique(labels) if g}  # fmt: skip
            cues["*"] = n_kpm_support(win.n_kpm[own], pid[own])
            m.data["n_kpm_support"], m.data["pair_offsets"] = cues, offsets
    print(f"error models {version}; {len(queries)} drives\n")
    print("| alpha | " + " | ".join(queries) + " | max |")
    print("|" + "---|" * (len(queries) + 2))
    for alpha in alphas:
        rates, cues = [], Counter()
        for q in queries:
            s = run_support(models, ws.pair_runs(q, db), ws.conditions, None, alpha=alpha)
            rates.append(s.extrapolated_fraction)
            cues.update(x.widened_by for x in s.supports if x.extrapolated)
        cells = " | ".join(f"{100 * r:.1f}" for r in rates)
        print(f"| {alpha} | {cells} | {100 * max(rates):.1f} |  (widened by: {dict(cues)})")
    print(f"\n{time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
