"""Bring maps built in SLAM's frame into the truth's frame, by the camera's trajectory.

A real SLAM's world is its own: floor-aligned and metric like the truth's, but anchored at its
first keyframe. A map built in it cannot be scored against the truth until both frames agree.
As evo aligns trajectories, the camera centres SLAM estimated are matched, frame by frame, to the
true ones, and the rigid motion of the floor (a rotation about z and a shift; no scale, since
SLAM's scale is metric and its error is part of what the map is scored for) that best maps one
onto the other (Kabsch/Umeyama in the plane) carries every map into the truth's frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from operators.geometry import read_tum
from operators.mapping.gridmap import resample
from operators.messages import GridMap

MIN_PAIRS = 10  # fewer matched poses do not pin a heading


@dataclass(frozen=True)
class PlanarAlignment:
    """``x_truth = R(yaw) x_slam + shift`` on the floor, from ``pairs`` matched camera centres."""

    yaw_rad: float
    shift: tuple[float, float]
    pairs: int
    rmse_m: float  # of the matched camera centres after alignment (nan: placed by hand, no pairs)
    spread_m: float = float("nan")  # RMS distance of the true centres from their mean: the scene's scale

    @property
    def matrix(self) -> np.ndarray:
        """3x3 homogeneous transform of floor points, SLAM's frame to the truth's."""
        c, s = np.cos(self.yaw_rad), np.sin(self.yaw_rad)
        return np.array([[c, -s, self.shift[0]], [s, c, self.shift[1]], [0.0, 0.0, 1.0]])

    def apply(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) floor points in SLAM's frame, in the truth's."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        return xy @ self.matrix[:2, :2].T + self.matrix[:2, 2]

    def describe(self) -> str:
        motion = f"yaw {np.degrees(self.yaw_rad):+.2f} deg, shift ({self.shift[0]:+.3f}, {self.shift[1]:+.3f}) m"
        if not self.pairs:
            return f"placed as given: {motion}"
        return (
            f"aligned by the trajectory: {self.pairs} poses, {motion}, residual {self.rmse_m:.3f} m "
            f"(the true path's spread {self.spread_m:.2f} m)"
        )


def align_trajectory(estimated_xy: np.ndarray, true_xy: np.ndarray) -> PlanarAlignment:
    """The rigid floor motion taking SLAM's camera centres onto the true ones (same frames, (N, 2)).

    In the plane, so that a 2D mirror image, which a 3D rotation about a floor axis would allow
    for a flat trajectory, cannot come out.
    """
    est, true = np.asarray(estimated_xy, np.float64), np.asarray(true_xy, np.float64)
    if len(est) != len(true) or len(est) < MIN_PAIRS:
        raise ValueError(f"aligning a trajectory needs {MIN_PAIRS} matched poses, got {min(len(est), len(true))}")
    mu_e, mu_t = est.mean(0), true.mean(0)
    U, _, Vt = np.linalg.svd((true - mu_t).T @ (est - mu_e))
    D = np.diag([1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    R = U @ D @ Vt
    shift = mu_t - R @ mu_e
    residual = true - (est @ R.T + shift)
    return PlanarAlignment(
        float(np.arctan2(R[1, 0], R[0, 0])),
        (float(shift[0]), float(shift[1])),
        len(est),
        float(np.sqrt(np.mean(np.sum(residual**2, axis=1)))),
        float(np.sqrt(np.mean(np.sum((true - mu_t) ** 2, axis=1)))),
    )


def align_tum(estimated: str | Path, true: str | Path, max_dt_s: float = 0.02) -> PlanarAlignment:
    """:func:`align_trajectory` of two TUM files (SLAM's ``trajectory.tum``, a motion-capture or
    simulated truth), poses paired by the nearest stamp within ``max_dt_s``."""
    t_est, T_est = read_tum(estimated)
    t_true, T_true = read_tum(true)
    if not len(t_true):
        raise ValueError(f"{true}: no poses")
    order = np.argsort(t_true)
    t_true, T_true = t_true[order], T_true[order]
    after = np.searchsorted(t_true, t_est).clip(0, len(t_true) - 1)
    before = (after - 1).clip(0, len(t_true) - 1)
    nearest = np.where(np.abs(t_true[before] - t_est) <= np.abs(t_true[after] - t_est), before, after)
    ok = np.abs(t_true[nearest] - t_est) <= max_dt_s
    return align_trajectory(T_est[ok, :2, 3], T_true[nearest[ok], :2, 3])


def map_in_truth_frame(grid: GridMap, alignment: PlanarAlignment, truth: GridMap) -> GridMap:
    """``grid`` (SLAM's frame) on the truth's cells, with the area it surveyed moved along."""
    out = resample(grid, truth, like_to_grid=np.linalg.inv(alignment.matrix))
    out.surveyed = alignment.apply(grid.surveyed) if len(grid.surveyed) else grid.surveyed
    return out
