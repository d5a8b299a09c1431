"""Per-vehicle filter sessions: create, feed fixes, read, delete.

A session is a stored record (``app/storage/sessions.py``) holding the filter's
configuration and belief as JSON-compatible data. Every fix is applied inside the
store's atomic ``update``: the filter step runs on the record read under the lock /
check-and-set, so concurrent frames for one vehicle (even on two replicas) are
serialised and a refused fix (older than the last one) changes nothing.
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from app.domain.errors import InvalidInput, SessionConflict
from app.domain.filters import (
    FILTER_PRESETS,
    PRODUCT_DEFAULTS,
    GaussianSumFilter,
    GsfBelief,
    GsfConfig,
    Odometry,
    SigmaPointFilter,
    SpfBelief,
    SpfConfig,
    Update,
    filter_state_to_dict,
    product_config,
)
from app.domain.filters.credibility import belief_position, credible_area
from app.domain.filters.integrity import chi2_threshold
from app.domain.filters.start import Anchor, motion_between, unknown_motion
from app.domain.filters.state import filter_state_parts
from app.domain.types import Measurement
from app.storage.redis_sessions import RedisSessionStore
from app.storage.session_feed import RedisFeed, SessionFeed
from app.storage.sessions import (
    Change,
    Claim,
    Committed,
    History,
    Idempotency,
    SessionRecord,
    SessionStore,
    SessionStoreUnavailable,
)

CREDIBLE_LEVELS = (0.68, 0.95, 0.997)
# Monte Carlo size for mixture credible areas in replies: ~1 ms, areas to a few percent
AREA_SAMPLES = 4000
CONFIGS_KEPT = 256  # parsed configs and filters a replica keeps (SessionService)


@dataclass(frozen=True, slots=True)
class SessionDefaults:
    """Service-wide defaults a session may override at creation; None takes the motion
    preset's product default (``filters.config.PRODUCT_DEFAULTS``)."""

    gate_level: float | None = None
    reject_outliers: bool | None = None
    restart_after: int | None = None  # fixes in a row failing the gate before a restart
    gsf_components: int = 2
    max_gap_s: float = 30.0  # after a longer gap without fixes the filter restarts


def build_config(
    kind: str, options: dict[str, Any], defaults: SessionDefaults
) -> SpfConfig | GsfConfig:
    """Filter configuration from a session's creation options: the preset's product
    defaults, then the service's defaults, then the session's own options."""
    preset = options.get("preset", "car")
    if preset not in FILTER_PRESETS:
        raise InvalidInput(
            f"unknown filter preset {preset!r}; choose from {sorted(FILTER_PRESETS)}"
        )
    spf = product_config(
        preset,
        gate_level=_given(options.get("chi2_level"), defaults.gate_level, float),
        reject_outliers=_given(options.get("reject_outliers"), defaults.reject_outliers, bool),
        restart_after=_given(options.get("restart_after"), defaults.restart_after, int),
    )
    if kind == "spf":
        return spf
    if kind == "gsf":
        return GsfConfig(
            spf=spf,
            max_components=int(options.get("gsf_components", defaults.gsf_components)),
            centre_mixture=PRODUCT_DEFAULTS[preset].centre_mixture,
        )
    raise InvalidInput(f"filter must be 'spf' or 'gsf', got {kind!r}")


def _given(option: Any, default: Any, kind: type) -> Any:
    """The session's option, else the service's default, else None (the preset's)."""
    value = option if option is not None else default
    return None if value is None else kind(value)


