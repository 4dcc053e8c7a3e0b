"""Counters and sliding-window rates/latencies for the node's diagnostics.

Pure bookkeeping on monotonic seconds given by the caller, so it is tested with a
fake clock. Thread-safe: callbacks and the worker thread both record.
"""
from __future__ import annotations

import threading
from collections import Counter, deque
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StreamLoss:
    """The camera's rate and the share of its frames that never arrived, from stamps.

    ``camera_rate_hz`` is NaN (and ``missing_share`` NaN) when the stamps do not show
    a regular rate (fewer than ``min_frames`` frames, or intervals that are not close to
    whole multiples of one period: a triggered or variable-rate camera).
    """

    camera_rate_hz: float
    received: int
    expected: int
    missing_share: float


def estimate_stream_loss(
    stamps, min_frames: int = 8, tolerance: float = 0.25, max_rate_hz: float = 1000.0
) -> StreamLoss:
    """Estimate a camera's period and its lost frames from the header stamps that arrived.

    A camera stamps its frames at a regular period ``T``; frames lost on the way leave
    gaps that are whole multiples of ``T``. ``T`` starts as the 5th percentile of the
    intervals (the shortest gaps, robust to a single odd pair) and is refined by least
    squares over ``interval_i ~ k_i T`` with ``k_i = round(interval_i / T)``, repeated
    until the ``k_i`` settle. The stamps are regular when at least 80 % of the intervals
    lie within ``tolerance`` periods of a whole multiple, fewer than 5 % are shorter
    than ``1 - tolerance`` periods, the median gap is at most 10 periods and the rate
    is at most ``max_rate_hz``. Then ``expected = round(span / T) + 1`` and
    ``missing_share = 1 - received / expected``.

    Args:
        stamps: header stamps (seconds) of the frames received in a window, any order;
            repeated stamps count once.
    """
    t = np.unique(np.asarray(list(stamps), dtype=np.float64))
    n = len(t)
    nan = float("nan")
    if n < min_frames:
        return StreamLoss(nan, n, n, nan)
    d = np.diff(t)
    T = float(np.percentile(d, 5))
    if not T > 0:
        return StreamLoss(nan, n, n, nan)
    k = np.zeros_like(d)
    for _ in range(20):  # until the multiples stop changing (the first T is a little short)
        k_new = np.maximum(np.round(d / T), 1.0)
        if np.array_equal(k_new, k):
            break
        k = k_new
        T = float(d.sum() / k.sum())
    ratio = d / T
    # Regular: most gaps are whole multiples of T, hardly any shorter, most of them short
    # (a burst of frames microseconds apart among seconds-long gaps is not a camera).
    regular = (
        np.mean(np.abs(ratio - np.round(ratio)) < tolerance) >= 0.8
        and np.mean(ratio < 1.0 - tolerance) < 0.05
        and np.median(np.round(ratio)) <= 10
        and max_rate_hz * T >= 1.0
    )
    if not regular:
        return StreamLoss(nan, n, n, nan)
    expected = int(round((t[-1] - t[0]) / T)) + 1
    return StreamLoss(1.0 / T, n, expected, max(0.0, 1.0 - n / expected))


class FrameStats:
    """What /diagnostics reports: input and processing rates, latencies, drops, rejections.

    Rates and latency percentiles are over the last ``window`` seconds (or since
    ``start`` while less time has passed); counts are totals since start.
    """

    def __init__(self, start: float, window: float = 5.0) -> None:
        self.start = float(start)
        self.window = float(window)
        self._lock = threading.Lock()
        self._received: deque[float] = deque()
        self._processed: deque[tuple[float, float, float]] = deque()  # (time, latency, processing)
        self.received = 0
        self.processed = 0
        self.dropped = 0
        self.errors = 0
        self.rejected: Counter[str] = Counter()
        self.events: Counter[str] = Counter()  # frames_out_of_order, time_jumps, frames_low_confidence, ...
        self._rejected_times: deque[float] = deque()
        self._stamps: deque[tuple[float, float]] = deque()  # (arrival, header stamp) of received frames

    def _trim(self, now: float) -> None:
        for q, key in ((self._received, None), (self._processed, 0), (self._rejected_times, None), (self._stamps, 0)):
            while q and (q[0] if key is None else q[0][key]) < now - self.window:
                q.popleft()

    def frame_received(self, now: float, replaced: bool, stamp: float | None = None) -> None:
        """A frame arrived; ``replaced``: it pushed out one that was never processed;
        ``stamp``: its header stamp (seconds), for :func:`estimate_stream_loss`."""
        with self._lock:
            self.received += 1
            self.dropped += int(replaced)
            self._received.append(now)
            if stamp is not None:
                self._stamps.append((now, stamp))

    def count(self, event: str, n: int = 1) -> None:
        """Count an event (reported as a value named ``event``)."""
        with self._lock:
            self.events[event] += n

    def stream_loss(self, now: float) -> StreamLoss:
        """:func:`estimate_stream_loss` over the stamps received in the window."""
        with self._lock:
            self._trim(now)
            stamps = [s for _, s in self._stamps]
        return estimate_stream_loss(stamps)

    def frame_processed(self, now: float, latency: float, processing: float) -> None:
        """Outputs of a frame were published.

        Args:
            latency: seconds from the image's header stamp to publication.
            processing: seconds from the message's arrival to publication.
        """
        with self._lock:
            self.processed += 1
            self._processed.append((now, latency, processing))

    def message_rejected(self, now: float, reason: str) -> None:
        """A message could not be used (``reason``: a short key, e.g. ``image``)."""
        with self._lock:
            self.rejected[reason] += 1
            self._rejected_times.append(now)

    def error(self) -> None:
        """Processing failed unexpectedly (a bug, not bad input)."""
        with self._lock:
            self.errors += 1

    def summary(self, now: float) -> dict[str, float | int]:
        """Rates (Hz) and latencies (ms) over the window, and the totals."""
        with self._lock:
            self._trim(now)
            span = max(min(self.window, now - self.start), 1e-3)
            lat = np.array([p[1] for p in self._processed]) * 1e3
            proc = np.array([p[2] for p in self._processed]) * 1e3
            out: dict[str, float | int] = {
                "input_rate_hz": len(self._received) / span,
                "processing_rate_hz": len(self._processed) / span,
                "latency_mean_ms": float(lat.mean()) if lat.size else float("nan"),
                "latency_p50_ms": float(np.percentile(lat, 50)) if lat.size else float("nan"),
                "latency_p95_ms": float(np.percentile(lat, 95)) if lat.size else float("nan"),
                "processing_mean_ms": float(proc.mean()) if proc.size else float("nan"),
                "frames_received": self.received,
                "frames_processed": self.processed,
                "frames_dropped": self.dropped,
                "messages_rejected": sum(self.rejected.values()),
                "rejected_in_window": len(self._rejected_times),
                "errors": self.errors,
            }
            for reason, n in sorted(self.rejected.items()):
                out[f"rejected_{reason}"] = n
            for event, n in sorted(self.events.items()):
                out[event] = n
            return out
