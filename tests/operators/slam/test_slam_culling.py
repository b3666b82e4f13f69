"""Keyframe culling and point rows: a revisit replaces keyframes, and the map stays as large as
what it holds, while every pose and id handed out stays valid."""

from __future__ import annotations

import numpy as np

from operators.geometry import inv, se3
from operators.slam.backend import relative_to
from operators.slam.config import SlamConfig
from operators.slam.features import Features
from operators.slam.map import REUSE_AFTER, Map
from operators.slam.mapping import Changes, cull_keyframes

N = 100  # points of the revisited place


def _feats(rng: np.random.Generator, n: int) -> Features:
    return Features(
        rng.uniform(0, 640, (n, 2)).astype(np.float32),
        np.zeros(n, np.int8),
        np.zeros(n, np.float32),
        rng.integers(0, 256, (n, 32), dtype=np.uint8),
    )


def _keyframe(m: Map, rng: np.random.Generator, x: float):
    """A keyframe at ``x``, a second after the one before."""
    n = len(m.keyframes)
    return m.new_keyframe(n, int(n * 1e9), se3(np.eye(3), [-x, 0.0, 0.0]), _feats(rng, N), np.full(N, -1))


def _revisit(first=(0.0, 0.05, 0.1, 0.12), elsewhere=12, second=(0.02, 0.06, 0.1, 0.13)) -> tuple[Map, list[int]]:
    """Keyframes 0-3 of a first pass see a place (x 0-0.12 m), 4-15 drive elsewhere, 16-19 of a
    second pass see the same place again: every point of the place is seen by all eight."""
    rng = np.random.default_rng(0)
    m = Map()
    place = [_keyframe(m, rng, x) for x in first]
    for i in range(elsewhere):  # points of their own, shared with nothing
        kf = _keyframe(m, rng, 5.0 + i)
        m.add_points(rng.normal(size=(N, 3)) + [5.0 + i, 0, 4], [[(kf, j)] * 3 for j in range(N)])
    place += [_keyframe(m, rng, x) for x in second]
    m.add_points(rng.normal(size=(N, 3)) + [0, 0, 4], [[(kf, j) for kf in place] for j in range(N)])
    for kf in m.keyframes.values():
        m.update_connections(kf)
    return m, [kf.id for kf in place]


def test_a_revisit_culls_the_earlier_passs_redundant_keyframes():
    m, place = _revisit()
    assert place == [0, 1, 2, 3, 16, 17, 18, 19]
    T_c3 = se3(np.eye(3), [0.3, 0.0, 0.1])  # a tracked frame held relative to keyframe 3
    before = relative_to(m, 3, T_c3, 1.0)
    changes = Changes()
    cull_keyframes(m, m.keyframes[19], SlamConfig(), changes)
    # keyframes 0 and 1 fix the gauge, 16-19 are the newest (local BA's window): 2 and 3 go
    assert set(changes.removed_keyframes) == {2, 3} and set(changes.removed_keyframes.values()) <= set(m.keyframes)
    assert sorted(m.keyframes) == [k for k in range(20) if k not in (2, 3)]
    assert np.allclose(relative_to(m, 3, T_c3, 1.0), before)  # re-anchored on the kept keyframe
    assert not changes.removed and changes.moved == set(m.points_of([16]))  # six observers left: announced
    for pid in m.points_of([16]):
        assert set(m.obs[pid]) == {0, 1, 16, 17, 18, 19} and m.ref_kf[pid] in m.keyframes
    assert all(not {2, 3} & set(kf.covis) and kf.parent not in (2, 3) for kf in m.keyframes.values())


def test_a_single_pass_keeps_its_keyframes():
    """Sixteen keyframes 2 cm apart of one slow pass, all seeing the same points: the older ones
    are redundant by their points, but no keyframe of another pass is near: nothing is culled."""
    m, place = _revisit(first=0.02 * np.arange(16), elsewhere=0, second=())
    changes = Changes()
    cull_keyframes(m, m.keyframes[15], SlamConfig(), changes)
    assert not changes.removed_keyframes and len(m.keyframes) == 16


def test_rows_of_bad_points_are_reused_but_their_ids_never():
    rng = np.random.default_rng(1)
    m = Map()
    kf = _keyframe(m, rng, 0.0)
    rows = m.add_points(np.zeros((10, 3)), [[(kf, j)] for j in range(10)])
    ids = m.ids(rows)
    for r in rows[:4]:
        m.set_bad(int(r))
    m.replace(int(rows[4]), int(rows[5]))
    assert m.resolve(int(rows[4])) == rows[5]
    for _ in range(REUSE_AFTER - 1):
        _keyframe(m, rng, 0.0)
    early = m.add_points(np.zeros((2, 3)), [[(kf, 10 + j)] for j in range(2)])
    assert not set(early) & set(rows)  # too soon: fresh rows
    _keyframe(m, rng, 0.0)
    late = m.add_points(np.ones((6, 3)), [[(kf, 20 + j)] for j in range(6)])
    assert set(late[:5]) == set(rows[:5]) and late[5] == m.n_points - 1  # the five bad rows, then a fresh one
    new_ids = m.ids(late)
    assert not set(new_ids) & set(ids) and new_ids.min() > m.ids(early).max()  # ids only rise
    assert m.resolve(int(rows[4])) == rows[4]  # a reused row is its new point, not a merged one
    assert m.ids(np.array([-1, late[0]])).tolist() == [-1, new_ids[0]]
    assert np.allclose(inv(m.keyframes[0].T_cw), np.eye(4))
