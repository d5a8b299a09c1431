"""CPU per fix inside one ``credloc serve`` replica on a real ``redis-server``: the cost
``bench/fix_throughput.py``'s rate is made of, measured without a proxy or load generator.

One keep-alive client (``http.client``, a fraction of a millisecond per request) posts
keyed fixes to one session one after another (``--clients N``: N such clients at once,
each its own session and connection, as a proxy's connections interleave a replica's
updates; the hand-offs between them cost CPU that one client does not see); the replica's and Redis's CPU time (from
/proc) over the run, divided by the fixes, is the figure. CPU time, not wall time: it
holds on a shared machine far better than latency does (contention still inflates it
somewhat: cache misses, context switches). ``2 cores / (replica + Redis + proxy + load
generator CPU per fix)`` is the throughput ceiling of two replicas on two idle cores.

    .venv/bin/python bench/fix_cpu.py --map models/demo [--fixes 1500] [--repeat 3] [--clients 4]
    .venv/bin/python bench/fix_cpu.py --map models/demo --code /path/to/other/checkout  # compare

Loopback only; a few seconds per repeat plus the replica's start-up.
"""

from __future__ import annotations

import argparse
import http.client
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.loopback import HOST, free_port, wait_for_port  # noqa: E402

WARM_UP = 50


def cpu_s(pid: int) -> float:
    t = psutil.Process(pid).cpu_times()
    return t.user + t.system


class Client:
    def __init__(self, port: int) -> None:
        self.conn = http.client.HTTPConnection(HOST, port, timeout=60)

    def request(
        self, method: str, path: str, body: object = None, key: str | None = None
    ) -> tuple[int, bytes]:
        headers = {"Content-Type": "application/json", "X-API-Key": "fix-cpu"}
        if key is not None:
            headers["Idempotency-Key"] = key
        self.conn.request(method, path, None if body is None else json.dumps(body), headers)
        r = self.conn.getresponse()
        return r.status, r.read()


def fix_body(k: int) -> dict[str, object]:
    return {"timestamp": 1000 + 0.01 * k, "position": {"x": 0.1 * k, "y": 0.0},
            "covariance": [[1.0, 0.0], [0.0, 1.0]], "heading": 0.0}  # fmt: skip


def run(
    map_dir: Path, code: Path, fixes: int, repeat: int, workdir: Path, n_clients: int = 1
) -> list[dict]:
    redis_port, port = free_port(), free_port()
    redis = subprocess.Popen(
        [shutil.which("redis-server") or "redis-server", "--port", str(redis_port),
         "--bind", HOST, "--dir", str(workdir), "--save", "", "--appendonly", "yes",
         "--protected-mode", "no"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    env = dict(os.environ, PYTHONPATH=str(code), CREDLOC_MAP_DIR=str(map_dir),
               CREDLOC_SESSION_STORE=f"redis://{HOST}:{redis_port}/0", CREDLOC_LOG_LEVEL="warning",
               CREDLOC_RATE_LIMIT__REQUESTS_PER_S="1000000", CREDLOC_RATE_LIMIT__BURST="1000000")  # fmt: skip
    # cwd = the code: ``python -m`` puts the working directory first on sys.path
    replica = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "serve", "--host", HOST, "--port", str(port)],
        cwd=code, env=env, stdout=(workdir / "replica.log").open("ab"), stderr=subprocess.STDOUT,
    )  # fmt: skip
    rows = []
    try:
        wait_for_port(redis_port, 30, redis)
        wait_for_port(port, 900, replica)
        client = Client(port)
        deadline = time.monotonic() + 900
        while client.request("GET", "/readyz")[0] != 200:
            if time.monotonic() > deadline:
                raise TimeoutError("replica not ready")
            time.sleep(0.2)
        k = 0
        clients = [client, *(Client(port) for _ in range(n_clients - 1))]
        latencies: list[float] = []  # of the measured fixes, s
        for _ in range(repeat):
            sids = []
            for c in clients:
                status, body = c.request("POST", "/v1/sessions", {"vehicle_id": "fix-cpu"})
                assert status == 201, body
                sids.append(json.loads(body)["id"])

            def post(c: Client, sid: str, k: int) -> None:
                t = time.perf_counter()
                status, body = c.request("POST", f"/v1/sessions/{sid}/fixes", fix_body(k), f"k{k}")
                latencies.append(time.perf_counter() - t)
                assert status == 200, body

            def stream(i: int, first: int, n: int, sids: list[str] = sids) -> None:
                for j in range(first, first + n):
                    post(clients[i], sids[i], j)

            def all_clients(n: int) -> None:
                # each client its own session and connection, all at once: the replica
                # interleaves their updates as it does under a proxy's load
                nonlocal k
                threads = [threading.Thread(target=stream, args=(i, k + 1, n))
                           for i in range(len(clients))]  # fmt: skip
                for t in threads:
                    t.start()
                for t in threads:
                    t.join()
                k += n

            all_clients(WARM_UP)
            per_client = max(1, fixes // len(clients))
            latencies.clear()
            r0, s0, w0 = cpu_s(replica.pid), cpu_s(redis.pid), time.perf_counter()
            all_clients(per_client)
            r1, s1, w1 = cpu_s(replica.pid), cpu_s(redis.pid), time.perf_counter()
            n = per_client * len(clients)
            rows.append({"replica_ms": 1000 * (r1 - r0) / n, "redis_ms": 1000 * (s1 - s0) / n,
                         "wall_ms": 1000 * (w1 - w0) / n, "load": os.getloadavg()[0],
                         "p50_ms": 1000 * statistics.quantiles(latencies, n=100)[49],
                         "p99_ms": 1000 * statistics.quantiles(latencies, n=100)[98],
                         "max_ms": 1000 * max(latencies)})  # fmt: skip
            print(f"  {rows[-1]}", flush=True)
    finally:
        for proc in (replica, redis):
            proc.terminate()
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
    return rows


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--map", type=Path, required=True)
    p.add_argument("--fixes", type=int, default=1500, help="per repeat, after 50 to warm up")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument(
        "--clients", type=int, default=1,
        help="concurrent clients, each its own session and connection (the proxy's load)",
    )  # fmt: skip
    p.add_argument("--code", type=Path, default=ROOT, help="the checkout whose app is measured")
    args = p.parse_args(argv)
    workdir = Path(tempfile.mkdtemp(prefix="credloc-fixcpu-"))
    try:
        rows = run(
            args.map.resolve(), args.code.resolve(), args.fixes, args.repeat, workdir, args.clients
        )
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
    print(f"\nkeyed fixes, {args.clients} client(s) at once, one replica on redis "
          f"({args.fixes} per repeat; "
          f"code {args.code.resolve()})\n")  # fmt: skip
    print(
        "| repeat | replica CPU ms/fix | Redis CPU ms/fix | wall ms/fix | "
        "latency p50 / p99 / max ms | load |"
    )
    print("|---:|---:|---:|---:|---:|---:|")
    for i, r in enumerate(rows, 1):
        print(
            f"| {i} | {r['replica_ms']:.2f} | {r['redis_ms']:.2f} | {r['wall_ms']:.2f} | "
            f"{r['p50_ms']:.1f} / {r['p99_ms']:.1f} / {r['max_ms']:.0f} | {r['load']:.1f} |"
        )
    med = {k: statistics.median(r[k] for r in rows) for k in ("replica_ms", "redis_ms")}
    print(f"\nmedian: replica {med['replica_ms']:.2f} ms + Redis {med['redis_ms']:.2f} ms per fix")
    return rows


if __name__ == "__main__":
    main()
