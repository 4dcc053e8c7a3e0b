"""View stage: undistort, crop around the object, resize; the K of what is stored.

A stored view is a pinhole image with the SfM camera's orientation: the pixel grid
of the undistorted camera (same K as the SfM camera, no distortion), cropped to a
square box around the object and resized to ``size``. Its intrinsics follow from
``kpn_core.geometry.crop_intrinsics`` and ``scale_intrinsics``, so it is used exactly
like a rendered view. The resampling happens once per view: the distorted input is
remapped straight into the crop (at most ``SUPERSAMPLE`` x the output size), then
area-averaged down to ``size`` to avoid aliasing.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from kpn_core.geometry import crop_intrinsics, project, scale_intrinsics, transform_points

from .camera import Camera, undistort_crop

SUPERSAMPLE = 4
DEFAULT_MARGIN = 0.1  # padding on each side of the object's box, as a fraction of its size
BOX_PERCENT = 2.0  # projected object points: ignore this percentage on each side (outliers)
MIN_SIDE_PX = 16.0


@dataclass(frozen=True)
class Box:
    """A square crop of the pinhole image: top-left pixel centre (x0, y0), side in pixels."""

    x0: float
    y0: float
    side: float

    def to_list(self) -> list[float]:
        return [round(self.x0, 3), round(self.y0, 3), round(self.side, 3)]


def square_box(lo: np.ndarray, hi: np.ndarray, margin: float = DEFAULT_MARGIN) -> Box:
    """Square box centred on the rectangle [lo, hi] (pixel coordinates) with a margin.

    Args:
        lo, hi: (2,) the rectangle's min and max (u, v) pixel centres.
    """
    centre = (lo + hi) / 2.0
    side = max(float(np.max(hi - lo + 1.0)) * (1.0 + 2.0 * margin), MIN_SIDE_PX)
    # the crop's pixel (0, 0) centre sits half a pixel inside its edge
    return Box(float(centre[0] - side / 2.0 + 0.5), float(centre[1] - side / 2.0 + 0.5), side)


def points_box(points_world: np.ndarray, cam_from_world: np.ndarray, K: np.ndarray,
               margin: float = DEFAULT_MARGIN) -> Box | None:
    """Box around the pinhole projection of the object's 3D points (None if none is in front).

    Args:
        points_world: (N, 3); cam_from_world: (4, 4); K: (3, 3) pinhole intrinsics.
    """
    Xc = transform_points(np.asarray(cam_from_world), np.asarray(points_world))
    Xc = Xc[Xc[:, 2] > 1e-6]
    if len(Xc) < 3:
        return None
    uv = project(Xc, np.asarray(K))
    lo, hi = np.percentile(uv, [BOX_PERCENT, 100.0 - BOX_PERCENT], axis=0)
    return square_box(lo, hi, margin)


def mask_box(mask: np.ndarray, camera: Camera, margin: float = DEFAULT_MARGIN) -> Box | None:
    """Box around a (distorted) mask's silhouette in the pinhole image (None if empty).

    The silhouette's outline (the first and last pixel of every row and column) is
    undistorted (``cv2.undistortPoints``) before taking its bounds, so the box bounds
    the object in the pinhole image the views are cut from.
    """
    rows = np.nonzero(mask.any(axis=1))[0]
    cols = np.nonzero(mask.any(axis=0))[0]
    if len(rows) == 0:
        return None
    h, w = mask.shape
    r_first, r_last = np.argmax(mask[rows], axis=1), w - 1 - np.argmax(mask[rows, ::-1], axis=1)
    c_first, c_last = np.argmax(mask[:, cols], axis=0), h - 1 - np.argmax(mask[::-1, cols], axis=0)
    pts = np.concatenate([
        np.stack([r_first, rows], 1), np.stack([r_last, rows], 1),
        np.stack([cols, c_first], 1), np.stack([cols, c_last], 1),
    ]).astype(np.float64)
    und = cv2.undistortPoints(pts.reshape(-1, 1, 2), camera.K, camera.dist, P=camera.K).reshape(-1, 2)
    return square_box(und.min(0), und.max(0), margin)


def crop_K(K: np.ndarray, box: Box, size: int) -> np.ndarray:
    """(3, 3) intrinsics of the pinhole image cropped to ``box`` and resized to size x size."""
    Kt = crop_intrinsics(np.asarray(K), box.x0, box.y0)
    return scale_intrinsics(Kt, size / box.side, size / box.side)


def make_view(
    image: np.ndarray, camera: Camera, box: Box, size: int, mask: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """Cut one stored view out of a staged (distorted) image.

    Args:
        image: (H, W, 3) uint8 staged image of ``camera``.
        box: crop of the pinhole image (see :func:`points_box`, :func:`mask_box`).
        size: side of the stored square image.
        mask: optional (H, W) bool mask of the staged image.
    Returns:
        (rgb (S, S, 3) uint8, mask (S, S) bool or None, K (3, 3) of the stored image).
    """
    mid = int(min(max(round(box.side), size), SUPERSAMPLE * size))
    K_mid = crop_K(camera.K, box, mid)
    rgb = undistort_crop(image, camera, K_mid, (mid, mid))
    K_out = scale_intrinsics(K_mid, size / mid, size / mid)
    if mid != size:
        rgb = cv2.resize(rgb, (size, size), interpolation=cv2.INTER_AREA)
    out_mask = None
    if mask is not None:
        m = undistort_crop(mask.astype(np.uint8) * 255, camera, K_mid, (mid, mid), cv2.INTER_LINEAR)
        if mid != size:
            m = cv2.resize(m, (size, size), interpolation=cv2.INTER_AREA)
        out_mask = m >= 128
    return rgb, out_mask, K_out
