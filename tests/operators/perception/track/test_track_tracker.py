"""HumanTracker on synthetic walkers: occlusion, crossing, leaving, blips, re-id, ego-motion."""

from __future__ import annotations

import numpy as np
import pytest

from operators.geometry import rotation_z, se3
from operators.messages import CameraPose, Human, Humans
from operators.perception.track import HumanTracker
from operators.perception.track.boxes import iou_matrix
from operators.perception.track.metrics import evaluate
from operators.perception.track.mot import read_mot
from tests.operators.perception.track.track_walkers import INTR, Walker, frame, gt, humans

RED, BLUE, GREEN, YELLOW, WHITE, BLACK = (
    (30, 30, 200),
    (200, 60, 30),
    (40, 170, 40),
    (40, 220, 230),
    (235, 235, 235),
    (20, 20, 20),
)


def run(
    walkers, n, hidden_at=lambda f: (), with_frames=True, seed=0, params=None, poses=None, step=1, extra_at=lambda f: ()
):
    rng = np.random.default_rng(seed)
    op = HumanTracker({"fps": 30.0, **(params or {})})
    op.setup()
    for f in range(0, n, step):
        if with_frames:
            op.on_input("frames", frame(walkers, f, hidden_at(f)))
        if poses is not None:
            op.on_input("pose", poses(f))
        op.on_input("humans", humans(walkers, f, rng, hidden_at(f), extra=extra_at(f)))
    return op


def ids_of(op, pid_box_at, frames):
    """Track ids whose box overlaps a walker's true box in the given frames."""
    seen = {}
    for msg in op.context.outputs("tracks"):
        if msg.frame_index in frames:
            for t in msg.tracks:
                if t.state == "confirmed":
                    b = pid_box_at(msg.frame_index)
                    iw = min(b[2], t.box[2]) - max(b[0], t.box[0])
                    if iw > 0.5 * (b[2] - b[0]):
                        seen[t.track_id] = seen.get(t.track_id, 0) + 1
    return seen


def test_one_id_through_a_one_second_occlusion(tmp_path):
    a = Walker(1, 40, 3.0, 100, 160, RED, BLUE)
    b = Walker(2, 500, 0.0, 110, 150, GREEN, BLACK)
    hidden = lambda f: (1,) if 40 <= f < 70 else ()  # 1 s behind a table at 30 fps
    op = run([a, b], 110, hidden, params={"results_path": str(tmp_path / "r.txt")})
    before, after = ids_of(op, a.box, range(20, 40)), ids_of(op, a.box, range(75, 110))
    assert len(before) == 1 and before.keys() == after.keys()
    states = {
        t.state
        for m in op.context.outputs("tracks")
        if 45 <= m.frame_index < 70
        for t in m.tracks
        if t.track_id in before
    }
    assert states == {"occluded"}
    op.finish()
    m = evaluate(gt([a, b], range(110)), read_mot(tmp_path / "r.txt"))
    assert m.id_switches == 0 and m.mota > 0.98  # the hidden second is interpolated in the results
    assert m.idf1 > 0.98


def test_crossing_walkers_keep_their_ids():
    a = Walker(1, 100, 4.0, 100, 170, RED, BLUE, depth=1)  # in front
    b = Walker(2, 420, -4.0, 95, 160, YELLOW, GREEN, depth=0)  # hidden while they cross
    op = run([a, b], 90)
    for w in (a, b):
        before, after = ids_of(op, w.box, range(5, 25)), ids_of(op, w.box, range(70, 90))
        assert len(before) == 1 and before.keys() == after.keys(), (w.pid, before, after)


def test_walking_out_of_view_is_lost_and_its_id_not_reused():
    a = Walker(1, 500, 6.0, 100, 150, RED, BLUE)  # leaves at the right edge around frame 23
    b = Walker(2, 560, 0.0, 100, 150, WHITE, BLACK)  # enters where a left, later
    appear = lambda f: () if f >= 40 else (2,)
    op = run([a, b], 70, hidden_at=appear)
    a_id = next(iter(ids_of(op, a.box, range(2, 10))))
    lost_at = [
        m.frame_index
        for m in op.context.outputs("tracks")
        for t in m.tracks
        if t.track_id == a_id and t.state == "lost"
    ]
    assert lost_at and lost_at[0] <= 26  # its box left the picture at ~20: not kept as occluded for 2 s
    assert a_id not in ids_of(op, b.box, range(50, 70))


def test_single_frame_blips_are_never_confirmed(tmp_path):
    a = Walker(1, 100, 2.0, 100, 150, RED, BLUE)
    blips = lambda f: (
        [np.array([400 + 7 * f % 200, 50, 440 + 7 * f % 200, 150])] if f % 5 == 0 and f > 0 else []
    )  # not in frame 0: tracks born there confirm at once
    op = run([a], 60, extra_at=blips, params={"results_path": str(tmp_path / "r.txt")})
    op.finish()
    assert set(read_mot(tmp_path / "r.txt")) == set(range(1, 61))
    assert {int(i) for ids, _ in read_mot(tmp_path / "r.txt").values() for i in ids} == {1}


