"""Small meters behind the hosts' periodic stats: rates, latency percentiles, CPU and memory."""

from __future__ import annotations

import collections
import time

import numpy as np
import psutil

_PROCESS = psutil.Process()


class RateMeter:
    """Total count, and the rate since the reading about ``window_s`` seconds before the latest.

    A tick only counts (it is on every message's path); the time is read when the rate is, about
    once a second by the stats thread.
    """

    def __init__(self, window_s: float = 2.0):
        self.count = 0
        self.window_s = window_s
        self._marks: collections.deque[tuple[float, int]] = collections.deque([(time.monotonic(), 0)])

    def tick(self, n: int = 1) -> None:
        self.count += n

    def rate(self) -> float:
        now, count = time.monotonic(), self.count
        while len(self._marks) > 1 and self._marks[1][0] <= now - self.window_s:
            self._marks.popleft()
        t0, c0 = self._marks[0]
        self._marks.append((now, count))
        return (count - c0) / (now - t0) if now > t0 else 0.0


class LatencyWindow:
    """Percentiles over the most recent ``size`` latency samples (ms)."""

    def __init__(self, size: int = 512):
        self._samples: collections.deque[float] = collections.deque(maxlen=size)

    def add(self, ms: float) -> None:
        self._samples.append(ms)

    def percentiles(self, qs: tuple[float, ...]) -> list[float | None]:
        if not self._samples:
            return [None] * len(qs)
        values = np.percentile(np.fromiter(self._samples, float), qs)
        return [round(float(v), 3) for v in values]


def process_usage() -> tuple[float, float]:
    """CPU percent of this process since the previous call, and resident memory in MB."""
    return _PROCESS.cpu_percent(None), _PROCESS.memory_info().rss / 2**20
