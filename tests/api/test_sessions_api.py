"""Sessions over HTTP through the real app (lifespan runs)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.config import Settings
from app.main import create_app


@pytest.fixture
def client(gardens_point_map: Path):
    with TestClient(create_app(Settings(map_dir=gardens_point_map))) as c:
        yield c


def _fix(t: float, x: float, **extra) -> dict:
    return {
        "timestamp": t,
        "position": {"x": x, "y": 0.0},
        "covariance": [[1.0, 0.0], [0.0, 1.0]],
        "heading": 0.0,
        **extra,
    }


def test_session_lifecycle(client: TestClient) -> None:
    r = client.post("/v1/sessions", json={"vehicle_id": "car-1", "filter": "gsf"})
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    for k in range(5):
        r = client.post(f"/v1/sessions/{sid}/fixes", json=_fix(k * 0.5, 5.0 * k))
        assert r.status_code == 200, r.text
    body = r.json()
    assert body["revision"] == 5 and body["update"]["nis"] >= 0
    assert set(body["posterior"]["credible_area_m2"]) == {"0.68", "0.95", "0.997"}
    got = client.get(f"/v1/sessions/{sid}").json()
    assert got["n_frames"] == 5 and got["last"]["posterior"] == body["posterior"]
    assert client.delete(f"/v1/sessions/{sid}").status_code == 204
    assert client.get(f"/v1/sessions/{sid}").status_code == 404
    assert "credloc_live_sessions 0.0" in client.get("/metrics").text


def test_fix_with_mixture_only(client: TestClient) -> None:
    sid = client.post("/v1/sessions", json={"vehicle_id": "v", "filter": "gsf"}).json()["id"]
    gmm = [
        {"weight": 0.8, "mean": [0.0, 0.0], "covariance": [[1.0, 0.0], [0.0, 1.0]]},
        {"weight": 0.2, "mean": [3.0, 0.0], "covariance": [[9.0, 0.0], [0.0, 9.0]]},
    ]
    r = client.post(
        f"/v1/sessions/{sid}/fixes",
        json={"timestamp": 0.0, "position": {"x": 1, "y": 2}, "gmm": gmm},
    )
    assert r.status_code == 200, r.text
    assert len(r.json()["posterior"]["components"]) >= 1


def test_a_localize_mixture_with_its_wrong_place_floor_round_trips(client: TestClient) -> None:
    """The /v1/localize ``gmm`` list, floor included, is accepted as a fix's mixture;
    the floor stays out of the covariance the fix gets, so the track stays tight."""
    core = [{"weight": 0.7, "mean": [0.0, 0.0], "covariance": [[1.0, 0.0], [0.0, 1.0]],
             "wrong_place": False},
            {"weight": 0.3 - 1e-3, "mean": [0.0, 0.0], "covariance": [[4.0, 0.0], [0.0, 4.0]],
             "wrong_place": False}]  # fmt: skip
    floor = {"weight": 1e-3, "mean": [0.0, 0.0], "covariance": [[4e4, 0.0], [0.0, 4e4]],
             "wrong_place": True}  # fmt: skip
    spread = {}
    for name, gmm in (
        ("marked", [*core, floor]),
        ("unmarked", [*core, {**floor, "wrong_place": False}]),
    ):
        sid = client.post("/v1/sessions", json={"vehicle_id": name, "filter": "gsf"}).json()["id"]
        for k in range(4):
            r = client.post(f"/v1/sessions/{sid}/fixes", json={
                "timestamp": float(k), "position": {"x": 10.0 * k, "y": 0.0}, "gmm": gmm,
                "heading": 0.0, "persistent_fraction": 0.5})  # fmt: skip
            assert r.status_code == 200, r.text
        spread[name] = r.json()["posterior"]["credible_area_m2"]["0.68"]
    assert spread["marked"] < 50.0 < spread["unmarked"]


@pytest.mark.parametrize(
    "payload, where",
    [
        ({"timestamp": 0.0, "position": {"x": 0, "y": 0}}, "covariance or a gmm"),
        (_fix(0.0, 0.0, covariance=[[1, 2], [2, 1]]), "positive definite"),
        (_fix(0.0, 0.0, covariance=[[1, 0], [0.5, 1]]), "symmetric"),
        (_fix(0.0, 0.0, covariance=[[1, 0, 0], [0, 1, 0]]), "2x2"),
        ({**_fix(0.0, 0.0), "timestamp": "soon"}, "timestamp"),
        ({**_fix(0.0, 0.0), "colour": "red"}, "colour"),
        (
            {
                "timestamp": 0,
                "position": {"x": 0, "y": 0},
                "gmm": [{"weight": 0.5, "mean": [0, 0], "covariance": [[1, 0], [0, 1]]}],
            },
            "sum to 1",
        ),
        (_fix(0.0, 0.0, persistent_fraction=1.0), "persistent_fraction"),
    ],
    ids=[
        "no-uncertainty",
        "indefinite",
        "asymmetric",
        "shape",
        "timestamp-type",
        "unknown-field",
        "gmm-weights",
        "persistent-fraction",
    ],
)
def test_invalid_fix_is_422_and_changes_nothing(
    client: TestClient, payload: dict, where: str
) -> None:
    sid = client.post("/v1/sessions", json={"vehicle_id": "v"}).json()["id"]
    r = client.post(f"/v1/sessions/{sid}/fixes", json=payload)
    assert r.status_code == 422
    err = r.json()["error"]
    assert err["code"] == "invalid_parameters" and where in str(err["detail"])
    assert client.get(f"/v1/sessions/{sid}").json()["revision"] == 0


def test_a_persistent_fix_error_widens_the_reported_posterior(client: TestClient) -> None:
    # same fixes, once as independent and once as 75 % persistent: the filter cannot
    # average a persistent offset away, so the reported position stays wider
    areas = {}
    for rho in (0.0, 0.75):
        sid = client.post("/v1/sessions", json={"vehicle_id": "v"}).json()["id"]
        for k in range(8):
            r = client.post(f"/v1/sessions/{sid}/fixes",
                            json=_fix(k * 0.5, 2.0 * k, persistent_fraction=rho))  # fmt: skip
            assert r.status_code == 200, r.text
        post = r.json()["posterior"]
        areas[rho] = post["credible_area_m2"]["0.95"]
        assert np.linalg.eigvalsh(np.array(post["position_covariance"])).min() > 0
    assert areas[0.75] > 1.5 * areas[0.0]


def test_older_frame_is_409(client: TestClient) -> None:
    sid = client.post("/v1/sessions", json={"vehicle_id": "v"}).json()["id"]
    assert client.post(f"/v1/sessions/{sid}/fixes", json=_fix(2.0, 0.0)).status_code == 200
    r = client.post(f"/v1/sessions/{sid}/fixes", json=_fix(1.0, 0.0))
    assert r.status_code == 409 and r.json()["error"]["code"] == "session_conflict"
    assert client.get(f"/v1/sessions/{sid}").json()["revision"] == 1


@pytest.mark.parametrize(
    "method, path, payload",
    [
        ("get", "/v1/sessions/nope", None),
        ("delete", "/v1/sessions/nope", None),
        ("post", "/v1/sessions/nope/fixes", _fix(0, 0)),
    ],
    ids=["get", "delete", "fix"],
)
def test_unknown_session_is_404(client: TestClient, method: str, path: str, payload) -> None:
    r = getattr(client, method)(path, **({"json": payload} if payload else {}))
    assert r.status_code == 404 and r.json()["error"]["code"] == "unknown_session"


@pytest.mark.parametrize(
    "payload",
    [
        {"vehicle_id": ""},
        {"vehicle_id": "v", "filter": "ekf"},
        {"vehicle_id": "v", "options": {"preset": "boat"}},
        {"vehicle_id": "v", "options": {"restart_after": -1}},
        {"vehicle_id": "v", "options": {"restart_after": 2.5}},
        {"vehicle_id": "v", "filter": "spf", "options": {"gsf_components": 3}},
        {"vehicle_id": "v", "options": {"reject_outliers": "yes"}},
    ],
    ids=["empty-vehicle", "filter", "preset", "restart-negative", "restart-fraction",
         "gsf-option-on-spf", "reject-outliers-not-a-bool"],
)  # fmt: skip
def test_invalid_session_create_is_422(client: TestClient, payload: dict) -> None:
    r = client.post("/v1/sessions", json=payload)
    assert r.status_code == 422 and r.json()["error"]["code"] == "invalid_parameters"


@pytest.mark.parametrize("filter_kind", ["spf", "gsf"])
def test_a_run_of_fixes_off_the_track_restarts_the_session(
    client: TestClient, filter_kind: str
) -> None:
    sid = client.post("/v1/sessions", json={"vehicle_id": "v", "filter": filter_kind,
                                            "options": {"restart_after": 3}}).json()["id"]  # fmt: skip
    for k in range(6):
        r = client.post(f"/v1/sessions/{sid}/fixes", json=_fix(k * 0.5, 5.0 * k))
        assert r.status_code == 200 and r.json()["restarted"] is (k == 0)  # first fix starts
    far = [(-900.0, 800.0), (1200.0, -1500.0), (400.0, 300.0)]  # each far from all else
    for i, (x, y) in enumerate(far):
        fix = {**_fix(3.0 + 0.5 * i, x), "position": {"x": x, "y": y}, "heading": 1.0}
        body = client.post(f"/v1/sessions/{sid}/fixes", json=fix).json()
        assert body["update"]["passed"] is False
        assert body["restarted"] is (i == 2)
        assert body["update"]["failed_in_a_row"] == (0 if i == 2 else i + 1)
    post = body["posterior"]["mean"]
    assert abs(post["x"] - 400.0) < 1.0 and abs(post["y"] - 300.0) < 1.0
    assert post["heading"] == pytest.approx(1.0)
    # the stored state carries the run, so the next replica continues it
    got = client.get(f"/v1/sessions/{sid}").json()
    assert got["last"]["restarted"] is True


def test_a_frame_carries_the_persistent_share_of_the_model_its_filter_uses() -> None:
    from app.api.routes.sessions import frame_measurement
    from app.domain.error_model.config import ErrorModelConfig
    from app.domain.error_model.fit import fit_error_models
    from app.domain.error_model.records import ErrorRecords
    from app.domain.types import LocalizationResult, Pose2, VerifiedCandidate
    from app.services.fixes import Located

    rng = np.random.default_rng(0)
    n = 3000  # ten query traversals of 300 frames won by "m": one shared offset + white
    recs = ErrorRecords(
        n_kpm=rng.integers(50, 400, n), err_ego=np.array([1.5, 0.0]) + rng.normal(size=(n, 2)),
        db_traversal=np.full(n, "m"), query_traversal=np.repeat([f"q{k}" for k in range(10)], 300),
        db_condition=np.full(n, "day"), query_condition=np.full(n, "day"), status=np.full(n, "ok"),
    )  # fmt: skip
    model = fit_error_models(recs, ErrorModelConfig())["m"]
    g, m = (model.predict(150, 0.0, kind=k) for k in ("gaussian", "gmm"))
    assert g.persistent_fraction > m.persistent_fraction + 0.1  # the offset is in R only
    w = VerifiedCandidate("m", 3, "img3", Pose2(1.0, 2.0, 0.0), 200, 150, 0.9)
    located = Located(LocalizationResult("ok", w, (w,)), g, m, "day", {}, "v1")
    assert frame_measurement(located, "spf", None, 1.0).persistent_fraction == g.persistent_fraction
    assert frame_measurement(located, "gsf", None, 1.0).persistent_fraction == m.persistent_fraction
    assert (
        frame_measurement(located, "spf", "gmm", 1.0).persistent_fraction == m.persistent_fraction
    )
    # an SPF fed the GMM takes its moments without the wrong-place floor
    assert m.floor_weight > 0.0
    spf_gmm = frame_measurement(located, "spf", "gmm", 1.0)
    np.testing.assert_allclose(spf_gmm.error.cov, m.core_mixture().moment_matched().cov)
    floor_part = m.floor_weight * np.trace(m.mixture.covs[-1])  # what the floor would add
    assert floor_part > 1.0
    full = np.trace(m.mixture.moment_matched().cov)
    assert np.trace(spf_gmm.error.cov) == pytest.approx(full - floor_part, rel=0.05)


def _bare_fix(t: float, x: float, y: float) -> dict:
    """A client fix without a heading."""
    return {"timestamp": t, "position": {"x": x, "y": y}, "covariance": [[1.0, 0.0], [0.0, 1.0]]}


def test_standing_still_without_a_heading_keeps_it_unknown(client: TestClient) -> None:
    sid = client.post("/v1/sessions", json={"vehicle_id": "v"}).json()["id"]
    # within the fixes' noise: heading unknown, each fix is the answer, nothing drifts
    for k, (x, y) in enumerate([(100.0, 50.0), (100.5, 49.6), (99.8, 50.3)]):
        body = client.post(f"/v1/sessions/{sid}/fixes", json=_bare_fix(k * 1.0, x, y)).json()
        assert body["heading_known"] is False and body["restarted"] is True
        assert body["update"] is None
        assert body["posterior"]["mean"]["x"] == pytest.approx(x)
        assert body["posterior"]["mean"]["speed"] == 0.0
        assert body["posterior"]["covariance"][2][2] == pytest.approx(np.pi**2)
    assert client.get(f"/v1/sessions/{sid}").json()["last"]["heading_known"] is False


@pytest.mark.parametrize("filter_kind", ["spf", "gsf"])
def test_without_a_heading_the_session_starts_from_the_fixes_motion(
    client: TestClient, filter_kind: str
) -> None:
    sid = client.post("/v1/sessions", json={"vehicle_id": "v", "filter": filter_kind}).json()["id"]
    # driving north-west at 8 m/s; the car preset would have guessed east at 10 m/s
    heading = 3 * np.pi / 4
    step = 8.0 * np.array([np.cos(heading), np.sin(heading)])
    for k in range(8):
        x, y = np.array([100.0, 50.0]) + k * step
        body = client.post(f"/v1/sessions/{sid}/fixes", json=_bare_fix(float(k), x, y)).json()
        assert body["heading_known"] is (k > 0)
        if k == 1:  # the start: the displacement's heading and speed
            assert body["restarted"] is True and body["update"] is None
            mean = body["posterior"]["mean"]
            assert mean["heading"] == pytest.approx(heading, abs=0.2)
            assert mean["speed"] == pytest.approx(8.0, rel=0.25)
        elif k > 1:  # then the filter runs, and the fixes agree with its prediction
            assert body["update"]["passed"] is True
    mean = body["posterior"]["mean"]
    assert mean["heading"] == pytest.approx(heading, abs=0.1)
    # (the car preset's CTRV settles ~10 % fast on exact straight fixes at 1 Hz, with or
    # without this start: its heading / yaw-rate spread shortens the predicted chord)
    assert mean["speed"] == pytest.approx(8.0, rel=0.15)


def test_a_fix_with_a_heading_ends_the_wait(client: TestClient) -> None:
    sid = client.post("/v1/sessions", json={"vehicle_id": "v"}).json()["id"]
    body = client.post(f"/v1/sessions/{sid}/fixes", json=_bare_fix(0.0, 0.0, 0.0)).json()
    assert body["heading_known"] is False
    body = client.post(f"/v1/sessions/{sid}/fixes", json=_fix(1.0, 0.5, heading=2.0)).json()
    assert body["heading_known"] is True and body["restarted"] is True
    assert body["posterior"]["mean"]["heading"] == pytest.approx(2.0)
    body = client.post(f"/v1/sessions/{sid}/fixes", json=_fix(2.0, 0.0)).json()
    assert body["heading_known"] is True and body["update"] is not None


_I = [[1.0, 0.0], [0.0, 1.0]]


@pytest.mark.parametrize(
    "payload, where",
    [
        ({**_fix(11.0, 0.0), "covariance": None,
          "gmm": [{"weight": 1.0, "mean": [math.nan, 0.0], "covariance": _I}]}, "finite"),
        ({**_fix(11.0, 0.0), "covariance": None,
          "gmm": [{"weight": 1.0, "mean": [1e308, 0.0], "covariance": _I}]}, "mean"),
        ({**_fix(11.0, 0.0), "position": {"x": 1e308, "y": 0.0}}, "position"),
        (_fix(11.0, 0.0, covariance=[[1e308, 0.0], [0.0, 1e308]]), "covariance"),
        (_fix(11.0, 0.0, odometry={"speed": 1e308}), "speed"),
        (_fix(11.0, 0.0, odometry={"yaw_rate": 1e308}), "yaw_rate"),
        (_fix(11.0, 0.0, odometry={"speed": 1.0, "speed_std": math.inf}), "finite"),
        (_fix(1.7e12, 0.0), "milliseconds"),  # a client sending ms is told so
        ({**_fix(11.0, 0.0), "covariance": None,
          "gmm": [{"weight": 1.0, "mean": [0.0, 0.0], "covariance": _I, "wrong_place": True}]},
         "wrong_place"),
        ({**_fix(11.0, 0.0), "position": {"x": 0.0, "y": 0.0, "z": 3.0}}, "z"),
        (_fix(11.0, 0.0, odometry={"speed": 1.0, "sped_std": 0.1}), "sped_std"),
        (_fix(11.0, 0.0, covariance=[[1.0, 0.0], [0.0]]), "2x2"),
    ],
    ids=["gmm-mean-nan", "gmm-mean-huge", "position-huge", "covariance-huge", "speed-huge",
         "yaw-rate-huge", "speed-std-inf", "timestamp-far-future", "only-wrong-place",
         "position-unknown-field", "odometry-unknown-field", "ragged-covariance"],
)  # fmt: skip
@pytest.mark.parametrize("filter_kind", ["spf", "gsf"])
def test_an_absurd_fix_is_422_and_the_session_keeps_working(
    client: TestClient, filter_kind: str, payload: dict, where: str
) -> None:
    """Finite-but-absurd or non-finite numbers were a 500, or were fused and broke the
    session's next good fix; unknown nested fields were ignored."""
    sid = client.post("/v1/sessions", json={"vehicle_id": "v", "filter": filter_kind}).json()["id"]
    assert client.post(f"/v1/sessions/{sid}/fixes", json=_fix(10.0, 0.0)).status_code == 200
    before = client.get(f"/v1/sessions/{sid}").json()
    # json.dumps writes NaN / Infinity tokens, which the JSON body parser reads as floats
    r = client.post(f"/v1/sessions/{sid}/fixes", content=json.dumps(payload),
                    headers={"content-type": "application/json"})  # fmt: skip
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["code"] == "invalid_parameters" and where in str(err["detail"])
    assert client.get(f"/v1/sessions/{sid}").json() == before
    after = client.post(f"/v1/sessions/{sid}/fixes", json=_fix(11.0, 5.0))
    assert after.status_code == 200 and after.json()["revision"] == 2


