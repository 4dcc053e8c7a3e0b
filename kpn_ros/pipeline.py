"""The node's moving parts that need no ROS graph: the newest-frame slot and the
reference keypoints of ``relative_pose``.

Frames go through a one-element slot: the subscription callback puts the newest
message there (replacing, and counting as dropped, one the worker has not taken
yet) and the worker thread takes it. So when frames come faster than the model,
the worker always runs on the newest one and latency stays bounded by one
inference instead of growing with a queue.
"""
from __future__ import annotations

import threading
from typing import Generic, TypeVar

import numpy as np

from kpn_core.pose import pose_covariance, pose_from_keypoints
from kpn_core.predict import Prediction

T = TypeVar("T")


class LatestSlot(Generic[T]):
    """A thread-safe slot holding only the newest item."""

    def __init__(self) -> None:
        self._item: T | None = None
        self._cond = threading.Condition()
        self._closed = False

    def put(self, item: T) -> bool:
        """Store ``item``; True when it replaced one nobody had taken (a dropped frame)."""
        with self._cond:
            replaced = self._item is not None
            self._item = item
            self._cond.notify()
        return replaced

    def take(self, timeout: float | None = None) -> T | None:
        """The newest item (removing it), waiting up to ``timeout`` s; None on timeout or close."""
        with self._cond:
            self._cond.wait_for(lambda: self._item is not None or self._closed, timeout=timeout)
            item, self._item = self._item, None
            return item

    def close(self) -> None:
        """Wake every waiting :meth:`take` (they return None from then on)."""
        with self._cond:
            self._closed = True
            self._item = None
            self._cond.notify_all()

    @property
    def closed(self) -> bool:
        return self._closed


class ReferenceTracker:
    """Holds the reference keypoints and gives each frame's motion relative to them.

    ``mode="previous"``: the reference is the previous frame (frame-to-frame motion).
    ``mode="first"``: the first frame after construction or :meth:`reset` (motion
    since then). The reference frame itself gets the identity with zero covariance.
    Thread-safe, so the reset service may run beside the worker.
    """

    def __init__(self, mode: str = "previous") -> None:
        self._lock = threading.Lock()
        self._ref: Prediction | None = None
        self.mode = mode

    @property
    def mode(self) -> str:
        return self._mode

    @mode.setter
    def mode(self, mode: str) -> None:
        if mode not in ("previous", "first"):
            raise ValueError(f"reference mode must be 'previous' or 'first', got {mode!r}")
        self._mode = mode

    def reset(self) -> None:
        """The next frame becomes the reference."""
        with self._lock:
            self._ref = None

    def update(self, pred: Prediction) -> tuple[np.ndarray, np.ndarray]:
        """Motion of the object from the reference to ``pred``'s frame.

        Args:
            pred: keypoints of the current frame (camera frame of that image).
        Returns:
            (T_cur_ref (4, 4) float64 with ``points_cur ~ T_cur_ref @ points_ref``,
            covariance (6, 6) over (tx, ty, tz, rx, ry, rz) from the alignment
            residual, see kpn_core.pose.pose_covariance).
        Raises:
            ValueError: non-finite keypoints (the reference is then left unchanged).
        """
        if not np.all(np.isfinite(pred.points_cam)):
            raise ValueError("keypoints are not finite; no relative pose for this frame")
        with self._lock:
            ref = self._ref
            if ref is None or self._mode == "previous":
                self._ref = pred
        if ref is None:
            return np.eye(4), np.zeros((6, 6))
        T, rms = pose_from_keypoints(ref, pred)
        return T, pose_covariance(ref.points_cam, T, rms)
