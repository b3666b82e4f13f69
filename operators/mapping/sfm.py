"""``SfmMapper``: SLAM map points in the obstacle height band make cells untraversable.

A point between ``z_min`` (above floor texture and noise) and ``z_max`` (the robot's height) is
part of something the robot would hit. Map points are sparse, worst on plain surfaces (the
paper's L and T scenes), and badly triangulated points float in free space, so a cell needs
``min_points`` of them and its 3 x 3 neighbourhood ``min_support`` (furniture gives clusters, an
outlier comes alone), points need ``min_observations`` keyframes (single-view points are the
noisiest), and gaps of up to ``close_m`` between obstacle cells are closed (a table seen as a
few clusters is one table).
SLAM also knows where the camera went and what floor it saw: the floor along the keyframes'
path, at the robot's width, is traversable (the robot drove there), and so is the floor under
the low end of every ray from a keyframe to a floor point it observed: if anything taller than
``sight_height`` stood there, the ray could not have reached that floor point. Such line-of-sight
free space stops at SfM's obstacle cells; floor hidden from every keyframe (behind a table) stays
unknown, which is where people's evidence must come in.
The evidence goes to the fusion as point ids, not positions, so pose-graph updates move it.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from operators.mapping.follower import COMMON_PARAMS, SLAM_INPUTS, SlamFollower
from operators.mapping.gridmap import EvidenceGrid
from operators.mapping.slammap import SlamMap
from operators.messages import FREE, OCCUPIED, UNKNOWN, GridMap, ObstaclePoints
from runtime.operator import Param, ParamError

SIGHT_CHUNK = 4096  # sight rays cut and drawn at a time: the peak memory stays that of a few MB


@dataclass
class SfmRule:
    z_min: float = 0.05
    z_max: float = 0.8
    min_observations: int = 2
    min_points: int = 1
    close_m: float = 0.2
    min_support: int = 3
    path_width: float = 0.8
    sight_height: float = 0.0
    sight_range: float = 0.0

    @classmethod
    def of(cls, msg: ObstaclePoints) -> SfmRule:
        return cls(
            msg.z_min,
            msg.z_max,
            0,
            max(1, int(msg.min_points)),
            float(msg.close_m),
            max(1, int(msg.min_support)),
            max(0.0, float(msg.path_width)),
            max(0.0, float(msg.sight_height)),
            max(0.0, float(msg.sight_range)),
        )


def trusted_ids(slam: SlamMap, rule: SfmRule) -> np.ndarray:
    """Ids of the map points observed by enough keyframes to count."""
    ids, _, obs = slam.points()
    return ids[obs >= rule.min_observations]


def rasterise(grid: EvidenceGrid, slam: SlamMap, ids: np.ndarray, rule: SfmRule, layer: str = "sfm") -> None:
    """Untraversable evidence: one per point in the height band, at its current position.

    Points on the floor (``|z| < z_min``) are traversable evidence: the floor is seen there, so
    nothing stands on it.
    """
    pos, known = slam.lookup(ids)
    pos = pos[known]
    band = (pos[:, 2] >= rule.z_min) & (pos[:, 2] <= rule.z_max)
    grid.add_points(layer, pos[band, :2], "untraversable")
    grid.add_points(layer, pos[np.abs(pos[:, 2]) < rule.z_min, :2], "traversable")


def rasterise_path(grid: EvidenceGrid, slam: SlamMap, width: float, layer: str = "sfm", max_step: float = 1.0) -> None:
    """Traversable evidence along the keyframes' path (each step between keyframes that followed
    each other), ``width`` wide.

    Steps longer than ``max_step`` metres (a relocalisation) are not drawn.
    """
    if width <= 0 or not slam.keyframes:
        return
    steps = np.array(list(slam.path), np.int64).reshape(-1, 2)
    a = np.array([slam.keyframes[k][:2, 3] for k in steps[:, 0]]).reshape(-1, 2)
    b = np.array([slam.keyframes[k][:2, 3] for k in steps[:, 1]]).reshape(-1, 2)
    first = slam.keyframes[min(slam.keyframes)][None, :2, 3]
    short = np.linalg.norm(b - a, axis=1) <= max_step
    grid.add_segments(layer, np.vstack([a[short], first]), np.vstack([b[short], first]), width, "traversable")


def sight_segments(slam: SlamMap, rule: SfmRule) -> tuple[np.ndarray, np.ndarray]:
    """Floor (x, y) segments (N, 2) x 2 under the part of each keyframe -> observed floor-point ray
    lower than ``sight_height``, for floor points within ``sight_range`` of the camera."""
    starts, ends = [], []
    if rule.sight_height <= 0 or rule.sight_range <= 0:
        return np.zeros((0, 2)), np.zeros((0, 2))
    for kf, T in slam.keyframes.items():
        pos, known = slam.lookup(slam.observed.get(kf, np.zeros(0, np.int64)))
        pos = pos[known & (np.abs(pos[:, 2]) < rule.z_min)] if known.any() else pos[:0]
        c = T[:3, 3]
        d = pos[:, :2] - c[:2]
        rise = c[2] - pos[:, 2]  # the camera's height above each floor point
        ok = (np.linalg.norm(d, axis=1) <= rule.sight_range) & (rise > rule.sight_height)
        t0 = 1.0 - rule.sight_height / rise[ok]
        starts.append(c[:2] + t0[:, None] * d[ok])
        ends.append(pos[ok, :2])
    if not starts:
        return np.zeros((0, 2)), np.zeros((0, 2))
    return np.vstack(starts), np.vstack(ends)


def rasterise_sight(
    grid: EvidenceGrid, slam: SlamMap, rule: SfmRule, blocked: np.ndarray, layer: str = "sfm/sight"
) -> None:
    """Traversable evidence (one per ray) under the low ends of the sight rays, each cut where it
    last crosses a ``blocked`` cell (SfM's obstacles, on ``grid``'s current extent): free space
    seen past an obstacle would be seen through it."""
    a, b = sight_segments(slam, rule)
    if len(a) == 0:
        return
    if blocked.shape != grid.shape:
        raise ValueError(f"blocked cells {blocked.shape} do not match the grid {grid.shape}")
    if blocked.any():
        n = int(np.ceil(np.linalg.norm(b - a, axis=1).max() / (grid.resolution / 2))) + 1
        cuts = [
            _cut(a[i : i + SIGHT_CHUNK], b[i : i + SIGHT_CHUNK], n, grid, blocked)
            for i in range(0, len(a), SIGHT_CHUNK)
        ]
        keep = np.concatenate([k for _, k in cuts])
        a, b = np.vstack([c for c, _ in cuts])[keep], b[keep]
    for i in range(0, len(a), SIGHT_CHUNK):  # the grid already covers every ray (evidence() included them)
        grid.add_segments(layer, a[i : i + SIGHT_CHUNK], b[i : i + SIGHT_CHUNK], 0.0, "traversable")


def _cut(
    a: np.ndarray, b: np.ndarray, n: int, grid: EvidenceGrid, blocked: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Each ray a-b (sampled at ``n`` points) starting just past the last ``blocked`` cell it
    crosses: the new starts, and which rays keep any length."""
    res = grid.resolution
    t = np.linspace(0.0, 1.0, n)
    samples = a[:, None, :] + t[None, :, None] * (b - a)[:, None, :]  # (N, n, 2)
    rows = np.floor(samples[..., 1] / res).astype(np.int64) - grid.row0
    cols = np.floor(samples[..., 0] / res).astype(np.int64) - grid.col0
    h, w = blocked.shape
    inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    hit = np.zeros(rows.shape, bool)
    hit[inside] = blocked[rows[inside], cols[inside]]
    last = np.where(hit.any(1), n - 1 - np.argmax(hit[:, ::-1], axis=1), -1)
    cut = np.minimum(last + 1, n - 1)
    return np.where((last >= 0)[:, None], samples[np.arange(len(a)), cut], a), last < n - 1


