"""Local mapping: insert a keyframe, triangulate new points, fuse duplicates, cull, local BA.

The steps of ORB-SLAM's LocalMapping thread, as functions over :class:`~operators.slam.map.Map`.
Only the back end changes the map, so these functions read it freely and take ``Map.lock`` only
around their writes: the tracker, which reads under the lock, never sees a half-made change and
never waits for a matching or a solve.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from itertools import chain

import cv2
import numpy as np

from operators.geometry import inv
from operators.slam.bundle import CHI2_2DOF, Observations, RelativePrior, reprojection_chi2
from operators.slam.config import SlamConfig
from operators.slam.initializer import triangulate
from operators.slam.map import KeyFrame, Map
from operators.slam.matching import TH_LOW, match_epipolar, rotation_consistent


@dataclass
class Changes:
    """Point ids touched since the last map-points message (the incremental update)."""

    moved: set[int] = field(default_factory=set)
    removed: set[int] = field(default_factory=set)
    removed_keyframes: dict[int, int] = field(default_factory=dict)  # culled keyframe -> the one kept for it

    def take(self) -> tuple[set[int], set[int], dict[int, int]]:
        out = (self.moved, self.removed, self.removed_keyframes)
        self.moved, self.removed, self.removed_keyframes = set(), set(), {}
        return out


def insert_keyframe(m: Map, kf: KeyFrame, changes: Changes) -> None:
    """Register the keyframe as an observer of the points the tracker matched."""
    seen: set[int] = set()
    with m.lock:
        for i in np.flatnonzero(kf.point_ids >= 0).tolist():
            live = m.resolve(int(kf.point_ids[i]))
            if live < 0 or live in seen:
                kf.point_ids[i] = -1
                continue
            seen.add(live)
            m.add_observation(live, kf, i)
        m.update_points(seen)
        changes.moved |= seen
        m.update_connections(kf)


def cull_recent_points(m: Map, recent: list[int], kf: KeyFrame, changes: Changes) -> list[int]:
    """Drop young points that tracking rarely finds or that few keyframes confirm; keep the rest."""
    keep = []
    with m.lock:
        for pid in recent:
            if m.bad[pid]:
                continue
            age = kf.id - m.first_kf[pid]
            if m.found[pid] < 0.25 * m.visible[pid] or (age >= 2 and len(m.obs[pid]) <= 2):
                m.set_bad(pid)
                changes.removed.add(pid)
            elif age < 3:
                keep.append(pid)
    return keep


def fundamental(K: np.ndarray, T1: np.ndarray, T2: np.ndarray) -> np.ndarray:
    """F with ``x2^T F x1 = 0`` for pixels of world-to-camera poses T1, T2."""
    T21 = T2 @ inv(T1)
    R, t = T21[:3, :3], T21[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    Kinv = np.linalg.inv(K)
    return Kinv.T @ tx @ R @ Kinv


def median_depth(m: Map, kf: KeyFrame) -> float:
    pids = kf.point_ids[kf.point_ids >= 0]
    pids = pids[~m.bad[pids]]
    if len(pids) == 0:
        return 1.0
    z = m.pos[pids] @ kf.T_cw[2, :3] + kf.T_cw[2, 3]
    return float(np.median(z))


def triangulate_new_points(m: Map, kf: KeyFrame, K: np.ndarray, config: SlamConfig, changes: Changes) -> list[int]:
    """Create points from unmatched keypoints of ``kf`` and its best covisible keyframes.

    Candidate pairs must lie within the epipolar band and at compatible pyramid levels; the
    triangulated point must be in front of both cameras, reproject within the chi-square bound,
    show parallax and a distance ratio that agrees with the levels (ORB-SLAM's checks).
    """
    neighbours = kf.best_covisible(config.triangulation_neighbours)
    if not neighbours:
        neighbours = [k for k in sorted(m.keyframes, reverse=True) if k != kf.id][:1]
    scale = m.scale_factor ** np.arange(m.n_levels)
    created: list[int] = []
    c1 = kf.center
    for nb_id in neighbours:
        nb = m.keyframes[nb_id]
        c2 = nb.center
        if np.linalg.norm(c2 - c1) / max(median_depth(m, nb), 1e-9) < 0.01:
            continue
        u1 = np.flatnonzero(kf.point_ids < 0)
        u2 = np.flatnonzero(nb.point_ids < 0)
        if len(u1) == 0 or len(u2) == 0:
            continue
        x1 = np.c_[kf.feats.xy[u1], np.ones(len(u1))]
        x2 = np.c_[nb.feats.xy[u2], np.ones(len(u2))]
        F = fundamental(K, kf.T_cw, nb.T_cw)
        lines = x1 @ F.T  # epipolar lines in nb, one per keypoint of kf
        # keypoints near the epipole (where the band covers everything) are ambiguous
        allowed = np.ones(len(u2), bool)
        epipole = K @ (nb.T_cw[:3, :3] @ c1 + nb.T_cw[:3, 3])
        if abs(epipole[2]) > 1e-9:
            ep = epipole[:2] / epipole[2]
            allowed = np.linalg.norm(nb.feats.xy[u2] - ep, axis=1) >= 10 * scale[nb.feats.octave[u2]]
        q, t = match_epipolar(
            kf.feats.desc[u1],
            nb.feats.desc[u2],
            lines,
            nb.feats.xy[u2],
            scale[nb.feats.octave[u2]] ** 2,
            kf.feats.octave[u1],
            nb.feats.octave[u2],
            allowed,
        )
        if len(q) == 0:
            continue
        keep = rotation_consistent(kf.feats.angle[u1[q]], nb.feats.angle[u2[t]])
        i1, i2 = u1[q[keep]], u2[t[keep]]
        # an edge parallel to the epipolar line lets the match slide along it: the depth is
        # unobserved though it reprojects perfectly (table tops seen while driving past them)
        if config.min_along_epipolar > 0:
            observable = (
                np.minimum(
                    kf.feats.along(i1, _line_direction(x2[t[keep]] @ F)),
                    nb.feats.along(i2, _line_direction(x1[q[keep]] @ F.T)),
                )
                >= config.min_along_epipolar
            )
            i1, i2 = i1[observable], i2[observable]
        if len(i1) == 0:
            continue
        X = triangulate(K, kf.T_cw, nb.T_cw, kf.feats.xy[i1], nb.feats.xy[i2])
        good = _valid_points(K, kf, nb, i1, i2, X, scale)
        i1, i2, X = i1[good], i2[good], X[good]
        if len(X) == 0:
            continue
        with m.lock:
            ids = m.add_points(X, [[(kf, int(a)), (nb, int(b))] for a, b in zip(i1, i2)])
        created.extend(int(p) for p in ids)
    changes.moved.update(created)
    return created


def _line_direction(lines: np.ndarray) -> np.ndarray:
    """Unit directions (M, 2) of image lines ``a x + b y + c = 0`` (M, 3)."""
    d = np.stack([lines[:, 1], -lines[:, 0]], axis=1)
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)


def _valid_points(
    K: np.ndarray, kf1: KeyFrame, kf2: KeyFrame, i1: np.ndarray, i2: np.ndarray, X: np.ndarray, scale: np.ndarray
) -> np.ndarray:
    ok = np.isfinite(X).all(1)
    s1, s2 = scale[kf1.feats.octave[i1]], scale[kf2.feats.octave[i2]]
    for kf, idx, s in ((kf1, i1, s1), (kf2, i2, s2)):
        pc = X @ kf.T_cw[:3, :3].T + kf.T_cw[:3, 3]
        z = pc[:, 2]
        ok &= z > 0
        zs = np.where(z > 1e-9, z, 1e-9)
        uv = pc[:, :2] / zs[:, None] * [K[0, 0], K[1, 1]] + K[:2, 2]
        ok &= ((uv - kf.feats.xy[idx]) ** 2).sum(1) < CHI2_2DOF * s**2
    r1, r2 = X - kf1.center, X - kf2.center
    d1, d2 = np.linalg.norm(r1, axis=1), np.linalg.norm(r2, axis=1)
    cos = (r1 * r2).sum(1) / (d1 * d2 + 1e-12)
    ok &= cos < 0.99995  # 0.6 degrees of parallax
    ratio_dist = d1 / np.maximum(d2, 1e-12)
    ratio_oct = s1 / s2
    factor = 1.5 * 1.2
    ok &= (ratio_dist * factor >= ratio_oct) & (ratio_dist <= ratio_oct * factor)
    return ok


def fuse(m: Map, kf: KeyFrame, pids: np.ndarray, K: np.ndarray, radius_px: float, changes: Changes) -> int:
    """Project points into ``kf``; merge with the point a matching keypoint already has, or add it.

    Returns the number of fusions (merges plus new observations).
    """
    pids = pids[~m.bad[pids]]
    pids = np.array([p for p in pids.tolist() if kf.id not in m.obs[p]], np.int64)
    if len(pids) == 0:
        return 0
    vis = visible_points(PointSet.of(m, pids), kf.T_cw, K, m.scale_factor, m.n_levels)
    pids = pids[vis.mask]
    if len(pids) == 0:
        return 0
    scale = m.scale_factor ** vis.level.astype(float)
    q, t, _ = kf.index.search(vis.uv, m.desc[pids], radius_px * scale, level=vis.level, max_dist=TH_LOW, ratio=1.0)
    # within the projection bound of the keypoint's level
    close = ((vis.uv[q] - kf.feats.xy[t]) ** 2).sum(1) <= CHI2_2DOF * (m.scale_factor ** kf.feats.octave[t]) ** 2
    fused = 0
    touched = []  # points whose observers changed: updated once, after the loop (it reads none of it)
    with m.lock:
        for a, b in zip(q[close].tolist(), t[close].tolist()):
            pid = int(pids[a])
            if m.bad[pid]:
                continue
            other = int(kf.point_ids[b])
            if other >= 0 and not m.bad[other]:
                if other == pid:
                    continue
                keep, drop = (pid, other) if len(m.obs[pid]) >= len(m.obs[other]) else (other, pid)
                m.replace(drop, keep, update=False)
                changes.removed.add(drop)
                changes.moved.add(keep)
                touched.append(keep)
            else:
                m.add_observation(pid, kf, b)
                changes.moved.add(pid)
                touched.append(pid)
            fused += 1
        m.update_points(p for p in touched if not m.bad[p])
    return fused


@dataclass
class PointSet:
    """A copy of some map points' geometry, safe to use without the map lock."""

    ids: np.ndarray
    pos: np.ndarray
    desc: np.ndarray
    normal: np.ndarray
    min_dist: np.ndarray
    max_dist: np.ndarray

    @classmethod
    def of(cls, m: Map, pids: np.ndarray) -> PointSet:
        return cls(
            pids,
            m.pos[pids].copy(),
            m.desc[pids].copy(),
            m.normal[pids].copy(),
            m.min_dist[pids].copy(),
            m.max_dist[pids].copy(),
        )

    def subset(self, idx: np.ndarray) -> PointSet:
        return PointSet(
            self.ids[idx], self.pos[idx], self.desc[idx], self.normal[idx], self.min_dist[idx], self.max_dist[idx]
        )


@dataclass
class Visibility:
    mask: np.ndarray  # which of the given points are in the frustum at a usable distance and angle
    uv: np.ndarray  # pixels of the visible ones
    level: np.ndarray  # their predicted pyramid level


def visible_points(
    points: PointSet, T_cw: np.ndarray, K: np.ndarray, scale_factor: float = 1.2, n_levels: int = 8
) -> Visibility:
    """ORB-SLAM's frustum test: in front, in the image, within the scale-invariance range, < 60 deg."""
    X = points.pos
    pc = X @ T_cw[:3, :3].T + T_cw[:3, 3]
    z = pc[:, 2]
    zs = np.where(z > 1e-9, z, 1e-9)
    uv = pc[:, :2] / zs[:, None] * [K[0, 0], K[1, 1]] + K[:2, 2]
    w, h = 2 * K[0, 2], 2 * K[1, 2]
    centre = -T_cw[:3, :3].T @ T_cw[:3, 3]
    ray = X - centre
    dist = np.linalg.norm(ray, axis=1)
    cos_view = (ray * points.normal).sum(1) / np.maximum(dist, 1e-12)
    ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    ok &= (dist >= 0.8 * points.min_dist) & (dist <= 1.2 * points.max_dist) & (cos_view > 0.5)
    ratio = points.max_dist[ok] / np.maximum(dist[ok], 1e-9)
    level = np.ceil(np.log(np.maximum(ratio, 1e-9)) / np.log(scale_factor))
    return Visibility(ok, uv[ok], np.clip(level, 0, n_levels - 1).astype(np.int16))


def fuse_neighbours(m: Map, kf: KeyFrame, K: np.ndarray, changes: Changes) -> None:
    """Fuse the keyframe's points into its neighbours and theirs into it (SearchInNeighbors)."""
    targets = kf.best_covisible(10)
    second = []
    for t in targets:
        second += [k for k in m.keyframes[t].best_covisible(5) if k != kf.id and k not in targets]
    targets = targets + sorted(set(second))
    own = kf.point_ids[kf.point_ids >= 0]
    for t in targets:
        fuse(m, m.keyframes[t], own[~m.bad[own]], K, 3.0, changes)
    theirs = m.points_of(targets)
    fuse(m, kf, theirs, K, 3.0, changes)
    with m.lock:
        m.update_connections(kf)
        for t in targets:
            m.update_connections(m.keyframes[t])


@dataclass
class BAProblem:
    """A snapshot of the map for bundle adjustment."""

    kf_ids: list[int]
    fixed: np.ndarray
    poses: np.ndarray
    pids: np.ndarray
    points: np.ndarray
    obs: Observations


def collect(m: Map, window: list[int], n_fixed: int | None, min_fixed: int = 2) -> BAProblem | None:
    """Keyframes in ``window`` move; others observing their points stay fixed (the best ``n_fixed``).

    At least ``min_fixed`` cameras are fixed (the first keyframe, then the oldest): two fix the
    scale gauge as well, one leaves it to priors (floor points, odometry)."""
    pids = m.points_of(window)
    if len(pids) == 0:
        return None
    in_window = set(window)
    observers = [m.obs[pid] for pid in pids.tolist()]
    counts = Counter(k for k in chain.from_iterable(observers) if k not in in_window)
    fixed_ids = sorted(counts, key=counts.get, reverse=True)
    if n_fixed is not None:
        fixed_ids = fixed_ids[:n_fixed]
    kf_ids = list(window) + fixed_ids
    cam_of = {k: i for i, k in enumerate(kf_ids)}
    first = min(m.keyframes)
    fixed = np.array([k in set(fixed_ids) or k == first for k in kf_ids])
    for i in np.argsort([k for k in kf_ids]):
        if fixed.sum() >= min_fixed:
            break
        fixed[i] = True
    cam, pt, kp = [], [], []
    for j, point_obs in enumerate(observers):
        for k, i in point_obs.items():
            c = cam_of.get(k)
            if c is not None:
                cam.append(c)
                pt.append(j)
                kp.append(i)
    if not cam:
        return None
    cam_a, kp_a = np.array(cam), np.array(kp)
    # each camera's keypoints, gathered per camera
    xy, level = np.zeros((len(cam), 2)), np.zeros(len(cam), np.int64)
    order = np.argsort(cam_a, kind="stable")
    bounds = np.r_[0, np.cumsum(np.bincount(cam_a, minlength=len(kf_ids)))]
    for c, k in enumerate(kf_ids):
        rows = order[bounds[c] : bounds[c + 1]]
        feats = m.keyframes[k].feats
        xy[rows] = feats.xy[kp_a[rows]]
        level[rows] = feats.octave[kp_a[rows]]
    inv_scale = 1.0 / m.scale_factor ** np.arange(m.n_levels)
    obs = Observations(cam_a, np.array(pt), xy, inv_scale[level])
    poses = np.array([m.keyframes[k].T_cw for k in kf_ids])
    return BAProblem(kf_ids, fixed, poses, pids, m.pos[pids].copy(), obs)


def odometry_edges(m: Map, kf_ids: list[int], config: SlamConfig) -> list[RelativePrior]:
    """Wheel odometry's motion between each keyframe in ``kf_ids`` and the keyframe before it in the
    map, when both are in ``kf_ids`` and have odometry; ``i``, ``j`` index ``kf_ids``. Only in a
    metric map (odometry is in metres); the sigmas grow with the distance driven and the turn."""
    if not config.odometry_edges or not m.floor_aligned:
        return []
    order = sorted(m.keyframes)
    before = dict(zip(order[1:], order[:-1]))
    row = {k: n for n, k in enumerate(kf_ids)}
    edges = []
    for k in kf_ids:
        prev = before.get(k)
        a, b = m.keyframes[k].odometry, m.keyframes[prev].odometry if prev is not None else None
        if prev not in row or a is None or b is None:
            continue
        T_ji = inv(a) @ b
        d = float(np.linalg.norm(T_ji[:3, 3]))
        turn = float(np.linalg.norm(cv2.Rodrigues(T_ji[:3, :3])[0]))
        edges.append(
            RelativePrior(
                row[prev],
                row[k],
                T_ji,
                config.odometry_sigma_rot_per_m * d + config.odometry_sigma_turn * turn + config.odometry_sigma_rot,
                config.odometry_sigma_ratio * d + config.odometry_sigma_m,
            )
        )
    return edges


def write_back(
    m: Map, problem: BAProblem, poses: np.ndarray, points: np.ndarray, K: np.ndarray, changes: Changes
) -> None:
    """Store BA results; erase the observations that stayed outliers."""
    chi2 = reprojection_chi2(K, poses, points, problem.obs)
    with m.moving():
        for k, T, fixed in zip(problem.kf_ids, poses, problem.fixed):
            if not fixed and k in m.keyframes:
                m.keyframes[k].T_cw = T
        live = ~m.bad[problem.pids]
        m.pos[problem.pids[live]] = points[live]
        changes.moved.update(int(p) for p in problem.pids[live])
        for o in np.flatnonzero(chi2 > CHI2_2DOF):
            pid = int(problem.pids[problem.obs.point[o]])
            kf = m.keyframes.get(problem.kf_ids[problem.obs.cam[o]])
            if kf is not None and not m.bad[pid] and kf.id in m.obs[pid]:
                m.erase_observation(pid, kf)
                if m.bad[pid]:
                    changes.removed.add(pid)


def cull_keyframes(m: Map, kf: KeyFrame, config: SlamConfig, changes: Changes) -> list[int]:
    """ORB-SLAM's keyframe culling: remove each keyframe covisible with ``kf`` whose map points
    are ``cull_redundant`` or more observed by ``cull_observers`` other keyframes at the same, a
    finer or the next coarser pyramid level, and that has a covisible keyframe of another pass
    (``cull_pass_s`` apart at least) within ``cull_near`` (map units) and ``cull_near_deg``: the
    map holds what it saw, from where it saw it, without it. A revisit thus replaces keyframes
    rather than adding them. Never the newest ``ba_window`` keyframes (local BA's), the first two
    (they fix the scale gauge), nor a loop's keyframes. (With the share alone, four in five
    keyframes of a single pass round a room went, and its drift doubled:
    tests/operators/slam/test_slam_system.py's loop.) Returns the ids removed."""
    if config.cull_redundant >= 1:
        return []
    ids = sorted(m.keyframes)
    protected = set(ids[:2]) | set(ids[-config.ba_window :]) | {kf.id}
    culled = []
    for k in kf.best_covisible(len(kf.covis)):
        c = m.keyframes.get(k)
        if c is None or k in protected or c.loop_edges or not _near_another(m, c, config):
            continue
        if not _redundant(m, c, config):
            continue
        seen = {int(p) for p in c.point_ids[c.point_ids >= 0]}  # one observer fewer: announced again
        with m.moving():
            kept, gone = m.remove_keyframe(c)
        changes.removed_keyframes[k] = kept
        changes.removed |= gone
        changes.moved |= seen - gone
        culled.append(k)
    return culled


def _near_another(m: Map, c: KeyFrame, config: SlamConfig) -> bool:
    """Whether a keyframe of another pass covisible with ``c`` stands within ``cull_near`` of it,
    looking the same way."""
    cos = np.cos(np.radians(config.cull_near_deg))
    for k in c.covis:
        other = m.keyframes.get(k)
        if (
            other is not None
            and abs(other.stamp_ns - c.stamp_ns) >= config.cull_pass_s * 1e9
            and np.linalg.norm(other.center - c.center) <= config.cull_near
            and other.T_cw[2, :3] @ c.T_cw[2, :3] >= cos
        ):
            return True
    return False


def _redundant(m: Map, c: KeyFrame, config: SlamConfig) -> bool:
    idx = np.flatnonzero(c.point_ids >= 0)
    idx = idx[~m.bad[c.point_ids[idx]]]
    if len(idx) < config.min_tracked:
        return False
    needed = config.cull_redundant * len(idx)
    redundant = 0
    for n, i in enumerate(idx):
        level = int(c.feats.octave[i]) + 1
        observers = m.obs[int(c.point_ids[i])]
        if len(observers) > config.cull_observers:
            finer = sum(
                1 for other, j in observers.items() if other != c.id and m.keyframes[other].feats.octave[j] <= level
            )
            redundant += finer >= config.cull_observers
        if redundant + len(idx) - n - 1 < needed:
            return False  # cannot reach the share any more
    return redundant >= needed
