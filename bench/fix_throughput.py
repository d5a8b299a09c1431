"""Fixes per second through nginx to two ``credloc serve`` replicas on one Redis, driven
by ``wrk`` (C, a few threads; it takes little of the cores it measures).

Each wrk connection is one vehicle: its own session, API key and increasing
timestamps, every fix with its own ``Idempotency-Key`` (the production path: key
check, filter step, history entry, one Redis transaction). The sweep raises the number
of connections; the figure is the highest rate whose p99 latency is at most
``--p99-ms`` (50).

    .venv/bin/python bench/fix_throughput.py --map models/demo [--seconds 20] [--connections 2,4,8,16]

Loopback only; each step lasts ``--seconds``.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent))

from fleet_cluster import Cluster  # noqa: E402

LUA = """
local sessions = {%s}
local n = 0
function setup(thread)
  n = n + 1
  thread:set("sid", sessions[n])
  thread:set("who", n)
end
function init(args)
  k = 0
end
function request()
  k = k + 1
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


def sweep(cluster: Cluster, connections: list[int], seconds: float, workdir: Path) -> list[dict]:
    rows = []
    for c in connections:
        with httpx.Client(base_url=cluster.url, timeout=30) as client:
            sids = [client.post("/v1/sessions", json={"vehicle_id": f"wrk-{c}-{i}"},
                                headers={"X-API-Key": f"setup-{i}"}).json()["id"]
                    for i in range(c)]  # fmt: skip
        script = workdir / f"fixes-{c}.lua"
        script.write_text(LUA % ",".join(f'"{s}"' for s in sids))
        out = subprocess.run(
            ["wrk", "-t", str(c), "-c", str(c), "-d", f"{seconds:g}s", "--latency", "-s",
             str(script), cluster.url],
            capture_output=True, text=True, check=True,
        ).stdout  # fmt: skip
        rows.append({"connections": c, **parse(out)})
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
    args = p.parse_args(argv)
    if shutil.which("wrk") is None:
        p.error("wrk is not installed (apt-get install wrk)")
    workdir = Path(tempfile.mkdtemp(prefix="credloc-wrk-"))
    cluster = Cluster(args.map, workdir)
    cluster.start()
    try:
        rows = sweep(cluster, [int(c) for c in args.connections.split(",")], args.seconds, workdir)
    finally:
        cluster.stop()
    print(f"\nfixes through nginx -> 2 replicas -> redis, {args.seconds:g} s per step; "
          f"load {os.getloadavg()[0]:.1f} at the end\n")  # fmt: skip
    print("| connections | fixes/s | p50 ms | p99 ms | non-2xx | socket errors |")
    print("|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['connections']} | {r['rps']:.0f} | {r['p50_ms']:.1f} | {r['p99_ms']:.1f} | "
              f"{r['non_2xx']:.0f} | {r['socket_errors']:.0f} |")  # fmt: skip
    ok = [r for r in rows if r["p99_ms"] <= args.p99_ms and r["non_2xx"] == 0]
    best = max(ok, key=lambda r: r["rps"]) if ok else None
    print(f"\nthroughput at p99 <= {args.p99_ms:g} ms: "
          + (f"{best['rps']:.0f} fixes/s ({best['connections']} connections)" if best else "none"))  # fmt: skip
    return rows


if __name__ == "__main__":
    main()
