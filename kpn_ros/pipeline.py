"""The node's moving parts that need no ROS graph: the newest-frame slot, the stamp
order gate, the reference keypoints of ``relative_pose`` and the covariances it publishes.

Frames go through a one-element slot: the subscription callback puts the newest
message there (replacing, and counting as dropped, one the worker has not taken
yet) and the worker thread takes it. So when frames come faster than the model,
the worker always runs on the newest one and latency stays bounded by one
inference instead of growing with a queue.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass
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


@dataclass(frozen=True)
class StampDecision:
    """What :meth:`StampGate.classify` says about one frame.

    ``action``: ``"process"``, ``"drop"`` (older than the last processed frame: out of
    order) or ``"reset"`` (stamped more than the threshold before the last processed
    one: the clock restarted; process it and reset the reference). ``back_s``: how far
    before the last processed stamp it lies (0 when not).
    """

    action: str
    back_s: float = 0.0


class StampGate:
    """Keeps outputs monotonic in time: frames older than the last processed one are dropped,
    except after a backwards jump of more than ``jump_threshold`` seconds (a restarted
    clock: a bag played again, a simulation reset), which starts time over.

    :meth:`classify` decides, :meth:`processed` records a frame whose outputs went
    out (so a frame rejected as bad input does not move the gate). Equal stamps pass
    (a driver repeating a stamp is not out of order). Used by the worker thread only.
    """

    def __init__(self, jump_threshold: float = 1.0) -> None:
        if not jump_threshold > 0:
            raise ValueError(f"jump_threshold must be > 0 s, got {jump_threshold}")
        self.jump_threshold = float(jump_threshold)
        self.last: float | None = None

    def classify(self, stamp: float) -> StampDecision:
        """Decide for a frame stamped ``stamp`` (seconds)."""
        if self.last is None or stamp >= self.last:
            return StampDecision("process")
        back = self.last - stamp
        return StampDecision("reset" if back > self.jump_threshold else "drop", back)

    def processed(self, stamp: float) -> None:
        """The frame stamped ``stamp`` was processed: later frames must not be older."""
        if self.last is None or stamp >= self.last or self.last - stamp > self.jump_threshold:
            self.last = stamp

    def reset(self) -> None:
        self.last = None


#: Floors of the published standard deviations: no covariance is ever zero (a zero
#: covariance claims certainty; identical frames, or the reference frame itself, would
#: otherwise get one). Object units (the canonical object's longest side is 2) and radians.
MIN_TRANSLATION_STD = 1e-3
MIN_ROTATION_STD = np.radians(0.1)


def floor_covariance(cov: np.ndarray, translation_scale: float = 1.0) -> np.ndarray:
    """``cov`` with its diagonal raised to at least the floor variances.

    Args:
        cov: (6, 6) over (tx, ty, tz, rx, ry, rz) (ROS PoseWithCovariance order).
        translation_scale: output units per object unit (``object_size / 2`` for metres).
    Returns:
        (6, 6) symmetric, positive definite.
    """
    out = np.array(cov, dtype=np.float64)
    floor = np.r_[np.full(3, (MIN_TRANSLATION_STD * translation_scale) ** 2), np.full(3, MIN_ROTATION_STD**2)]
    d = np.diag(out)
    out[np.diag_indices(6)] = np.maximum(d, 0.0) + floor
    return 0.5 * (out + out.T)


def flip_covariance(flip_probability: float, centroid: np.ndarray) -> np.ndarray:
    """Covariance a possible orientation flip adds to a pose, (6, 6) over (t, r).

    A flipped keypoint ordering gives a pose wrong by about 180 degrees about an
    unknown axis: as a mixture, rotation vector variance ``p pi^2 / 3`` per axis (a
    uniformly distributed axis), and the translation, which moves the object's
    centroid ``c`` by up to ``2 |c|``, ``p 4 |c|^2 / 3`` per axis.

    Args:
        flip_probability: p in [0, 1].
        centroid: (3,) the object's centre in the camera frame (output units).
    """
    p = float(np.clip(flip_probability, 0.0, 1.0))
    c2 = float(np.sum(np.asarray(centroid, np.float64) ** 2))
    return np.diag(np.r_[np.full(3, p * 4.0 * c2 / 3.0), np.full(3, p * np.pi**2 / 3.0)])


class ReferenceTracker:
    """Holds the reference keypoints and gives each frame's motion relative to them.

    ``mode="previous"``: the reference is the previous frame (frame-to-frame motion).
    ``mode="first"``: the first frame after construction or :meth:`reset` (motion
    since then). Only confident frames are given to :meth:`update` (the node publishes
    no pose for the others), so a reference is never a low-confidence frame. The
    reference frame itself gets the identity with the floor covariance.
    Thread-safe, so the reset service may run beside the worker.
    """

    def __init__(self, mode: str = "previous") -> None:
        self._lock = threading.Lock()
        self._ref: Prediction | None = None
        self._ref_flag = 1.0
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

    def update(self, pred: Prediction, flag_score: float = 1.0, translation_scale: float = 1.0
               ) -> tuple[np.ndarray, np.ndarray]:
        """Motion of the object from the reference to ``pred``'s frame.

        Args:
            pred: keypoints of the current, confident frame (camera frame of that image).
            flag_score: probability that this frame's orientation flag is right; the
                flip risk of the pair is ``1 - flag_ref * flag_cur``.
            translation_scale: output units per object unit (for the covariance floor).
        Returns:
            (T_cur_ref (4, 4) float64 with ``points_cur ~ T_cur_ref @ points_ref``,
            covariance (6, 6) over (tx, ty, tz, rx, ry, rz): the alignment residual's
            (kpn_core.pose.pose_covariance) plus :func:`flip_covariance`, floored by
            :func:`floor_covariance`; never zero).
        Raises:
            ValueError: non-finite keypoints (the reference is then left unchanged).
        """
        if not np.all(np.isfinite(pred.points_cam)):
            raise ValueError("keypoints are not finite; no relative pose for this frame")
        with self._lock:
            ref, ref_flag = self._ref, self._ref_flag
            if ref is None or self._mode == "previous":
                self._ref, self._ref_flag = pred, float(flag_score)
        if ref is None:
            return np.eye(4), floor_covariance(np.zeros((6, 6)), translation_scale)
        T, rms = pose_from_keypoints(ref, pred)
        flip = 1.0 - ref_flag * float(flag_score)
        # A wrong R moves t = c_cur - R c_ref by up to 2 |c_ref|.
        cov = pose_covariance(ref.points_cam, T, rms) + flip_covariance(flip, ref.points_cam.mean(axis=0))
        return T, floor_covariance(cov, translation_scale)
