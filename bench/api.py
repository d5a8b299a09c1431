"""HTTP benchmark: /v1/localize with 1 and 4 concurrent clients, and POST .../fixes.

Starts a real ``credloc serve`` (uvicorn) on a free loopback port against a built map
and prints a markdown table. Usage::

    .venv/bin/python bench/api.py --map /tmp/credloc-paper [--traversal q_sunny] [--n 60]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.storage.bundle import open_bundle  # noqa: E402
from tests.loopback import free_port  # noqa: E402


def wait_ready(url: str, timeout: float = 600) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.5)
    raise TimeoutError("server not ready")


def pct(values: list[float], q: float) -> float:
    v = sorted(values)
    return v[min(len(v) - 1, int(round(q * (len(v) - 1))))]


def run_localize(url: str, images: list[bytes], clients: int, n: int) -> tuple[list[float], float]:
    lat: list[float] = []
    lock = threading.Lock()
    counter = iter(range(n))

    def worker() -> None:
        with httpx.Client(timeout=60) as c:
            while True:
                with lock:
                    k = next(counter, None)
                if k is None:
                    return
                t = time.perf_counter()
                r = c.post(
                    f"{url}/v1/localize",
                    files={"image": ("q.jpg", images[k % len(images)], "image/jpeg")},
                )
                r.raise_for_status()
                with lock:
                    lat.append((time.perf_counter() - t) * 1000)

    t0 = time.perf_counter()
    threads = [threading.Thread(target=worker) for _ in range(clients)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    return lat, n / (time.perf_counter() - t0)


def run_fixes(url: str, n: int) -> list[float]:
    with httpx.Client(timeout=30) as c:
        sid = c.post(f"{url}/v1/sessions", json={"vehicle_id": "bench", "filter": "spf"}).json()[
            "id"
        ]
        lat = []
        for k in range(n):
            body = {"timestamp": 0.1 * k, "position": {"x": 1.0 * k, "y": 0.0},
                    "covariance": [[1.0, 0.0], [0.0, 1.0]], "heading": 0.0}  # fmt: skip
            t = time.perf_counter()
            c.post(f"{url}/v1/sessions/{sid}/fixes", json=body).raise_for_status()
            lat.append((time.perf_counter() - t) * 1000)
    return lat[5:]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--map", required=True)
    ap.add_argument(
        "--traversal",
        default=None,
        help="query images from this traversal (default: first query one)",
    )
    ap.add_argument("--n", type=int, default=60)
    args = ap.parse_args()
    bundle = open_bundle(args.map)
    trav = args.traversal or (bundle.traversal_names("query") or bundle.traversal_names())[0]
    table = bundle.table(trav)
    step = max(1, len(table) // 40)
    images = [bundle.image_path(trav, i).read_bytes() for i in range(0, len(table), step)]
    port = free_port()
    env = dict(os.environ, CREDLOC_MAP_DIR=str(Path(args.map).resolve()))
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--port", str(port)], env=env, cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    url = f"http://127.0.0.1:{port}"
    try:
        wait_ready(url)
        run_localize(url, images, 1, 5)  # warm-up
        rows = []
        for clients in (1, 4):
            lat, rps = run_localize(url, images, clients, args.n)
            rows.append(
                (
                    f"POST /v1/localize, {clients} client(s)",
                    statistics.median(lat),
                    pct(lat, 0.95),
                    rps,
                )
            )
        fl = run_fixes(url, 200)
        rows.append(
            (
                "POST /v1/sessions/{id}/fixes (SPF)",
                statistics.median(fl),
                pct(fl, 0.95),
                1000 / statistics.median(fl),
            )
        )
    finally:
        proc.terminate()
        proc.wait(30)
    print(
        f"map: {bundle.manifest.name} ({len(bundle.traversal_names('database'))} database traversals), queries from {trav}\n"
    )
    print("| request | p50 (ms) | p95 (ms) | req/s |")
    print("|---|---:|---:|---:|")
    for name, p50, p95, rps in rows:
        print(f"| {name} | {p50:.1f} | {p95:.1f} | {rps:.1f} |")


if __name__ == "__main__":
    main()
