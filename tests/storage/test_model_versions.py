from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from app.storage.model_versions import ErrorModelStore, ErrorModelStoreError, RebuildInProgress


def _stage_and_commit(store: ErrorModelStore, payload: str, **kw) -> str:
    version, staging = store.stage()
    (staging / "a.json").write_text(payload)
    store.commit(version, staging, {"note": payload}, **kw)
    return version


def test_commit_makes_current(tmp_path: Path) -> None:
    store = ErrorModelStore(tmp_path / "em")
    assert store.current() is None and store.versions() == []
    v1 = _stage_and_commit(store, '{"x": 1}')
    v2 = _stage_and_commit(store, '{"x": 2}')
    assert store.versions() == sorted([v1, v2])
    assert store.current() == v2
    assert store.read_json(v1, "a.json") == {"x": 1}
    assert store.meta(v2)["note"] == '{"x": 2}'


def test_failed_validation_keeps_the_old_version(tmp_path: Path) -> None:
    store = ErrorModelStore(tmp_path / "em")
    v1 = _stage_and_commit(store, "{}")

    def reject(path: Path) -> None:
        raise ValueError("bad model")

    with pytest.raises(ValueError, match="bad model"):
        _stage_and_commit(store, "{}", validate=reject)
    assert store.current() == v1 and store.versions() == [v1]


def test_killed_writer_leaves_only_staging(tmp_path: Path) -> None:
    store = ErrorModelStore(tmp_path / "em")
    v1 = _stage_and_commit(store, "{}")
    store.stage()  # a writer that died before commit
    assert store.versions() == [v1] and store.current() == v1
    with store.writer_lock():
        assert len(store.clean_staging()) == 1
    assert not any(p.name.startswith(".staging-") for p in (tmp_path / "em").iterdir())


def test_unknown_version(tmp_path: Path) -> None:
    with pytest.raises(ErrorModelStoreError, match="no such error-model version"):
        ErrorModelStore(tmp_path / "em").path("v0")


def test_writer_lock_is_exclusive_across_processes(tmp_path: Path) -> None:
    root = tmp_path / "em"
    store = ErrorModelStore(root)
    code = (
        "import sys; from app.storage.model_versions import ErrorModelStore, RebuildInProgress\n"
        f"s = ErrorModelStore({str(root)!r})\n"
        "try:\n    s.writer_lock().__enter__()\nexcept RebuildInProgress:\n    sys.exit(3)\n"
    )
    with store.writer_lock():
        assert subprocess.run([sys.executable, "-c", code]).returncode == 3
        with pytest.raises(RebuildInProgress):
            with ErrorModelStore(root).writer_lock():
                pass
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_a_writer_killed_before_validation_leaves_no_listed_version(tmp_path: Path) -> None:
    # a real writer process killed between the folder rename and the end of validation:
    # the folder is there with its PENDING marker; nobody lists or serves it, and the
    # next writer removes it
    store = ErrorModelStore(tmp_path / "em")
    v1 = _stage_and_commit(store, "{}")
    child = (
        "import sys, time\n"
        "from pathlib import Path\n"
        "from app.storage.model_versions import ErrorModelStore\n"
        "store = ErrorModelStore(Path(sys.argv[1]))\n"
        "version, staging = store.stage()\n"
        "(staging / 'a.json').write_text('{}')\n"
        "def validate(path):\n"
        "    print(path.name, flush=True)\n"
        "    time.sleep(60)\n"
        "store.commit(version, staging, {}, validate=validate)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", child, str(tmp_path / "em")],
                            stdout=subprocess.PIPE, text=True)  # fmt: skip
    assert proc.stdout is not None
    version = proc.stdout.readline().strip()  # the child is inside validation now
    proc.kill()
    proc.wait(10)
    assert (tmp_path / "em" / version / "PENDING").exists()
    assert store.versions() == [v1] and store.current() == v1
    with store.writer_lock():
        assert version in store.clean_staging()
    assert store.versions() == [v1] and not (tmp_path / "em" / version).exists()
    v3 = _stage_and_commit(store, "{}")
    assert not (tmp_path / "em" / v3 / "PENDING").exists()
    assert store.versions() == sorted([v1, v3])  # same-second names sort by their suffix
