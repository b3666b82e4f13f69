"""``MonoSlam``: the SLAM operator (ports, params, people masks, odometry, trajectory file)."""

from __future__ import annotations

import array
import collections
import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from operators.geometry import inv, rotation_z, se3, write_tum
from operators.messages import CameraPose, Frame, Humans, Keyframe, MapPoints, Odometry, PoseGraphUpdate
from operators.slam.backend import Backend, relative_to
from operators.slam.bundle import Observations, bundle_adjust
from operators.slam.config import SlamConfig
from operators.slam.features import OrbConfig, OrbExtractor
from operators.slam.floor import floor_from_images
from operators.slam.initializer import InitConfig
from operators.slam.map import Map, write_ply
from operators.slam.matching import KeypointIndex, match_epipolar, median_descriptors
from operators.slam.people import PeopleConfig, person_pixels
from operators.slam.pose_only import refine_pose
from operators.slam.tracking import Tracker
from runtime.operator import Operator, Param, Port

ODOMETRY_GAP_NS = 25_000_000  # odometry stamped further than this from a frame is not its motion


LOOPS_KEPT = 4  # loops whose trajectory before them is kept for the summary (each a copy of all frames)


@dataclass
class FrameStats:
    """Per-frame timing and states, for the summary and the benchmark (typed arrays: 8 bytes a
    number, not a float object, over a long run)."""

    wall_s: array.array = field(default_factory=lambda: array.array("d"))
    cpu_s: array.array = field(default_factory=lambda: array.array("d"))
    states: list[str] = field(default_factory=list)
    frame_indices: array.array = field(default_factory=lambda: array.array("q"))
    rejected: int = 0
    errors: int = 0  # frames whose tracking raised (logged once)
    before_loops: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = field(
        default_factory=list
    )  # trajectory before each of the first LOOPS_KEPT loops


