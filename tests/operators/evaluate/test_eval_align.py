"""Maps built in SLAM's own frame, brought into the truth's by the camera's trajectory."""

from __future__ import annotations

import json

import numpy as np
import pytest

from operators.evaluate.align import PlanarAlignment, align_trajectory, map_in_truth_frame
from operators.evaluate.cli import main as eval_main
from operators.evaluate.report import table_text
from operators.geometry import write_tum
from operators.mapping.gridmap import resample, save_map_server
from operators.messages import FREE, UNKNOWN, CameraPose, FrameTruth, GridMap, Keyframe, MapScores, PoseGraphUpdate
from tests.operators.evaluate.test_eval_operator import gmap, make, room

# SLAM's frame: anchored at its first keyframe, here 35 degrees and (1.2, 0.8) m from the truth's
SLAM_IN_TRUTH = PlanarAlignment(np.radians(35.0), (1.2, 0.8), 0, 0.0)


def _pose(xy) -> np.ndarray:
    T = np.eye(4)
    T[:2, 3], T[2, 3] = xy, 0.85
    return T


def _lap(n: int = 200) -> np.ndarray:
    """The observer's camera centres in the truth's frame: a lap around the room's table."""
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([3.0 + 2.2 * np.cos(t), 1.5 + 1.1 * np.sin(t)], axis=1)


def _in_slam_frame(xy: np.ndarray) -> np.ndarray:
    return (np.asarray(xy) - SLAM_IN_TRUTH.shift) @ SLAM_IN_TRUTH.matrix[:2, :2]


def test_alignment_recovers_the_frame_and_refuses_a_mirror():
    rng = np.random.default_rng(0)
    true = _lap()
    est = _in_slam_frame(true) + rng.normal(0, 0.02, true.shape)  # 2 cm of SLAM noise
    a = align_trajectory(est, true)
    assert np.degrees(a.yaw_rad) == pytest.approx(35.0, abs=0.5)
    assert a.shift == pytest.approx(SLAM_IN_TRUTH.shift, abs=0.03) and a.rmse_m == pytest.approx(0.028, abs=0.01)
    assert np.abs(a.apply(est) - true).max() < 0.1
    mirrored = align_trajectory(est * [1, -1], true)  # a rigid motion cannot make a mirror image fit
    assert mirrored.rmse_m > 0.5
    with pytest.raises(ValueError, match="10 matched poses"):
        align_trajectory(est[:5], true[:5])


def test_a_map_rotated_into_slams_frame_comes_back_cell_for_cell():
    truth = gmap("truth", room())
    slam = GridMap("fused", 0.1, -4.0, -4.0, np.zeros((90, 90), np.int8))  # a grid wide enough, in SLAM's frame
    slam = resample(truth, slam, like_to_grid=SLAM_IN_TRUTH.matrix)
    slam.surveyed = _in_slam_frame(_lap(8))
    back = map_in_truth_frame(slam, SLAM_IN_TRUTH, truth)
    inner = np.s_[2:-2, 2:-2]  # two turns of nearest-cell lookup move edges by at most a cell
    agree = back.cells[inner] == truth.cells[inner]
    assert agree.mean() > 0.95 and (back.cells[inner] == UNKNOWN).sum() == 0
    assert back.surveyed == pytest.approx(_lap(8), abs=1e-9)


def _slam_run(op, frames: int = 200, keyframes: range | None = None, drift: float = 0.0, lost: int = 0) -> None:
    """The true poses of every frame; SLAM's keyframes, every 10th frame (or ``keyframes``),
    first in a provisional frame (off by 20 degrees), then corrected into its final frame by a
    pose-graph event. ``drift``: SLAM's heading turns by that many degrees over the run (it broke);
    ``lost``: SLAM's states say it lost that many of the frames."""
    true = _lap(frames)
    for f, xy in enumerate(true):
        op.on_input("true_pose", FrameTruth(frame_index=f, T_world_cam=_pose(xy)))
        state = "lost" if f < lost else "tracking"
        op.on_input("pose", CameraPose(frame_index=f, T_world_cam=_pose(xy), state=state))
    final = _in_slam_frame(true)
    turn = np.radians(drift) * np.arange(frames)[:, None] / frames
    final = (
        np.hstack([np.cos(turn), np.sin(turn)]) * final[:, :1] + np.hstack([-np.sin(turn), np.cos(turn)]) * final[:, 1:]
    )
    c, s = np.cos(np.radians(20)), np.sin(np.radians(20))
    ids = list(keyframes if keyframes is not None else range(0, frames, 10))
    for i, kf in enumerate(ids):
        provisional = final[kf] @ np.array([[c, s], [-s, c]])
        op.on_input(
            "keyframes",
            Keyframe(
                keyframe_id=i,
                frame_index=kf,
                T_world_cam=_pose(provisional),
                keypoints=np.zeros((0, 2), np.float32),
                point_ids=np.zeros(0, np.int64),
            ),
        )
    op.on_input(
        "pose_graph",
        PoseGraphUpdate(
            map_version=2,
            reason="floor",
            keyframe_ids=np.arange(len(ids)),
            T_world_cam=np.array([_pose(final[kf]) for kf in ids]),
        ),
    )


