"""Batch work on Dask: the same records and models embedded, on a real cluster, after a
worker is killed, and as the single-machine cross-validation computes them.

The cluster is real: a ``dask scheduler`` and two ``dask worker`` processes on
loopback, driven by the real CLI (``--scheduler``), no mocks.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from app.pipeline.cluster import BatchCluster, Task, task_key
from app.pipeline.crossval import QueryRun, pair_run
from app.pipeline.modelbuild import Workspace
from app.pipeline.pairs import plan_pairs, row_chunks
from app.storage.bundle import open_bundle
from app.storage.model_versions import ErrorModelStore
from tests.loopback import free_port, wait_for_port

pytestmark = pytest.mark.slow

RUN_FIELDS = ("status", "n_kpm", "fix_xy", "match_traversal", "match_heading", "true_xy")


def credloc(*args: str, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "app.cli", *args], capture_output=True, text=True, timeout=timeout
    )


def pair_files(bundle_dir: Path) -> dict[str, QueryRun]:
    """Every pair run of the bundle's records, by file name."""
    return {p.name: QueryRun.load(p) for p in sorted(bundle_dir.glob("records/*/pair__*.npz"))}


def assert_runs_equal(a: QueryRun, b: QueryRun) -> None:
    for name in RUN_FIELDS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def current_models(bundle_dir: Path) -> dict[str, dict]:
    """The CURRENT version's files, fitting timestamps dropped (all else must match)."""
    store = ErrorModelStore(bundle_dir / "error_models")
    version = store.current()
    assert version is not None
    out = {}
    for path in sorted(store.path(version).glob("*.json")):
        if path.name != "meta.json":
            d = json.loads(path.read_text())
            d.pop("fitted_at", None)
            out[path.name] = d
    return out


@pytest.fixture
def tiny(sim_tiny_map: Path, tmp_path: Path) -> Path:
    """A copy of the built tiny map with no records (every pair computed again)."""
    out = tmp_path / "tiny"
    shutil.copytree(sim_tiny_map, out, ignore=shutil.ignore_patterns("records"))
    return out


def test_row_chunks_cover_the_strided_rows_once() -> None:
    for n, stride, size in [(6, 1, 2), (7, 2, 3), (1, 1, 256), (10, 3, 1)]:
        rows = np.concatenate([np.arange(*r) for r in row_chunks(n, stride, size)])
        np.testing.assert_array_equal(rows, np.arange(0, n, stride))


def test_embedded_records_equal_the_single_machine_cross_validation(
    sim_tiny_map: Path, tmp_path: Path
) -> None:
    """n_kpm (and every other field) per pair and image, against today's sequential path:
    one localizer holding every database traversal, two threads, pair_run."""
    bundle = open_bundle(sim_tiny_map)
    db = bundle.traversal_names("database")
    ws = Workspace.open(bundle, db)
    embedded = pair_files(sim_tiny_map)
    assert len(embedded) == len(db) * (len(db) - 1)
    for q in db:
        for m in db:
            if q != m:
                run = pair_run(ws.localizer, tmp_path, q, m, workers=2)
                path = next(p for p in tmp_path.glob(f"pair__{q}__{m}__*.npz"))
                assert_runs_equal(run, embedded[path.name])
                assert run.n_kpm.max() > 24  # the pair has real fixes, not all no-fix


@pytest.fixture(scope="module")
def embedded() -> Iterator[BatchCluster]:
    """One embedded LocalCluster for the tests below (its start costs seconds)."""
    with BatchCluster(n_workers=2) as cluster:
        yield cluster


def test_chunked_pairs_join_to_the_same_runs_and_resume(
    tiny: Path, sim_tiny_map: Path, embedded: BatchCluster
) -> None:
    bundle = open_bundle(tiny)
    db = bundle.traversal_names("database")
    ws = Workspace.open(bundle, db)
    pairs = [(q, m) for q in db for m in db if q != m]
    plans = plan_pairs(bundle, pairs, ws.cache_dir, chunk_rows=4)
    assert all(len(p.chunks) == 2 for p in plans)  # 6 frames in chunks of 4: two chunks
    # one chunk of the first pair done before (a killed build): it is not run again
    from app.pipeline.pairs import compute_pairs, localize_pair_rows, pair_tasks, task_config

    first = plans[0]
    tasks, _ = pair_tasks(bundle, [first], task_config(), ws.key)
    localize_pair_rows(*tasks[0].args)
    counts = compute_pairs(embedded, bundle, pairs, ws.cache_dir, ws.key, chunk_rows=4)
    assert counts == {"pairs": 2, "tasks": 3, "cached_chunks": 1}
    assert not list(ws.cache_dir.glob("chunks/*.npz"))  # joined and removed
    reference = pair_files(sim_tiny_map)
    for name, run in pair_files(tiny).items():
        assert_runs_equal(run, reference[name])


def test_a_failing_task_stops_the_batch_with_its_name(embedded: BatchCluster) -> None:
    tasks = [Task(task_key("t", i), _fails_on_two, (i,), f"item {i}") for i in range(4)]
    with pytest.raises(Exception, match="item 2") as failed:
        embedded.run(tasks)
    assert "two is broken" in str(failed.value)


def _fails_on_two(i: int) -> int:
    if i == 2:
        raise ValueError("two is broken")
    return i


