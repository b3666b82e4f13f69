"""Small meters behind the hosts' periodic stats: rates, latency percentiles, CPU and memory."""

from __future__ import annotations

import collections
import time

import numpy as np
import psutil

_PROCESS = psutil.Process()


class RateMeter:
    """Total count and the rate over the last ``window_s`` seconds."""

    def __init__(self, window_s: float = 2.0):
        self.count = 0
        self.window_s = window_s
        self._times: collections.deque[float] = collections.deque()

    def tick(self) -> None:
        now = time.monotonic()
        self.count += 1
        self._times.append(now)
        while self._times and self._times[0] < now - self.window_s:
            self._times.popleft()

    def rate(self) -> float:
        now = time.monotonic()
        while self._times and self._times[0] < now - self.window_s:
            self._times.popleft()
        return len(self._times) / self.window_s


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