def test_reidentified_by_appearance_after_the_occlusion_timeout():
    people = [
        Walker(1, 60, 1.0, 100, 160, RED, BLUE),
        Walker(2, 300, 0.0, 100, 150, GREEN, BLACK),
        Walker(3, 480, 0.0, 100, 150, WHITE, WHITE),
    ]
    hidden = lambda f: (1,) if 60 <= f < 150 else ()  # 3 s: occluded 2 s, then lost
    op = run(people, 180, hidden)
    before, after = ids_of(op, people[0].box, range(40, 60)), ids_of(op, people[0].box, range(155, 180))
    assert before.keys() == after.keys()
    states = [t.state for m in op.context.outputs("tracks") for t in m.tracks if t.track_id in before]
    assert states.count("lost") == 1  # reported once, then kept quietly for re-identification


def camera_poses(jerk_at: int, yaw_deg: float):
    base = se3(np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], float), [0, 0, 0.85])
    return lambda f: CameraPose(
        frame_index=f,
        state="tracking",
        T_world_cam=(se3(rotation_z(np.radians(yaw_deg if f >= jerk_at else 0.0)), np.zeros(3)) @ base),
    )


def test_ego_motion_compensation_keeps_id_when_the_camera_turns():
    # the robot turns 15 degrees in one frame: a standing person jumps ~120 px sideways in the image
    f = INTR.fx
    shift = f * np.tan(np.radians(15))
    person = Walker(1, 300, 0.0, 100, 150, RED, BLUE)
    moved = lambda fr: person.box(fr) + (np.array([shift, 0, shift, 0], np.float32) if fr >= 20 else 0)
    jumped = Walker(1, 300, 0.0, 100, 150, RED, BLUE)
    jumped.box = moved
    for poses, same in ((camera_poses(20, 15.0), True), (None, False)):
        op = run([jumped], 40, with_frames=False, poses=poses)  # intrinsics come with the detections
        before, after = ids_of(op, moved, range(10, 20)), ids_of(op, moved, range(25, 40))
        assert (before.keys() == after.keys()) is same


def test_deterministic_and_bad_messages_dropped(tmp_path):
    a = Walker(1, 100, 3.0, 100, 160, RED, BLUE)
    outs = []
    for k in range(2):
        op = run([a], 30, params={"results_path": str(tmp_path / f"r{k}.txt")})
        op.on_input("humans", Humans(frame_index=5, humans=[]))  # out of order
        bad = humans([a], 40, np.random.default_rng(0))
        bad.humans[0].box = np.array([10, 10, 5, 5], np.float32)  # x2 < x1
        op.on_input("humans", bad)
        assert op.dropped == 2
        op.finish()
        outs.append((tmp_path / f"r{k}.txt").read_text())
    assert outs[0] == outs[1] and outs[0].startswith("1,1,")


def test_params_map_to_the_tracker_config():
    op = HumanTracker({"max_occlusion_s": 1.5, "min_hits": 2})
    op.setup()
    assert op.tracker.cfg.max_occlusion_s == 1.5 and op.tracker.cfg.min_hits == 2
    with pytest.raises(Exception, match="fps"):
        HumanTracker({"fps": 0.0}).setup()


def test_results_stitch_a_track_that_reidentification_could_not_take(tmp_path):
    # While the walker is hidden nobody else has been seen, so the tracker cannot yet tell
    # "same person" from "someone else" by colour: online, the reappearance gets a new id.
    # Two other people seen later teach it; the results file joins the two tracks.
    a = Walker(1, 100, 0.5, 100, 160, RED, BLUE)
    others = [Walker(2, 330, 0.0, 100, 150, GREEN, BLACK), Walker(3, 500, 0.0, 100, 150, WHITE, WHITE)]
    hidden = lambda f: ((1,) if 40 <= f < 130 else ()) + ((2, 3) if f < 140 else ())
    op = run([a] + others, 200, hidden, params={"results_path": str(tmp_path / "r.txt")})
    online = ids_of(op, a.box, range(20, 40)), ids_of(op, a.box, range(150, 200))
    assert online[0].keys() != online[1].keys()
    op.finish()
    m = evaluate(gt([a] + others, range(200)), read_mot(tmp_path / "r.txt"))
    a_rows = {
        int(i) for f, (ids, boxes) in read_mot(tmp_path / "r.txt").items() for i, b in zip(ids, boxes) if b[0] < 200
    }
    assert len(a_rows) == 1 and m.id_switches == 0


