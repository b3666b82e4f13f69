"""Fusion: the rule, SLAM-map bookkeeping, re-projection equal to a rebuild, the queryable, OracleSlam."""

from __future__ import annotations

import numpy as np
import pytest

from operators.evaluate.quality import Evaluation
from operators.geometry import rotation_z, se3, transform
from operators.mapping.fusion import TraversabilityFusion
from operators.mapping.fusion_rule import FusionRule, fuse
from operators.mapping.gridmap import load_map_server
from operators.mapping.sfm import SfmMapper, SfmRule
from operators.mapping.slammap import SlamMap
from operators.messages import (
    FREE,
    OCCUPIED,
    UNKNOWN,
    FootObservations,
    FrameTruth,
    GridMap,
    Keyframe,
    MapPoints,
    ObstaclePoints,
    PoseGraphUpdate,
)
from operators.sim import load_scene
from operators.slam.oracle import OracleSlam
from runtime.operator import ParamError
from tests.operators.mapping.recorded import recorded_run

pytestmark = pytest.mark.xdist_group("recorded_run")  # one worker records the run both modules use

G = se3(rotation_z(0.4), [0.7, -0.3, 0.0])  # a loop closure that moves the whole map


def moved(msg, T):
    """A SLAM message as if SLAM had estimated everything moved by the rigid transform T."""
    if isinstance(msg, Keyframe):
        return Keyframe(
            msg.keyframe_id, msg.frame_index, T @ msg.T_world_cam, msg.keypoints, msg.point_ids, msg.map_version
        )
    if isinstance(msg, MapPoints):
        return MapPoints(msg.map_version, msg.ids, transform(T, msg.positions), msg.observations, msg.removed_ids)
    return msg


def fused_maps(fusion: TraversabilityFusion) -> dict[str, GridMap]:
    return {m.source: m for m in fusion.context.outputs("maps")[-4:]}


# ---- the rule ----------------------------------------------------------------------------------


def test_one_sfm_point_yields_to_people_two_do_not():
    points = np.array([[1, 2, 0, 1]], np.float32)
    no_floor = np.zeros_like(points)
    tracks = np.array([[3, 3, 1, 1]], np.float32)  # distinct people whose trails crossed each cell
    cells = fuse((points, no_floor), tracks, None, FusionRule())
    assert cells.tolist() == [[FREE, OCCUPIED, FREE, OCCUPIED]]  # one person alone overrules no point
    ho3 = np.array([[0, 0, 0, 9]], np.float32)
    assert fuse((points, no_floor), None, ho3, FusionRule())[0, 3] == OCCUPIED  # HO3 alone never does
    assert fuse((points, no_floor), tracks, ho3, FusionRule())[0, 3] != OCCUPIED  # with a trail it does


def test_people_overrule_small_clusters_never_furniture():
    table = np.zeros((9, 9), np.float32)
    table[2:7, 2:7] = 1  # one point per cell over half a metre: a table
    crowd = np.full(table.shape, 3, np.float32)  # three people's trails over all of it
    cells = fuse((table, np.zeros_like(table)), crowd, None, FusionRule())
    assert (cells[2:7, 2:7] == OCCUPIED).all()
    assert (cells[:, 0] == FREE).all() and (cells[:, 8] == FREE).all()  # the floor beside it they may claim
    specks = np.zeros_like(table)
    specks[4, 4:6] = 1  # two badly triangulated points in a walked corridor
    cells = fuse((specks, np.zeros_like(specks)), crowd, None, FusionRule())
    assert not (cells == OCCUPIED).any()


def test_bodies_carve_wrong_depths_out_of_the_aisle_but_leave_the_furniture():
    sfm = np.zeros((10, 12), np.float32)
    sfm[3:7, 1:4] = 3  # a table nobody walked through
    sfm[3:7, 7:10] = 3  # as dense, but two people walked through it: points at a wrong depth
    walked = np.zeros_like(sfm)
    walked[:, 6:11] = 2
    rule = SfmRule(close_m=0.0, min_support=1)
    floor = np.zeros_like(sfm)
    kept = fuse((sfm, floor), walked, None, FusionRule(), rule, resolution=0.1)
    assert (kept[3:7, 7:10] == OCCUPIED).all()  # without carving people never overrule furniture
    cells = fuse((sfm, floor), walked, None, FusionRule(carve_tracks=2), rule, resolution=0.1)
    assert (cells[3:7, 1:4] == OCCUPIED).all()  # the table stays
    assert (cells[:, 6:11] == FREE).all()  # the swept aisle is floor
    one = fuse((sfm, floor), walked / 2, None, FusionRule(carve_tracks=2), rule, resolution=0.1)
    assert (one[3:7, 7:10] == OCCUPIED).all()  # one person is not enough
    assert (fuse((sfm, floor), None, None, FusionRule(carve_tracks=2), rule)[3:7, 7:10] == OCCUPIED).all()


