"""Descriptor matching: by projection (tracking, fusion), brute force with a ratio test
(relocalisation, loop verification) and along epipolar lines (triangulation).

Thresholds follow ORB-SLAM: Hamming distance 50 is a sure match, 100 the most we accept.
"""

from __future__ import annotations

import cv2
import numpy as np
from numba import njit
from scipy.spatial import cKDTree

TH_LOW = 50
TH_HIGH = 100


def hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise Hamming distance between two equally shaped (..., 32) uint8 descriptor arrays."""
    return np.bitwise_count(np.bitwise_xor(a, b)).sum(-1, dtype=np.int32)


def unique_best(train: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Mask keeping, for each train index, only its lowest-distance pair (queries are already unique)."""
    keep = np.zeros(len(train), bool)
    if len(train):
        order = np.lexsort((dist, train))
        keep[order[np.r_[True, np.diff(train[order]) != 0]]] = True
    return keep


class KeypointIndex:
    """A spatial index over one image's keypoints, built once and queried by every search."""

    def __init__(self, xy: np.ndarray, octave: np.ndarray, desc: np.ndarray):
        self.xy, self.octave, self.desc = xy, octave, desc
        self.tree = cKDTree(xy) if len(xy) else None

    def search(
        self,
        uv: np.ndarray,
        desc: np.ndarray,
        radius: np.ndarray,
        level: np.ndarray | None = None,
        max_dist: int = TH_HIGH,
        ratio: float = 0.8,
        k: int = 10,
        allowed: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Match projected points (uv, desc) to keypoints within ``radius`` pixels.

        ``level`` is the pyramid level each point is predicted at (keypoints more than one level
        away are skipped); ``allowed`` masks keypoints that may take a match. Returns point
        indices, keypoint indices and distances of one-to-one matches passing the ratio test.
        """
        empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int32))
        if self.tree is None or len(uv) == 0:
            return empty
        k = min(k, len(self.xy))
        d_px, nn = self.tree.query(uv, k=k, distance_upper_bound=float(np.max(radius)))
        c = np.ascontiguousarray  # one compiled layout for every caller
        best, kp = _best_matches(
            nn.reshape(len(uv), k),
            d_px.reshape(len(uv), k),
            c(radius, np.float64),
            c(np.zeros(len(uv)) if level is None else level, np.int16),
            level is not None,
            c(np.ones(len(self.xy)) if allowed is None else allowed, bool),
            c(self.octave, np.int8),
            c(self.desc, np.uint8),
            c(desc, np.uint8),
            max_dist,
            ratio,
        )
        q = np.flatnonzero(kp >= 0)
        t, dq = kp[q], best[q]
        keep = unique_best(t, dq)
        return q[keep], t[keep], dq[keep]


@njit(cache=True, nogil=True)
def _best_matches(nn, d_px, radius, level, use_level, allowed, octave, kp_desc, desc, max_dist, ratio):
    """Per projected point, its best keypoint among the ``k`` nearest within its radius (and one
    pyramid level of its prediction, and allowed) if it passes the distance bound and the ratio
    test against the runner-up at the best's own level (ORB-SLAM: the same corner detected at two
    levels is not an ambiguity); -1 where none does. Returns (distance, keypoint) per point."""
    n, k = nn.shape
    n_kp = len(octave)
    none = 1 << 20
    best_out = np.full(n, none, np.int32)
    kp_out = np.full(n, -1, np.int64)
    dist = np.empty(k, np.int64)
    for i in range(n):
        for j in range(k):
            c = nn[i, j]
            ok = c < n_kp and d_px[i, j] <= radius[i]
            if ok and use_level:
                ok = abs(np.int16(octave[c]) - level[i]) <= 1
            if ok:
                ok = allowed[c]
            dist[j] = _hamming(kp_desc[c], desc[i]) if ok else none
        arg = 0
        for j in range(1, k):
            if dist[j] < dist[arg]:
                arg = j
        oct_best = octave[nn[i, arg] if nn[i, arg] < n_kp else 0]
        second = none
        for j in range(k):
            c = nn[i, j] if nn[i, j] < n_kp else 0
            if j != arg and octave[c] == oct_best and dist[j] < second:
                second = dist[j]
        if dist[arg] <= max_dist and dist[arg] < ratio * second:
            best_out[i] = dist[arg]
            kp_out[i] = nn[i, arg]
    return best_out, kp_out


_BITS = np.array([bin(v).count("1") for v in range(256)], np.int64)  # set bits of each byte value


@njit(cache=True, nogil=True)
def _hamming(a, b):
    """Bits that differ between two descriptors (uint8 rows)."""
    d = 0
    for i in range(len(a)):
        d += _BITS[a[i] ^ b[i]]
    return d


def median_descriptors(desc: np.ndarray, start: np.ndarray, end: np.ndarray) -> np.ndarray:
    """For each group ``desc[start[g]:end[g]]`` (a point's observations), the row of the descriptor
    with the least median Hamming distance to the group's others (ORB-SLAM's representative
    descriptor); the first row of a group of one or two."""
    c = np.ascontiguousarray
    return _median_descriptors(c(desc, np.uint8), c(start, np.int64), c(end, np.int64))


@njit(cache=True, nogil=True)
def _median_descriptors(desc, start, end):
    out = start.copy()
    for g in range(len(start)):
        a, n = start[g], end[g] - start[g]
        if n <= 2:
            continue
        d = np.empty(n, np.int64)
        best, arg = 1 << 30, 0
        for r in range(n):
            for j in range(n):
                d[j] = _hamming(desc[a + r], desc[a + j])
            d.sort()
            score = d[(n - 1) // 2] + d[n // 2]
            if score < best:
                best, arg = score, r
        out[g] = a + arg
    return out


def match_epipolar(
    desc1: np.ndarray,
    desc2: np.ndarray,
    lines: np.ndarray,
    xy2: np.ndarray,
    sigma2: np.ndarray,
    octave1: np.ndarray,
    octave2: np.ndarray,
    allowed2: np.ndarray,
    ratio: float = 0.7,
    max_dist: int = 75,
) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one matches of image 1's keypoints to image 2's along their epipolar lines.

    Keypoint i may match keypoint j of image 2 if j lies within the band of ``lines[i]`` (its
    squared distance to the line under 3.84 ``sigma2[j]``, chi-square 1 dof at 95 %), one pyramid
    level of i's at most, and is ``allowed2``; the best candidate must pass ``max_dist`` and the
    ratio test against the second. The same as ``match_ratio`` with the band as its mask (the
    numpy form, a dense N1 x N2 band and every distance, took most of triangulation's time), but
    only pairs in the band are compared."""
    c = np.ascontiguousarray
    best, nn = _epipolar_best(
        c(desc1, np.uint8),
        c(desc2, np.uint8),
        c(lines, np.float64),
        c(xy2, np.float64),
        c(sigma2, np.float64),
        c(octave1, np.int8),
        c(octave2, np.int8),
        c(allowed2, bool),
        ratio,
        max_dist,
    )
    q = np.flatnonzero(nn >= 0)
    t = nn[q]
    keep = unique_best(t, best[q])
    return q[keep], t[keep]


