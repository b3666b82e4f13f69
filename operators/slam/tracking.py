"""The front end: one camera pose per frame, at frame rate.

Predict the pose with a constant-velocity motion model, project the local map (the points of
the reference keyframe's covisible neighbourhood) and match by window search, estimate the pose
with ``solvePnPRansac`` seeded by the prediction, refine it (robust pose-only BA), search again
with the refined pose and refine once more. When that fails the frame is ``lost``; the tracker
then relocalises, first by a wide projection search from the last pose (a blank frame or a short
freeze), then by place recognition against every keyframe (a jump), taking only places the robot
can have driven to in the time lost. The tracker never changes the map's structure: it hands
keyframe requests to the back end.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from itertools import chain

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from operators.geometry import inv
from operators.slam.backend import Backend, KeyframeRequest, RestartRequest, Sighting, relative_to
from operators.slam.bundle import HeightPrior, PosePrior
from operators.slam.config import SlamConfig
from operators.slam.features import Features
from operators.slam.initializer import Initializer
from operators.slam.map import Map
from operators.slam.mapping import PointSet, visible_points
from operators.slam.matching import KeypointIndex, match_ratio
from operators.slam.pose_only import refine_pose

MIN_FEATURES = 50  # fewer than this: a blank, black or blurred frame, not worth tracking
ODOMETRY_KEPT = 300  # frames whose odometry is kept (the initialiser's reference frame is among them)


@dataclass
class TrackResult:
    state: str
    T_cw: np.ndarray | None
    point_ids: np.ndarray
    keypoints: np.ndarray
    kp_idx: np.ndarray  # index of each matched keypoint in the frame's features
    ref_kf: int = -1

    @property
    def tracked(self) -> int:
        return len(self.point_ids)


class Trajectory:
    """Every tracked frame as (frame index, stamp, reference keyframe, ``T_c_ref``, the reference's
    scale then): a list of rows to its readers, held in arrays of :data:`CHUNK` rows (128 bytes a
    frame; a tuple of objects took 430, which over a day's run is gigabytes)."""

    CHUNK = 4096

    def __init__(self) -> None:
        self._ints: list[np.ndarray] = []  # (CHUNK, 3) frame, stamp, reference
        self._poses: list[np.ndarray] = []  # (CHUNK, 3, 4)
        self._scales: list[np.ndarray] = []
        self._n = 0

    def append(self, row: tuple[int, int, int, np.ndarray, float]) -> None:
        c, i = divmod(self._n, self.CHUNK)
        if c == len(self._ints):
            self._ints.append(np.zeros((self.CHUNK, 3), np.int64))
            self._poses.append(np.zeros((self.CHUNK, 3, 4)))
            self._scales.append(np.zeros(self.CHUNK))
        frame, stamp, ref, T, scale = row
        self._ints[c][i] = frame, stamp, ref
        self._poses[c][i] = T[:3]
        self._scales[c][i] = scale
        self._n += 1

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, k: int | slice):
        if isinstance(k, slice):
            return [self[j] for j in range(*k.indices(self._n))]
        if not -self._n <= k < self._n:
            raise IndexError(k)
        c, i = divmod(k % self._n, self.CHUNK)
        frame, stamp, ref = (int(v) for v in self._ints[c][i])
        return frame, stamp, ref, np.vstack([self._poses[c][i], [0.0, 0.0, 0.0, 1.0]]), float(self._scales[c][i])

    def __iter__(self) -> Iterator[tuple[int, int, int, np.ndarray, float]]:
        return (self[j] for j in range(self._n))


@dataclass
class _Last:
    """The last tracked frame, relative to its reference keyframe (survives map corrections)."""

    ref_kf: int
    T_c_ref: np.ndarray
    ref_scale: float
    velocity: np.ndarray | None  # T_cur_prev of the last two frames
    lost_frames: int = 0  # frames since, while lost: the motion model coasts over them
    coasted_keyframe: bool = False  # a keyframe was placed by the motion model since (one per loss)
    tracked: int = 0  # points it tracked


@dataclass
class _Restart:
    """A new part of the map being started while lost (``Tracker._reinitialise``)."""

    initializer: Initializer
    # dead reckoning's pose of the initialiser's reference frame, relative to the last keyframe
    # tracked (``relative_to``)
    placed: tuple[int, np.ndarray, float] | None = None
    velocity: np.ndarray | None = None  # the camera's mean step before the loss (``Tracker._mean_step``)
    request: RestartRequest | None = None  # submitted, until the back end has mapped it


