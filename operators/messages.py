"""Message types shared by trailflow's operators.

Conventions, for every message and every operator:
- World frame: metric, floor-aligned, z up, floor at z = 0 (the plane the traversability grid
  lives on). SLAM's world is anchored at its first keyframe (see ``geometry.floor_frame``).
- Camera frame: OpenCV (x right, y down, z forward). Poses are 4x4 float64 ``T_world_cam``
  (camera-to-world: ``p_world = T @ p_cam``).
- Images: HxWx3 uint8 BGR. Boxes: float32 ``[x1, y1, x2, y2]`` in pixels.
- Per-message ``header.stamp_ns`` is the capture time of the frame it derives from.

Masks travel cropped to their box and bit-packed (:class:`PackedMask`), a few hundred bytes a
person instead of a full frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated

import numpy as np

from runtime.messages import Array, Message, message

# the arrays most messages carry, described for `trailflow schema` and docs/messages.md
Pose = Annotated[np.ndarray, Array("float64", (4, 4), frame="camera to world (p_world = T @ p_cam)")]
Ids = Annotated[np.ndarray, Array("int64", ("N",))]
Pixels = Annotated[np.ndarray, Array("float32", ("N", 2), unit="px", frame="image")]
Box = Annotated[np.ndarray, Array("float32", (4,), unit="px", frame="image: x1 y1 x2 y2")]
WorldPoints = Annotated[np.ndarray, Array("float64", ("N", 3), unit="m", frame="world")]


@dataclass
class Intrinsics:
    """Pinhole camera model with optional OpenCV distortion coefficients."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    dist: list[float] = field(default_factory=list)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float) -> Intrinsics:
        f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2)
        return cls(float(f), float(f), width / 2.0, height / 2.0, width, height)


@dataclass
class PackedMask:
    """A boolean mask cropped to ``[x0, y0, x0+w, y0+h)`` of the image, bits packed row-major."""

    x0: int
    y0: int
    w: int
    h: int
    bits: Annotated[np.ndarray, Array("uint8", ("ceil(h*w/8)",))]  # np.packbits of the h*w booleans

    @classmethod
    def from_crop(cls, crop: np.ndarray, x0: int, y0: int) -> PackedMask:
        crop = np.asarray(crop, dtype=bool)
        h, w = crop.shape
        return cls(int(x0), int(y0), int(w), int(h), np.packbits(crop.ravel()))

    @classmethod
    def from_full(cls, mask: np.ndarray, box: np.ndarray | None = None) -> PackedMask:
        """Crop a full-image mask to ``box`` (or to its own bounding box)."""
        mask = np.asarray(mask, dtype=bool)
        if box is None:
            ys, xs = np.nonzero(mask)
            if len(xs) == 0:
                return cls(0, 0, 0, 0, np.zeros(0, np.uint8))
            box = np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])
        H, W = mask.shape
        x0, y0 = max(0, int(np.floor(box[0]))), max(0, int(np.floor(box[1])))
        x1, y1 = min(W, int(np.ceil(box[2]))), min(H, int(np.ceil(box[3])))
        return cls.from_crop(mask[y0 : max(y0, y1), x0 : max(x0, x1)], x0, y0)

    def crop(self) -> np.ndarray:
        """The boolean crop, shape (h, w)."""
        n = self.w * self.h
        return np.unpackbits(self.bits, count=n).astype(bool).reshape(self.h, self.w)

    def full(self, height: int, width: int) -> np.ndarray:
        """The mask pasted into a full image of the given size."""
        out = np.zeros((height, width), dtype=bool)
        c = self.crop()
        y1, x1 = min(height, self.y0 + self.h), min(width, self.x0 + self.w)
        out[self.y0 : y1, self.x0 : x1] = c[: y1 - self.y0, : x1 - self.x0]
        return out

    def area(self) -> int:
        return int(np.unpackbits(self.bits, count=self.w * self.h).sum())


# ---- camera --------------------------------------------------------------------------------


@message("trailflow.Frame", version=1)
class Frame(Message):
    """One camera image. ``header.stamp_ns`` is the capture time."""

    index: int
    image: Annotated[np.ndarray, Array("uint8", ("H", "W", 3), frame="image, BGR")]
    intrinsics: Intrinsics


