"""The Docker files cannot be built here (no engine); check what can be checked."""

from __future__ import annotations

import re
from pathlib import Path

import yaml

DOCKER = Path(__file__).resolve().parents[2] / "docker"


def _instructions() -> list[tuple[str, str]]:
    text = (DOCKER / "Dockerfile").read_text().replace("\\\n", " ")
    lines = [
        ln.strip() for ln in text.splitlines() if ln.strip() and not ln.strip().startswith("#")
    ]
    return [
        (ln.split(None, 1)[0].upper(), ln.split(None, 1)[1] if " " in ln else "") for ln in lines
    ]


def test_dockerfile_is_well_formed() -> None:
    known = {"FROM", "ENV", "RUN", "WORKDIR", "COPY", "USER", "EXPOSE", "HEALTHCHECK", "CMD", "ARG"}
    ins = _instructions()
    assert ins[0][0] == "FROM"
    assert all(op in known for op, _ in ins), [op for op, _ in ins if op not in known]
    ops = dict(ins)
    assert ops["USER"] not in ("root", "0"), "the service must not run as root"
    # healthy means ready to serve (map, models, session store), not just alive
    probe = re.search(r"http://127\.0\.0\.1:8000(/\S*)", ops["HEALTHCHECK"])
    assert probe is not None and probe.group(1) == "/readyz"
    from app.api.routes.health import router

    assert "/readyz" in {getattr(r, "path", None) for r in router.routes}
    assert '"serve"' in ops["CMD"]


def test_dockerfile_installs_the_pinned_cpu_torch() -> None:
    lock = (DOCKER.parent / "requirements.lock").read_text()
    assert re.search(r"^torch==2\.13\.0$", lock, re.M)
    assert "requirements.lock" in (DOCKER / "Dockerfile").read_text()
    assert "torchvision" not in lock


def test_compose_has_two_replicas_redis_and_the_map_volume() -> None:
    spec = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    services = spec["services"]
    replicas = [s for name, s in services.items() if name.startswith("credloc")]
    assert len(replicas) == 2 and "redis" in services
    for s in replicas:
        env = s["environment"]
        assert env["CREDLOC_SESSION_STORE"].startswith("redis://redis:")
        # images and features read-only; error-model versions (and the records a rebuild
        # caches) writable
        assert "./map:/data/map:ro" in s["volumes"]
        assert "./map/error_models:/data/map/error_models" in s["volumes"]
        assert "./map/records:/data/map/records" in s["volumes"]
        assert s["read_only"] is True and s["cap_drop"] == ["ALL"]
        assert env["CREDLOC_MAP_DIR"] == "/data/map"
        assert s["depends_on"]["redis"]["condition"] == "service_healthy"


def test_compose_runs_a_dask_scheduler_and_two_workers_from_the_same_image() -> None:
    services = yaml.safe_load((DOCKER / "compose.yaml").read_text())["services"]
    image = services["credloc-1"]["build"]
    scheduler = services["dask-scheduler"]
    assert scheduler["build"] == image and scheduler["command"][:2] == ["dask", "scheduler"]
    port = scheduler["command"][scheduler["command"].index("--port") + 1]
    workers = [s for name, s in services.items() if name.startswith("dask-worker")]
    assert len(workers) == 2
    for w in workers:
        assert w["build"] == image and w["command"][:2] == ["dask", "worker"]
        assert w["command"][2] == f"tcp://dask-scheduler:{port}"
        assert w["command"][w["command"].index("--nthreads") + 1] == "1"
        assert "./map:/data/map" in w["volumes"]  # the bundle at the replicas' path
    for name in ("credloc-1", "credloc-2"):
        env = services[name]["environment"]
        assert env["CREDLOC_DASK_SCHEDULER"] == f"tcp://dask-scheduler:{port}"
        assert env["CREDLOC_MAP_DIR"] == "/data/map"
