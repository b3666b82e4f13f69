"""SlamMap: a looped run's keyframes merge into the first pass's, so a robot's hours stay bounded."""

from __future__ import annotations

import numpy as np

from operators.geometry import rotation_z, se3, transform
from operators.mapping.pfh import Trails
from operators.mapping.sfm import SfmMapper
from operators.mapping.slammap import MERGED_KEPT, SlamMap
from operators.messages import FootObservations, Keyframe, MapPoints, PoseGraphUpdate

N_KF, N_POINTS = 40, 120  # keyframes of one pass round a room, 0.31 m apart; the room's points
CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # optical axis along +x
POINTS = np.array([[3 * np.cos(a), 3 * np.sin(a), 0.4 * (i % 2)] for i, a in enumerate(np.linspace(0, 6.28, N_POINTS))])
G = se3(rotation_z(0.2), [0.5, -0.3, 0.0])


def pose(i: int, noise: np.ndarray) -> np.ndarray:
    """Keyframe ``i`` of a pass: on a 2 m circle, looking along it; ``noise`` moves it (m)."""
    a = 2 * np.pi * i / N_KF
    return se3(rotation_z(a + np.pi / 2) @ CAM, [2 * np.cos(a) + noise[0], 2 * np.sin(a) + noise[1], 0.85])


def keyframe(loop: int, i: int, rng: np.random.Generator) -> Keyframe:
    """Keyframe ``i`` of pass ``loop``: a new id each pass, the same place, the points ahead of it."""
    seen = (3 * i + np.arange(12)) % N_POINTS
    return Keyframe(loop * N_KF + i, loop * 900 + i, pose(i, rng.normal(0, 0.03, 2)), np.zeros((12, 2)), seen)


def drive(slam, loops: int, seed: int = 0) -> list[Keyframe]:
    """``loops`` passes round the room into ``slam`` (a SlamMap or a mapper), the points first."""
    rng = np.random.default_rng(seed)
    points = MapPoints(1, np.arange(N_POINTS), POINTS, np.full(N_POINTS, 5, np.int32))
    feed = slam.update_points if isinstance(slam, SlamMap) else lambda m: slam.on_input("map_points", m)
    feed(points)
    sent = []
    for loop in range(loops):
        for i in range(N_KF):
            sent.append(keyframe(loop, i, rng))
            if isinstance(slam, SlamMap):
                slam.add_keyframe(sent[-1])
            else:
                slam.on_input("keyframes", sent[-1])
    return sent


def stored(m: SlamMap) -> tuple[int, int, int, int]:
    """What the map holds: keyframes, observed ids over them, path steps, merged keyframes."""
    return len(m.keyframes), sum(len(v) for v in m.observed.values()), len(m.path), len(m.merged)


def test_a_looped_runs_keyframes_are_merged_into_the_first_pass():
    two, many, unmerged = SlamMap(0.2), SlamMap(0.2), SlamMap(0.0)
    drive(two, 2)
    drive(many, 25)
    drive(unmerged, 25)
    assert stored(many)[:3] == stored(two)[:3] and stored(many)[0] == N_KF  # bounded: the first pass
    assert many.merges == 24 * N_KF and len(many.merged) == MERGED_KEPT
    assert stored(unmerged)[0] == 25 * N_KF and stored(unmerged)[1] == 25 * stored(many)[1]


def test_a_merged_keyframe_keeps_its_pose_and_moves_with_its_anchor():
    m = SlamMap(0.2)
    sent = drive(m, 2)
    late = sent[-5]  # of the second pass: merged into keyframe 35
    assert late.keyframe_id not in m.keyframes and m.stored_id(late.keyframe_id) == 35
    assert np.allclose(m.keyframe_pose(late.keyframe_id), late.T_world_cam)
    rel = np.array([[0.1, 0.2, 3.0]])  # a foot point seen from it, in its camera frame
    kf, moved = m.anchor(np.array([late.keyframe_id]), rel)
    assert kf.tolist() == [35] and np.allclose(transform(m.keyframes[35], moved), transform(late.T_world_cam, rel))
    ids = np.array([k.keyframe_id for k in sent])  # SLAM's correction lists every keyframe
    m.apply(PoseGraphUpdate(2, "loop_closure", ids, np.array([G @ k.T_world_cam for k in sent])))
    assert np.allclose(m.keyframe_pose(late.keyframe_id), G @ late.T_world_cam)
    assert len(m.keyframes) == N_KF  # merged ones are not stored back


def test_a_mapper_on_a_looped_run_keeps_its_state_and_its_map():
    maps = {}
    for loops in (2, 25):
        sfm = SfmMapper({"min_support": 1})
        sfm.setup()
        drive(sfm, loops)
        sfm.publish()
        maps[loops] = sfm.context.outputs("grid")[-1]
        assert len(sfm.slam.keyframes) == N_KF and len(maps[loops].surveyed) == N_KF
    assert np.array_equal(maps[2].cells, maps[25].cells)


def test_trails_of_a_merged_keyframe_are_moved_onto_its_anchor():
    m = SlamMap(0.2)
    sent = drive(m, 2)
    late = sent[-5]
    trails = Trails()
    trails.add(
        FootObservations(
            0, np.array([0]), np.array([-1]), np.array([1]), np.array([late.keyframe_id]), np.array([[0.1, 0.2, 3.0]])
        )
    )
    where = trails.world_points(m)
    assert trails.columns()[3].tolist() == [35]  # for good: the merged keyframe may be forgotten
    assert np.allclose(where, transform(late.T_world_cam, np.array([[0.1, 0.2, 3.0]])))


def test_a_keyframe_slam_removed_is_merged_into_the_kept_ones_anchor():
    """SLAM culls keyframe 7 of a single pass (kept for it: 8) and later 8 itself (kept: 9): what
    was anchored on them moves with 9, the path goes round them, and pose-graph updates, which no
    longer list them, move them with it."""
    m = SlamMap(0.2)
    sent = drive(m, 1)
    rel = np.array([[0.1, 0.2, 3.0]])  # a foot point seen from keyframe 7
    world = transform(sent[7].T_world_cam, rel)
    for removed, kept in ((7, 8), (8, 9)):
        m.update_points(
            MapPoints(2, np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0, np.int32), np.zeros(0, np.int64),
                      removed_keyframes=np.array([removed]), kept_keyframes=np.array([kept]))
        )  # fmt: skip
    assert 7 not in m.keyframes and 8 not in m.keyframes and m.stored_id(7) == m.stored_id(8) == 9
    assert set(m.observed[9]) == {int(p) for k in (7, 8, 9) for p in sent[k].point_ids}
    assert (6, 9) in m.path and not any({7, 8} & set(step) for step in m.path)
    kf, moved = m.anchor(np.array([7]), rel)
    assert kf.tolist() == [9] and np.allclose(transform(m.keyframes[9], moved), world)
    kept = [k for k in sent if k.keyframe_id not in (7, 8)]
    m.apply(PoseGraphUpdate(3, "loop_closure", np.array([k.keyframe_id for k in kept]),
                            np.array([G @ k.T_world_cam for k in kept])))  # fmt: skip
    assert np.allclose(transform(m.keyframe_pose(7), rel), transform(G, world))
    assert len(m.keyframes) == N_KF - 2
