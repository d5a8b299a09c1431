"""The console's test map (a few dozen frames, not the demo map), a real uvicorn
serving it, and Debian's chromium driven by Playwright."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.api.console.report import FIGURES
from tests.loopback import free_port, wait_for_port

TOKEN = "console-test-token"


class _Figures:
    def pytest_terminal_summary(self, terminalreporter: Any) -> None:
        if not FIGURES:
            return
        terminalreporter.section("console figures (measured, not asserted)")
        for line in FIGURES:
            terminalreporter.write_line(line)


@pytest.fixture(scope="session", autouse=True)
def _report_figures(request: pytest.FixtureRequest) -> None:
    if not request.config.pluginmanager.has_plugin("credloc-console-figures"):
        request.config.pluginmanager.register(_Figures(), "credloc-console-figures")


CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--disable-component-update", "--no-first-run", "--disable-default-apps",
    "--disable-sync", "--metrics-recording-only", "--no-default-browser-check",
]  # fmt: skip


def wait_until(page: Any, expression: str, timeout_s: float = 60.0) -> Any:
    """Poll ``expression`` with page.evaluate until truthy (the pages' CSP forbids the
    string eval behind wait_for_function)."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = page.evaluate(
            f"(() => {{ try {{ return {expression}; }} catch (e) {{ return null; }} }})()"
        )
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"{expression} stayed falsy for {timeout_s} s")
        page.wait_for_timeout(100)


def build_console_map(out: Path, frames: int = 24) -> Path:
    """Three database traversals (two sunny, one night) and a sunny query of ``frames``
    each on the tiny loop: enough for the self-check and its reliability diagram."""
    from app.pipeline.mapbuild import build_map
    from app.pipeline.modelbuild import build_error_models
    from app.sim.presets import TINY_ROUTE, SimPreset, simulate_bundle
    from app.sim.traversal import TraversalSpec

    specs = (TraversalSpec("sunny_1", "sunny"), TraversalSpec("sunny_2", "sunny"),
             TraversalSpec("night_1", "night"), TraversalSpec("q_sunny", "sunny", role="query"))  # fmt: skip
    simulate_bundle(SimPreset("console", TINY_ROUTE, specs, max_frames=frames), out, seed=0,
                    progress=False, workers=1)  # fmt: skip
    build_map(out, progress=False)
    build_error_models(out)
    return out


@pytest.fixture(scope="session")
def console_map(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Built once per test session; read-only for tests. ``CREDLOC_TEST_CONSOLE_MAP``
    names one already built by :func:`build_console_map` (to iterate on the pages)."""
    prebuilt = os.environ.get("CREDLOC_TEST_CONSOLE_MAP")
    if prebuilt:
        return Path(prebuilt)
    return build_console_map(tmp_path_factory.mktemp("console") / "map")


class Server:
    def __init__(self, map_dir: Path, env: dict[str, str] | None = None) -> None:
        self.port = free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        full = dict(
            os.environ, CREDLOC_MAP_DIR=str(map_dir), CREDLOC_ADMIN_TOKEN=TOKEN, **(env or {})
        )
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "serve", "--host", "127.0.0.1", "--port", str(self.port)],
            env=full, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT,
        )  # fmt: skip
        wait_for_port(self.port, timeout=120, proc=self.proc)

    def stop(self) -> None:
        self.proc.terminate()
        self.proc.wait(30)


@pytest.fixture(scope="module")
def server(console_map: Path) -> Iterator[Server]:
    s = Server(console_map)
    yield s
    s.stop()


@pytest.fixture(scope="module")
def browser(tmp_path_factory: pytest.TempPathFactory) -> Iterator[object]:
    """A persistent chromium context in a fresh user-data dir (no downloaded browser)."""
    if not CHROMIUM.is_file():
        if os.environ.get("CI"):
            pytest.fail("chromium missing in CI: .ci/run must install it")
        pytest.skip("Debian's chromium is not installed (CI installs it)")
    from playwright.sync_api import sync_playwright

    profile = tmp_path_factory.mktemp("chromium-profile")
    with sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(
            str(profile), executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS,
            viewport={"width": 1280, "height": 800}, service_workers="block",
        )  # fmt: skip
        try:
            yield ctx
        finally:
            ctx.close()
    shutil.rmtree(profile, ignore_errors=True)
