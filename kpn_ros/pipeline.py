"""The node's moving parts that need no ROS graph: the newest-frame slot, the stamp
order gate, the reference keypoints of ``relative_pose`` and the covariances it publishes.

Frames go through a small slot: the subscription callback puts the newest message
there (pushing out, and counting as dropped, the oldest one no worker has taken yet
when it is full) and the workers take from it. So when frames come faster than the
model, the workers run on the newest ones and latency stays bounded by one inference
per worker instead of growing with a queue. With several workers (``workers``
parameter; the slot then holds as many frames) each take is numbered, and
:class:`InOrder` lets their outputs leave in that order.
"""
from __future__ import annotations

import contextlib
import threading
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Generic, TypeVar

import numpy as np

from kpn_core.pose import inflate_for_flip, pair_flip_probability, pose_covariance, pose_from_keypoints
from kpn_core.predict import Prediction

T = TypeVar("T")


class LatestSlot(Generic[T]):
    """A thread-safe slot holding only the newest ``capacity`` items.

    With one worker, capacity 1: the worker always gets the newest frame. With several,
    capacity = workers lets a frame wait while every worker is busy, instead of being
    replaced by the next arrival; the frames kept are taken oldest first (in stamp order).
    """

    def __init__(self, capacity: int = 1) -> None:
        if capacity < 1:
            raise ValueError(f"LatestSlot capacity must be at least 1, got {capacity}")
        self._items: deque[T] = deque(maxlen=capacity)
        self._cond = threading.Condition()
        self._closed = False
        self._taken = 0

    def put(self, item: T) -> bool:
        """Store ``item``; True when that pushed out one nobody had taken (a dropped frame)."""
        with self._cond:
            dropped = len(self._items) == self._items.maxlen
            self._items.append(item)
            self._cond.notify()
        return dropped

    def take(self, timeout: float | None = None) -> T | None:
        """The oldest item kept (removing it), waiting up to ``timeout`` s; None on timeout or close."""
        taken = self.take_numbered(timeout)
        return None if taken is None else taken[1]

    def take_numbered(self, timeout: float | None = None) -> tuple[int, T] | None:
        """Like :meth:`take`, with the item's take number (0, 1, 2, ... in the order taken)."""
        with self._cond:
            self._cond.wait_for(lambda: bool(self._items) or self._closed, timeout=timeout)
            if self._closed or not self._items:
                return None
            number, self._taken = self._taken, self._taken + 1
            return number, self._items.popleft()

    def close(self) -> None:
        """Wake every waiting :meth:`take` (they return None from then on)."""
        with self._cond:
            self._closed = True
            self._items.clear()
            self._cond.notify_all()

    @property
    def closed(self) -> bool:
        return self._closed


class InOrder:
    """A section that threads enter in the order of their numbers 0, 1, 2, ...

    Workers compute frames concurrently, but outputs must leave in the order the frames
    were taken (time never goes backwards and ``previous`` poses chain frame to frame):
    ``with in_order.turn(n):`` waits until the sections of every number below ``n``
    have run. Every number must have its turn exactly once, also for a frame that was
    rejected or failed (enter and leave at once), or the numbers after it wait forever.
    """

    def __init__(self) -> None:
        self._next = 0
        self._cond = threading.Condition()

    @contextlib.contextmanager
    def turn(self, number: int) -> Iterator[None]:
        with self._cond:
            if number < self._next:
                raise ValueError(f"turn {number} was already taken (next is {self._next})")
            self._cond.wait_for(lambda: self._next == number)
        try:
            yield
        finally:
            with self._cond:
                self._next += 1
                self._cond.notify_all()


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


def pose_gate(confidence: float, flag_score: float, min_confidence: float, min_flag_score: float) -> str | None:
    """Whether a frame's poses are published: None if so, else the event it is counted as.

    ``"frames_low_confidence"`` below ``min_confidence`` (no object, or keypoints not to be
    trusted), else ``"frames_flip_prone"`` when the orientation flag's score is below
    ``min_flag_score`` (the pose may be ~180 degrees off).
    """
    if not confidence >= min_confidence:
        return "frames_low_confidence"
    if not flag_score >= min_flag_score:
        return "frames_flip_prone"
    return None


def flip_translation_covariance(flip_probability: float, centroid_ref: np.ndarray) -> np.ndarray:
    """The translation covariance a possible flip adds to a RELATIVE pose, (6, 6) over (t, r).

    ``t = c_cur - R c_ref``: a mirrored keypoint order turns ``R`` by 180 degrees about
    some axis ``n`` (``R_flip = 2 n n^T - I``), which moves ``t`` by
    ``(I - R_flip) R c_ref = 2 (I - n n^T) c`` with ``c = R c_ref``. Over a uniformly
    random axis its second moment is ``4/15 (|c|^2 I + 7 c c^T)`` (trace ``8/3 |c|^2``);
    with probability ``p`` it adds ``p`` times that. The rotation part and the floors are
    kpn_core.pose.inflate_for_flip's. (An object pose needs no such term: its
    translation, the keypoints' centre, does not depend on their order.)

    Args:
        flip_probability: p in [0, 1].
        centroid_ref: (3,) the reference keypoints' centroid rotated into the current
            frame, ``R c_ref`` (camera frame).
    """
    p = float(np.clip(flip_probability, 0.0, 1.0))
    c = np.asarray(centroid_ref, np.float64)
    out = np.zeros((6, 6))
    out[:3, :3] = p * 4.0 / 15.0 * (c @ c * np.eye(3) + 7.0 * np.outer(c, c))
    return out


def scale_pose(T: np.ndarray, cov: np.ndarray, factor: float) -> tuple[np.ndarray, np.ndarray]:
    """A pose and its (t, r) covariance with translation in units ``factor`` times smaller
    (object units -> metres with ``factor = object_size / 2``)."""
    T, cov = np.array(T, dtype=np.float64), np.array(cov, dtype=np.float64)
    T[:3, 3] *= factor
    cov[:3, :] *= factor
    cov[:, :3] *= factor
    return T, cov


class ReferenceTracker:
    """Holds the reference keypoints and gives each frame's motion relative to them.

    ``mode="previous"``: the reference is the previous frame (frame-to-frame motion).
    ``mode="first"``: the first frame after construction or :meth:`reset` (motion
    since then). Only confident frames are given to :meth:`update` (the node publishes
    no pose for the others), so a reference is never a low-confidence frame. The
    reference frame itself gets the identity with kpn_core's floor covariance. Object
    units throughout (the node scales to metres with :func:`scale_pose`).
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
            pred: keypoints of the current, confident frame (camera frame of that image,
                object units); its ``flag_score`` and the reference's give the flip risk
                of the pair (kpn_core.pose.pair_flip_probability: exactly one flag wrong).
        Returns:
            (T_cur_ref (4, 4) float64 with ``points_cur ~ T_cur_ref @ points_ref``,
            covariance (6, 6) over (tx, ty, tz, rx, ry, rz): the alignment residual's
            (kpn_core.pose.pose_covariance) plus :func:`flip_translation_covariance`,
            inflated for the flip and floored by kpn_core.pose.inflate_for_flip; never zero).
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
            return np.eye(4), inflate_for_flip(np.zeros((6, 6)), 0.0)
        T, rms = pose_from_keypoints(ref, pred)
        flip = pair_flip_probability(ref.flag_score, pred.flag_score)
        c = T[:3, :3] @ ref.points_cam.mean(axis=0)
        cov = pose_covariance(ref.points_cam, T, rms) + flip_translation_covariance(flip, c)
        return T, inflate_for_flip(cov, flip)