def test_a_sudden_change_of_colours_on_the_same_box_keeps_the_id():
    # the walker turns round at frame 50 (another jacket colour in view): the colour veto would
    # call them someone else; their box, alone and nearly where it was, says it is them
    a = Walker(1, 60, 2.0, 100, 160, RED, BLUE)
    others = [Walker(2, 330, 0.0, 100, 150, GREEN, BLACK), Walker(3, 500, 0.0, 100, 150, WHITE, WHITE)]
    turned = Walker(1, 60, 2.0, 100, 160, YELLOW, GREEN)
    rng = np.random.default_rng(0)
    op = HumanTracker({"fps": 30.0})
    op.setup()
    for f in range(90):
        people = ([turned] if f >= 50 else [a]) + others
        op.on_input("frames", frame(people, f))
        op.on_input("humans", humans(people, f, rng, noise=0.3))
    assert ids_of(op, a.box, range(30, 50)).keys() == ids_of(op, a.box, range(60, 90)).keys()


def test_a_hidden_walker_is_not_extrapolated_at_full_speed():
    # hidden for 2 s from frame 40: the occluded box slows down (people stop behind things)
    # instead of running on at 3 px a frame; it is still found on coming out where it stopped
    a = Walker(1, 300, 3.0, 100, 150, RED, BLUE)
    stopped = Walker(1, 300 + 3.0 * 45, 0.0, 100, 150, RED, BLUE)
    walker = lambda f: a if f < 45 else stopped
    hidden = lambda f: (1,) if 40 <= f < 95 else ()
    rng = np.random.default_rng(0)
    op = HumanTracker({"fps": 30.0})
    op.setup()
    for f in range(130):
        op.on_input("frames", frame([walker(f)], f, hidden(f)))
        op.on_input("humans", humans([walker(f)], f, rng, hidden(f)))
    boxes = {m.frame_index: t.box for m in op.context.outputs("tracks") for t in m.tracks if t.state == "occluded"}
    moved = boxes[max(boxes)][0] - a.box(39)[0]
    assert len(boxes) >= 50 and 0 < moved < 0.75 * 3.0 * (max(boxes) - 39)
    before, after = ids_of(op, a.box, range(20, 40)), ids_of(op, stopped.box, range(100, 130))
    assert len(before) == 1 and before.keys() == after.keys()


def track_detections(detections, frames: int) -> HumanTracker:
    """A tracker fed ``detections(f)`` (boxes only, no frames) for frames 0 .. frames - 1."""
    op = HumanTracker({"fps": 30.0})
    op.setup()
    for f in range(frames):
        op.on_input("humans", detections(f))
    return op


def confirmed_over(op: HumanTracker, box: np.ndarray) -> list[tuple[int, int]]:
    """(frame index, track id) of every confirmed track that sat on ``box`` (IoU > 0.5)."""
    return [
        (m.frame_index, t.track_id)
        for m in op.context.outputs("tracks")
        for t in m.tracks
        if t.state == "confirmed" and iou_matrix(t.box, box)[0, 0] > 0.5
    ]


def test_a_box_cut_by_the_border_is_reported_as_detected():
    a = Walker(1, 480, 5.0, 100, 150, RED, BLUE)  # its box reaches the right edge at frame 20
    op = run([a], 40)
    cut = [
        (m.frame_index, t.box)
        for m in op.context.outputs("tracks")
        for t in m.tracks
        if t.state == "confirmed" and 24 <= m.frame_index < 32
    ]
    assert len(cut) == 8
    for f, box in cut:  # the true box clipped to the picture; a lagging filter's box is wider
        true = np.clip(a.box(f), 0, [640, 360, 640, 360])
        assert abs(box[0] - true[0]) < 4 and box[2] == pytest.approx(640, abs=1.0), (f, box, true)


def test_a_lost_walker_does_not_capture_a_static_object_scored_below_the_start_threshold():
    # a walker goes behind something for good; a sign post beside where they vanished is scored
    # 0.5 in every frame: sure enough for the first association, not to start a track
    a = Walker(1, 40, 3.0, 100, 160, RED, BLUE)
    post = np.array([230, 120, 250, 260], np.float32)

    def detections(f):
        msg = humans([a], f, np.random.default_rng(f), hidden=(1,) if f >= 40 else ())
        if f >= 45:
            msg.humans.append(Human(box=post.copy(), score=0.5))
        return msg

    assert confirmed_over(track_detections(detections, 400), post) == []


def test_a_walker_hidden_at_a_static_object_does_not_stay_on_it():
    # the walker vanishes right where the post stands: the first association can take the post
    # for them, but a track fed only weak, motionless detections since is not a person's
    a = Walker(1, 40, 3.0, 100, 160, RED, BLUE)
    post = np.array([200, 110, 262, 262], np.float32)

    def detections(f):
        msg = humans([a], f, np.random.default_rng(f), hidden=(1,) if f >= 40 else ())
        msg.humans.append(Human(box=post.copy(), score=0.5))
        return msg

    on_post = [f for f, _ in confirmed_over(track_detections(detections, 400), post)]
    assert len(on_post) < 90, on_post[::10]
