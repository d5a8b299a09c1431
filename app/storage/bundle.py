"""Map bundles on disk: one folder per map, a manifest and one folder per traversal.

Layout (documented for operators in models/README.md)::

    <bundle>/
      manifest.json                 format version, name, feature preset, origin, traversals
      traversals/<name>/images.csv  image table (image_id, file, timestamp, x, y, heading, ...)
      traversals/<name>/images/     the image files named in the table
      traversals/<name>/features/   local features, serving layout (build-map; see
                                    app/storage/features.py); features.h5 only in bundles
                                    not converted yet, or written by export-features
      traversals/<name>/global.npy  global descriptors (build-map)
      traversals/<name>/index.faiss FAISS index over global.npy (build-map)
      vocabulary/                   VLAD vocabulary + PCA (build-map)
      records/                      cross-validation pair records (build-error-models)
      error_models/<version>/       versioned error models; CURRENT names the served one

Every write of a small file goes through a temporary file and ``os.replace`` so a
killed process never leaves a half-written manifest or table.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from numpy.typing import DTypeLike

from app.storage.atomic import atomic_write_json
from app.storage.feature_writer import FeatureStoreWriter
from app.storage.features import LAYOUT_FILE, FeatureStore
from app.storage.names import checked_name
from app.storage.tables import TraversalTable

BUNDLE_FORMAT = "credloc-map-bundle"
BUNDLE_FORMAT_VERSION = 1
MANIFEST = "manifest.json"
#: database: served and cross-validated; query: held out (evaluations); pending: being
#: added by add-traversal, not served yet; retired: no longer served (its files stay for
#: the map versions that still name it)
ROLES = ("database", "query", "pending", "retired")


class BundleError(Exception):
    """Base class for map-bundle problems; the message names the path at fault."""


class BundleNotFound(BundleError):
    pass


class BundleIncomplete(BundleError):
    pass


class BundleFormatError(BundleError):
    pass


@dataclass(frozen=True, slots=True)
class TraversalInfo:
    name: str
    condition: str
    role: str  # one of ROLES
    n_images: int


@dataclass(frozen=True, slots=True)
class Manifest:
    name: str
    created_at: str
    source: dict[str, Any]
    traversals: tuple[TraversalInfo, ...] = ()
    feature_preset: str | None = None
    geodetic_origin: dict[str, float] | None = None
    camera: dict[str, float] | None = None
    stages: dict[str, Any] = field(default_factory=dict)
    format_version: int = BUNDLE_FORMAT_VERSION

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": BUNDLE_FORMAT,
            "format_version": self.format_version,
            "name": self.name,
            "created_at": self.created_at,
            "source": self.source,
            "feature_preset": self.feature_preset,
            "geodetic_origin": self.geodetic_origin,
            "camera": self.camera,
            "traversals": [
                {"name": t.name, "condition": t.condition, "role": t.role, "n_images": t.n_images}
                for t in self.traversals
            ],
            "stages": self.stages,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str) -> Manifest:
        if d.get("format") != BUNDLE_FORMAT:
            raise BundleFormatError(f"{where}: not a credloc map bundle manifest")
        version = d.get("format_version")
        if not isinstance(version, int):
            raise BundleFormatError(f"{where}: format_version missing or not an integer")
        if version > BUNDLE_FORMAT_VERSION:
            raise BundleFormatError(
                f"{where}: bundle format {version} is newer than this credloc supports "
                f"({BUNDLE_FORMAT_VERSION}); upgrade credloc or rebuild the bundle"
            )
        try:
            travs = tuple(
                TraversalInfo(t["name"], t["condition"], t["role"], int(t["n_images"]))
                for t in d["traversals"]
            )
            return cls(
                name=d["name"],
                created_at=d["created_at"],
                source=d.get("source", {}),
                traversals=travs,
                feature_preset=d.get("feature_preset"),
                geodetic_origin=d.get("geodetic_origin"),
                camera=d.get("camera"),
                stages=d.get("stages", {}),
                format_version=version,
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise BundleFormatError(f"{where}: malformed manifest ({exc!r})") from exc


class MapBundle:
    """A map bundle folder. Open with :func:`open_bundle`, create with :meth:`create`."""

    def __init__(self, root: Path, manifest: Manifest) -> None:
        self.root = Path(root)
        self.manifest = manifest
        self._tables: dict[str, TraversalTable] = {}
        self._fingerprints: dict[str, str] = {}

    # -- creation -------------------------------------------------------------------
    @classmethod
    def create(
        cls,
        root: str | Path,
        name: str,
        source: dict[str, Any],
        *,
        geodetic_origin: dict[str, float] | None = None,
        camera: dict[str, float] | None = None,
        overwrite: bool = False,
    ) -> MapBundle:
        root = Path(root)
        if (root / MANIFEST).exists() or (root.exists() and any(root.iterdir())):
            if not overwrite:
                raise BundleError(f"{root}: already exists and is not empty (use --overwrite)")
            shutil.rmtree(root)
        root.mkdir(parents=True, exist_ok=True)
        manifest = Manifest(
            name=name,
            created_at=datetime.now(UTC).isoformat(timespec="seconds"),
            source=source,
            geodetic_origin=geodetic_origin,
            camera=camera,
        )
        bundle = cls(root, manifest)
        bundle.save_manifest()
        return bundle

    def add_traversal(
        self,
        table: TraversalTable,
        images: Iterable[tuple[str, bytes]],
        role: str = "database",
    ) -> None:
        """Write one traversal: its image files (name, encoded bytes) and its table."""
        if role not in ROLES:
            raise ValueError(f"role must be one of {ROLES}, got {role!r}")
        if table.name in self.traversal_names():
            raise BundleError(f"{self.root}: traversal {table.name!r} already in the bundle")
        tdir = self.traversal_dir(table.name)
        (tdir / "images").mkdir(parents=True, exist_ok=True)
        for fname, data in images:
            (tdir / "images" / fname).write_bytes(data)
        missing = [f for f in table.file if not (tdir / "images" / f).exists()]
        if missing:
            raise BundleIncomplete(
                f"{tdir}: images named in the table were not written: {missing[:5]}"
            )
        table.write_csv(tdir / "images.csv")
        info = TraversalInfo(table.name, table.condition, role, len(table))
        self.manifest = replace(self.manifest, traversals=self.manifest.traversals + (info,))
        self._tables[table.name] = table
        self.save_manifest()

    def set_role(self, name: str, role: str) -> None:
        """Change a traversal's role (add-traversal publishes, retire-traversal retires)."""
        if role not in ROLES:
            raise ValueError(f"role must be one of {ROLES}, got {role!r}")
        self.info(name)
        travs = tuple(
            replace(t, role=role) if t.name == name else t for t in self.manifest.traversals
        )
        self.update_manifest(traversals=travs)

    def save_manifest(self) -> None:
        atomic_write_json(self.root / MANIFEST, self.manifest.to_dict())

    def update_manifest(self, **changes: Any) -> None:
        self.manifest = replace(self.manifest, **changes)
        self.save_manifest()

    def set_stage(self, stage: str, info: dict[str, Any]) -> None:
        stages = dict(self.manifest.stages)
        stages[stage] = info
        self.update_manifest(stages=stages)

    # -- reading --------------------------------------------------------------------
    def traversal_names(self, role: str | None = None) -> list[str]:
        return [t.name for t in self.manifest.traversals if role is None or t.role == role]

    def info(self, name: str) -> TraversalInfo:
        for t in self.manifest.traversals:
            if t.name == name:
                return t
        raise KeyError(f"unknown traversal {name!r}; bundle has {self.traversal_names()}")

    def table(self, name: str) -> TraversalTable:
        if name not in self._tables:
            info = self.info(name)
            self._tables[name] = TraversalTable.read_csv(
                self.traversal_dir(name) / "images.csv", name=name, role_condition=info.condition
            )
        return self._tables[name]

    def fingerprint(self, name: str) -> str:
        """16 hex digits of the traversal's image table: what its derived files depend on
        besides the build settings (a traversal re-imported under its name changes it)."""
        if name not in self._fingerprints:
            data = (self.traversal_dir(name) / "images.csv").read_bytes()
            self._fingerprints[name] = hashlib.sha256(data).hexdigest()[:16]
        return self._fingerprints[name]

    def tables(self, names: Iterable[str] | None = None) -> Iterator[TraversalTable]:
        for n in self.traversal_names() if names is None else names:
            yield self.table(n)

    # -- paths ----------------------------------------------------------------------
    def traversal_dir(self, name: str) -> Path:
        return self.root / "traversals" / checked_name(name, "traversal")

    def image_path(self, traversal: str, index: int) -> Path:
        return self.traversal_dir(traversal) / "images" / str(self.table(traversal).file[index])

    def features_dir(self, traversal: str) -> Path:
        """The serving layout of a traversal's local features (app.storage.features)."""
        return self.traversal_dir(traversal) / "features"

    def feature_store(self, traversal: str) -> FeatureStore:
        """Open a traversal's published features (checked against preset and table).

        The one way readers get at stored local features: the localizer, the
        cross-validation runs, evaluations and the build itself.
        """
        ids = self.table(traversal).image_id
        return FeatureStore.open(self.features_dir(traversal), self.manifest.feature_preset, ids)

    def feature_writer(self, traversal: str, preset: str, dtype: DTypeLike) -> FeatureStoreWriter:
        """A chunked writer of a traversal's features in table order (see storage.features)."""
        ids = [str(i) for i in self.table(traversal).image_id]
        return FeatureStoreWriter(self.features_dir(traversal), preset, dtype, ids)

    def hloc_features_path(self, traversal: str) -> Path:
        """hloc's features.h5: what older bundles hold, converted in by build-map."""
        return self.traversal_dir(traversal) / "features.h5"

    def global_path(self, traversal: str) -> Path:
        return self.traversal_dir(traversal) / "global.npy"

    def index_path(self, traversal: str) -> Path:
        return self.traversal_dir(traversal) / "index.faiss"

    @property
    def vocabulary_dir(self) -> Path:
        return self.root / "vocabulary"

    @property
    def records_dir(self) -> Path:
        return self.root / "records"

    @property
    def error_models_dir(self) -> Path:
        return self.root / "error_models"


