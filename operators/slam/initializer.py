"""Two-view initialisation of a monocular map: essential matrix, model selection, parallax.

Keypoints of a reference frame are followed frame by frame (window search around where they
were last matched). Each frame, the essential matrix (5-point RANSAC, which unlike the 8-point
fundamental matrix is not degenerate on planar scenes, then refined on every match) gives a
relative pose; the matches are triangulated and the pair is accepted only with enough points in
front of both cameras under a clear parallax, as ORB-SLAM requires.

The gates are relative to the image and the motion, so one setting serves a 640x480 robot
camera at 30 Hz and a 1226x370 car camera at 10 Hz: the matches and points needed are shares of
the reference's features, the search window a share of the image width, and the time a
reference is kept is in seconds. Which model explains the matches decides how much parallax is
needed (ORB-SLAM's homography-vs-fundamental score): when the epipolar model clearly beats a
homography, the motion has a translation the images observe and ``min_parallax_deg`` is enough;
when a homography explains the matches as well (a turn on the spot, or a plane), only twice that
parallax is trusted. A reference is kept as long as enough of its points are still followed;
once fewer than twice the minimum are, a pair at the best parallax the reference reached so far
is taken (never under ``min_parallax_floor_deg``): waiting longer only loses points. Until then a
pair must also move the image by half the gate (the median match, in radians of the focal
length): parallax the motion hides from the pixels is not trusted while there is time to wait for
more. A reference
lost anyway hands that parallax on as the next one's gate, so the cycle of references cannot
repeat forever on a scene whose points leave the view faster than the parallax grows; one lost
before any pair with enough points (a fast turn) leaves the gate as it was.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from operators.geometry import inv, project
from operators.slam.features import Features
from operators.slam.matching import KeypointIndex, rotation_consistent

CHI2_1DOF = 3.841  # 95 % bounds of a squared pixel error over sigma^2 (ORB-SLAM's model scores)
CHI2_2DOF = 5.991


@dataclass
class InitConfig:
    min_features: int = 100
    min_matches: float = 0.1  # share of the reference's features still followed, or a new reference
    min_points: float = 0.08  # share of the reference's features triangulated well
    min_points_floor: int = 50  # ... and never fewer than this (ORB-SLAM's 50)
    min_parallax_deg: float = 2.0  # median over the triangulated points, when the epipolar model wins
    min_parallax_floor_deg: float = 1.0  # the lowest gate leaving points allow (ORB-SLAM's minimum parallax)
    max_homography_ratio: float = 0.45  # S_H / (S_H + S_F) above this: the homography explains as well
    window: float = 0.0625  # search window, share of the image width (40 px at 640)
    max_s: float = 2.0  # seconds before giving up on a reference and picking a new one
    image_width: int = 640  # set from the first frame


@dataclass
class TwoViewMap:
    """Result of initialisation: the second camera relative to the first, and the points."""

    T_cur_ref: np.ndarray  # 4x4, reference camera -> current camera (unit-free translation)
    ref_idx: np.ndarray  # keypoint indices in the reference
    cur_idx: np.ndarray  # keypoint indices in the current frame
    points: np.ndarray  # (N, 3) in the reference camera frame
    min_points: int  # points the pair needs (the two-view BA keeps it only with as many good)


def triangulate(K: np.ndarray, T1: np.ndarray, T2: np.ndarray, uv1: np.ndarray, uv2: np.ndarray) -> np.ndarray:
    """Linear triangulation of pixel pairs seen from world-to-camera poses T1, T2; (N, 3) world points."""
    X = cv2.triangulatePoints(K @ T1[:3], K @ T2[:3], uv1.T.astype(np.float64), uv2.T.astype(np.float64))
    w = X[3]
    w = np.where(np.abs(w) < 1e-12, 1e-12, w)
    return (X[:3] / w).T


def parallax_deg(c1: np.ndarray, c2: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Angle (degrees) at each point between the rays to two camera centres."""
    a, b = X - c1, X - c2
    cos = (a * b).sum(1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1) + 1e-12)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def homography_ratio(K: np.ndarray, E: np.ndarray, p1: np.ndarray, p2: np.ndarray, sigma: float = 1.0) -> float:
    """ORB-SLAM's model selection ``S_H / (S_H + S_F)``: how much better a homography explains the
    matches than the epipolar geometry of ``E``. Each model scores ``sum(chi2 - e^2/sigma^2)``
    over the matches inside its bound, both directions; the fundamental matrix's error is 1-D, so
    it is bounded at one degree of freedom but scored against the homography's constant (ORB-SLAM)."""
    if len(p1) < 8:
        return 1.0
    H, _ = cv2.findHomography(p1, p2, cv2.RANSAC, 2.0 * sigma)
    s_h = 0.0
    if H is not None and abs(np.linalg.det(H)) > 1e-12:
        for a, b, M in ((p1, p2, H), (p2, p1, np.linalg.inv(H))):
            q = np.c_[a, np.ones(len(a))] @ M.T
            e2 = np.sum((q[:, :2] / q[:, 2:] - b) ** 2, axis=1) / sigma**2
            s_h += float(np.sum(np.where(e2 < CHI2_2DOF, CHI2_2DOF - e2, 0.0)))
    Ki = np.linalg.inv(K)
    F = Ki.T @ E @ Ki
    s_f = 0.0
    for a, b, M in ((p1, p2, F), (p2, p1, F.T)):
        line = np.c_[a, np.ones(len(a))] @ M.T  # epipolar lines in the other image
        d2 = (np.sum(line[:, :2] * b, axis=1) + line[:, 2]) ** 2 / (np.sum(line[:, :2] ** 2, axis=1) + 1e-12)
        e2 = d2 / sigma**2
        s_f += float(np.sum(np.where(e2 < CHI2_1DOF, CHI2_2DOF - e2, 0.0)))
    return s_h / max(s_h + s_f, 1e-12)