def test_completion_closes_gaps_only_where_nobody_walked():
    sfm = np.zeros((5, 9), np.float32)
    sfm[2, [2, 4, 6]] = 2  # a sparse table: obstacle cells two apart
    walked = np.zeros_like(sfm)
    walked[:, 5] = 2  # two people walked through the gap between the 2nd and 3rd points
    rule = SfmRule(close_m=0.0, min_support=1)
    cells = fuse((sfm, np.zeros_like(sfm)), walked, None, FusionRule(complete_m=0.3), rule, resolution=0.1)
    assert cells[2, 3] == OCCUPIED  # closed
    assert cells[2, 5] == FREE  # the walked gap stays open
    only_sfm = fuse((sfm, np.zeros_like(sfm)), None, None, FusionRule(complete_m=0.3), rule, resolution=0.1)
    assert only_sfm[2, 3] == UNKNOWN  # without people, only SfM's own closing (none here)


def test_people_do_not_see_into_furniture():
    table = np.zeros((12, 12), np.float32)
    table[3:9, 3:9] = 1  # a table's points ...
    table[5:7, 5:7] = 0  # ... with a hole the camera never saw into
    crowd = np.full(table.shape, 3, np.float32)  # trails misplaced over all of it
    cells = fuse((table, np.zeros_like(table)), crowd, None, FusionRule())
    assert (cells[5:7, 5:7] != FREE).all()  # the inside of a table is not floor
    assert (cells[:, 0] == FREE).all()  # the floor beside it is
    open_rule = fuse((table, np.zeros_like(table)), crowd, None, FusionRule(enclose_m=0.0))
    assert (open_rule[5:7, 5:7] == FREE).all()  # without the rule people would claim it


def test_small_gaps_in_seen_floor_are_filled_but_not_over_points():
    seen = np.ones((7, 12), np.float32)  # the robot's path / floor points over all of it
    seen[3, 3] = seen[3, 8] = 0  # gaps between sparse floor evidence
    points = np.zeros_like(seen)
    points[3, 8] = 1  # a lone point SfM's density filter drops, but something was seen there
    rule = SfmRule(min_support=3, close_m=0.0)
    cells = fuse((points, seen), None, None, FusionRule(fill_m=0.3), rule, resolution=0.1)
    assert cells[3, 3] == FREE and cells[3, 8] == UNKNOWN
    assert fuse((points, seen), None, None, FusionRule(fill_m=0.0), rule, resolution=0.1)[3, 3] == UNKNOWN
    wide = np.ones((7, 12), np.float32)
    wide[:, 4:9] = 0  # half a metre nobody saw stays unknown
    assert (fuse((np.zeros_like(wide), wide), None, None, FusionRule(fill_m=0.3), rule)[:, 5:8] == UNKNOWN).all()


def test_sight_rays_count_as_floor_with_their_own_weight():
    points = np.zeros((1, 3), np.float32)
    sight = np.array([[0, 1, 9]], np.float32)
    cells = fuse((points, np.zeros_like(points), sight), None, None, FusionRule(sight_weight=0.3, fill_m=0.0))
    assert cells.tolist() == [[UNKNOWN, UNKNOWN, FREE]]  # 0.3 < threshold 0.5 <= the cap


def test_nothing_rasterised_yet_is_an_empty_map():
    empty = np.zeros((0, 0), np.float32)
    assert fuse((empty, empty), None, None, FusionRule()).shape == (0, 0)
    fusion = TraversabilityFusion({})
    fusion.setup()
    fusion.on_input("sfm", ObstaclePoints(0, np.zeros(0, np.int64), 0.05, 0.8))
    fusion.tick()
    assert fusion.context.outputs("map")[-1].cells.size == 0


def test_bad_weights_are_refused_naming_the_param():
    with pytest.raises(ParamError, match="'pfh_weight': must be >= 0"):
        TraversabilityFusion({"pfh_weight": -1})
    with pytest.raises(ParamError, match="'threshold': must be > 0"):
        TraversabilityFusion({"threshold": 0.0})


# ---- SLAM map ------------------------------------------------------------------------------------


