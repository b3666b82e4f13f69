"""``PfhMapper``: the floor plan from human trails — where tracked people walked is traversable.

Distance comes from the pinhole height model: a person ``H`` metres tall whose head-to-foot
span is ``h`` pixels stands at depth ``D = k / h`` with ``k = f_y H`` (the paper's ``D = kH``).
``k`` starts from the intrinsics and an assumed height, and is refined online per person
against SLAM's geometry: while the feet are visible, the foot ray meets SLAM's floor (z = 0 of
the floor-aligned map) at a depth that agrees with ``D``; those depths give the person's own
height. When a table hides the feet (the two depths disagree), the head ray is intersected with
the plane at the person's learned height instead, which needs no foot at all.

Each accepted foot point is smoothed along its track, implausible jumps are rejected, and it is
stored relative to the keyframe it was seen from, so a pose-graph update moves it.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from operators.geometry import inv, ray_at_height, sight_ray, transform
from operators.mapping.follower import COMMON_PARAMS, SLAM_INPUTS, FramePairer, SlamFollower, camera_model, usable_pose
from operators.mapping.gridmap import EvidenceGrid
from operators.mapping.slammap import SlamMap
from operators.messages import FREE, UNKNOWN, CameraPose, FootObservations, GridMap, Tracks
from runtime.operator import Param, Port

HEIGHTS_KEPT = 60  # per-person height samples for the running median
FORGET_S = 30.0  # a person not seen this long is forgotten (a track that ended)
RECOUNT = 64  # new foot observations (or an eighth more) between recounts of the tracks per cell


class Trails:
    """Every foot observation of a run, keyframe-relative, and how they link into trails."""

    def __init__(self) -> None:
        self._chunks: list[tuple[np.ndarray, ...]] = []
        self._cache: tuple[np.ndarray, ...] | None = None

    def add(self, msg: FootObservations) -> int:
        n = len(np.asarray(msg.obs_ids).reshape(-1))
        cols = (
            np.asarray(msg.obs_ids, np.int64).reshape(-1),
            np.asarray(msg.prev_ids, np.int64).reshape(-1),
            np.asarray(msg.track_ids, np.int64).reshape(-1),
            np.asarray(msg.keyframe_ids, np.int64).reshape(-1),
            np.asarray(msg.positions, np.float64).reshape(-1, 3),
            np.full(n, float(msg.width)),
        )
        if any(len(c) != n for c in cols):
            raise ValueError(f"foot observations of frame {msg.frame_index}: columns differ in length")
        if not np.isfinite(cols[4]).all() or not msg.width > 0:
            raise ValueError(f"foot observations of frame {msg.frame_index}: non-finite position or width")
        if n:
            self._chunks.append(cols)
            self._cache = None
        return n

    def __len__(self) -> int:
        return sum(len(c[0]) for c in self._chunks)

    def columns(self) -> tuple[np.ndarray, ...]:
        """obs_ids, prev_ids, track_ids, keyframe_ids, positions (N, 3), widths — sorted by obs id."""
        if self._cache is None:
            if not self._chunks:
                empty = np.zeros(0, np.int64)
                self._cache = (empty, empty, empty, empty, np.zeros((0, 3)), np.zeros(0))
            else:
                cols = [np.concatenate([c[i] for c in self._chunks]) for i in range(6)]
                order = np.argsort(cols[0], kind="stable")
                self._cache = tuple(c[order] for c in cols)
                self._chunks = [self._cache]
        return self._cache

    def world_points(self, slam: SlamMap) -> np.ndarray:
        """(N, 3) current world positions (through the keyframes' current poses; NaN if unknown).

        Observations of keyframes SLAM's map has merged are moved onto their anchors for good.
        """
        ids, prev, tracks, kf, rel, width = self.columns()
        kf, rel = slam.anchor(kf, rel)
        self._cache = (ids, prev, tracks, kf, rel, width)
        self._chunks = [self._cache]
        out = rel.copy()
        moving = kf >= 0
        if moving.any():
            keys, inverse = np.unique(kf[moving], return_inverse=True)
            poses = np.array([slam.keyframes.get(int(k), np.full((4, 4), np.nan)) for k in keys])
            R, t = poses[inverse, :3, :3], poses[inverse, :3, 3]
            out[moving] = np.einsum("nij,nj->ni", R, rel[moving]) + t
        return out

    def rasterise(self, grid: EvidenceGrid, slam: SlamMap, layer: str = "pfh") -> None:
        """Traversable evidence along every trail link (and a footprint disc at each trail start).

        A cell counts the tracks that crossed it, not the links: one person lingering is one
        observation, two people are two.
        """
        ids, prev, tracks, _, _, width = self.columns()
        xy = self.world_points(slam)[:, :2]
        j = np.searchsorted(ids, prev).clip(0, max(len(ids) - 1, 0))
        linked = (prev >= 0) & (len(ids) > 0) & (ids[j] == prev) if len(ids) else np.zeros(0, bool)
        a = np.where(linked[:, None], xy[j], xy)
        ok = np.isfinite(a).all(1) & np.isfinite(xy).all(1)
        grid.add_segments(layer, a[ok], xy[ok], width[ok], "traversable", 0.0)  # grows the grid once
        scratch = f"{layer}/track"
        for tid in np.unique(tracks[ok]):
            sel = ok & (tracks == tid)
            grid.add_segments(scratch, a[sel], xy[sel], width[sel], "traversable")
            grid.layers[layer][0] += grid.layers[scratch][0] > 0
            grid.clear(scratch)
        grid.layers.pop(scratch, None)


def free_grid(grid: EvidenceGrid, free: np.ndarray, source: str) -> GridMap:
    cells = np.where(free, FREE, UNKNOWN).astype(np.int8)
    return GridMap(
        source=source, resolution=grid.resolution, origin_x=grid.origin_x, origin_y=grid.origin_y, cells=cells
    )


@dataclass
class _Person:
    """What PfH remembers of one track: its learned height and the end of its trail."""

    heights: deque = field(default_factory=lambda: deque(maxlen=HEIGHTS_KEPT))
    last_xy: np.ndarray | None = None
    last_frame: int = -1
    last_obs: int = -1
    rejected: int = 0
    held: tuple | None = None  # the last observation, when saturated cells held it back


class PfhMapper(SlamFollower):
    """Foot points of confirmed tracks on SLAM's floor; publishes them (keyframe-relative) and its map."""

    INPUTS = {
        "tracks": Port(Tracks, doc="tracked people per frame"),
        "pose": Port(CameraPose, doc="SLAM's pose of each frame"),
        **SLAM_INPUTS,
    }
    OUTPUTS = {"grid": GridMap, "evidence": FootObservations}
    PARAMS = {
        **COMMON_PARAMS,
        "person_height": Param(float, 1.7, "assumed person height H before a person's own is learned, metres", gt=0),
        "hfov_deg": Param(
            float, 70.0, "horizontal field of view of the camera (intrinsics from the image size)", gt=0, lt=180
        ),
        "footprint": Param(float, 0.4, "width of the floor a person covers, metres", gt=0),
        "consistency": Param(
            float, 1.3, "foot-ray and height-model depths within this ratio: the feet are visible", gt=1
        ),
        "max_speed": Param(float, 2.5, "faster apparent motion is a jump and is rejected, m/s", gt=0),
        "fps": Param(float, 30.0, "frame rate, to turn frame gaps into time", gt=0),
        "max_gap_frames": Param(int, 15, "a trail links observations at most this many frames apart", ge=1),
        "smoothing": Param(
            float, 0.5, "weight of the new point in the trail's exponential smoothing (1: none)", gt=0, le=1
        ),
        "max_range": Param(float, 12.0, "people estimated farther than this are ignored, metres"),
        "saturate_tracks": Param(
            int,
            3,
            "an observation whose trail link only crosses cells this many tracks already crossed is not kept "
            "(the fusion's people evidence saturates at free_cap / pfh_weight = 3 tracks; keep it >= the "
            "fusion's carve_tracks; 0: keep all)",
            ge=0,
        ),
    }

    def setup(self) -> None:
        super().setup()
        self.pairer = FramePairer()
        self.trails = Trails()
        self.people: dict[int, _Person] = {}
        self.next_obs = 0
        self.counted: EvidenceGrid | None = None  # how many tracks crossed each cell, as of recount_at
        self.recount_at = 0
        self.saturated = 0  # observations not kept: their cells had all the evidence they can hold
        self.calibrated: deque = deque(maxlen=500)  # heights learned over all people: the online k

    def observe(self, port: str, msg) -> bool:
        out = self.feet(*msg)
        if out is None:
            return False
        self.trails.add(out)
        self.send("evidence", out)
        n = len(self.trails)
        if n >= self.recount_at:  # at points of the stream, not of time: a replayed run holds back the same
            self.counted = self.count()
            self.recount_at = n + max(RECOUNT, n // 8)
        return True

    # ---- perception ----
    def height_of(self, track_id: int) -> float:
        person = self.people.get(track_id)
        if person is not None and len(person.heights) >= 3:
            return float(np.median(person.heights))
        if len(self.calibrated) >= 10:
            return float(np.median(self.calibrated))
        return self.params.person_height

    def locate(
        self,
        head: tuple[float, float],
        foot: tuple[float, float],
        T: np.ndarray,
        K: np.ndarray,
        image_h: int,
        track_id: int,
    ) -> np.ndarray | None:
        """The floor point (3,) under a person, or None; learns the person's height on the way."""
        p = self.params
        h_px = foot[1] - head[1]
        if h_px < 4:
            return None
        H = self.height_of(track_id)
        depth_h = K[1, 1] * H / h_px
        c, d_foot = sight_ray(K, T, foot)  # camera z of the ray is 1: s = depth
        feet_in_image = foot[1] < image_h - 2
        if feet_in_image and d_foot[2] < -1e-3:
            s = -c[2] / d_foot[2]
            if abs(np.log(s / depth_h)) < np.log(p.consistency):
                self.people.setdefault(track_id, _Person()).heights.append(s * h_px / K[1, 1])
                self.calibrated.append(s * h_px / K[1, 1])
                return c + s * d_foot
        point = ray_at_height(c, sight_ray(K, T, head)[1], H, min_dz=0.02) if head[1] > 1 else None
        if point is None:
            point = c + depth_h * d_foot
        point[2] = 0.0
        return point

    def feet(self, tracks: Tracks, pose: CameraPose) -> FootObservations | None:
        T = usable_pose(pose)
        if T is None:
            return None
        p = self.params
        K = camera_model(tracks, p.hfov_deg).K
        kf = self.slam.stored_id(pose.reference_keyframe)
        if kf is None:
            kf = max(self.slam.keyframes) if self.slam.keyframes else -1
        to_kf = inv(self.slam.keyframes[kf]) if kf >= 0 else np.eye(4)
        rows = []
        for tr in tracks.tracks:
            if tr.state != "confirmed":
                continue
            point = self.locate(tr.head, tr.foot, T, K, int(tracks.height), int(tr.track_id))
            if point is None or np.linalg.norm(point[:2] - T[:2, 3]) > p.max_range:
                continue
            tid = int(tr.track_id)
            start = self.people[tid].last_xy if tid in self.people else None  # the trail's previous point
            linked = self._link(tid, point, int(tracks.frame_index))
            if linked is None:
                continue
            point, prev = linked
            person = self.people[tid]
            row = (self.next_obs, prev, tid, kf, transform(to_kf, point[None])[0])
            person.last_obs = self.next_obs
            self.next_obs += 1
            if self._saturated(start if prev >= 0 else point[:2], point[:2]):
                person.held, self.saturated = row, self.saturated + 1
                continue
            if person.held is not None and prev == person.held[0]:  # the link from a held observation
                rows.append((person.held[0], -1, *person.held[2:]))  # inside its saturated link's cells
            person.held = None
            rows.append(row)
        self._forget(int(tracks.frame_index))
        if not rows:
            return None
        cols = list(zip(*rows))
        return FootObservations(
            frame_index=int(tracks.frame_index),
            obs_ids=np.array(cols[0], np.int64),
            prev_ids=np.array(cols[1], np.int64),
            track_ids=np.array(cols[2], np.int64),
            keyframe_ids=np.array(cols[3], np.int64),
            positions=np.array(cols[4], np.float64),
            width=p.footprint,
        )

    def _saturated(self, a: np.ndarray, b: np.ndarray) -> bool:
        """Whether every cell of the trail link a-b already counts ``saturate_tracks`` tracks.

        Such an observation adds nothing the fusion (or this map) can use, and a robot going round
        the same rooms for hours would otherwise keep every one. It is held back instead: if the
        trail leaves the saturated cells, it is published first, as the start of the link that does.
        """
        n, grid = self.params.saturate_tracks, self.counted
        return n > 0 and grid is not None and grid.least("pfh", a, b, self.params.footprint) >= n

    def _forget(self, frame: int) -> None:
        """Drop the people not seen for :data:`FORGET_S` (their trails are over)."""
        gone = frame - FORGET_S * self.params.fps
        for tid in [t for t, person in self.people.items() if person.last_frame < gone]:
            del self.people[tid]

    def _link(self, track_id: int, point: np.ndarray, frame: int) -> tuple[np.ndarray, int] | None:
        """Smooth ``point`` along the track and give the observation it links to (-1: a new trail)."""
        p = self.params
        person = self.people.setdefault(track_id, _Person())
        gap = frame - person.last_frame
        if person.last_xy is None or gap > p.max_gap_frames or gap <= 0:
            person.last_xy, person.last_frame, person.rejected = point[:2].copy(), frame, 0
            return point, -1
        step = float(np.linalg.norm(point[:2] - person.last_xy))
        if step > p.max_speed * gap / p.fps + 0.3:
            person.rejected += 1
            if person.rejected < 3:
                return None
            person.last_xy, person.last_frame, person.rejected = point[:2].copy(), frame, 0
            return point, -1  # three jumps in a row: the person really is there
        xy = p.smoothing * point[:2] + (1 - p.smoothing) * person.last_xy
        person.last_xy, person.last_frame, person.rejected = xy, frame, 0
        return np.array([xy[0], xy[1], 0.0]), person.last_obs

    def count(self) -> EvidenceGrid:
        """How many tracks crossed each cell (layer ``pfh``)."""
        grid = self.grid()
        self.trails.rasterise(grid, self.slam)
        return grid

    def maps(self) -> list[tuple[str, GridMap]]:
        grid = self.count()
        return [("grid", free_grid(grid, grid.evidence(["pfh"])[0] >= 1, "pfh"))]