class SessionService:
    def __init__(
        self,
        store: SessionStore,
        defaults: SessionDefaults | None = None,
        feed: SessionFeed | None = None,
    ) -> None:
        self.store = store
        self.defaults = defaults or SessionDefaults()
        self.feed = feed  # where committed updates are announced (live streams)
        self._filters: dict[str, SigmaPointFilter | GaussianSumFilter] = {}
        # a stored config's text -> its parsed config: parsing it anew costs a few
        # percent of a fix (bounded: a client's options make configs)
        self._configs: dict[tuple[str, str], SpfConfig | GsfConfig] = {}
        self._config_filters: dict[int, tuple[Any, SigmaPointFilter | GaussianSumFilter]] = {}
        self.probe_failures = 0  # pings and counts the store did not answer (for /metrics)

    def _filter(self, config: SpfConfig | GsfConfig) -> SigmaPointFilter | GaussianSumFilter:
        # filters are stateless apart from their config: share one per config
        kept = self._config_filters.get(id(config))
        if kept is not None and kept[0] is config:  # a config from _config: no repr
            return kept[1]
        key = repr(config)
        if key not in self._filters:
            if len(self._filters) >= CONFIGS_KEPT:  # a client's options make configs
                self._filters.clear()
            self._filters[key] = (
                SigmaPointFilter(config)
                if isinstance(config, SpfConfig)
                else GaussianSumFilter(config)
            )
        return self._filters[key]

    # -- lifecycle --------------------------------------------------------------------
    def create(self, vehicle_id: str, kind: str, options: dict[str, Any]) -> SessionRecord:
        config = build_config(kind, options, self.defaults)
        now = time.time()
        record = SessionRecord(
            id=uuid.uuid4().hex,
            vehicle_id=vehicle_id,
            filter=kind,
            options={**options, "config": config.to_dict()},
            created_at=now,
            updated_at=now,
        )
        self.store.create(record)
        return record

    def get(self, session_id: str) -> SessionRecord:
        return self.store.get(session_id)

    def delete(self, session_id: str) -> None:
        self.store.delete(session_id)

    def count(self) -> int | None:
        """Live sessions; None when the store does not answer (``/metrics`` stays up)."""
        try:
            return self.store.count()
        except SessionStoreUnavailable:
            self.probe_failures += 1
            return None

    def ping(self) -> bool:
        """The store answers (Redis reachable; always True in memory)."""
        ok = self.store.ping()
        self.probe_failures += not ok
        return ok

    def history(self, session_id: str, after: int = 0, limit: int | None = None) -> History:
        """The session's update history (revision order), entries after ``after``."""
        return self.store.history(session_id, after, limit)

    def replay(self, session_id: str, idem: Idempotency) -> Committed | None:
        """The stored answer if ``idem`` was applied to this session within the window."""
        return self.store.replay(session_id, idem)

    def begin(self, session_id: str, idem: Idempotency) -> Committed | Claim:
        """Before an expensive update: the stored answer, or a claim on the key (a
        re-send while it is held is :class:`UpdateInProgress`); ``release`` it after."""
        return self.store.begin(session_id, idem)

    def release(self, claim: Claim) -> None:
        self.store.release(claim)

    # -- updates ----------------------------------------------------------------------
    def _commit(
        self,
        session_id: str,
        kind: str,
        timestamp: float,
        mutate: Callable[[SessionRecord], SessionRecord],
        out: dict[str, Any],
        idem: Idempotency | None,
    ) -> Committed:
        """``mutate`` (which fills ``out``) as one stored change with its history entry."""

        def change(old: SessionRecord) -> Change:
            new = mutate(old)
            return Change(new, dict(out), history_entry(kind, timestamp, out))

        feed, store = self.feed, self.store
        if (
            isinstance(feed, RedisFeed)
            and isinstance(store, RedisSessionStore)
            and feed.url == store.url
        ):
            # the commit script publishes the event: no round trip of its own

            def announce(pending: Committed) -> tuple[str, str]:
                return feed.message(session_id, feed_event(pending, kind, timestamp, out, idem))

            return store.commit(session_id, change, idem, announce)
        done = self.store.commit(session_id, change, idem)
        if feed is not None and not done.replayed and done.record is not None:
            feed.publish(session_id, feed_event(done, kind, timestamp, out, idem))
        return done

    def events(self, session_id: str, after: int = 0) -> list[dict[str, Any]]:
        """The history after ``after`` as the live feed sends updates (:func:`feed_event`):
        each entry with its session and, where it has a NIS, the session's gate."""
        record = self.store.get(session_id)
        config, _ = self._load(record)
        spf = config if isinstance(config, SpfConfig) else config.spf
        gate = chi2_threshold(spf.gate_level, 2)  # what the filter gates a 2-D fix with
        return [
            {**e, "session_id": session_id, "chi2_threshold": None if e["nis"] is None else gate}
            for e in self.store.history(session_id, after, None).entries
        ]

    def records(self, limit: int = 1000) -> tuple[list[SessionRecord], bool]:
        """Live sessions, most recently updated first (the admin list)."""
        return self.store.records(limit)

    def apply_fix(
        self,
        session_id: str,
        measurement: Measurement,
        heading: float | None,
        odometry: Odometry | None = None,
        fix: dict[str, Any] | None = None,
        idem: Idempotency | None = None,
        kind: str = "fix",
    ) -> Committed:
        """Fuse one fix; returns the revision and the reply's posterior summary (the
        stored reply when ``idem`` was applied before: nothing changes then)."""
        out: dict[str, Any] = {}
        if heading is not None:  # what the filter (re)starts from
            measurement = replace(measurement, heading=heading)

        def mutate(old: SessionRecord) -> SessionRecord:
            _check_order(old, measurement.timestamp)
            config, belief = self._load(old)
            gap = None if belief is None else measurement.timestamp - belief.timestamp
            flt = self._filter(config)
            fresh = belief is None or (gap is not None and gap > self.defaults.max_gap_s)
            stored = None if fresh else old.start_anchor  # a fresh start drops the anchor
            anchor = None if stored is None else Anchor.from_dict(stored)
            if fresh or anchor is not None:  # a start, or one still waiting for a heading
                posterior, anchor = _start(flt, config, measurement, anchor)
                update = None
            else:  # a (re)start discards the belief, so odometry is fused only here
                if odometry is not None:
                    belief = flt.update_odometry(belief, odometry).posterior  # type: ignore[arg-type]
                update = flt.update(belief, measurement)  # type: ignore[arg-type]
                posterior = update.posterior
            restarted = update is None or update.restarted
            out.update(summarize(posterior, update, restarted=restarted, fix=fix))
            out["heading_known"] = anchor is None
            new = _advance(old, config, posterior, measurement.timestamp, out)
            return replace(new, start_anchor=None if anchor is None else anchor.to_dict())

        return self._commit(session_id, kind, measurement.timestamp, mutate, out, idem)

    def apply_no_fix(
        self,
        session_id: str,
        timestamp: float,
        odometry: Odometry | None = None,
        fix: dict[str, Any] | None = None,
        idem: Idempotency | None = None,
    ) -> Committed:
        """A frame without a fix: predict (and fuse odometry) to its time."""
        out: dict[str, Any] = {}

        def mutate(old: SessionRecord) -> SessionRecord:
            _check_order(old, timestamp)
            config, belief = self._load(old)
            if belief is None:
                out.update(
                    {
                        "timestamp": timestamp,
                        "posterior": None,
                        "update": None,
                        "fix": fix,
                        "support": None if fix is None else fix.get("support"),
                        "restarted": False,
                        "heading_known": False,
                    }
                )
                return replace(
                    old, last_timestamp=timestamp, n_frames=old.n_frames + 1, last=dict(out)
                )
            flt = self._filter(config)
            update = flt.update_odometry(belief, odometry) if odometry is not None else None  # type: ignore[arg-type]
            posterior = flt.predict(update.posterior if update else belief, timestamp)  # type: ignore[arg-type]
            out.update(summarize(posterior, None, restarted=False, fix=fix))
            out["heading_known"] = old.start_anchor is None
            return _advance(old, config, posterior, timestamp, out)

        return self._commit(session_id, "frame", timestamp, mutate, out, idem)

    def _load(
        self, record: SessionRecord
    ) -> tuple[SpfConfig | GsfConfig, SpfBelief | GsfBelief | None]:
        if record.state is None:
            return self._config(record.filter, record.options["config"]), None
        kind, config, belief = filter_state_parts(record.state)
        return self._config(kind, config), belief

    def _config(self, kind: str, stored: dict[str, Any]) -> SpfConfig | GsfConfig:
        key = (kind, repr(stored))
        config = self._configs.get(key)
        if config is None:
            config = (SpfConfig if kind == "spf" else GsfConfig).from_dict(stored)
            if len(self._configs) >= CONFIGS_KEPT:
                self._configs.clear()
                self._config_filters.clear()
            self._configs[key] = config
            self._config_filters[id(config)] = (config, self._filter(config))
        return config


