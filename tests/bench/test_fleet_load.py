"""bench/fleet_load.py in its short CI form: 10 vehicles for 30 s through a real nginx in
front of two ``credloc serve`` replicas on one real redis-server, replica 0 SIGKILLed
and restarted mid-run. Every acknowledged update is in its session's history exactly
once, with the revision the client was told; no session is broken."""

from __future__ import annotations

import importlib.util
import os
import shutil
import sys
from pathlib import Path

import pytest

from tests.figures import report

PATH = Path(__file__).resolve().parents[2] / "bench" / "fleet_load.py"


@pytest.fixture(scope="module")
def fleet():
    spec = importlib.util.spec_from_file_location("fleet_load", PATH)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


@pytest.mark.fleet
@pytest.mark.redis
def test_a_replica_killed_under_load_loses_and_duplicates_nothing(
    fleet, sim_tiny_map: Path, tmp_path: Path
) -> None:
    for binary in ("redis-server", "nginx"):
        if shutil.which(binary) is None and not Path(f"/usr/sbin/{binary}").exists():
            if os.environ.get("CI"):
                pytest.fail(f"{binary} missing in CI: .ci/run must install it")
            pytest.skip(f"{binary} not installed (CI installs it)")
    result = fleet.main(["--map", str(sim_tiny_map), "--vehicles", "10", "--duration", "30",
                         "--faults", "replica", "--frame-every", "10", "--workdir", str(tmp_path)])  # fmt: skip
    check, stats = result["check"], result["stats"]
    routes = ", ".join(f"{k} p50 {r['p50_ms']:.0f} / p99 {r['p99_ms']:.0f} ms"
                       for k, r in stats["routes"].items())  # fmt: skip
    report(
        f"fleet load (10 vehicles, 30 s, replica SIGKILL): {stats['requests']} requests, "
        f"{check['acknowledged']} acknowledged, errors {stats['errors']}; {routes}"
    )
    assert [f["fault"] for f in stats["faults"]] == ["replica"]
    assert check["sessions"] == 10 and check["acknowledged"] >= 50, check
    assert check["lost"] == 0 and check["applied_twice"] == 0, check["problems"]
    assert check["broken"] == 0 and check["revision_mismatch"] == 0, check["problems"]
    assert check["refused"] == 0 and check["unacknowledged"] == 0, check
    assert stats["routes"]["fix"]["ok"] > 0 and stats["routes"]["frame"]["ok"] > 0
