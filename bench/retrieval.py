"""Retrieval alone at the paper's scale: 127,000 map images in 9 traversals, synthetic.

Descriptors follow a route model so approximate indexes see realistic structure:
place descriptors drift along the route (a random walk on the unit sphere), each
traversal adds its own condition offset, and every image adds noise. Queries are a
held-out tenth traversal of random places. Per query: top-n from each traversal (the
localizer's retrieve stage, without the VLAD encoding). Recall is the fraction of the
exact (IndexFlatIP) per-traversal top-n that the index returns.

    .venv/bin/python bench/retrieval.py [--images 127000] [--traversals 9] [--dim 512]
        [--nprobe 16,32,64] [--ef-search 32,64]

``--nprobe`` / ``--ef-search`` add rows for those search settings of the IVF / HNSW
indexes (the first row of each kind is its default).

Prints a markdown table (ms per query, p50 / p95) and the recall of each kind.
"""

from __future__ import annotations

import argparse
import time

import faiss
import numpy as np

from app.domain.retrieval.candidates import PerTraversalRetriever
from app.domain.retrieval.faiss_index import build_index


def unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def route_descriptors(
    rng: np.random.Generator, places: int, traversals: int, dim: int
) -> tuple[list[np.ndarray], np.ndarray]:
    """(traversal descriptors (places, dim) each, query descriptors (places, dim))."""
    steps = rng.standard_normal((places, dim)).astype(np.float32) * 0.35
    walk = np.empty((places, dim), np.float32)
    walk[0] = unit(rng.standard_normal(dim))
    for i in range(1, places):
        walk[i] = unit(walk[i - 1] + steps[i] / np.sqrt(dim))
    anchors = unit(rng.standard_normal((places, dim)))  # place-specific content
    base = unit(walk + 0.8 * anchors)

    def traversal() -> np.ndarray:
        offset = unit(rng.standard_normal(dim)) * 0.5
        return unit(base + offset + 0.6 * unit(rng.standard_normal((places, dim))))

    return [traversal() for _ in range(traversals)], traversal()


def time_queries(retriever: PerTraversalRetriever, queries: np.ndarray, n: int) -> np.ndarray:
    for q in queries[:10]:
        retriever.retrieve(q, n)
    out = np.empty(len(queries))
    for i, q in enumerate(queries):
        t = time.perf_counter()
        retriever.retrieve(q, n)
        out[i] = (time.perf_counter() - t) * 1000.0
    return out


def recall(
    retriever: PerTraversalRetriever, exact: PerTraversalRetriever, queries: np.ndarray, n: int
) -> float:
    hits = total = 0
    for q in queries:
        want = {(h.traversal, h.index) for h in exact.retrieve(q, n)}
        got = {(h.traversal, h.index) for h in retriever.retrieve(q, n)}
        hits += len(want & got)
        total += len(want)
    return hits / max(total, 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=127_000)
    ap.add_argument("--traversals", type=int, default=9)
    ap.add_argument("--dim", type=int, default=512)
    ap.add_argument("--queries", type=int, default=500)
    ap.add_argument("--top-n", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--kinds", default="flat,ivf,hnsw")
    ap.add_argument("--nprobe", default="", help="IVF nprobe values to sweep, e.g. 16,32,64")
    ap.add_argument("--ef-search", default="", help="HNSW efSearch values to sweep, e.g. 32,64")
    args = ap.parse_args()
    faiss.omp_set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    places = args.images // args.traversals
    trav, qdesc = route_descriptors(rng, places, args.traversals, args.dim)
    names = [f"t{i}" for i in range(args.traversals)]
    ids = {t: [f"{t}-{i}" for i in range(places)] for t in names}
    queries = qdesc[rng.choice(places, args.queries, replace=False)]
    rows, exact = [], None
    for kind in args.kinds.split(","):
        t0 = time.perf_counter()
        retr = PerTraversalRetriever(
            {t: build_index(v, kind) for t, v in zip(names, trav, strict=True)}, ids
        )
        build_s = time.perf_counter() - t0
        exact = exact or (retr if kind == "flat" else PerTraversalRetriever(
            {t: build_index(v, "flat") for t, v in zip(names, trav, strict=True)}, ids))  # fmt: skip
        sweep = {"ivf": ("nprobe", args.nprobe), "hnsw": ("ef_search", args.ef_search)}
        param, values = sweep.get(kind, ("", ""))
        for value in [None] + [int(v) for v in values.split(",") if v]:
            if value is not None:
                for index in retr.indexes.values():
                    index.set_search_params(**{param: value})
            label = kind if value is None else f"{kind} {param}={value}"
            ms = time_queries(retr, queries, args.top_n)
            rows.append((label, np.percentile(ms, 50), np.percentile(ms, 95),
                         recall(retr, exact, queries[:200], args.top_n), build_s))  # fmt: skip
    print(f"\nRetrieval: {places * args.traversals:,} map images in {args.traversals} traversals, "
          f"{args.dim}-d, top-{args.top_n} of each ({args.top_n * args.traversals} candidates), "
          f"{args.threads} threads, synthetic route descriptors\n")  # fmt: skip
    print("| index | p50 ms/query | p95 ms/query | recall vs flat | build s |")
    print("|---|---:|---:|---:|---:|")
    for kind, p50, p95, rec, build_s in rows:
        print(f"| {kind} | {p50:.2f} | {p95:.2f} | {rec:.3f} | {build_s:.1f} |")


if __name__ == "__main__":
    main()
