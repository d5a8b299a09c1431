"""Two ``credloc serve`` replicas on one host: localizations per second and latency
through nginx for each torch thread count per replica.

torch's OpenMP threads barrier-wait for each other at every parallel region; when two
replicas each run a pool as wide as the cores, a thread waits on a sibling the kernel
has descheduled to run the other replica. This bench starts the real deployment
(fleet_cluster: redis-server, two replicas, nginx) once per arm with
``CREDLOC_LOCALIZER__TORCH_THREADS`` set, drives ``--clients`` concurrent clients
posting query images to ``/v1/localize`` for ``--seconds``, and alternates the arms
over ``--rounds`` so both see the same machine load.

    .venv/bin/python bench/replica_threads.py --map models/demo [--threads 1,2] [--rounds 2]

Loopback only; each arm lasts ``--seconds`` plus the replicas' start-up.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from fleet_cluster import Cluster  # noqa: E402

from app.storage.bundle import open_bundle  # noqa: E402


def pct(values: list[float], q: float) -> float:
    v = sorted(values)
    return v[min(len(v) - 1, int(q * (len(v) - 1) + 0.5))] if v else float("nan")


def query_images(map_dir: Path, n: int = 40) -> list[bytes]:
    bundle = open_bundle(map_dir)
    trav = (bundle.traversal_names("query") or bundle.traversal_names())[0]
    rows = len(bundle.table(trav))
    return [bundle.image_path(trav, i).read_bytes() for i in range(0, rows, max(1, rows // n))]


def drive(url: str, images: list[bytes], clients: int, seconds: float) -> dict[str, float]:
    lat: list[float] = []
    errors = [0]
    lock = threading.Lock()
    stop = time.monotonic() + seconds

    def worker(k: int) -> None:
        with httpx.Client(base_url=url, timeout=120, headers={"X-API-Key": f"c{k}"}) as c:
            i = k
            while time.monotonic() < stop:
                t = time.perf_counter()
                files = {"image": ("q.jpg", images[i % len(images)], "image/jpeg")}
                r = c.post("/v1/localize", files=files)
                with lock:
                    if r.status_code == 200:
                        lat.append((time.perf_counter() - t) * 1000)
                    else:
                        errors[0] += 1
                i += clients

    t0 = time.monotonic()
    threads = [threading.Thread(target=worker, args=(k,)) for k in range(clients)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    wall = time.monotonic() - t0
    return {"n": len(lat), "per_s": len(lat) / wall, "p50_ms": pct(lat, 0.5),
            "p99_ms": pct(lat, 0.99), "errors": errors[0]}  # fmt: skip


def arm(args: argparse.Namespace, threads: int, images: list[bytes]) -> dict[str, float]:
    workdir = Path(tempfile.mkdtemp(prefix=f"credloc-threads{threads}-"))
    env = {"CREDLOC_LOCALIZER__TORCH_THREADS": str(threads),
           "CREDLOC_RATE_LIMIT__REQUESTS_PER_S": "0"}  # fmt: skip
    cluster = Cluster(args.map, workdir, env=env)
    cluster.start()
    try:
        drive(cluster.url, images, args.clients, 5)  # warm-up: caches, first-call costs
        load0 = os.getloadavg()[0]
        row = drive(cluster.url, images, args.clients, args.seconds)
    finally:
        cluster.stop()
    return {"threads": threads, **row, "load": (load0 + os.getloadavg()[0]) / 2}


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--map", type=Path, required=True)
    p.add_argument("--threads", default="1,2", help="torch threads per replica, one arm each")
    p.add_argument("--clients", type=int, default=4, help="concurrent localize clients")
    p.add_argument("--seconds", type=float, default=40.0)
    p.add_argument("--rounds", type=int, default=2)
    args = p.parse_args(argv)
    images = query_images(args.map)
    rows = []
    for r in range(args.rounds):
        for t in (int(x) for x in args.threads.split(",")):
            rows.append({"round": r + 1, **arm(args, t, images)})
            print(f"  {rows[-1]}", flush=True)
    print(f"\n/v1/localize through nginx -> 2 replicas, {args.clients} clients, "
          f"{args.seconds:g} s per arm, {os.cpu_count()} cores\n")  # fmt: skip
    print(
        "| round | torch threads per replica | localizations | per s | p50 ms | p99 ms | errors | load |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['round']} | {r['threads']} | {r['n']} | {r['per_s']:.2f} | {r['p50_ms']:.0f} | "
              f"{r['p99_ms']:.0f} | {r['errors']} | {r['load']:.1f} |")  # fmt: skip
    return rows


if __name__ == "__main__":
    main()