class MonoSlam(Operator):
    """Monocular ORB SLAM: a pose for every frame, keyframes, map points and pose-graph events.

    The map is metric and floor-aligned (z up, floor z = 0), anchored at the first keyframe
    (``geometry.floor_frame``), scaled by the known camera height. People (``humans`` masks)
    never get features, so never enter the map. Keyframe processing, loop closing and floor
    fitting run in a back-end thread (``synchronous: true`` runs them inline, deterministically).
    """

    INPUTS = {
        "frames": Frame,
        "humans": Port(Humans, optional=True, doc="people masks: features on them are excluded"),
        "odometry": Port(Odometry, optional=True, doc="wheel odometry: motion prior between frames"),
    }
    OUTPUTS = {"pose": CameraPose, "keyframes": Keyframe, "map_points": MapPoints, "pose_graph": PoseGraphUpdate}
    PARAMS = {
        "camera_height": Param(float, 0.85, "camera height above the floor, metres (sets the metric scale)", gt=0),
        "n_features": Param(int, 1000, "ORB features per frame", ge=100),
        "fast_threshold": Param(
            int, 5, "FAST corner threshold, grey levels (low: corners on faint texture too)", ge=1, le=100
        ),
        "detect_factor": Param(
            float, 2.5, "corners detected per feature kept, strongest first, before the grid spreads them", ge=1
        ),
        "out_dir": Param(
            (str, type(None)), None, "folder for trajectory.tum and map_points.ply, written at the end of the stream"
        ),
        "synchronous": Param(bool, False, "run the back end inline: deterministic, for tests and batch runs"),
        "wait_for_mapping": Param(
            float,
            0.0,
            "seconds a frame waits for the mapping of the keyframe just asked for (threaded back end); 0 = never",
            ge=0,
        ),
        "wait_for_humans": Param(bool, False, "hold each frame until the humans message of its index arrives"),
        "max_pending": Param(int, 15, "frames held at most while waiting for humans or odometry"),
        "odometry_timeout_s": Param(
            float, 0.2, "frames stop waiting for odometry silent this long (frame clock)", gt=0
        ),
        "mask_dilate_px": Param(int, 8, "grow people masks by this many pixels"),
        "shadow_margin": Param(float, 0.8, "mask an ellipse this many box widths wide around a person's feet (shadow)"),
        "coast_keyframes": Param(
            bool, False, "while lost without odometry, one keyframe placed by the coasting motion model"
        ),
        "reinitialise": Param(
            bool, False, "while lost without odometry, a new part of the map from two views, joined by loop closing"
        ),
        "max_speed": Param(
            float, 1.5, "m/s: refuse a relocalisation farther than the robot drives while lost; 0 = off", ge=0
        ),
        "robot_priors": Param(bool, False, "hold poses at the mount height, drop edge points, no loops under 5 m"),
        "camera_yaw_deg": Param(float, 90.0, "camera direction relative to the base's forward axis (odometry)"),
        "height_sigma": Param(float, 0.03, "prior on keyframe heights once the floor is known, metres; 0 = off"),
        "floor_sigma": Param(float, 0.02, "prior z = 0 on floor points in bundle adjustment, metres; 0 = off", ge=0),
        "people_free_space": Param(
            bool, False, "cull map points inside the body of a person seen (humans' foot and head)"
        ),
        "people_radius": Param(float, 0.1, "radius of a person's body for people_free_space, metres", gt=0),
        "global_ba": Param(bool, True, "full bundle adjustment after each loop closure"),
        "keyframe_culling": Param(
            bool, True, "remove keyframes a revisit made redundant (their points seen by 3 others, one near)"
        ),
        "global_ba_fix_pair": Param(
            bool, False, "global BA fixes keyframes 0 and 1, not only 0 (the floor prior's scale)"
        ),
        "camera_tilt_deg": Param(
            (float, type(None)),
            None,
            "degrees the optical axis points below the horizon, without roll; null = unknown (the floor is searched)",
            ge=-90,
            le=90,
        ),
        "image_floor": Param(
            bool, False, "while the map's points give no floor, measure it in image pairs (a road; opt-in)"
        ),
        "init_min_parallax_deg": Param(
            float, 2.0, "initialisation: median parallax of the first two views (twice it if a homography fits)", gt=0
        ),
        "init_min_parallax_floor_deg": Param(
            float, 1.0, "initialisation: the lowest parallax accepted while the reference's points leave (a car)", gt=0
        ),
        "init_min_matches": Param(
            float,
            0.1,
            "initialisation: share of the reference's features still followed (else a new one)",
            gt=0,
            lt=1,
        ),
        "init_min_points": Param(
            float, 0.08, "initialisation: share of the reference's features triangulated (at least 50)", gt=0, lt=1
        ),
        "init_max_homography_ratio": Param(
            float, 0.45, "initialisation: S_H / (S_H + S_F) above which the pair is a turn or a plane", gt=0, le=1
        ),
        "init_window": Param(float, 0.0625, "initialisation: search window, share of the image width", gt=0, le=0.5),
        "init_max_s": Param(float, 2.0, "initialisation: seconds a reference frame is kept at most", gt=0),
        "seed": Param(int, 0, "seed of every random choice (RANSAC, vocabulary)"),
    }

    def setup(self) -> None:
        p = self.params
        self.config = SlamConfig(
            orb=OrbConfig(n_features=p.n_features, fast_threshold=p.fast_threshold, detect_factor=p.detect_factor),
            init=InitConfig(
                min_parallax_deg=p.init_min_parallax_deg,
                min_parallax_floor_deg=min(p.init_min_parallax_floor_deg, p.init_min_parallax_deg),
                min_matches=p.init_min_matches,
                min_points=p.init_min_points,
                max_homography_ratio=p.init_max_homography_ratio,
                window=p.init_window,
                max_s=p.init_max_s,
            ),
            camera_tilt_deg=p.camera_tilt_deg,
            camera_height=p.camera_height,
            height_sigma=p.height_sigma,
            floor_sigma=p.floor_sigma,
            global_ba=p.global_ba,
            cull_redundant=SlamConfig.cull_redundant if p.keyframe_culling else 1.0,
            global_ba_fix_pair=p.global_ba_fix_pair,
            seed=p.seed,
            coast_keyframes=p.coast_keyframes,
            reinitialise=p.reinitialise,
            max_speed=p.max_speed,
            wait_for_mapping=p.wait_for_mapping,
            people=PeopleConfig(enabled=p.people_free_space, radius=p.people_radius),
        )
        if p.robot_priors:
            self.config = self.config.with_robot_priors()
        self.extractor = OrbExtractor(self.config.orb, structure=self.config.min_along_epipolar > 0)
        # OpenCV's worker threads took no wall time off a 640x480 frame's features and cost about
        # 2 ms of CPU per frame; in a graph this process is SLAM's alone (set for the process)
        cv2.setNumThreads(1)
        compile_kernels()
        self.map = Map(self.config.orb.scale_factor, self.config.orb.n_levels)
        self.K: np.ndarray | None = None
        self._undistort: tuple[np.ndarray, np.ndarray] | None = None  # remap tables for a distorted camera
        self.size: tuple[int, int] | None = None
        self.backend: Backend | None = None
        self.tracker: Tracker | None = None
        self.stats = FrameStats()
        self.humans: collections.OrderedDict[int, Humans] = collections.OrderedDict()
        self.pending: collections.deque[Frame] = collections.deque()
        self.odometry: collections.deque[Odometry] = collections.deque(maxlen=64)
        self._warned: set[str] = set()
        self._recent_frames: collections.deque = collections.deque()  # (stamp, grey, trajectory row)
        self._image_floor_ns = -(2**62)

    def teardown(self) -> None:
        if getattr(self, "backend", None) is not None:
            self.backend.stop()

    # ---- inputs ------------------------------------------------------------------------
    def on_input(self, port: str, msg) -> None:
        if port == "frames":
            self.pending.append(msg)
        elif port == "humans":
            self.humans[msg.frame_index] = msg
            while len(self.humans) > 64:
                self.humans.popitem(last=False)
        elif port == "odometry":
            self.odometry.append(msg)
        self._drain()

    def _drain(self) -> None:
        while self.pending:
            frame = self.pending[0]
            if len(self.pending) <= self.params.max_pending and not self._inputs_arrived(frame):
                return
            self.pending.popleft()
            self._process(frame)

    def _inputs_arrived(self, frame: Frame) -> bool:
        """Whether what the frame needs from the other ports is in: its masks (``wait_for_humans``)
        and, once odometry flows, a message stamped at or after it, so that the nearest one is
        chosen from both sides. Frames of a live camera can be stamped 3 ms apart (a late camera
        catching up): taken before its own odometry came, a frame got its neighbour's, a motion
        of zero held with a 1 mm prior. Odometry silent for ``odometry_timeout_s`` of frame time
        (a base that died) is not waited for, or every later frame would wait ``max_pending``."""
        if self.params.wait_for_humans:
            newest = next(reversed(self.humans), -1) if self.humans else -1
            if newest < frame.index:
                return False
        if not self.odometry:
            return True
        last_odometry = self.odometry[-1].header.stamp_ns
        quiet = self.pending[-1].header.stamp_ns - last_odometry > self.params.odometry_timeout_s * 1e9
        return quiet or last_odometry >= frame.header.stamp_ns

    def finish(self) -> None:
        while self.pending:
            self._process(self.pending.popleft())
        if self.backend is not None:
            self.backend.flush()
        if self.params.out_dir:
            self.write_results(self.params.out_dir)

    # ---- one frame ---------------------------------------------------------------------
    def _process(self, frame: Frame) -> None:
        image = self._check(frame)
        if image is None:
            self.stats.rejected += 1
            return
        t0, c0 = time.perf_counter(), time.thread_time()
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        feats = self.extractor.extract(gray, self._feature_mask(frame.index, gray.shape))
        odometry = self._odometry_pose(self._odometry_at(frame.header.stamp_ns))
        people = (
            person_pixels(self.humans.get(frame.index), self.config.people.min_score)
            if self.config.people.enabled
            else None
        )
        try:
            result = self.tracker.track(feats, frame.index, frame.header.stamp_ns, odometry, people)
        except Exception:  # a bug must not stop the graph: report the frame lost, keep the map
            self.stats.errors += 1
            if self.stats.errors == 1:
                self.log.exception("tracking failed on frame %d; reported lost", frame.index)
            result = self.tracker.lose()
        if self.params.image_floor:
            self._image_floor(gray, frame.header.stamp_ns, result.state)
        self.stats.wall_s.append(time.perf_counter() - t0)
        self.stats.cpu_s.append(time.thread_time() - c0)
        self.stats.states.append(result.state)
        self.stats.frame_indices.append(frame.index)
        T_wc = inv(result.T_cw) if result.T_cw is not None else np.eye(4)
        self.send(
            "pose",
            CameraPose(
                frame_index=frame.index,
                T_world_cam=T_wc,
                state=result.state,
                tracked_points=result.tracked,
                reference_keyframe=result.ref_kf,
                map_version=self.map.version,
                point_ids=self.map.ids(result.point_ids),
                keypoints=result.keypoints.astype(np.float32),
            ),
            stamp_ns=frame.header.stamp_ns,
        )

    def _image_floor(self, gray: np.ndarray, stamp_ns: int, state: str) -> None:
        """While the map has no floor among its points, measure the floor in an image pair
        (``floor.floor_from_images``) every ``image_floor_every_s``: this frame and the tracked one
        ``image_floor_gap_s`` before it. The floor's normal is the world's down (level, or at
        ``camera_tilt_deg``); without a known tilt it is also made perpendicular to the direction
        the camera travelled over the last second: a vehicle drives along its floor."""
        c, recent = self.config, self._recent_frames
        if state != "tracking" or (self.map.floor_aligned and not self.backend.floor_from_images):
            recent.clear()
            return
        recent.append((stamp_ns, gray, self.tracker.trajectory[-1]))
        while stamp_ns - recent[0][0] > 1e9:
            recent.popleft()
        prev = next((r for r in reversed(recent) if stamp_ns - r[0] >= c.image_floor_gap_s * 1e9), None)
        if prev is None or stamp_ns - self._image_floor_ns < c.image_floor_every_s * 1e9:
            return
        self._image_floor_ns = stamp_ns
        with self.map.lock:
            T_prev, T_cur, T_first = (relative_to(self.map, *r[2][2:]) for r in (prev, recent[-1], recent[0]))
        down = T_prev[:3, :3] @ np.array([0.0, 0.0, -1.0])
        travel = T_prev[:3, :3] @ (inv(T_cur)[:3, 3] - inv(T_first)[:3, 3])
        if c.camera_tilt_deg is None and np.linalg.norm(travel) > 0:
            travel /= np.linalg.norm(travel)
            down -= (down @ travel) * travel
        found = floor_from_images(prev[1], gray, self.K, T_cur @ inv(T_prev), down, c.image_floor)
        if found is not None:
            _, _, ref, T_c_ref, ref_scale = prev[2]
            self.backend.add_image_floor((ref, T_c_ref, ref_scale, found.normal, found.distance))

    def _check(self, frame: Frame) -> np.ndarray | None:
        """The frame's image if usable; otherwise log once why and skip it (never raise)."""
        image = getattr(frame, "image", None)
        problem = None
        if (
            not isinstance(image, np.ndarray)
            or image.dtype != np.uint8
            or image.ndim not in (2, 3)
            or (image.ndim == 3 and image.shape[2] != 3)
            or min(image.shape[:2]) < 64
        ):
            problem = "image must be HxW or HxWx3 uint8, at least 64 px"
        elif self.size is not None and image.shape[:2] != self.size:
            problem = f"image size changed from {self.size} to {image.shape[:2]}"
        if problem is None and self.K is None:
            K = frame.intrinsics
            if not (K.fx > 0 and K.fy > 0 and 0 < K.cx < image.shape[1] and 0 < K.cy < image.shape[0]):
                problem = f"unusable intrinsics {K}"
            else:
                self._start(frame, image)
        if problem is not None:
            if problem not in self._warned:
                self._warned.add(problem)
                self.log.warning("frame %s skipped: %s", getattr(frame, "index", "?"), problem)
            return None
        if self._undistort is not None:
            image = cv2.remap(image, *self._undistort, cv2.INTER_LINEAR)
        return image

    def _start(self, frame: Frame, image: np.ndarray) -> None:
        self.K = frame.intrinsics.K
        self.size = image.shape[:2]
        self.config.init = dataclasses.replace(self.config.init, image_width=image.shape[1])
        # what cv2.undistort does (same camera matrix), with its maps computed once, not every frame
        dist = np.asarray(frame.intrinsics.dist or [], np.float64)
        if np.any(dist):
            self._undistort = cv2.initUndistortRectifyMap(self.K, dist, None, self.K, self.size[::-1], cv2.CV_16SC2)
        self.backend = Backend(
            self.map,
            self.K,
            self.config,
            self._emit,
            synchronous=self.params.synchronous,
            before_loop=self._before_loop,
        )
        self.backend.start()
        self.tracker = Tracker(self.map, self.K, self.config, self.backend)

    def _before_loop(self) -> None:
        """Keep the trajectory as it was before each of the first loop corrections (for the summary)."""
        if len(self.stats.before_loops) < LOOPS_KEPT:
            self.stats.before_loops.append(self.trajectory())

    def _emit(self, port: str, msg, stamp_ns: int) -> None:
        self.send(port, msg, stamp_ns=stamp_ns)

    def _feature_mask(self, index: int, shape: tuple[int, int]) -> np.ndarray | None:
        """255 where features may be detected: everywhere but on (dilated) people."""
        people_now = [h for msg in self._masks_near(index) for h in msg.humans]
        if not people_now:
            return None
        people = np.zeros(shape, np.uint8)
        for h in people_now:
            x1, y1, x2, y2 = (int(round(v)) for v in h.box)
            if h.mask is not None and h.mask.w and h.mask.h:
                m = h.mask
                bottom, right = min(shape[0], m.y0 + m.h), min(shape[1], m.x0 + m.w)
                people[m.y0 : bottom, m.x0 : right] |= m.crop()[: bottom - m.y0, : right - m.x0]
            else:
                people[max(0, y1) : max(0, y2), max(0, x1) : max(0, x2)] = 1
            # the shadow around the feet moves with the person and no mask covers it
            w, hh = x2 - x1, y2 - y1
            if w > 0 and hh > 0 and self.params.shadow_margin > 0:
                m = self.params.shadow_margin
                cv2.ellipse(people, ((x1 + x2) // 2, y2), (int(m * w), max(2, int(0.1 * m * hh))), 0, 0, 360, 1, -1)
        d = self.params.mask_dilate_px
        x, y, w, hh = cv2.boundingRect(people)
        if d > 0 and w > 0:  # dilated where people are (and d around), not over the whole image
            rows, cols = slice(max(0, y - d), y + hh + d), slice(max(0, x - d), x + w + d)
            people[rows, cols] = cv2.dilate(
                people[rows, cols], cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * d + 1, 2 * d + 1))
            )
        return cv2.threshold(people, 0, 255, cv2.THRESH_BINARY_INV)[1]

    def _masks_near(self, index: int) -> list[Humans]:
        """The frame's own masks; without them (a detector behind, or a message dropped on the
        way), those of the nearest frames before and after it: a person lies near where they
        were and where they will be. Frames processed without any mask let people into the map
        (in a live graph with a free-running camera, 32 frames unmasked gave 0.29 m ATE over 1.8 m)."""
        own = self.humans.get(index)
        if own is not None:
            return [own]
        before = max((k for k in self.humans if k < index), default=None)
        after = min((k for k in self.humans if k > index), default=None)
        return [self.humans[k] for k in (before, after) if k is not None]

    def _odometry_at(self, stamp_ns: int) -> Odometry | None:
        """The odometry message stamped nearest the frame, if within ``ODOMETRY_GAP_NS``."""
        if not self.odometry:
            return None
        best = min(self.odometry, key=lambda o: abs(o.header.stamp_ns - stamp_ns))
        return best if abs(best.header.stamp_ns - stamp_ns) <= ODOMETRY_GAP_NS else None

    def _odometry_pose(self, odo: Odometry | None) -> np.ndarray | None:
        """The camera's pose in the odometry frame (``T_odom_cam``, metres): the base's pose and the mount."""
        if odo is None:
            return None
        yaw = np.radians(self.params.camera_yaw_deg)
        z = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        y = np.array([0.0, 0.0, -1.0])
        T_base_cam = se3(np.stack([np.cross(y, z), y, z], axis=1), [0.0, 0.0, self.params.camera_height])
        return se3(rotation_z(odo.yaw), [odo.x, odo.y, 0.0]) @ T_base_cam

    # ---- results -----------------------------------------------------------------------
    def trajectory(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Frame indices, stamps (s) and ``T_world_cam`` of every tracked frame, with the map as it is now."""
        if self.tracker is None:
            return np.zeros(0, int), np.zeros(0), np.zeros((0, 4, 4))
        with self.map.lock:
            rows = [(i, s, inv(relative_to(self.map, ref, T, sc))) for i, s, ref, T, sc in self.tracker.trajectory]
        if not rows:
            return np.zeros(0, int), np.zeros(0), np.zeros((0, 4, 4))
        idx, stamps, poses = zip(*rows)
        return np.array(idx), np.array(stamps) / 1e9, np.array(poses)

    def write_trajectory(self, path: str | Path) -> None:
        _, stamps, poses = self.trajectory()
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        write_tum(path, stamps, poses)

    def write_results(self, out_dir: str | Path) -> None:
        """``trajectory.tum`` (for evo) and ``map_points.ply`` (for a point-cloud viewer) in ``out_dir``.

        A folder rather than file paths, so ``trailflow ablate`` gives each run its own.
        """
        out = Path(out_dir)
        self.write_trajectory(out / "trajectory.tum")
        with self.map.lock:
            live = self.map.live_points()
            write_ply(out / "map_points.ply", self.map.pos[live], np.array([len(self.map.obs[p]) for p in live]))


def compile_kernels() -> None:
    """Run the compiled kernels (BA, pose refinement, search by projection, epipolar matching)
    once on a tiny problem, so that numba compiles them here (the first time in a checkout:
    seconds; then from its cache) and not in the middle of tracking."""
    K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
    X = np.array([[x, y, 4.0 + x] for x in (-1.0, 0.0, 1.0) for y in (-1.0, 0.0, 1.0)])
    poses = np.array([np.eye(4), np.eye(4)])
    poses[1, 0, 3] = -0.2
    uv = np.concatenate(
        [X[:, :2] / X[:, 2:] * 500.0 + [320.0, 240.0], (X[:, :2] + [-0.2, 0.0]) / X[:, 2:] * 500.0 + [320.0, 240.0]]
    )
    n = len(X)
    obs = Observations(np.repeat([0, 1], n), np.tile(np.arange(n), 2), uv, np.ones(2 * n))
    bundle_adjust(K, poses, np.array([True, False]), X, obs, iterations=(1, 1))
    refine_pose(K, poses[1], X, uv[n:], np.ones(n), iterations=(1, 1))
    desc = np.zeros((n, 32), np.uint8)
    KeypointIndex(uv[:n].astype(np.float32), np.zeros(n, np.int8), desc).search(
        uv[n:], desc, np.full(n, 5.0), level=np.zeros(n, np.int16)
    )
    median_descriptors(np.tile(desc, (3, 1)), np.array([0]), np.array([3 * n]))
    match_epipolar(
        desc,
        desc,
        np.c_[np.zeros(n), np.ones(n), -uv[:n, 1]],
        uv[n:],
        np.ones(n),
        np.zeros(n, np.int8),
        np.zeros(n, np.int8),
        np.ones(n, bool),
    )
