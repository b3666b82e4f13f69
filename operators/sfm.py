"""``SfmMapper``: SLAM map points in the obstacle height band make cells untraversable.

A point between ``z_min`` (above floor texture and noise) and ``z_max`` (the robot's height) is
part of something the robot would hit. Map points are sparse, worst on plain surfaces (the
paper's L and T scenes), and badly triangulated points float in free space, so a cell needs
``min_points`` of them and its 3 x 3 neighbourhood ``min_support`` (furniture gives clusters, an
outlier comes alone), points need ``min_observations`` keyframes (single-view points are the
noisiest), and gaps of up to ``close_m`` between obstacle cells are closed (a table seen as a
few clusters is one table).
SLAM also knows where the camera went: the floor along the keyframes' path, at the robot's
width, is traversable (the robot drove there).
The evidence goes to the fusion as point ids, not positions, so pose-graph updates move it.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from operators.fusion.base import COMMON_PARAMS, SLAM_INPUTS, SlamFollower
from operators.fusion.slammap import SlamMap
from operators.gridmap import EvidenceGrid
from operators.messages import FREE, OCCUPIED, UNKNOWN, GridMap, ObstaclePoints
from runtime.operator import Param, ParamError


@dataclass
class SfmRule:
    z_min: float = 0.05
    z_max: float = 0.8
    min_observations: int = 2
    min_points: int = 1
    close_m: float = 0.2
    min_support: int = 3
    path_width: float = 0.4

    @classmethod
    def of(cls, msg: ObstaclePoints) -> "SfmRule":
        return cls(msg.z_min, msg.z_max, 0, max(1, int(msg.min_points)), float(msg.close_m),
                   max(1, int(msg.min_support)), max(0.0, float(msg.path_width)))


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


def rasterise_path(grid: EvidenceGrid, slam: SlamMap, width: float, layer: str = "sfm",
                   max_step: float = 1.0) -> None:
    """Traversable evidence along the keyframes' path (in keyframe order), ``width`` wide.

    Steps longer than ``max_step`` metres (a relocalisation) are not drawn.
    """
    if width <= 0 or not slam.keyframes:
        return
    xy = np.array([slam.keyframes[k][:2, 3] for k in sorted(slam.keyframes)])
    a, b = xy[:-1], xy[1:]
    short = np.linalg.norm(b - a, axis=1) <= max_step
    grid.add_segments(layer, np.vstack([a[short], xy[:1]]), np.vstack([b[short], xy[:1]]), width, "traversable")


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
    support = cv2.boxFilter(counts.astype(np.float32), -1, (3, 3), normalize=False,
                            borderType=cv2.BORDER_CONSTANT) if counts.size else counts
    return np.where((counts >= rule.min_points) & (support >= rule.min_support), counts, 0.0)


def obstacles(grid: EvidenceGrid, rule: SfmRule, layer: str = "sfm") -> np.ndarray:
    """The SfM obstacle cells of the grid (before any fusion)."""
    counts = supported(grid.evidence([layer])[1], rule)
    return close_cells(counts > 0, rule.close_m, grid.resolution)


def to_grid(grid: EvidenceGrid, occupied: np.ndarray, source: str) -> GridMap:
    cells = np.where(occupied, OCCUPIED, np.where(grid.evidence([source])[0] > 0, FREE, UNKNOWN)).astype(np.int8)
    return GridMap(source=source, resolution=grid.resolution, origin_x=grid.origin_x, origin_y=grid.origin_y,
                   cells=cells)


class SfmMapper(SlamFollower):
    """Obstacles from SLAM's map points; publishes its own map and the trusted point ids."""

    INPUTS = dict(SLAM_INPUTS)
    OUTPUTS = {"grid": GridMap, "evidence": ObstaclePoints}
    PARAMS = {
        **COMMON_PARAMS,
        "z_min": Param(float, 0.05, "lowest obstacle height, metres (floor texture lies below)"),
        "z_max": Param(float, 0.8, "highest obstacle height: the robot's height, metres"),
        "min_observations": Param(int, 2, "keyframes that must observe a point for it to count"),
        "min_points": Param(int, 1, "points a cell needs to be untraversable"),
        "close_m": Param(float, 0.2, "gaps between obstacle cells up to this size are closed, metres"),
        "min_support": Param(int, 3, "points a cell's 3x3 neighbourhood needs (lone points are outliers)"),
        "path_width": Param(float, 0.4, "the keyframes' path is traversable at this width, metres (0: off)"),
    }

    def setup(self) -> None:
        super().setup()
        p = self.params
        if not p.z_min < p.z_max or min(p.min_points, p.min_observations, p.min_support) < 1 or p.close_m < 0:
            raise ParamError("need z_min < z_max, min_points, min_observations, min_support >= 1, close_m >= 0")
        self.rule = SfmRule(p.z_min, p.z_max, p.min_observations, p.min_points, p.close_m, p.min_support,
                            max(0.0, p.path_width))

    def observe(self, port: str, msg) -> bool:
        return False  # SfM has no inputs besides SLAM's

    def maps(self) -> list[tuple[str, GridMap]]:
        ids = trusted_ids(self.slam, self.rule)
        self.send("evidence", ObstaclePoints(map_version=self.slam.map_version, point_ids=ids,
                                             z_min=self.rule.z_min, z_max=self.rule.z_max,
                                             min_points=self.rule.min_points, close_m=self.rule.close_m,
                                             min_support=self.rule.min_support,
                                             path_width=self.rule.path_width))
        grid = EvidenceGrid(self.params.resolution)
        rasterise(grid, self.slam, ids, self.rule)
        rasterise_path(grid, self.slam, self.rule.path_width)
        return [("grid", to_grid(grid, obstacles(grid, self.rule), "sfm"))]