@pytest.mark.parametrize("path", ["/v1/sessions", "/v1/sessions/{sid}/fixes"])
def test_a_json_body_sent_as_another_type_is_415(client: TestClient, path: str) -> None:
    sid = client.post("/v1/sessions", json={"vehicle_id": "v"}).json()["id"]
    body = b'{"vehicle_id": "v", "timestamp": 0.0}'
    r = client.post(path.format(sid=sid), content=body, headers={"content-type": "text/plain"})
    assert r.status_code == 415, r.text
    err = r.json()["error"]
    assert err["code"] == "unsupported_media_type" and "application/json" in err["message"]
    assert err["detail"] == {"content_type": "text/plain"}


def test_a_non_finite_session_option_is_named_as_such(client: TestClient) -> None:
    # was "Input should be less than 1" for a NaN chi2_level
    # a NaN token (json.dumps writes it; the string "nan" is refused as not a number)
    body = json.dumps({"vehicle_id": "v", "options": {"chi2_level": math.nan}})
    r = client.post("/v1/sessions", content=body, headers={"content-type": "application/json"})
    assert r.status_code == 422
    detail = r.json()["error"]["detail"]
    assert detail[0]["loc"] == ["body", "options", "chi2_level"] and "finite" in detail[0]["msg"]


def _map_image(gp: Path, i: int) -> bytes:
    return (gp / "traversals" / "day_left" / "images" / f"Image{i:03d}.jpg").read_bytes()


