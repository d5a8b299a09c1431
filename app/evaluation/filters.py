"""The paper's filter evaluation (Table II): d_err and covariance credibility.

Held-out query traversals are localized against the remaining database traversals
(the winner of their cached pair runs, ``crossval.winner_run``; a corrupted run through
``crossval.query_run``) and run in time order through four filters; in the product
mode a clean run's fixes carry their support flag and the model methods take
extrapolated fixes widened, as the service serves them (the paper's mode has no flag):

1. ``baseline+spf``: SPF with one constant covariance per condition, tuned on
   validation data (leave-one-out runs inside the database: the scale of the
   validation errors' covariance that minimises the validation d_err);
2. ``gaussian+spf``: SPF with R from the Gaussian error model of each fix, its
   persistent part carried beside the state (``Measurement.persistent_fraction``);
3. ``baseline+gsf``: GSF with one constant 3-component mixture per condition, fitted
   to the validation errors;
4. ``gmm+gsf``: GSF with the GMM error model of each fix, persistent part as in 2.

``gaussian+spf:independent`` and ``gmm+gsf:independent`` are 2 and 4 with every fix
treated as independent (the paper's filters).

d_err is the mean distance between the posterior mean and the truth over the frames
after the first fix; credibility at c is the fraction of those frames whose true
position lies in the posterior's region of probability c (chi-square ellipse for a
Gaussian, highest-density region for a mixture).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from app.domain.calibration.metrics import block_length, bootstrap_mean_ci
from app.domain.error_model.config import ErrorModelConfig
from app.domain.error_model.support import Support, widen_gaussian, widen_gmm
from app.domain.filters import (
    FILTER_PRESETS,
    PRODUCT_DEFAULTS,
    GaussianSumFilter,
    GsfConfig,
    SigmaPointFilter,
    SpfConfig,
    paper_config,
    product_config,
)
from app.domain.filters.credibility import belief_position, credible_level
from app.domain.types import Gaussian, GaussianMixture, Measurement, rotation
from app.pipeline.crossval import QueryRun, ego_error, winner_run
from app.pipeline.modelbuild import (
    BOOTSTRAP_BLOCK_S,
    Workspace,
    condition_statistics,
    fit_condition_classifier,
    fit_models,
)
from app.pipeline.support import run_support
from app.services.localizer import FUSION_MIN_INLIERS
from app.storage.bundle import open_bundle

log = logging.getLogger("credloc.eval_filters")
LEVELS = (0.68, 0.95, 0.997)
METHODS = ("baseline+spf", "gaussian+spf", "baseline+gsf", "gmm+gsf")
# the model methods with every fix treated as independent (persistent_fraction 0): the
# paper's filters, kept beside the defaults to show what the persistent error does
INDEPENDENT = ("gaussian+spf:independent", "gmm+gsf:independent")
SCALE_GRID = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0)


@dataclass(frozen=True)
class FixNoise:
    """One fix's error model as a filter takes it (``Measurement``'s noise fields)."""

    error: Gaussian
    mixture: GaussianMixture | None = None
    persistent_fraction: float = 0.0
    wrong_place_prob: float = 0.0
    wrong_place_cov: npt.NDArray[np.float64] | None = None
    hypotheses: GaussianMixture | None = None  # an extrapolated fix's widened Gaussian

    def measurement(self, run: QueryRun, i: int, gsf: bool) -> Measurement:
        """Frame ``i``'s fix with this noise (the mixture only for a GSF, the widened
        Gaussian's hypotheses only for an SPF)."""
        return Measurement(float(run.timestamp[i]), run.fix_xy[i], self.error,
                           self.mixture if gsf else None,
                           persistent_fraction=self.persistent_fraction,
                           heading=float(run.match_heading[i]),
                           wrong_place_prob=self.wrong_place_prob,
                           wrong_place_cov=self.wrong_place_cov,
                           error_hypotheses=None if gsf else self.hypotheses)  # fmt: skip


# frame index -> that frame's fix noise
NoiseFn = Callable[[int], FixNoise]


