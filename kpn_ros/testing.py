"""Helpers for tests and benchmarks: camera-like Image messages.

Not used by the node itself.
"""

from __future__ import annotations

import numpy as np
from sensor_msgs.msg import Image
from std_msgs.msg import Header

from .conversions import IMAGE_ENCODINGS, _uint8_payload


def make_test_image(rgb: np.ndarray, encoding: str, header: Header, padding: int = 0, bigendian: bool = False) -> Image:
    """Pack RGB uint8 into any supported encoding, with ``padding`` bytes per row.

    The inverse of :func:`kpn_ros.conversions.image_to_rgb` (up to the grey conversion: mono encodings
    take the rounded mean of R, G, B; mono16 stores ``grey * 257`` so ``>> 8``
    returns ``grey``). Used by the tests and the benchmark to publish what cameras
    publish.

    Args:
        rgb: (H, W, 3) uint8.
    """
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"make_test_image needs (H, W, 3) uint8, got {rgb.dtype} {rgb.shape}")
    if encoding not in IMAGE_ENCODINGS:
        raise ValueError(f"unsupported image encoding {encoding!r}")
    channels, nbytes, rgb_index = IMAGE_ENCODINGS[encoding]
    H, W = rgb.shape[:2]
    if rgb_index is None:
        grey = np.round(rgb.astype(np.float64).mean(axis=2)).astype(np.uint8)
        pix = grey[..., None] if nbytes == 1 else (grey.astype(np.uint16) * 257)[..., None]
    else:
        pix = np.full((H, W, channels), 255, np.uint8)
        pix[..., list(rgb_index)] = rgb
    dtype = np.dtype(np.uint8) if nbytes == 1 else np.dtype(">u2" if bigendian else "<u2")
    rows = np.ascontiguousarray(pix.astype(dtype)).view(np.uint8).reshape(H, W * channels * nbytes)
    rows = np.concatenate([rows, np.full((H, padding), 0xAB, np.uint8)], axis=1)
    msg = Image(header=header, height=H, width=W, encoding=encoding, is_bigendian=bool(bigendian and nbytes > 1))
    msg.step = rows.shape[1]
    msg.data = _uint8_payload(rows)
    return msg