# ---- SLAM ----------------------------------------------------------------------------------

TRACKING_STATES = ("initialising", "tracking", "lost", "relocalised")


@message("trailflow.CameraPose", version=1)
class CameraPose(Message):
    """SLAM's estimate for one frame, with the map points it tracked in that frame.

    ``point_ids``/``keypoints`` are the map points matched in this frame and where they were seen:
    HO3 needs to know which points were visible (not hidden by a person) in the current image.
    ``T_world_cam`` is meaningless unless ``state`` is one of :data:`POSE_OK`.
    """

    frame_index: int
    T_world_cam: Pose
    state: str
    tracked_points: int = 0
    reference_keyframe: int = -1
    map_version: int = 0
    point_ids: Ids = field(default_factory=lambda: np.zeros(0, np.int64))
    keypoints: Pixels = field(default_factory=lambda: np.zeros((0, 2), np.float32))


POSE_OK = ("tracking", "relocalised")  # CameraPose states whose T_world_cam holds


@message("trailflow.Keyframe", version=1)
class Keyframe(Message):
    """A new keyframe: its pose and the map point each keypoint observes (-1 for none)."""

    keyframe_id: int
    frame_index: int
    T_world_cam: Pose
    keypoints: Pixels
    point_ids: Ids  # map point seen by each keypoint, -1 for none
    map_version: int = 0


@message("trailflow.MapPoints", version=1)
class MapPoints(Message):
    """Incremental map update: added or moved points, removed ids, and removed keyframes.

    SLAM culls a keyframe the map no longer needs (its points seen by enough others). Each one
    removed comes once in ``removed_keyframes``, with the kept keyframe that stands for it in
    ``kept_keyframes`` (the one it shared most points with): what a consumer holds relative to the
    removed keyframe it holds relative to the kept one from then on, at the two poses it knows
    (later pose-graph updates list only keyframes still in the map).
    """

    map_version: int
    ids: Ids
    positions: WorldPoints
    observations: Annotated[np.ndarray, Array("int32", ("N",))]  # how many keyframes observe each point
    removed_ids: Ids = field(default_factory=lambda: np.zeros(0, np.int64))
    removed_keyframes: Annotated[np.ndarray, Array("int64", ("R",))] = field(
        default_factory=lambda: np.zeros(0, np.int64)
    )
    kept_keyframes: Annotated[np.ndarray, Array("int64", ("R",))] = field(
        default_factory=lambda: np.zeros(0, np.int64)
    )  # the keyframe that stands for each removed one


@message("trailflow.PoseGraphUpdate", version=1)
class PoseGraphUpdate(Message):
    """After a loop closure or a global optimisation: every keyframe's corrected pose.

    Downstream operators re-project what they derived from keyframes and map points; they never
    re-run perception. ``map_version`` only increases.
    """

    map_version: int
    reason: str  # "loop_closure" | "global_ba" | "scale" | "floor" | "map_change"
    keyframe_ids: Annotated[np.ndarray, Array("int64", ("K",))]
    T_world_cam: Annotated[
        np.ndarray, Array("float64", ("K", 4, 4), frame="camera to world")
    ]  # one pose per keyframe id
    point_ids: Ids = field(default_factory=lambda: np.zeros(0, np.int64))
    positions: WorldPoints = field(default_factory=lambda: np.zeros((0, 3), np.float64))


@message("trailflow.Odometry", version=1)
class Odometry(Message):
    """Wheel odometry of the robot base in its odometry frame (x, y, yaw), with velocities."""

    x: float
    y: float
    yaw: float
    v: float = 0.0
    omega: float = 0.0


@message("trailflow.Twist", version=1)
class Twist(Message):
    """A velocity command for the base (m/s, rad/s)."""

    v: float
    omega: float


@message("trailflow.BaseStatus", version=1)
class BaseStatus(Message):
    """Health of the serial link to the robot base (``operators.robot.serial_base.SerialBase``), once a second."""

    port: str
    connected: bool
    lines: int = 0  # lines received since start
    malformed: int = 0  # of which rejected: checksum, fields, bytes
    reconnects: int = 0
    commands: int = 0  # velocity commands forwarded to the base
    error: str = ""  # the latest error, empty while all is well


