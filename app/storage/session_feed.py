"""Live feed of sessions' committed updates: the sessions service publishes each one,
server-sent-event streams subscribe per session.

``memory``: in-process (one replica). ``redis://``: Redis pub/sub on channel
``credloc:session-events:<id>``, so a stream on any replica sees updates committed on
every other. The feed is a notification, not the record: a subscriber that falls
behind (its queue full) or reconnects reads the gap from the session's history, which
is stored with the session.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import threading
from collections.abc import AsyncIterator
from typing import Any, Protocol

from app.storage.session_records import json_text

log = logging.getLogger("credloc.feed")
CHANNEL = "credloc:session-events:"
QUEUE = 256  # events buffered per subscriber before it is told to re-read history
GAP: dict[str, Any] = {"gap": True}  # queued when events were dropped


class SessionFeed(Protocol):
    def publish(self, session_id: str, event: dict[str, Any]) -> None:
        """Announce a committed update (called from worker threads; never raises)."""

    def subscribe(
        self, session_id: str
    ) -> contextlib.AbstractAsyncContextManager[asyncio.Queue[dict[str, Any]]]:
        """A queue of the session's events from now on (``GAP`` after a drop)."""

    def close(self) -> None: ...


class _Subscriber:
    def __init__(self) -> None:
        self.loop = asyncio.get_running_loop()
        self.queue: asyncio.Queue[dict[str, Any]] = asyncio.Queue(QUEUE)
        self.dropped = False

    def offer(self, event: dict[str, Any]) -> None:  # on the subscriber's loop
        if self.dropped:
            return
        try:
            self.queue.put_nowait(event)
        except asyncio.QueueFull:
            self.dropped = True
            with contextlib.suppress(asyncio.QueueEmpty):
                self.queue.get_nowait()
            self.queue.put_nowait(GAP)

    def deliver(self, event: dict[str, Any]) -> None:  # from any thread
        with contextlib.suppress(RuntimeError):  # loop closed: the stream is gone
            self.loop.call_soon_threadsafe(self.offer, event)


class MemoryFeed:
    """In-process fan-out (the memory session store's feed)."""

    def __init__(self) -> None:
        self._subs: dict[str, set[_Subscriber]] = {}
        self._lock = threading.Lock()

    def publish(self, session_id: str, event: dict[str, Any]) -> None:
        with self._lock:
            subs = list(self._subs.get(session_id, ()))
        for s in subs:
            s.deliver(event)

    @contextlib.asynccontextmanager
    async def subscribe(self, session_id: str) -> AsyncIterator[asyncio.Queue[dict[str, Any]]]:
        sub = _Subscriber()
        with self._lock:
            self._subs.setdefault(session_id, set()).add(sub)
        try:
            yield sub.queue
        finally:
            with self._lock:
                left = self._subs.get(session_id, set())
                left.discard(sub)
                if not left:
                    self._subs.pop(session_id, None)

    def close(self) -> None:
        with self._lock:
            self._subs.clear()


class RedisFeed:
    """Redis pub/sub: PUBLISH from the committing replica, one subscription per stream."""

    def __init__(self, url: str, timeout_s: float = 2.0) -> None:
        import redis

        self.url = url
        self._pub = redis.Redis.from_url(url, socket_timeout=timeout_s,
                                         socket_connect_timeout=timeout_s, retry=None)  # fmt: skip

    def message(self, session_id: str, event: dict[str, Any]) -> tuple[str, str]:
        """The channel and message :meth:`publish` sends (a Redis session store on the
        same server publishes it with the commit instead)."""
        return CHANNEL + session_id, json_text(event)

    def publish(self, session_id: str, event: dict[str, Any]) -> None:
        try:
            self._pub.publish(*self.message(session_id, event))
        except Exception as exc:  # the update is committed; streams catch up from history
            log.warning("session feed publish failed for %s: %s", session_id, exc)

    @contextlib.asynccontextmanager
    async def subscribe(self, session_id: str) -> AsyncIterator[asyncio.Queue[dict[str, Any]]]:
        import redis.asyncio as aredis

        client = aredis.Redis.from_url(self.url, socket_connect_timeout=2.0)
        pubsub = client.pubsub(ignore_subscribe_messages=True)
        await pubsub.subscribe(CHANNEL + session_id)
        sub = _Subscriber()

        async def pump() -> None:
            async for msg in pubsub.listen():
                if msg.get("type") == "message":
                    sub.offer(json.loads(msg["data"]))

        task = asyncio.create_task(pump())
        try:
            yield sub.queue
        finally:
            task.cancel()
            with contextlib.suppress(BaseException):
                await task
            with contextlib.suppress(Exception):
                await pubsub.aclose()
                await client.aclose()

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._pub.close()


def make_session_feed(url: str) -> MemoryFeed | RedisFeed:
    """The feed beside a session store: ``memory`` or the store's Redis URL."""
    return MemoryFeed() if url == "memory" else RedisFeed(url)
