"""Pictures: keypoints drawn in consistent colours, contact sheets, plots.

Colours are fixed per keypoint index, so keypoint i has the same colour in every
picture the project makes (training previews, eval grids, predict overlays, ROS).
"""
from __future__ import annotations

import colorsys
import os
from pathlib import Path

import cv2
import numpy as np

from .files import atomic_write


def keypoint_colors(n: int) -> np.ndarray:
    """(n, 3) uint8 RGB colours, evenly spaced in hue, the same for a given n."""
    return np.array(
        [[int(255 * c) for c in colorsys.hsv_to_rgb(i / max(n, 1), 0.9, 1.0)] for i in range(n)], dtype=np.uint8
    )


def draw_points(
    image: np.ndarray,
    uv: np.ndarray,
    colors: np.ndarray | None = None,
    radius: int | None = None,
    visible: np.ndarray | None = None,
    labels: bool = False,
) -> np.ndarray:
    """Draw points on a copy of an RGB image.

    Args:
        image: (H, W, 3) uint8 RGB.
        uv: (N, 2) pixel coordinates (pixel-centre convention of kpn_core.geometry).
        colors: (N, 3) uint8 RGB; default :func:`keypoint_colors`.
        radius: disc radius in pixels; default scales with the image.
        visible: optional (N,) bool; invisible points are drawn as hollow rings.
        labels: write the index next to each point.
    Returns:
        (H, W, 3) uint8 RGB.
    """
    out = np.ascontiguousarray(image.copy())
    n = len(uv)
    colors = keypoint_colors(n) if colors is None else colors
    r = radius or max(2, round(min(out.shape[:2]) / 40))
    shift = 4  # sub-pixel drawing: coordinates in 1/16 px
    for i, (u, v) in enumerate(np.asarray(uv, dtype=np.float64)):
        if not np.isfinite([u, v]).all():
            continue
        c = tuple(int(x) for x in colors[i])
        centre = (int(round(u * 16)), int(round(v * 16)))
        solid = visible is None or bool(visible[i])
        cv2.circle(out, centre, r * 16, (0, 0, 0), -1 if solid else 2, cv2.LINE_AA, shift)
        cv2.circle(out, centre, max(1, r - 1) * 16, c, -1 if solid else 1, cv2.LINE_AA, shift)
        if labels:
            cv2.putText(out, str(i), (int(u) + r + 1, int(v) - r), cv2.FONT_HERSHEY_SIMPLEX, 0.3, c, 1, cv2.LINE_AA)
    return out


def contact_sheet(images: list[np.ndarray], columns: int = 8, pad: int = 2, scale: int = 1) -> np.ndarray:
    """Tile equally sized (H, W, 3) uint8 images into one picture, row-major, white gaps."""
    if not images:
        raise ValueError("contact_sheet needs at least one image")
    h, w = images[0].shape[:2]
    cols = min(columns, len(images))
    rows = -(-len(images) // cols)
    sheet = np.full((rows * (h + pad) + pad, cols * (w + pad) + pad, 3), 255, np.uint8)
    for k, img in enumerate(images):
        r, c = divmod(k, cols)
        sheet[pad + r * (h + pad) : pad + r * (h + pad) + h, pad + c * (w + pad) : pad + c * (w + pad) + w] = img
    if scale != 1:
        sheet = cv2.resize(sheet, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    return sheet


def save_png(path: str | os.PathLike, rgb: np.ndarray) -> Path:
    """Write an RGB uint8 image as PNG (atomically), creating the folder."""
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)

    def write(tmp: Path) -> None:
        if not cv2.imwrite(str(tmp), bgr):
            raise OSError(f"could not write {path}")

    return atomic_write(path, write)