# ---- humans --------------------------------------------------------------------------------


@dataclass
class Human:
    """One detected person. ``head``/``foot`` are image points (x, y) the mappers use."""

    box: Box
    score: float
    mask: PackedMask | None = None
    head: tuple[float, float] = (0.0, 0.0)
    foot: tuple[float, float] = (0.0, 0.0)
    truth_id: int = -1  # ground-truth identity, only from the oracle detector


@message("trailflow.Humans", version=1)
class Humans(Message):
    """The people detected in one frame.

    ``intrinsics`` are the frame's camera's, so a tracker given only detections and poses can
    still compensate the robot's own motion.
    """

    frame_index: int
    humans: list[Human] = field(default_factory=list)
    width: int = 0
    height: int = 0
    intrinsics: Intrinsics | None = None


TRACK_STATES = ("tentative", "confirmed", "occluded", "lost")


@dataclass
class Track:
    """One tracked person in one frame. Occluded tracks carry the predicted box and no mask."""

    track_id: int
    box: Box
    state: str
    age: int  # frames since birth
    hits: int = 0
    score: float = 0.0
    mask: PackedMask | None = None
    head: tuple[float, float] = (0.0, 0.0)
    foot: tuple[float, float] = (0.0, 0.0)


@message("trailflow.Tracks", version=1)
class Tracks(Message):
    frame_index: int
    tracks: list[Track] = field(default_factory=list)
    width: int = 0
    height: int = 0


# ---- mapper evidence (SfM, PfH, HO3 -> fusion) -------------------------------------------


@message("trailflow.ObstaclePoints", version=1)
class ObstaclePoints(Message):
    """SfM: the map points trusted as obstacle evidence, and the rule that rasterises them.

    Positions are not carried: the receiver looks the ids up in its current SLAM map, so a
    pose-graph update moves them. A point counts when its height lies in ``[z_min, z_max]``; a
    cell is untraversable when it holds at least ``min_points`` of them.
    """

    map_version: int
    point_ids: Ids
    z_min: float
    z_max: float
    min_points: int = 1
    close_m: float = 0.0  # gaps between obstacle cells up to this size are closed
    min_support: int = 1  # points needed in a cell's 3x3 neighbourhood: lone points are outliers
    path_width: float = 0.0  # the floor along the keyframes' path (the robot drove there) is free; 0: off
    sight_height: float = 0.0  # floor under each keyframe->floor-point ray below this height is free; 0: off
    sight_range: float = 0.0  # rays to floor points farther than this (on the floor) are not used, metres


@message("trailflow.FootObservations", version=1)
class FootObservations(Message):
    """PfH: the floor points under tracked people in one frame, each relative to a keyframe.

    ``positions[i]`` is in the camera frame of keyframe ``keyframe_ids[i]`` (world frame where the
    id is -1), so a pose-graph update that moves the keyframe moves the observation with it.
    The mapper links each observation to the previous one of the same trail (``prev_ids``, -1
    where a trail starts or a jump was rejected); the floor along each link is traversable.
    """

    frame_index: int
    obs_ids: Ids  # unique over the run
    prev_ids: Ids  # the previous observation of the same trail, -1 where it starts
    track_ids: Ids
    keyframe_ids: Ids  # the keyframe each position is relative to, -1 for the world
    positions: Annotated[
        np.ndarray, Array("float64", ("N", 3), unit="m", frame="keyframe camera (world where keyframe_ids is -1)")
    ]
    width: float = 0.4  # footprint width, metres


IN_FRONT, UNDECIDED, BEHIND = 1, 0, -1


@dataclass
class OcclusionVerdict:
    """HO3's verdict for one tracked person: each nearby map point in front of, behind or undecided."""

    track_id: int
    point_ids: Ids
    states: Annotated[np.ndarray, Array("int8", ("N",))]  # IN_FRONT (1), BEHIND (-1) or UNDECIDED (0)
    keypoints: Pixels = field(default_factory=lambda: np.zeros((0, 2), np.float32))  # projections of the points


