"""Versioned error-model folders inside a map bundle.

::

    error_models/
      CURRENT                      the served version's name (one line)
      v20261213T012200Z-3fa2c1/    one folder per version, never modified once committed
        meta.json                  what it was fitted on and how; calibration summary
        <traversal>.json           one model per database traversal
        condition.json             query-condition classifier (optional)
        reliability.png            reliability diagram (optional)
      .staging-<version>/          a version being written (ignored by readers)
      <version>/PENDING            a committed folder not yet validated (ignored by
                                   readers; removed by the next writer if left behind)

A version is written into a staging folder, renamed into place (atomic on one file
system), validated by the caller, and only then named in ``CURRENT`` (atomic
replace). A killed writer therefore leaves at most a staging folder behind, and the
served version never changes under a reader.
"""

from __future__ import annotations

import fcntl
import json
import os
import secrets
import shutil
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from app.storage.atomic import atomic_write_json, atomic_write_text
from app.storage.names import UnsafeName, checked_name

CURRENT = "CURRENT"
STAGING_PREFIX = ".staging-"
PENDING = "PENDING"
LOCK = ".rebuild.lock"


class ErrorModelStoreError(Exception):
    pass


class RebuildInProgress(ErrorModelStoreError):
    pass


def new_version_name(now: datetime | None = None) -> str:
    now = now or datetime.now(UTC)
    return f"v{now.strftime('%Y%m%dT%H%M%S')}Z-{secrets.token_hex(3)}"


class ErrorModelStore:
    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def versions(self) -> list[str]:
        """Committed versions, oldest first (names sort by creation time)."""
        if not self.root.is_dir():
            return []
        return sorted(
            p.name
            for p in self.root.iterdir()
            if p.is_dir()
            and p.name.startswith("v")
            and (p / "meta.json").is_file()
            and not (p / PENDING).exists()
        )

    def current(self) -> str | None:
        path = self.root / CURRENT
        if not path.is_file():
            return None
        name = path.read_text(encoding="utf-8").strip()
        return name or None

    def current_marker_mtime(self) -> float | None:
        path = self.root / CURRENT
        return path.stat().st_mtime if path.is_file() else None

    def path(self, version: str) -> Path:
        try:
            p = self.root / checked_name(version, "error-model version")
        except UnsafeName as exc:
            raise ErrorModelStoreError(str(exc)) from exc
        if not (p / "meta.json").is_file():  # a PENDING version is readable: validation reads it
            raise ErrorModelStoreError(f"{p}: no such error-model version (have {self.versions()})")
        return p

    def meta(self, version: str) -> dict[str, Any]:
        return json.loads((self.path(version) / "meta.json").read_text(encoding="utf-8"))

    def read_json(self, version: str, name: str) -> dict[str, Any]:
        p = self.path(version) / name
        try:
            return json.loads(p.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise ErrorModelStoreError(f"{p}: unreadable ({exc})") from exc

    def stage(self, version: str | None = None) -> tuple[str, Path]:
        """A fresh staging folder for a new version."""
        self.root.mkdir(parents=True, exist_ok=True)
        version = checked_name(version or new_version_name(), "error-model version")
        staging = self.root / f"{STAGING_PREFIX}{version}"
        staging.mkdir()
        return version, staging

    def commit(
        self,
        version: str,
        staging: Path,
        meta: dict[str, Any],
        validate: Callable[[Path], None] | None = None,
        make_current: bool = True,
    ) -> Path:
        """Move a staged version into place, validate it, then (optionally) serve it.

        ``validate(path)`` must raise if the version is unusable; the version is then
        removed and ``CURRENT`` is left untouched.
        """
        atomic_write_json(staging / "meta.json", meta)
        (staging / PENDING).write_text("not validated yet\n", encoding="utf-8")
        final = self.root / version
        staging.rename(final)
        try:
            if validate is not None:
                validate(final)
        except BaseException:
            shutil.rmtree(final, ignore_errors=True)
            raise
        (final / PENDING).unlink()  # validated: now a version readers see
        if make_current:
            self.set_current(version)
        return final

    def set_current(self, version: str) -> None:
        self.path(version)
        atomic_write_text(self.root / CURRENT, version + "\n")

    @contextmanager
    def writer_lock(self) -> Iterator[None]:
        """Exclusive across processes: one writer at a time; released if the holder dies."""
        self.root.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.root / LOCK, os.O_CREAT | os.O_RDWR, 0o644)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError as exc:
                raise RebuildInProgress(f"{self.root}: another rebuild holds the lock") from exc
            yield
        finally:
            os.close(fd)

    def is_locked(self) -> bool:
        """Whether some process (this replica or another) holds the writer lock now."""
        if not (self.root / LOCK).is_file():
            return False
        fd = os.open(self.root / LOCK, os.O_RDWR)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                return True
            fcntl.flock(fd, fcntl.LOCK_UN)
            return False
        finally:
            os.close(fd)

    def clean_staging(self) -> list[str]:
        """Remove staging and unvalidated folders left by killed writers (under writer_lock)."""
        if not self.root.is_dir():
            return []
        gone = [
            p
            for p in self.root.iterdir()
            if p.is_dir() and (p.name.startswith(STAGING_PREFIX) or (p / PENDING).exists())
        ]
        for p in gone:
            shutil.rmtree(p, ignore_errors=True)
        return [p.name for p in gone]
