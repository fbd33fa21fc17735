"""Contact sheet of a sortie: a few frames as RGB (with the footholds each frame sees),
colour-mapped depth, traversability labels and hazard classes, for a person to look at."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from anomalynav.atomic import atomic_file
from anomalynav.data.sortie import HAZARD_NAMES, Hazard, read_sortie
from anomalynav.errors import InputError
from anomalynav.pipeline.footholds import footholds_seen

TILE_WIDTH = 200
DEPTH_RANGE_M = 10.0
#: B,G,R colours of the labels (unknown, traversable, untraversable).
LABEL_BGR = np.array([[40, 40, 40], [60, 190, 60], [50, 50, 220]], np.uint8)
#: B,G,R colour of each hazard class (index = class id; 255 = no return is dark grey).
HAZARD_BGR = {Hazard.NONE: (90, 150, 90), Hazard.WALL: (60, 60, 200),
              Hazard.RUBBLE: (40, 120, 200), Hazard.STEP: (200, 80, 200),
              Hazard.SLOPE: (40, 200, 220), Hazard.POLE: (30, 30, 30),
              Hazard.VEGETATION: (20, 110, 20), Hazard.WATER: (220, 140, 40),
              Hazard.MUD: (40, 70, 110), Hazard.FIRE: (0, 90, 255),
              Hazard.NO_RETURN: (40, 40, 40)}


def _hazard_lut() -> np.ndarray:
    lut = np.zeros((256, 3), np.uint8)
    lut[:] = (255, 255, 255)
    for k, c in HAZARD_BGR.items():
        lut[int(k)] = c
    return lut


def _caption(img: np.ndarray, text: str) -> None:
    cv2.putText(img, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1,
                cv2.LINE_AA)


def _legend(width: int) -> np.ndarray:
    """A strip naming the hazard colours."""
    strip = np.full((22, width, 3), 255, np.uint8)
    x = 4
    for k, c in HAZARD_BGR.items():
        if k == Hazard.NO_RETURN:
            continue
        name = f"{int(k)} {HAZARD_NAMES[k]}"
        cv2.rectangle(strip, (x, 6), (x + 10, 16), c, -1)
        cv2.putText(strip, name, (x + 13, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.33, (0, 0, 0), 1,
                    cv2.LINE_AA)
        x += 17 + int(cv2.getTextSize(name, cv2.FONT_HERSHEY_SIMPLEX, 0.33, 1)[0][0])
    return strip


def contact_sheet(sortie: Path, out: Path, n_frames: int = 6) -> Path:
    """Write a PNG contact sheet of ``n_frames`` evenly spread frames of a sortie.

    Rows are frames; columns: RGB with the footholds the frame sees (in view, not occluded;
    dots), depth (turbo colour map, 0-10 m, black = invalid), label (green traversable, red
    untraversable, grey unknown) and hazard class (legend at the bottom).
    Raises InputError for a malformed sortie or n_frames < 1.
    """
    if n_frames < 1:
        raise InputError(f"n_frames must be at least 1, got {n_frames}")
    s = read_sortie(sortie)
    if len(s) == 0:
        raise InputError("sortie has no frames", Path(sortie))
    picks = np.unique(np.linspace(0, len(s) - 1, min(n_frames, len(s))).round().astype(int))
    tw = min(TILE_WIDTH, s.width)
    th = round(s.height * tw / s.width)
    k = tw / s.width
    lut = _hazard_lut()
    rows = []
    for i in picks:
        f = s.frame(int(i))
        rgb = cv2.resize(cv2.cvtColor(f.rgb, cv2.COLOR_RGB2BGR), (tw, th),
                         interpolation=cv2.INTER_AREA)
        _, uv = footholds_seen(s, int(i), f.depth)
        for u, v in uv * k:
            cv2.circle(rgb, (round(u), round(v)), 3, (0, 0, 0), -1, cv2.LINE_AA)
            cv2.circle(rgb, (round(u), round(v)), 2, (255, 255, 0), -1, cv2.LINE_AA)
        _caption(rgb, f"#{f.index} t={f.stamp:.1f}s feet {len(uv)}")
        d8 = np.clip(f.depth / DEPTH_RANGE_M * 255, 0, 255).astype(np.uint8)
        depth = cv2.applyColorMap(d8, cv2.COLORMAP_TURBO)
        depth[f.depth <= 0] = 0
        depth = cv2.resize(depth, (tw, th), interpolation=cv2.INTER_NEAREST)
        _caption(depth, f"depth, {100 * (f.depth > 0).mean():.0f}% valid")
        tiles = [rgb, depth]
        for img, colours, name in ((f.label, LABEL_BGR, "label"), (f.hazard, lut, "hazard")):
            if img is None:
                tile = np.full((th, tw, 3), 128, np.uint8)
                _caption(tile, f"no {name}")
            else:
                tile = cv2.resize(colours[np.minimum(img, len(colours) - 1)], (tw, th),
                                  interpolation=cv2.INTER_NEAREST)
                _caption(tile, name)
            tiles.append(tile)
        rows.append(np.hstack(tiles))
    sheet = np.vstack(rows)
    meta = s.meta
    title = np.full((24, sheet.shape[1], 3), 255, np.uint8)
    cv2.putText(title, f"{Path(sortie).name}: world {meta.get('world', '?')}, condition "
                f"{meta.get('condition', '?')}, seed {meta.get('seed', '?')}, {len(s)} frames, "
                f"{s.width}x{s.height}, {len(s.footholds)} footholds", (4, 16),
                cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    sheet = np.vstack([title, sheet, _legend(sheet.shape[1])])
    out = Path(out)
    ok, png = cv2.imencode(".png", sheet, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    if not ok:
        raise InputError("could not encode the contact sheet", out)
    with atomic_file(out) as tmp:
        tmp.write_bytes(png.tobytes())
    return out