class Tracker:
    def __init__(self, m: Map, K: np.ndarray, config: SlamConfig, backend: Backend):
        self.map, self.K, self.config, self.backend = m, K, config, backend
        self.initializer = Initializer(K, config.init)
        self.state = "initialising"
        self.last: _Last | None = None
        self.last_kf_frame = -1
        self.last_kf_centre = np.zeros(3)  # where the tracker put the camera of its last keyframe request
        self.trajectory = Trajectory()
        self.last_tracked: np.ndarray | None = None  # point ids the last tracked frame saw
        self.odometry: dict[int, np.ndarray] = {}  # recent frames' T_odom_cam (keyframes keep theirs)
        self.odometry_tracked: np.ndarray | None = None  # T_odom_cam of the last frame not lost
        self.sightings: list[Sighting] = []  # people seen in tracked frames since the last keyframe request
        self.pending_keyframe: KeyframeRequest | None = None  # the last one asked for, until it is mapped
        self.scale = m.scale_factor ** np.arange(m.n_levels)
        self.out_of_reach = 0  # relocalisations refused: farther than the robot drives in the time lost
        self.restart: _Restart | None = None  # while lost: a new part of the map in the making

    # ---- per frame ---------------------------------------------------------------------
    def track(
        self,
        feats: Features,
        frame_index: int,
        stamp_ns: int,
        odometry: np.ndarray | None = None,
        people: np.ndarray | None = None,
    ) -> TrackResult:
        """Track one frame. ``odometry`` (the camera's pose by wheel odometry, ``T_odom_cam``):
        the motion since the last frame tracked replaces the constant-velocity prediction, and
        keyframes keep it for the back end's odometry edges. ``people``: (N, 4) foot and head
        pixels of the people in the frame; a tracked frame's go to the back end with the next
        keyframe, which culls map points inside their bodies (``people.py``).

        The whole frame sees one map geometry (``Map.tracking_frame``): the back end's corrections
        land between frames, and the last pose and velocity, held relative to a keyframe, follow them."""
        if self.pending_keyframe is not None:  # (only with wait_for_mapping)
            self.pending_keyframe.mapped.wait(self.config.wait_for_mapping)
            self.pending_keyframe = None
        with self.map.tracking_frame():
            result = self._track(feats, frame_index, stamp_ns, odometry)
        if result.state != "lost":
            self.odometry_tracked = odometry
        if result.state in ("tracking", "relocalised") and people is not None and len(people):
            self.sightings.append((self.last.ref_kf, self.last.T_c_ref, self.last.ref_scale, people))
        return result

    def _track(self, feats: Features, frame_index: int, stamp_ns: int, odometry: np.ndarray | None) -> TrackResult:
        if odometry is not None:
            self.odometry[frame_index] = odometry
            while len(self.odometry) > ODOMETRY_KEPT:
                del self.odometry[next(iter(self.odometry))]
        if self.state == "initialising":
            return self._initialise(feats, frame_index, stamp_ns)
        self._reanchor_last()
        motion = self._odometry_motion(odometry)
        if len(feats) < MIN_FEATURES:
            return self.lose()
        index = KeypointIndex(feats.xy, feats.octave, feats.desc)
        result = None
        if self.state != "lost":
            T_pred = self._predict(motion)
            result = self._track_local_map(
                feats, index, T_pred, self.config.search_radius_px, prior=self._motion_prior(T_pred, motion)
            )
            if result is not None and not self._plausible(result.T_cw, T_pred, motion):
                result = None
        if result is None:
            self._adopt_restart(frame_index)
            refused = self.out_of_reach
            result = self._relocalise(feats, index, stamp_ns, motion)
            if result is None or not self._plausible(result.T_cw, self._predict(motion), motion):
                self._dead_reckoning_keyframe(feats, frame_index, stamp_ns, motion)
                if self.out_of_reach > refused:  # a known place, not yet in reach: relocalise there, not anew
                    self.restart = None
                elif motion is None:
                    self._reinitialise(feats, frame_index, stamp_ns)
                return self.lose()
        self._accept(result, feats, frame_index, stamp_ns)
        return result

    def _odometry_motion(self, odometry: np.ndarray | None) -> np.ndarray | None:
        """Camera motion by odometry since the last frame not lost (``T_cur_prev``), if any.

        Measured from the last tracked frame, so that while lost the prediction follows the
        base however long it lasts. Only once the map is metric (floor found): odometry is in metres.
        """
        if odometry is None or self.odometry_tracked is None or not self.map.floor_aligned:
            return None
        return inv(odometry) @ self.odometry_tracked

    def _plausible(self, T_cw: np.ndarray, T_pred: np.ndarray, motion: np.ndarray | None) -> bool:
        """Whether a visual pose can be the robot's: a wheeled base keeps the camera at its mount
        height (once the map is metric), and odometry, when given, says where it went.

        A few wrong matches on a near-textureless view can make PnP agree on a pose metres off or
        up in the air; such a pose must not become the reference of the next frames.
        """
        c = self.config
        centre = inv(T_cw)[:3, 3]
        if motion is not None:
            off = float(np.linalg.norm(centre - inv(T_pred)[:3, 3]))
            return off <= c.odometry_gate_m + c.odometry_gate_ratio * float(np.linalg.norm(motion[:3, 3]))
        return not self.map.floor_aligned or abs(centre[2] - c.camera_height) <= c.max_height_error

    def lose(self) -> TrackResult:
        """Report the frame lost (no usable features, tracking failed, or an unexpected error)."""
        self.last_tracked = None
        if self.state != "initialising":
            self.state = "lost"
        if self.last is not None:
            # coast on the motion model for a while (a robot keeps moving), then give up on it
            self.last.lost_frames += 1
            if self.last.lost_frames > self.config.coast_frames:
                self.last.velocity = None
        return _empty(self.state)

    def _initialise(self, feats: Features, frame_index: int, stamp_ns: int) -> TrackResult:
        init = self.initializer
        tv = init.add(feats, frame_index, stamp_ns)
        if tv is None:
            return _empty("initialising")
        kf1 = self.backend.initialise(
            tv,
            (init.ref_frame, init.ref_stamp, init.ref),
            (frame_index, stamp_ns, feats),
            (self.odometry.get(init.ref_frame), self.odometry.get(frame_index)),
        )
        if kf1 is None:
            init.reset()
            return _empty("initialising")
        self.state = "tracking"
        self.last = _Last(kf1.id, np.eye(4), kf1.scale, None)
        self.last_kf_frame = frame_index
        with self.map.lock:
            kf0 = self.map.keyframes[min(self.map.keyframes)]
            self.trajectory.append((kf0.frame_index, kf0.stamp_ns, kf0.id, np.eye(4), kf0.scale))
            ids = kf1.point_ids.copy()
            T = kf1.T_cw.copy()
        self.trajectory.append((frame_index, stamp_ns, kf1.id, np.eye(4), kf1.scale))
        idx = np.flatnonzero(ids >= 0)
        return TrackResult("tracking", T, ids[idx], feats.xy[idx], idx, kf1.id)

    # ---- pose estimation ---------------------------------------------------------------
    def _predict(self, motion: np.ndarray | None = None) -> np.ndarray:
        with self.map.lock:
            T_last = relative_to(self.map, self.last.ref_kf, self.last.T_c_ref, self.last.ref_scale)
        if motion is not None:
            T = motion @ T_last
            if self.map.floor_aligned:  # the base drives on the floor: the camera stays at its mount height
                T[:3, 3] -= T[:3, :3] @ np.array([0.0, 0.0, self.config.camera_height - inv(T)[2, 3]])
            return T
        velocity = self._velocity()
        return T_last if velocity is None else self._coasted(velocity, T_last)

    def _coasted(self, velocity: np.ndarray, T_last: np.ndarray | None = None) -> np.ndarray:
        """The last tracked pose moved on by ``velocity`` for every frame since (this one included)."""
        if T_last is None:
            with self.map.lock:
                T_last = relative_to(self.map, self.last.ref_kf, self.last.T_c_ref, self.last.ref_scale)
        return np.linalg.matrix_power(velocity, self.last.lost_frames + 1) @ T_last

    def _velocity(self) -> np.ndarray | None:
        """The constant-velocity step, its translation scaled with the map around the last frame:
        a similarity applied since it was tracked (a floor fit) scaled the step too."""
        if self.last.velocity is None:
            return None
        with self.map.lock:
            scale = self.map.keyframes[self.last.ref_kf].scale / self.last.ref_scale
        velocity = self.last.velocity.copy()
        velocity[:3, 3] *= scale
        return velocity

    def _motion_prior(self, T_pred: np.ndarray, motion: np.ndarray | None) -> PosePrior | None:
        """The predicted pose as a soft prior: translation within a third of the per-frame step,
        rotation only loosely (a jerky base turns in steps)."""
        step = motion if motion is not None else self._velocity()
        if step is None:
            return None
        angle = float(np.linalg.norm(cv2.Rodrigues(step[:3, :3])[0]))
        c = self.config
        ratio, floor = (
            (c.odometry_trans_ratio, c.odometry_trans_min)
            if motion is not None
            else (c.prior_trans_ratio, c.prior_trans_min)
        )
        return PosePrior(
            0, T_pred, c.prior_rot_ratio * angle + c.prior_rot_min, ratio * float(np.linalg.norm(step[:3, 3])) + floor
        )

    def _local_points(self, ref_kf: int) -> PointSet:
        m = self.map
        with m.lock:
            ref = m.keyframes[ref_kf]
            recent = sorted(m.keyframes)[-3:]
            kfs = list(dict.fromkeys([ref_kf] + ref.best_covisible(self.config.local_keyframes) + recent))
            return PointSet.of(m, m.points_of(kfs))

    def _track_local_map(
        self,
        feats: Features,
        index: KeypointIndex,
        T_pred: np.ndarray,
        radius_px: float,
        min_tracked: int | None = None,
        prior: PosePrior | None = None,
        ref_kf: int | None = None,
    ) -> TrackResult | None:
        """Project the local map at ``T_pred``, estimate the pose, search again, refine.

        ``prior`` (the motion model) regularises the pose when few, distant points constrain it:
        without it a camera passing a textureless obstacle explains its motion by rotation and
        the map shrinks (scale drift).
        """
        c = self.config
        min_tracked = c.min_tracked if min_tracked is None else min_tracked
        points = self._local_points(self.last.ref_kf if ref_kf is None else ref_kf)
        if len(points.ids) < min_tracked:
            return None
        # first the points the last frame saw (ORB-SLAM's motion-model search): few, reliable,
        # so a wide window does not invite wrong matches; the whole local map if too few
        first = np.arange(len(points.ids))
        if prior is not None and self.last_tracked is not None:
            seen = np.flatnonzero(np.isin(points.ids, self.last_tracked))
            first = seen if len(seen) >= 30 else first
        p_idx, k_idx = self._search(points.subset(first), T_pred, index, radius_px)
        if len(p_idx) < 20:
            p_idx, k_idx = self._search(points.subset(first), T_pred, index, 2 * radius_px)
        p_idx = first[p_idx]
        if len(p_idx) < 15:
            return None
        T = self._pnp_ransac(points.pos[p_idx], feats.xy[k_idx], T_pred)
        if T is None:
            return None
        T, inl = self._refine(T, points.pos[p_idx], feats, k_idx, prior)
        if inl.sum() < 10:
            return None
        p_idx, k_idx = p_idx[inl], k_idx[inl]
        # guided search for everything else in view, with the refined pose
        taken = np.zeros(len(feats), bool)
        taken[k_idx] = True
        rest = np.ones(len(points.ids), bool)
        rest[p_idx] = False
        rest = np.flatnonzero(rest)
        p2, k2 = self._search(points.subset(rest), T, index, c.refine_radius_px, allowed=~taken)
        p_idx, k_idx = np.r_[p_idx, rest[p2]], np.r_[k_idx, k2]
        T, inl = self._refine(T, points.pos[p_idx], feats, k_idx, prior)
        p_idx, k_idx = p_idx[inl], k_idx[inl]
        if len(p_idx) < min_tracked:
            return None
        self._update_counters(points, T, points.ids[p_idx])
        return TrackResult("tracking", T, points.ids[p_idx], feats.xy[k_idx], k_idx)

    def _search(
        self,
        points: PointSet,
        T_cw: np.ndarray,
        index: KeypointIndex,
        radius_px: float,
        allowed: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        vis = visible_points(points, T_cw, self.K, self.map.scale_factor, self.map.n_levels)
        candidates = np.flatnonzero(vis.mask)
        q, t, _ = index.search(
            vis.uv, points.desc[candidates], radius_px * self.scale[vis.level], level=vis.level, allowed=allowed
        )
        return candidates[q], t

    def _pnp_ransac(self, X: np.ndarray, uv: np.ndarray, T_guess: np.ndarray | None) -> np.ndarray | None:
        kwargs = {}
        if T_guess is not None:
            rvec, _ = cv2.Rodrigues(T_guess[:3, :3])
            kwargs = dict(
                rvec=rvec.copy(),
                tvec=T_guess[:3, 3].reshape(3, 1).copy(),
                useExtrinsicGuess=True,
                flags=cv2.SOLVEPNP_ITERATIVE,
            )
        else:
            kwargs = dict(flags=cv2.SOLVEPNP_SQPNP)
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            X.astype(np.float64),
            uv.astype(np.float64),
            self.K,
            None,
            iterationsCount=100 if T_guess is not None else 300,
            reprojectionError=4.0,
            confidence=0.99,
            **kwargs,
        )
        if not ok or inliers is None or len(inliers) < 10:
            return None
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(rvec)[0]
        T[:3, 3] = tvec.ravel()
        return T

    def _refine(
        self, T: np.ndarray, X: np.ndarray, feats: Features, k_idx: np.ndarray, prior: PosePrior | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Robust pose-only bundle adjustment; returns the pose and the inlier mask. Once the map is
        metric the camera is held near its mount height, as keyframes are in BA: a local map placed
        a little wrong then cannot tilt the camera and walk it into the floor."""
        c = self.config
        height = (
            HeightPrior(c.camera_height, c.track_height_sigma)
            if self.map.floor_aligned and c.track_height_sigma > 0
            else None
        )
        return refine_pose(self.K, T, X, feats.xy[k_idx], 1.0 / self.scale[feats.octave[k_idx]], prior, height)

    def _update_counters(self, points: PointSet, T: np.ndarray, found: np.ndarray) -> None:
        vis = visible_points(points, T, self.K, self.map.scale_factor, self.map.n_levels)
        with self.map.lock:
            self.map.visible[points.ids[vis.mask]] += 1
            self.map.found[found] += 1

    # ---- relocalisation ----------------------------------------------------------------
    def _relocalise(
        self, feats: Features, index: KeypointIndex, stamp_ns: int, motion: np.ndarray | None = None
    ) -> TrackResult | None:
        c = self.config
        expected = None
        near = None
        reach = self._reach(stamp_ns)  # the map does not move during a frame: once per frame
        if self.last is not None:
            # the camera may not have moved far (a blank frame, a freeze, a burst of blur), or
            # odometry says where it went
            T_pred = self._predict(motion)
            near = self._track_local_map(feats, index, T_pred, 3 * c.search_radius_px, c.recover_min_inliers)
            if near is not None and not self._within(near.T_cw, reach):
                near = None
            expected = inv(T_pred)[:3, 3]
        if near is not None and near.tracked >= 0.5 * self.last.tracked:
            return near  # the view the camera had, or most of it
        # the wide window around the prediction also collects chance matches on faint, repeated
        # texture, enough for a pose near the prediction after the camera truly jumped (a cut):
        # a weak one stands unless place recognition explains clearly more of the image
        found = [
            r
            for r in (self._reloc_against(k, feats, index) for k in self._reloc_candidates(feats))
            if r and self._within(r.T_cw, reach)
        ]
        if near is not None and not any(r.tracked > 2 * near.tracked for r in found):
            return near
        if not found:
            return None
        best = max(found, key=lambda r: r.tracked)
        # identical posters on two walls make two places look alike: when another candidate is as
        # good and elsewhere, trust the one nearer where the camera was last seen
        rivals = [r for r in found if r.tracked >= 0.8 * best.tracked]
        if expected is not None and len(rivals) > 1:
            best = min(rivals, key=lambda r: float(np.linalg.norm(inv(r.T_cw)[:3, 3] - expected)))
        return best

    def _reach(self, stamp_ns: int) -> tuple[np.ndarray, float] | None:
        """Where the robot was last tracked and how far it can have driven since (``max_speed``);
        None while the rule is off or the map not yet metric.

        After a short loss, a view that looks like a known place somewhere else (repeated texture,
        features on occlusion edges) yields a consistent pose metres away; taken, it forks the map.
        A camera that truly jumped (a cut in the video) is relocalised once the time lost allows it.
        """
        c = self.config
        if c.max_speed <= 0 or not self.map.floor_aligned or not self.trajectory:
            return None
        _, last_stamp, ref_kf, T_c_ref, ref_scale = self.trajectory[-1]
        # a vehicle faster than max_speed (a car) reaches as far as twice its median speed over
        # the last second tracked
        recent = [r for r in self.trajectory[-60:] if last_stamp - r[1] <= 1e9]
        with self.map.lock:
            T_last = relative_to(self.map, ref_kf, T_c_ref, ref_scale)
            centres = np.array([inv(relative_to(self.map, *r[2:]))[:3, 3] for r in recent])
        dt = np.diff([r[1] for r in recent]) / 1e9
        steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
        speed = 2.0 * float(np.median(steps[dt > 0] / dt[dt > 0])) if (dt > 0).any() else 0.0
        return inv(T_last)[:3, 3], max(c.max_speed, speed) * (stamp_ns - last_stamp) / 1e9 + c.reach_margin_m

    def _within(self, T_cw: np.ndarray, reach: tuple[np.ndarray, float] | None) -> bool:
        """Whether a relocalised pose lies within ``reach`` (``_reach``); refusals are counted."""
        if reach is None or np.linalg.norm(inv(T_cw)[:3, 3] - reach[0]) <= reach[1]:
            return True
        self.out_of_reach += 1
        return False

    def _reloc_candidates(self, feats: Features) -> list[int]:
        m, backend = self.map, self.backend
        with m.lock:
            if backend.vocabulary is not None:
                bow = backend.vocabulary.bow(backend.vocabulary.words(feats.desc))
                return [k for _, k in backend.db.query(bow, max_results=5) if k in m.keyframes]
            return sorted(m.keyframes, reverse=True)[:10]

    def _reloc_against(self, kf_id: int, feats: Features, index: KeypointIndex) -> TrackResult | None:
        m = self.map
        with m.lock:
            kf = m.keyframes[kf_id]
            has = np.flatnonzero(kf.point_ids >= 0)
            has = has[~m.bad[kf.point_ids[has]]]
            pids = kf.point_ids[has].copy()
            X = m.pos[pids].copy()
            desc = kf.feats.desc[has]
        if len(pids) < 15:
            return None
        q, t = match_ratio(feats.desc, desc, ratio=0.75)
        if len(q) < 15:
            return None
        T = self._pnp_ransac(X[t], feats.xy[q], None)
        if T is None:
            return None
        T, inl = self._refine(T, X[t], feats, q)
        if inl.sum() < 10:
            return None
        return self._track_local_map(
            feats, index, T, self.config.refine_radius_px * 2, self.config.reloc_min_inliers, ref_kf=kf_id
        )

    # ---- bookkeeping -------------------------------------------------------------------
    def _accept(self, result: TrackResult, feats: Features, frame_index: int, stamp_ns: int) -> None:
        m = self.map
        relocalised = self.state == "lost"
        result.state = "relocalised" if relocalised else "tracking"
        with m.lock:
            ref_id = self._reference(result.point_ids)
            ref = m.keyframes[ref_id]
            T_c_ref = result.T_cw @ inv(ref.T_cw)
            prev = relative_to(m, self.last.ref_kf, self.last.T_c_ref, self.last.ref_scale)
            ref_scale = ref.scale
        velocity = None if relocalised else result.T_cw @ inv(prev)
        self.last = _Last(ref_id, T_c_ref, ref_scale, velocity, tracked=result.tracked)
        self.restart = None
        self.last_tracked = result.point_ids
        result.ref_kf = ref_id
        self.state = result.state
        self.trajectory.append((frame_index, stamp_ns, ref_id, T_c_ref, ref_scale))
        if relocalised:
            self.last_kf_frame = frame_index  # no keyframe right after relocalising (ORB-SLAM)
        elif self._need_keyframe(result, frame_index, ref_id):
            point_ids = np.full(len(feats), -1, np.int64)
            point_ids[result.kp_idx] = result.point_ids
            request = KeyframeRequest(
                frame_index,
                stamp_ns,
                feats,
                point_ids,
                ref_id,
                T_c_ref,
                ref_scale,
                self.odometry.get(frame_index),
                self._take_sightings(),
            )
            if self.config.wait_for_mapping > 0:
                self.pending_keyframe = request
            self.backend.submit(request)
            self.last_kf_frame, self.last_kf_centre = frame_index, inv(result.T_cw)[:3, 3]

    def _dead_reckoning_keyframe(
        self, feats: Features, frame_index: int, stamp_ns: int, motion: np.ndarray | None
    ) -> None:
        """While lost, map the new view from where odometry, or else the coasting motion model,
        puts the camera.

        Relocalisation needs a map of what the camera sees; past a close textureless surface the
        robot drives into views the map never had. A keyframe every ``odometry_kf_m`` of driving,
        placed by dead reckoning, lets the back end triangulate those views (against the previous
        keyframe), and tracking resumes on them. Without odometry (``coast_keyframes``, opt-in:
        threaded runs broke more often with it, docs/slam.md) only while the motion model coasts
        (``coast_frames``, half a second; a wheeled base keeps its speed and turn that long: T
        seed 1, 0.0122 m and 0.47-0.49 deg every frame across its partition), and one keyframe
        per loss: its points must then match keyframes placed while tracking, whose epipolar
        bands a wrong guess misses. A chain of them would map a view no tracked keyframe saw,
        such as a camera carried off elsewhere, at the wrong place.
        """
        c = self.config
        coasting = c.coast_keyframes and not self.last.coasted_keyframe and self._velocity() is not None
        if (motion is None and not coasting) or not self.map.floor_aligned or self.backend.queued() >= c.kf_max_queued:
            return
        T_cw = self._predict(motion)
        centre = inv(T_cw)[:3, 3]
        if (
            frame_index - self.last_kf_frame < c.kf_min_frames
            or np.linalg.norm(centre - self.last_kf_centre) < c.odometry_kf_m
        ):
            return
        with self.map.lock:
            ref = self.map.keyframes[self.last.ref_kf]
            T_c_ref, ref_scale = T_cw @ inv(ref.T_cw), ref.scale
        self.backend.submit(
            KeyframeRequest(
                frame_index,
                stamp_ns,
                feats,
                np.full(len(feats), -1, np.int64),
                self.last.ref_kf,
                T_c_ref,
                ref_scale,
                self.odometry.get(frame_index),
                self._take_sightings(),
            )
        )
        self.last_kf_frame, self.last_kf_centre = frame_index, centre
        self.last.coasted_keyframe = motion is None

    def _reinitialise(self, feats: Features, frame_index: int, stamp_ns: int) -> None:
        """While lost without odometry, start a new part of the map from two views of what the
        camera sees now (``reinitialise``), placed where dead reckoning puts the first of them.

        Past a close textureless surface the camera sees views the map has only from afar, or not
        at all; a relocalisation there fits the few far points it finds to a wrong pose and forks
        the map (T seed 1, docs/slam.md). A new part shares no point with the rest, so a wrong
        placement stays its own until loop closing, with its stricter checks, joins them. It is
        placed by the camera's mean step before the loss (``_mean_step``).
        """
        c = self.config
        if (
            not c.reinitialise
            or not self.map.floor_aligned
            or self.last is None
            or (self.restart is not None and self.restart.request is not None)
        ):
            return
        if self.restart is None:
            velocity = self._mean_step()
            if velocity is None:  # no step to place it by
                return
            self.restart = _Restart(Initializer(self.K, c.init), velocity=velocity)
        r = self.restart
        tv = r.initializer.add(feats, frame_index, stamp_ns)
        if r.initializer.ref_frame == frame_index:  # (re)started on this frame: where is it?
            T_cw = self._coasted(r.velocity)
            with self.map.lock:
                ref = self.map.keyframes[self.last.ref_kf]
                r.placed = (ref.id, T_cw @ inv(ref.T_cw), ref.scale)
        if tv is None:
            return
        init = r.initializer
        baseline = float(np.linalg.norm(r.velocity[:3, 3])) * (frame_index - init.ref_frame)
        r.request = RestartRequest(
            tv, (init.ref_frame, init.ref_stamp, init.ref), (frame_index, stamp_ns, feats), *r.placed, baseline
        )
        self.backend.submit(r.request)

    def _mean_step(self) -> np.ndarray | None:
        """The camera's mean step per frame (``T_cur_prev``) between two keyframes before the loss:
        the newest at least ``restart_skip_frames`` before the last frame tracked, and the newest
        ``restart_step_frames`` before that one.

        Keyframes, not tracked frames: approaching a close surface the tracked steps shrink to a
        fifth of the true ones before tracking is lost (T seed 1: the far points explain the
        motion as a turn); bundle adjustment has held the keyframes before that at the map's
        metric scale (the floor prior).
        """
        c = self.config
        if not self.trajectory:
            return None
        last_frame = self.trajectory[-1][0]
        with self.map.lock:
            kfs = sorted(
                (kf for kf in self.map.keyframes.values() if kf.frame_index <= last_frame - c.restart_skip_frames),
                key=lambda kf: kf.frame_index,
            )
            if not kfs:
                return None
            newer = kfs[-1]
            older = next(
                (kf for kf in reversed(kfs) if newer.frame_index - kf.frame_index >= c.restart_step_frames), kfs[0]
            )
            D = newer.T_cw @ inv(older.T_cw)
        n = newer.frame_index - older.frame_index
        if n <= 0:
            return None
        step = np.eye(4)
        step[:3, :3] = Rotation.from_rotvec(Rotation.from_matrix(D[:3, :3]).as_rotvec() / n).as_matrix()
        step[:3, 3] = D[:3, 3] / n
        return step

    def _adopt_restart(self, frame_index: int) -> None:
        """Once the back end has mapped a restart, track on from its second keyframe, predicting
        the frames since by the mean step it was placed with (the relocalisation attempt that
        follows, a projection search from the prediction, then finds the new points). A restart
        still in the back end when the camera relocalises is mapped all the same, and stays apart."""
        r = self.restart
        if r is None or r.request is None or not r.request.done.is_set():
            return
        kf = r.request.keyframe
        self.restart = None
        if kf is None:
            return
        with self.map.lock:
            scale = kf.scale
        self.last = _Last(kf.id, np.eye(4), scale, r.velocity, lost_frames=frame_index - kf.frame_index - 1)
        self.last_tracked = None
        self._reanchor_last()

    def _reanchor_last(self) -> None:
        """Hold the last pose relative to a keyframe still in the map (the back end culls keyframes
        between frames, ``Map.reanchor``)."""
        last = self.last
        if last is not None:
            with self.map.lock:
                last.ref_kf, last.T_c_ref, last.ref_scale = self.map.reanchor(last.ref_kf, last.T_c_ref, last.ref_scale)

    def _take_sightings(self) -> list[Sighting]:
        out, self.sightings = self.sightings, []
        return out

    def _reference(self, pids: np.ndarray) -> int:
        """The keyframe sharing the most points with this frame (ORB-SLAM's reference keyframe)."""
        counts = Counter(chain.from_iterable(self.map.obs[pid] for pid in pids.tolist()))
        return max(counts, key=counts.__getitem__) if counts else self.last.ref_kf

    def _need_keyframe(self, result: TrackResult, frame_index: int, ref_id: int) -> bool:
        """ORB-SLAM's rule: tracking a clearly smaller share of the reference's points, and either
        enough frames passed or the back end is idle (when it is busy, only if tracking is thin);
        never more than a few waiting in the back end's queue (ORB-SLAM waits for fewer than 3)."""
        c = self.config
        since = frame_index - self.last_kf_frame
        with self.map.lock:
            ref = self.map.keyframes[ref_id]
            ids = ref.point_ids[ref.point_ids >= 0]
            min_obs = 3 if len(self.map.keyframes) > 2 else 2
            seen = [len(self.map.obs[p]) for p in ids[~self.map.bad[ids]].tolist()]
            ref_points = sum(n >= min_obs for n in seen)
            if ref_points < c.min_tracked:  # a reference this young (placed while lost): all its points count
                ref_points = len(seen)
        if result.tracked >= c.kf_tracked_ratio * ref_points:
            return False
        if self.backend.queued() >= c.kf_max_queued:
            return False  # a back end this far behind maps stale keyframes: let it catch up
        if since >= c.kf_max_frames:
            return True
        if since < c.kf_min_frames:
            return False
        return not self.backend.busy() or result.tracked < 0.5 * ref_points


def _empty(state: str) -> TrackResult:
    return TrackResult(state, None, np.zeros(0, np.int64), np.zeros((0, 2), np.float32), np.zeros(0, np.int64))
