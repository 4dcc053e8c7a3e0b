"""ROS message <-> numpy conversions: pure functions, no node, no DDS.

The pip wheels have no cv_bridge or sensor_msgs_py, so images and point clouds are
unpacked and packed here, following the sensor_msgs definitions exactly:

* ``Image``: ``height`` rows of ``step`` bytes each (``step >= width * bytes per
  pixel``; the tail of a row is padding), multi-byte channels in the byte order given
  by ``is_bigendian``. ``len(data)`` must equal ``step * height``.
* ``PointCloud2``: ``width * height`` records of ``point_step`` bytes; each field
  at its ``offset`` with its ``datatype``; ``row_step = point_step * width``.
* Covariances are row-major 6x6 over (x, y, z, rotation about x, y, z).

Every function raises ``ValueError`` naming the problem (and the value received) for
input it cannot convert; the node counts those and drops the message.

Camera frame and pixels follow docs/conventions.md (OpenCV optical frame; pixel
(0, 0) is the centre of the top-left pixel).
"""
from __future__ import annotations

import array

import cv2
import numpy as np
from geometry_msgs.msg import PoseWithCovarianceStamped
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2, PointField
from std_msgs.msg import Header

from kpn_core.geometry import crop_intrinsics, scale_intrinsics

# encoding -> (channels, bytes per channel, index of R, G, B in the pixel; None for mono)
IMAGE_ENCODINGS: dict[str, tuple[int, int, tuple[int, int, int] | None]] = {
    "rgb8": (3, 1, (0, 1, 2)),
    "bgr8": (3, 1, (2, 1, 0)),
    "rgba8": (4, 1, (0, 1, 2)),
    "bgra8": (4, 1, (2, 1, 0)),
    "mono8": (1, 1, None),
    "mono16": (1, 2, None),
}



def _uint8_payload(data: np.ndarray) -> array.array:
    """Bytes of an array as the ``array('B')`` a ``uint8[]`` field stores.

    Assigning bytes or a list to a message field makes the generated setter check
    every element in Python (seconds for a camera frame); an ``array('B')`` is taken
    as it is.
    """
    out = array.array("B")
    out.frombytes(np.ascontiguousarray(data).view(np.uint8).reshape(-1).data)
    return out


# ----------------------------------------------------------------------------- images in


def image_to_rgb(msg: Image) -> np.ndarray:
    """Decode a sensor_msgs/Image to RGB.

    Honours ``step`` (row padding) and ``is_bigendian``. ``rgb8`` and ``rgba8`` come
    back as zero-copy views of ``msg.data`` (possibly strided); other encodings are
    converted into a new array. mono16 maps its full 16-bit range to 8 bits
    (``value >> 8``, as cv_bridge scales depth changes) and is replicated to three
    channels.

    Args:
        msg: the image; encodings in :data:`IMAGE_ENCODINGS`.
    Returns:
        (H, W, 3) uint8 RGB. Treat it as read-only (it may alias the message).
    Raises:
        ValueError: unknown encoding, zero size, step shorter than a row, or a data
            length other than ``step * height``.
    """
    enc = msg.encoding
    if enc not in IMAGE_ENCODINGS:
        raise ValueError(f"unsupported image encoding {enc!r} (supported: {', '.join(IMAGE_ENCODINGS)})")
    channels, nbytes, rgb_index = IMAGE_ENCODINGS[enc]
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    if height == 0 or width == 0:
        raise ValueError(f"zero-sized image ({width}x{height})")
    row_bytes = width * channels * nbytes
    if step < row_bytes:
        raise ValueError(f"image step {step} is shorter than a row of {width} {enc} pixels ({row_bytes} bytes)")
    size = len(msg.data)
    if size != step * height:
        raise ValueError(f"image data has {size} bytes, expected step * height = {step} * {height} = {step * height}")
    dtype = np.dtype(np.uint8) if nbytes == 1 else np.dtype(">u2" if msg.is_bigendian else "<u2")
    buf = np.frombuffer(msg.data, dtype=np.uint8)  # zero-copy over the message's buffer
    pixels = np.ndarray(
        shape=(height, width, channels), dtype=dtype, buffer=buf, strides=(step, channels * nbytes, nbytes)
    )
    if rgb_index == (0, 1, 2):
        return pixels[..., :3]  # rgb8 / rgba8: a view, alpha dropped
    # OpenCV's SIMD colour conversions take the padded rows as they are (about 10x
    # faster than numpy fancy indexing on a 640x480 frame).
    if rgb_index is not None:
        return cv2.cvtColor(pixels, cv2.COLOR_BGR2RGB if channels == 3 else cv2.COLOR_BGRA2RGB)
    mono = pixels[..., 0]
    if nbytes == 2:
        mono = (mono >> 8).astype(np.uint8)
    return cv2.cvtColor(mono, cv2.COLOR_GRAY2RGB)