@dataclass(frozen=True)
class FilterRun:
    """Posterior track of one filter over one query run."""

    method: str
    mean_xy: npt.NDArray[np.float64]  # (N, 2), NaN before the first fix
    level_of_truth: npt.NDArray[np.float64]  # (N,) smallest credible level holding the truth
    started: npt.NDArray[np.bool_]
    n_rejected: int = 0  # fixes the chi-square gate kept out (reject_outliers only)
    n_restarts: int = 0  # track-loss restarts (restart_after fixes in a row failed the gate)

    def distances(self, truth: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """Distance (m) from the posterior mean to the truth at each scored frame."""
        s = self.started
        return np.asarray(np.linalg.norm(self.mean_xy[s] - truth[s], axis=1))

    def d_err(self, truth: npt.NDArray[np.float64]) -> float | None:
        """Mean distance error over the frames after the first fix; None if there was none."""
        return float(np.mean(self.distances(truth))) if self.started.any() else None

    def credibility(self) -> dict[str, float | None]:
        lv = self.level_of_truth[self.started]
        return {str(c): float(np.mean(lv <= c)) if lv.size else None for c in LEVELS}

    def summary(self, truth: npt.NDArray[np.float64], block: int) -> dict[str, Any]:
        """The JSON entry of one method: d_err, credibility, their intervals, counts."""
        return {
            "d_err_m": self.d_err(truth),
            "credibility": self.credibility(),
            **self.intervals(truth, block),
            "bootstrap_block": block,
            "n_scored": int(self.started.sum()),
            "n_rejected": self.n_rejected,
            "n_restarts": self.n_restarts,
        }

    def intervals(self, truth: npt.NDArray[np.float64], block: int) -> dict[str, Any]:
        """95 % circular-block-bootstrap intervals of d_err and the credibility (runs of
        ``block`` consecutive scored frames: the track's errors persist, so frames are
        not independent draws); None where nothing was scored."""
        s = self.started
        if not s.any():
            return {"d_err_ci_m": None, "credibility_ci": dict.fromkeys(map(str, LEVELS))}
        dist = self.distances(truth)
        inside = self.level_of_truth[s][:, None] <= np.asarray(LEVELS)[None, :]
        lo, hi = bootstrap_mean_ci(np.column_stack([dist, inside]), block=block)
        return {
            "d_err_ci_m": [float(lo[0]), float(hi[0])],
            "credibility_ci": {
                str(c): [float(lo[1 + i]), float(hi[1 + i])] for i, c in enumerate(LEVELS)
            },
        }


def motion_preset_name(run: QueryRun) -> str:
    """car or pedestrian, from the traversal's own typical speed."""
    dist = np.linalg.norm(np.diff(run.true_xy, axis=0), axis=1).sum()
    duration = float(run.timestamp[-1] - run.timestamp[0]) or 1.0
    return "car" if dist / duration > 3.0 else "pedestrian"


def motion_preset(run: QueryRun) -> SpfConfig:
    """car or pedestrian process noise, from the traversal's own typical speed."""
    return FILTER_PRESETS[motion_preset_name(run)]


def filter_settings(
    run: QueryRun,
    paper: bool,
    reject_outliers: bool | None,
    restart_after: int | None,
    noise_scale: float | None = None,
) -> SpfConfig:
    """The run's preset with the paper's Table II settings (every fix fused) or the
    product defaults a session gets (``filters.config.PRODUCT_DEFAULTS``); a given
    ``reject_outliers`` / ``restart_after`` overrides either, ``noise_scale`` the
    product's process-noise scale."""
    name = motion_preset_name(run)
    cfg = paper_config(name) if paper else product_config(name, noise_scale=noise_scale)
    return replace(
        cfg,
        reject_outliers=cfg.reject_outliers if reject_outliers is None else reject_outliers,
        restart_after=cfg.restart_after if restart_after is None else restart_after,
    )


def mode_error_model_config(config: ErrorModelConfig, paper: bool) -> ErrorModelConfig:
    """The error models a mode fits: the paper's Gaussian R covers the wrong places (no
    rate beside it); the product's is the right-place R with the wrong-place rate."""
    if not paper:
        return config
    return replace(config, gaussian=replace(config.gaussian, separate_wrong_places=False))


def run_filter(
    run: QueryRun,
    noise: NoiseFn,
    config: SpfConfig,
    gsf: bool,
    method: str,
    hdr_samples: int = 5000,
    centre_mixture: bool = False,
) -> FilterRun:
    """Feed a query run's fixes in time order; score the posterior after each frame.
    ``centre_mixture``: the GSF's product update (``GsfConfig.centre_mixture``)."""
    flt: SigmaPointFilter | GaussianSumFilter = (
        GaussianSumFilter(GsfConfig(spf=config, centre_mixture=centre_mixture))
        if gsf
        else SigmaPointFilter(config)
    )
    n = len(run.status)
    mean = np.full((n, 2), np.nan)
    level = np.ones(n)
    started = np.zeros(n, bool)
    belief = None
    rejected = restarts = 0
    for i in range(n):
        t = float(run.timestamp[i])
        if run.ok[i]:
            m = noise(i).measurement(run, i, gsf)
            if belief is None:
                belief = flt.initialize(m)
            else:
                update = flt.update(belief, m)  # type: ignore[arg-type]
                belief = update.posterior
                rejected += int(update.rejected)
                restarts += int(update.restarted)
        elif belief is not None:
            belief = flt.predict(belief, t)  # type: ignore[arg-type]
        if belief is None:
            continue
        started[i] = True
        pos = belief_position(belief)
        mean[i] = pos.mean if isinstance(pos, Gaussian) else pos.moment_matched().mean
        level[i] = float(
            np.asarray(credible_level(pos, run.true_xy[i], n_samples=hdr_samples)).reshape(-1)[0]
        )
    return FilterRun(method, mean, level, started, rejected, restarts)


def _validation_errors(
    ws: Workspace, database: Sequence[str], condition: str
) -> npt.NDArray[np.float64]:
    """Ego-frame errors of validation runs: database traversals of ``condition``, LOO."""
    errs = []
    same = [t for t in database if ws.bundle.info(t).condition == condition] or list(database)
    for held in same:
        rest = [t for t in database if t != held]
        run = ws_query_run(ws, held, rest)
        ok = np.flatnonzero(run.ok)
        errs.append(
            np.array([ego_error(run.fix_xy[i], run.true_xy[i], run.match_heading[i]) for i in ok])
        )
    return np.concatenate(errs) if errs else np.zeros((0, 2))


def _or_inf(x: float | None) -> float:
    return float("inf") if x is None else x


def ws_query_run(
    ws: Workspace, query: str, database: Sequence[str], corrupt: Any = None
) -> QueryRun:
    """``query`` against ``database``: the winner of its (cached) pair runs, what the
    service's per-traversal verification answers and the calibration evaluation
    scores; a corrupted run is localized again (its corrupted frames re-extracted)."""
    from app.pipeline.crossval import query_run

    if corrupt is None:
        return winner_run(ws.pair_runs(query, database))
    return query_run(ws.localizer, ws.cache_dir, query, database, corrupt, ws.workers)


def constant_noise(
    run: QueryRun, cov_ego: npt.NDArray[np.float64], mix_ego: GaussianMixture | None
) -> NoiseFn:
    """Constant ego-frame noise rotated by each fix's matched heading."""

    def noise(i: int) -> FixNoise:
        R = rotation(float(run.match_heading[i]))
        g = Gaussian(np.zeros(2), R @ cov_ego @ R.T)
        if mix_ego is None:
            return FixNoise(g)
        means = mix_ego.means @ R.T
        covs = np.einsum("ij,kjl,ml->kim", R, mix_ego.covs, R)
        return FixNoise(g, GaussianMixture(mix_ego.weights, means, covs))

    return noise


def tune_constant_cov(
    ws: Workspace, database: Sequence[str], condition: str, config: SpfConfig
) -> tuple[npt.NDArray[np.float64], GaussianMixture]:
    """Per-condition constant covariance (scale tuned on validation d_err) and mixture."""
    from sklearn.mixture import GaussianMixture as SkGmm

    errs = _validation_errors(ws, database, condition)
    base = np.cov(errs.T) + 0.25 * np.eye(2) if len(errs) > 2 else np.eye(2)
    same = [t for t in database if ws.bundle.info(t).condition == condition] or list(database)
    held = same[0]
    val = ws_query_run(ws, held, [t for t in database if t != held])
    best = min(
        SCALE_GRID,
        key=lambda s: _or_inf(
            run_filter(val, constant_noise(val, s * base, None), config, False, "tune").d_err(
                val.true_xy
            )
        ),
    )
    k = min(3, max(1, len(errs) // 10))
    sk = SkGmm(k, covariance_type="full", reg_covar=0.25, random_state=0).fit(errs)
    mix = GaussianMixture(sk.weights_ / sk.weights_.sum(), sk.means_, sk.covariances_)
    return best * base, mix


def model_noise(
    run: QueryRun,
    models: dict[str, Any],
    conditions: Sequence[str | None],
    kind: str,
    persistent: bool = True,
    support: Mapping[int, Support] | None = None,
) -> NoiseFn:
    """Each fix's error from its matched traversal's model (the Gaussian's wrong-place
    probability with it); ``persistent`` False drops the persistent fraction (every fix
    independent, as in the paper). A frame whose ``support`` is extrapolated gets the
    widened answer, as the service serves it."""

    def noise(i: int) -> FixNoise:
        model = models[str(run.match_traversal[i])]
        u = model.predict(int(run.n_kpm[i]), float(run.match_heading[i]), kind=kind,
                          group=model.group_for(conditions[i]))  # fmt: skip
        s = (support or {}).get(i)
        hypotheses = None
        if s is not None and s.extrapolated:
            u = widen_gaussian(u, s) if kind == "gaussian" else widen_gmm(u, s)
            hypotheses = u.mixture if kind == "gaussian" else None
        return FixNoise(u.as_gaussian(), u.mixture, u.persistent_fraction if persistent else 0.0,
                        u.wrong_place_prob, u.wrong_place_cov(), hypotheses)  # fmt: skip

    return noise


def frame_support(
    ws: Workspace, run: QueryRun, models: dict[str, Any], query: str,
    database: Sequence[str], conditions: Sequence[str | None],
) -> dict[int, Support]:  # fmt: skip
    """Support of each fixed frame of a clean run built from its pair runs, by frame,
    with the other traversals' fixes rotated into the map frame (the filters' frame)."""
    pairs = ws.pair_runs(query, database)
    sup = run_support(models, pairs, ws.conditions, list(conditions))
    out = {}
    for i, s in zip(np.flatnonzero(run.ok), sup.supports, strict=True):
        R = rotation(float(run.match_heading[i]))  # votes are in the winner's ego frame
        votes = tuple(replace(v, offset=R @ v.offset, covariance=R @ v.covariance @ R.T)
                      for v in s.votes)  # fmt: skip
        out[int(i)] = replace(s, votes=votes)
    return out


@dataclass
class FilterEvaluation:
    """What the evaluation of one bundle shares across its held-out queries: the
    workspace (caches), the database, the error models fitted on it in the mode's
    configuration, and the condition classifier."""

    bundle: Any
    ws: Workspace
    database: list[str]
    models: dict[str, Any]
    clf: Any

    @classmethod
    def open(
        cls,
        bundle_root: Path,
        queries: Sequence[str],
        paper: bool = False,
        config: ErrorModelConfig | None = None,
        pair_stride: int = 1,
        fusion_floor: int | None = None,
    ) -> FilterEvaluation:
        """``fusion_floor``: fixes from this n_kpm on, the localizer's turned-down
        candidates too (None: the mode's, ``FUSION_MIN_INLIERS`` in the product mode,
        the localizer's floor alone in the paper's); the error models are fitted on the
        same fixes."""
        bundle = open_bundle(bundle_root, require=("features", "index"))
        unknown = [q for q in queries if q not in bundle.traversal_names()]
        if unknown:
            raise KeyError(
                f"unknown query traversals {unknown}; bundle has {bundle.traversal_names()}"
            )
        database = [t for t in bundle.traversal_names("database") if t not in queries]
        if len(database) < 2:
            raise ValueError("need at least two database traversals besides the queries")
        ws = Workspace.open(bundle, list(database) + list(queries), stride=pair_stride)
        ws.fusion_floor = (
            (None if paper else FUSION_MIN_INLIERS) if fusion_floor is None else fusion_floor
        )
        config = mode_error_model_config(config or ErrorModelConfig(), paper)
        models = fit_models(ws.pair_records(database, source=config.records), config, database,
                            pairs=ws.pair_records(database, source="pairs"))  # fmt: skip
        clf = fit_condition_classifier(bundle, database, ws.cache_dir)
        return cls(bundle, ws, database, models, clf)

    def query(self, q: str, corrupt: Any = None) -> tuple[QueryRun, Sequence[str | None]]:
        """The held-out query's run (cached) and its per-frame estimated conditions."""
        run = ws_query_run(self.ws, q, self.database, corrupt)
        return run, self.clf.predict(condition_statistics(self.bundle, q, self.ws.cache_dir))

    def specs(
        self,
        q: str,
        run: QueryRun,
        est: Sequence[str | None],
        spf_cfg: SpfConfig,
        methods: Sequence[str] = (*METHODS, *INDEPENDENT),
        support: Mapping[int, Support] | None = None,
    ) -> list[tuple[NoiseFn, bool, str]]:
        """(noise, GSF?, method) for each of ``methods``: the four methods, then the two
        model methods with every fix independent (the paper's filters). The baselines'
        constant noise is tuned with ``spf_cfg`` (the same mode)."""
        cov_c: npt.NDArray[np.float64] | None = None
        mix_c: GaussianMixture | None = None
        if any(m.startswith("baseline") for m in methods):
            condition = self.bundle.info(q).condition
            cov_c, mix_c = tune_constant_cov(self.ws, self.database, condition, spf_cfg)
        out: list[tuple[NoiseFn, bool, str]] = []
        for m in methods:
            gsf = m.startswith(("baseline+gsf", "gmm+gsf"))
            if m.startswith("baseline"):
                assert cov_c is not None
                noise = constant_noise(run, cov_c, mix_c if gsf else None)
            else:
                kind = "gmm" if gsf else "gaussian"
                persistent = not m.endswith(":independent")  # the paper's filters: no flag
                noise = model_noise(run, self.models, est, kind, persistent,
                                    support if persistent else None)  # fmt: skip
            out.append((noise, gsf, m))
        return out


def evaluate_filters(
    bundle_root: Path,
    queries: Sequence[str],
    corrupt: str | None = None,
    out_dir: Path | None = None,
    config: ErrorModelConfig | None = None,
    seed: int = 0,
    pair_stride: int = 1,
    reject_outliers: bool | None = None,
    restart_after: int | None = None,
    paper: bool = False,
    fusion_floor: int | None = None,
) -> dict[str, Any]:
    """``credloc evaluate filters``: the four methods on each held-out query traversal.

    ``paper`` False (the default) runs what a session gets: the product defaults of the
    run's motion preset (``filters.config.PRODUCT_DEFAULTS``: gate on, its restart) and
    the Gaussian model's right-place R with the wrong-place probability beside it,
    and the localizer's turned-down candidates from ``FUSION_MIN_INLIERS`` on as fixes
    (weak fixes; the error models fitted on the same; sessions do not take them yet).
    ``paper`` True runs the paper's Table II settings: every fix fused (the restart
    on, ``RESTART_AFTER``) and an R that covers the wrong places. ``reject_outliers``
    (the chi-square gate: fixes failing the NIS test are not fused) and
    ``restart_after`` K (restart from the fix that makes K in a row fail the gate; 0:
    never) override the mode's; ``fusion_floor`` the n_kpm from which a no-fix's
    turned-down candidate is a fix (``FilterEvaluation.open``)."""
    ev = FilterEvaluation.open(bundle_root, queries, paper, config, pair_stride, fusion_floor)
    report: dict[str, Any] = {}
    tracks: dict[str, tuple[QueryRun, list[FilterRun]]] = {}
    for q in queries:
        run, est = ev.query(q, _corruption(ev.bundle, q, corrupt, seed))
        support: dict[int, Support] = {}
        if corrupt is None and not paper:  # each fix's support flag from its pair runs
            support = frame_support(ev.ws, run, ev.models, q, ev.database, list(est))
        spf_cfg = filter_settings(run, paper, reject_outliers, restart_after)
        centre = not paper and PRODUCT_DEFAULTS[motion_preset_name(run)].centre_mixture
        runs = [run_filter(run, noise, spf_cfg, gsf, name, centre_mixture=centre)
                for noise, gsf, name in ev.specs(q, run, est, spf_cfg, support=support)]  # fmt: skip
        block = block_length(run.timestamp, BOOTSTRAP_BLOCK_S)
        report[q] = {r.method: r.summary(run.true_xy, block) for r in runs}
        report[q]["measurement"] = _measurement_stats(run, runs[0].started)
        if not paper:  # the paper's output keeps its Table II keys, bit for bit
            report[q]["measurement"]["extrapolated_fraction"] = (
                float(np.mean([v.extrapolated for v in support.values()])) if support else None
            )
            floor = ev.ws.localizer_floor  # fixes below it: turned-down candidates
            report[q]["measurement"]["weak_fixes"] = int(np.sum(run.ok & (run.n_kpm < floor)))
            report[q]["settings"] = _settings_of(spf_cfg, motion_preset_name(run))
            report[q]["settings"]["fusion_min_inliers"] = ev.ws.fusion_floor
        tracks[q] = (run, runs)
    if out_dir is not None:
        from app.evaluation.filter_report import write_filter_artifacts

        write_filter_artifacts(report, tracks, Path(out_dir), ev.bundle, corrupt)
    report["across_drives"] = _across_drives(report, tracks, ev.bundle, out_dir, corrupt)
    return report


def _across_drives(report: dict[str, Any], tracks: dict[str, Any], bundle: Any,
                   out_dir: Path | None, corrupt: str | None) -> dict[str, Any]:  # fmt: skip
    """Pooled over the held-out drives per condition and overall (``filter_fleet``);
    with ``out_dir``, its table is appended to the markdown and the JSON rewritten."""
    from app.evaluation.filter_fleet import filter_fleet_markdown, filters_across_drives
    from app.storage.atomic import atomic_write_json

    conditions = {q: bundle.info(q).condition for q in tracks}
    blocks = {q: int(report[q][METHODS[0]]["bootstrap_block"]) for q in tracks}
    fleet = filters_across_drives(tracks, conditions, blocks)
    if out_dir is not None:  # the files write_filter_artifacts wrote, with the fleet rows
        tag = corrupt or "clean"
        md = Path(out_dir) / f"filters_{tag}.md"
        md.write_text(md.read_text() + "\nAcross drives (every scored frame of each "
                      "group's held-out drives):\n\n" + filter_fleet_markdown(fleet))  # fmt: skip
        atomic_write_json(Path(out_dir) / f"filters_{tag}.json", {**report, "across_drives": fleet})
    return fleet


def _settings_of(cfg: SpfConfig, preset: str) -> dict[str, Any]:
    return {"mode": "product", "preset": preset, "gate_level": cfg.gate_level,
            "reject_outliers": cfg.reject_outliers, "restart_after": cfg.restart_after,
            "noise_scale": PRODUCT_DEFAULTS[preset].noise_scale,
            "gsf_centre_mixture": PRODUCT_DEFAULTS[preset].centre_mixture,
            "heading_std": cfg.heading_std, "yaw_rate_time_constant": cfg.yaw_rate_time_constant,
            "speed_time_constant": cfg.speed_time_constant}  # fmt: skip


def _measurement_stats(run: QueryRun, scored: npt.NDArray[np.bool_]) -> dict[str, Any]:
    """The fixes' own figures; ``mean_error_m`` over the fixes among the frames d_err
    scores (``scored``: from the first fix on, so every fix)."""
    ok = run.ok & scored
    err = np.linalg.norm(run.fix_xy[ok] - run.true_xy[ok], axis=1)
    return {
        "n_frames": int(len(ok)),
        "fix_rate": float(run.ok.mean()),
        "mean_error_m": float(err.mean()) if err.size else None,
        "corrupted_fraction": float(run.corrupted.mean()),
        "condition": run.query_condition,
    }


def _corruption(bundle: Any, query: str, kind: str | None, seed: int) -> Any:
    """(name, frames, fn) for crossval.query_run: ~5 % of frames along a few stretches."""
    if kind is None:
        return None
    from app.sim.corruptions import CORRUPTIONS, choose_segments

    name = {"saltpepper": "salt_pepper"}.get(kind, kind)
    if name not in CORRUPTIONS:
        raise ValueError(f"unknown corruption {kind!r}; choose blur or saltpepper")
    apply = CORRUPTIONS[name]
    idx = choose_segments(len(bundle.table(query)), fraction=0.05, seed=seed)
    # the same per-frame seeding as sim.corruptions.corrupt_frames
    return (name, idx, lambda img, i: apply(img, np.random.default_rng([seed, int(i)])))
