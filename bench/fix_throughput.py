"""Fixes per second through nginx to two ``credloc serve`` replicas on one Redis, driven
by ``wrk`` (C, a few threads; it takes little of the cores it measures).

Each wrk connection carries ``--vehicles`` vehicles in turn (a fleet shares the
proxy's connections): each vehicle its own session and increasing timestamps, every
fix with its own ``Idempotency-Key`` (the production path: key check, filter step,
history entry, the compare-and-set script). nginx hashes a session to one replica, so
many vehicles per connection keep the two replicas evenly loaded whatever the number
of connections. The sweep raises the number of connections; the figure is the highest
rate whose p99 latency is at most ``--p99-ms`` (50).

    .venv/bin/python bench/fix_throughput.py --map models/demo [--seconds 20] [--connections 2,4,8,16]

Loopback only; each step lasts ``--seconds``.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import resource
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import httpx
import psutil

sys.path.insert(0, str(Path(__file__).resolve().parent))

from fleet_cluster import Cluster  # noqa: E402

LUA = """
local sessions = {%s}
local per = %d
local n = 0
function setup(thread)
  n = n + 1
  thread:set("first", (n - 1) * per)
  thread:set("who", n)
end
function init(args)
  k = 0
end
function request()
  k = k + 1
  -- the connection's vehicles in turn: each one's timestamps increase
  local sid = sessions[first + (k - 1) %% per + 1]
  local t = 1000 + k * 0.01
  local body = string.format('{"timestamp":%%.2f,"position":{"x":%%.2f,"y":0.0},' ..
    '"covariance":[[1.0,0.0],[0.0,1.0]],"heading":0.0}', t, k * 0.1)
  local headers = {["Content-Type"] = "application/json", ["X-API-Key"] = "wrk-" .. who,
                   ["Idempotency-Key"] = string.format("wrk-%%d-%%d", who, k)}
  return wrk.format("POST", "/v1/sessions/" .. sid .. "/fixes", headers, body)