def compressed_image_to_rgb(msg: CompressedImage) -> np.ndarray:
    """Decode a sensor_msgs/CompressedImage (JPEG, PNG, anything cv2.imdecode reads).

    Returns:
        (H, W, 3) uint8 RGB (grey and 16-bit images are converted by OpenCV).
    Raises:
        ValueError: empty data, a ``compressedDepth`` stream, or undecodable bytes.
    """
    fmt = msg.format
    if len(msg.data) == 0:
        raise ValueError(f"compressed image (format {fmt!r}) has no data")
    if "compresseddepth" in fmt.lower():
        raise ValueError(f"compressed depth images are not supported (format {fmt!r})")
    bgr = cv2.imdecode(np.frombuffer(msg.data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if bgr is None or bgr.size == 0:
        raise ValueError(f"undecodable compressed image (format {fmt!r}, {len(msg.data)} bytes)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def camera_info_to_K(msg: CameraInfo, matrix: str = "k") -> np.ndarray:
    """Intrinsics of the image a CameraInfo describes.

    ``matrix="k"`` uses K, the intrinsics of the raw (distorted) image; ``"p"`` uses
    the left 3x3 of P, the intrinsics of the rectified image (image_proc's
    ``image_rect``). Binning and the region of interest are applied as
    image_geometry does, under the pixel-centre convention: a ROI shifts the
    principal point by (-x_offset, -y_offset); binning b maps ``u + 0.5`` to
    ``(u + 0.5) / b``. Distortion is not modelled (feed rectified images for
    accurate 3D points).

    Returns:
        (3, 3) float64 K of the image on the wire.
    Raises:
        ValueError: K[0] == 0 (uncalibrated camera), non-positive or non-finite
            focal lengths, or a last row other than (0, 0, 1).
    """
    if matrix not in ("k", "p"):
        raise ValueError(f"camera_info matrix must be 'k' or 'p', got {matrix!r}")
    if matrix == "k":
        K = np.asarray(msg.k, dtype=np.float64).reshape(3, 3)
    else:
        K = np.asarray(msg.p, dtype=np.float64).reshape(3, 4)[:, :3]
    name = "K" if matrix == "k" else "P"
    if K[0, 0] == 0:
        raise ValueError(f"CameraInfo {name}[0] == 0: the camera is not calibrated")
    if not np.all(np.isfinite(K)) or K[0, 0] < 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0.0, 0.0, 1.0]):
        raise ValueError(f"CameraInfo {name} is not a pinhole matrix with fx, fy > 0: {K.ravel().tolist()}")
    roi = msg.roi
    if roi.width > 0 and roi.height > 0:
        K = crop_intrinsics(K, float(roi.x_offset), float(roi.y_offset))
    bx, by = max(int(msg.binning_x), 1), max(int(msg.binning_y), 1)
    return scale_intrinsics(K, 1.0 / bx, 1.0 / by) if bx > 1 or by > 1 else K.copy()


def camera_info_size(msg: CameraInfo) -> tuple[int, int]:
    """(width, height) of the images the CameraInfo describes, after binning and ROI."""
    roi = msg.roi
    w, h = (roi.width, roi.height) if roi.width > 0 and roi.height > 0 else (msg.width, msg.height)
    bx, by = max(int(msg.binning_x), 1), max(int(msg.binning_y), 1)
    return int(w) // bx, int(h) // by


# ----------------------------------------------------------------------------- images out


def rgb_to_image(rgb: np.ndarray, header: Header) -> Image:
    """Pack an RGB (or grey) uint8 array into a sensor_msgs/Image.

    Args:
        rgb: (H, W, 3) uint8 (rgb8) or (H, W) uint8 (mono8).
        header: copied into the message.
    Returns:
        Image with ``step = W * channels``, no padding.
    """
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or not (rgb.ndim == 2 or (rgb.ndim == 3 and rgb.shape[2] == 3)) or rgb.size == 0:
        raise ValueError(f"rgb_to_image needs a non-empty (H, W, 3) or (H, W) uint8 array, got {rgb.dtype} {rgb.shape}")
    msg = Image()
    msg.header = header
    msg.height, msg.width = int(rgb.shape[0]), int(rgb.shape[1])
    msg.encoding = "rgb8" if rgb.ndim == 3 else "mono8"
    msg.is_bigendian = False
    msg.step = msg.width * (3 if rgb.ndim == 3 else 1)
    msg.data = _uint8_payload(rgb)
    return msg


# ----------------------------------------------------------------------------- point clouds

# The keypoint cloud's record: float32 x, y, z (camera frame), u, v (pixels), uint32 id,
# float32 confidence (the frame's, the same in every point).
KEYPOINT_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("u", "<f4"), ("v", "<f4"), ("id", "<u4"),
                           ("confidence", "<f4")])