def _start(
    flt: SigmaPointFilter | GaussianSumFilter,
    config: SpfConfig | GsfConfig,
    fix: Measurement,
    anchor: Anchor | None,
) -> tuple[SpfBelief | GsfBelief, Anchor | None]:
    """A (re)start from ``fix``, and the anchor still waiting for a heading (None: known).

    With a heading (the matched image's, or the client's) the filter starts from it.
    Without one the first such fix becomes the anchor and the filter starts from each
    fix with the heading unknown, until the displacement from the anchor is significant;
    then it starts from the heading and speed of that displacement (``filters/start.py``).
    """
    spf = config if isinstance(config, SpfConfig) else config.spf
    prior = spf.prior
    if fix.heading is not None:
        return flt.initialize(fix), None
    if anchor is None:
        return flt.initialize(fix, start=unknown_motion(prior)), Anchor.of(fix)
    motion = motion_between(anchor, fix, prior.yaw_rate_std, spf.noise.accel_std)
    if motion is None:
        return flt.initialize(fix, start=unknown_motion(prior)), anchor
    return flt.initialize(fix, start=motion), None


def _check_order(record: SessionRecord, timestamp: float) -> None:
    if record.last_timestamp is not None and timestamp < record.last_timestamp:
        raise SessionConflict(
            f"frame timestamp {timestamp} is older than the session's last ({record.last_timestamp})",
            detail={"last_timestamp": record.last_timestamp, "timestamp": timestamp},
        )


