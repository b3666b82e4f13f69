"""HO3: occlusion verdicts from masks and tracked features, id pairs, and their rasterisation."""

from __future__ import annotations

import numpy as np
import pytest

from operators.geometry import project, rotation_z, se3, transform
from operators.mapping.gridmap import world_to_cell
from operators.mapping.ho3 import Ho3Mapper, PairStore, classify
from operators.mapping.slammap import SlamMap
from operators.messages import (
    BEHIND,
    FREE,
    IN_FRONT,
    UNDECIDED,
    CameraPose,
    Intrinsics,
    Keyframe,
    MapPoints,
    OcclusionVerdicts,
    PackedMask,
    PoseGraphUpdate,
    Track,
    Tracks,
)
from runtime.operator import ParamError
from tests.operators.mapping.recorded import recorded_run

pytestmark = pytest.mark.xdist_group("recorded_run")  # one worker records the run both modules use

K = Intrinsics.from_fov(640, 480, 70.0).K
T_CAM = se3(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]), [0.0, 0.0, 0.85])
FRONT, BACK, ASIDE = 10, 11, 12
POINTS = np.array(
    [
        [2.0, 0.25, 0.5],  # a table edge between camera and person (on the same ray)
        [4.8, 0.6, 1.0],  # a cabinet behind the person
        [4.0, 1.6, 1.0],
    ]
)  # something off to the side


def uv(p):
    out, _ = project(K, T_CAM, np.array([p], np.float64))
    return out[0]


def person_track(xy=(4.0, 0.5), height=1.8, table=0.7) -> Track:
    """A person at ``xy``, hidden below ``table`` metres: amodal box, visible-pixel mask."""
    head, foot, knee = uv([*xy, height]), uv([*xy, 0.0]), uv([*xy, table])
    x0, x1 = int(head[0] - 25), int(head[0] + 25)
    y0, y1 = int(head[1]), int(np.ceil(foot[1]))
    crop = np.zeros((y1 - y0, x1 - x0), bool)
    crop[: int(knee[1]) - y0, 5:-5] = True  # visible down to the table top
    box = np.array([x0, y0, x1, y1], np.float32)
    return Track(1, box, "confirmed", 10, 10, 1.0, PackedMask.from_crop(crop, x0, y0), tuple(head), tuple(foot))


def mapper() -> Ho3Mapper:
    op = Ho3Mapper({})
    op.setup()
    op.on_input("keyframes", Keyframe(0, 0, T_CAM, np.zeros((0, 2), np.float32), np.zeros(0, np.int64)))
    op.on_input("map_points", MapPoints(1, np.array([FRONT, BACK, ASIDE]), POINTS, np.array([3, 3, 3])))
    return op


def test_classify_front_behind_undecided():
    crop = np.zeros((60, 20), bool)
    crop[:40, 5:15] = True  # legs hidden below row 40
    box = np.array([100, 200, 120, 260], np.float32)
    pts = np.array([[110, 250], [110, 220], [110, 221], [102, 220], [118, 250]], np.float64)
    tracked = np.array([True, False, True, True, False])
    states = classify(crop, crop, 100, 200, box, pts, tracked)
    assert states.tolist() == [IN_FRONT, BEHIND, UNDECIDED, UNDECIDED, UNDECIDED]


def test_a_person_between_a_table_and_a_cabinet_makes_a_pair_and_free_floor():
    op = mapper()
    op.on_input(
        "pose",
        CameraPose(
            frame_index=0,
            T_world_cam=T_CAM,
            state="tracking",
            point_ids=np.array([FRONT, ASIDE]),
            keypoints=np.zeros((2, 2), np.float32),
        ),
    )
    op.on_input("tracks", Tracks(0, [person_track()], 640, 480))
    (msg,) = op.context.outputs("verdicts")
    assert isinstance(msg, OcclusionVerdicts) and msg.pairs.tolist() == [[FRONT, BACK]]
    verdict = dict(zip(msg.humans[0].point_ids.tolist(), msg.humans[0].states.tolist()))
    assert verdict == {FRONT: IN_FRONT, BACK: BEHIND}  # the side point projects outside the box
    op.publish()
    grid = op.context.outputs("grid")[-1]
    r, c = world_to_cell(grid, [[4.0, 0.5]])[0]
    assert grid.cells[r, c] == FREE  # where the person stood
    r, c = world_to_cell(grid, [[1.0, 0.5]])[0]
    assert grid.cells[r, c] != FREE  # nothing said about the floor before the table


