"""The SfM camera in OpenCV terms: the one place where COLMAP's conventions are converted.

COLMAP puts the centre of the top-left pixel at (0.5, 0.5); this project (and
``cv2.projectPoints``) puts it at (0, 0) (docs/conventions.md). So a COLMAP principal
point ``(cx, cy)`` becomes ``(cx - 0.5, cy - 0.5)`` here, and COLMAP keypoints shift by
the same half pixel. The distortion models used here are the ones COLMAP shares with
OpenCV, so their coefficients map one to one onto ``cv2`` distortion vectors:

* SIMPLE_PINHOLE (f, cx, cy) and PINHOLE (fx, fy, cx, cy): no distortion
* SIMPLE_RADIAL (f, cx, cy, k): ``dist = (k, 0, 0, 0)``
* RADIAL (f, cx, cy, k1, k2): ``dist = (k1, k2, 0, 0)``
* OPENCV (fx, fy, cx, cy, k1, k2, p1, p2): ``dist = (k1, k2, p1, p2)``
* FULL_OPENCV (fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6): ``dist`` the last eight
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

CAMERA_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")
COLMAP_PIXEL_OFFSET = 0.5  # COLMAP pixel coordinate minus OpenCV pixel coordinate


@dataclass(frozen=True)
class Camera:
    """A perspective camera with OpenCV intrinsics and distortion.

    Attributes:
        model: COLMAP model name (one of :data:`CAMERA_MODELS`).
        width, height: image size in pixels.
        K: (3, 3) float64 intrinsics, OpenCV pixel convention.
        dist: (4,) or (8,) float64 OpenCV distortion coefficients.
    """

    model: str
    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray

    @property
    def focal(self) -> float:
        """Mean focal length in pixels."""
        return float((self.K[0, 0] + self.K[1, 1]) / 2)

    def to_dict(self) -> dict:
        return {
            "model": self.model,
            "width": self.width,
            "height": self.height,
            "K": self.K.tolist(),
            "dist": self.dist.tolist(),
        }


def camera_from_colmap(model: str, width: int, height: int, params) -> Camera:
    """Convert COLMAP camera parameters (COLMAP pixel convention) to a :class:`Camera`.

    Raises:
        ValueError: for a model this tool does not support (fisheye, ...).
    """
    p = np.asarray(params, dtype=np.float64)
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        fx = fy = p[0]
        cx, cy = p[1], p[2]
        extra = p[3:]
    elif model in ("PINHOLE", "OPENCV", "FULL_OPENCV"):
        fx, fy, cx, cy = p[:4]
        extra = p[4:]
    else:
        raise ValueError(f"camera model {model!r} is not supported; use one of {', '.join(CAMERA_MODELS)}")
    dist = np.zeros(8 if model == "FULL_OPENCV" else 4)
    dist[: len(extra)] = extra  # COLMAP orders k1, k2, p1, p2, k3, ... as OpenCV does
    K = np.array(
        [[fx, 0.0, cx - COLMAP_PIXEL_OFFSET], [0.0, fy, cy - COLMAP_PIXEL_OFFSET], [0.0, 0.0, 1.0]], dtype=np.float64
    )
    return Camera(model, int(width), int(height), K, np.asarray(dist, dtype=np.float64))


def colmap_params_string(model: str, width: int, height: int, focal: float) -> str:
    """COLMAP ``camera_params`` for a known focal length, centred principal point, no distortion.

    Used for ``--focal``: the principal point is the image centre in COLMAP's convention
    (``W / 2``), which is ``(W - 1) / 2`` in ours.
    """
    cx, cy = width / 2.0, height / 2.0
    n_extra = {"SIMPLE_PINHOLE": 0, "PINHOLE": 0, "SIMPLE_RADIAL": 1, "RADIAL": 2, "OPENCV": 4, "FULL_OPENCV": 8}[model]
    head = [focal, cx, cy] if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL") else [focal, focal, cx, cy]
    return ",".join(f"{v:.10g}" for v in head + [0.0] * n_extra)


def project(camera: Camera, points_cam: np.ndarray) -> np.ndarray:
    """Project camera-frame points with distortion (``cv2.projectPoints``).

    Args:
        points_cam: (N, 3) points in the OpenCV camera frame, z > 0.
    Returns:
        (N, 2) pixel coordinates (u, v), OpenCV convention.
    """
    pts = np.asarray(points_cam, dtype=np.float64).reshape(-1, 1, 3)
    uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), camera.K, camera.dist)
    return uv.reshape(-1, 2)


def radial_displacement(camera: Camera, num: int = 64) -> tuple[float, bool]:
    """How far the distortion moves the image corners, and whether it stays invertible.

    Samples the ray from the principal point to the farthest image corner and
    distorts it. A plausible lens moves the corner by a modest fraction of its
    distance to the centre, and maps farther undistorted points to farther image
    points (a monotonic radial profile); bogus SfM models violate one or both.

    Returns:
        (displacement, monotonic): ``|distorted - undistorted| / |undistorted|`` at the
        corner (0 for a pinhole), and whether the profile along the ray is increasing.
    """
    K = camera.K
    corners = np.array([[-0.5, -0.5], [camera.width - 0.5, -0.5], [-0.5, camera.height - 0.5],
                        [camera.width - 0.5, camera.height - 0.5]])
    far = corners[np.argmax(np.linalg.norm(corners - K[:2, 2], axis=1))]
    # normalized image coordinates of the undistorted ray towards that corner
    xn = np.array([(far[0] - K[0, 2]) / K[0, 0], (far[1] - K[1, 2]) / K[1, 1]])
    t = np.linspace(0.0, 1.0, num)[1:]
    rays = np.concatenate([t[:, None] * xn[None], np.ones((len(t), 1))], axis=1)
    uv = project(camera, rays)
    ideal = K[:2, 2] + t[:, None] * (far - K[:2, 2])
    r_d = np.linalg.norm(uv - K[:2, 2], axis=1)
    r_u = np.linalg.norm(ideal - K[:2, 2], axis=1)
    displacement = float(abs(r_d[-1] - r_u[-1]) / r_u[-1])
    monotonic = bool(np.all(np.diff(r_d) > 0))
    return displacement, monotonic


def undistort_crop(
    image: np.ndarray,
    camera: Camera,
    K_out: np.ndarray,
    size: tuple[int, int],
    interpolation: int = cv2.INTER_LINEAR,
) -> np.ndarray:
    """Resample a distorted image into a pinhole camera ``K_out`` of the given size.

    The output camera has the input camera's orientation (no rectifying rotation);
    ``K_out`` may describe any crop or zoom of it. Pixels that fall outside the input
    image are black.

    Args:
        image: (H, W[, C]) image of ``camera``.
        K_out: (3, 3) intrinsics of the output image, OpenCV convention.
        size: (height, width) of the output.
    Returns:
        (height, width[, C]) image, same dtype.
    """
    h, w = size
    map1, map2 = cv2.initUndistortRectifyMap(camera.K, camera.dist, None, K_out, (w, h), cv2.CV_32FC1)
    return cv2.remap(image, map1, map2, interpolation, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