def test_slam_map_adds_moves_removes_and_applies_pose_graph():
    m = SlamMap()
    m.update_points(MapPoints(1, np.array([5, 2, 9]), np.arange(9.0).reshape(3, 3), np.array([1, 2, 3])))
    m.update_points(MapPoints(2, np.array([2]), np.array([[9.0, 9, 9]]), np.array([4]), removed_ids=np.array([9])))
    ids, pos, obs = m.points()
    assert ids.tolist() == [2, 5] and pos[0].tolist() == [9, 9, 9] and obs.tolist() == [4, 1]
    m.add_keyframe(Keyframe(0, 0, np.eye(4), np.zeros((0, 2), np.float32), np.zeros(0, np.int64)))
    m.apply(
        PoseGraphUpdate(
            3, "loop_closure", np.array([0]), G[None], np.array([5, 77]), np.array([[1.0, 1, 1], [2, 2, 2]])
        )
    )
    assert np.allclose(m.keyframe_pose(0), G) and m.lookup([5])[0].tolist() == [[1, 1, 1]]
    assert m.map_version == 3 and m.point_count == 2  # unknown id 77 is ignored
    with pytest.raises(ValueError):
        m.update_points(MapPoints(4, np.array([1, 2]), np.zeros((1, 3)), np.array([1, 1])))


# ---- re-projection -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def run():
    return recorded_run()


def test_reprojection_equals_rebuild_with_corrected_poses(run):
    live = TraversabilityFusion({})
    live.setup()
    run.replay(live)
    live.publish()
    before = fused_maps(live)["fused"]
    kf_ids = np.array(sorted(live.slam.keyframes), np.int64)
    ids, pos, _ = live.slam.points()
    live.on_input(
        "pose_graph",
        PoseGraphUpdate(
            map_version=live.slam.map_version + 1,
            reason="loop_closure",
            keyframe_ids=kf_ids,
            T_world_cam=np.array([G @ live.slam.keyframes[int(k)] for k in kf_ids]),
            point_ids=ids.copy(),
            positions=transform(G, pos),
        ),
    )
    assert live.reprojections == 1
    after = fused_maps(live)

    rebuilt = TraversabilityFusion({})
    rebuilt.setup()
    for port, msg in run.log:
        rebuilt.on_input(port, moved(msg, G))
    rebuilt.publish()
    scratch = fused_maps(rebuilt)

    assert set(after) == {"fused", "sfm", "pfh", "ho3"}
    for name in after:
        a, b = after[name], scratch[name]
        assert (a.origin_x, a.origin_y, a.cells.shape) == (b.origin_x, b.origin_y, b.cells.shape), name
        assert np.array_equal(a.cells, b.cells), name
        assert (a.cells == OCCUPIED).any() or name != "sfm"
        assert (a.cells == FREE).any() or name == "sfm"
    assert before.cells.shape != after["fused"].cells.shape or not np.array_equal(before.cells, after["fused"].cells)


def test_fusion_of_the_run_is_no_worse_than_any_module_alone(run):
    fusion = TraversabilityFusion({})
    fusion.setup()
    run.replay(fusion)
    fusion.publish()
    maps = fused_maps(fusion)
    # 6 s of driving survey too little floor for the conservative map user (every one fails);
    # the optimistic one still tells the maps apart
    ev = Evaluation(run.truth, radius=0.5, users=40, seed=0, unknown="traversable")
    scores = {k: ev.score(m).score.index for k, m in maps.items()}
    assert scores["fused"] <= min(scores.values()) + 1e-9, scores
    assert scores["fused"] < 0.6 * ev.score(GridMap("empty", 0.1, 0, 0, np.full((1, 1), -1, np.int8))).score.index


def test_final_maps_written_and_served(run, tmp_path):
    fusion = TraversabilityFusion({"out_dir": str(tmp_path)})
    fusion.setup()
    run.replay(fusion)
    fusion.finish()
    for name in ("fused", "sfm", "pfh", "ho3"):
        assert (tmp_path / f"{name}.png").stat().st_size > 0
        loaded = load_map_server(tmp_path / f"{name}.yaml")
        assert np.array_equal(loaded.cells, fusion.latest[name].cells)
    served = fusion.context.served["map"]
    assert served("") is fusion.latest["fused"] and served("pfh") is fusion.latest["pfh"]
    assert served("nothing") is None


