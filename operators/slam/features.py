"""ORB features spread over the image the way ORB-SLAM spreads them.

OpenCV's ORB keeps the strongest corners per pyramid level, which piles them onto the most
textured patch. Tracking needs them everywhere: corners are detected with a low FAST threshold,
then each level keeps at most a fair share per grid cell (strongest first), so weakly textured
cells still contribute their best corners and busy cells cannot take the whole budget.

The threshold (5 grey levels) is lower than ORB-SLAM's fallback (7) on purpose: a close, faint
surface that fills the view (T's cabinet passing 0.3-0.6 m from the camera, its texture 7.5 grey
levels of standard deviation) has no corners at 7 and tens at 5, and those close points are
what holds the step's scale while the rest of the view is far. Strong corners still win their
cells: the grid ranks by Harris response, not by the threshold.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class OrbConfig:
    n_features: int = 1000
    scale_factor: float = 1.2
    n_levels: int = 8
    fast_threshold: int = 5  # grey levels (module docstring)
    cell_px: int = 40  # grid cell size at level 0; scaled with the level
    detect_factor: float = 2.5  # corners detected (strongest first) per feature kept, before the grid


@dataclass
class Features:
    """Keypoints of one image: positions (level-0 pixels), pyramid level, angle and descriptor."""

    xy: np.ndarray  # (N, 2) float32
    octave: np.ndarray  # (N,) int8
    angle: np.ndarray  # (N,) float32 degrees
    desc: np.ndarray  # (N, 32) uint8
    # (N, 3) Ixx, Ixy, Iyy of the image gradient around each keypoint, normalised to trace 1: how
    # much a keypoint is a corner rather than an edge, and along which direction (see `along`)
    structure: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.xy)

    @classmethod
    def empty(cls) -> Features:
        return cls(
            np.zeros((0, 2), np.float32), np.zeros(0, np.int8), np.zeros(0, np.float32), np.zeros((0, 32), np.uint8)
        )

    def subset(self, idx: np.ndarray) -> Features:
        st = None if self.structure is None else self.structure[idx]
        return Features(self.xy[idx], self.octave[idx], self.angle[idx], self.desc[idx], st)

    def along(self, idx: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """Share of the gradient energy around keypoints ``idx`` along unit ``direction`` (M, 2).

        About 0.5 at a corner; near 0 on an edge parallel to the direction, where a match can
        slide along the edge: an epipolar line parallel to it leaves the depth unobserved.
        Ones where the structure is unknown (nothing is rejected for it).
        """
        if self.structure is None:
            return np.ones(len(idx))
        a, b, c = self.structure[idx].T
        dx, dy = direction[:, 0], direction[:, 1]
        return a * dx * dx + 2 * b * dx * dy + c * dy * dy


class OrbExtractor:
    """Grid-distributed ORB. ``mask`` (uint8, 255 = usable) keeps features off moving people."""

    def __init__(self, config: OrbConfig | None = None, structure: bool = False):
        """``structure``: also measure each keypoint's structure tensor (``Features.along``), for
        the triangulation's edge test; off, it costs nothing on the tracking path."""
        self.config = c = config or OrbConfig()
        self.structure = structure
        self.orb = cv2.ORB_create(
            nfeatures=int(c.n_features * c.detect_factor),
            scaleFactor=c.scale_factor,
            nlevels=c.n_levels,
            edgeThreshold=19,
            patchSize=31,
            fastThreshold=c.fast_threshold,
        )
        self.scales = c.scale_factor ** np.arange(c.n_levels)
        # Per-level budget proportional to the level's area, as in ORB-SLAM.
        f = 1.0 / c.scale_factor
        share = f ** np.arange(c.n_levels)
        self.level_budget = np.maximum(1, np.round(c.n_features * share / share.sum())).astype(int)

    def extract(self, gray: np.ndarray, mask: np.ndarray | None = None) -> Features:
        keypoints = self.orb.detect(gray, mask)
        if not keypoints:
            return Features.empty()
        keep = self._distribute(keypoints)
        keypoints, desc = self.orb.compute(gray, [keypoints[i] for i in keep])
        if desc is None or not keypoints:
            return Features.empty()
        xy = cv2.KeyPoint_convert(keypoints).astype(np.float32)
        octave = np.array([k.octave for k in keypoints], np.int8)
        angle = np.array([k.angle for k in keypoints], np.float32)
        structure = structure_tensors(gray, xy, self.scales[octave]) if self.structure else None
        return Features(xy, octave, angle, desc, structure)

    def _distribute(self, keypoints: list) -> np.ndarray:
        """Indices of the keypoints kept: per level, the strongest few of each grid cell (all levels
        in one sort: level, then cell, then response)."""
        xy = cv2.KeyPoint_convert(keypoints)
        level = np.array([k.octave for k in keypoints], np.int64)
        response = -np.array([k.response for k in keypoints])  # strongest first
        n_levels = len(self.level_budget)
        ok = level < n_levels
        cell = self.config.cell_px * self.scales[np.minimum(level, n_levels - 1)]
        cell_id = (xy[:, 1] // cell).astype(np.int64) * 10_000 + (xy[:, 0] // cell).astype(np.int64)
        order = np.lexsort((response, cell_id, level))
        order = order[ok[order]]
        lv, cells = level[order], cell_id[order]
        new_group = np.r_[True, (np.diff(lv) != 0) | (np.diff(cells) != 0)]
        first = np.flatnonzero(new_group)
        rank = np.arange(len(order)) - np.repeat(first, np.diff(np.r_[first, len(order)]))
        # each level's fair share per cell; tier 0 is each cell's best `cap`, tier 1 the next...:
        # the budget is filled tier by tier
        n_cells = np.bincount(lv[first], minlength=n_levels)
        cap = np.maximum(1, np.ceil(self.level_budget / np.maximum(n_cells, 1)).astype(np.int64))
        tier = rank // cap[lv]
        ranked = order[np.lexsort((cells, response[order], tier, lv))]
        lv = level[ranked]
        start = np.searchsorted(lv, np.arange(n_levels))
        in_level = np.arange(len(ranked)) - start[lv]
        return ranked[in_level < self.level_budget[lv]]


def structure_tensors(gray: np.ndarray, xy: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Structure tensor (Ixx, Ixy, Iyy; trace 1) around each point over a 7x7 grid spaced by ``scale``."""
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3)
    offsets = np.arange(-3, 4, dtype=np.float32)
    h, w = gray.shape
    u = np.clip(np.rint(xy[:, 0, None, None] + scale[:, None, None] * offsets[None, None, :]), 0, w - 1).astype(int)
    v = np.clip(np.rint(xy[:, 1, None, None] + scale[:, None, None] * offsets[None, :, None]), 0, h - 1).astype(int)
    x, y = gx[v, u].reshape(len(xy), -1), gy[v, u].reshape(len(xy), -1)
    t = np.stack([(x * x).sum(1), (x * y).sum(1), (y * y).sum(1)], axis=1)
    return (t / np.maximum(t[:, 0] + t[:, 2], 1e-6)[:, None]).astype(np.float32)
