"""Counters and sliding-window rates/latencies for the node's diagnostics.

Pure bookkeeping on monotonic seconds given by the caller, so it is tested with a
fake clock. Thread-safe: callbacks and the worker thread both record.
"""
from __future__ import annotations

import threading
from collections import Counter, deque

import numpy as np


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
        self._rejected_times: deque[float] = deque()

    def _trim(self, now: float) -> None:
        for q, key in ((self._received, None), (self._processed, 0), (self._rejected_times, None)):
            while q and (q[0] if key is None else q[0][key]) < now - self.window:
                q.popleft()

    def frame_received(self, now: float, replaced: bool) -> None:
        """A frame arrived; ``replaced``: it pushed out one that was never processed."""
        with self._lock:
            self.received += 1
            self.dropped += int(replaced)
            self._received.append(now)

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
            return out
