"""The crop map: from an input image of any size to the S x S network input and back.

A crop box ``(x0, y0, w, h)`` in input pixels (integers; it may reach past the image,
where black is filled in) is cut out and resized to S x S (:func:`crop_and_resize`).
Pixels map back with the inverse of that affine map (pixel-centre convention of
kpn_core.geometry)::

    u_input = (u_model + 0.5) * w / S - 0.5 + x0          (same for v with h, y0)

and the intrinsics the network saw are ``scale_intrinsics(crop_intrinsics(K, x0, y0),
S / w, S / h)`` (:func:`input_to_model_K`). kpn_core.predict's Detector applies it.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from .geometry import crop_intrinsics, scale_intrinsics

Crop = tuple[int, int, int, int]  # (x0, y0, w, h) in input pixels


def centre_square_crop(height: int, width: int) -> Crop:
    """The default crop box: the largest centred square of an H x W image, (x0, y0, s, s)."""
    s = min(height, width)
    return ((width - s) // 2, (height - s) // 2, s, s)


def square_box_around(box: Sequence[float], margin: float = 0.0) -> Crop:
    """A square crop box centred on a (detector) box ``(x0, y0, w, h)``.

    The network was trained on undistorted images, so a non-square box (which the
    resize would stretch) should be squared first. The side is ``max(w, h) * (1 +
    margin)`` rounded to whole pixels; the box may reach past the image (black fill).
    """
    x0, y0, w, h = (float(c) for c in box)
    if w <= 0 or h <= 0 or margin < 0:
        raise ValueError(f"box must have a positive size and margin >= 0, got box {tuple(box)!r}, margin {margin}")
    side = max(1, int(round(max(w, h) * (1.0 + margin))))
    cu, cv = x0 + w / 2.0, y0 + h / 2.0  # centre in edge coordinates (pixel i spans [i, i + 1))
    return int(round(cu - side / 2.0)), int(round(cv - side / 2.0)), side, side


def validate_crop(crop: Sequence[float], where: str = "crop") -> Crop:
    """Check a crop box ``(x0, y0, w, h)``: integers, positive size. Returns it as ints."""
    if len(crop) != 4:
        raise ValueError(f"{where} must be (x0, y0, w, h), got {tuple(crop)!r}")
    if any(float(c) != int(c) for c in crop):
        raise ValueError(f"{where} must hold whole pixels, got {tuple(crop)!r}")
    x0, y0, w, h = (int(c) for c in crop)
    if w <= 0 or h <= 0:
        raise ValueError(f"{where} must have a positive width and height, got {tuple(crop)!r}")
    return x0, y0, w, h


def model_to_input_uv(uv_model: np.ndarray, crop: Crop, size: int) -> np.ndarray:
    """Map pixels of the S x S network input back to the input image.

    Args:
        uv_model: (*, 2) pixel coordinates in the network input.
        crop: (x0, y0, w, h) box the network input was resized from.
        size: S.
    Returns:
        (*, 2) input-image pixel coordinates.
    """
    x0, y0, w, h = crop
    scale = np.array([w / size, h / size])
    return (np.asarray(uv_model, dtype=np.float64) + 0.5) * scale - 0.5 + np.array([x0, y0], dtype=np.float64)


def input_to_model_uv(uv_input: np.ndarray, crop: Crop, size: int) -> np.ndarray:
    """Inverse of :func:`model_to_input_uv`: (*, 2) input pixels -> network-input pixels."""
    x0, y0, w, h = crop
    scale = np.array([size / w, size / h])
    return (np.asarray(uv_input, dtype=np.float64) - np.array([x0, y0], dtype=np.float64) + 0.5) * scale - 0.5


def input_to_model_K(K_input: np.ndarray, crop: Crop, size: int) -> np.ndarray:
    """Intrinsics of the network input, given those of the input image. (3, 3) float64."""
    x0, y0, w, h = crop
    return scale_intrinsics(crop_intrinsics(np.asarray(K_input), x0, y0), size / w, size / h)


def model_to_input_K(K_model: np.ndarray, crop: Crop, size: int) -> np.ndarray:
    """Inverse of :func:`input_to_model_K`: intrinsics of the input image. (3, 3) float64."""
    x0, y0, w, h = crop
    return crop_intrinsics(scale_intrinsics(np.asarray(K_model), w / size, h / size), -x0, -y0)


def crop_and_resize(image: np.ndarray, crop: Crop, size: int) -> np.ndarray:
    """Cut ``crop`` out of an RGB image (black outside the image) and resize to size x size.

    Args:
        image: (H, W, 3) uint8 RGB.
    Returns:
        (size, size, 3) uint8 RGB. Area averaging when shrinking (no aliasing), bilinear
        when enlarging; both follow the pixel-centre map of :func:`model_to_input_uv`.
    """
    x0, y0, w, h = crop
    H, W = image.shape[:2]
    pad = (max(0, -y0), max(0, y0 + h - H), max(0, -x0), max(0, x0 + w - W))  # top, bottom, left, right
    if any(pad):
        image = cv2.copyMakeBorder(image, *pad, cv2.BORDER_CONSTANT, value=(0, 0, 0))
        x0, y0 = x0 + pad[2], y0 + pad[0]
    patch = image[y0 : y0 + h, x0 : x0 + w]
    if (w, h) == (size, size):
        return np.ascontiguousarray(patch)
    interp = cv2.INTER_AREA if w >= size and h >= size else cv2.INTER_LINEAR
    return cv2.resize(patch, (size, size), interpolation=interp)