def test_map_quality_scores_a_map_built_in_slams_frame():
    truth = gmap("truth", room())
    slam = resample(
        truth, GridMap("fused", 0.1, -4.0, -4.0, np.zeros((90, 90), np.int8)), like_to_grid=SLAM_IN_TRUTH.matrix
    )
    slam.source, slam.surveyed = "fused", _in_slam_frame(_lap(8))

    as_is = make()
    as_is.on_input("truth", truth)
    as_is.on_input("maps", slam)
    as_is.finish()
    unaligned = as_is.context.outputs("scores")[0].scores[0]

    aligned = make(align="trajectory")
    aligned.on_input("truth", truth)
    aligned.on_input("maps", slam)
    _slam_run(aligned)
    aligned.finish()
    msg = aligned.context.outputs("scores")[0]
    assert not msg.error and not msg.slam and "20 poses, yaw +35.00 deg" in msg.alignment
    best = msg.scores[0]
    assert best.source == "fused" and best.failures == best.collisions == 0 and best.index < 0.05
    # the same map taken as if it were in the truth's frame sends users into walls or nowhere
    assert unaligned.failures + unaligned.collisions > 5 and unaligned.index > 10 * best.index


def _scored_on_broken_slam(**run) -> MapScores:
    truth = gmap("truth", room())
    fused = resample(
        truth, GridMap("fused", 0.1, -4.0, -4.0, np.zeros((90, 90), np.int8)), like_to_grid=SLAM_IN_TRUTH.matrix
    )
    fused.source, fused.surveyed = "fused", _in_slam_frame(_lap(8))
    op = make(align="trajectory")
    op.on_input("truth", truth)
    op.on_input("maps", fused)
    _slam_run(op, **run)
    op.finish()
    return op.context.outputs("scores")[0]


def test_a_run_whose_slam_broke_says_so_with_the_reason_and_never_blames_the_truth():
    held = _scored_on_broken_slam(drift=5.0)  # 5 degrees of drift over a lap: SLAM held
    assert not held.slam and held.scores
    bent = _scored_on_broken_slam(drift=120.0)
    assert bent.slam.startswith("trajectory residual") and "x the true path's spread of 1.74 m" in bent.slam
    assert "(the true path's spread 1.74 m)" in bent.alignment
    assert not _scored_on_broken_slam(lost=90).slam  # lost 45 % of the frames: it held most of the run
    lost = _scored_on_broken_slam(lost=130)
    assert (
        lost.slam
        == "tracking lost for most of the run: SLAM held its pose in 35 % of the frames (at least 50 % needed)"
    )
    few = _scored_on_broken_slam(keyframes=range(0, 200, 25))
    assert few.slam == "too few keyframes: 8 matched a true pose, aligning needs 10"
    assert few.scores == [] and few.error == "not scored: SLAM's trajectory cannot place the maps"
    for msg in (bent, lost, few):
        assert "truth" not in msg.error and "radius" not in msg.error
        assert f"SLAM broke: {msg.slam}" in table_text(msg)


def test_align_without_poses_says_what_to_link(tmp_path):
    op = make(align="trajectory", out_dir=str(tmp_path))
    op.on_input("truth", gmap("truth", room()))
    op.on_input("maps", gmap("fused", np.full((30, 60), FREE, np.int8)))
    op.on_input("true_pose", FrameTruth(frame_index=0, T_world_cam=np.full((4, 4), np.nan)))
    op.on_input("pose_graph", PoseGraphUpdate(1, "loop_closure", np.arange(3), np.zeros((2, 4, 4))))
    assert op.rejected == 2
    op.finish()
    msg = op.context.outputs("scores")[0]
    assert msg.scores == [] and "link the keyframes, pose_graph and true_pose inputs" in msg.error
    assert json.loads((tmp_path / "scores.json").read_text())["error"] == msg.error  # a file says why


def test_eval_command_places_a_slam_map_by_pose_or_by_trajectories(tmp_path, capsys):
    truth = gmap("truth", room())
    slam = resample(
        truth, GridMap("fused", 0.1, -4.0, -4.0, np.zeros((90, 90), np.int8)), like_to_grid=SLAM_IN_TRUTH.matrix
    )
    save_map_server(truth, tmp_path / "gt.yaml")
    save_map_server(slam, tmp_path / "fused.yaml")
    stamps = np.arange(200) / 30.0
    true = _lap(200)
    write_tum(tmp_path / "truth.tum", stamps + 0.004, np.array([_pose(xy) for xy in true]))  # clocks 4 ms apart
    write_tum(tmp_path / "slam.tum", stamps, np.array([_pose(xy) for xy in _in_slam_frame(true)]))
    base = [
        "--truth",
        tmp_path / "gt.yaml",
        tmp_path / "fused.yaml",
        "--users",
        30,
        "--radius",
        0.2,
        "--users-in",
        "everywhere",
        "--format",
        "json",
    ]

    def index(*extra) -> tuple[float, str]:
        assert eval_main([str(a) for a in [*base, *extra]]) == 0
        data = json.loads(capsys.readouterr().out)
        return data["maps"][0]["index"], data["alignment"]

    as_is, _ = index()
    by_pose, how = index("--map-pose", "1.2,0.8,35")
    assert by_pose < 0.05 < as_is and how.startswith("placed as given: yaw +35.00 deg")
    by_tum, how = index("--align-tum", tmp_path / "slam.tum", tmp_path / "truth.tum")
    assert by_tum == pytest.approx(by_pose, abs=0.02) and "200 poses, yaw +35.00 deg" in how
    assert eval_main([str(a) for a in [*base, "--map-pose", "1.2;0.8"]]) == 2
    assert "X,Y,YAW_DEG" in capsys.readouterr().err
