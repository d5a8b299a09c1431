"""Settings: one ``Settings`` object read from ``CREDLOC_*`` environment variables.

Nested groups use ``__``: ``CREDLOC_LIMITS__MAX_UPLOAD_BYTES=10000000``. Only this
module, ``main.py``, ``cli.py`` and ``api/`` see Settings; services and the domain get
plain arguments.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, Field, SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict

REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_MAP_DIR = REPO_ROOT / "models" / "demo"


class LimitSettings(BaseModel):
    max_upload_bytes: int = Field(15 * 1024 * 1024, gt=0, description="413 above this")
    max_pixels: int = Field(40_000_000, gt=0, description="422 above this many pixels")
    max_side: int = Field(12_000, gt=0, description="422 when either side exceeds this")
    max_ws_text_bytes: int = Field(
        65_536, gt=0, description="a WebSocket text message (frame header) over this is refused"
    )
    content_types: tuple[str, ...] = (
        "image/jpeg",
        "image/png",
        "image/webp",
        "image/bmp",
        "image/tiff",
        "application/octet-stream",
    )


class RateLimitSettings(BaseModel):
    requests_per_s: float = Field(
        50.0, ge=0, description="sustained requests (and WebSocket frames) per client; 0: off"
    )
    burst: int = Field(100, ge=1, description="requests a client may send at once")
    key: Literal["api_key_or_ip", "ip"] = Field(
        "api_key_or_ip",
        description="a client is its X-API-Key, else its address; or always its address",
    )
    api_key_header: str = Field("X-API-Key", min_length=1)
    trusted_proxies: tuple[str, ...] = Field(
        (), description="proxy addresses / CIDRs whose X-Forwarded-For names the client"
    )


class LocalizerSettings(BaseModel):
    top_n: int = Field(3, ge=1, le=50, description="candidates per traversal")
    mode: str = Field("per-traversal", pattern="^(per-traversal|pooled)$")
    query_keypoints: int | None = Field(None, ge=64, le=8192)
    min_inliers: int | None = Field(None, ge=0, description="None: the preset's default")
    feature_cache_mb: float = Field(
        256.0, ge=0, description="map-image features kept in memory (LRU); 0: read every time"
    )
    torch_threads: int | None = Field(
        None, ge=1, le=64,
        description="torch threads per replica; None: OMP_NUM_THREADS if set, else cores (at "
        "most 4). Replicas on one host: keep replicas x threads <= cores",
    )  # fmt: skip


class FilterSettings(BaseModel):
    """Service-wide session defaults; None: the motion preset's product default
    (``app.domain.filters.config.PRODUCT_DEFAULTS``)."""

    chi2_level: float | None = Field(None, gt=0.0, lt=1.0)
    reject_outliers: bool | None = None
    restart_after: int | None = Field(
        None, ge=0, le=1000, description="fixes in a row failing the gate before a restart"
    )
    gsf_components: int = Field(2, ge=1, le=16)


class SessionSettings(BaseModel):
    ttl_seconds: float = Field(3600.0, gt=0)
    ws_queue: int = Field(8, ge=1, le=1024, description="frames buffered per WebSocket")
    history_length: int = Field(
        1000, ge=0, le=100_000, description="updates kept per session for /history (0: none)"
    )
    idempotency_window_s: float = Field(
        300.0, gt=0, le=7 * 86400, description="how long an Idempotency-Key's reply is kept"
    )
    in_progress_lease_s: float = Field(
        10.0,
        gt=0,
        le=3600,
        description="how long a frame being localized holds its Idempotency-Key: a re-send "
        "meanwhile is 409 idempotency_key_in_progress; a replica that dies mid-frame "
        "blocks its key this long at most",
    )


class UiSettings(BaseModel):
    enabled: bool = Field(True, description="serve the web console at /ui (read-only pages)")


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="CREDLOC_", env_nested_delimiter="__")

    map_dir: Path = DEFAULT_MAP_DIR
    session_store: str = Field("memory", description="'memory' or a redis:// URL")
    admin_token: SecretStr | None = None
    error_model_version: str | None = Field(None, description="None: the bundle's CURRENT")
    dask_scheduler: str | None = Field(
        None, description="tcp://HOST:PORT: admin jobs run their batch work on this Dask "
        "cluster (workers must see the map at the same path); None: an embedded LocalCluster",
    )  # fmt: skip
    import_root: Path | None = Field(
        None, description="folder POST /v1/admin/traversals may import from (None: disabled)"
    )
    log_level: str = "info"
    limits: LimitSettings = LimitSettings()
    localizer: LocalizerSettings = LocalizerSettings()
    filter: FilterSettings = FilterSettings()
    sessions: SessionSettings = SessionSettings()
    rate_limit: RateLimitSettings = RateLimitSettings()
    cors_origins: tuple[str, ...] = Field(
        (), description="origins allowed cross-origin (CORS); none by default (CORS off)"
    )
    ui: UiSettings = UiSettings()

    @property
    def is_default_map(self) -> bool:
        return self.map_dir.resolve() == DEFAULT_MAP_DIR.resolve()


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    return Settings()