def test_bad_evidence_is_counted_not_fatal(run):
    fusion = TraversabilityFusion({})
    fusion.setup()
    fusion.on_input(
        "pfh", FootObservations(3, np.array([0, 1]), np.array([-1]), np.array([1]), np.array([0]), np.zeros((1, 3)))
    )
    fusion.on_input(
        "keyframes", Keyframe(0, 0, np.full((4, 4), np.nan), np.zeros((0, 2), np.float32), np.zeros(0, np.int64))
    )
    assert fusion.rejected == 2
    run.replay(fusion)
    fusion.publish()
    assert (fused_maps(fusion)["fused"].cells == OCCUPIED).any()


# ---- OracleSlam --------------------------------------------------------------------------------


def _oracle_run(params: dict, frames: int = 90) -> tuple[OracleSlam, list]:
    scene = load_scene("I", seed=0, duration_s=frames / 30)
    slam = OracleSlam({"scene": "I", **params})
    slam.setup()
    for i in range(frames):
        T = scene.poses[i]
        slam.on_input("truth", FrameTruth(frame_index=i, T_world_cam=T))
    return slam, scene


def test_oracle_is_exact_in_the_anchor_frame_without_noise():
    slam, scene = _oracle_run({}, frames=30)
    anchor = scene.anchor(0)
    poses = slam.context.outputs("pose")
    assert len(poses) == 30 and all(p.state == "tracking" for p in poses)
    assert np.allclose(poses[-1].T_world_cam, np.linalg.inv(anchor) @ scene.poses[29], atol=1e-9)
    pts = slam.context.outputs("map_points")[0]
    truth_pts = transform(np.linalg.inv(anchor), slam.points_world[pts.ids])
    assert np.allclose(pts.positions, truth_pts)
    assert len(poses[5].point_ids) > 50 and len(poses[5].point_ids) == len(poses[5].keypoints)


def test_oracle_loop_closure_removes_drift_and_sfm_follows():
    params = {"drift_m_per_s": 0.2, "drift_deg_per_s": 5.0, "loop_closure_frame": 89}
    slam, _ = _oracle_run(params)
    (update,) = slam.context.outputs("pose_graph")
    assert slam.context.sent[-1][1] is update
    exact, _ = _oracle_run({})
    ref = {m.keyframe_id: m.T_world_cam for m in exact.context.outputs("keyframes")}
    assert np.allclose(update.T_world_cam, np.array([ref[int(k)] for k in update.keyframe_ids]), atol=1e-9)
    drifted = slam.context.outputs("keyframes")[-1].T_world_cam
    assert np.linalg.norm(drifted[:3, 3] - ref[slam.context.outputs("keyframes")[-1].keyframe_id][:3, 3]) > 0.2

    def sfm_map(messages) -> GridMap:
        sfm = SfmMapper({})
        sfm.setup()
        for port, msg in messages:
            if port in ("keyframes", "map_points", "pose_graph"):
                sfm.on_input(port, msg)
        sfm.publish()
        return sfm.context.outputs("grid")[-1]

    drifted_map = sfm_map(slam.context.sent[:-1])  # everything before the loop closure
    corrected = sfm_map(slam.context.sent)
    reference = sfm_map(exact.context.sent)
    assert (corrected.origin_x, corrected.origin_y) == (reference.origin_x, reference.origin_y)
    assert np.array_equal(corrected.cells, reference.cells)
    assert not np.array_equal(drifted_map.cells, reference.cells)


def test_a_recorded_monoslam_run_is_fused_and_scored_in_the_truths_frame():
    """The Table I path with MonoSlam: perception in SLAM's own frame, evidence, fusion, and the
    sink aligning the fused map to the truth by SLAM's keyframes and the recorded true poses."""
    from operators.evaluate import MapQuality
    from operators.studies.perception_record import map_evidence, perceive

    perception = perceive("I", 0, duration_s=8, detector={"backend": "oracle", "every_n": 2}, slam_class="MonoSlam")
    assert len(perception.true_poses) == perception.frames == 240
    rec = map_evidence(perception)
    fusion = TraversabilityFusion({"module_maps": False})
    fusion.setup()
    rec.replay(fusion)
    fusion.publish()
    sink = MapQuality({"users": 20, "align": "trajectory", "unknown": "traversable", "users_in": "everywhere"})
    sink.setup()
    sink.on_input("truth", rec.truth)
    sink.on_input("maps", fusion.latest["fused"])
    for port, msg in rec.alignment_inputs():
        sink.on_input(port, msg)
    sink.finish()
    msg = sink.context.outputs("scores")[-1]
    assert not msg.error and [s.source for s in msg.scores] == ["fused"]
    assert "aligned by the trajectory" in msg.alignment
    with pytest.raises(ValueError, match="OracleSlam or MonoSlam"):
        perceive("I", 0, duration_s=1, slam_class="OrbSlam")