def _advance(
    old: SessionRecord,
    config: SpfConfig | GsfConfig,
    posterior: SpfBelief | GsfBelief,
    t: float,
    out: dict[str, Any],
) -> SessionRecord:
    return replace(
        old,
        state=filter_state_to_dict(config, posterior),
        last_timestamp=t,
        n_frames=old.n_frames + 1,
        last=dict(out),
    )


def feed_event(
    done: Committed, kind: str, timestamp: float, out: dict[str, Any], idem: Idempotency | None
) -> dict[str, Any]:
    """A committed update as the live feed announces it: its history entry as stored
    (revision, commit time, key first), its session and the NIS gate it was judged by."""
    assert done.record is not None
    update = out.get("update")
    return {
        "revision": done.revision,
        "committed_at": done.record.updated_at,
        "idempotency_key": None if idem is None else idem.key,
        **history_entry(kind, timestamp, out),
        "session_id": done.session_id,
        "chi2_threshold": None if update is None else update["chi2_threshold"],
    }


def history_entry(kind: str, timestamp: float, out: dict[str, Any]) -> dict[str, Any]:
    """One update as the session's history keeps it (the store adds revision, commit
    time and idempotency key): what came in, whether the filter took it, and after."""
    update, posterior = out.get("update"), out.get("posterior")
    position = (out.get("fix") or {}).get("position")
    if posterior is None:
        status = "waiting"  # a frame without a fix before the session's first fix
    elif position is None:
        status = "predicted"  # a frame without a fix
    elif update is None:
        status = "started"
    elif out.get("restarted"):
        status = "restarted"  # from this fix, after a run of gate failures
    elif update["rejected"]:
        status = "rejected"
    else:
        status = "fused" if update["passed"] else "fused_failing_gate"
    return {
        "kind": kind,
        "timestamp": timestamp,
        "status": status,
        "accepted": status in ("started", "restarted", "fused", "fused_failing_gate"),
        "nis": None if update is None else update["nis"],
        "fix_position": position,
        "posterior": None
        if posterior is None
        else {"mean": posterior["mean"], "covariance": posterior["covariance"]},
    }


def summarize(
    belief: SpfBelief | GsfBelief,
    update: Update | None,
    restarted: bool,
    fix: dict[str, Any] | None,
) -> dict[str, Any]:
    """The posterior as the API reports it (JSON-compatible)."""
    summary = belief.summary()
    pos = belief_position(belief)
    areas = credible_area(pos, CREDIBLE_LEVELS, n_samples=AREA_SAMPLES)
    components = None
    if isinstance(belief, GsfBelief):
        m = belief.reported_mixture()  # with the persistent fix error, like the summary
        components = [
            {"weight": float(w), "mean": mu.tolist(), "covariance": c.tolist()}
            for w, mu, c in zip(m.weights, m.means, m.covs, strict=True)
        ]
    return {
        "timestamp": belief.timestamp,
        "posterior": {
            "mean": {
                k: float(v)
                for k, v in zip(
                    ("x", "y", "heading", "speed", "yaw_rate"), summary.mean, strict=True
                )
            },
            "covariance": summary.cov.tolist(),
            "position_covariance": summary.cov[:2, :2].tolist(),
            "components": components,
            "credible_area_m2": {
                str(c): float(a) for c, a in zip(CREDIBLE_LEVELS, areas, strict=True)
            },
        },
        "update": None
        if update is None
        else {
            "nis": float(update.nis),
            "chi2_threshold": float(update.chi2_threshold),
            "passed": bool(update.passed),
            "rejected": bool(update.rejected),
            "failed_in_a_row": int(update.posterior.failed_run),
            "innovation": np.asarray(update.innovation).tolist(),
        },
        "restarted": restarted,
        "fix": fix,
        # the fused fix's support flag (None for a client's own fix or a no-fix)
        "support": None if fix is None else fix.get("support"),
    }
