"""The SLAM map: keyframes, map points and who observes what.

All structural changes (new keyframes, new/culled/merged points, optimised poses) are made by the
back end; the tracker only reads snapshots and bumps per-point visibility counters, under
``Map.lock``. Geometry (keyframe poses and scales, point positions) moves only between the
tracker's frames (``Map.moving`` / ``Map.tracking_frame``): a frame that read the pose of its
reference keyframe before a bundle adjustment or a floor re-alignment and the points after it would
mix two world frames (with the back end in its thread, 45 of 141 frames did, and the trajectory
was off by 6 % of its length).

A point is a row of the point arrays. Most points are culled young, so a row that went bad is
used again once :data:`REUSE_AFTER` keyframes have been made since (what the tracker handed the
back end by then, or is tracking, no longer refers to it): the arrays stay as large as the map,
not as every point ever made. Other operators see a point's id (``Map.ids``), which is never
reused, so ids handed out stay valid (a culled or merged point is reported removed).
"""

from __future__ import annotations

import threading
from collections import Counter, deque
from collections.abc import Iterable, Iterator
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass, field
from itertools import chain
from pathlib import Path

import numpy as np

from operators.geometry import inv
from operators.slam.features import Features
from operators.slam.matching import KeypointIndex, median_descriptors

REUSE_AFTER = 16  # keyframes made before a bad point's row is used again (the back end's queue is 2 deep)


@dataclass(eq=False)
class KeyFrame:
    """A frame kept in the map. ``T_cw`` maps world to camera (the optimiser's convention)."""

    id: int
    frame_index: int
    stamp_ns: int
    T_cw: np.ndarray
    feats: Features
    point_ids: np.ndarray  # (N,) int64, -1 where the keypoint observes no map point
    bow: dict[int, float] | None = None  # normalised tf-idf vector of its visual words
    covis: dict[int, int] = field(default_factory=dict)  # keyframe id -> shared points
    parent: int = -1  # spanning tree: the older keyframe it shares most points with
    loop_edges: set[int] = field(default_factory=set)
    scale: float = 1.0  # product of the similarity scales applied to this keyframe so far
    odometry: np.ndarray | None = None  # T_odom_cam by wheel odometry when it was taken (metres)
    bad: bool = False
    _index: KeypointIndex | None = None

    @property
    def T_wc(self) -> np.ndarray:
        return inv(self.T_cw)

    @property
    def center(self) -> np.ndarray:
        return -self.T_cw[:3, :3].T @ self.T_cw[:3, 3]

    @property
    def index(self) -> KeypointIndex:
        if self._index is None:
            self._index = KeypointIndex(self.feats.xy, self.feats.octave, self.feats.desc)
        return self._index

    def best_covisible(self, n: int, min_weight: int = 1) -> list[int]:
        ranked = sorted(((w, k) for k, w in self.covis.items() if w >= min_weight), reverse=True)
        return [k for _, k in ranked[:n]]


