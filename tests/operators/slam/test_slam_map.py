"""The map's frame gate (geometry moves only between tracker frames, writers are not starved) and
its points' summaries."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from operators.slam.features import Features
from operators.slam.map import Map
from operators.slam.matching import hamming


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


def _point_in_numpy(m: Map, pid: int) -> tuple[np.ndarray, np.ndarray, float]:
    """One point's descriptor, normal and max distance as the map computed them point by point
    (before ``update_points`` batched them): the reference."""
    observers = [(m.keyframes[k], i) for k, i in m.obs[pid].items() if k in m.keyframes]
    descs = np.stack([kf.feats.desc[i] for kf, i in observers])
    n = len(descs)
    if n > 2:
        d = np.sort(hamming(descs[:, None, :], descs[None, :, :]), axis=1)
        desc = descs[int(np.argmin(d[:, (n - 1) // 2] + d[:, n // 2]))]
    else:
        desc = descs[0]
    rays = np.array([m.pos[pid] - kf.center for kf, _ in observers])
    rays /= np.linalg.norm(rays, axis=1)[:, None]
    normal = rays.mean(0) / np.linalg.norm(rays.mean(0))
    ref = m.keyframes.get(int(m.ref_kf[pid]), observers[0][0])
    level = int(ref.feats.octave[m.obs[pid].get(ref.id, observers[0][1])])
    return desc, normal, float(np.linalg.norm(m.pos[pid] - ref.center)) * m.scale_factor**level


def test_points_updated_together_match_the_per_point_rule():
    """Descriptors (the least median distance, groups of 1 to 8 observers, repeated descriptors),
    viewing directions and distance ranges, with a reference keyframe that left the map."""
    rng = np.random.default_rng(3)
    m = Map()
    n_kp = 40
    kfs = []
    for k in range(8):
        feats = Features(
            rng.uniform(0, 640, (n_kp, 2)).astype(np.float32),
            rng.integers(0, 8, n_kp).astype(np.int8),
            np.zeros(n_kp, np.float32),
            rng.integers(0, 256, (n_kp, 32), dtype=np.uint8),
        )
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(rng.normal(0, 0.2, 3)).as_matrix()
        T[:3, 3] = rng.normal(0, 1, 3)
        kfs.append(m.new_keyframe(k, k, T, feats, np.full(n_kp, -1, np.int64)))
    kfs[5].feats.desc[:10] = kfs[4].feats.desc[:10]  # equal distances: ties broken as the reference does
    observers = [[(kf, int(rng.integers(n_kp))) for kf in kfs[: 1 + p % 8]] for p in range(24)]
    ids = m.add_points(rng.normal(0, 3, (24, 3)) + [0.0, 0.0, 6.0], observers)
    del m.keyframes[kfs[0].id]  # the first observer (every point's reference) is gone
    m.update_points(ids)
    checked = [int(p) for p in ids if any(k in m.keyframes for k in m.obs[p])]
    assert len(checked) == 21  # (every eighth point had only that observer)
    for pid in checked:
        desc, normal, max_dist = _point_in_numpy(m, int(pid))
        np.testing.assert_array_equal(m.desc[pid], desc)
        np.testing.assert_allclose(m.normal[pid], normal, atol=1e-12)
        assert m.max_dist[pid] == pytest.approx(max_dist, rel=1e-12)
        assert m.min_dist[pid] == pytest.approx(max_dist / m.scale_factor ** (m.n_levels - 1), rel=1e-12)