@message("trailflow.OcclusionVerdicts", version=1)
class OcclusionVerdicts(Message):
    """HO3 in one frame: verdicts per person (for display) and the new (front, behind) id pairs.

    Each pair says a person stood between the two map points; the floor between them, at the
    person's footprint ``width``, is traversable.
    """

    frame_index: int
    humans: list[OcclusionVerdict] = field(default_factory=list)
    pairs: Annotated[np.ndarray, Array("int64", ("M", 2))] = field(
        default_factory=lambda: np.zeros((0, 2), np.int64)
    )  # map point ids: front, behind
    pair_tracks: Annotated[np.ndarray, Array("int64", ("M",))] = field(
        default_factory=lambda: np.zeros(0, np.int64)
    )  # the track of each pair
    width: float = 0.4
    trim_m: float = 0.15  # each segment loses this much at both ends: the points lie on objects


# ---- ground truth (synthetic scenes) ------------------------------------------------------


@dataclass
class HumanTruth:
    """Exact state of one person in one rendered frame, in the sim's world frame."""

    human_id: int
    box: Box  # box of the visible pixels (zeros when fully hidden)
    full_box: Box  # box of the whole person, ignoring occluders
    visibility: float  # visible pixels / pixels of the unoccluded person, 0..1
    foot_world: Annotated[np.ndarray, Array("float64", (3,), unit="m", frame="world")]  # floor point between the feet
    height_m: float
    mask: PackedMask | None = None  # visible pixels


@message("trailflow.FrameTruth", version=1)
class FrameTruth(Message):
    """Ground truth of a synthetic frame: the true camera pose (sim world frame) and every person."""

    frame_index: int
    T_world_cam: Pose
    humans: list[HumanTruth] = field(default_factory=list)


# ---- maps ----------------------------------------------------------------------------------

# Cell values follow ROS nav_msgs/OccupancyGrid: 0 traversable, 100 untraversable, -1 unknown.
FREE, OCCUPIED, UNKNOWN = 0, 100, -1


@message("trailflow.GridMap", version=1)
class GridMap(Message):
    """A traversability grid on the floor plane.

    ``cells[r, c]`` covers x in ``origin_x + c*res .. +res`` and y in ``origin_y + r*res .. +res``
    (row 0 at the lowest y, as in ROS; images flip it for display).
    """

    source: str  # "fused", "sfm", "pfh", "ho3", "truth", ...
    resolution: float
    origin_x: float
    origin_y: float
    cells: Annotated[
        np.ndarray, Array("int8", ("H", "W"), frame="grid: row 0 at the lowest y")
    ]  # 0 free, 100 occupied, -1 unknown
    map_version: int = 0
    # (K, 2) world xy of the observer's keyframes the map was built from (empty: not known); map
    # users are drawn inside their convex hull, the area the observer surveyed
    surveyed: Annotated[np.ndarray, Array("float64", ("K", 2), unit="m", frame="world")] = field(
        default_factory=lambda: np.zeros((0, 2))
    )


# ---- map quality ---------------------------------------------------------------------------


@dataclass
class MapScore:
    """The journey-based quality of one map against the ground truth (lower index is better).

    ``index`` is the mean over users of the per-user error in metres, a failed user counting its
    penalty; ``length_ratio`` is the mean user/oracle path length over users that found a path.
    """

    source: str
    index: float
    failures: int
    users: int
    length_ratio: float
    error_reached: float  # mean error of the users that found a path (nan if none did)
    map_version: int = 0
    collisions: int = 0  # users whose path leaves the truth's free C-space: they would hit something


@message("trailflow.MapScores", version=1)
class MapScores(Message):
    """Scores of several maps against one truth, sorted best first (see docs/map_quality.md)."""

    truth: str
    radius: float
    users: int
    seed: int
    unknown: str  # how map users plan through unknown cells: "untraversable" | "uninflated" | "traversable"
    scores: list[MapScore] = field(default_factory=list)
    baseline: float = float("nan")  # index if every user fails (each charged its penalty)
    error: str = ""  # why nothing could be scored (no truth yet, ...), else empty
    penalty: str = "start"  # what a failed user costs: "start" (stays there) | "straight" (the line)
    region: list[list[float]] = field(default_factory=list)  # polygon users were drawn in ([]: everywhere)
    alignment: str = ""  # how maps built in SLAM's frame were brought into the truth's ("": same frame)
    slam: str = ""  # why SLAM's trajectory broke, so that the maps placed by it are not the mappers' fault ("": held)
