"""Shared fixtures: real data location, free ports, a real redis-server."""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from tests.loopback import free_port, wait_for_port

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = (REPO / ".." / "shared" / "data").resolve()
GARDENS_POINT = SHARED_DATA / "gardens_point"


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    from tests.figures import FIGURES

    if FIGURES:
        terminalreporter.section("figures (measured, not asserted)")
        for line in FIGURES:
            terminalreporter.write_line(line)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


@pytest.fixture(scope="session")
def gardens_point_dir() -> Path:
    """The real Gardens Point subset; tests skip only when it is absent."""
    if not (GARDENS_POINT / "poses.csv").is_file():
        pytest.skip(f"real data not present at {GARDENS_POINT}")
    return GARDENS_POINT


@pytest.fixture(scope="session")
def gardens_point_bundle(gardens_point_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Gardens Point imported into a bundle (images and tables, no features)."""
    from app.storage.importers import import_gardens_point

    out = tmp_path_factory.mktemp("gp") / "gardens_point"
    import_gardens_point(gardens_point_dir, out)
    return out


class RedisServer:
    """A real redis-server on a free loopback port, restartable (for persistence tests).

    ``appendfsync`` is Redis's default ``everysec``: a SIGKILL may lose the last ~2 s of
    writes (Redis postpones the AOF write while a slow fsync runs); a test that kills it
    right after writing and expects them back asks for ``always``."""

    def __init__(self, workdir: Path, appendfsync: str = "everysec") -> None:
        self.workdir = workdir
        self.appendfsync = appendfsync
        self.port = free_port()
        self.proc: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def start(self) -> None:
        binary = shutil.which("redis-server")
        assert binary, "redis-server not installed"
        self.proc = subprocess.Popen(
            [binary, "--port", str(self.port), "--bind", "127.0.0.1", "--dir", str(self.workdir),
             "--save", "", "--appendonly", "yes", "--appendfsync", self.appendfsync,
             "--protected-mode", "no"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        wait_for_port(self.port, 20, self.proc)

    def stop(self) -> None:
        if self.proc is not None:
            self.proc.terminate()
            self.proc.wait(10)
            self.proc = None


@pytest.fixture(scope="session")
def redis_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RedisServer]:
    if shutil.which("redis-server") is None:
        if os.environ.get("CI"):
            pytest.fail("redis-server missing in CI: .ci/run must install it")
        pytest.skip("redis-server not installed (CI installs it)")
    server = RedisServer(tmp_path_factory.mktemp("redis"))
    server.start()
    yield server
    server.stop()


@pytest.fixture(scope="session")
def gardens_point_features(
    gardens_point_bundle: Path, tmp_path_factory: pytest.TempPathFactory
) -> Path:
    """Gardens Point with features and indexes (XFeat over 360 images), built once.

    Read-only for tests: copy it before changing anything.
    """
    from app.pipeline.mapbuild import build_map

    out = tmp_path_factory.mktemp("gpfeat") / "gardens_point"
    shutil.copytree(gardens_point_bundle, out)
    build_map(out, progress=False)
    return out


@pytest.fixture(scope="session")
def gardens_point_held_out(
    gardens_point_features: Path, tmp_path_factory: pytest.TempPathFactory
) -> Callable[[str], Path]:
    """``get(q)``: a copy of the built map with only ``q`` in the query role, cached.

    The copy relearns the VLAD vocabulary and PCA without q (features are reused), so
    q is held out of everything the map learned. Read-only for tests.
    """
    from dataclasses import replace

    from app.pipeline.mapbuild import build_map
    from app.storage.bundle import open_bundle

    made: dict[str, Path] = {}

    def get(query: str) -> Path:
        if query not in made:
            out = tmp_path_factory.mktemp(f"gp_heldout_{query}") / "gp"
            shutil.copytree(gardens_point_features, out)
            bundle = open_bundle(out)
            roles = tuple(replace(t, role="query" if t.name == query else "database")
                          for t in bundle.manifest.traversals)  # fmt: skip
            bundle.update_manifest(traversals=roles)
            summary = build_map(out, progress=False)
            assert sum(summary["extracted"].values()) == 0 and summary["index"] == "built"
            made[query] = out
        return made[query]

    return get


@pytest.fixture(scope="session")
def gardens_point_map(
    gardens_point_dir: Path,
    request: pytest.FixtureRequest,
    tmp_path_factory: pytest.TempPathFactory,
) -> Path:
    """Gardens Point with features, indexes and one error-model version: a servable map.

    Built once per test session (features reused, then the cross-validation); tests
    that change the map copy it first. ``CREDLOC_TEST_GP_MAP=<dir>`` uses one built
    before (a copy of this fixture's output), for quicker local runs.
    """
    if prebuilt := os.environ.get("CREDLOC_TEST_GP_MAP"):
        return Path(prebuilt)
    from app.pipeline.modelbuild import build_error_models

    out = tmp_path_factory.mktemp("gpmap") / "gardens_point"
    shutil.copytree(request.getfixturevalue("gardens_point_features"), out)
    build_error_models(out, self_check=False)
    return out


@pytest.fixture(scope="session")
def sim_tiny_map(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The simulator's ``tiny`` preset, built and with error models (no shared data needed).

    ``CREDLOC_TEST_TINY_MAP=<dir>`` uses one built before (``tests/build_tiny_map.py``)
    instead, for quicker local runs; read-only like this one."""
    if prebuilt := os.environ.get("CREDLOC_TEST_TINY_MAP"):
        return Path(prebuilt)
    from app.pipeline.mapbuild import build_map
    from app.pipeline.modelbuild import build_error_models
    from app.sim.presets import simulate_bundle

    out = tmp_path_factory.mktemp("simtiny") / "tiny"
    simulate_bundle("tiny", out, seed=0, progress=False, workers=1)
    build_map(out, progress=False)
    build_error_models(out, self_check=False)
    return out


@pytest.fixture(scope="session")
def sim_tiny_drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One more drive of the ``tiny`` world (``sunny_2``) as a folder of the ``import csv``
    layout: what an operator hands to ``credloc add-traversal``."""
    from dataclasses import replace

    from app.sim.presets import SIM_PRESETS, simulate_bundle
    from app.sim.traversal import TraversalSpec
    from tests.helpers import export_traversal

    tiny = SIM_PRESETS["tiny"]
    plus = replace(tiny, traversals=tiny.traversals + (TraversalSpec("sunny_2", "sunny"),))
    sim = tmp_path_factory.mktemp("simtinyplus") / "tiny_plus"
    simulate_bundle(plus, sim, seed=0, progress=False, workers=1)
    return export_traversal(sim, "sunny_2", tmp_path_factory.mktemp("drive") / "sunny_2")
