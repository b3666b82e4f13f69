"""The back end: everything that changes the map, in its own thread, off the tracking path.

Per keyframe from the tracker: insert it, cull young points, triangulate, fuse, local BA (solved
without the map lock), then place recognition and loop closing, and every few keyframes a floor
re-fit. It reports through ``emit(port, message, stamp_ns)``: the keyframe, the incremental
map-point update and, after any global change, a pose-graph update with a new map version.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable, Generator
from dataclasses import dataclass, field

import numpy as np

from operators.geometry import inv, pose_in_transformed_world, sim3_scale, umeyama
from operators.messages import Keyframe, MapPoints, PoseGraphUpdate
from operators.slam.bundle import FloorPrior, HeightPrior, Observations, bundle_adjust
from operators.slam.config import SlamConfig
from operators.slam.features import Features
from operators.slam.floor import Plane, camera_up, fit_floor, floor_alignment, floor_layer, level_alignment
from operators.slam.initializer import TwoViewMap
from operators.slam.loop import LoopCloser
from operators.slam.map import KeyFrame, Map
from operators.slam.mapping import (
    BAProblem,
    Changes,
    collect,
    cull_keyframes,
    cull_recent_points,
    fuse_neighbours,
    insert_keyframe,
    odometry_edges,
    triangulate_new_points,
    write_back,
)
from operators.slam.people import cylinders, inside
from operators.slam.vocabulary import Database, Vocabulary

log = logging.getLogger("trailflow.slam")

Emit = Callable[[str, object, int], None]
# people seen in a tracked frame: its reference keyframe, pose relative to it and that keyframe's
# scale then (``relative_to``), and their (N, 4) foot and head pixels
Sighting = tuple[int, np.ndarray, float, np.ndarray]


@dataclass
class KeyframeRequest:
    """A frame the tracker wants as a keyframe; its pose is relative to a reference keyframe so that
    map corrections made while it waits in the queue still apply to it."""

    frame_index: int
    stamp_ns: int
    feats: Features
    point_ids: np.ndarray
    ref_kf: int
    T_c_ref: np.ndarray
    ref_scale: float
    odometry: np.ndarray | None = None  # T_odom_cam by wheel odometry, if wired
    sightings: list[Sighting] = field(default_factory=list)  # people in the frames tracked since the last request
    mapped: threading.Event = field(default_factory=threading.Event)  # set once mapped (not its loop's correction)


@dataclass
class RestartRequest:
    """A two-view map the tracker found while lost, to start a new part of the map where dead
    reckoning puts its reference camera (``Tracker._reinitialise``). The back end fills in
    ``keyframe`` (the second of the two) once it is mapped, or leaves it None if BA refuses it."""

    tv: TwoViewMap
    ref: tuple[int, int, Features]  # frame index, stamp, features
    cur: tuple[int, int, Features]
    # the reference camera's pose by dead reckoning, relative to the last keyframe tracked
    # (``relative_to``: map corrections made while it waits apply to it)
    from_kf: int
    T_c_from: np.ndarray
    from_scale: float
    baseline_m: float  # how far dead reckoning says the camera moved between the two frames
    done: threading.Event = field(default_factory=threading.Event)
    keyframe: KeyFrame | None = None


@dataclass
class BackendStats:
    keyframes: int = 0
    keyframe_s: list[float] = field(default_factory=list)
    ba_s: list[float] = field(default_factory=list)
    loop_s: list[float] = field(default_factory=list)
    global_ba_s: list[float] = field(default_factory=list)
    floor_points: list[int] = field(default_factory=list)  # floor-prior points of each local BA
    loops: list[dict] = field(default_factory=list)
    floor_fits: int = 0
    people_sightings: int = 0  # people seen in tracked frames ...
    people_bodies: int = 0  # ... of them usable (feet on the floor, a plausible height), at the last cull
    people_culled: int = 0  # map points removed for lying inside a person's body
    culled_keyframes: int = 0  # keyframes removed as redundant
    trainings: int = 0  # vocabularies trained (the first, then each retraining)
    restarts: list[dict] = field(default_factory=list)  # new parts of the map started while lost


def relative_to(m: Map, ref_id: int, T_c_ref: np.ndarray, ref_scale: float) -> np.ndarray:
    """A camera pose held relative to a keyframe, in the map as it is now (see ``KeyFrame.scale``;
    a removed keyframe's poses follow the one kept for it, ``Map.reanchor``)."""
    ref_id, T_c_ref, ref_scale = m.reanchor(ref_id, T_c_ref, ref_scale)
    ref = m.keyframes[ref_id]
    T = T_c_ref.copy()
    T[:3, 3] *= ref.scale / ref_scale
    return T @ ref.T_cw


def _centres(T_cw: np.ndarray) -> np.ndarray:
    return np.array([inv(T)[:3, 3] for T in T_cw])


class Backend:
    def __init__(
        self,
        m: Map,
        K: np.ndarray,
        config: SlamConfig,
        emit: Emit,
        synchronous: bool = False,
        before_loop: Callable[[], None] | None = None,
    ):
        self.map, self.K, self.config, self.emit = m, K, config, emit
        self.before_loop = before_loop
        self.synchronous = synchronous
        self.changes = Changes()
        self.db = Database()
        self.vocabulary: Vocabulary | None = None
        self.next_training = config.vocabulary_first
        # a retraining in progress, threaded: advanced only while no keyframe waits (the keyframes
        # it trains on, and its steps)
        self._training: tuple[list[int], Generator] | None = None
        self.loop_closer = LoopCloser(m, K, self.db, config)
        self.recent: list[int] = []
        self.sightings: list[Sighting] = []
        self.kfs_since_floor = 0
        self.floor_support = 0  # inliers of the plane the map is aligned to
        # the floor measured in images (MonoSlam._image_floor): (reference keyframe, the first
        # frame's pose relative to it and its scale then, floor normal in that camera, distance)
        self.image_floors: list[tuple[int, np.ndarray, float, np.ndarray, float]] = []
        self.floor_from_images = False  # the map's scale comes from them (no floor among the points)
        self.stats = BackendStats()
        self._queue: queue.Queue[KeyframeRequest | RestartRequest | None] = queue.Queue()
        self._thread: threading.Thread | None = None
        self._busy = threading.Event()
        self.error: BaseException | None = None

    # ---- lifecycle ---------------------------------------------------------------------
    def start(self) -> None:
        if not self.synchronous and self._thread is None:
            self._thread = threading.Thread(target=self._run, name="slam-backend", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join()
            self._thread = None

    def flush(self) -> None:
        """Wait until every submitted keyframe is processed."""
        if self._thread is not None:
            self._queue.join()

    def busy(self) -> bool:
        return self._busy.is_set() or not self._queue.empty()

    def queued(self) -> int:
        """Keyframes submitted and not yet being processed."""
        return self._queue.qsize()

    def submit(self, request: KeyframeRequest | RestartRequest) -> None:
        if self._thread is None:
            self._handle(request)
        else:
            self._queue.put(request)

    def _handle(self, request: KeyframeRequest | RestartRequest) -> None:
        if isinstance(request, RestartRequest):
            try:
                self._restart(request)
            finally:
                request.done.set()
        else:
            try:
                self._process(request)
            finally:
                request.mapped.set()

    def _run(self) -> None:
        while True:
            if self._training is not None and self._queue.empty():
                self._advance_training()
                continue
            request = self._queue.get()
            try:
                if request is None:
                    return
                self._busy.set()
                self._handle(request)
            except Exception as exc:  # the map is left as it was; tracking goes on
                log.exception("back end failed on a keyframe")
                self.error = exc
            finally:
                self._busy.clear()
                self._queue.task_done()

    # ---- the map's first two keyframes -------------------------------------------------
    def initialise(
        self,
        tv: TwoViewMap,
        ref: tuple[int, int, Features],
        cur: tuple[int, int, Features],
        odometry: tuple[np.ndarray | None, np.ndarray | None] = (None, None),
    ) -> KeyFrame | None:
        """Build the map from a two-view reconstruction; None if BA leaves too few good points.
        ``odometry``: the two frames' ``T_odom_cam``, if wired.

        Called by the tracker (the back end has nothing to do before a map exists).
        """
        two_view = self._two_view(tv, ref[2], cur[2])
        if two_view is None:
            return None
        T_cur_ref, X, good = two_view
        depth = float(np.median(X[:, 2]))
        T_cur_ref[:3, 3] /= depth
        m, c = self.map, self.config
        with m.moving():
            kf0, kf1 = self._add_two_views(tv, good, ref, cur, np.eye(4), T_cur_ref, X / depth)
            kf0.odometry, kf1.odometry = odometry
            if not self._fit_floor(initial=True):
                self._align(level_alignment(kf0.T_wc, 1.0, c.camera_height, c.camera_tilt_deg))
                log.warning("floor not visible at initialisation: provisional level frame, scale from depth")
        for kf in (kf0, kf1):
            self._emit_keyframe(kf)
        self._emit_points(kf1.stamp_ns)
        return kf1

    def _two_view(
        self, tv: TwoViewMap, ref: Features, cur: Features
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """BA of a two-view reconstruction: (T_cur_ref, the good points in the reference camera,
        which of ``tv``'s points they are), or None if too few are good."""
        poses = np.array([np.eye(4), tv.T_cur_ref])
        n = len(tv.points)
        inv_scale = 1.0 / self.map.scale_factor ** np.arange(self.map.n_levels)
        obs = Observations(
            np.r_[np.zeros(n, int), np.ones(n, int)],
            np.r_[np.arange(n), np.arange(n)],
            np.r_[ref.xy[tv.ref_idx], cur.xy[tv.cur_idx]].astype(np.float64),
            np.r_[inv_scale[ref.octave[tv.ref_idx]], inv_scale[cur.octave[tv.cur_idx]]],
        )
        poses, X, inliers = bundle_adjust(self.K, poses, np.array([True, False]), tv.points, obs, iterations=(10, 10))
        good = inliers[:n] & inliers[n:]
        if good.sum() < tv.min_points:
            return None
        return poses[1], X[good], good

    def _add_two_views(
        self,
        tv: TwoViewMap,
        good: np.ndarray,
        ref: tuple[int, int, Features],
        cur: tuple[int, int, Features],
        T_ref_cw: np.ndarray,
        T_cur_ref: np.ndarray,
        X_ref: np.ndarray,
    ) -> tuple[KeyFrame, KeyFrame]:
        """The two keyframes and their points (``X_ref``, in the reference camera) in the map; call
        with the map moving."""
        m = self.map
        T_wc = inv(T_ref_cw)
        kf0 = m.new_keyframe(ref[0], ref[1], T_ref_cw, ref[2], np.full(len(ref[2]), -1, np.int64))
        kf1 = m.new_keyframe(cur[0], cur[1], T_cur_ref @ T_ref_cw, cur[2], np.full(len(cur[2]), -1, np.int64))
        ids = m.add_points(
            X_ref @ T_wc[:3, :3].T + T_wc[:3, 3],
            [[(kf0, int(a)), (kf1, int(b))] for a, b in zip(tv.ref_idx[good], tv.cur_idx[good])],
        )
        self.recent += [int(p) for p in ids]
        m.update_connections(kf0)
        m.update_connections(kf1)
        self.changes.moved.update(int(p) for p in ids)
        return kf0, kf1

    # ---- a new part of the map, started while lost -----------------------------------
    def _restart(self, request: RestartRequest) -> None:
        """Map a two-view reconstruction made while lost as a part of the map of its own, placed
        where dead reckoning puts its reference camera, at the metric scale of dead reckoning's
        baseline. (Its floor points, with the camera at the mount height, put the scale 0.5-1.9
        times off on T: a pair of views a few centimetres apart places its lowest points badly.)

        It shares no point with the rest, so nothing of a wrong placement spreads into the map
        built so far; loop closing joins the two when it recognises a place of the rest, as it
        closes any loop, and the pose graph then moves this part as a whole (ORB-SLAM3 starts a
        new map in its atlas and merges it the same way).
        """
        two_view = self._two_view(request.tv, request.ref[2], request.cur[2])
        if two_view is None:
            return
        T_cur_ref, X, good = two_view
        m = self.map
        with m.lock:
            if m.live_keyframe(request.from_kf) < 0:
                return
            T_ref_cw = relative_to(m, request.from_kf, request.T_c_from, request.from_scale)
        s = request.baseline_m / max(float(np.linalg.norm(T_cur_ref[:3, 3])), 1e-9)  # metres per unit
        T_cur_ref[:3, 3] *= s
        with m.moving():
            kf0, kf1 = self._add_two_views(request.tv, good, request.ref, request.cur, T_ref_cw, T_cur_ref, s * X)
        for kf in (kf0, kf1):
            self._quantise(kf)
            self._emit_keyframe(kf)
        self._emit_points(kf1.stamp_ns)
        self.stats.restarts.append(
            {
                "frame_index": kf0.frame_index,
                "keyframes": [kf0.id, kf1.id],
                "points": int(good.sum()),
                "baseline_m": request.baseline_m,
            }
        )
        request.keyframe = kf1

    # ---- one keyframe ------------------------------------------------------------------
    def _process(self, request: KeyframeRequest) -> None:
        """Map one keyframe. Only this thread changes the map: it reads freely and locks to write."""
        t0 = time.perf_counter()
        m, K, c = self.map, self.K, self.config
        with m.lock:
            if m.live_keyframe(request.ref_kf) < 0:
                return
            T_cw = relative_to(m, request.ref_kf, request.T_c_ref, request.ref_scale)
            kf = m.new_keyframe(request.frame_index, request.stamp_ns, T_cw, request.feats, request.point_ids)
            kf.odometry = request.odometry
        insert_keyframe(m, kf, self.changes)
        self._quantise(kf)
        self.sightings += request.sightings
        self.stats.people_sightings += sum(len(px) for *_, px in request.sightings)
        self.recent = cull_recent_points(m, self.recent, kf, self.changes)
        self.recent += triangulate_new_points(m, kf, K, c, self.changes)
        self._cull_people()
        fuse_neighbours(m, kf, K, self.changes)
        problem = collect(m, [kf.id] + kf.best_covisible(c.ba_window - 1), c.ba_fixed)
        if problem is not None:
            t_ba = time.perf_counter()
            floor = self._floor_prior(problem)
            self.stats.floor_points.append(0 if floor is None else len(floor.points))
            poses, points, _ = bundle_adjust(
                K,
                problem.poses,
                problem.fixed,
                problem.points,
                problem.obs,
                height=self._height_prior(),
                iterations=c.ba_iterations,
                relative=odometry_edges(m, problem.kf_ids, c),
                floor=floor,
            )
            self.stats.ba_s.append(time.perf_counter() - t_ba)
            write_back(m, problem, poses, points, K, self.changes)
        self._cull_keyframes(kf)
        self.stats.keyframes += 1
        self._emit_keyframe(kf)
        self._emit_points(kf.stamp_ns)
        self._maybe_train()
        t_loop = time.perf_counter()
        loop = self.loop_closer.detect(kf)
        if loop is not None:
            request.mapped.set()  # a tracker waiting for it (wait_for_mapping) goes on while the loop is closed
            if self.before_loop is not None:
                self.before_loop()
            self.loop_closer.correct(loop, self.changes, self._centre_height())
            self.stats.loops.append(
                {
                    "query_kf": kf.id,
                    "match_kf": loop.match.id,
                    "frame_index": kf.frame_index,
                    "keyframes": len(m.keyframes),
                }
            )
            self.stats.loop_s.append(time.perf_counter() - t_loop)
            log.info("loop closed: keyframe %d with %d", kf.id, loop.match.id)
            if c.global_ba:
                self._global_ba()
            # no floor re-fit forced here: global BA with the height prior leaves the map metric,
            # and a re-fit on the freshly moved points rescaled it by 1-2 % (measured on I)
        self.kfs_since_floor += 1
        # a young map changes most: re-fit every other keyframe until it has ten
        due = 2 if len(m.keyframes) < 10 else c.floor_refit_every
        refit = False
        if self.kfs_since_floor >= due:
            self.kfs_since_floor = 0
            refit = self._fit_floor(initial=False)
        # a re-fit due with a loop goes into the loop's event: downstream re-projects once, onto
        # the poses the map keeps (T seed 1: the re-fit after its loop moved keyframes 0.17 m)
        if loop is not None:
            self._emit_pose_graph("loop_closure", kf.stamp_ns)
        elif refit:
            self._emit_pose_graph("floor", kf.stamp_ns)
        self.stats.keyframe_s.append(time.perf_counter() - t0)

    def _cull_keyframes(self, kf: KeyFrame) -> None:
        """Remove the keyframes the new one made redundant (``mapping.cull_keyframes``) from the
        map and the place-recognition database."""
        culled = cull_keyframes(self.map, kf, self.config, self.changes)
        with self.map.lock:
            for k in culled:
                self.db.remove(k)
        self.stats.culled_keyframes += len(culled)

    def _cull_people(self) -> None:
        """Remove map points inside the body of any person seen so far (new points and old, against
        new people and old; all in the map's current geometry, so corrections move the people too)."""
        m, c = self.map, self.config.people
        if not c.enabled or not m.floor_aligned or not self.sightings:
            return
        T_wc = np.array([inv(relative_to(m, ref, T, s)) for ref, T, s, _ in self.sightings])
        pixels = [px for *_, px in self.sightings]
        bodies = cylinders(self.K, np.repeat(T_wc, [len(px) for px in pixels], axis=0), np.concatenate(pixels), c)
        self.stats.people_bodies = len(bodies)
        live = m.live_points()
        hit = live[inside(m.pos[live], bodies, c)]
        with m.lock:
            for pid in hit:
                m.set_bad(int(pid))
                self.changes.removed.add(int(pid))
        self.stats.people_culled += len(hit)

    def _height_prior(self) -> HeightPrior | None:
        h = self._centre_height()
        return HeightPrior(h, self.config.height_sigma) if h is not None else None

    def _floor_prior(self, problem: BAProblem) -> FloorPrior | None:
        """The problem's floor points (its lowest layer) held at z = 0, once the map is floor-aligned."""
        c = self.config
        if not self.map.floor_aligned or c.floor_sigma <= 0:
            return None
        camera_z = float(np.median(np.array([inv(T)[2, 3] for T in problem.poses])))
        members = np.flatnonzero(floor_layer(problem.points[:, 2], camera_z, c.floor_band, c.floor_min_points))
        return FloorPrior(members, c.floor_sigma) if len(members) else None

    def _centre_height(self) -> float | None:
        if self.map.floor_aligned and self.config.height_sigma > 0:
            return self.config.camera_height
        return None

    def _global_ba(self) -> None:
        m, K, c = self.map, self.K, self.config
        t0 = time.perf_counter()
        # keyframes 0 and 1 fix the scale gauge by their baseline unless the floor prior holds it
        floor_scale = not c.global_ba_fix_pair and m.floor_aligned and c.floor_sigma > 0
        problem = collect(m, sorted(m.keyframes), 0, min_fixed=1 if floor_scale else 2)
        if problem is None:
            return
        odometry = odometry_edges(m, problem.kf_ids, c)
        poses, points, _ = bundle_adjust(
            K,
            problem.poses,
            problem.fixed,
            problem.points,
            problem.obs,
            height=self._height_prior(),
            iterations=c.global_ba_iterations,
            relative=odometry,
            floor=self._floor_prior(problem),
        )
        write_back(m, problem, poses, points, K, self.changes)
        if m.floor_aligned and not odometry:  # wheel odometry measures the scale: BA's is kept
            self._keep_scale(problem.poses, poses)
        self.stats.global_ba_s.append(time.perf_counter() - t0)

    def _keep_scale(self, before: np.ndarray, after: np.ndarray) -> None:
        """Undo the change of scale a global BA made to a metric map (about the world origin, on the
        floor): the camera height gave the scale and the loop's SE(3) graph kept it; global BA
        refines the shape. Its own scale gauge, the first pair's short baseline or floor points a
        few millimetres off z = 0, rescaled the whole map by up to 1 % (sim I seed 3), which undid
        the loop's gain on the frames before it."""
        _, _, s = umeyama(_centres(after), _centres(before), with_scale=True)
        if np.isfinite(s) and s > 0:
            with self.map.moving():
                self._align(np.diag([s, s, s, 1.0]))

    # ---- floor and world frame ---------------------------------------------------------
    def _fit_floor(self, initial: bool) -> bool:
        """Fit the floor and re-align the map to it if needed; True if the map moved."""
        m, c = self.map, self.config
        live = m.live_points()
        kf0 = m.keyframes[min(m.keyframes)]
        centres = np.array([f.center for f in m.keyframes.values()])
        up = camera_up(kf0.T_wc, c.camera_tilt_deg) if initial else np.array([0.0, 0.0, 1.0])
        plane = fit_floor(m.pos[live], centres, up, seed=c.seed, config=c.floor)
        from_images = plane is None and (not m.floor_aligned or self.floor_from_images)
        if from_images:
            plane = self._image_plane()
        if plane is None:
            log.debug("no floor among %d points", len(live))
            return False
        S = floor_alignment(plane, kf0.T_wc, c.camera_height, centres)
        if not initial:
            angle = np.arccos(np.clip((np.trace(S[:3, :3] / sim3_scale(S)) - 1) / 2, -1, 1))
            change = max(abs(sim3_scale(S) - 1.0), angle, np.linalg.norm(S[:3, 3]))
            log.debug("floor re-fit: %d inliers, change %.4f", plane.inliers, change)
            if change < c.floor_min_change:
                return False
            if m.floor_aligned and change > c.floor_max_jump and plane.inliers < 2 * self.floor_support:
                # a plane that moves an aligned map this much must be far better supported than
                # the one it replaces (a few dozen points on a table edge are not a floor)
                log.info(
                    "floor re-fit rejected: change %.3f on %d points (current floor: %d)",
                    change,
                    plane.inliers,
                    self.floor_support,
                )
                return False
        source = "image pairs" if from_images else "points"
        log.info("floor fitted on %d %s: scale x%.4f", plane.inliers, source, sim3_scale(S))
        with m.moving():
            self._align(S)
            m.floor_aligned = True
        self.floor_support = 0 if from_images else plane.inliers  # any floor among points replaces it
        self.floor_from_images = from_images
        self.stats.floor_fits += 1
        return True

    def _image_plane(self) -> Plane | None:
        """The floor of the last ``image_floor_pairs`` image measurements, in the map as it is now:
        their mean normal, and the offset putting each first camera its distance above it (median)."""
        m, c = self.map, self.config
        rows = [r for r in self.image_floors[-c.image_floor_pairs :] if r[0] in m.keyframes]
        if len(rows) < c.image_floor_min_pairs:
            return None
        ups, heights = [], []
        for ref, T_c_ref, ref_scale, normal, distance in rows:
            T_cw = relative_to(m, ref, T_c_ref, ref_scale)
            up = -(T_cw[:3, :3].T @ normal)
            ups.append(up)
            heights.append((distance * m.keyframes[ref].scale / ref_scale, inv(T_cw)[:3, 3]))
        up = np.mean(ups, axis=0)
        up /= np.linalg.norm(up)
        offset = float(np.median([h - up @ centre for h, centre in heights]))
        return Plane(up, offset, len(rows))

    def add_image_floor(self, row: tuple[int, np.ndarray, float, np.ndarray, float]) -> None:
        with self.map.lock:
            self.image_floors.append(row)

    def _align(self, S: np.ndarray) -> None:
        """Move the whole map by the similarity ``S`` (world -> new world)."""
        m = self.map
        s = sim3_scale(S)
        for kf in m.keyframes.values():
            kf.T_cw = pose_in_transformed_world(kf.T_cw, S)
            kf.scale *= s
        live = m.live_points()
        m.pos[live] = m.pos[live] @ S[:3, :3].T + S[:3, 3]
        m.max_dist[live] *= s
        m.min_dist[live] *= s
        m.normal[live] = m.normal[live] @ (S[:3, :3] / s).T
        self.changes.moved.update(int(p) for p in live)

    # ---- place recognition -------------------------------------------------------------
    def _quantise(self, kf: KeyFrame, words: np.ndarray | None = None) -> None:
        if self.vocabulary is not None:
            words = self.vocabulary.words(kf.feats.desc) if words is None else words
            bow = self.vocabulary.bow(words)
            with self.map.lock:  # the tracker queries the database to relocalise
                kf.bow = bow
                self.db.add(kf.id, bow)

    def _maybe_train(self) -> None:
        """(Re)train the vocabulary when the map has doubled, then re-quantise every keyframe.

        Inline at once; threaded in the thread's idle time, a step of about 0.1 s at a time, so
        that keyframes are never held behind it (a whole training took 0.8 s at 64 keyframes,
        just before T's partition: docs/slam.md)."""
        m, c = self.map, self.config
        n = len(m.keyframes)
        if n < self.next_training or n > c.vocabulary_last or self._training is not None:
            return
        self.next_training = 2 * n
        ids = list(m.keyframes)
        self._training = (
            ids,
            Vocabulary.training([m.keyframes[k].feats.desc for k in ids], c.vocabulary_words, seed=c.seed),
        )
        if self._thread is None:
            while self._training is not None:
                self._advance_training()

    def _advance_training(self) -> None:
        """One step of the training in progress; at its end, the new vocabulary replaces the old."""
        ids, steps = self._training
        try:
            next(steps)
            return
        except StopIteration as done:
            vocabulary, words = done.value
        except Exception as exc:  # the old vocabulary stays
            log.exception("vocabulary training failed")
            self.error = exc
            self._training = None
            return
        self._training = None
        m = self.map
        trained = dict(zip(ids, words))
        with m.lock:
            self.vocabulary = vocabulary
            self.db.clear()
        for kf in list(m.keyframes.values()):
            self._quantise(kf, trained.get(kf.id))
        self.stats.trainings += 1

    # ---- outputs -----------------------------------------------------------------------
    def _emit_keyframe(self, kf: KeyFrame) -> None:
        m = self.map
        with m.lock:
            ids = kf.point_ids.copy()
            ids[ids >= 0] = np.where(m.bad[ids[ids >= 0]], -1, ids[ids >= 0])
            ids = m.ids(ids)
            msg = Keyframe(
                keyframe_id=kf.id,
                frame_index=kf.frame_index,
                T_world_cam=inv(kf.T_cw),
                keypoints=kf.feats.xy.copy(),
                point_ids=ids,
                map_version=m.version,
            )
        self.emit("keyframes", msg, kf.stamp_ns)

    def _emit_points(self, stamp_ns: int) -> None:
        m = self.map
        with m.lock:
            moved, removed, removed_kfs = self.changes.take()
            ids = np.array(sorted(p for p in moved if not m.bad[p]), np.int64)
            removed_ids = np.array(sorted(removed | {p for p in moved if m.bad[p]}), np.int64)
            msg = MapPoints(
                map_version=m.version,
                ids=m.ids(ids),
                positions=m.pos[ids].copy(),
                observations=np.array([len(m.obs[p]) for p in ids], np.int32),
                removed_ids=m.ids(removed_ids),
                removed_keyframes=np.array(list(removed_kfs), np.int64),
                kept_keyframes=np.array([m.live_keyframe(k) for k in removed_kfs], np.int64),
            )
        if len(ids) or len(removed_ids) or removed_kfs:
            self.emit("map_points", msg, stamp_ns)

    def _emit_pose_graph(self, reason: str, stamp_ns: int) -> None:
        m = self.map
        with m.lock:
            m.version += 1
            kf_ids = np.array(sorted(m.keyframes), np.int64)
            poses = np.array([inv(m.keyframes[k].T_cw) for k in kf_ids])
            live = m.live_points()
            msg = PoseGraphUpdate(
                map_version=m.version,
                reason=reason,
                keyframe_ids=kf_ids,
                T_world_cam=poses,
                point_ids=m.ids(live),
                positions=m.pos[live].copy(),
            )
            self.changes.moved.difference_update(int(p) for p in live)
        self.emit("pose_graph", msg, stamp_ns)