@pytest.mark.parametrize(
    "image, data, status, where",
    [
        (None, {"timestamp": "11", "speed": "1", "speed_std": "inf"}, 422, "speed_std"),
        (None, {"timestamp": "11", "speed": "1e308"}, 422, "speed"),
        (None, {"timestamp": "1e15"}, 422, "timestamp"),
        ("one-pixel", {"timestamp": "11"}, 422, "image_too_small"),
    ],
    ids=["speed-std-inf", "speed-huge", "timestamp-far-future", "one-pixel-image"],
)
def test_a_bad_frame_is_4xx_and_the_session_keeps_working(
    client: TestClient, gardens_point_map: Path, image, data: dict, status: int, where: str
) -> None:
    """These were a 500 (or, for a huge speed, fused into a state that broke the session)."""
    from tests.helpers import encode

    sid = client.post("/v1/sessions", json={"vehicle_id": "v"}).json()["id"]
    good = {"image": ("f.jpg", _map_image(gardens_point_map, 40), "image/jpeg")}
    assert client.post(f"/v1/sessions/{sid}/frames", files=good, data={"timestamp": "10"}).status_code == 200  # fmt: skip
    before = client.get(f"/v1/sessions/{sid}").json()
    files = good
    if image == "one-pixel":
        files = {"image": ("f.png", encode(np.zeros((1, 1), np.uint8)), "image/png")}
    r = client.post(f"/v1/sessions/{sid}/frames", files=files, data=data)
    assert r.status_code == status, r.text
    assert where in str(r.json()["error"])
    assert client.get(f"/v1/sessions/{sid}").json() == before
    nxt = {"image": ("f.jpg", _map_image(gardens_point_map, 41), "image/jpeg")}
    after = client.post(f"/v1/sessions/{sid}/frames", files=nxt, data={"timestamp": "11"})
    assert after.status_code == 200 and after.json()["revision"] == 2