# -- a real cluster ---------------------------------------------------------------------
class DaskCluster:
    """``dask scheduler`` and ``dask worker`` subprocesses on loopback."""

    def __init__(self, workdir: Path) -> None:
        self.workdir = workdir
        self.port = free_port()
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}

    @property
    def address(self) -> str:
        return f"tcp://127.0.0.1:{self.port}"

    def _spawn(self, name: str, args: list[str]) -> None:
        log = (self.workdir / f"{name}.log").open("wb")
        self.procs[name] = subprocess.Popen(
            [sys.executable, "-m", "distributed.cli.dask_" + args[0], *args[1:]],
            stdout=log, stderr=subprocess.STDOUT, env=self.env, start_new_session=True,
        )  # fmt: skip

    def start(self, n_workers: int = 2) -> None:
        self._spawn("scheduler", ["scheduler", "--host", "127.0.0.1", "--port", str(self.port),
                                  "--no-dashboard"])  # fmt: skip
        wait_for_port(self.port, 60, self.procs["scheduler"])
        for i in range(n_workers):
            self._spawn(f"worker{i}", ["worker", self.address, "--nthreads", "1",
                                       "--name", f"worker{i}", "--no-dashboard",
                                       "--local-directory", str(self.workdir / f"w{i}")])  # fmt: skip
        from distributed import Client

        with Client(self.address, timeout=60) as client:
            client.wait_for_workers(n_workers, timeout=120)

    def kill(self, name: str) -> None:
        """SIGKILL a worker: its nanny and the worker process (one session)."""
        os.killpg(self.procs[name].pid, signal.SIGKILL)
        self.procs[name].wait(10)

    def stop(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
        for proc in self.procs.values():
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)


@pytest.fixture
def dask_cluster(tmp_path: Path) -> Iterator[DaskCluster]:
    cluster = DaskCluster(tmp_path / "dask")
    cluster.workdir.mkdir()
    cluster.start(2)
    yield cluster
    cluster.stop()


def _kill_when_busy(cluster: DaskCluster, victim: str, build: subprocess.Popen[str]) -> bool:
    """SIGKILL ``victim`` as soon as it is running one of the build's tasks."""
    from distributed import Client

    with Client(cluster.address, timeout=30) as client:
        deadline = time.monotonic() + 300
        while build.poll() is None and time.monotonic() < deadline:
            info = client.scheduler_info(n_workers=-1)["workers"]
            busy = {w["name"]: addr for addr, w in info.items()}
            processing = client.processing()
            if victim in busy and any(
                str(k).startswith("credloc-pair") for k in processing.get(busy[victim], ())
            ):
                cluster.kill(victim)
                return True
            time.sleep(0.05)
    return False


def images_only(bundle_dir: Path, out: Path) -> Path:
    """A copy of a bundle as ``credloc import`` leaves it: manifest, tables, images."""
    out.mkdir(parents=True)
    shutil.copy(bundle_dir / "manifest.json", out / "manifest.json")
    for t in open_bundle(bundle_dir).traversal_names():
        shutil.copytree(bundle_dir / "traversals" / t / "images", out / "traversals" / t / "images")
        shutil.copy(
            bundle_dir / "traversals" / t / "images.csv", out / "traversals" / t / "images.csv"
        )
    open_bundle(out).update_manifest(stages={}, feature_preset=None)
    return out


def assert_same_map(a: Path, b: Path) -> None:
    """Every traversal's local features (record by record) and global descriptors equal."""
    ba, bb = open_bundle(a), open_bundle(b)
    assert ba.traversal_names() == bb.traversal_names()
    for t in ba.traversal_names():
        np.testing.assert_array_equal(np.load(ba.global_path(t)), np.load(bb.global_path(t)))
        with ba.feature_store(t) as fa, bb.feature_store(t) as fb:
            assert len(fa) == len(fb) == len(ba.table(t))
            for row in range(len(fa)):
                x, y = fa.read(row), fb.read(row)
                np.testing.assert_array_equal(x.keypoints, y.keypoints)
                np.testing.assert_array_equal(x.descriptors, y.descriptors)


def test_a_real_cluster_builds_the_same_map_and_models_even_when_a_worker_dies(
    dask_cluster: DaskCluster, tiny: Path, sim_tiny_map: Path, tmp_path: Path
) -> None:
    # the whole build from images through the cluster: bit-identical to the embedded one
    fresh = images_only(sim_tiny_map, tmp_path / "fresh")
    for command in (["build-map", str(fresh), "--quiet"],
                    ["build-error-models", str(fresh), "--no-self-check"]):  # fmt: skip
        proc = credloc(*command, "--scheduler", dask_cluster.address)
        assert proc.returncode == 0, proc.stderr
    assert_same_map(fresh, sim_tiny_map)
    reference = pair_files(sim_tiny_map)
    runs = pair_files(fresh)
    assert runs.keys() == reference.keys()
    for name in runs:
        assert_runs_equal(runs[name], reference[name])
    assert current_models(fresh) == current_models(sim_tiny_map)

    # the cross-validation again in small chunks; a worker SIGKILLed while it runs a task
    build = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "build-error-models", str(tiny), "--no-self-check",
         "--scheduler", dask_cluster.address, "--pair-chunk", "1"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    killed = _kill_when_busy(dask_cluster, "worker0", build)
    out, err = build.communicate(timeout=600)
    assert killed, "the build finished before a worker could be killed mid-task"
    assert build.returncode == 0, err
    assert dask_cluster.procs["worker0"].poll() is not None  # really gone
    for name, run in pair_files(tiny).items():
        assert_runs_equal(run, reference[name])
    assert current_models(tiny) == current_models(sim_tiny_map)
