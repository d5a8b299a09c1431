"""The web console: static files in ``app/api/ui/`` served at ``/ui`` (no build step,
nothing fetched from elsewhere: the pages' Content-Security-Policy allows only this
origin). The pages read the public API; admin actions send the token the operator
types in, which is kept in the tab's sessionStorage only."""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import FileResponse, RedirectResponse
from starlette.staticfiles import StaticFiles
from starlette.types import Message, Receive, Scope, Send

UI_DIR = Path(__file__).resolve().parents[1] / "ui"
CSP = (
    "default-src 'self'; img-src 'self' blob: data:; style-src 'self' 'unsafe-inline'; "
    "script-src 'self'; connect-src 'self'; font-src 'self'; object-src 'none'; "
    "frame-ancestors 'none'; base-uri 'self'"
)
HEADERS = {"Content-Security-Policy": CSP, "X-Content-Type-Options": "nosniff"}


class ConsoleFiles(StaticFiles):
    """StaticFiles with the console's security headers on every answer."""

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        async def with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                message.setdefault("headers", [])
                message["headers"] = [*message["headers"],
                                      *((k.lower().encode(), v.encode()) for k, v in HEADERS.items())]  # fmt: skip
            await send(message)

        await super().__call__(scope, receive, with_headers)


def install_ui(app: FastAPI) -> None:
    """Serve the console at /ui (and send / there)."""

    @app.api_route("/ui", methods=["GET", "HEAD"], include_in_schema=False)
    async def console() -> FileResponse:
        return FileResponse(UI_DIR / "index.html", media_type="text/html", headers=HEADERS)

    @app.get("/", include_in_schema=False)
    async def root() -> RedirectResponse:
        return RedirectResponse("/ui")

    app.mount("/ui", ConsoleFiles(directory=UI_DIR, html=True), name="ui")
