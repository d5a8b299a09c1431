"""A contact sheet of the simulator: one place under every condition, plus the corruptions."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from app.sim.conditions import CONDITIONS, vary
from app.sim.corruptions import average_blur, salt_and_pepper
from app.sim.movers import plan_movers
from app.sim.presets import SimPreset, resolve_preset
from app.sim.traversal import render_pose
from app.sim.world import build_world


def contact_images(
    preset: str | SimPreset = "demo", seed: int = 0, s: float = 30.0, lateral: float = -2.0
) -> list[tuple[str, np.ndarray]]:
    """(label, RGB image) of the place at arc length ``s``: each condition, blur, salt-pepper."""
    sim = resolve_preset(preset)
    world = build_world(sim.world, seed)
    pose = world.route.camera_pose(s, lateral)
    movers = plan_movers(world.route, np.random.default_rng([seed, 7]), lateral, parked_p=0.5)
    out = []
    for k, (name, cond) in enumerate(CONDITIONS.items()):
        varied = vary(cond, np.random.default_rng([seed, 7, k]))
        rng = np.random.default_rng(k)
        out.append((name, render_pose(world, sim.camera, pose, varied, rng, movers, time=2.0)))
    sunny = out[0][1]
    out.append(("blur 80", average_blur(sunny)))
    out.append(("salt & pepper 0.5", salt_and_pepper(sunny, rng=np.random.default_rng(seed))))
    return out


def contact_sheet(
    path: Path,
    preset: str | SimPreset = "demo",
    seed: int = 0,
    s: float = 30.0,
    lateral: float = -2.0,
    columns: int = 3,
    tile_width: int = 400,
) -> np.ndarray:
    """Write the labelled grid of :func:`contact_images` as a PNG at ``path``; return it."""
    tiles = []
    for label, img in contact_images(preset, seed, s, lateral):
        h = int(round(img.shape[0] * tile_width / img.shape[1]))
        tile = cv2.resize(img, (tile_width, h), interpolation=cv2.INTER_AREA)
        cv2.rectangle(tile, (0, 0), (12 + 11 * len(label), 26), (0, 0, 0), -1)
        cv2.putText(
            tile, label, (6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA
        )
        tiles.append(tile)
    while len(tiles) % columns:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.concatenate(tiles[i : i + columns], axis=1) for i in range(0, len(tiles), columns)]
    sheet = np.concatenate(rows, axis=0)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    return sheet
