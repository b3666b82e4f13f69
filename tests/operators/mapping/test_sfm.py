"""SfM: the obstacle band, observation and density thresholds, gap closing, re-projection."""

from __future__ import annotations

import numpy as np
import pytest

from operators.geometry import se3, transform
from operators.mapping.gridmap import world_to_cell
from operators.mapping.sfm import SfmMapper, close_cells
from operators.messages import FREE, OCCUPIED, UNKNOWN, Keyframe, MapPoints, ObstaclePoints, PoseGraphUpdate
from runtime.operator import ParamError

POINTS = np.array(
    [
        [1.05, 1.05, 0.0],  # floor texture
        [2.05, 1.05, 0.40],  # a table leg
        [3.05, 1.05, 1.50],  # a shelf above the robot
        [4.05, 1.05, 0.40],
    ]
)  # seen by one keyframe only


def mapper(**params) -> SfmMapper:
    op = SfmMapper({"min_support": 1, **params})
    op.setup()
    op.on_input("map_points", MapPoints(1, np.arange(4), POINTS, np.array([5, 5, 5, 1])))
    op.publish()
    return op


def state(grid, xy) -> int:
    r, c = world_to_cell(grid, [xy])[0]
    h, w = grid.cells.shape
    return int(grid.cells[r, c]) if 0 <= r < h and 0 <= c < w else UNKNOWN


def test_only_trusted_points_in_the_band_are_obstacles():
    op = mapper()
    grid = op.context.outputs("grid")[-1]
    assert [state(grid, p[:2]) for p in POINTS] == [FREE, OCCUPIED, UNKNOWN, UNKNOWN]  # floor seen: free
    (evidence,) = op.context.outputs("evidence")
    assert isinstance(evidence, ObstaclePoints) and evidence.point_ids.tolist() == [0, 1, 2]
    grid = mapper(min_observations=1, z_max=2.0).context.outputs("grid")[-1]
    assert [state(grid, p[:2]) for p in POINTS] == [FREE, OCCUPIED, OCCUPIED, OCCUPIED]
    grid = mapper(min_points=2).context.outputs("grid")[-1]
    assert (grid.cells == OCCUPIED).sum() == 0


def test_lone_points_are_outliers_clusters_are_furniture():
    table = np.array([[x, y, 0.7] for x in (2.05, 2.15, 2.25) for y in (1.05, 1.15)])
    lone = np.array([[4.05, 3.05, 0.4]])
    op = SfmMapper({})  # default min_support 3
    op.setup()
    pts = np.vstack([table, lone])
    op.on_input("map_points", MapPoints(1, np.arange(len(pts)), pts, np.full(len(pts), 3)))
    op.publish()
    grid = op.context.outputs("grid")[-1]
    assert state(grid, [2.15, 1.15]) == OCCUPIED and state(grid, [4.05, 3.05]) == UNKNOWN


def test_floor_points_and_the_robot_path_are_floor():
    op = mapper()
    op.on_input(
        "keyframes",
        Keyframe(0, 0, se3(np.eye(3), [0.0, 3.0, 0.85]), np.zeros((0, 2), np.float32), np.zeros(0, np.int64)),
    )
    op.on_input(
        "keyframes",
        Keyframe(1, 10, se3(np.eye(3), [0.5, 3.0, 0.85]), np.zeros((0, 2), np.float32), np.zeros(0, np.int64)),
    )
    op.publish()
    grid = op.context.outputs("grid")[-1]
    assert state(grid, POINTS[0, :2]) == FREE and state(grid, [0.25, 3.0]) == FREE


