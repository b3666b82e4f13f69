"""The map's frame gate: geometry moves only between tracker frames, and writers are not starved."""

from __future__ import annotations

import threading

from operators.slam.map import Map


def _in_thread(fn) -> threading.Thread:
    t = threading.Thread(target=fn, daemon=True)
    t.start()
    return t


def test_a_geometry_change_waits_for_the_frame_in_progress():
    m = Map()
    wrote = threading.Event()

    def write():
        with m.moving():
            wrote.set()

    with m.tracking_frame():
        before = m.geometry_version
        writer = _in_thread(write)
        assert not wrote.wait(0.3)  # the frame still sees the geometry it started with
        assert m.geometry_version == before
    assert wrote.wait(10)
    writer.join(10)
    assert m.geometry_version == before + 1


def test_a_waiting_writer_goes_before_the_next_frame():
    m = Map()
    order: list[str] = []
    writing = threading.Event()
    release = threading.Event()

    def write():
        with m.moving():
            writing.set()
            release.wait(10)
            order.append("write")

    def frame():
        with m.tracking_frame():
            order.append("frame")

    writer = _in_thread(write)
    assert writing.wait(10)
    tracker = _in_thread(frame)
    tracker.join(0.3)
    assert order == []  # the frame waits for the write in progress
    release.set()
    writer.join(10)
    tracker.join(10)
    assert order == ["write", "frame"]


def test_the_tracker_may_move_the_map_inside_its_own_frame():
    m = Map()  # initialisation and an inline back end run in the tracker's thread
    with m.tracking_frame():
        with m.moving():
            pass
    assert m.geometry_version == 1