_POINTFIELD_DTYPES = {
    PointField.INT8: "i1",
    PointField.UINT8: "u1",
    PointField.INT16: "i2",
    PointField.UINT16: "u2",
    PointField.INT32: "i4",
    PointField.UINT32: "u4",
    PointField.FLOAT32: "f4",
    PointField.FLOAT64: "f8",
}
_NUMPY_TO_POINTFIELD = {np.dtype(v).newbyteorder("<").str[1:]: k for k, v in _POINTFIELD_DTYPES.items()}


def structured_to_pointcloud2(records: np.ndarray, header: Header, dense_fields: tuple[str, ...] | None = None
                              ) -> PointCloud2:
    """Pack a 1-D structured array (one record per point) into an unorganised PointCloud2.

    Field offsets, ``point_step`` (``records.dtype.itemsize``) and ``row_step`` come
    from the dtype; data are little-endian. ``is_dense`` is True when no float field
    (of ``dense_fields``, default all) holds NaN or inf.
    """
    records = np.asarray(records)
    if records.dtype.names is None or records.ndim != 1:
        raise ValueError(f"structured_to_pointcloud2 needs a 1-D structured array, got {records.dtype} {records.shape}")
    fields = []
    for name in records.dtype.names:
        ftype, offset = records.dtype.fields[name][:2]
        if ftype.shape != () or ftype.str[1:] not in _NUMPY_TO_POINTFIELD or ftype.byteorder == ">":
            raise ValueError(f"point field {name!r} has type {ftype}, not a little-endian PointField scalar type")
        fields.append(PointField(name=name, offset=int(offset), datatype=_NUMPY_TO_POINTFIELD[ftype.str[1:]], count=1))
    msg = PointCloud2()
    msg.header = header
    msg.height, msg.width = 1, int(len(records))
    msg.fields = fields
    msg.is_bigendian = False
    msg.point_step = int(records.dtype.itemsize)
    msg.row_step = msg.point_step * msg.width
    floats = [n for n in (dense_fields or records.dtype.names) if records.dtype[n].kind == "f"]
    msg.is_dense = bool(all(np.isfinite(records[n]).all() for n in floats))
    msg.data = _uint8_payload(records)
    return msg


def keypoints_to_pointcloud2(
    points_cam: np.ndarray, uv: np.ndarray, header: Header, confidence: float = float("nan")
) -> PointCloud2:
    """The ``keypoints`` message: one point per keypoint, in model order.

    Args:
        points_cam: (N, 3) camera optical-frame points (model units).
        uv: (N, 2) pixel coordinates in the input image.
        header: copied from the input image.
        confidence: the frame's confidence in [0, 1] (NaN: unknown), in every point.
    Returns:
        PointCloud2 with fields x, y, z, u, v (float32), id (uint32, the keypoint
        index) and confidence (float32), point_step 28.
    """
    points_cam, uv = np.asarray(points_cam), np.asarray(uv)
    if points_cam.ndim != 2 or points_cam.shape[1] != 3 or uv.shape != (len(points_cam), 2):
        raise ValueError(f"keypoints need points (N, 3) and uv (N, 2), got {points_cam.shape} and {uv.shape}")
    rec = np.zeros(len(points_cam), dtype=KEYPOINT_DTYPE)
    rec["x"], rec["y"], rec["z"] = points_cam[:, 0], points_cam[:, 1], points_cam[:, 2]
    rec["u"], rec["v"] = uv[:, 0], uv[:, 1]
    rec["id"] = np.arange(len(points_cam), dtype=np.uint32)
    rec["confidence"] = confidence
    return structured_to_pointcloud2(rec, header, dense_fields=("x", "y", "z", "u", "v"))