def test_sight_rays_free_the_floor_under_their_low_end_and_stop_at_obstacles():
    floor_point = [4.05, 1.05, 0.0]

    def grid_with(points: list[list[float]]):
        op = SfmMapper({"min_support": 1, "path_width": 0.0, "close_m": 0.0, "sight_height": 0.425})
        op.setup()
        pts = np.array([floor_point, *points])
        op.on_input("map_points", MapPoints(1, np.arange(len(pts)), pts, np.full(len(pts), 3)))
        # the camera 0.85 m up at x = 0.05 sees the floor point: the ray is below 0.425 m from x = 2.05 on
        op.on_input(
            "keyframes", Keyframe(0, 0, se3(np.eye(3), [0.05, 1.05, 0.85]), np.zeros((1, 2), np.float32), np.array([0]))
        )
        op.publish()
        return op.context.outputs("grid")[-1]

    grid = grid_with([])
    assert [state(grid, [x, 1.05]) for x in (1.05, 1.85, 2.15, 3.05, 4.05)] == [UNKNOWN, UNKNOWN, FREE, FREE, FREE]
    assert state(grid, [3.05, 1.35]) == UNKNOWN  # a ray is one cell wide
    grid = grid_with([[3.05, 1.05, 0.3]])  # something low SfM saw under the ray: the ray stops there
    assert [state(grid, [x, 1.05]) for x in (2.15, 2.95, 3.05, 3.15, 4.05)] == [UNKNOWN, UNKNOWN, OCCUPIED, FREE, FREE]


def test_closing_fills_the_gaps_of_a_dotted_edge_but_not_a_corridor():
    mask = np.zeros((12, 20), bool)
    mask[3, 2:18:2] = True  # a table edge seen as every other cell
    mask[9, 2:18] = True  # a wall 0.6 m away: the corridor must stay open
    closed = close_cells(mask, 0.2, 0.1)
    assert closed[3, 2:17].all() and not closed[4:9].any()


def test_pose_graph_moves_the_obstacles():
    op = mapper()
    G = se3(np.eye(3), [0.5, -0.5, 0.0])
    op.on_input(
        "pose_graph",
        PoseGraphUpdate(2, "global_ba", np.zeros(0, np.int64), np.zeros((0, 4, 4)), np.arange(4), transform(G, POINTS)),
    )
    grid = op.context.outputs("grid")[-1]
    assert state(grid, [2.55, 0.55]) == OCCUPIED and grid.map_version == 2


def test_bad_input_is_counted_and_bad_params_refused():
    op = mapper()
    op.on_input("map_points", MapPoints(3, np.arange(2), np.zeros((3, 3)), np.ones(2, np.int32)))
    assert op.rejected == 1
    with pytest.raises(ParamError):
        SfmMapper({"z_min": 1.0, "z_max": 0.5}).setup()


def test_a_sight_ray_ending_at_the_grids_edge_still_builds_the_map():
    """The ray's one-cell width reached past the extent the obstacle mask was made for: the map
    failed to build (found on a MonoSlam run of a random layout)."""
    op = SfmMapper({"min_support": 1, "path_width": 0.0, "close_m": 0.0, "sight_height": 0.425})
    op.setup()
    # an obstacle at x = 2.05 makes the grid end at x = 3.7 (16 cells of margin); the floor point
    # the camera sees lies 1 cm inside that edge
    pts = np.array([[2.05, 1.05, 0.4], [3.69, 1.05, 0.0]])
    op.on_input("map_points", MapPoints(1, np.arange(2), pts, np.full(2, 3)))
    op.on_input(
        "keyframes", Keyframe(0, 0, se3(np.eye(3), [0.05, 1.05, 0.85]), np.zeros((1, 2), np.float32), np.array([1]))
    )
    op.publish()
    grid = op.context.outputs("grid")[-1]
    assert state(grid, [2.05, 1.05]) == OCCUPIED and state(grid, [3.65, 1.05]) == FREE


def test_a_far_outlier_point_does_not_stretch_the_grid():
    """A badly triangulated point 80 m away must not make every grid 80 m wide: evidence beyond
    ``reach_m`` of the keyframes is dropped."""
    shapes = {}
    for reach in (15.0, 0.0):
        op = mapper(reach_m=reach, min_observations=1)
        op.on_input("keyframes", Keyframe(0, 0, se3(np.eye(3), [1.0, 1.0, 0.85]), np.zeros((0, 2)), np.zeros(0)))
        op.on_input("map_points", MapPoints(2, np.array([9]), np.array([[-80.0, 1.0, 0.4]]), np.array([5])))
        op.publish()
        shapes[reach] = op.context.outputs("grid")[-1].cells.shape
    assert max(shapes[15.0]) * 0.1 < 2 * 15 + 6 < shapes[0.0][1] * 0.1, shapes
