"""Fault injection for session-store tests: a loopback TCP proxy in front of Redis that
cuts a connection at a chosen point of a commit.

``RedisCutter(redis_port)`` listens on its own port; point a store at ``cutter.url``.
``cut_after_exec()`` arms it: the next commit a client sends (an ``EXEC``, or an
``EVAL``: the session store commits with a script) is passed to Redis, which runs
it, and the connection is then closed without passing the reply back (the commit
landed, its reply is lost). ``cut_before_exec()`` closes it instead of passing the
commit on (it never ran). ``refuse(seconds)`` answers new connections by
closing them for a while (Redis cannot be asked whether a commit landed).
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable

# RESP encodings of the commit commands, as redis-py sends them
COMMITS = (b"$4\r\nEXEC\r\n", b"$4\r\nEVAL\r\n")
TAIL = max(map(len, COMMITS))


class RedisCutter:
    def __init__(self, redis_port: int) -> None:
        self.redis_port = redis_port
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.port = self._listener.getsockname()[1]
        self._mode: str | None = None  # "after" | "before" | None
        self._then: Callable[[], None] | None = None
        self._refuse_until = 0.0
        self._lock = threading.Lock()
        self.cuts = 0
        self._closing = False
        threading.Thread(target=self._accept, daemon=True).start()

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def cut_after_exec(self, then: Callable[[], None] | None = None) -> None:
        """``then``: run once the commit has run, before the connection is closed (e.g.
        another replica's write landing on top of it)."""
        self._mode, self._then = "after", then

    def cut_before_exec(self) -> None:
        self._mode = "before"

    def refuse(self, seconds: float) -> None:
        self._refuse_until = time.monotonic() + seconds

    def close(self) -> None:
        self._closing = True
        self._listener.close()

    def _accept(self) -> None:
        while not self._closing:
            try:
                client, _ = self._listener.accept()
            except OSError:
                return
            if time.monotonic() < self._refuse_until:
                client.close()
                continue
            upstream = socket.create_connection(("127.0.0.1", self.redis_port))
            args = (client, upstream, {"muted": False})
            threading.Thread(target=self._to_redis, args=args, daemon=True).start()
            threading.Thread(target=self._to_client, args=args, daemon=True).start()

    def _take(self) -> str | None:
        with self._lock:
            mode, self._mode = self._mode, None
            if mode is not None:
                self.cuts += 1
            return mode

    def _to_redis(self, client: socket.socket, upstream: socket.socket, state: dict) -> None:
        tail = b""
        try:
            while data := client.recv(65536):
                seen = any(c in tail + data for c in COMMITS)
                tail = data[-TAIL:]
                mode = self._take() if seen and self._mode is not None else None
                if mode == "before":
                    break
                if mode == "after":  # nothing from here on reaches the client
                    state["muted"], state["then"], self._then = True, self._then, None
                upstream.sendall(data)
                if mode == "after":
                    # the rest of the command (a script's commit spans TCP segments) for
                    # 0.2 s: Redis runs it, its reply is dropped
                    _forward_for(client, upstream, 0.2)
                    break
        except OSError:
            pass
        _close(client, upstream)

    def _to_client(self, client: socket.socket, upstream: socket.socket, state: dict) -> None:
        try:
            while data := upstream.recv(65536):
                if state["muted"]:  # the commit's reply: it ran
                    if state.get("then") is not None:
                        state["then"]()
                    break
                client.sendall(data)
        except OSError:
            pass
        _close(client, upstream)


def _forward_for(client: socket.socket, upstream: socket.socket, seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while (left := deadline - time.monotonic()) > 0:
        client.settimeout(left)
        try:
            data = client.recv(65536)
        except TimeoutError:
            return
        if not data:
            return
        upstream.sendall(data)


def _close(*socks: socket.socket) -> None:
    for s in socks:
        try:
            s.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        s.close()


def at_once(n: int, fn):  # type: ignore[no-untyped-def]
    """``[fn(0), ..., fn(n - 1)]``, each in its own thread, released together (a barrier)."""
    barrier = threading.Barrier(n)
    out: list = [None] * n

    def run(j: int) -> None:
        barrier.wait()
        out[j] = fn(j)

    threads = [threading.Thread(target=run, args=(j,)) for j in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return out