def sampson_px(K: np.ndarray, E: np.ndarray, p1: np.ndarray, p2: np.ndarray) -> np.ndarray:
    """First-order geometric distance (pixels, both images together) of each match to the
    epipolar geometry of ``E``."""
    Ki = np.linalg.inv(K)
    F = Ki.T @ E @ Ki
    x1, x2 = np.c_[p1, np.ones(len(p1))], np.c_[p2, np.ones(len(p2))]
    l2, l1 = x1 @ F.T, x2 @ F  # epipolar lines in image 2 and image 1
    num = np.sum(x2 * l2, axis=1)
    den = np.sqrt(l2[:, 0] ** 2 + l2[:, 1] ** 2 + l1[:, 0] ** 2 + l1[:, 1] ** 2) + 1e-12
    return num / den


def _essential(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    return tx @ R


def refine_motion(
    K: np.ndarray, p1: np.ndarray, p2: np.ndarray, R: np.ndarray, t: np.ndarray, scale: float, rounds: int = 3
) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) refined on the Sampson distance of ALL matches under a Cauchy loss of ``scale``
    pixels (LO-RANSAC's local optimisation, done on the whole set: a minimal-sample model fits the
    points it was drawn from and can leave the rest just outside the threshold)."""
    t = t.ravel() / np.linalg.norm(t)
    for _ in range(rounds):
        b1 = np.cross(t, [1.0, 0.0, 0.0] if abs(t[0]) < 0.9 else [0.0, 1.0, 0.0])
        b1 /= np.linalg.norm(b1)
        b2 = np.cross(t, b1)

        def motion(x: np.ndarray, R0=R, t0=t, b1=b1, b2=b2) -> tuple[np.ndarray, np.ndarray]:
            tt = t0 + x[3] * b1 + x[4] * b2
            return Rotation.from_rotvec(x[:3]).as_matrix() @ R0, tt / np.linalg.norm(tt)

        fit = least_squares(
            lambda x: sampson_px(K, _essential(*motion(x)), p1, p2), np.zeros(5), loss="cauchy", f_scale=scale
        )
        R, t = motion(fit.x)
    return R, t


def relative_pose(
    K: np.ndarray, p1: np.ndarray, p2: np.ndarray, inlier_px: float = 1.0, loss_px: float = 2.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """The essential matrix of two views' matches and the motion it gives: (E, R, t, the inliers
    in front of both cameras), or None.

    Plain RANSAC's best minimal-sample model can trade rotation for translation when far points
    outnumber near ones and are matched more precisely, and leave out the near points that carry
    the translation. So that model only seeds a robust refinement over every match
    (:func:`refine_motion`, Cauchy at ``loss_px``), and a match is an inlier when it is within
    ``inlier_px`` (Sampson) of either model: the refined one takes back the near points, and the
    matches RANSAC found consistent are not lost to a refinement that moved little.
    """
    E, mask = cv2.findEssentialMat(p1, p2, K, method=cv2.RANSAC, prob=0.999, threshold=inlier_px)
    if E is None or E.shape != (3, 3):
        return None
    ransac = mask.ravel() > 0
    _, R, t, _ = cv2.recoverPose(E, p1, p2, K, mask=mask.copy())
    R, t = refine_motion(K, p1, p2, R, t, loss_px)
    E = _essential(R, t)
    inliers = ransac | (np.abs(sampson_px(K, E, p1, p2)) < inlier_px)
    _, R, t, mask = cv2.recoverPose(E, p1, p2, K, mask=inliers.astype(np.uint8)[:, None])
    return E, R, t, mask.ravel() > 0


class Initializer:
    """Feed frames with :meth:`add`; it returns a :class:`TwoViewMap` once one is found."""

    def __init__(self, K: np.ndarray, config: InitConfig | None = None):
        self.K = K
        self.config = config or InitConfig()
        self.ref: Features | None = None
        self.ref_frame = -1
        self.ref_stamp = 0
        self.prev_xy: np.ndarray | None = None
        self.gate_deg = self.config.min_parallax_deg  # parallax this reference needs (module docstring)
        self.reached_deg = 0.0  # highest median parallax of a pair with enough points, this reference

    def reset(self) -> None:
        self.ref = None
        self.prev_xy = None

    def _set_reference(self, feats: Features, frame_index: int, stamp_ns: int, dwindled: bool = False) -> None:
        c = self.config
        if dwindled and self.reached_deg > 0:  # its points left before its parallax was enough
            self.gate_deg = float(np.clip(self.reached_deg, c.min_parallax_floor_deg, c.min_parallax_deg))
        self.ref, self.ref_frame, self.ref_stamp = feats, frame_index, stamp_ns
        self.prev_xy, self.reached_deg = feats.xy.copy(), 0.0

    def add(self, feats: Features, frame_index: int, stamp_ns: int = 0) -> TwoViewMap | None:
        c = self.config
        expired = self.ref is not None and stamp_ns - self.ref_stamp > c.max_s * 1e9
        if len(feats) < c.min_features:
            if expired:
                self.reset()
            return None
        if self.ref is None:
            self._set_reference(feats, frame_index, stamp_ns)
            return None
        index = KeypointIndex(feats.xy, feats.octave, feats.desc)
        radius = np.full(len(self.ref), c.window * c.image_width)
        ri, ci, _ = index.search(self.prev_xy, self.ref.desc, radius, level=self.ref.octave.astype(np.int16), ratio=0.9)
        keep = rotation_consistent(self.ref.angle[ri], feats.angle[ci])
        ri, ci = ri[keep], ci[keep]
        dwindled = len(ri) < c.min_matches * len(self.ref)
        if dwindled or expired:
            # too little overlap left with the reference, or too long: start again from this frame
            self._set_reference(feats, frame_index, stamp_ns, dwindled)
            return None
        self.prev_xy[ri] = feats.xy[ci]
        gate = motion_gate = self.gate_deg
        if len(ri) < 2 * c.min_matches * len(self.ref):
            motion_gate = c.min_parallax_floor_deg
            if self.reached_deg > 0:
                # the points are leaving: a pair at the best parallax reached so far will not be beaten
                gate = max(c.min_parallax_floor_deg, min(gate, self.reached_deg))
        return self._reconstruct(ri, ci, feats, gate, motion_gate)

    def _reconstruct(
        self, ri: np.ndarray, ci: np.ndarray, feats: Features, gate: float, motion_gate: float
    ) -> TwoViewMap | None:
        c = self.config
        min_points = max(c.min_points_floor, int(c.min_points * len(self.ref)))
        p1 = self.ref.xy[ri].astype(np.float64)
        p2 = feats.xy[ci].astype(np.float64)
        # cheap test first: without pixel motion there is no parallax to find (nor to note as reached);
        # at the floor's parallax, so that a car's reached parallax is measured. Pixel motion is not
        # parallax (a turn can cancel a translation's): a pair is taken only with the motion of its
        # gate (``motion_gate``, the floor's once the points leave; module docstring)
        motion = float(np.median(np.linalg.norm(p1 - p2, axis=1))) / self.K[0, 0]
        if motion < 0.5 * np.radians(c.min_parallax_floor_deg):
            return None
        found = relative_pose(self.K, p1, p2)
        if found is None:
            return None
        E, R, t, inl = found
        if inl.sum() < min_points:
            return None
        T1 = np.eye(4)
        T2 = np.eye(4)
        T2[:3, :3], T2[:3, 3] = R, t.ravel()
        X = triangulate(self.K, T1, T2, p1[inl], p2[inl])
        z1 = X[:, 2]
        z2 = (X @ R.T + t.ravel())[:, 2]
        c2 = -R.T @ t.ravel()
        par = parallax_deg(np.zeros(3), c2, X)
        e1 = _reproj(self.K, T1, X, p1[inl])
        e2 = _reproj(self.K, T2, X, p2[inl])
        scale = 1.2 ** np.maximum(self.ref.octave[ri[inl]], feats.octave[ci[inl]])
        good = (z1 > 0) & (z2 > 0) & (e1 < 2.0 * scale) & (e2 < 2.0 * scale) & (par > 0.2 * self.gate_deg)
        if good.sum() < min_points:
            return None
        median = float(np.median(par[good]))
        self.reached_deg = max(self.reached_deg, median)
        if median < gate or motion < 0.5 * np.radians(motion_gate):
            return None
        if median < 2.0 * gate and homography_ratio(self.K, E, p1, p2) > c.max_homography_ratio:
            return None  # a homography explains the matches as well: a turn or a plane, not this parallax
        idx = np.flatnonzero(inl)[good]
        return TwoViewMap(T2, ri[idx], ci[idx], X[good], min_points)


def _reproj(K: np.ndarray, T_cw: np.ndarray, X: np.ndarray, uv: np.ndarray) -> np.ndarray:
    proj, _ = project(K, inv(T_cw), X)
    return np.linalg.norm(proj - uv, axis=1)