def close_cells(mask: np.ndarray, close_m: float, resolution: float) -> np.ndarray:
    """Morphological closing with a square: fills gaps up to about ``close_m`` wide.

    A square, not a disc: closing a dotted line (a table edge seen as a few points) with a disc
    erodes the links away again.
    """
    r = int(round(close_m / resolution / 2))
    if r < 1 or not mask.any():
        return mask
    k = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
    pad = cv2.copyMakeBorder(mask.astype(np.uint8), r, r, r, r, cv2.BORDER_CONSTANT, value=0)
    return cv2.morphologyEx(pad, cv2.MORPH_CLOSE, k)[r:-r, r:-r].astype(bool)


def supported(counts: np.ndarray, rule: SfmRule) -> np.ndarray:
    """Point counts of the cells that pass both density thresholds (others zero)."""
    support = (
        cv2.boxFilter(counts.astype(np.float32), -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT)
        if counts.size
        else counts
    )
    return np.where((counts >= rule.min_points) & (support >= rule.min_support), counts, 0.0)


def obstacles(grid: EvidenceGrid, rule: SfmRule, layer: str = "sfm") -> np.ndarray:
    """The SfM obstacle cells of the grid (before any fusion)."""
    counts = supported(grid.evidence([layer])[1], rule)
    return close_cells(counts > 0, rule.close_m, grid.resolution)