@njit(cache=True, nogil=True)
def _epipolar_best(desc1, desc2, lines, xy2, sigma2, octave1, octave2, allowed2, ratio, max_dist):
    """Per keypoint of image 1, (distance, keypoint of image 2) of its match, -1 where none."""
    n1, n2 = len(desc1), len(desc2)
    none = 1 << 30
    best_out = np.full(n1, none, np.int64)
    nn_out = np.full(n1, -1, np.int64)
    for i in range(n1):
        a, b, c = lines[i, 0], lines[i, 1], lines[i, 2]
        norm2 = a * a + b * b + 1e-12
        best, second, arg = none, none, -1
        for j in range(n2):
            if not allowed2[j] or abs(np.int16(octave1[i]) - np.int16(octave2[j])) > 1:
                continue
            num = a * xy2[j, 0] + b * xy2[j, 1] + c
            if num * num / norm2 >= 3.84 * sigma2[j]:
                continue
            d = _hamming(desc1[i], desc2[j])
            if d < best:
                second, best, arg = best, d, j
            elif d < second:
                second = d
        if arg >= 0 and best <= max_dist and best < ratio * second:
            best_out[i] = best
            nn_out[i] = arg
    return best_out, nn_out


def match_ratio(
    desc1: np.ndarray, desc2: np.ndarray, ratio: float = 0.75, max_dist: int = TH_HIGH, mask: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one nearest-neighbour matches desc1 -> desc2 passing Lowe's ratio test.

    ``mask`` (len1 x len2, uint8) restricts which pairs may match (e.g. the epipolar band).
    """
    if len(desc1) == 0 or len(desc2) < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    kwargs = {} if mask is None else {"mask": mask.astype(np.uint8)}
    dist, nn = cv2.batchDistance(desc1, desc2, cv2.CV_32S, normType=cv2.NORM_HAMMING, K=2, **kwargs)
    best, second = dist[:, 0].astype(np.int64), dist[:, 1].astype(np.int64)
    good = (nn[:, 0] >= 0) & (best <= max_dist) & (best < ratio * second)
    q = np.flatnonzero(good)
    t = nn[q, 0].astype(np.int64)
    keep = unique_best(t, best[q])
    return q[keep], t[keep]


def rotation_consistent(angle1: np.ndarray, angle2: np.ndarray, bins: int = 30) -> np.ndarray:
    """Mask of matches whose keypoint rotation agrees with the three dominant rotations (ORB-SLAM)."""
    if len(angle1) == 0:
        return np.zeros(0, bool)
    rot = np.mod(angle1 - angle2, 360.0)
    b = np.minimum((rot * bins / 360.0).astype(int), bins - 1)
    counts = np.bincount(b, minlength=bins)
    top = np.argsort(-counts)[:3]
    top = top[counts[top] >= 0.1 * counts[top[0]]]
    return np.isin(b, top)
