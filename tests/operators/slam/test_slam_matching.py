"""Matching, vocabulary and the Sim(3) solver on synthetic features with known correspondences."""

import numpy as np
from scipy.spatial.transform import Rotation

from operators.geometry import inv, sim3, sim3_scale, umeyama
from operators.slam.loop import ransac_sim3, refine_sim3, sim3_inliers
from operators.slam.mapping import fundamental
from operators.slam.matching import (
    KeypointIndex,
    hamming,
    match_epipolar,
    match_ratio,
    rotation_consistent,
    unique_best,
)
from operators.slam.vocabulary import Database, Vocabulary
from tests.operators.slam.synthetic import K, camera, descriptors, observe, room_points


def test_search_by_projection_finds_the_true_keypoints():
    rng = np.random.default_rng(0)
    points = room_points(rng)
    desc = descriptors(rng, len(points))
    feats, idx = observe(camera(0, 0), points, desc, rng)
    index = KeypointIndex(feats.xy, feats.octave, feats.desc)
    # project with a slightly wrong pose (as a motion model would) and search 12 px around
    T = inv(camera(0.01, -0.02, yaw=0.004))
    pc = points[idx] @ T[:3, :3].T + T[:3, 3]
    uv = pc[:, :2] / pc[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
    q, t, d = index.search(uv, desc[idx], np.full(len(idx), 12.0), level=np.zeros(len(idx), np.int16))
    assert len(q) > 0.9 * len(idx)
    assert np.mean(q == t) > 0.99  # keypoint i is point idx[i]
    assert len(np.unique(t)) == len(t)  # one-to-one
    allowed = np.zeros(len(feats), bool)
    assert len(index.search(uv, desc[idx], np.full(len(idx), 12.0), allowed=allowed)[0]) == 0


def _search_in_numpy(index, uv, desc, radius, level=None, max_dist=100, ratio=0.8, k=10, allowed=None):
    """The search as it was written in numpy (before its core was compiled): the reference."""
    k = min(k, len(index.xy))
    d_px, nn = index.tree.query(uv, k=k, distance_upper_bound=float(np.max(radius)))
    d_px, nn = d_px.reshape(len(uv), k), nn.reshape(len(uv), k)
    ok = nn < len(index.xy)
    nn_safe = np.where(ok, nn, 0)
    ok &= d_px <= radius[:, None]
    if level is not None:
        ok &= np.abs(index.octave[nn_safe].astype(np.int16) - level[:, None]) <= 1
    if allowed is not None:
        ok &= allowed[nn_safe]
    dist = np.where(ok, hamming(index.desc[nn_safe], desc[:, None, :]), 1 << 20)
    rows = np.arange(len(uv))
    arg = np.argmin(dist, axis=1)
    best = dist[rows, arg]
    octs = index.octave[nn_safe]
    same = octs == octs[rows, arg][:, None]
    same[rows, arg] = False
    second = np.where(same, dist, 1 << 20).min(axis=1)
    q = np.flatnonzero((best <= max_dist) & (best < ratio * second))
    t, dq = nn_safe[q, arg[q]], best[q]
    keep = unique_best(t, dq)
    return q[keep], t[keep], dq[keep]


def test_compiled_search_matches_the_numpy_reference():
    """Crowded keypoints, repeated descriptors (ties), other levels, masks, k = 1, no neighbours."""
    rng = np.random.default_rng(7)
    n_kp = 400
    xy = rng.uniform(0, 100, (n_kp, 2)).astype(np.float32)
    octave = rng.integers(0, 4, n_kp).astype(np.int8)
    kp_desc = rng.integers(0, 256, (n_kp, 32), dtype=np.uint8)
    # the same descriptors a pixel away at another level (a corner found twice): ties in distance
    kp_desc[200:260] = kp_desc[140:200]
    xy[200:260] = xy[140:200] + 1.0
    octave[200:260] = (octave[140:200] + 1) % 4
    index = KeypointIndex(xy, octave, kp_desc)
    src = np.r_[rng.integers(0, n_kp, 240), rng.integers(140, 200, 60)]
    uv = xy[src] + rng.normal(0, 2, (300, 2))
    uv[:20] += 500  # far from every keypoint
    desc = kp_desc[src].copy()
    flip = rng.random(desc.shape) < 0.05
    desc[flip] ^= rng.integers(1, 256, flip.sum(), dtype=np.uint8)
    radius = rng.uniform(2, 8, 300)
    level = rng.integers(0, 4, 300).astype(np.int16)
    allowed = rng.random(n_kp) < 0.8
    cases = [
        dict(),
        dict(level=level),
        dict(level=level, allowed=allowed),
        dict(max_dist=50, ratio=1.0),
        dict(k=1, level=level),
        dict(ratio=0.9, allowed=allowed),
    ]
    for kwargs in cases:
        ours = index.search(uv, desc, radius, **kwargs)
        reference = _search_in_numpy(index, uv, desc, radius, **kwargs)
        assert len(reference[0]) > 20
        for a, b in zip(ours, reference):
            np.testing.assert_array_equal(a, b)


def test_epipolar_matching_matches_the_numpy_band_and_ratio_test():
    """The compiled band search gives what the dense numpy band and match_ratio gave, on two
    views of the room: true pairs, repeated descriptors (ties), masked keypoints."""
    rng = np.random.default_rng(11)
    points = room_points(rng, 1200)
    desc = descriptors(rng, len(points))
    desc[600:700] = desc[500:600]  # repeated texture: equal distances to two keypoints
    T1, T2 = camera(0.0, 0.0), camera(0.0, -0.3, yaw=0.05)
    f1, i1 = observe(T1, points, desc, rng)
    f2, _ = observe(T2, points, desc, rng)
    F = fundamental(K, inv(T1), inv(T2))
    lines = np.c_[f1.xy, np.ones(len(f1))] @ F.T
    x2 = np.c_[f2.xy, np.ones(len(f2))]
    sigma2 = 1.2 ** (2 * f2.octave.astype(float))
    allowed = rng.random(len(f2)) < 0.9
    for ratio, max_dist in ((0.7, 75), (0.9, 100)):
        q, t = match_epipolar(f1.desc, f2.desc, lines, f2.xy, sigma2, f1.octave, f2.octave, allowed, ratio, max_dist)
        d2 = (lines @ x2.T) ** 2 / (lines[:, 0:1] ** 2 + lines[:, 1:2] ** 2 + 1e-12)
        band = (d2 < 3.84 * sigma2[None]) & (np.abs(f1.octave[:, None].astype(int) - f2.octave[None]) <= 1)
        band[:, ~allowed] = False
        ref_q, ref_t = match_ratio(f1.desc, f2.desc, ratio=ratio, max_dist=max_dist, mask=band)
        assert len(ref_q) > 300
        np.testing.assert_array_equal(q, ref_q)
        np.testing.assert_array_equal(t, ref_t)


def test_ratio_matching_and_rotation_histogram():
    rng = np.random.default_rng(1)
    a = descriptors(rng, 300)
    b = a.copy()
    bits = np.unpackbits(b, axis=1)
    bits ^= (rng.random(bits.shape) < 0.05).astype(np.uint8)
    perm = rng.permutation(300)
    b = np.packbits(bits, axis=1)[perm]  # b[j] is a noisy copy of a[perm[j]]
    q, t = match_ratio(a, b)
    assert len(q) > 280
    assert np.mean(perm[t] == q) > 0.99
    assert len(q) == len(np.unique(t))
    assert len(match_ratio(a, b, mask=np.zeros((300, 300), np.uint8))[0]) == 0
    angles = rng.uniform(0, 360, 200)
    consistent = rotation_consistent(angles, angles - 10.0 + rng.normal(0, 1, 200))
    assert consistent.mean() > 0.9
    assert not rotation_consistent(angles, rng.uniform(0, 360, 200)).all()


def test_vocabulary_ranks_the_revisited_place_first():
    rng = np.random.default_rng(2)
    points = room_points(rng, 4000)
    desc = descriptors(rng, len(points))
    views = [camera(0.5, -2.5 + 0.5 * i, yaw=-0.3 + 0.06 * i) for i in range(10)]
    images = [observe(T, points, desc, rng)[0].desc for T in views]
    vocab, _ = Vocabulary.train(images, n_words=200, seed=0)
    db = Database()
    for i, d in enumerate(images):
        db.add(i, vocab.bow(vocab.words(d)))
    again = observe(camera(0.55, -2.5 + 0.5 * 6, yaw=-0.3 + 0.06 * 6), points, desc, rng)[0]
    ranked = db.query(vocab.bow(vocab.words(again.desc)))
    assert ranked[0][1] == 6


def test_sim3_ransac_and_refinement_recover_a_known_similarity():
    rng = np.random.default_rng(3)
    X2 = np.c_[rng.uniform(-2, 2, 200), rng.uniform(-1, 1, 200), rng.uniform(3, 6, 200)]  # camera 2 frame
    S12 = sim3(Rotation.from_rotvec([0.05, -0.1, 0.02]).as_matrix(), [0.3, -0.1, 0.2], 1.3)
    X1 = X2 @ S12[:3, :3].T + S12[:3, 3]
    uv1 = X1[:, :2] / X1[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2] + rng.normal(0, 0.5, (200, 2))
    uv2 = X2[:, :2] / X2[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2] + rng.normal(0, 0.5, (200, 2))
    X1_noisy = X1 + rng.normal(0, 0.01, X1.shape)
    X1_noisy[:40] += rng.uniform(-1, 1, (40, 3))  # 20 % wrong matches
    sigma = np.ones(200)
    found = ransac_sim3(K, X1_noisy, X2, uv1, uv2, sigma, sigma, rng)
    assert found is not None
    S, inliers = found
    assert inliers[40:].mean() > 0.5 and inliers[:40].mean() < 0.1
    S = refine_sim3(K, S, X1_noisy[inliers], X2[inliers], uv1[inliers], uv2[inliers], sigma[inliers], sigma[inliers])
    final = sim3_inliers(K, S, X1_noisy, X2, uv1, uv2, sigma, sigma)
    assert final[40:].mean() > 0.8 and final[:40].mean() < 0.1
    assert abs(sim3_scale(S) - 1.3) < 0.02
    assert np.linalg.norm(S[:3, 3] - S12[:3, 3]) < 0.05


def _ransac_one_by_one(K, X1, X2, uv1, uv2, sigma1, sigma2, rng, iterations=300, min_inliers=20, with_scale=True):
    """ransac_sim3 as it was written, a hypothesis at a time: the reference."""
    n = len(X1)
    if n < max(3, min_inliers):
        return None
    best, best_mask = None, None
    for _ in range(iterations):
        idx = rng.choice(n, 3, replace=False)
        R, t, s = umeyama(X2[idx], X1[idx], with_scale=with_scale)
        if not np.isfinite(s) or s <= 0:
            continue
        S = sim3(R, t, s)
        mask = sim3_inliers(K, S, X1, X2, uv1, uv2, sigma1, sigma2)
        if best_mask is None or mask.sum() > best_mask.sum():
            best, best_mask = S, mask
            if mask.sum() > 0.8 * n:
                break
    if best_mask is None or best_mask.sum() < min_inliers:
        return None
    R, t, s = umeyama(X2[best_mask], X1[best_mask], with_scale=with_scale)
    S = sim3(R, t, s)
    mask = sim3_inliers(K, S, X1, X2, uv1, uv2, sigma1, sigma2)
    return (S, mask) if mask.sum() >= min_inliers else (best, best_mask)


def test_sim3_ransac_scores_hypotheses_at_once_as_one_at_a_time():
    """Same similarity, inliers and random draws as the sequential search, from all outliers to
    none (where it stops early), with and without scale, with coincident points."""
    outcomes = set()
    for trial in range(24):
        rng = np.random.default_rng(trial)
        n = int(rng.integers(15, 300))
        X2 = np.c_[rng.uniform(-2, 2, n), rng.uniform(-1, 1, n), rng.uniform(2, 6, n)]
        R = Rotation.from_rotvec(rng.normal(0, 0.1, 3)).as_matrix()
        S12 = sim3(R, rng.normal(0, 0.3, 3), rng.uniform(0.8, 1.3))
        X1 = X2 @ S12[:3, :3].T + S12[:3, 3] + rng.normal(0, 0.01, (n, 3))
        uv1 = X1[:, :2] / X1[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2] + rng.normal(0, 0.5, (n, 2))
        uv2 = X2[:, :2] / X2[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2] + rng.normal(0, 0.5, (n, 2))
        wrong = int(rng.uniform(0, 1) * n)
        X1[:wrong] += rng.uniform(-1, 1, (wrong, 3))
        if trial % 4 == 0:  # three matches at one point: degenerate samples
            X2[1:3], X1[1:3] = X2[0], X1[0]
        sigma = rng.uniform(1, 2, n)
        for with_scale in (True, False):
            ours_rng, ref_rng = np.random.default_rng(trial), np.random.default_rng(trial)
            ours = ransac_sim3(K, X1, X2, uv1, uv2, sigma, sigma, ours_rng, with_scale=with_scale)
            ref = _ransac_one_by_one(K, X1, X2, uv1, uv2, sigma, sigma, ref_rng, with_scale=with_scale)
            assert (ours is None) == (ref is None)
            if ref is not None:
                np.testing.assert_array_equal(ours[0], ref[0])
                np.testing.assert_array_equal(ours[1], ref[1])
                outcomes.add("early" if ref[1].mean() > 0.8 else "found")
            else:
                outcomes.add("none")
            assert ours_rng.random() == ref_rng.random()  # it drew as far as the search went
    assert outcomes == {"early", "found", "none"}
