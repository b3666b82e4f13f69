"""Tracker and back end together on synthetic features: initialisation, metric floor-aligned map,
keyframes and map points, relocalisation after a blank stretch, a frozen camera, a loop closed."""

import threading

import numpy as np
import pytest

from operators.geometry import inv
from operators.slam.backend import Backend, relative_to
from operators.slam.bundle import relative_error
from operators.slam.config import SlamConfig
from operators.slam.features import Features
from operators.slam.map import Map
from operators.slam.mapping import odometry_edges
from operators.slam.metrics import anchored, score_trajectory
from operators.slam.tracking import Tracker
from operators.slam.vocabulary import Vocabulary
from tests.operators.slam.synthetic import K, box_points, camera, descriptors, observe, room_points


class System:
    """A tracker and a back end (synchronous unless asked), and everything the back end emitted."""

    def __init__(self, config: SlamConfig | None = None, synchronous: bool = True):
        self.map = Map()
        self.sent: list[tuple[str, object]] = []
        self.config = config or SlamConfig()
        self.backend = Backend(
            self.map, K, self.config, lambda port, msg, stamp: self.sent.append((port, msg)), synchronous=synchronous
        )
        self.backend.start()
        self.tracker = Tracker(self.map, K, self.config, self.backend)
        self.states: list[str] = []

    def feed(self, feats: Features, i: int):
        result = self.tracker.track(feats, i, int(i * 1e9 / 30))
        self.states.append(result.state)
        return result

    def outputs(self, port: str) -> list:
        return [m for p, m in self.sent if p == port]

    def poses(self) -> dict[int, np.ndarray]:
        with self.map.lock:
            return {i: inv(relative_to(self.map, ref, T, s)) for i, _, ref, T, s in self.tracker.trajectory}


def _sideways(n, step=0.012):
    """A level camera 0.85 m up looking along +x, sliding along -y (the robot drives, the camera looks sideways)."""
    return [camera(0.0, -step * i, yaw=0.004 * i) for i in range(n)]


# The tests on `run` feed the same system one after another: they run on one xdist worker, in order.
ON_THE_SHARED_RUN = pytest.mark.xdist_group("slam_system_run")


@pytest.fixture(scope="module")
def run():
    rng = np.random.default_rng(0)
    points = room_points(rng, 4000)
    desc = descriptors(rng, len(points))
    path = _sideways(150)
    system = System()
    for i, T in enumerate(path):
        system.feed(observe(T, points, desc, rng)[0], i)
    return system, path, points, desc, rng


@ON_THE_SHARED_RUN
def test_initialises_quickly_and_tracks_every_frame_after(run):
    system, path, *_ = run
    first = system.states.index("tracking")
    assert first <= 30  # a second of video
    assert set(system.states[first:]) == {"tracking"}


@ON_THE_SHARED_RUN
def test_map_is_metric_and_floor_aligned(run):
    system, path, points, *_ = run
    assert system.map.floor_aligned
    poses = system.poses()
    idx = sorted(poses)
    kf0 = system.map.keyframes[min(system.map.keyframes)]
    truth = anchored(np.array([path[i] for i in idx]), path[kf0.frame_index])
    score = score_trajectory(np.array([poses[i] for i in idx]), truth)
    assert score.ate_se3_m < 0.01 * score.path_m
    assert score.scale_error < 0.02
    # anchored at the first keyframe: on the floor below it, x along its optical axis
    assert score.rmse_anchor_m < 0.05
    T0 = inv(kf0.T_cw)
    np.testing.assert_allclose(T0[:3, 3], [0, 0, 0.85], atol=0.02)
    assert T0[0, 2] > 0.999


@ON_THE_SHARED_RUN
def test_keyframes_and_incremental_map_points(run):
    system, *_ = run
    kfs = system.outputs("keyframes")
    assert len(kfs) == len(system.map.keyframes) >= 5
    assert [k.keyframe_id for k in kfs] == sorted(k.keyframe_id for k in kfs)
    for k in kfs:
        assert k.keypoints.shape == (len(k.point_ids), 2) and k.T_world_cam.shape == (4, 4)
        assert (k.point_ids >= 0).sum() > 50
    updates = system.outputs("map_points")
    seen = set()
    for u in updates:
        assert len(u.ids) == len(u.positions) == len(u.observations)
        assert not set(u.ids.tolist()) & set(u.removed_ids.tolist())
        seen |= set(u.ids.tolist())
    assert set(system.map.live_points().tolist()) <= seen  # every live point was announced


