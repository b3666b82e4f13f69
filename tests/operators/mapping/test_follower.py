"""What the mappers share: frames paired, and SLAM's map as it was in each frame, whatever the arrival order."""

from __future__ import annotations

import numpy as np
import pytest

from operators.mapping.follower import FramePairer
from operators.mapping.ho3 import Ho3Mapper
from operators.mapping.pfh import PfhMapper
from operators.messages import CameraPose, MapPoints, Tracks
from operators.studies.perception_record import END
from tests.operators.mapping.recorded import recorded_perception

pytestmark = pytest.mark.xdist_group("recorded_run")  # one worker records the run the mapping tests use


def pose(frame: int, version: int) -> CameraPose:
    return CameraPose(frame_index=frame, T_world_cam=np.eye(4), state="tracking", map_version=version)


def points(version: int) -> MapPoints:
    return MapPoints(map_version=version, ids=np.array([version]), positions=np.zeros((1, 3)), observations=np.ones(1))


def test_a_map_update_waits_while_an_earlier_pose_may_still_meet_its_tracks():
    pairer = FramePairer()
    first = points(1)
    assert pairer.add("map_points", first) == [("map_points", first)]  # no pose waits: at once
    assert pairer.add("pose", pose(0, 1)) == []
    later = points(2)
    assert pairer.add("map_points", later) == []  # frame 0 was tracked on version 1: held
    tracks = Tracks(0, [], 640, 480)
    ready = pairer.add("tracks", tracks)
    assert [port for port, _ in ready] == ["frame", "map_points"] and ready[1][1] is later
    # a pose whose tracks never come stops waiting when a later frame's tracks do
    pairer.add("pose", pose(1, 2))
    pairer.add("map_points", points(3))
    assert [port for port, _ in pairer.add("tracks", Tracks(2, [], 640, 480))] == ["map_points"]
    # ... or at the end
    pairer.add("pose", pose(3, 3))
    pairer.add("map_points", points(4))
    assert [port for port, _ in pairer.flush()] == ["map_points"]


def test_a_pose_stops_waiting_when_keep_newer_ones_wait_behind_it():
    pairer = FramePairer(keep=3)
    for frame in range(3):
        pairer.add("pose", pose(frame, 1))
    pairer.add("map_points", points(2))
    assert pairer.add("pose", pose(3, 2)) == []  # 4 wait: frame 0 is given up, frame 1 still holds
    assert pairer.add("pose", pose(4, 2)) == []
    assert pairer.add("pose", pose(5, 2)) != []  # frames 0-2 given up: version 2 goes


def test_a_pose_with_a_bad_map_version_is_refused_and_holds_nothing_back():
    pairer = FramePairer()
    with pytest.raises(ValueError):
        pairer.add("pose", pose(0, "not a version"))  # type: ignore[arg-type]
    update = points(1)
    assert pairer.add("map_points", update) == [("map_points", update)]


def lagged(log: list, lag: int) -> list:
    """The tracks ``lag`` frames behind SLAM (a tracker lagging on a loaded machine)."""
    out, held = [], []
    for port, msg in log:
        if port == "tracks":
            held.append((port, msg))
        elif port != END:
            out.append((port, msg))
            if port == "pose" and len(held) > lag:
                out.append(held.pop(0))
    return out + held


def early(log: list) -> list:
    """Each frame's tracks before SLAM's outputs of that frame (SLAM lagging)."""
    out, frame = [], []
    for port, msg in log:
        if port == END:
            out += [m for m in frame if m[0] == "tracks"] + [m for m in frame if m[0] != "tracks"]
            frame = []
        else:
            frame.append((port, msg))
    return out


@pytest.mark.parametrize("mapper", [PfhMapper, Ho3Mapper])
def test_a_mapper_gives_the_same_evidence_and_map_whatever_the_arrival_order(mapper):
    """A recorded sim run fed as it came, with the tracker 5 and 60 frames behind SLAM, and ahead of it."""

    def run(log: list) -> tuple[list, np.ndarray]:
        op = mapper({"fps": 30.0} if mapper is PfhMapper else {})
        op.setup()
        for port, msg in log:
            if port in op.INPUTS:
                op.on_input(port, msg)
        op.finish()
        sent = [m for port, m in op.context.sent if port in ("evidence", "verdicts")]
        return sent, next(iter(op.latest.values())).cells

    log = recorded_perception().log
    sent, cells = run([m for m in log if m[0] != END])
    assert len(sent) > 50 and (cells >= 0).sum() > 50
    for order in (lagged(log, 5), lagged(log, 60), early(log)):
        other, other_cells = run(order)
        assert [m.frame_index for m in other] == [m.frame_index for m in sent]
        assert np.array_equal(other_cells, cells)
