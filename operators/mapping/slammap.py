"""What the mappers know of SLAM's map: keyframe poses and map-point positions, kept current.

Every mapper and the fusion keep one :class:`SlamMap` fed with SLAM's ``keyframes``,
``map_points`` and ``pose_graph`` outputs. Observations are stored against keyframe ids and
map-point ids, never against world coordinates, so that after a pose-graph update the same
observations rasterise to the corrected map.

A robot that drives the same rooms for hours makes new keyframes where it has been before, and
SLAM's ids keep rising while the area does not. A new keyframe within ``merge_m`` and
``merge_deg`` of a stored one at least :data:`RECENT` ids older is merged into it, as SLAM
systems cull redundant keyframes: it is kept only as its pose relative to that anchor (for the
last :data:`MERGED_KEPT` merges: what still refers to it is re-anchored with
:meth:`SlamMap.anchor`), its observed points join the anchor's (the newest
:data:`OBSERVED_KEPT`), and it moves with the anchor on a pose-graph update. The stored
keyframes then cover the surveyed area once; a single pass, whose keyframes follow each other,
is stored as it came.

SLAM culls redundant keyframes of its own: a ``map_points`` message lists each one it removed
with the keyframe kept for it (``MapPoints.removed_keyframes``, ``kept_keyframes``). A stored
keyframe SLAM removed is merged into the stored keyframe that one is or was merged into, as above
(at the two poses this map holds), with the keyframes merged into it: later pose-graph updates no
longer list it, and what refers to it moves with its anchor.
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np

from operators.messages import Keyframe, MapPoints, PoseGraphUpdate

RECENT = 10  # keyframes fewer ids apart are one pass, never a revisit: not merged
MERGED_KEPT = 256  # merged keyframes remembered, for observations that refer to them late
OBSERVED_KEPT = 2000  # map points a stored keyframe observes at most (twice a MonoSlam keyframe's features)


class SlamMap:
    """Keyframe poses (``T_world_cam``) and map-point positions, indexed by their SLAM ids.

    ``merge_m`` 0 stores every keyframe.
    """

    def __init__(self, merge_m: float = 0.0, merge_deg: float = 15.0) -> None:
        self.merge_m, self.cos_merge = float(merge_m), float(np.cos(np.radians(merge_deg)))
        self.keyframes: dict[int, np.ndarray] = {}  # the stored keyframes, in arrival order
        self.observed: dict[int, np.ndarray] = {}  # keyframe id -> ids of the map points it observes
        self.merged: OrderedDict[int, tuple[int, np.ndarray]] = OrderedDict()  # id -> (anchor, T_anchor_kf)
        self.merges = 0  # keyframes merged into an anchor
        self.path: dict[tuple[int, int], None] = {}  # stored keyframes (or their merged ones) that followed each other
        self._last: int | None = None  # the stored keyframe the last one is, or was merged into
        self._ids = np.zeros(0, np.int64)  # sorted
        self._pos = np.zeros((0, 3), np.float64)
        self._obs = np.zeros(0, np.int32)
        self.map_version = 0
        self.corrections = 0  # pose-graph updates applied

    # ---- updates ----
    def add_keyframe(self, kf: Keyframe) -> None:
        k, T = int(kf.keyframe_id), _pose(kf.T_world_cam)
        ids = np.asarray(kf.point_ids, np.int64).reshape(-1)
        seen = np.unique(ids[ids >= 0])
        anchor = self._anchor_for(k, T)
        if anchor is None:
            anchor = k
            self.keyframes[k] = T
            self.observed[k] = seen
        else:
            self._remember_merge(k, anchor, np.linalg.solve(self.keyframes[anchor], T))
            old = self.observed[anchor]
            joined = np.union1d(old[self.lookup(old)[1]], seen)  # points since removed go
            self.observed[anchor] = joined[-OBSERVED_KEPT:]  # the newest: SLAM's ids only rise
            self.merges += 1
        if self._last is not None and self._last != anchor:
            self.path[(self._last, anchor)] = None
        self._last = anchor
        self.map_version = max(self.map_version, int(kf.map_version))

    def _anchor_for(self, k: int, T: np.ndarray) -> int | None:
        """The stored keyframe of an earlier pass (:data:`RECENT` ids older at least) nearest ``T``,
        if within merge distance and angle."""
        if self.merge_m <= 0 or k in self.keyframes:
            return None
        ids = [i for i in self.keyframes if i <= k - RECENT]
        if not ids:
            return None
        poses = np.array([self.keyframes[i] for i in ids])
        near = np.linalg.norm(poses[:, :3, 3] - T[:3, 3], axis=1)
        near[poses[:, :3, 2] @ T[:3, 2] < self.cos_merge] = np.inf  # optical axes too far apart
        best = int(np.argmin(near))
        return ids[best] if near[best] <= self.merge_m else None

    def update_points(self, mp: MapPoints) -> None:
        """Add or move points, drop removed ones."""
        ids = np.asarray(mp.ids, np.int64).reshape(-1)
        pos = np.asarray(mp.positions, np.float64).reshape(-1, 3)
        obs = np.asarray(mp.observations, np.int32).reshape(-1)
        if len(pos) != len(ids) or len(obs) != len(ids):
            raise ValueError(f"map points: {len(ids)} ids, {len(pos)} positions, {len(obs)} observation counts")
        removed = np.asarray(mp.removed_keyframes, np.int64).reshape(-1)
        kept = np.asarray(mp.kept_keyframes, np.int64).reshape(-1)
        if len(kept) != len(removed):
            raise ValueError(f"map points: {len(removed)} removed keyframes but {len(kept)} kept ones")
        self._set(ids, pos, obs)
        self._remove(np.asarray(mp.removed_ids, np.int64).reshape(-1))
        for k, a in zip(removed.tolist(), kept.tolist()):
            self._removed_keyframe(k, a)
        self.map_version = max(self.map_version, int(mp.map_version))

    def _removed_keyframe(self, k: int, kept: int) -> None:
        """SLAM removed keyframe ``k`` and keeps ``kept`` for it: a stored ``k`` is merged into the
        stored keyframe ``kept`` is (or was merged into), with what was merged into ``k``."""
        anchor = self.stored_id(kept)
        if k not in self.keyframes or anchor is None or anchor == k:
            return  # merged already (it moves with its anchor), or unknown here
        rel = np.linalg.solve(self.keyframes[anchor], self.keyframes[k])
        for m, (a, T) in list(self.merged.items()):
            if a == k:
                self.merged[m] = (anchor, rel @ T)
        self._remember_merge(k, anchor, rel)
        joined = np.union1d(self.observed.pop(k), self.observed[anchor])
        self.observed[anchor] = joined[self.lookup(joined)[1]][-OBSERVED_KEPT:]
        del self.keyframes[k]
        self.path = {
            (anchor if a == k else a, anchor if b == k else b): None for a, b in self.path if {a, b} != {k, anchor}
        }
        if self._last == k:
            self._last = anchor
        self.merges += 1

    def _remember_merge(self, k: int, anchor: int, T_anchor_kf: np.ndarray) -> None:
        """Keyframe ``k`` now moves with ``anchor`` (the last :data:`MERGED_KEPT` merges are kept)."""
        self.merged[k] = (anchor, T_anchor_kf)
        while len(self.merged) > MERGED_KEPT:
            self.merged.popitem(last=False)

    def apply(self, update: PoseGraphUpdate) -> None:
        """Replace the poses of the listed stored keyframes and the positions of the listed points."""
        kf_ids = np.asarray(update.keyframe_ids, np.int64).reshape(-1)
        poses = np.asarray(update.T_world_cam, np.float64).reshape(-1, 4, 4)
        if len(poses) != len(kf_ids):
            raise ValueError(f"pose graph: {len(kf_ids)} keyframe ids but {len(poses)} poses")
        ids = np.asarray(update.point_ids, np.int64).reshape(-1)
        pos = np.asarray(update.positions, np.float64).reshape(-1, 3)
        if len(pos) != len(ids):
            raise ValueError(f"pose graph: {len(ids)} point ids but {len(pos)} positions")
        for k, T in zip(kf_ids, poses):
            if int(k) in self.keyframes:  # a merged keyframe moves with its anchor; unknown ones wait for theirs
                self.keyframes[int(k)] = _pose(T)
        known = self.lookup(ids)[1]
        idx = np.searchsorted(self._ids, ids[known])
        self._pos[idx] = pos[known]
        self.map_version = max(self.map_version, int(update.map_version))
        self.corrections += 1

    # ---- queries ----
    @property
    def point_count(self) -> int:
        return len(self._ids)

    def points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All ids (N,), positions (N, 3) and observation counts (N,)."""
        return self._ids, self._pos, self._obs

    def lookup(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (N, 3) of the given ids (NaN where unknown) and which are known."""
        ids = np.asarray(ids, np.int64).reshape(-1)
        idx = np.searchsorted(self._ids, ids).clip(0, max(len(self._ids) - 1, 0))
        known = (len(self._ids) > 0) & (self._ids[idx] == ids) if len(self._ids) else np.zeros(len(ids), bool)
        out = np.full((len(ids), 3), np.nan)
        out[known] = self._pos[idx[known]]
        return out, known

    def keyframe_pose(self, keyframe_id: int) -> np.ndarray | None:
        """``T_world_cam`` of a stored or recently merged keyframe, None if unknown."""
        k = int(keyframe_id)
        if k in self.merged:
            anchor, rel = self.merged[k]
            return self.keyframes[anchor] @ rel
        return self.keyframes.get(k)

    def stored_id(self, keyframe_id: int) -> int | None:
        """The stored keyframe that ``keyframe_id`` is, or was merged into; None if unknown."""
        k = int(keyframe_id)
        return self.merged[k][0] if k in self.merged else (k if k in self.keyframes else None)

    def anchor(self, keyframe_ids: np.ndarray, rel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points (N, 3) given relative to keyframes, re-expressed relative to the stored keyframe
        each merged one was merged into: (keyframe ids, positions), the inputs if none was merged."""
        ids = np.asarray(keyframe_ids, np.int64)
        hit = set(np.unique(ids).tolist()) & self.merged.keys()
        if not hit:
            return ids, rel
        ids, out = ids.copy(), np.array(rel, np.float64)
        for k in hit:
            a, T = self.merged[k]
            sel = ids == k
            ids[sel], out[sel] = a, out[sel] @ T[:3, :3].T + T[:3, 3]
        return ids, out

    # ---- internals ----
    def _set(self, ids: np.ndarray, pos: np.ndarray, obs: np.ndarray) -> None:
        if len(ids) == 0:
            return
        ids, first = np.unique(ids[::-1], return_index=True)  # the last value of a repeated id wins
        pos, obs = pos[::-1][first], obs[::-1][first]
        _, known = self.lookup(ids)
        idx = np.searchsorted(self._ids, ids[known])
        self._pos[idx], self._obs[idx] = pos[known], obs[known]
        new = ~known
        if new.any():
            all_ids = np.concatenate([self._ids, ids[new]])
            order = np.argsort(all_ids, kind="stable")
            self._ids = all_ids[order]
            self._pos = np.concatenate([self._pos, pos[new]])[order]
            self._obs = np.concatenate([self._obs, obs[new]])[order]

    def _remove(self, ids: np.ndarray) -> None:
        if len(ids) and len(self._ids):
            keep = ~np.isin(self._ids, ids)
            self._ids, self._pos, self._obs = self._ids[keep], self._pos[keep], self._obs[keep]


def _pose(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"a pose must be a finite 4x4 matrix, got shape {T.shape}")
    return T.copy()
