"""Two-view initialisation on synthetic views: a forward drive starts, model selection tells a
turn from a translation, a reference whose points leave the view before its parallax is reached hands the
parallax it reached to the next one instead of cycling forever, and the relative pose holds when far
points outnumber the near ones that carry the translation."""

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from operators.geometry import inv, se3
from operators.slam.initializer import InitConfig, Initializer, homography_ratio, relative_pose
from tests.operators.slam.synthetic import K, camera, descriptors, observe, room_points


def _feed(init: Initializer, poses: list[np.ndarray], seed: int = 0):
    rng = np.random.default_rng(seed)
    points = room_points(rng, 1500)
    desc = descriptors(rng, len(points))
    for i, T in enumerate(poses):
        feats, _ = observe(T, points, desc, rng)
        tv = init.add(feats, i, int(i * 1e8))
        if tv is not None:
            return i, tv
    return None, None


def test_a_forward_drive_initialises_with_the_motion_found():
    """A car's camera: straight ahead, 0.1 m a frame (the points ahead barely move in the image)."""
    poses = [camera(0.1 * i, 0.0) for i in range(20)]
    frame, tv = _feed(Initializer(K, InitConfig()), poses)
    assert frame is not None and tv is not None
    t = tv.T_cur_ref[:3, 3] / np.linalg.norm(tv.T_cur_ref[:3, 3])
    true = (inv(poses[frame]) @ poses[0])[:3, 3]
    assert t @ (true / np.linalg.norm(true)) > 0.99


def test_model_selection_tells_a_turn_from_a_translation():
    """ORB-SLAM's S_H / (S_H + S_F): a turn on the spot is a homography, a drive through a room is not."""
    rng = np.random.default_rng(1)
    points = room_points(rng, 1500)
    desc = descriptors(rng, len(points))

    def ratio(T_second: np.ndarray) -> float:
        a, ia = observe(camera(0.0, 0.0), points, desc, rng)
        b, ib = observe(T_second, points, desc, rng)
        common, ka, kb = np.intersect1d(ia, ib, return_indices=True)
        p1, p2 = a.xy[ka].astype(float), b.xy[kb].astype(float)
        E, _ = cv2.findEssentialMat(p1, p2, K, method=cv2.RANSAC, prob=0.999, threshold=1.0)
        return homography_ratio(K, E[:3], p1, p2)

    assert ratio(camera(0.0, 0.0, yaw=np.radians(3.0))) > InitConfig().max_homography_ratio
    assert ratio(camera(0.3, 0.2)) < InitConfig().max_homography_ratio


def test_a_dwindling_reference_hands_its_parallax_to_the_next():
    """Parallax demanded far beyond what the view allows before its points leave (10 deg while the
    camera sweeps sideways past the room): the first reference resets, the next one's gate is the
    parallax the first reached, and the map starts."""
    init = Initializer(K, InitConfig(min_parallax_deg=10.0, min_parallax_floor_deg=0.5, min_matches=0.5))
    poses = [camera(0.0, -0.08 * i, yaw=np.radians(-1.0 * i)) for i in range(40)]
    frame, tv = _feed(init, poses)
    assert frame is not None and tv is not None
    assert init.config.min_parallax_floor_deg <= init.gate_deg < 10.0


def test_relative_pose_keeps_the_near_points_when_far_ones_outnumber_them():
    """test_robot_flow's clip starts on such a pair: an 11 cm sideways step turning 2.8 deg, walls
    4-6 m away matched to 0.5 px, the floor 1-3.5 m ahead, more blurred (1 px). Plain RANSAC's
    model was up to 1.2 deg off here and left the floor out (a map built on it never fitted its
    floor in 5 s); refined on every match, it is within 0.5 deg and keeps most floor points."""
    R = Rotation.from_rotvec(np.radians([0.0, 2.8, 0.0])).as_matrix()
    T_cur_ref = se3(R, [-0.11, 0.0, 0.003])
    errors, near_kept = [], []
    for seed in range(20):
        rng = np.random.default_rng(seed)
        far = np.c_[rng.uniform(-3, 3, 230), rng.uniform(-1.8, 0.8, 230), rng.uniform(4, 6, 230)]
        near = np.c_[rng.uniform(-1.2, 1.2, 130), np.full(130, 0.85), rng.uniform(1.2, 3.5, 130)]  # camera frame
        X = np.r_[far, near]
        noise = np.r_[np.full(230, 0.5), np.full(130, 1.0)][:, None]
        uv = [(Y @ K.T)[:, :2] / (Y @ K.T)[:, 2:] for Y in (X, X @ R.T + T_cur_ref[:3, 3])]
        p1, p2 = (u + rng.normal(0.0, 1.0, u.shape) * noise for u in uv)
        _, R_est, _, inliers = relative_pose(K, p1, p2)
        errors.append(np.degrees(np.arccos(np.clip((np.trace(R_est @ R.T) - 1) / 2, -1, 1))))
        near_kept.append(inliers[230:].mean())
    assert max(errors) < 0.5, np.round(errors, 2)
    assert min(near_kept) > 0.5
