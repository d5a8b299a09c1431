"""Fleet load and fault test: simulated vehicles stream fixes (and some frames) through
nginx to two ``credloc serve`` replicas on one Redis while processes are killed.

Each vehicle opens its own session and sends an update every 1/rate s, one at a time
(a vehicle's timestamps must increase), each with a fresh ``Idempotency-Key``; on a
transport error, 502/503/504 or 429 it re-sends the same request (same key) with backoff
until it is acknowledged or ``--give-up`` s pass. Every client keeps a ledger of what
was acknowledged (key, revision). Faults, at fractions of the run:

* ``replica``: SIGKILL replica 0 at 25 %, start it again at once (it is back when its
  map is loaded);
* ``redis-term``: SIGTERM Redis at 55 % (it writes its append-only file and exits),
  start it again on the same data;
* ``redis-kill``: SIGKILL Redis at 50 % and start it again: what survives depends on
  ``appendfsync`` (``--appendfsync``; run it apart from the others, its losses are
  reported, not asserted).

At the end every session's history (``GET /v1/sessions/{id}/history``) is compared with
its ledger: lost = acknowledged, not in the history; applied twice = a key twice in the
history (or an entry the client never sent); broken = the session is gone, its history
is not revisions 1..N, or an acknowledged revision is not the one the history holds.

    .venv/bin/python bench/fleet_load.py --map models/demo                  # 50 x 10 Hz, 150 s
    .venv/bin/python bench/fleet_load.py --map models/demo --faults redis-kill --duration 40
    .venv/bin/python bench/fleet_load.py --map M --vehicles 10 --duration 30 --faults replica

Loopback only; bounded by ``--duration`` (plus start-up and the final checks).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import sys
import tempfile
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent))

from fleet_cluster import Cluster  # noqa: E402

RETRY_STATUS = {429, 502, 503, 504}
FAULTS = {"replica": 0.25, "redis-term": 0.55, "redis-kill": 0.5}


@dataclass
class Attempt:
    t: float  # since the run started (s)
    route: str
    status: int | str  # HTTP status, or the transport error's name
    latency_s: float


@dataclass
class Update:
    key: str
    kind: str  # fix | frame
    timestamp: float
    sent_t: float
    acked_t: float | None = None
    revision: int | None = None
    attempts: int = 0
    replayed: bool = False
    refused: str | None = None  # a 4xx that is not retried (a bug: reported)


@dataclass
class Vehicle:
    name: str
    session_id: str | None = None
    ledger: list[Update] = field(default_factory=list)


@dataclass
class Run:
    t0: float
    attempts: list[Attempt] = field(default_factory=list)
    faults: list[dict[str, Any]] = field(default_factory=list)

    def now(self) -> float:
        return time.monotonic() - self.t0


async def send(
    run: Run, client: httpx.AsyncClient, route: str, give_up_s: float, **request: Any
) -> tuple[httpx.Response | None, int]:
    """One logical request, re-sent as it is until a final answer or ``give_up_s``."""
    start, delay, tries = run.now(), 0.05, 0
    while True:
        tries += 1
        t = run.now()
        try:
            r = await client.request(**request)
            run.attempts.append(Attempt(t, route, r.status_code, run.now() - t))
            if r.status_code not in RETRY_STATUS and not in_progress(r):
                return r, tries
        except httpx.HTTPError as exc:
            run.attempts.append(Attempt(t, route, type(exc).__name__, run.now() - t))
        if run.now() - start > give_up_s:
            return None, tries
        await asyncio.sleep(delay)
        delay = min(1.0, delay * 2)


def in_progress(r: httpx.Response) -> bool:
    """409 idempotency_key_in_progress: the first try of this update is still being
    processed (a replica is slow, or died mid-frame and its claim runs out): ask again."""
    if r.status_code != 409:
        return False
    try:
        return bool(r.json()["error"]["code"] == "idempotency_key_in_progress")
    except (ValueError, KeyError, TypeError):
        return False


def fix_body(k: int, t: float, lane: float) -> dict[str, Any]:
    x = 10.0 * 0.1 * k  # 10 m/s along x, one update every 0.1 s of drive
    return {"timestamp": t, "position": {"x": x, "y": lane},
            "covariance": [[1.0, 0.0], [0.0, 1.0]], "heading": 0.0,
            "odometry": {"speed": 10.0, "yaw_rate": 0.0}}  # fmt: skip


async def drive(
    run: Run, v: Vehicle, client: httpx.AsyncClient, args: argparse.Namespace,
    images: list[bytes], stop_t: float, lane: float,
) -> None:  # fmt: skip
    key = {"X-API-Key": v.name}  # each vehicle its own rate-limit budget behind the proxy
    r, _ = await send(run, client, "create", args.give_up, method="POST", url="/v1/sessions",
                      json={"vehicle_id": v.name, "filter": "spf"}, headers=key)  # fmt: skip
    if r is None or r.status_code != 201:
        return
    v.session_id = r.json()["id"]
    period, k = 1.0 / args.rate, 0
    next_t = run.now()
    # frames by the clock (a slow server must not starve them), vehicles staggered
    next_frame = run.now() + args.frame_every * (0.2 + 0.8 * (lane / 3.5 % 10) / 10)
    while run.now() < stop_t:
        k += 1
        is_frame = bool(images) and run.now() >= next_frame
        if is_frame:
            next_frame += args.frame_every
        u = Update(uuid.uuid4().hex, "frame" if is_frame else "fix", time.time(), run.now())
        v.ledger.append(u)
        headers = {"Idempotency-Key": u.key, **key}
        url = f"/v1/sessions/{v.session_id}/{'frames' if is_frame else 'fixes'}"
        if is_frame:
            files = {"image": ("f.jpg", images[k % len(images)], "image/jpeg")}
            request = {"files": files, "data": {"timestamp": repr(u.timestamp), "speed": "10"}}
        else:
            request = {"json": fix_body(k, u.timestamp, lane)}
        r, u.attempts = await send(run, client, u.kind, args.give_up, method="POST", url=url,
                                   headers=headers, **request)  # fmt: skip
        if r is not None and r.status_code == 200:
            u.acked_t, u.revision = run.now(), r.json()["revision"]
            u.replayed = r.headers.get("Idempotent-Replayed") == "true"
        elif r is not None:
            u.refused = f"{r.status_code} {r.text[:200]}"
        next_t += period
        await asyncio.sleep(max(0.0, next_t - run.now()))
        next_t = max(next_t, run.now() - period)  # behind schedule: do not burst to catch up


async def inject(run: Run, cluster: Cluster, faults: list[str], duration: float) -> None:
    loop = asyncio.get_running_loop()
    for name in sorted(faults, key=lambda f: FAULTS[f]):
        await asyncio.sleep(max(0.0, FAULTS[name] * duration - run.now()))
        event: dict[str, Any] = {"fault": name, "t": run.now()}
        if name == "replica":
            await loop.run_in_executor(None, cluster.kill_replica, 0)
            cluster.start_replica(0)
            await loop.run_in_executor(None, cluster.wait_ready, 0)
        else:
            sig = signal.SIGTERM if name == "redis-term" else signal.SIGKILL
            await loop.run_in_executor(None, cluster.signal_redis, sig)
            event["down_t"] = run.now()
            await loop.run_in_executor(None, cluster.start_redis)
        event["back_t"] = run.now()
        run.faults.append(event)


async def fleet(
    cluster: Cluster, args: argparse.Namespace, images: list[bytes]
) -> tuple[Run, list[Vehicle]]:
    run = Run(time.monotonic())
    vehicles = [Vehicle(f"car-{i:03d}") for i in range(args.vehicles)]
    limits = httpx.Limits(
        max_connections=args.vehicles + 8, max_keepalive_connections=args.vehicles + 8
    )
    async with httpx.AsyncClient(
        base_url=cluster.url, timeout=args.timeout, limits=limits
    ) as client:
        stop_t = args.duration
        tasks = [
            drive(run, v, client, args, images, stop_t, lane=3.5 * i)
            for i, v in enumerate(vehicles)
        ]
        await asyncio.gather(inject(run, cluster, args.faults, args.duration), *tasks)
    return run, vehicles


def history(base: str, session_id: str, tries: int = 6) -> list[dict[str, Any]] | None:
    """The session's whole history, in pages; None when the session is gone (404).

    A page that times out or meets a proxy error is asked again (a loaded machine can take
    longer than the timeout for a 500-entry page), so the check never dies on a slow read.
    """
    entries: list[dict[str, Any]] = []
    with httpx.Client(base_url=base, timeout=60) as c:
        while True:
            after = entries[-1]["revision"] if entries else 0
            for attempt in range(tries):
                try:
                    r = c.get(
                        f"/v1/sessions/{session_id}/history",
                        params={"after_revision": after, "limit": 500},
                    )
                    if r.status_code not in RETRY_STATUS:
                        break
                except httpx.HTTPError:
                    if attempt == tries - 1:
                        raise
                time.sleep(min(10.0, 0.5 * 2**attempt))
            if r.status_code != 200:
                return None
            body = r.json()
            entries += body["entries"]
            if not body["more"]:
                return entries


def compare(base: str, vehicles: list[Vehicle]) -> dict[str, Any]:
    """Every vehicle's ledger against its session's server-side history."""
    out = {"sessions": 0, "acknowledged": 0, "lost": 0, "applied_twice": 0, "broken": 0,
           "revision_mismatch": 0, "unacknowledged": 0, "unacknowledged_applied": 0,
           "refused": 0, "replayed": 0, "problems": []}  # fmt: skip
    for v in vehicles:
        if v.session_id is None:
            out["broken"] += 1
            out["problems"].append(f"{v.name}: no session was created")
            continue
        out["sessions"] += 1
        entries = history(base, v.session_id)
        if entries is None:
            out["broken"] += 1
            out["problems"].append(f"{v.name}: session {v.session_id} is gone")
            continue
        revisions = [e["revision"] for e in entries]
        if revisions != list(range(1, len(entries) + 1)):
            out["broken"] += 1
            out["problems"].append(f"{v.name}: history revisions are not 1..{len(entries)}")
        by_key: dict[str | None, list[int]] = {}
        for e in entries:
            by_key.setdefault(e["idempotency_key"], []).append(e["revision"])
        sent = {u.key for u in v.ledger}
        out["applied_twice"] += sum(len(r) - 1 for r in by_key.values())
        out["applied_twice"] += sum(len(r) for k, r in by_key.items() if k not in sent)
        for u in v.ledger:
            out["refused"] += u.refused is not None
            if u.acked_t is None:
                out["unacknowledged"] += 1
                out["unacknowledged_applied"] += u.key in by_key
                continue
            out["acknowledged"] += 1
            out["replayed"] += u.replayed
            if u.key not in by_key:
                out["lost"] += 1
                out["problems"].append(f"{v.name}: acknowledged revision {u.revision} lost")
            elif by_key[u.key][0] != u.revision:
                out["revision_mismatch"] += 1
    out["problems"] = out["problems"][:20]
    return out


def pct(values: list[float], q: float) -> float:
    v = sorted(values)
    return v[min(len(v) - 1, int(q * (len(v) - 1) + 0.5))] if v else float("nan")


def summarize(run: Run, duration: float) -> dict[str, Any]:
    ok = [a for a in run.attempts if isinstance(a.status, int) and a.status < 400]
    routes = {}
    for route in sorted({a.route for a in run.attempts}):
        lat = [a.latency_s * 1000 for a in ok if a.route == route]
        n = sum(a.route == route for a in run.attempts)
        routes[route] = {
            "requests": n,
            "ok": len(lat),
            "p50_ms": pct(lat, 0.5),
            "p99_ms": pct(lat, 0.99),
        }
    errors = [a for a in run.attempts if not (isinstance(a.status, int) and a.status < 400)]
    faults = []
    for f in run.faults:
        start, end = f["t"] - 0.5, f["back_t"] + 15.0
        near = [a for a in errors if start <= a.t <= end]
        sent = [a for a in run.attempts if start <= a.t <= end]
        span = (max(a.t for a in near) - min(a.t for a in near)) if near else 0.0
        kinds: dict[str, int] = {}
        for a in near:
            kinds[str(a.status)] = kinds.get(str(a.status), 0) + 1
        faults.append({**f, "errors": len(near), "error_rate": len(near) / max(1, len(sent)),
                       "error_span_s": span, "error_kinds": kinds})  # fmt: skip
    return {"requests": len(run.attempts), "ok": len(ok), "errors": len(errors),
            "error_rate": len(errors) / max(1, len(run.attempts)),
            "requests_per_s": len(run.attempts) / duration, "routes": routes, "faults": faults}  # fmt: skip


def report(args: argparse.Namespace, stats: dict[str, Any], check: dict[str, Any]) -> str:
    lines = [f"fleet: {args.vehicles} vehicles x {args.rate:g} Hz for {args.duration:g} s, frames every "
             f"{args.frame_every:g} s, faults {','.join(args.faults) or 'none'}, "
             f"appendfsync {args.appendfsync}; load {os.getloadavg()[0]:.1f} at the end", "",
             "| route | requests | ok | p50 ms | p99 ms |", "|---|---:|---:|---:|---:|"]  # fmt: skip
    for route, r in stats["routes"].items():
        lines.append(
            f"| {route} | {r['requests']} | {r['ok']} | {r['p50_ms']:.1f} | {r['p99_ms']:.1f} |"
        )
    lines += ["", f"requests {stats['requests']} ({stats['requests_per_s']:.0f}/s), errors "
              f"{stats['errors']} ({100 * stats['error_rate']:.2f} %)", "",
              "| fault | at s | back after s | errors | error rate | errors over s | kinds |",
              "|---|---:|---:|---:|---:|---:|---|"]  # fmt: skip
    for f in stats["faults"]:
        lines.append(f"| {f['fault']} | {f['t']:.1f} | {f['back_t'] - f['t']:.1f} | {f['errors']} | "
                     f"{100 * f['error_rate']:.1f} % | {f['error_span_s']:.1f} | {f['error_kinds']} |")  # fmt: skip
    keys = ("sessions", "acknowledged", "lost", "applied_twice", "broken", "revision_mismatch",
            "replayed", "unacknowledged", "unacknowledged_applied", "refused")  # fmt: skip
    lines += [
        "",
        "| " + " | ".join(keys) + " |",
        "|" + "---:|" * len(keys),
        "| " + " | ".join(str(check[k]) for k in keys) + " |",
    ]
    lines += [f"- {p}" for p in check["problems"]]
    return "\n".join(lines)


def map_images(map_dir: Path, n: int = 8) -> list[bytes]:
    paths = sorted(map_dir.glob("traversals/*/images/*.jpg")) + sorted(
        map_dir.glob("traversals/*/images/*.png")
    )
    return [p.read_bytes() for p in paths[:: max(1, len(paths) // n)][:n]]


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--map", type=Path, required=True, help="a built map with error models")
    p.add_argument("--vehicles", type=int, default=50)
    p.add_argument("--rate", type=float, default=10.0, help="updates per second per vehicle")
    p.add_argument("--duration", type=float, default=150.0, help="seconds of traffic")
    p.add_argument(
        "--frame-every", type=float, default=20.0, help="s between a vehicle's frames (0: none)"
    )
    p.add_argument(
        "--faults", default="replica,redis-term", help="comma list: " + ", ".join(FAULTS)
    )
    p.add_argument("--appendfsync", default="everysec", choices=("always", "everysec", "no"))
    p.add_argument("--give-up", type=float, default=60.0, help="s a client re-sends one update")
    p.add_argument("--timeout", type=float, default=10.0, help="per-request timeout (s)")
    p.add_argument("--workdir", type=Path, default=None)
    p.add_argument("--json", type=Path, default=None, help="write the full result here")
    args = p.parse_args(argv)
    args.faults = [f for f in args.faults.split(",") if f]
    if unknown := set(args.faults) - set(FAULTS):
        p.error(f"unknown faults {sorted(unknown)}")
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="credloc-fleet-"))
    history_length = int(args.rate * args.duration * 1.5) + 100
    cluster = Cluster(args.map, workdir, args.appendfsync,
                      env={"CREDLOC_SESSIONS__HISTORY_LENGTH": str(history_length)})  # fmt: skip
    images = map_images(args.map) if args.frame_every > 0 else []
    print(f"starting redis, 2 replicas and nginx in {workdir} ...", flush=True)
    cluster.start()
    try:
        print(
            f"driving {args.vehicles} vehicles through {cluster.url} for {args.duration:g} s ...",
            flush=True,
        )
        run, vehicles = asyncio.run(fleet(cluster, args, images))
        check = compare(cluster.url, vehicles)
    finally:
        cluster.stop()
    stats = summarize(run, args.duration)
    print(report(args, stats, check), flush=True)
    result = {"args": {k: str(v) for k, v in vars(args).items()}, "stats": stats, "check": check}
    if args.json:
        args.json.write_text(json.dumps(result, indent=1, default=str))
    return result


if __name__ == "__main__":
    main()
