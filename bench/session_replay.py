"""Sessions through the real service: replay query traversals' frames in time order.

Starts a real ``credloc serve`` (uvicorn) on a free loopback port against a built map,
opens one session per (query traversal, filter) with the default options (only the
filter kind is given), posts the first N frames of each query traversal to
``POST /v1/sessions/{id}/frames`` in time order, and compares the posterior mean and
the fix of every reply with the traversal's true positions. Prints a markdown table:
over frames FROM..N, the posterior mean's mean error against the fixes' own mean error
(over the frames that had a fix), and the share of frames whose truth lies inside
the posterior's 95 % ellipse.

    .venv/bin/python bench/session_replay.py --map /work/data/demo
        [--queries q_sunny,q_night] [--n 200] [--from 51] [--filters spf,gsf] [--json OUT]
        [--tracks DIR] [--jobs N]

``--jobs`` replays up to N sessions at once (each session's frames stay in time order;
the server localizes their frames concurrently).

``--tracks`` writes each session's per-frame arrays (posterior mean, fix, truth,
inside the 95 % ellipse, support flag) to DIR/<query>_<filter>.npz for diagnosis.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.storage.bundle import open_bundle  # noqa: E402
from bench.api import wait_ready  # noqa: E402
from tests.loopback import free_port  # noqa: E402


def replay(url: str, bundle: Any, query: str, kind: str, n: int) -> dict[str, np.ndarray]:
    """Feed the first ``n`` frames of ``query`` to a fresh session; per-frame arrays."""
    table = bundle.table(query)
    n = min(n, len(table))
    with httpx.Client(base_url=url, timeout=120) as c:
        sid = c.post(
            "/v1/sessions", json={"vehicle_id": f"replay-{query}-{kind}", "filter": kind}
        ).json()["id"]
        mean = np.full((n, 2), np.nan)
        fix = np.full((n, 2), np.nan)
        inside95 = np.zeros(n, bool)
        extrapolated = np.zeros(n, bool)
        for i in range(n):
            image = bundle.image_path(query, i).read_bytes()
            r = c.post(f"/v1/sessions/{sid}/frames", files={"image": ("f.jpg", image, "image/jpeg")},
                       data={"timestamp": str(float(table.timestamp[i]))})  # fmt: skip
            r.raise_for_status()
            body = r.json()
            post = body.get("posterior")
            if post is not None:
                mean[i] = [post["mean"]["x"], post["mean"]["y"]]
                cov = np.asarray(post["position_covariance"])
                d = np.array([table.x[i], table.y[i]]) - mean[i]
                inside95[i] = float(d @ np.linalg.solve(cov, d)) <= -2.0 * np.log(0.05)
            extrapolated[i] = (body.get("support") or {}).get("status") == "extrapolated"
            f = body.get("fix") or {}
            if f.get("status") == "ok" and f.get("position") is not None:
                fix[i] = [f["position"]["x"], f["position"]["y"]]
        c.delete(f"/v1/sessions/{sid}")
    truth = np.column_stack([table.x[:n], table.y[:n]])
    return {"mean": mean, "fix": fix, "truth": truth, "inside95": inside95,
            "extrapolated": extrapolated}  # fmt: skip


def scored(track: dict[str, np.ndarray], start: int) -> dict[str, Any]:
    """Figures over frames ``start``..N (1-based, inclusive)."""
    sl = slice(start - 1, None)
    truth = track["truth"][sl]
    post = np.linalg.norm(track["mean"][sl] - truth, axis=1)
    fixes = np.linalg.norm(track["fix"][sl] - truth, axis=1)
    have = ~np.isnan(post)
    return {
        "posterior_mean_error_m": float(np.mean(post[have])),
        "fix_mean_error_m": float(np.nanmean(fixes)),
        "n_frames": int(have.sum()),
        "n_fixes": int((~np.isnan(fixes)).sum()),
        "inside95": float(np.mean(track["inside95"][sl][have])),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--map", required=True)
    ap.add_argument("--queries", default="q_sunny,q_night")
    ap.add_argument("--filters", default="spf,gsf")
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--from", dest="start", type=int, default=51)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--tracks", type=Path, help="directory for per-frame .npz tracks")
    ap.add_argument("--jobs", type=int, default=1, help="sessions replayed at once")
    args = ap.parse_args()
    bundle = open_bundle(args.map)
    port = free_port()
    env = dict(os.environ, CREDLOC_MAP_DIR=str(Path(args.map).resolve()), PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--port", str(port)],
                            env=env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    url = f"http://127.0.0.1:{port}"
    results: dict[str, Any] = {}
    try:
        wait_ready(url)
        pairs = [(q, kind) for q in args.queries.split(",") for kind in args.filters.split(",")]

        def one(pair: tuple[str, str]) -> dict[str, Any]:
            q, kind = pair
            track = replay(url, bundle, q, kind, args.n)
            if args.tracks:
                args.tracks.mkdir(parents=True, exist_ok=True)
                np.savez(args.tracks / f"{q}_{kind}.npz", **track)
            print(f"done {q} {kind}", flush=True)
            return scored(track, args.start)

        with ThreadPoolExecutor(max(1, args.jobs)) as pool:
            for (q, kind), r in zip(pairs, pool.map(one, pairs), strict=True):
                results[f"{q}|{kind}"] = r
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    print(f"\n| query | filter | posterior mean error (m), frames {args.start}-{args.n} "
          "| fixes' mean error (m) | truth inside 95 % | frames / fixes |")  # fmt: skip
    print("|---|---|---:|---:|---:|---|")
    for key, r in results.items():
        q, kind = key.split("|")
        print(f"| {q} | {kind} | {r['posterior_mean_error_m']:.2f} | {r['fix_mean_error_m']:.2f} "
              f"| {100 * r['inside95']:.1f} % | {r['n_frames']} / {r['n_fixes']} |")  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