def test_pairs_are_ids_a_pose_graph_update_only_rerasterises():
    op = mapper()
    op.on_input("pose", CameraPose(frame_index=0, T_world_cam=T_CAM, state="tracking", point_ids=np.array([FRONT])))
    op.on_input("tracks", Tracks(0, [person_track()], 640, 480))
    G = se3(rotation_z(np.pi / 2), [0.0, 0.0, 0.0])
    op.on_input(
        "pose_graph",
        PoseGraphUpdate(
            2, "loop_closure", np.array([0]), (G @ T_CAM)[None], np.array([FRONT, BACK, ASIDE]), transform(G, POINTS)
        ),
    )
    grid = op.context.outputs("grid")[-1]
    r, c = world_to_cell(grid, transform(G, np.array([[4.0, 0.5, 0.0]]))[:, :2])[0]
    assert grid.cells[r, c] == FREE and len(op.store) == 1


def test_pairs_of_points_slam_removed_are_forgotten():
    """A looped run makes new points and SLAM culls old ones: the pairs follow SLAM's map. A
    pair with an id newer than the map's (its map points still on the way: fusion) stays."""
    slam = SlamMap()
    slam.update_points(MapPoints(1, np.array([FRONT, BACK, ASIDE]), POINTS, np.array([3, 3, 3])))
    store = PairStore()
    pairs = np.array([[FRONT, BACK], [ASIDE, BACK], [FRONT, 99]])
    store.add(OcclusionVerdicts(0, pairs=pairs, pair_tracks=np.zeros(3, np.int64), width=0.5, trim_m=0.1))
    store.forget_removed(slam)
    assert len(store) == 3
    slam.update_points(MapPoints(2, np.array([20]), np.zeros((1, 3)), np.array([3]), removed_ids=np.array([ASIDE])))
    store.forget_removed(slam)
    assert sorted(store.pairs) == [(FRONT, BACK), (FRONT, 99)]


def test_seen_feature_inside_the_mask_is_no_evidence():
    op = mapper()
    op.on_input(
        "pose", CameraPose(frame_index=0, T_world_cam=T_CAM, state="tracking", point_ids=np.array([FRONT, BACK]))
    )
    op.on_input("tracks", Tracks(0, [person_track()], 640, 480))
    (msg,) = op.context.outputs("verdicts")
    assert len(msg.pairs) == 0


def test_pairs_bracket_the_true_people_in_a_recorded_run():
    """On the sim: the floor segment of most pairs passes near where a person really stood."""
    run = recorded_run()
    slam_points = {}
    for port, m in run.log:
        if port == "map_points":
            slam_points.update(zip(m.ids.tolist(), m.positions))
    pairs = np.concatenate([m.pairs for p, m in run.log if p == "ho3" and len(m.pairs)])
    assert len(pairs) >= 20
    from operators.geometry import inv
    from operators.sim import load_scene

    scene = load_scene("I", seed=0, duration_s=6.0)
    to_anchor = inv(scene.anchor(0))
    feet = np.concatenate([transform(to_anchor, np.c_[w.xy[:180], np.zeros(180)])[:, :2] for w in scene.walks])
    a = np.array([slam_points[i][:2] for i in pairs[:, 0]])
    b = np.array([slam_points[i][:2] for i in pairs[:, 1]])
    d = b - a
    t = np.clip(np.einsum("nkj,nj->nk", feet[None] - a[:, None], d) / np.maximum((d * d).sum(1), 1e-9)[:, None], 0, 1)
    closest = np.linalg.norm(a[:, None] + t[..., None] * d[:, None] - feet[None], axis=2).min(1)
    assert np.median(closest) < 0.3


def test_bad_params_are_refused_naming_the_param_and_its_bound():
    with pytest.raises(ParamError, match=r"param 'pairs_per_person': must be >= 1; got 0"):
        Ho3Mapper({"pairs_per_person": 0})
    with pytest.raises(ParamError, match=r"param 'max_pair_m': must be > 0; got -1\.0"):
        Ho3Mapper({"max_pair_m": -1.0})
