"""SE(3)/Sim(3) helpers, pinhole projection and TUM trajectories, shared by all operators.

Poses are 4x4 float64 ``T_a_b`` mapping points from frame b to frame a. Quaternions are
``(qx, qy, qz, qw)`` as in the TUM format.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def se3(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``[[R, t], [0, 1]]``; stacks of R (..., 3, 3) and t (..., 3) give a stack of poses."""
    R = np.asarray(R, dtype=np.float64)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = np.asarray(t, dtype=np.float64).reshape(R.shape[:-2] + (3,))
    T[..., 3, 3] = 1.0
    return T


def inv(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (or a batch, shape (..., 4, 4))."""
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -Rt @ t
    out[..., 3, 3] = 1.0
    return out


def transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply ``T`` to (N, 3) points."""
    points = np.asarray(points, dtype=np.float64)
    return points @ T[:3, :3].T + T[:3, 3]


def project(K: np.ndarray, T_world_cam: np.ndarray, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N, 2) and depths (N,) of world points seen from a camera pose."""
    pc = transform(inv(T_world_cam), points_world)
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (pc[:, :2] / z[:, None]) * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])
    return uv, z


def sight_ray(K: np.ndarray, T_world_cam: np.ndarray, uv: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """The camera centre and the world direction of the ray through pixel ``uv``, scaled to a
    camera-frame z of 1: the point at depth ``s`` on it is ``c + s * d``."""
    return T_world_cam[:3, 3], T_world_cam[:3, :3] @ np.linalg.solve(K, [uv[0], uv[1], 1.0])


def ray_at_height(c: np.ndarray, d: np.ndarray, z: float, min_dz: float = 1e-6) -> np.ndarray | None:
    """Where the ray ``c + t d`` (t > 0) reaches height ``z``; None if it never does, or runs so
    nearly level (``|d_z| < min_dz``) that the point is not worth trusting."""
    if abs(d[2]) < min_dz or (z - c[2]) / d[2] <= 0:
        return None
    return c + (z - c[2]) / d[2] * d


def floor_ray(K: np.ndarray, T_world_cam: np.ndarray, uv: tuple[float, float]) -> np.ndarray | None:
    """Where the sight ray through pixel ``uv`` meets the floor (z = 0), or None if it never does."""
    return ray_at_height(*sight_ray(K, T_world_cam, uv), 0.0)


def sight_rays(K: np.ndarray, T_world_cam: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`sight_ray` for many observations: camera centres and world directions (camera-frame
    z = 1) of the rays through pixels ``uv`` (M, 2), one pose ``T_world_cam`` (M, 4, 4) each."""
    rays = np.c_[np.asarray(uv, np.float64), np.ones(len(uv))] @ np.linalg.inv(K).T
    return T_world_cam[:, :3, 3], np.einsum("mij,mj->mi", T_world_cam[:, :3, :3], rays)


def people_on_floor(K: np.ndarray, T_world_cam: np.ndarray, foot: np.ndarray, head: np.ndarray,
                    min_dz: float = 1e-6) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Floor points (N, 3) and heights (N,) of people seen at ``foot`` and ``head`` pixels (N, 2)
    by cameras ``T_world_cam`` (N, 4, 4), and which are valid (N,): the foot's ray meets the floor
    (as :func:`ray_at_height`) and the head's ray passes the vertical through that point ahead
    of the camera. The height is where the head's ray comes closest to that vertical."""
    c, d = sight_rays(K, T_world_cam, foot)
    _, e = sight_rays(K, T_world_cam, head)
    steep = np.abs(d[:, 2]) >= min_dz
    t = np.where(steep, -c[:, 2] / np.where(steep, d[:, 2], 1.0), -1.0)
    point = c + t[:, None] * d
    point[:, 2] = 0.0
    exy = e[:, :2]
    mu = ((point[:, :2] - c[:, :2]) * exy).sum(1) / np.maximum((exy ** 2).sum(1), 1e-12)
    return point, c[:, 2] + mu * e[:, 2], steep & (t > 0) & (mu > 0)


def rotation_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def quat_from_R(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (qx, qy, qz, qw) with qw >= 0."""
    m = R
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def R_from_quat(q: np.ndarray) -> np.ndarray:
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def floor_frame(T_world_cam: np.ndarray) -> np.ndarray:
    """The floor-aligned frame anchored at a camera: ``T_world_anchor``.

    Origin: the floor point (z = 0) below the camera centre. x: the optical axis projected on the
    floor. z: world up. SLAM's map frame is this frame of its first keyframe; to compare with ground
    truth, express the truth in the same anchor (``inv(floor_frame(T_gt_first)) @ T_gt``).
    """
    c = T_world_cam[:3, 3]
    forward = T_world_cam[:3, 2]
    yaw = float(np.arctan2(forward[1], forward[0]))
    return se3(rotation_z(yaw), [c[0], c[1], 0.0])


def write_tum(path: str | Path, stamps_s: np.ndarray, poses: np.ndarray) -> None:
    """Write ``t tx ty tz qx qy qz qw`` lines (evo's TUM format) for (N, 4, 4) poses."""
    with open(path, "w", encoding="utf-8") as f:
        for t, T in zip(stamps_s, poses):
            q = quat_from_R(T[:3, :3])
            x, y, z = T[:3, 3]
            f.write(f"{t:.6f} {x:.6f} {y:.6f} {z:.6f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n")


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Stamps (N,) and poses (N, 4, 4) from a TUM trajectory file (comments with '#' skipped)."""
    rows = []
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            rows.append([float(v) for v in line.replace(",", " ").split()])
    data = np.array(rows, dtype=np.float64).reshape(-1, 8)
    poses = np.array([se3(R_from_quat(r[4:8]), r[1:4]) for r in data]).reshape(-1, 4, 4)
    return data[:, 0], poses


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """R, t, s minimising ``|dst - (s R src + t)|`` over (N, 3) point sets (Umeyama 1991).

    Stacks of point sets (..., N, 3) give stacks of R, t and s (a RANSAC's hypotheses at once);
    a degenerate set (its points coincide) gets a non-finite s, with no warning."""
    mu_s, mu_d = src.mean(-2), dst.mean(-2)
    xs, xd = src - mu_s[..., None, :], dst - mu_d[..., None, :]
    U, D, Vt = np.linalg.svd(np.swapaxes(xd, -1, -2) @ xs / src.shape[-2])
    sign = np.ones_like(D)
    sign[..., 2] = np.where(np.linalg.det(U) * np.linalg.det(Vt) < 0, -1.0, 1.0)
    R = (U * sign[..., None, :]) @ Vt
    if with_scale:
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (D * sign).sum(-1) / xs.var(-2).sum(-1)
    else:
        s = np.ones(D.shape[:-1])
    t = mu_d - ((s[..., None, None] * R) @ mu_s[..., None])[..., 0]
    return (R, t, float(s)) if src.ndim == 2 else (R, t, s)


def sim3(R: np.ndarray, t: np.ndarray, s: float) -> np.ndarray:
    """A similarity as a 4x4 matrix ``[[s R, t], [0, 1]]``: ``p' = s R p + t`` (or a stack)."""
    S = se3(R, t)
    S[..., :3, :3] *= np.asarray(s)[..., None, None]
    return S


def sim3_scale(S: np.ndarray) -> float | np.ndarray:
    """The scale of a similarity matrix (of each, for a stack)."""
    s = np.cbrt(np.linalg.det(S[..., :3, :3]))
    return float(s) if s.ndim == 0 else s


def inv_sim3(S: np.ndarray) -> np.ndarray:
    """Inverse of a similarity matrix, or of each in a stack (a rigid transform is the case s = 1)."""
    s = np.asarray(sim3_scale(S))[..., None]
    Rt = np.swapaxes(S[..., :3, :3] / s[..., None], -1, -2)
    return sim3(Rt, -(Rt @ S[..., :3, 3:])[..., 0] / s, 1.0 / s[..., 0])


def pose_in_transformed_world(T_cw: np.ndarray, S_new_old: np.ndarray) -> np.ndarray:
    """A camera pose ``T_cw`` after the world is moved by the similarity ``S_new_old``.

    The camera frame stays rigid (its units follow the world's new scale): points keep projecting
    to the same pixels.
    """
    s = sim3_scale(S_new_old)
    R = S_new_old[:3, :3] / s
    out = np.eye(4)
    out[:3, :3] = T_cw[:3, :3] @ R.T
    out[:3, 3] = s * T_cw[:3, 3] - out[:3, :3] @ S_new_old[:3, 3]
    return out
