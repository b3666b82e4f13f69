"""The real-video protocol: calibration from the first frames only, the fixed pose, the scorers, and
the whole graph on TUD-Stadtmitte (skipped where ../shared/data is absent)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from operators.geometry import inv, project, rotation_z, se3
from operators.messages import FootObservations, Humans, Keyframe, Track, Tracks
from operators.studies.real_video import (
    FixedPose,
    FloorErrors,
    GroundTruth,
    calibrate,
    floor_points,
    main,
    run_protocol,
    trail_map,
)

SHARED = Path(__file__).resolve().parents[3] / ".." / "shared" / "data"
CLIP = SHARED / "real" / "tud-stadtmitte"
MODEL = SHARED / "models" / "yolox_nano.onnx"
W, H = 640, 480


def camera(height=1.6, tilt_deg=4.0, yaw_deg=30.0, at=(-5.0, -3.0)) -> np.ndarray:
    """A camera-to-world pose: optical axis along yaw, tilted down, ``height`` above the floor."""
    t = np.radians(tilt_deg)
    R_level = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)  # camera x right, y down, z forward
    R_tilt = np.array([[1, 0, 0], [0, np.cos(t), np.sin(t)], [0, -np.sin(t), np.cos(t)]])  # axis down
    return se3(rotation_z(np.radians(yaw_deg)) @ R_level @ R_tilt, [at[0], at[1], height])


def synthetic_truth(T: np.ndarray, f: float, frames: int = 40, people: int = 5, seed: int = 0) -> GroundTruth:
    """People walking on the floor, their boxes from a pinhole camera ``T`` with focal length ``f``."""
    rng = np.random.default_rng(seed)
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]])
    rows = []
    for pid in range(people):
        start, v = rng.uniform([2, -3], [10, 5]), rng.uniform(-0.05, 0.05, 2)
        for fr in range(1, frames + 1):
            xy = start + fr * v
            (u, vb), (_, vt) = project(K, T, np.array([[*xy, 0.0], [*xy, 1.75]]))[0]
            w = 0.4 * (vb - vt)
            rows.append((fr, pid, u - w / 2, vt, u + w / 2, vb, *xy))
    r = np.array(rows)
    return GroundTruth(r[:, 0].astype(int), r[:, 1].astype(int), r[:, 2:6], r[:, 6:8])


def test_calibration_recovers_the_camera_and_uses_only_its_frames():
    T, f = camera(), 900.0
    gt = synthetic_truth(T, f)
    cal = calibrate(gt, W, H, frames=12)
    assert cal.focal_px == pytest.approx(f, rel=1e-3)
    assert np.allclose(cal.T_world_cam, T, atol=1e-3)
    assert cal.camera_height == pytest.approx(1.6, abs=1e-3) and cal.tilt_deg == pytest.approx(4.0, abs=0.05)
    assert cal.person_height == pytest.approx(1.75, rel=2e-2) and cal.k == pytest.approx(f * cal.person_height)
    assert cal.boxes == 12 * 5 and cal.rms_px < 1e-3
    later = gt.frames > 12  # what the protocol reports on: corrupting it changes nothing
    spoiled = GroundTruth(
        gt.frames, gt.ids, np.where(later[:, None], gt.boxes + 50, gt.boxes), np.where(later[:, None], -gt.xy, gt.xy)
    )
    assert calibrate(spoiled, W, H, frames=12) == cal
    feet = gt.feet_px()
    assert np.allclose(floor_points(cal, feet, W, H), gt.xy, atol=1e-2)


def test_calibration_refuses_unusable_truth(tmp_path):
    with pytest.raises(ValueError, match="need 8"):
        calibrate(synthetic_truth(camera(), 900.0, frames=1, people=2), W, H, frames=1)
    bad = tmp_path / "gt.txt"
    bad.write_text("1,1,10,10,20,40,1\n")
    with pytest.raises(ValueError, match="columns 8-9"):
        GroundTruth.read(bad)


def test_fixed_pose_is_usable_from_its_first_frame_on():
    T = camera()
    op = FixedPose({"T_world_cam": T.tolist(), "from_frame": 2})
    op.setup()
    for i in range(4):
        op.on_input("humans", Humans(frame_index=i))
    poses = op.context.outputs("pose")
    assert [p.state for p in poses] == ["initialising", "initialising", "tracking", "tracking"]
    assert all(np.array_equal(p.T_world_cam, T) for p in poses)
    (kf,) = op.context.outputs("keyframes")
    assert kf.keyframe_id == 0 and kf.frame_index == 2 and np.array_equal(kf.T_world_cam, T)
    assert len(op.context.outputs("map_points")) == 1
    with pytest.raises(Exception, match="rigid"):
        FixedPose({"T_world_cam": np.diag([2.0, 1, 1, 1]).tolist()}).setup()


def test_floor_errors_pair_points_with_true_people(tmp_path):
    gt_path = tmp_path / "gt.txt"
    gt_path.write_text(
        "1,7,100,100,50,150,1,3.0,4.0,0\n2,7,102,100,50,150,1,3.1,4.0,0\n2,8,400,100,50,150,1,9.0,1.0,0\n"
    )
    op = FloorErrors({"gt": str(gt_path), "from_frame": 1, "out_dir": str(tmp_path)})
    op.setup()
    T_kf = se3(rotation_z(0.3), [1.0, 2.0, 1.5])
    op.on_input(
        "keyframes",
        Keyframe(
            keyframe_id=0,
            frame_index=0,
            T_world_cam=T_kf,
            keypoints=np.zeros((0, 2), np.float32),
            point_ids=np.zeros(0, np.int64),
        ),
    )
    for frame, boxes in ((0, [[100, 100, 150, 250]]), (1, [[101, 100, 152, 250], [600, 10, 630, 60]])):
        op.on_input(
            "tracks",
            Tracks(frame, [Track(i + 1, np.array(b, np.float32), "confirmed", 5) for i, b in enumerate(boxes)], W, H),
        )
    world = np.array([[3.4, 4.0, 0.0], [20.0, 20.0, 0.0]])  # track 1: 0.3 m off person 7; track 2: nobody
    rel = (inv(T_kf) @ np.c_[world, np.ones(2)].T).T[:, :3]
    for frame in (0, 1):  # frame 0 is before from_frame: not scored
        op.on_input(
            "evidence",
            FootObservations(
                frame, np.array([2 * frame, 2 * frame + 1]), np.array([-1, -1]), np.array([1, 2]), np.array([0, 0]), rel
            ),
        )
    op.finish()
    s = json.loads((tmp_path / "floor_errors.json").read_text())
    assert s["points"] == 2 and s["matched"] == 1 and s["unmatched"] == 1
    assert s["median_m"] == pytest.approx(0.3) and s["true_person_frames"] == 2 and s["coverage"] == 0.5


def test_trail_map_covers_the_walked_floor():
    gt = synthetic_truth(camera(), 900.0, frames=30, people=2)
    grid = trail_map(gt)
    free = np.asarray(grid.cells) == 0
    length = sum(np.linalg.norm(gt.xy[gt.ids == i][-1] - gt.xy[gt.ids == i][0]) for i in (0, 1))
    assert free.sum() * 0.01 == pytest.approx(length * 0.4 + 2 * 0.04 * np.pi, rel=0.35)


@pytest.fixture(scope="session")
def tud(tmp_path_factory):
    if not (CLIP / "video.mp4").is_file() or not MODEL.is_file():
        pytest.skip(f"TUD-Stadtmitte clip or YOLOX-Nano not found under {SHARED.resolve()}")
    out = tmp_path_factory.mktemp("real-video")
    return out, run_protocol(CLIP, MODEL, out, progress=False)


@pytest.mark.shared_data
@pytest.mark.slow
def test_tud_stadtmitte_protocol(tud):
    out, s = tud
    c, f, t = s["calibration"], s["floor_error"], s["trail_map"]
    assert s["calibration_frames"] == "1-54" and s["report_frames"] == "55-179"
    # calibrated on the detector's boxes: a partly hidden person's box ends at what hides them
    assert 1.4 < c["camera_height"] < 1.9 and 10 < c["hfov_deg"] < 20 and c["rms_px"] < 10
    assert 1.6 < c["person_height"] < 2.0
    assert s["true_boxes_floor_error"]["median_m"] < 0.15  # the calibration itself is good on unseen frames
    # detector + tracker + PfH on frames the calibration never saw
    assert f["median_m"] < 0.6 and f["p90_m"] < 1.3
    assert f["coverage"] > 0.5 and f["unmatched"] < 0.1 * f["points"]
    assert t["iou"] > 0.25 and t["precision"] > 0.4 and t["users"] == 100
    for name in (
        "summary.json",
        "calibration.json",
        "real_video.yaml",
        "truth_trails.yaml",
        "maps/pfh.yaml",
        "scores/scores.json",
        "tracks.txt",
    ):
        assert (out / name).is_file(), name


def test_cli_errors(tmp_path, capsys):
    assert main([str(tmp_path), "--model", str(tmp_path / "m.onnx")]) == 2
    assert "not found" in capsys.readouterr().err