@ON_THE_SHARED_RUN
def test_blank_frames_lose_tracking_and_a_known_view_relocalises(run):
    system, path, points, desc, rng = run
    n_kf = len(system.map.keyframes)
    n = len(system.states)
    for i in range(5):
        assert system.feed(Features.empty(), n + i).state == "lost"
    assert len(system.map.keyframes) == n_kf  # nothing learnt from nothing
    # the camera reappears where it was 100 frames ago, 1.3 m back: farther than the robot drives
    # in a fifth of a second (max_speed), so not taken at once, but as soon as the time lost allows
    c = system.config
    views = [path[40 + j] for j in range(40)]
    states = [system.feed(observe(T, points, desc, rng)[0], n + 5 + j).state for j, T in enumerate(views)]
    back = states.index("relocalised")
    assert back > 0 and set(states[:back]) == {"lost"} and set(states[back + 1 :]) == {"tracking"}
    since_tracked = (np.arange(40) + 6) / 30  # seconds since frame n - 1
    reachable = [
        np.linalg.norm(T[:3, 3] - path[n - 1][:3, 3]) <= c.max_speed * dt + c.reach_margin_m
        for T, dt in zip(views, since_tracked)
    ]
    assert abs(back - reachable.index(True)) <= 1 and system.tracker.out_of_reach > 0
    kf0 = system.map.keyframes[min(system.map.keyframes)]
    true = anchored(views[back][None], path[kf0.frame_index])[0]
    assert np.linalg.norm(system.poses()[n + 5 + back][:3, 3] - true[:3, 3]) < 0.05


@ON_THE_SHARED_RUN
def test_frozen_camera_adds_no_keyframes(run):
    system, path, points, desc, rng = run
    n_kf = len(system.map.keyframes)
    n = len(system.states)
    still = path[44]
    states = [system.feed(observe(still, points, desc, rng)[0], n + j).state for j in range(40)]
    assert set(states) <= {"tracking", "relocalised"}
    assert len(system.map.keyframes) <= n_kf + 1


COASTING = SlamConfig(coast_keyframes=True)  # opt-in (docs/slam.md: threaded runs)
RESTART = SlamConfig(reinitialise=True)  # opt-in, the same reason


def _drive_through_a_changed_look(odometry: bool, config: SlamConfig | None = None):
    """150 frames sideways; from frame 100 on, every surface looks new (a view the map never had,
    as past a close textureless panel). Odometry (1 % long) is given as the operator gives it:
    the camera's pose in the odometry frame, every frame."""
    rng = np.random.default_rng(3)
    points = room_points(rng, 4000)
    looks = descriptors(rng, len(points)), descriptors(rng, len(points))
    path = _sideways(150)
    system = System(config)
    for i, T in enumerate(path):
        pose = None
        if odometry:
            pose = T.copy()
            pose[:3, 3] *= 1.01
        feats = observe(T, points, looks[i >= 100], rng)[0]
        result = system.tracker.track(feats, i, int(i * 1e9 / 30), pose)
        system.states.append(result.state)
    return system, path


def _late_position_error(system: System, path: list[np.ndarray], first: int) -> float:
    """Largest error of the tracked camera positions from frame ``first`` on (SLAM's anchor frame)."""
    poses = system.poses()
    late = [i for i in sorted(poses) if i >= first]
    kf0 = system.map.keyframes[min(system.map.keyframes)]
    truth = anchored(np.array([path[i] for i in late]), path[kf0.frame_index])
    est = np.array([poses[i] for i in late])
    return float(np.abs(est[:, :3, 3] - truth[:, :3, 3]).max())


def test_with_odometry_tracking_resumes_in_views_the_map_never_had():
    system, path = _drive_through_a_changed_look(odometry=True)
    after = system.states[100:]
    assert after[0] == "lost"
    back = next(j for j, s in enumerate(after) if s != "lost")
    assert back <= 30 and set(after[back + 1 :]) == {"tracking"}  # within a second, then for good
    assert _late_position_error(system, path, 100) < 0.05  # where odometry and the new points say
    # keyframes keep their odometry; BA and the pose graph get one edge per consecutive pair, and
    # the optimised keyframes agree with it to within its sigma
    m = system.map
    ids = sorted(m.keyframes)
    edges = odometry_edges(m, ids, system.config)
    assert len(edges) >= len(ids) - 3
    for e in edges:
        assert e.j == e.i + 1 and 0.005 <= e.sigma_trans < 0.02
        err = relative_error(m.keyframes[ids[e.i]].T_cw, m.keyframes[ids[e.j]].T_cw, e)
        assert np.abs(err[3:]).max() < 3.0


def test_without_odometry_the_same_views_stay_lost():
    """Views no keyframe saw: a keyframe placed by the coasting motion model has nothing to match."""
    system, _ = _drive_through_a_changed_look(odometry=False, config=COASTING)
    assert system.states[100:].count("lost") >= 45


