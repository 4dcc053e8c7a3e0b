"""What the keypoint node shows: RViz markers (keypoints, object axes, confidence) and the debug overlay.

Pure functions from numpy arrays to visualization_msgs; colours are
``kpn_core.viz.keypoint_colors``, the colours of every other picture. Camera frame:
docs/conventions.md (OpenCV optical frame, -y is up).
"""
from __future__ import annotations

import cv2
import numpy as np
from geometry_msgs.msg import Point
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from kpn_core.viz import draw_points, keypoint_colors


def keypoints_to_markers(
    points_cam: np.ndarray, header: Header, diameter: float | None = None, ns: str = "kpn"
) -> MarkerArray:
    """RViz markers for the keypoints: a DELETEALL first, then spheres and labels.

    The leading DELETEALL clears everything this publisher showed before, so a
    keypoint that becomes non-finite (or a model with fewer keypoints) leaves no
    stale sphere behind. Keypoint i is sphere ``id = i`` in namespace ``ns`` and its
    colour is ``kpn_core.viz.keypoint_colors`` (the colour of every other picture),
    as RGBA in 0-1.

    Args:
        points_cam: (N, 3) camera-frame points.
        header: copied into every marker (frame and stamp of the image).
        diameter: sphere size in model units; default 3% of the median depth, so
            markers stay visible whatever the scale of the model.
    Returns:
        MarkerArray with 1 + 2 * (number of finite keypoints) markers.
    """
    pts = np.asarray(points_cam, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"markers need (N, 3) points, got {pts.shape}")
    finite = np.all(np.isfinite(pts), axis=1)
    if diameter is None:
        diameter = 0.03 * float(np.median(np.abs(pts[finite, 2]))) if finite.any() else 0.1
    diameter = max(float(diameter), 1e-6)
    colors = keypoint_colors(len(pts)).astype(np.float64) / 255.0
    clear = Marker(header=header, ns=ns, id=0, action=Marker.DELETEALL)
    out = MarkerArray(markers=[clear])
    for i in np.flatnonzero(finite):
        rgba = ColorRGBA(r=float(colors[i, 0]), g=float(colors[i, 1]), b=float(colors[i, 2]), a=1.0)
        position = Point(x=float(pts[i, 0]), y=float(pts[i, 1]), z=float(pts[i, 2]))
        sphere = Marker(header=header, ns=ns, id=int(i), type=Marker.SPHERE, action=Marker.ADD, color=rgba)
        sphere.pose.position = position
        sphere.pose.orientation.w = 1.0
        sphere.scale.x = sphere.scale.y = sphere.scale.z = diameter
        label = Marker(header=header, ns=ns + "/labels", id=int(i), type=Marker.TEXT_VIEW_FACING, action=Marker.ADD)
        label.pose.position = Point(x=position.x, y=position.y - diameter, z=position.z)  # above: -y is up
        label.pose.orientation.w = 1.0
        label.scale.z = diameter
        label.color = rgba
        label.text = str(int(i))
        out.markers += [sphere, label]
    return out


def object_axes_markers(
    T_cam_object: np.ndarray, header: Header, length: float, ns: str = "kpn/object"
) -> list[Marker]:
    """Three arrows for the object's axes (x red, y green, z blue), ids 0, 1, 2 in ``ns``.

    Args:
        T_cam_object: (4, 4) the object's pose in the camera frame (output units).
        length: arrow length in output units.
    """
    T = np.asarray(T_cam_object, dtype=np.float64)
    origin = T[:3, 3]
    out = []
    for i, rgb in enumerate(((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))):
        m = Marker(header=header, ns=ns, id=i, type=Marker.ARROW, action=Marker.ADD)
        m.pose.orientation.w = 1.0
        tip = origin + length * T[:3, i]
        m.points = [Point(x=float(origin[0]), y=float(origin[1]), z=float(origin[2])),
                    Point(x=float(tip[0]), y=float(tip[1]), z=float(tip[2]))]
        m.scale.x, m.scale.y, m.scale.z = 0.05 * length, 0.1 * length, 0.15 * length  # shaft, head diameters, head
        m.color = ColorRGBA(r=rgb[0], g=rgb[1], b=rgb[2], a=1.0)
        out.append(m)
    return out


def text_marker(text: str, position: np.ndarray, header: Header, size: float, ns: str = "kpn/confidence") -> Marker:
    """A white view-facing text (e.g. the frame's confidence) at ``position`` (camera frame)."""
    m = Marker(header=header, ns=ns, id=0, type=Marker.TEXT_VIEW_FACING, action=Marker.ADD, text=text)
    m.pose.position = Point(x=float(position[0]), y=float(position[1]), z=float(position[2]))
    m.pose.orientation.w = 1.0
    m.scale.z = max(float(size), 1e-6)
    m.color = ColorRGBA(r=1.0, g=1.0, b=1.0, a=1.0)
    return m


def frame_markers(
    points_cam: np.ndarray,
    header: Header,
    confidence: float,
    min_confidence: float,
    object_T: np.ndarray | None = None,
    axes_length: float = 1.0,
    diameter: float = 0.0,
) -> MarkerArray:
    """Everything the node shows for one frame.

    Confident (``confidence >= min_confidence``): the keypoints (after a DELETEALL);
    otherwise only the DELETEALL, so that nothing of the last confident frame stays.
    Then the object's axes when ``object_T`` is given, and the confidence as text above
    the keypoints (with the threshold when below it).

    Args:
        points_cam: (N, 3) camera-frame keypoints in output units.
        object_T: (4, 4) object pose in the camera frame (output units), or None.
        axes_length: arrow length (half the object's longest side in output units).
        diameter: sphere size in output units; 0: 3% of the median keypoint depth.
    """
    pts = np.asarray(points_cam, dtype=np.float64)
    confident = confidence >= min_confidence
    if confident:
        arr = keypoints_to_markers(pts, header, diameter=diameter or None)
    else:
        arr = MarkerArray(markers=[Marker(header=header, ns="kpn", id=0, action=Marker.DELETEALL)])
    if object_T is not None:
        arr.markers += object_axes_markers(object_T, header, length=axes_length)
    finite = pts[np.all(np.isfinite(pts), axis=1)]
    if len(finite):
        size = diameter or 0.03 * float(np.median(np.abs(finite[:, 2])))
        where = finite.mean(axis=0) - [0.0, 4 * size, 0.0]  # above the keypoints (-y is up)
        text = f"{confidence:.2f}" if confident else f"{confidence:.2f} < {min_confidence:.2f}"
        arr.markers.append(text_marker(text, where, header, 2 * size))
    return arr


def debug_overlay(rgb: np.ndarray, uv: np.ndarray, confidence: float, min_confidence: float) -> np.ndarray:
    """(H, W, 3) uint8 copy of ``rgb`` with the numbered keypoints ``uv`` (N, 2) and the confidence written on it."""
    overlay = draw_points(rgb, uv, labels=True)
    below = "" if confidence >= min_confidence else f" < {min_confidence:.2f}: no pose"
    text = f"confidence {confidence:.2f}{below}"
    cv2.putText(overlay, text, (5, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return overlay
