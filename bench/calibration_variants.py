"""Is the model structure or the data the limit? Calibration of model variants, two ways.

For each variant of the error-model fit this prints

- the **self-check**: leave one database traversal out at a time (models refitted on
  the rest, the held-out traversal localized against the rest as the service would,
  its winners built from the cached pair runs), ECE per fold and the mean over folds:
  nine held-out traversals instead of three, and folds whose lane or condition partner
  is gone from the map;
- the **held-out queries** (``--queries``): models fitted on the whole database, each
  query traversal localized against it, as ``credloc evaluate calibration`` does.

Variants (``--variants``, default all):

- ``default``: the product's fit (per traversal, pair-kind groups, kappa 10)
- ``kappa=K``: shrinkage strength K pseudo-records
- ``no-groups``: per traversal, n_kpm bins only (the paper's model)
- ``one-model``: a single model for every traversal (all records pooled), pair-kind
  groups; ``one-model-no-groups``: pooled and n_kpm only
- ``raw-hdr``: the default fit, GMM regions taken as the mixture's own highest-density
  regions instead of the conformal ones (what a filter consuming the mixture as a
  distribution relies on; the Gaussian column is the default's)

Everything comes from the bundle's cached pair runs (``credloc build-error-models`` or
``evaluate calibration`` made them); nothing is matched again.

    .venv/bin/python bench/calibration_variants.py /work/runs/paper --queries q_sunny,q_night,q_snow
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from app.domain.error_model.config import ErrorModelConfig
from app.domain.error_model.records import ErrorRecords
from app.domain.error_model.traversal import TraversalErrorModel
from app.pipeline.modelbuild import Workspace, fit_condition_classifier, fit_models, score
from app.storage.bundle import open_bundle

Models = dict[str, TraversalErrorModel]
Fitter = Callable[[ErrorRecords, ErrorModelConfig, Sequence[str]], Models]
KINDS = ("gaussian", "gmm")


def one_model(records: ErrorRecords, config: ErrorModelConfig, database: Sequence[str]) -> Models:
    """One model fitted on every traversal's records, served for each of them."""
    pooled = replace(records, db_traversal=np.full(len(records), "all"))
    model = fit_models(pooled, config, ["all"])["all"]
    return dict.fromkeys(database, model)


def raw_hdr(records: ErrorRecords, config: ErrorModelConfig, database: Sequence[str]) -> Models:
    """The default fit with the GMM's raw (model-probability) HDR thresholds."""
    models = fit_models(records, config, database)
    return {
        t: m if m.gmm is None else replace(m, gmm=m.gmm.with_hdr_mode("raw"))
        for t, m in models.items()
    }


def variant(name: str) -> tuple[ErrorModelConfig, Fitter]:
    base = ErrorModelConfig()
    if name == "default":
        return base, fit_models
    if name.startswith("kappa="):
        return replace(base, shrinkage_strength=float(name.split("=", 1)[1])), fit_models
    if name == "no-groups":
        return replace(base, grouping=None), fit_models
    if name == "one-model":
        return base, one_model
    if name == "one-model-no-groups":
        return replace(base, grouping=None), one_model
    if name == "raw-hdr":
        return base, raw_hdr
    raise SystemExit(f"unknown variant {name!r}")


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("bundle", type=Path)
    ap.add_argument("--queries", default="", help="held-out query traversals, comma-separated")
    ap.add_argument(
        "--variants",
        default="default,kappa=50,kappa=200,no-groups,one-model,one-model-no-groups,raw-hdr",
    )
    args = ap.parse_args()
    bundle = open_bundle(args.bundle, require=("features", "index"))
    queries = [q for q in args.queries.split(",") if q]
    database = [t for t in bundle.traversal_names("database") if t not in queries]
    ws = Workspace.open(bundle, database + queries)
    t0 = time.perf_counter()
    folds = []
    for out in database:
        rest = [t for t in database if t != out]
        clf = fit_condition_classifier(bundle, rest, ws.cache_dir)
        folds.append((out, rest, ws.pair_records(rest, source="winners"),
                      ws.heldout_records(out, rest, clf, from_pairs=True)))  # fmt: skip
    fit_all = ws.pair_records(database, source="winners")
    clf_all = fit_condition_classifier(bundle, database, ws.cache_dir)
    held_q = {q: ws.heldout_records(q, database, clf_all) for q in queries}
    print(f"records ready in {time.perf_counter() - t0:.0f} s; ECE % as Gaussian / GMM\n")

    header = ["variant", "self-check mean", *[h for h, *_ in folds], *queries]
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for name in args.variants.split(","):
        config, fitter = variant(name)
        per_fold = []
        for _, rest, records, held in folds:
            models = fitter(records, config, rest)
            per_fold.append([100 * score(models, held, k)["ece"] for k in KINDS])
        models = fitter(fit_all, config, database)
        per_query = [[100 * score(models, held_q[q], k)["ece"] for k in KINDS] for q in queries]
        mean = np.mean(per_fold, axis=0)
        cells = [f"{g:.1f} / {m:.1f}" for g, m in [mean, *per_fold, *per_query]]
        print("| " + " | ".join([name, *cells]) + " |", flush=True)


if __name__ == "__main__":
    main()
