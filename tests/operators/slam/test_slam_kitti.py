"""MonoSlam on the real KITTI clip through ``trailflow slam run``'s image-folder path: it starts
within about a second, tracks every frame after, and the camera height alone gives it metric scale
(the road ahead measured in image pairs: the clip's map holds almost no road points)."""

import json
from pathlib import Path

import numpy as np
import pytest

from operators.geometry import read_tum, umeyama
from operators.slam.cli import main as slam_cli
from operators.slam.metrics import ate

KITTI = ["--set", "image_floor=true"]  # the road gives the map no floor points: measure it in image pairs
CLIP = Path(__file__).resolve().parents[3].parent / "shared" / "data" / "real" / "kitti-clip-a"


@pytest.mark.slow
@pytest.mark.skipif(not CLIP.exists(), reason=f"the real KITTI clip is not at {CLIP}")
def test_kitti_clip_is_tracked_with_metric_scale_from_the_camera_height(tmp_path):
    argv = ["run", str(CLIP / "frames"), "-o", str(tmp_path), "--intrinsics", str(CLIP / "intrinsics.yaml")]
    assert slam_cli([*argv, "--fps", "10", "--camera-height", "1.65"] + KITTI) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["initialised_at_frame"] <= 15 and summary["floor_from_images"]  # within 1.5 s
    stamps, poses = read_tum(tmp_path / "trajectory.tum")
    gt_stamps, gt = read_tum(CLIP / "gt.tum")
    assert len(stamps) - 1 >= 0.9 * (summary["frames"] - summary["initialised_at_frame"])
    true = gt[np.rint(stamps * 10).astype(int)][:, :3, 3]
    assert np.allclose(gt_stamps[np.rint(stamps * 10).astype(int)], stamps, atol=1e-3)
    path = float(np.linalg.norm(np.diff(true, axis=0), axis=1).sum())
    sim3, _ = ate(poses[:, :3, 3], true, with_scale=True)
    _, _, scale = umeyama(poses[:, :3, 3], true, with_scale=True)
    assert sim3 <= 0.01 * path
    assert abs(scale - 1.0) <= 0.05
