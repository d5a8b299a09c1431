"""Map versions: which traversals a map serves, named by what they are.

A bundle keeps every traversal it ever built under ``traversals/<name>/`` (their
images, features, global descriptors and indexes never change once built with a
vocabulary). A **map version** is one set of served (database-role) traversals over
one vocabulary::

    maps/
      m3f9c2a01b7de.json     {"version", "traversals", "fingerprints", "vocabulary",
                              "preset", "index_kind", "parent", "change", "created_at"}

Its name is a hash of that content (preset, vocabulary checksum, index kind, and the
ordered traversals with the fingerprints of their image tables), so the same map
always gets the same name, on any replica and in any rebuild. Files are written once
(atomically) and never changed.

Map and error models are published together: every error-model version records
the map version it was fitted on (``meta.json`` ``map_version``), and a replica that
loads an error-model version loads that map version with it. One pointer, the error
models' ``CURRENT``, therefore names both, and no replica can pair new models with an
old map. Error-model versions from before map versions carry none; they are served
with the bundle's database traversals (:func:`legacy_map_version`).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from app.storage.atomic import atomic_write_json
from app.storage.bundle import BundleError, MapBundle
from app.storage.globals import vocabulary_checksum

MAP_VERSION_FORMAT = "credloc-map-version"
MAP_VERSION_FORMAT_VERSION = 1


class MapVersionError(BundleError):
    """A map version that is missing, unreadable or does not match its bundle."""


@dataclass(frozen=True)
class MapVersion:
    """One served set of traversals over one vocabulary."""

    version: str
    traversals: tuple[str, ...]
    fingerprints: dict[str, str]
    vocabulary: str | None
    preset: str | None
    index_kind: str | None
    created_at: str
    parent: str | None = None
    change: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": MAP_VERSION_FORMAT,
            "format_version": MAP_VERSION_FORMAT_VERSION,
            "version": self.version,
            "traversals": list(self.traversals),
            "fingerprints": self.fingerprints,
            "vocabulary": self.vocabulary,
            "preset": self.preset,
            "index_kind": self.index_kind,
            "created_at": self.created_at,
            "parent": self.parent,
            "change": self.change,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str) -> MapVersion:
        if d.get("format") != MAP_VERSION_FORMAT:
            raise MapVersionError(f"{where}: not a credloc map version")
        if int(d.get("format_version", 0)) > MAP_VERSION_FORMAT_VERSION:
            raise MapVersionError(
                f"{where}: map version format {d.get('format_version')} is newer than this "
                f"credloc supports ({MAP_VERSION_FORMAT_VERSION}); upgrade credloc"
            )
        try:
            return cls(str(d["version"]), tuple(d["traversals"]), dict(d["fingerprints"]),
                       d.get("vocabulary"), d.get("preset"), d.get("index_kind"),
                       str(d["created_at"]), d.get("parent"), dict(d.get("change") or {}))  # fmt: skip
        except (KeyError, TypeError, ValueError) as exc:
            raise MapVersionError(f"{where}: malformed map version ({exc!r})") from exc


def maps_dir(bundle: MapBundle) -> Path:
    return bundle.root / "maps"


def _content(bundle: MapBundle, traversals: list[str]) -> dict[str, Any]:
    index = bundle.manifest.stages.get("index", {}).get("signature", {})
    return {
        "traversals": traversals,
        "fingerprints": {t: bundle.fingerprint(t) for t in traversals},
        "vocabulary": vocabulary_checksum(bundle.vocabulary_dir),
        "preset": bundle.manifest.feature_preset,
        "index_kind": index.get("index_kind"),
    }


def version_name(content: dict[str, Any]) -> str:
    """``m`` + 12 hex digits of the content: same map, same name."""
    blob = json.dumps(content, sort_keys=True).encode()
    return "m" + hashlib.sha256(blob).hexdigest()[:12]


def current_content_version(bundle: MapBundle) -> str:
    """The name the bundle's database traversals would get as a map version now."""
    return version_name(_content(bundle, bundle.traversal_names("database")))


def record_map_version(
    bundle: MapBundle, parent: str | None = None, change: dict[str, Any] | None = None
) -> MapVersion:
    """The map version of the bundle's database traversals (written if new)."""
    content = _content(bundle, bundle.traversal_names("database"))
    name = version_name(content)
    path = maps_dir(bundle) / f"{name}.json"
    if path.is_file():
        return load_map_version(bundle, name)
    mv = MapVersion(name, tuple(content["traversals"]), content["fingerprints"],
                    content["vocabulary"], content["preset"], content["index_kind"],
                    datetime.now(UTC).isoformat(timespec="seconds"), parent,
                    change or {"kind": "build"})  # fmt: skip
    atomic_write_json(path, mv.to_dict())
    return mv


def load_map_version(bundle: MapBundle, version: str) -> MapVersion:
    path = maps_dir(bundle) / f"{version}.json"
    if not _is_name(version) or not path.is_file():
        raise MapVersionError(f"{bundle.root}: no map version {version!r}")
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise MapVersionError(f"{path}: unreadable map version ({exc})") from exc
    mv = MapVersion.from_dict(raw, str(path))
    for t in mv.traversals:  # every traversal it names must still be the one it named
        if t not in bundle.traversal_names() or bundle.fingerprint(t) != mv.fingerprints.get(t):
            raise MapVersionError(
                f"{path}: traversal {t!r} is not in the bundle as this version built it"
            )
    return mv


def list_map_versions(bundle: MapBundle) -> list[MapVersion]:
    """Every recorded map version, oldest first."""
    d = maps_dir(bundle)
    if not d.is_dir():
        return []
    out = []
    for p in d.glob("m*.json"):
        try:
            out.append(MapVersion.from_dict(json.loads(p.read_text(encoding="utf-8")), str(p)))
        except (OSError, json.JSONDecodeError, MapVersionError):
            continue  # listed only when readable; loading it names the problem
    return sorted(out, key=lambda v: (v.created_at, v.version))


def legacy_map_version(bundle: MapBundle, traversals: list[str] | None = None) -> MapVersion:
    """What an error-model version without a ``map_version`` is served with: the
    traversals it has models for (``traversals``), else the bundle's database ones."""
    names = [t for t in bundle.traversal_names() if t in traversals] if traversals else None
    content = _content(bundle, names or bundle.traversal_names("database"))
    return MapVersion(version_name(content), tuple(content["traversals"]),
                      content["fingerprints"], content["vocabulary"], content["preset"],
                      content["index_kind"], bundle.manifest.created_at, None,
                      {"kind": "legacy"})  # fmt: skip


def _is_name(version: str) -> bool:
    return (
        len(version) == 13
        and version[0] == "m"
        and all(c in "0123456789abcdef" for c in version[1:])
    )
