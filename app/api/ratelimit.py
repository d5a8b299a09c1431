"""Per-client rate limits: a token bucket per client, per replica; over it, HTTP answers
429 with ``Retry-After`` and a WebSocket frame gets a ``rate_limited`` error reply.

A client is its API key (the ``X-API-Key`` header, hashed; a fleet behind one egress
address gets a budget per vehicle) or else its address. The address is the peer's,
unless the peer is a trusted proxy (``trusted_proxies``): then it is the right-most
address in ``X-Forwarded-For`` that is not itself a trusted proxy, so a client cannot
choose its own key by sending that header. API keys are not authenticated here: a
client can rotate them, so a deployment exposed to hostile clients keys by address
(``key = "ip"``) or puts an authenticating proxy in front.
"""

from __future__ import annotations

import hashlib
import ipaddress
import json
import math
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

from starlette.types import ASGIApp, Receive, Scope, Send

from app.api.errors import error_body

EXEMPT = ("/healthz", "/readyz", "/metrics")  # probes and scrapes are never limited
EXEMPT_PREFIXES = ("/ui",)  # the console's static files (its API calls are counted)
MAX_CLIENTS = 100_000  # buckets kept (least recently seen dropped first)


@dataclass(frozen=True, slots=True)
class Limit:
    per_s: float  # sustained rate; 0 turns limiting off
    burst: int  # bucket size
    key: str = "api_key_or_ip"  # or "ip"
    api_key_header: str = "x-api-key"
    trusted_proxies: tuple[str, ...] = ()


class RateLimiter:
    def __init__(self, limit: Limit, clock: Callable[[], float] = time.monotonic) -> None:
        self.limit = limit
        self._clock = clock
        self._buckets: OrderedDict[str, tuple[float, float]] = OrderedDict()
        self._trusted = [ipaddress.ip_network(p, strict=False) for p in limit.trusted_proxies]

    @property
    def enabled(self) -> bool:
        return self.limit.per_s > 0

    def take(self, client: str) -> float:
        """Spend one token of ``client``'s bucket: 0.0 if allowed, else the seconds until
        one is back (the Retry-After)."""
        now = self._clock()
        tokens, seen = self._buckets.pop(client, (float(self.limit.burst), now))
        tokens = min(float(self.limit.burst), tokens + (now - seen) * self.limit.per_s)
        wait = 0.0 if tokens >= 1.0 else (1.0 - tokens) / self.limit.per_s
        self._buckets[client] = (tokens - 1.0 if wait == 0.0 else tokens, now)
        while len(self._buckets) > MAX_CLIENTS:
            self._buckets.popitem(last=False)
        return wait

    def client_of(self, peer: str | None, headers: Iterable[tuple[bytes, bytes]]) -> str:
        h = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in headers}
        api_key = h.get(self.limit.api_key_header)
        if self.limit.key == "api_key_or_ip" and api_key:
            return "key:" + hashlib.sha256(api_key.encode()).hexdigest()[:24]
        return "ip:" + self._address(peer, h.get("x-forwarded-for"))

    def _address(self, peer: str | None, forwarded: str | None) -> str:
        address = peer or "unknown"
        if forwarded is None or not self._is_trusted(address):
            return address
        for hop in reversed([a.strip() for a in forwarded.split(",") if a.strip()]):
            address = hop
            if not self._is_trusted(hop):
                break
        return address

    def _is_trusted(self, address: str) -> bool:
        try:
            ip = ipaddress.ip_address(address)
        except ValueError:
            return False
        return any(ip in net for net in self._trusted)


def retry_after(wait_s: float) -> int:
    return max(1, math.ceil(wait_s))


def limited_body(limit: Limit, wait_s: float) -> dict[str, Any]:
    return error_body(
        "rate_limited",
        f"over {limit.per_s:g} requests/s (burst {limit.burst}) for this client; retry in "
        f"{retry_after(wait_s)} s",
        {"limit_per_s": limit.per_s, "burst": limit.burst, "retry_after_s": retry_after(wait_s)},
    )


class RateLimitMiddleware:
    """HTTP requests spend a token each (WebSocket frames are counted by the stream)."""

    def __init__(self, app: ASGIApp, limiter: RateLimiter) -> None:
        self.app, self.limiter = app, limiter

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        # lifespan and websocket scopes pass through (a lifespan scope has no path)
        path = scope.get("path", "")
        if (
            scope["type"] != "http"
            or not self.limiter.enabled
            or path in EXEMPT
            or path.startswith(EXEMPT_PREFIXES)
        ):
            await self.app(scope, receive, send)
            return
        peer = scope["client"][0] if scope.get("client") else None
        wait = self.limiter.take(self.limiter.client_of(peer, scope.get("headers", [])))
        if wait == 0.0:
            await self.app(scope, receive, send)
            return
        body = json.dumps(limited_body(self.limiter.limit, wait)).encode()
        await send({"type": "http.response.start", "status": 429,
                    "headers": [(b"content-type", b"application/json"),
                                (b"retry-after", str(retry_after(wait)).encode()),
                                (b"content-length", str(len(body)).encode())]})  # fmt: skip
        await send({"type": "http.response.body", "body": body})