def pointcloud2_to_structured(msg: PointCloud2) -> np.ndarray:
    """Unpack a PointCloud2 into a 1-D structured array (zero-copy view of ``msg.data``).

    Honours field offsets, ``point_step``, ``row_step`` (row padding) and
    ``is_bigendian``. Fields with ``count != 1`` are kept as sub-arrays.

    Returns:
        (height * width,) structured array with one field per PointField.
    Raises:
        ValueError: unknown datatypes, fields past ``point_step``, or a data length
            other than ``row_step * height``.
    """
    order = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for f in msg.fields:
        if f.datatype not in _POINTFIELD_DTYPES:
            raise ValueError(f"point field {f.name!r} has unknown datatype {f.datatype}")
        base = np.dtype(order + _POINTFIELD_DTYPES[f.datatype])
        count = max(int(f.count), 1)
        if f.offset + base.itemsize * count > msg.point_step:
            raise ValueError(f"point field {f.name!r} (offset {f.offset}) runs past point_step {msg.point_step}")
        names.append(f.name)
        formats.append(base if count == 1 else (base, (count,)))
        offsets.append(int(f.offset))
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": int(msg.point_step)})
    height, width = int(msg.height), int(msg.width)
    if msg.row_step < msg.point_step * width:
        raise ValueError(f"row_step {msg.row_step} is shorter than width * point_step = {width * msg.point_step}")
    if len(msg.data) != msg.row_step * height:
        raise ValueError(
            f"point cloud data has {len(msg.data)} bytes, expected row_step * height = {msg.row_step * height}"
        )
    if height * width == 0:
        return np.zeros(0, dtype=dtype)
    buf = np.frombuffer(msg.data, dtype=np.uint8)
    rows = np.ndarray(shape=(height, width), dtype=dtype, buffer=buf, strides=(int(msg.row_step), int(msg.point_step)))
    return rows.reshape(-1) if msg.row_step == msg.point_step * width else np.ascontiguousarray(rows).reshape(-1)


# ----------------------------------------------------------------------------- poses


def rotation_matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of a rotation matrix, with w >= 0 (SciPy's Rotation).

    Args:
        R: (3, 3) rotation matrix (orthonormal, det +1).
    Returns:
        (4,) float64 (x, y, z, w), ROS/SciPy order.
    Raises:
        ValueError: not finite, not 3x3, or not a rotation (SciPy would silently
            project any matrix onto the nearest rotation).
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise ValueError(f"rotation must be a finite 3x3 matrix, got shape {R.shape}")
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > 1e-4 or np.linalg.det(R) <= 0:
        raise ValueError(f"not a rotation matrix (|R^T R - I| = {err:.2e}, det = {np.linalg.det(R):.3f})")
    q = Rotation.from_matrix(R).as_quat()  # (x, y, z, w)
    return -q if q[3] < 0 else q


def pose_to_msg(T_b_a: np.ndarray, covariance: np.ndarray, header: Header) -> PoseWithCovarianceStamped:
    """The ``relative_pose`` message from a rigid transform and its covariance.

    Args:
        T_b_a: (4, 4) rigid transform (the object's motion, camera frame).
        covariance: (6, 6) over (tx, ty, tz, rx, ry, rz), symmetric.
        header: copied from the current image.
    Returns:
        PoseWithCovarianceStamped: position = translation, orientation = rotation
        (x, y, z, w), covariance row-major.
    """
    T = np.asarray(T_b_a, dtype=np.float64)
    C = np.asarray(covariance, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError(f"pose must be a finite 4x4 rigid transform, got {T.tolist()}")
    if C.shape != (6, 6) or not np.all(np.isfinite(C)) or not np.allclose(C, C.T, rtol=1e-6, atol=1e-12):
        raise ValueError(f"covariance must be a finite symmetric 6x6 matrix, got shape {C.shape}")
    q = rotation_matrix_to_quaternion(T[:3, :3])
    msg = PoseWithCovarianceStamped()
    msg.header = header
    p = msg.pose.pose
    p.position.x, p.position.y, p.position.z = (float(v) for v in T[:3, 3])
    p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = (float(v) for v in q)
    msg.pose.covariance = C.reshape(-1).tolist()
    return msg


def stamp_seconds(header: Header) -> float:
    """The header's stamp in seconds (float64: sub-microsecond for any stamp of this century)."""
    return header.stamp.sec + 1e-9 * header.stamp.nanosec


def header_key(header: Header) -> tuple[int, int, str]:
    """(sec, nanosec, frame_id): matches an output to the input it came from."""
    return int(header.stamp.sec), int(header.stamp.nanosec), str(header.frame_id)