def test_without_odometry_a_new_part_of_the_map_starts_in_views_the_map_never_had():
    """``reinitialise``: two views of the new look start a part of the map of its own, placed by
    the camera's mean step before the loss; tracking resumes on it, and no point links it to the
    rest."""
    system, path = _drive_through_a_changed_look(odometry=False, config=RESTART)
    after = system.states[100:]
    assert after[0] == "lost"
    back = next(j for j, s in enumerate(after) if s != "lost")
    assert back <= 20 and after[back] == "relocalised" and set(after[back + 1 :]) == {"tracking"}
    restarts = system.backend.stats.restarts
    assert len(restarts) == 1 and 100 <= restarts[0]["frame_index"] < 100 + back
    assert _late_position_error(system, path, 100 + back) < 0.05
    m = system.map
    with m.lock:
        first_new = restarts[0]["keyframes"][0]
        new = [kf for k, kf in m.keyframes.items() if k >= first_new]
        assert len(new) >= 3  # it grows: keyframes follow the restart's two
        for kf in new:
            for pid in kf.point_ids[kf.point_ids >= 0]:
                assert min(m.obs[pid]) >= first_new  # seen by no keyframe from before the loss


def _drive_past_a_panel(config: SlamConfig | None = None):
    """150 frames sideways; from frame 100 on, a panel hides every point the map holds, and the
    camera sees only features that earlier keyframes saw but never mapped (T seed 1's partition:
    beside it, a strip of the room the map had only at the edge of its views)."""
    rng = np.random.default_rng(4)
    points = room_points(rng, 4000)
    desc = descriptors(rng, len(points))
    path = _sideways(150)
    system = System(config)
    seen: dict[int, np.ndarray] = {}  # frame -> which room point each keypoint is
    hidden = np.zeros(len(points), bool)
    for i, T in enumerate(path):
        if i == 100:
            with system.map.lock:
                for kf in system.map.keyframes.values():
                    hidden[seen[kf.frame_index][kf.point_ids >= 0]] = True
        feats, seen[i] = observe(T, points, desc, rng)
        keep = np.flatnonzero(~hidden[seen[i]])
        system.feed(feats.subset(keep), i)
        seen[i] = seen[i][keep]
    return system, path


def test_without_odometry_a_keyframe_placed_while_coasting_maps_what_earlier_keyframes_saw():
    """The motion model coasts half a second after a loss; one keyframe placed by it lets the
    back end triangulate the features it shares with the keyframes before the loss."""
    system, path = _drive_past_a_panel(COASTING)
    after = system.states[100:]
    assert after[0] == "lost"
    back = next(j for j, s in enumerate(after) if s != "lost")
    assert back <= 20 and set(after[back + 1 :]) == {"tracking"}
    assert _late_position_error(system, path, 100) < 0.05
    # and tracking on it makes keyframes again: its points, seen by two keyframes, count as the
    # reference's (with only those seen by three, none would, and no keyframe would follow)
    with system.map.lock:
        assert sum(kf.frame_index >= 100 for kf in system.map.keyframes.values()) >= 2
    stays, _ = _drive_past_a_panel()  # the default: no keyframe while lost without odometry
    assert stays.states[100:].count("lost") >= 45


def _kidnap(config: SlamConfig | None = None):
    """100 frames sideways; then the camera is carried off to a view the map never had and held
    still there for 30 frames while the motion model coasts on; then it is put back on its path."""
    rng = np.random.default_rng(5)
    points = room_points(rng, 4000)
    looks = descriptors(rng, len(points)), descriptors(rng, len(points))
    path = _sideways(160)
    system = System(config)
    for i in range(100):
        system.feed(observe(path[i], points, looks[0], rng)[0], i)
    elsewhere = camera(1.0, 1.5, yaw=1.2)
    for i in range(100, 130):
        system.feed(observe(elsewhere, points, looks[1], rng)[0], i)
    for i in range(130, 160):
        system.feed(observe(path[i], points, looks[0], rng)[0], i)
    return system, _late_position_error(system, path, 130)


def test_a_kidnapped_camera_does_not_poison_the_map_through_coasting_keyframes():
    """The keyframe the motion model places while the camera is away is placed wrong, but shares
    no feature with a tracked keyframe, so it maps nothing: the camera relocalises when put back
    and tracks no worse than without such keyframes."""
    system, error = _kidnap(COASTING)
    _, error_without = _kidnap()
    with system.map.lock:
        away = [kf for kf in system.map.keyframes.values() if 100 <= kf.frame_index < 130]
        assert len(away) == 1 and not (away[0].point_ids >= 0).any()  # placed, and it maps nothing
    assert set(system.states[100:130]) == {"lost"}
    assert system.states[130] == "relocalised" and set(system.states[131:]) == {"tracking"}
    assert error <= error_without + 0.005


