"""POST /v1/localize through the real app: answers, limits and every refusal."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.config import LimitSettings, Settings
from app.main import create_app
from tests.helpers import encode, png_declaring


@pytest.fixture(scope="module")
def client(gardens_point_map: Path):
    settings = Settings(
        map_dir=gardens_point_map,
        limits=LimitSettings(max_upload_bytes=2_000_000, max_pixels=4_000_000),
    )
    with TestClient(create_app(settings)) as c:
        yield c


def _image(gp: Path, traversal: str, i: int) -> bytes:
    return (gp / "traversals" / traversal / "images" / f"Image{i:03d}.jpg").read_bytes()


def test_localize_a_map_image(client: TestClient, gardens_point_map: Path) -> None:
    r = client.post("/v1/localize", files={"image": ("q.jpg", _image(gardens_point_map, "day_left", 40), "image/jpeg")},
                    data={"levels": "0.5,0.68,0.95", "radius": "5"})  # fmt: skip
    assert r.status_code == 200, r.text
    d = r.json()
    assert d["status"] == "ok" and d["image_id"] == "Image040" and d["n_kpm"] > 100
    for key in (
        "position",
        "heading",
        "traversal",
        "timings_ms",
        "error_model_version",
        "n_kpm_bin",
    ):
        assert d[key] is not None, key
    unc = d["uncertainty"]
    cov = np.array(unc["covariance"])
    assert cov.shape == (2, 2) and np.all(np.linalg.eigvalsh(cov) > 0)
    assert set(unc["bounds_m"]) == {"0.5", "0.68", "0.95"}
    assert unc["bounds_m"]["0.5"] <= unc["bounds_m"]["0.68"] <= unc["bounds_m"]["0.95"]
    assert abs(sum(c["weight"] for c in unc["gmm"]) - 1) < 1e-9
    assert 0 <= unc["p_within_radius"]["gaussian"] <= 1
    assert {"decode", "extract", "retrieve", "match", "verify", "uncertainty"} <= set(
        d["timings_ms"]
    )
    assert d["condition"]["estimated"] == "day"
    # day_right and night_right share the place's position: the fixes agree
    assert d["support"]["status"] == "supported"
    assert d["support"]["evidence"]["cue"] == "per-traversal fixes + inliers"
    metrics = client.get("/metrics").text
    assert 'credloc_fix_support_total{status="supported"}' in metrics
    assert "credloc_extrapolated_fraction" in metrics
    assert (
        'credloc_localizations_total{status="ok"}' in metrics and "credloc_n_kpm_bucket" in metrics
    )
    assert 'credloc_stage_seconds_count{stage="extract"}' in metrics
    assert 'credloc_stage_seconds_count{stage="read"}' in metrics  # the candidates' features
    cache = {line.split("}")[0].split('"')[1]: float(line.split()[-1])
             for line in metrics.splitlines() if line.startswith("credloc_feature_cache{")}  # fmt: skip
    assert cache["misses"] >= 1 and 0 < cache["bytes"] <= cache["max_bytes"]


def test_model_choice_drops_the_other_model(client: TestClient, gardens_point_map: Path) -> None:
    files = {"image": ("q.jpg", _image(gardens_point_map, "night_right", 10), "image/jpeg")}
    d = client.post("/v1/localize", files=files, data={"model": "gaussian"}).json()
    assert d["uncertainty"]["gmm"] is None and d["uncertainty"]["covariance"]
    assert d["uncertainty"]["model"] == "gaussian"
    both = client.post("/v1/localize", files=files).json()["uncertainty"]
    g = client.post("/v1/localize", files=files, data={"model": "gmm"}).json()["uncertainty"]
    # model=gmm: the top-level summary is the mixture's, not the Gaussian model's
    assert g["model"] == "gmm" and g["gaussian_model"] is None and g["gmm"] == both["gmm"]
    # the covariance is the second moment of the mixture without its wrong-place floor
    # (at most one component, the last, tiny and hundreds of metres wide)
    floors = [i for i, c in enumerate(g["gmm"]) if c["wrong_place"]]
    assert floors in ([], [len(g["gmm"]) - 1])
    core = [c for c in g["gmm"] if not c["wrong_place"]]
    w = np.array([c["weight"] for c in core])
    w = w / w.sum()
    mu = np.array([c["mean"] for c in core])
    cov = np.array([c["covariance"] for c in core])
    second = np.einsum("k,kij->ij", w, cov + np.einsum("ki,kj->kij", mu, mu))
    np.testing.assert_allclose(g["covariance"], second, rtol=1e-6, atol=1e-9)
    for i in floors:
        floor = g["gmm"][i]
        assert floor["weight"] < 0.01 and floor["mean"] == [0.0, 0.0]
        assert np.trace(floor["covariance"]) > 25.0 * np.trace(second)
    bounds = [g["bounds_m"][c] for c in ("0.68", "0.95", "0.997")]
    assert all(b is not None and b > 0 for b in bounds) and bounds == sorted(bounds)
    assert g["bounds_m"] != both["bounds_m"]


def test_noise_is_no_fix(client: TestClient, rng: np.random.Generator) -> None:
    noise = rng.integers(0, 255, (480, 640), dtype=np.uint8)
    d = client.post("/v1/localize", files={"image": ("n.png", encode(noise), "image/png")}).json()
    assert d["status"] == "no_fix" and d["reason"] and d["uncertainty"] is None


def _error(r, status: int, code: str) -> None:
    assert r.status_code == status, r.text
    body = r.json()
    assert body["error"]["code"] == code and body["error"]["message"]


@pytest.mark.parametrize(
    "data, ctype, status, code",
    [
        (b"", "image/jpeg", 422, "empty_image"),
        (b"definitely not an image", "image/jpeg", 422, "image_decode_error"),
        (png_declaring(100_000, 100_000), "image/png", 422, "decompression_bomb"),
        (b"GIF89a....", "image/gif", 415, "unsupported_media_type"),
        # too small or too thin to localize (these were a 500 inside the pipeline)
        (encode(np.zeros((1, 1), np.uint8)), "image/png", 422, "image_too_small"),
        (encode(np.zeros((8, 1000, 3), np.uint8)), "image/png", 422, "image_too_small"),
    ],
    ids=["zero-bytes", "undecodable", "bomb", "content-type", "one-pixel", "thin-strip"],
)
def test_bad_images(client: TestClient, data: bytes, ctype: str, status: int, code: str) -> None:
    _error(client.post("/v1/localize", files={"image": ("x", data, ctype)}), status, code)


def test_image_over_the_pixel_limit(client: TestClient, rng: np.random.Generator) -> None:
    # 4.4 MP > 4 MP; smooth texture compresses like a photo (a few pixels per byte, not a bomb)
    small = rng.integers(0, 255, (210, 210), dtype=np.uint8)
    big = cv2.resize(small, (2100, 2100), interpolation=cv2.INTER_CUBIC)
    r = client.post("/v1/localize", files={"image": ("b.jpg", encode(big, ".jpg"), "image/jpeg")})
    _error(r, 422, "image_too_large")


def test_upload_over_the_size_limit(client: TestClient) -> None:
    _error(
        client.post("/v1/localize", files={"image": ("b.jpg", b"\xff" * 2_100_000, "image/jpeg")}),
        413,
        "payload_too_large",
    )


def test_chunked_upload_over_the_limit(client: TestClient) -> None:
    def body():
        for _ in range(30):
            yield b"x" * 100_000

    r = client.post(
        "/v1/localize",
        content=body(),
        headers={"content-type": "multipart/form-data; boundary=abc"},
    )
    _error(r, 413, "payload_too_large")


def test_not_multipart(client: TestClient) -> None:
    _error(client.post("/v1/localize", json={"image": "base64?"}), 415, "unsupported_media_type")


@pytest.mark.parametrize(
    "data, where",
    [
        ({"levels": "0.5,1.5"}, "(0, 1)"),
        ({"levels": "high"}, "comma-separated"),
        ({"model": "svm"}, "model"),
        ({"radius": "-2"}, "radius"),
        ({"levels": "0.33"}, "grid"),
        # non-finite numbers: a NaN level was a 500 (its error detail was not JSON), an
        # infinite radius a 200 echoing radius_m null, a NaN heading a silent no_fix
        ({"levels": "0.68,nan"}, "(0, 1)"),
        ({"radius": "inf"}, "finite"),
        ({"heading": "nan"}, "finite"),
        ({"on_extrapolated": "maybe"}, "on_extrapolated"),
    ],
    ids=[
        "level-range",
        "level-text",
        "model",
        "radius",
        "off-grid-level",
        "level-nan",
        "radius-inf",
        "heading-nan",
        "on-extrapolated",
    ],
)
def test_invalid_parameters(
    client: TestClient, gardens_point_map: Path, data: dict, where: str
) -> None:
    files = {"image": ("q.jpg", _image(gardens_point_map, "day_left", 3), "image/jpeg")}
    r = client.post("/v1/localize", files=files, data=data)
    assert r.status_code == 422, r.text
    assert where in str(r.json()["error"])


def test_missing_image_field(client: TestClient) -> None:
    r = client.post("/v1/localize", files={"picture": ("q.jpg", b"123", "image/jpeg")})
    assert r.status_code == 422 and "image" in str(r.json()["error"]["detail"])


def test_openapi_documents_localize(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    op = spec["paths"]["/v1/localize"]["post"]
    assert op["summary"] and "example" in str(op["responses"]["200"])
