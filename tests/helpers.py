"""Small builders shared by tests (importable as ``tests.helpers``)."""

from __future__ import annotations

import shutil
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np


def encode(img: np.ndarray, ext: str = ".png") -> bytes:
    ok, buf = cv2.imencode(ext, img)
    assert ok
    return buf.tobytes()


def png_declaring(width: int, height: int) -> bytes:
    """A tiny PNG whose header declares width x height grey pixels (a decompression bomb)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        crc = zlib.crc32(kind + data) & 0xFFFFFFFF
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    idat = zlib.compress(b"\x00" * 64)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def export_traversal(bundle_dir: Path, name: str, out: Path) -> Path:
    """A bundle's traversal as a folder of the ``import csv`` layout: images + poses.csv."""
    from app.storage.bundle import open_bundle

    bundle = open_bundle(bundle_dir)
    table = bundle.table(name)
    out.mkdir(parents=True)
    rows = ["image,image_id,x,y,heading,timestamp,condition"]
    for i in range(len(table)):
        shutil.copy(bundle.image_path(name, i), out / str(table.file[i]))
        rows.append(f"{table.file[i]},{table.image_id[i]},{float(table.x[i])!r},{float(table.y[i])!r},"
                    f"{float(table.heading[i])!r},{float(table.timestamp[i])!r},{table.condition}")  # fmt: skip
    (out / "poses.csv").write_text("\n".join(rows) + "\n")
    return out