end
"""


def parse(out: str) -> dict[str, float]:
    def ms(text: str) -> float:
        value, unit = re.fullmatch(r"([\d.]+)(us|ms|s)", text).groups()  # type: ignore[union-attr]
        return float(value) * {"us": 1e-3, "ms": 1.0, "s": 1e3}[unit]

    got = {"rps": float(re.search(r"Requests/sec:\s+([\d.]+)", out).group(1))}  # type: ignore[union-attr]
    for q in ("50", "99"):
        m = re.search(rf"^\s+{q}%\s+(\S+)", out, re.M)
        got[f"p{q}_ms"] = ms(m.group(1)) if m else float("nan")
    bad = re.search(r"Non-2xx or 3xx responses:\s+(\d+)", out)
    errors = re.search(r"Socket errors: connect (\d+), read (\d+), write (\d+), timeout (\d+)", out)
    got["non_2xx"] = float(bad.group(1)) if bad else 0.0
    got["socket_errors"] = float(sum(map(int, errors.groups()))) if errors else 0.0
    return got


def server_cpu_s(cluster: Cluster) -> dict[str, float]:
    """CPU seconds used so far by the replicas, Redis and nginx (with their children).

    Beside wall-clock rates on a shared machine, CPU per fix is the load-robust figure:
    ``cores / (CPU s per fix)`` is the rate the same code reaches on idle cores.
    """
    procs = {"replicas": list(cluster.replicas), "redis": [cluster.redis], "nginx": [cluster.nginx]}
    out = {}
    for name, popens in procs.items():
        total = 0.0
        for popen in popens:
            if popen is None or popen.poll() is not None:
                continue
            root = psutil.Process(popen.pid)
            for p in [root, *root.children(recursive=True)]:
                with contextlib.suppress(psutil.Error):
                    t = p.cpu_times()
                    total += t.user + t.system
        out[name] = total
    return out


def sweep(
    cluster: Cluster, connections: list[int], seconds: float, vehicles: int, workdir: Path
) -> list[dict]:
    rows = []
    for c in connections:
        with httpx.Client(base_url=cluster.url, timeout=30) as client:
            sids = [client.post("/v1/sessions", json={"vehicle_id": f"wrk-{c}-{i}"},
                                headers={"X-API-Key": f"setup-{i}"}).json()["id"]
                    for i in range(c * vehicles)]  # fmt: skip
        script = workdir / f"fixes-{c}.lua"
        script.write_text(LUA % (",".join(f'"{s}"' for s in sids), vehicles))
        cpu0, wrk0 = server_cpu_s(cluster), resource.getrusage(resource.RUSAGE_CHILDREN)
        out = subprocess.run(
            ["wrk", "-t", str(c), "-c", str(c), "-d", f"{seconds:g}s", "--latency", "-s",
             str(script), cluster.url],
            capture_output=True, text=True, check=True,
        ).stdout  # fmt: skip
        cpu1, wrk1 = server_cpu_s(cluster), resource.getrusage(resource.RUSAGE_CHILDREN)
        row = {"connections": c, **parse(out), "load": os.getloadavg()[0]}
        fixes = max(1.0, row["rps"] * seconds)
        for name in cpu0:
            row[f"{name}_cpu_ms"] = 1000 * (cpu1[name] - cpu0[name]) / fixes
        row["wrk_cpu_ms"] = (
            1000 * (wrk1.ru_utime + wrk1.ru_stime - wrk0.ru_utime - wrk0.ru_stime) / fixes
        )
        rows.append(row)
        print(f"  {c} connections: {rows[-1]}", flush=True)
    return rows


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--map", type=Path, required=True)
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--connections", default="1,2,4,8,16")
    p.add_argument("--p99-ms", type=float, default=50.0)
    p.add_argument("--vehicles", type=int, default=32, help="sessions per wrk connection")
    p.add_argument(
        "--torch-threads", type=int, default=None, help="per replica (default: the app's)"
    )
    args = p.parse_args(argv)
    if shutil.which("wrk") is None:
        p.error("wrk is not installed (apt-get install wrk)")
    workdir = Path(tempfile.mkdtemp(prefix="credloc-wrk-"))
    # one wrk connection sends far over a vehicle's 50/s: the limiter stays in the path
    # (its cost is measured) with a budget no connection reaches
    limits = {
        "CREDLOC_RATE_LIMIT__REQUESTS_PER_S": "1000000",
        "CREDLOC_RATE_LIMIT__BURST": "1000000",
    }
    if args.torch_threads:
        limits["CREDLOC_LOCALIZER__TORCH_THREADS"] = str(args.torch_threads)
    cluster = Cluster(args.map, workdir, env=limits)
    cluster.start()
    try:
        connections = [int(c) for c in args.connections.split(",")]
        rows = sweep(cluster, connections, args.seconds, args.vehicles, workdir)
    finally:
        cluster.stop()
    print(f"\nfixes through nginx -> 2 replicas -> redis, {args.vehicles} vehicles per "
          f"connection, {args.seconds:g} s per step; "
          f"load {os.getloadavg()[0]:.1f} at the end\n")  # fmt: skip
    print(
        "| connections | fixes/s | p50 ms | p99 ms | non-2xx | socket errors | CPU ms per fix: "
        "replicas + redis + nginx (wrk) | load |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        server = r["replicas_cpu_ms"] + r["redis_cpu_ms"] + r["nginx_cpu_ms"]
        print(f"| {r['connections']} | {r['rps']:.0f} | {r['p50_ms']:.1f} | {r['p99_ms']:.1f} | "
              f"{r['non_2xx']:.0f} | {r['socket_errors']:.0f} | {r['replicas_cpu_ms']:.2f} + "
              f"{r['redis_cpu_ms']:.2f} + {r['nginx_cpu_ms']:.2f} = {server:.2f} "
              f"({r['wrk_cpu_ms']:.2f}) | {r['load']:.1f} |")  # fmt: skip
    busiest = max(rows, key=lambda r: r["rps"])
    per_fix = sum(busiest[f"{n}_cpu_ms"] for n in ("replicas", "redis", "nginx", "wrk"))
    print(
        f"\nCPU per fix at the busiest step, all processes incl. wrk: {per_fix:.2f} ms; "
        f"on {os.cpu_count()} idle cores that is at most {1000 * (os.cpu_count() or 1) / per_fix:.0f} fixes/s"
    )
    ok = [r for r in rows if r["p99_ms"] <= args.p99_ms and r["non_2xx"] == 0]
    best = max(ok, key=lambda r: r["rps"]) if ok else None
    print(f"\nthroughput at p99 <= {args.p99_ms:g} ms: "
          + (f"{best['rps']:.0f} fixes/s ({best['connections']} connections)" if best else "none"))  # fmt: skip
    return rows


if __name__ == "__main__":
    main()
