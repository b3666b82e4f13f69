"""Smooth 2-D paths on the floor: polylines with rounded corners, sampled by arc length.

The robot's loop and every human's walk are such paths, so both turn along circular arcs rather
than on the spot (a camera that turns on the spot is a hard case for SLAM; people do not).
"""

from __future__ import annotations

import bisect

import numpy as np


class Polyline:
    """A dense 2-D polyline sampled by arc length ``s`` (metres from its first point)."""

    def __init__(self, points: np.ndarray, closed: bool = False):
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        if closed:
            pts = np.vstack([pts, pts[:1]])
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        keep = np.concatenate([[True], seg > 1e-9])
        self.points = pts[keep]
        self.closed = closed
        self.cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(self.points, axis=0), axis=1))])
        self.length = float(self.cum[-1])
        d = np.diff(self.points, axis=0)
        self._heading = np.arctan2(d[:, 1], d[:, 0]).tolist() if len(d) else [0.0]
        self._cum = self.cum.tolist()
        self._pts = self.points.tolist()

    def point(self, s: float) -> tuple[float, float, float]:
        """``at`` for one arc length, without numpy overhead: (x, y, heading)."""
        s = s % self.length if self.closed else min(max(s, 0.0), self.length)
        if len(self._pts) < 2:
            return self._pts[0][0], self._pts[0][1], 0.0
        i = min(max(bisect.bisect_right(self._cum, s) - 1, 0), len(self._pts) - 2)
        c0, c1 = self._cum[i], self._cum[i + 1]
        w = (s - c0) / (c1 - c0) if c1 > c0 else 0.0
        (ax, ay), (bx, by) = self._pts[i], self._pts[i + 1]
        return ax + w * (bx - ax), ay + w * (by - ay), self._heading[i]

    def at(self, s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Positions (N, 2) and headings (N,) in radians at arc lengths ``s`` (wrapped if closed)."""
        s = np.atleast_1d(np.asarray(s, dtype=np.float64))
        s = np.mod(s, self.length) if self.closed else np.clip(s, 0.0, self.length)
        if len(self.points) < 2:
            return np.repeat(self.points[:1], len(s), axis=0), np.zeros(len(s))
        i = np.clip(np.searchsorted(self.cum, s, side="right") - 1, 0, len(self.points) - 2)
        a, b = self.points[i], self.points[i + 1]
        w = ((s - self.cum[i]) / np.maximum(self.cum[i + 1] - self.cum[i], 1e-12))[:, None]
        d = b - a
        return a + w * d, np.arctan2(d[:, 1], d[:, 0])


def fillet(points: np.ndarray, radius: float, closed: bool, step: float = 0.02) -> np.ndarray:
    """The polyline through ``points`` with each corner replaced by a circular arc of ``radius``.

    The radius shrinks where two corners would overlap (at most half of each adjacent edge), so
    the result always stays tangent-continuous and inside the corner's angle.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    n = len(pts)
    if n < 3 and not closed or n < 2:
        return _densify(pts, step)
    idx = range(n) if closed else range(1, n - 1)
    out: list[np.ndarray] = [] if closed else [pts[:1]]
    for i in idx:
        p_prev, p, p_next = pts[(i - 1) % n], pts[i], pts[(i + 1) % n]
        u = p_prev - p
        v = p_next - p
        lu, lv = np.linalg.norm(u), np.linalg.norm(v)
        if lu < 1e-9 or lv < 1e-9:
            continue
        u, v = u / lu, v / lv
        cos_t = float(np.clip(u @ v, -1.0, 1.0))
        theta = np.arccos(cos_t)  # interior angle
        if theta > np.pi - 1e-6:  # straight: no corner
            out.append(p[None])
            continue
        if theta < 1e-6:  # reversal: keep the vertex, no arc fits
            out.append(p[None])
            continue
        tan_half = np.tan(theta / 2)
        r = min(radius, 0.5 * lu * tan_half, 0.5 * lv * tan_half)
        d = r / tan_half  # distance from the vertex to the tangent points
        a, b = p + u * d, p + v * d
        bis = u + v
        bis /= np.linalg.norm(bis)
        centre = p + bis * (r / np.sin(theta / 2))
        a0 = np.arctan2(*(a - centre)[::-1])
        a1 = np.arctan2(*(b - centre)[::-1])
        sweep = np.mod(a1 - a0 + np.pi, 2 * np.pi) - np.pi
        k = max(2, int(np.ceil(abs(sweep) * r / step)) + 1)
        ang = a0 + np.linspace(0.0, sweep, k)
        out.append(centre + r * np.stack([np.cos(ang), np.sin(ang)], axis=1))
    if not closed:
        out.append(pts[-1:])
    poly = np.vstack(out)
    return _densify(np.vstack([poly, poly[:1]]) if closed else poly, step)[: -1 if closed else None]


def _densify(pts: np.ndarray, step: float) -> np.ndarray:
    """Insert points so that no segment is longer than ``step``."""
    if len(pts) < 2:
        return pts
    out = [pts[:1]]
    for a, b in zip(pts[:-1], pts[1:]):
        k = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        out.append(a + (b - a) * (np.arange(1, k + 1) / k)[:, None])
    return np.vstack(out)


def smooth_noise(t: np.ndarray, rng: np.random.Generator, amplitude: float, period_s: float = 3.0) -> np.ndarray:
    """A smooth random signal of roughly ``amplitude`` (sum of incommensurate sines), for wobble."""
    t = np.asarray(t, dtype=np.float64)
    out = np.zeros_like(t)
    for k in range(3):
        f = (1.0 + k * 0.77 + rng.uniform(-0.2, 0.2)) / period_s
        out += np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi)) / (k + 1)
    return amplitude * out / 1.83