class FrameGate:
    """Lets map geometry change only between tracker frames, with writers served first.

    The tracker holds a frame for the whole of one ``track`` call; a writer waits for the frame
    in progress to end, and a frame waits for a waiting writer (so a tracker working through a
    backlog of frames cannot starve the back end). Re-entrant for the thread in the frame: the
    tracker itself may move the map (initialisation, an inline back end).
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._frame_owner: int | None = None
        self._writers = 0  # writers waiting or writing

    @contextmanager
    def frame(self) -> Iterator[None]:
        with self._cond:
            self._cond.wait_for(lambda: self._writers == 0)
            self._frame_owner = threading.get_ident()
        try:
            yield
        finally:
            with self._cond:
                self._frame_owner = None
                self._cond.notify_all()

    @contextmanager
    def between_frames(self) -> Iterator[None]:
        me = threading.get_ident()
        with self._cond:
            if self._frame_owner == me:  # the tracker's own thread: already between its reads
                mine = False
            else:
                mine = True
                self._writers += 1
                self._cond.wait_for(lambda: self._frame_owner is None)
        try:
            yield
        finally:
            if mine:
                with self._cond:
                    self._writers -= 1
                    self._cond.notify_all()


class Map:
    """Keyframes and map points, guarded by one re-entrant lock; geometry moves between frames."""

    def __init__(self, scale_factor: float = 1.2, n_levels: int = 8):
        self.lock = threading.RLock()
        self.gate = FrameGate()
        self.geometry_version = 0  # bumped by every change of poses or point positions (``moving``)
        self.scale_factor = scale_factor
        self.n_levels = n_levels
        self.keyframes: dict[int, KeyFrame] = {}
        self.next_kf_id = 0
        cap = 4096
        self.pos = np.zeros((cap, 3))
        self.desc = np.zeros((cap, 32), np.uint8)
        self.normal = np.zeros((cap, 3))
        self.max_dist = np.zeros(cap)
        self.min_dist = np.zeros(cap)
        self.visible = np.zeros(cap, np.int32)
        self.found = np.zeros(cap, np.int32)
        self.first_kf = np.zeros(cap, np.int64)
        self.ref_kf = np.zeros(cap, np.int64)
        self.bad = np.ones(cap, bool)
        self.id = np.zeros(cap, np.int64)  # each row's point id, as other operators know it
        self.next_point_id = 0
        self._free: deque[tuple[int, int]] = deque()  # (row, next_kf_id then) of points gone bad, oldest first
        self.obs: list[dict[int, int]] = []
        self.replaced: dict[int, int] = {}
        # a removed keyframe (``remove_keyframe``) -> (the kept one it was re-anchored to, its pose
        # relative to that one, both scales then): what was held relative to it follows the kept one
        self.removed_keyframes: dict[int, tuple[int, np.ndarray, float, float]] = {}
        self.n_points = 0
        self.version = 0  # bumped by global changes (pose graph events)
        self.floor_aligned = False

    @contextmanager
    def moving(self) -> Iterator[None]:
        """Hold the lock for a change of keyframe poses or point positions, made between frames."""
        with self.gate.between_frames(), self.lock:
            self.geometry_version += 1
            yield

    def tracking_frame(self) -> AbstractContextManager[None]:
        """The tracker's frame: the map's geometry holds still until it ends (reads still lock)."""
        return self.gate.frame()

    # ---- points ------------------------------------------------------------------------
    def _grow(self, need: int) -> None:
        cap = len(self.pos)
        if need <= cap:
            return
        new = max(need, 2 * cap)
        for name in (
            "pos",
            "desc",
            "normal",
            "max_dist",
            "min_dist",
            "visible",
            "found",
            "first_kf",
            "ref_kf",
            "bad",
            "id",
        ):
            old = getattr(self, name)
            arr = (
                np.ones((new,) + old.shape[1:], old.dtype)
                if name == "bad"
                else np.zeros((new,) + old.shape[1:], old.dtype)
            )
            arr[:cap] = old
            setattr(self, name, arr)

    def add_points(self, pos: np.ndarray, kf_obs: list[list[tuple[KeyFrame, int]]]) -> np.ndarray:
        """Create points at ``pos`` observed by ``kf_obs[i]`` = [(keyframe, keypoint index), ...];
        returns their rows (bad points' rows first, see the module's docstring)."""
        n = len(pos)
        reused = []
        while len(reused) < n and self._free and self.next_kf_id - self._free[0][1] >= REUSE_AFTER:
            row = self._free.popleft()[0]
            self.replaced.pop(row, None)
            self.obs[row] = {}
            reused.append(row)
        fresh = n - len(reused)
        ids = np.r_[np.array(reused, np.int64), np.arange(self.n_points, self.n_points + fresh)]
        self._grow(self.n_points + fresh)
        self.obs += [{} for _ in range(fresh)]
        self.n_points += fresh
        self.pos[ids] = pos
        self.visible[ids] = 1
        self.found[ids] = 1
        self.bad[ids] = False
        self.id[ids] = np.arange(self.next_point_id, self.next_point_id + n)
        self.next_point_id += n
        for pid, observers in zip(ids, kf_obs):
            self.first_kf[pid] = observers[0][0].id
            self.ref_kf[pid] = observers[0][0].id
            for kf, i in observers:
                self.obs[pid][kf.id] = i
                kf.point_ids[i] = pid
        self.update_points(ids)
        return ids

    def resolve(self, pid: int) -> int:
        """The live id a (possibly merged) point id stands for, or -1 if it is gone."""
        while pid in self.replaced:
            pid = self.replaced[pid]
        return -1 if pid < 0 or self.bad[pid] else pid

    def add_observation(self, pid: int, kf: KeyFrame, i: int) -> None:
        self.obs[pid][kf.id] = i
        kf.point_ids[i] = pid

    def erase_observation(self, pid: int, kf: KeyFrame) -> None:
        i = self.obs[pid].pop(kf.id, None)
        if i is not None and kf.point_ids[i] == pid:
            kf.point_ids[i] = -1
        if len(self.obs[pid]) <= 2 and not self.bad[pid]:
            self.set_bad(pid)
        elif self.ref_kf[pid] == kf.id and self.obs[pid]:
            self.ref_kf[pid] = next(iter(self.obs[pid]))

    def ids(self, rows: np.ndarray) -> np.ndarray:
        """The point ids of rows (-1 stays -1): what other operators are told."""
        rows = np.asarray(rows, np.int64)
        return np.where(rows >= 0, self.id[np.maximum(rows, 0)], -1)

    def _went_bad(self, pid: int) -> None:
        if not self.bad[pid]:
            self.bad[pid] = True
            self._free.append((pid, self.next_kf_id))

    def set_bad(self, pid: int) -> None:
        self._went_bad(pid)
        for kf_id, i in self.obs[pid].items():
            kf = self.keyframes.get(kf_id)
            if kf is not None and kf.point_ids[i] == pid:
                kf.point_ids[i] = -1
        self.obs[pid] = {}

    def replace(self, pid: int, by: int, update: bool = True) -> None:
        """Merge point ``pid`` into ``by`` (a duplicate found by fusion or loop closure);
        ``update=False`` leaves ``update_points(by)`` to the caller (a batch of merges)."""
        if pid == by or self.bad[pid] or self.bad[by]:
            return
        for kf_id, i in self.obs[pid].items():
            kf = self.keyframes.get(kf_id)
            if kf is None:
                continue
            if kf_id in self.obs[by]:
                kf.point_ids[i] = -1
            else:
                self.add_observation(by, kf, i)
        self.visible[by] += self.visible[pid]
        self.found[by] += self.found[pid]
        self.obs[pid] = {}
        self._went_bad(pid)
        self.replaced[pid] = by
        if update:
            self.update_point(by)

    def update_point(self, pid: int) -> None:
        self.update_points([pid])

    def update_points(self, pids: Iterable[int]) -> None:
        """Recompute points' descriptors, viewing directions and scale-invariance distances.

        One pass over all of them (a keyframe touches hundreds at once): per point the descriptor
        with the least median distance to its other observations, the mean viewing ray, and the
        distance range its reference keyframe's pyramid level allows."""
        rows, kfs, idx, starts = [], [], [], [0]
        for pid in dict.fromkeys(int(p) for p in pids):
            observers = [(self.keyframes[k], i) for k, i in self.obs[pid].items() if k in self.keyframes]
            if not observers:
                continue
            rows.append(pid)
            ref = self.keyframes.get(int(self.ref_kf[pid]), observers[0][0])
            # the point's observers, then its reference keyframe (for the distance range)
            kfs += [kf for kf, _ in observers] + [ref]
            idx += [i for _, i in observers] + [self.obs[pid].get(ref.id, observers[0][1])]
            starts.append(len(kfs))
        if not rows:
            return
        rows_a = np.array(rows, np.int64)
        start = np.array(starts[:-1], np.int64)
        end = np.array(starts[1:], np.int64) - 1  # each point's reference keyframe's entry
        centres: dict[int, np.ndarray] = {}
        for kf in kfs:
            if kf.id not in centres:
                centres[kf.id] = kf.center
        centre = np.array([centres[kf.id] for kf in kfs])
        desc = np.array([kf.feats.desc[i] for kf, i in zip(kfs, idx)], np.uint8)
        level = np.array([kf.feats.octave[i] for kf, i in zip(kfs, idx)], np.int64)
        self.desc[rows_a] = desc[median_descriptors(desc, start, end)]
        p = np.repeat(self.pos[rows_a], np.diff(starts), axis=0)
        rays = p - centre
        rays /= np.sqrt((rays**2).sum(1))[:, None] + 1e-12
        is_obs = np.ones(len(kfs), bool)
        is_obs[end] = False
        summed = np.add.reduceat(np.where(is_obs[:, None], rays, 0.0), start, axis=0)
        normal = summed / (end - start)[:, None]
        self.normal[rows_a] = normal / (np.sqrt((normal**2).sum(1))[:, None] + 1e-12)
        v = self.pos[rows_a] - centre[end]
        self.max_dist[rows_a] = np.sqrt((v**2).sum(1)) * self.scale_factor ** level[end].astype(float)
        self.min_dist[rows_a] = self.max_dist[rows_a] / self.scale_factor ** (self.n_levels - 1)

    def live_points(self) -> np.ndarray:
        return np.flatnonzero(~self.bad[: self.n_points])

    # ---- keyframes ---------------------------------------------------------------------
    def new_keyframe(
        self, frame_index: int, stamp_ns: int, T_cw: np.ndarray, feats: Features, point_ids: np.ndarray
    ) -> KeyFrame:
        # a keyframe's pose is made relative to its reference keyframe's (``relative_to``) with the
        # rigid inverse: a rotation a little off orthonormal would double its error each generation
        # (1e-16 grew to 1e-2 over ~80 keyframes on L, moving re-expressed poses by up to 20 cm)
        T = T_cw.copy()
        U, _, Vt = np.linalg.svd(T[:3, :3])
        T[:3, :3] = U @ Vt
        kf = KeyFrame(self.next_kf_id, frame_index, stamp_ns, T, feats, point_ids.copy())
        self.next_kf_id += 1
        self.keyframes[kf.id] = kf
        return kf

    def update_connections(self, kf: KeyFrame) -> None:
        """Recount shared points with every other keyframe; link to the spanning tree."""
        counts = Counter(chain.from_iterable(self.obs[pid] for pid in kf.point_ids[kf.point_ids >= 0].tolist()))
        counts.pop(kf.id, None)
        for other_id in list(kf.covis):
            if other_id not in counts and other_id in self.keyframes:
                self.keyframes[other_id].covis.pop(kf.id, None)
        kf.covis = {k: w for k, w in counts.items() if w >= 15} or (
            {max(counts, key=counts.get): max(counts.values())} if counts else {}
        )
        for other_id, w in kf.covis.items():
            self.keyframes[other_id].covis[kf.id] = w
        if kf.parent < 0 and kf.covis and kf.id != min(self.keyframes):
            older = {k: w for k, w in kf.covis.items() if k < kf.id}
            if older:
                kf.parent = max(older, key=older.get)

    def live_keyframe(self, kf_id: int) -> int:
        """The keyframe ``kf_id`` is, or was re-anchored to if removed (-1 if never known)."""
        while kf_id in self.removed_keyframes:
            kf_id = self.removed_keyframes[kf_id][0]
        return kf_id if kf_id in self.keyframes else -1

    def reanchor(self, ref_id: int, T_c_ref: np.ndarray, ref_scale: float) -> tuple[int, np.ndarray, float]:
        """A pose held relative to a keyframe (``backend.relative_to``), held relative to the live
        keyframe instead if that one was removed: the same pose in the map as it is now."""
        while ref_id in self.removed_keyframes:
            kept, T_ref_kept, s_ref, s_kept = self.removed_keyframes[ref_id]
            T = T_c_ref.copy()
            T[:3, 3] *= s_ref / ref_scale
            ref_id, T_c_ref, ref_scale = kept, T @ T_ref_kept, s_kept
        return ref_id, T_c_ref, ref_scale

    def remove_keyframe(self, kf: KeyFrame) -> tuple[int, set[int]]:
        """Take a redundant keyframe out of the map (ORB-SLAM's ``KeyFrame::SetBadFlag``): its
        observations are erased (a point left with two observers goes too), its covisibility
        links dropped, its children in the spanning tree re-parented, and it is re-anchored to
        the kept keyframe it shares most points with. Returns (that keyframe, the points that
        went bad). Call with the map moving; never for the first keyframe."""
        covis = {k: w for k, w in kf.covis.items() if k in self.keyframes and k != kf.id}
        kept = max(covis, key=covis.get) if covis else kf.parent if kf.parent in self.keyframes else min(self.keyframes)
        gone: set[int] = set()
        for pid in kf.point_ids[kf.point_ids >= 0]:
            pid = int(pid)
            if not self.bad[pid]:
                self.erase_observation(pid, kf)
                if self.bad[pid]:
                    gone.add(pid)
                else:
                    self.update_point(pid)
        for other in self.keyframes.values():  # covisibility is not always mutual (weights under 15)
            other.covis.pop(kf.id, None)
        for child in self.keyframes.values():
            if child.parent == kf.id:
                older = {k: w for k, w in child.covis.items() if k < child.id and k != kf.id}
                child.parent = max(older, key=older.get) if older else kf.parent
        keeper = self.keyframes[kept]
        self.removed_keyframes[kf.id] = (kept, kf.T_cw @ inv(keeper.T_cw), kf.scale, keeper.scale)
        kf.bad = True
        del self.keyframes[kf.id]
        return kept, gone

    def points_of(self, kf_ids: list[int]) -> np.ndarray:
        """Unique live point ids observed by the given keyframes."""
        if not kf_ids:
            return np.zeros(0, np.int64)
        seen = np.zeros(self.n_points + 1, bool)  # the last entry takes the -1s
        for k in kf_ids:
            seen[self.keyframes[k].point_ids] = True
        seen[-1] = False
        seen[:-1] &= ~self.bad[: self.n_points]
        return np.flatnonzero(seen)


def write_ply(path: str | Path, points: np.ndarray, observations: np.ndarray) -> None:
    """ASCII PLY of map points with their observation counts (MeshLab, CloudCompare, Open3D)."""
    with open(path, "w", encoding="utf-8") as f:
        f.write(
            f"ply\nformat ascii 1.0\nelement vertex {len(points)}\nproperty double x\nproperty double y\n"
            "property double z\nproperty int observations\nend_header\n"
        )
        for p, n in zip(points, observations):
            f.write(f"{p[0]:.5f} {p[1]:.5f} {p[2]:.5f} {int(n)}\n")
