"""Screenshots of every console page at 1280x800 and the localize page's first render,
on a served map (the demo map by default), in Debian's chromium.

    .venv/bin/python bench/console.py [--map models/demo] [--out docs/img] [--runs 5]

Starts its own ``credloc serve`` on a free loopback port (or uses ``--url``), prints a
table: first render (navigation start -> tracks drawn), localize (click -> regions
drawn) and each page's weight. ``make screenshots`` runs it.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.api.console.conftest import CHROMIUM, CHROMIUM_ARGS, wait_until  # noqa: E402
from tests.loopback import free_port, wait_for_port  # noqa: E402

UI = REPO / "app" / "api" / "ui"
TOKEN = "screenshots"


def page_weight(html: Path) -> int:
    text = html.read_text()
    assets = re.findall(r'(?:src|href)="/ui/([^"]+\.(?:js|css))"', text)
    return len(text.encode()) + sum((UI / a).stat().st_size for a in assets)


def serve(map_dir: Path) -> tuple[subprocess.Popen[bytes], str]:
    port = free_port()
    env = dict(os.environ, CREDLOC_MAP_DIR=str(map_dir), CREDLOC_ADMIN_TOKEN=TOKEN)
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--host", "127.0.0.1",
                             "--port", str(port)], env=env, cwd=REPO)  # fmt: skip
    wait_for_port(port, timeout=300, proc=proc)
    return proc, f"http://127.0.0.1:{port}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--map", type=Path, default=REPO / "models" / "demo")
    ap.add_argument("--url", help="a running credloc instead of starting one")
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "img")
    ap.add_argument("--runs", type=int, default=5, help="first-render measurements")
    ap.add_argument(
        "--replay-s", type=float, default=25.0, help="seconds of replay before the shot"
    )
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    proc, base = (None, args.url) if args.url else serve(args.map)
    args.out.mkdir(parents=True, exist_ok=True)
    renders, drawn = [], []
    try:
        with sync_playwright() as p:
            ctx = p.chromium.launch_persistent_context(
                tempfile.mkdtemp(prefix="credloc-shots-"), executable_path=str(CHROMIUM),
                headless=True, args=CHROMIUM_ARGS, viewport={"width": 1280, "height": 800},
            )  # fmt: skip
            page = ctx.new_page()
            for _ in range(args.runs):
                page.goto(f"{base}/ui")
                wait_until(page, "window.credloc && credloc.firstRenderMs !== undefined")
                renders.append(page.evaluate("credloc.firstRenderMs"))
            for _ in range(args.runs):
                t0 = time.perf_counter()
                page.click("#sample")
                wait_until(
                    page, "credloc.drawn && credloc.drawn.fix && credloc.drawnMatches !== undefined"
                )
                drawn.append((time.perf_counter() - t0) * 1000.0)
                page.evaluate("credloc.drawnMatches = undefined")
            page.screenshot(path=str(args.out / "console-localize.png"))
            if (UI / "sessions.html").is_file():
                page.goto(f"{base}/ui/sessions.html")
                wait_until(page, "window.credloc && credloc.sessionsReady")
                page.click("#replay")
                page.wait_for_timeout(args.replay_s * 1000)
                page.screenshot(path=str(args.out / "console-sessions.png"))
            page.goto(f"{base}/ui/models.html")
            wait_until(page, "window.credloc && credloc.modelsShown")
            page.screenshot(path=str(args.out / "console-models.png"))
            page.goto(f"{base}/ui/health.html")
            wait_until(page, "window.credloc && credloc.healthShown")
            page.wait_for_timeout(11000)  # two metric polls: a rate
            page.screenshot(path=str(args.out / "console-health.png"))
            ctx.close()
    finally:
        if proc is not None:
            proc.terminate()
            proc.wait(30)
    load = os.getloadavg()[0]
    print(f"| console ({args.map.name}, load {load:.1f}) | p50 | max |")
    print("|---|---:|---:|")
    print(f"| first render of /ui (navigation -> tracks drawn), {len(renders)} loads | "
          f"{statistics.median(renders):.0f} ms | {max(renders):.0f} ms |")  # fmt: skip
    print(f"| localize a query image (click -> fix, regions and matches drawn), {len(drawn)} | "
          f"{statistics.median(drawn):.0f} ms | {max(drawn):.0f} ms |")  # fmt: skip
    for html in sorted(UI.glob("*.html")):
        print(
            f"| page weight {html.name} (HTML + JS + CSS) | {page_weight(html) / 1024:.0f} KB | |"
        )
    print(f"screenshots in {args.out}")


if __name__ == "__main__":
    main()
