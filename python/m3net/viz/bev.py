"""Bird's-eye-view renders of labelled point clouds, coloured by class."""
from __future__ import annotations

import colorsys
import hashlib
from typing import Sequence

import numpy as np

__all__ = ["CLASS_COLORS", "class_palette", "render_bev"]

# RGB colours of common classes (after the SemanticKITTI API colour map where it has the class),
# keyed by unified class name (m3net.data.labels.canonical_class_name).
CLASS_COLORS: dict[str, tuple[int, int, int]] = {
    "car": (100, 150, 245),
    "bicycle": (100, 230, 245),
    "motorcycle": (30, 60, 150),
    "truck": (80, 30, 180),
    "other-vehicle": (0, 0, 255),
    "bus": (100, 80, 250),
    "trailer": (255, 140, 0),
    "construction-vehicle": (233, 150, 70),
    "person": (255, 30, 30),
    "bicyclist": (255, 40, 200),
    "motorcyclist": (150, 30, 90),
    "road": (255, 0, 255),
    "parking": (255, 150, 255),
    "sidewalk": (75, 0, 75),
    "other-ground": (175, 0, 75),
    "other-flat": (175, 0, 75),
    "building": (255, 200, 0),
    "manmade": (222, 184, 135),
    "fence": (255, 120, 50),
    "vegetation": (0, 175, 0),
    "trunk": (135, 60, 0),
    "terrain": (150, 240, 80),
    "pole": (255, 240, 150),
    "traffic-sign": (255, 0, 0),
    "traffic-light": (255, 255, 0),
    "traffic-cone": (47, 79, 79),
    "barrier": (112, 128, 144),
    "curb": (200, 200, 200),
    "lane-marker": (255, 255, 255),
    "walkable": (130, 100, 160),
}
IGNORE_COLOR = (90, 90, 90)
BACKGROUND = (18, 18, 18)


def _fallback_color(name: str) -> tuple[int, int, int]:
    hue = int(hashlib.md5(name.encode()).hexdigest()[:6], 16) / 0xFFFFFF
    r, g, b = colorsys.hsv_to_rgb(hue, 0.75, 0.95)
    return int(r * 255), int(g * 255), int(b * 255)


def class_palette(class_names: Sequence[str]) -> np.ndarray:
    """``[C, 3]`` uint8 colours for ``class_names`` (known names fixed, others hashed)."""
    from m3net.data.labels import canonical_class_name

    return np.array([CLASS_COLORS.get(canonical_class_name(n), _fallback_color(canonical_class_name(n))) for n in class_names], dtype=np.uint8)


def render_bev(
    points: np.ndarray,
    labels: np.ndarray,
    palette: np.ndarray,
    extent: float = 50.0,
    resolution: float = 0.1,
) -> np.ndarray:
    """Top-down ``[H, W, 3]`` uint8 image: x up, y left, the highest point of each pixel wins.

    ``labels`` index ``palette`` (-1 = ignore, drawn grey); points outside ``+-extent`` are dropped.
    """
    size = int(round(2 * extent / resolution))
    image = np.empty((size, size, 3), dtype=np.uint8)
    image[:] = BACKGROUND
    pts = np.asarray(points, dtype=np.float64)
    labels = np.asarray(labels, dtype=np.int64)
    rows = np.floor((extent - pts[:, 0]) / resolution).astype(np.int64)  # +x (forward) is up
    cols = np.floor((extent - pts[:, 1]) / resolution).astype(np.int64)  # +y (left) is left
    inside = (rows >= 0) & (rows < size) & (cols >= 0) & (cols < size)
    order = np.argsort(pts[inside, 2], kind="stable")  # draw low to high: the top point stays
    rows, cols, lab = rows[inside][order], cols[inside][order], labels[inside][order]
    colors = np.where((lab >= 0)[:, None], palette[np.clip(lab, 0, len(palette) - 1)], np.array(IGNORE_COLOR, np.uint8))
    image[rows, cols] = colors
    return image
