"""PfH: foot points from the height model and SLAM's floor, trails, jumps, keyframe-relative storage."""

from __future__ import annotations

import numpy as np
import pytest

from operators.geometry import project, rotation_z, se3
from operators.mapping.pfh import PfhMapper, Trails
from operators.messages import CameraPose, FootObservations, Intrinsics, Keyframe, PoseGraphUpdate, Track, Tracks
from runtime.operator import ParamError

K = Intrinsics.from_fov(640, 480, 70.0).K
# camera 0.85 m above the floor at the origin, looking along +x (OpenCV axes: x right, y down)
T_CAM = se3(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]), [0.0, 0.0, 0.85])


def pixel(p) -> tuple[float, float]:
    uv, z = project(K, T_CAM, np.array([p], np.float64))
    assert z[0] > 0
    return float(uv[0, 0]), float(uv[0, 1])


def person(tid: int, xy, height: float = 1.8, hidden_below: float | None = None) -> Track:
    """A confirmed track whose head and foot project from a person standing at ``xy``.

    ``hidden_below``: a table hides the person below this height, so the lowest visible point
    (what a detector reports as the foot) is the body at that height.
    """
    head = pixel([xy[0], xy[1], height])
    foot = pixel([xy[0], xy[1], hidden_below or 0.0])
    box = np.array([head[0] - 20, head[1], head[0] + 20, foot[1]], np.float32)
    return Track(tid, box, "confirmed", age=10, hits=10, head=head, foot=foot)


def mapper(**params) -> PfhMapper:
    op = PfhMapper(params)
    op.setup()
    op.on_input("keyframes", Keyframe(0, 0, T_CAM, np.zeros((0, 2), np.float32), np.zeros(0, np.int64)))
    return op


def step(op: PfhMapper, frame: int, tracks: list[Track], T=T_CAM) -> None:
    op.on_input("pose", CameraPose(frame_index=frame, T_world_cam=T, state="tracking", reference_keyframe=0))
    op.on_input("tracks", Tracks(frame, tracks, 640, 480))


def world(op: PfhMapper) -> np.ndarray:
    return op.trails.world_points(op.slam)


def test_visible_feet_land_on_the_floor_and_teach_the_height():
    op = mapper()
    for f in range(5):
        step(op, f, [person(1, (4.0, 0.5))])
    assert np.allclose(world(op)[-1], [4.0, 0.5, 0.0], atol=0.02)
    assert op.height_of(1) == pytest.approx(1.8, abs=0.01)


def test_hidden_feet_use_the_head_and_the_learned_height():
    op = mapper()
    for f in range(5):  # walking in the open first: PfH learns this person is 1.80 m
        step(op, f, [person(1, (4.0, 0.5))])
    step(op, 5, [person(1, (4.0, 0.55), hidden_below=0.75)])
    # smoothing halves the 5 cm step; the estimate itself is exact on the learned height
    assert np.allclose(world(op)[-1][:2], [4.0, 0.525], atol=0.01)
    fresh = mapper()
    step(fresh, 0, [person(7, (4.0, 0.5), hidden_below=0.75)])  # never seen whole: assumed 1.70 m
    x = world(fresh)[-1][0]
    assert 4.0 * 0.7 < x < 4.0 * 1.3  # head-ray error from a 10 cm height error, not a floor-ray blow-up


def test_trails_link_and_reject_jumps():
    op = mapper()
    for f in range(6):
        step(op, f, [person(1, (3.0 + 0.03 * f, 0.0))])
    step(op, 6, [person(1, (3.0, 2.5))])  # 2.5 m in one frame: a bad association
    ids, prev, tracks, _, _, _ = op.trails.columns()
    assert len(ids) == 6 and prev[0] == -1 and np.array_equal(prev[1:], ids[:-1])
    for f in (7, 8):
        step(op, f, [person(1, (3.0, 2.5))])
    ids, prev, *_ = op.trails.columns()
    assert len(ids) == 7 and prev[-1] == -1  # three frames there: the person really moved
    cells = op.maps()[0][1]
    assert (cells.cells == 0).sum() > 5


def test_observations_are_keyframe_relative_and_follow_the_pose_graph():
    op = mapper()
    for f in range(5):
        step(op, f, [person(1, (4.0, 0.5 + 0.03 * f))])
    before = world(op).copy()
    G = se3(rotation_z(0.3), [1.0, 2.0, 0.0])
    op.on_input("pose_graph", PoseGraphUpdate(1, "loop_closure", np.array([0]), (G @ T_CAM)[None]))
    after = world(op)
    assert np.allclose(after, before @ G[:3, :3].T + G[:3, 3])
    assert op.reprojections == 1 and op.context.outputs("grid")  # re-published at once
    evidence = op.context.outputs("evidence")
    assert all(isinstance(m, FootObservations) and (m.keyframe_ids == 0).all() for m in evidence)


def test_untracked_frames_and_bad_input_are_skipped():
    op = mapper()
    op.on_input("pose", CameraPose(frame_index=0, T_world_cam=T_CAM, state="lost"))
    op.on_input("tracks", Tracks(0, [person(1, (4.0, 0.5))], 640, 480))
    op.on_input("pose", CameraPose(frame_index=1, T_world_cam=T_CAM, state="tracking"))
    op.on_input("tracks", Tracks(1, [person(1, (4.0, 0.5))], 0, 0))  # no image size: refused
    assert len(op.trails) == 0 and op.rejected == 1
    trails = Trails()
    with pytest.raises(ValueError):
        trails.add(
            FootObservations(
                0, np.array([0]), np.array([-1]), np.array([1]), np.array([0]), np.array([[np.nan, 0.0, 0.0]])
            )
        )
    with pytest.raises(ParamError):
        PfhMapper({"consistency": 0.9}).setup()


def test_people_walking_the_same_aisle_for_hours_keep_a_bounded_trail_and_the_same_map():
    """A looped run: a new person walks the same aisle every loop. Once its cells count
    ``saturate_tracks`` tracks, observations are held back; the map and every cell's evidence up
    to saturation are those of keeping them all."""

    def walk(op: PfhMapper, loops: int) -> None:
        for loop in range(loops):
            for i in range(20):
                step(op, 100 * loop + i, [person(100 + loop, (3.0 + 0.05 * i, 0.4 + 0.02 * np.sin(i + loop)))])
            op.publish()

    bounded, everything = mapper(), mapper(saturate_tracks=0)
    walk(bounded, 30)
    walk(everything, 30)
    assert len(everything.trails) == 600 and len(bounded.trails) < 100, len(bounded.trails)
    assert bounded.saturated > 480 and len(bounded.people) <= 10  # people gone for 30 s are forgotten
    a, b = bounded.count().layers["pfh"][0], everything.count().layers["pfh"][0]
    assert a.shape == b.shape and np.array_equal(np.minimum(a, 3), np.minimum(b, 3))
    assert np.array_equal(bounded.latest["pfh"].cells, everything.latest["pfh"].cells)