def test_threaded_back_end_maps_keyframes_while_the_vocabulary_trains(monkeypatch):
    """A training runs in the back end's idle time, a step at a time: keyframes that arrive while
    it is unfinished are mapped, not queued behind it, and its vocabulary arrives when it ends."""
    started, release, finished = threading.Event(), threading.Event(), threading.Event()
    train = Vocabulary.training

    def held_training(descriptors, *args, **kwargs):
        started.set()
        while not release.wait(0.002):
            yield  # a step of a training that does not end until the test lets it
        result = yield from train(descriptors, *args, **kwargs)
        finished.set()
        return result

    monkeypatch.setattr(Vocabulary, "training", held_training)
    rng = np.random.default_rng(0)
    points = room_points(rng, 4000)
    desc = descriptors(rng, len(points))
    # keyframes often (a larger share of the reference's points to keep), the first training early
    system = System(SlamConfig(kf_tracked_ratio=0.98, vocabulary_first=4), synchronous=False)
    backend, first = system.backend, None
    try:
        for i, T in enumerate(_sideways(150)):
            system.feed(observe(T, points, desc, rng)[0], i)
            if first is None and len(system.map.keyframes) >= system.config.vocabulary_first:
                backend.flush()  # the map is large enough to train: idle, the back end begins
                assert started.wait(10)
                first = backend.stats.keyframes
        backend.flush()  # every keyframe submitted since is mapped ...
        assert not finished.is_set() and backend.vocabulary is None  # ... while the training is held
        mapped_while_held = backend.stats.keyframes
        assert first is not None and mapped_while_held >= first + 3
        release.set()
        assert finished.wait(30)
    finally:
        release.set()
        backend.stop()  # after the training's last step: its vocabulary is in place
    assert backend.error is None and backend.stats.trainings == 1 and backend.vocabulary is not None
    with system.map.lock:
        assert all(kf.bow is not None for kf in system.map.keyframes.values())  # every keyframe quantised
    assert backend.stats.keyframes == mapped_while_held


@pytest.mark.slow
def test_a_revisited_place_closes_the_loop_and_its_event_carries_the_corrected_keyframes():
    """A camera driving a circle in a walled room, looking ahead, sees where it started again
    after a lap: the loop closes there, lowers the drift, and its ``pose_graph`` event carries
    the keyframe poses the map keeps."""
    rng = np.random.default_rng(0)
    points = box_points(rng, 3000)
    desc = descriptors(rng, len(points))
    radius, step = 1.5, 0.03
    lap = int(2 * np.pi * radius / step)
    path = [
        camera(radius * np.cos(a), radius * np.sin(a), yaw=a + np.pi / 2)
        for a in np.arange(int(1.15 * lap)) * step / radius
    ]
    system = System()
    before: list[dict[int, np.ndarray]] = []
    system.backend.before_loop = lambda: before.append(system.poses())
    for i, T in enumerate(path):
        system.feed(observe(T, points, desc, rng)[0], i)
    assert "lost" not in system.states

    loops = system.backend.stats.loops
    assert len(loops) >= 1 and loops[0]["frame_index"] > 0.8 * lap
    assert system.map.keyframes[loops[0]["match_kf"]].frame_index < 0.1 * lap  # where it started
    anchor = path[system.map.keyframes[min(system.map.keyframes)].frame_index]
    final = system.poses()
    frames = sorted(before[0])
    truth = anchored(np.array([path[i] for i in frames]), anchor)
    drift = score_trajectory(np.array([before[0][i] for i in frames]), truth).ate_se3_m
    closed = score_trajectory(np.array([final[i] for i in frames]), truth).ate_se3_m
    assert closed < 0.7 * drift  # most of the drift removed (about 1 cm over this lap)

    events = system.outputs("pose_graph")
    versions = [e.map_version for e in events]
    assert versions == sorted(set(versions))
    loop_events = [e for e in events if e.reason == "loop_closure"]
    assert len(loop_events) == len(loops)
    event = loop_events[0]
    with system.map.lock:
        kept = {k: kf.center for k, kf in system.map.keyframes.items()}
        frame_of = {k: kf.frame_index for k, kf in system.map.keyframes.items()}
    ids = [k for k in event.keyframe_ids.tolist() if k in kept]
    culled = {int(k) for m in system.outputs("map_points") for k in m.removed_keyframes}
    assert set(event.keyframe_ids.tolist()) - set(ids) <= culled  # the rest were culled as redundant since
    assert len(ids) >= 0.8 * len(event.keyframe_ids)
    event_poses = dict(zip(event.keyframe_ids.tolist(), event.T_world_cam))
    offsets = np.array([np.linalg.norm(event_poses[k][:3, 3] - kept[k]) for k in ids])
    assert np.median(offsets) < 0.03  # later local BA and floor re-fits only refine it
    event_truth = anchored(np.array([path[frame_of[k]] for k in ids]), anchor)
    assert score_trajectory(np.array([event_poses[k] for k in ids]), event_truth).ate_se3_m < 0.04