def to_grid(grid: EvidenceGrid, occupied: np.ndarray, source: str) -> GridMap:
    seen = grid.evidence([source, f"{source}/sight"])[0] > 0
    cells = np.where(occupied, OCCUPIED, np.where(seen, FREE, UNKNOWN)).astype(np.int8)
    return GridMap(
        source=source, resolution=grid.resolution, origin_x=grid.origin_x, origin_y=grid.origin_y, cells=cells
    )


class SfmMapper(SlamFollower):
    """Obstacles from SLAM's map points; publishes its own map and the trusted point ids."""

    INPUTS = dict(SLAM_INPUTS)
    OUTPUTS = {"grid": GridMap, "evidence": ObstaclePoints}
    PARAMS = {
        **COMMON_PARAMS,
        "z_min": Param(float, 0.05, "lowest obstacle height, metres (floor texture lies below)"),
        "z_max": Param(float, 0.8, "highest obstacle height: the robot's height, metres"),
        "min_observations": Param(int, 2, "keyframes that must observe a point for it to count", ge=1),
        "min_points": Param(int, 1, "points a cell needs to be untraversable", ge=1),
        "close_m": Param(float, 0.2, "gaps between obstacle cells up to this size are closed, metres", ge=0),
        "min_support": Param(int, 3, "points a cell's 3x3 neighbourhood needs (lone points are outliers)", ge=1),
        "path_width": Param(
            float, 0.8, "the keyframes' path is traversable at this width (the robot's), metres (0: off)"
        ),
        "sight_height": Param(
            float,
            0.7,
            "floor under each keyframe->floor-point ray where the ray is lower "
            "than this is traversable, metres (0: off)",
            ge=0,
        ),
        "sight_range": Param(
            float,
            8.0,
            "only floor points this near the camera (on the floor) give line-of-sight free space, metres",
            ge=0,
        ),
    }

    def setup(self) -> None:
        super().setup()
        p = self.params
        if not p.z_min < p.z_max:
            raise ParamError(f"z_min ({p.z_min}) must be below z_max ({p.z_max})")
        self.rule = SfmRule(
            p.z_min,
            p.z_max,
            p.min_observations,
            p.min_points,
            p.close_m,
            p.min_support,
            max(0.0, p.path_width),
            p.sight_height,
            p.sight_range,
        )

    def observe(self, port: str, msg) -> bool:
        return False  # SfM has no inputs besides SLAM's

    def maps(self) -> list[tuple[str, GridMap]]:
        ids = trusted_ids(self.slam, self.rule)
        self.send(
            "evidence",
            ObstaclePoints(
                map_version=self.slam.map_version,
                point_ids=ids,
                z_min=self.rule.z_min,
                z_max=self.rule.z_max,
                min_points=self.rule.min_points,
                close_m=self.rule.close_m,
                min_support=self.rule.min_support,
                path_width=self.rule.path_width,
                sight_height=self.rule.sight_height,
                sight_range=self.rule.sight_range,
            ),
        )
        grid = self.grid()
        occupied = evidence(grid, self.slam, ids, self.rule)
        return [("grid", to_grid(grid, occupied, "sfm"))]


def evidence(grid: EvidenceGrid, slam: SlamMap, ids: np.ndarray, rule: SfmRule, layer: str = "sfm") -> np.ndarray:
    """Rasterise all of SfM's evidence (points, the robot's path, line of sight) into ``grid``;
    SfM's obstacle cells."""
    rasterise(grid, slam, ids, rule, layer)
    rasterise_path(grid, slam, rule.path_width, layer)
    # the sight rays' extent first, so the obstacle mask covers every cell they reach (a ray is
    # at least one cell wide: half a cell past its ends)
    a, b = sight_segments(slam, rule)
    if len(a):
        pad = grid.resolution
        lo, hi = np.minimum(a.min(0), b.min(0)) - pad, np.maximum(a.max(0), b.max(0)) + pad
        if np.isfinite(lo).all() and np.isfinite(hi).all():
            grid.include(lo[0], lo[1], hi[0], hi[1])
    occupied = obstacles(grid, rule, layer)
    rasterise_sight(grid, slam, rule, occupied, f"{layer}/sight")
    return occupied