def open_bundle(root: str | Path, require: Iterable[str] = ()) -> MapBundle:
    """Open and check a bundle.

    ``require`` names build stages that must be complete: ``"features"`` (the
    serving layout of every traversal; a bundle with features.h5 only is told to
    convert), ``"index"`` (global descriptors, FAISS index, vocabulary). Raises
    :class:`BundleNotFound`, :class:`BundleFormatError` or :class:`BundleIncomplete`
    with the path at fault.
    """
    root = Path(root)
    mpath = root / MANIFEST
    if not root.is_dir():
        raise BundleNotFound(f"{root}: no such map bundle directory")
    if not mpath.is_file():
        raise BundleIncomplete(f"{mpath}: manifest missing (not a bundle, or an interrupted write)")
    try:
        raw = json.loads(mpath.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise BundleFormatError(f"{mpath}: unreadable manifest ({exc})") from exc
    bundle = MapBundle(root, Manifest.from_dict(raw, str(mpath)))
    if not bundle.manifest.traversals:
        raise BundleIncomplete(f"{mpath}: bundle lists no traversals")
    for t in bundle.manifest.traversals:
        csv_path = bundle.traversal_dir(t.name) / "images.csv"
        if not csv_path.is_file():
            raise BundleIncomplete(f"{csv_path}: image table of traversal {t.name!r} missing")
    for stage in require:
        _check_stage(bundle, stage)
    return bundle


def _check_stage(bundle: MapBundle, stage: str) -> None:
    built = [t.name for t in bundle.manifest.traversals if t.role != "pending"]
    if stage == "features":
        unconverted = [t for t in built
                       if not (bundle.features_dir(t) / LAYOUT_FILE).is_file()
                       and bundle.hloc_features_path(t).is_file()]  # fmt: skip
        if unconverted:
            raise BundleIncomplete(
                f"{bundle.root}: features of {unconverted} are stored as features.h5 only "
                f"(the layout before per-image reads); run `credloc build-map {bundle.root}` "
                "once to convert them (nothing is extracted again)"
            )
        needed = [bundle.features_dir(t) / LAYOUT_FILE for t in built]
    elif stage == "index":
        needed = [bundle.global_path(t) for t in built]
        needed += [bundle.index_path(t) for t in built]
        needed.append(bundle.vocabulary_dir / "vocabulary.json")
    else:
        raise ValueError(f"unknown bundle stage {stage!r}")
    missing = [p for p in needed if not p.exists()]
    if missing or stage not in bundle.manifest.stages:
        what = ", ".join(str(p) for p in missing[:3]) or f"stage {stage!r} not recorded"
        raise BundleIncomplete(
            f"{bundle.root}: '{stage}' stage incomplete ({what}); run `credloc build-map {bundle.root}`"
        )
