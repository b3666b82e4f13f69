"""MonoSlam on rendered frames of scene I: poses, keyframes, map points, people masks, TUM file,
degenerate input (black, blank, frozen, a jump, malformed frames) and the CLI."""

import json
import threading
import time

import numpy as np
import pytest

from operators.geometry import inv, read_tum
from operators.messages import Frame, Human, Humans, Intrinsics
from operators.perception.detect.oracle import oracle_humans
from operators.sim import load_scene, render_cached, write_render
from operators.sim.operator import odometry_messages
from operators.slam import MonoSlam
from operators.slam.backend import Backend
from operators.slam.cli import main as slam_cli
from operators.slam.cli import slam_params
from operators.slam.run import RunOptions, run_frames, summarise
from operators.slam.tracking import Tracker

START, STOP = 1200, 1350  # a stretch where the floor is in view: the map becomes metric quickly
pytestmark = pytest.mark.xdist_group("slam_operator")  # one worker makes the session's SLAM run, not each


@pytest.fixture(scope="session")
def clip():
    scene = load_scene("I", seed=0, people=4)  # the demo's scene: its render is in the cache
    return scene, list(render_cached(scene).frames(START, STOP))


@pytest.fixture(scope="session")
def run(clip, tmp_path_factory):
    scene, frames = clip
    tum = tmp_path_factory.mktemp("slam") / "trajectory.tum"
    result = run_frames(iter(frames), scene.fps, RunOptions(params={"out_dir": str(tum.parent)}), world=scene.world)
    return result, summarise(result), tum


@pytest.mark.slow
def test_tracks_the_clip_metric_and_accurate(run):
    result, summary, _ = run
    assert summary["initialised_at_frame"] - START <= 30
    assert summary["lost_s"] == 0.0
    traj = summary["truth"]["trajectory"]
    assert traj["ate_se3_m"] < 0.02 * traj["path_m"]
    # 1.8 m of path: the scale is the first floor fits' (2.7 % without the shadow mask, 5.3 % with
    # it, which also hides floor near people); over a lap it is within 1 % (benchmarks/slam.py)
    assert traj["scale_error"] < 0.06
    assert summary["backend_error"] is None


def test_a_pose_for_every_frame(run, clip):
    result, _, _ = run
    poses = result.slam.context.outputs("pose")
    assert [p.frame_index for p in poses] == list(range(START, STOP))
    for p in poses:
        assert p.state in ("initialising", "tracking", "lost", "relocalised")
        assert len(p.point_ids) == len(p.keypoints) == p.tracked_points
    tracked = [p for p in poses if p.state == "tracking"]
    assert min(p.tracked_points for p in tracked) >= 20
    assert all(np.isclose(np.linalg.det(p.T_world_cam[:3, :3]), 1.0) for p in tracked)


def test_keyframes_map_points_and_masks(run):
    result, summary, _ = run
    slam = result.slam
    kfs = slam.context.outputs("keyframes")
    assert len(kfs) == summary["keyframes"] + summary["culled_keyframes"] and summary["keyframes"] > 3
    announced = set()
    for u in slam.context.outputs("map_points"):
        announced |= set(u.ids.tolist())
    assert set(slam.map.ids(slam.map.live_points()).tolist()) <= announced
    # with the people masked, no map point comes from a person, and (almost) none sits in the
    # volume they walked through; what is there is wrong matches, on no surface they see (here
    # 10 of 1636 at FAST threshold 5, 0 of 1110 at 12; over whole laps 0.6-2.2 % at either)
    people = summary["truth"]["points_on_people"]
    assert people["on_people_pixels"] == 0
    assert people["inside_paths"] <= 0.01 * people["points"]
    assert people["inside_paths_on_a_surface"] == 0
    assert people["points"] > 300


def test_trajectory_file_written_at_finish(run):
    result, _, tum = run
    stamps, poses = read_tum(tum)
    idx, stamps2, poses2 = result.slam.trajectory()
    assert len(stamps) == len(idx) > 100
    np.testing.assert_allclose(stamps, stamps2, atol=1e-6)
    np.testing.assert_allclose(poses[:, :3, 3], poses2[:, :3, 3], atol=1e-5)


def test_degenerate_input_is_reported_not_fatal(clip):
    scene, frames = clip
    slam = MonoSlam({"synchronous": True})
    slam.setup()

    def feed(frame, truth=None):
        if truth is not None:
            slam.on_input("humans", Humans(frame_index=frame.index, humans=oracle_humans(truth, frame.intrinsics, 0.0)))
        slam.on_input("frames", frame)
        return slam.context.outputs("pose")[-1].state

    def variant(i, image):
        f = Frame(index=i, image=image, intrinsics=frames[0][0].intrinsics)
        f.header.stamp_ns = int(i * 1e9 / 30)
        return f

    states = [feed(f, t) for f, t in frames[:70]]
    assert states[-1] == "tracking"

    def first_pass(index):
        """Where the first pass over ``index`` is now (the map may have been re-aligned since)."""
        idx, _, poses = slam.trajectory()
        return poses[list(idx).index(index), :3, 3]

    n_kf, n_pts = len(slam.map.keyframes), len(slam.map.live_points())
    i = 10_000
    black = [feed(variant(i + k, np.zeros((480, 640, 3), np.uint8))) for k in range(5)]
    blank = [feed(variant(i + 5 + k, np.full((480, 640, 3), 128, np.uint8))) for k in range(5)]
    assert set(black + blank) == {"lost"}
    assert len(slam.map.keyframes) == n_kf and len(slam.map.live_points()) <= n_pts
    # the camera comes back half a metre from where it was lost: relocalised, at the right place
    back = [feed(variant(i + 10 + k, frames[30 + k][0].image), frames[30 + k][1]) for k in range(5)]
    assert back[0] == "relocalised" and back[-1] == "tracking"
    pose = slam.context.outputs("pose")[-1].T_world_cam[:3, 3]
    assert np.linalg.norm(pose - first_pass(START + 34)) < 0.03
    # a frozen camera: tracking, and no keyframe flood
    frozen = [feed(variant(i + 20 + k, frames[64][0].image), frames[64][1]) for k in range(30)]
    assert set(frozen) == {"tracking"}
    assert len(slam.map.keyframes) <= n_kf + 2
    # a sudden jump back by most of a metre: followed (or relocalised), never a wrong pose
    jump = [feed(variant(i + 50 + k, frames[5 + k][0].image), frames[5 + k][1]) for k in range(10)]
    assert set(jump) <= {"tracking", "lost", "relocalised"} and jump[-1] == "tracking"
    pose = slam.context.outputs("pose")[-1].T_world_cam[:3, 3]
    assert np.linalg.norm(pose - first_pass(START + 14)) < 0.03
    # malformed frames are skipped and counted, never raised
    rejected = slam.stats.rejected
    feed(variant(i + 70, np.zeros((480, 640), np.float32)))
    feed(Frame(index=i + 71, image=np.zeros((240, 320, 3), np.uint8), intrinsics=frames[0][0].intrinsics))
    feed(Frame(index=i + 72, image=frames[0][0].image, intrinsics=Intrinsics(0, 0, 0, 0, 640, 480)))
    assert slam.stats.rejected == rejected + 2  # the last one has a usable image: intrinsics are fixed at start
    slam.finish()
    slam.teardown()


def test_cli_runs_over_a_render_folder(tmp_path):
    scene = load_scene("I", seed=0, people=2, duration_s=2.5)
    folder = write_render(scene, tmp_path / "render")
    out = tmp_path / "out"
    assert slam_cli(["run", str(folder), "-o", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == scene.n_frames
    assert (out / "trajectory.tum").stat().st_size > 0
    head = (out / "map_points.ply").read_text().splitlines()[:3]
    assert head[0] == "ply" and head[2].startswith("element vertex")
    assert slam_cli(["run", str(tmp_path / "missing"), "-o", str(out)]) == 2


def test_odometry_is_matched_to_frames_by_stamp_and_gives_the_camera_motion():
    scene = load_scene("T", seed=0, people=0, duration_s=20)
    odometry = odometry_messages(scene.odometry(), scene.fps)
    slam = MonoSlam({})
    slam.setup()
    for i, o in enumerate(odometry[395:405]):
        o.header.stamp_ns = int((395 + i) * 1e9 / scene.fps)
        slam.on_input("odometry", o)
    stamp = int(400 * 1e9 / scene.fps)
    assert slam._odometry_at(stamp + 5_000_000) is odometry[400]  # nearest, within a few ms
    assert slam._odometry_at(stamp + 10**9) is None  # nothing near: no motion rather than a wrong one
    motion = inv(slam._odometry_pose(odometry[400])) @ slam._odometry_pose(odometry[396])
    true = np.linalg.inv(scene.poses[400]) @ scene.poses[396]  # T_cur_prev of the camera (turning here)
    assert np.linalg.norm(motion[:3, 3] - true[:3, 3]) < 0.002
    assert np.degrees(np.arccos(np.clip((np.trace(motion[:3, :3].T @ true[:3, :3]) - 1) / 2, -1, 1))) < 0.2


def test_a_frame_whose_masks_never_came_is_masked_by_its_neighbours():
    slam = MonoSlam({"wait_for_humans": True, "shadow_margin": 0.0, "mask_dilate_px": 0})
    slam.setup()

    def person(x: float) -> Human:
        return Human(box=np.array([x, 100, x + 40, 300], np.float32), score=1.0)

    slam.on_input("humans", Humans(frame_index=10, humans=[person(100)]))
    slam.on_input("humans", Humans(frame_index=12, humans=[person(140)]))  # frame 11's message was dropped
    mask = slam._feature_mask(11, (480, 640))
    assert mask is not None
    assert (mask[200, 110] == 0) and (mask[200, 170] == 0)  # where they were and where they will be
    assert mask[200, 300] == 255
    assert slam._feature_mask(12, (480, 640))[200, 110] == 255  # a frame with its own masks uses only those


def blank_frame(index: int, stamp_ns: int) -> Frame:
    """A black 640x480 frame: what matters to the odometry wait is its stamp, not its picture."""
    f = Frame(
        index=index,
        image=np.zeros((480, 640, 3), np.uint8),
        intrinsics=Intrinsics(fx=457.0, fy=457.0, cx=320.0, cy=240.0, width=640, height=480),
    )
    f.header.stamp_ns = stamp_ns
    return f


def test_once_odometry_flows_a_frame_waits_for_its_own():
    scene = load_scene("T", seed=0, people=0, duration_s=2)
    odometry = odometry_messages(scene.odometry(), scene.fps)
    slam = MonoSlam({"synchronous": True})
    slam.setup()
    for i, stamp in enumerate([0, 33_000_000, 36_000_000]):  # a late camera catching up: 3 ms apart
        odometry[i].header.stamp_ns = stamp
    slam.on_input("odometry", odometry[0])
    slam.on_input("frames", blank_frame(0, 0))
    slam.on_input("odometry", odometry[1])
    slam.on_input("frames", blank_frame(1, 33_000_000))
    slam.on_input("frames", blank_frame(2, 36_000_000))  # its odometry is not in yet: frame 1's is 3 ms away
    assert [p.frame_index for p in slam.context.outputs("pose")] == [0, 1]
    slam.on_input("odometry", odometry[2])
    assert [p.frame_index for p in slam.context.outputs("pose")] == [0, 1, 2]
    assert slam._odometry_at(36_000_000) is odometry[2]


def test_frames_stop_waiting_for_odometry_that_went_quiet_and_wait_again_when_it_returns():
    scene = load_scene("T", seed=0, people=0, duration_s=3)
    odometry = odometry_messages(scene.odometry(), scene.fps)
    slam = MonoSlam({"synchronous": True, "odometry_timeout_s": 0.2})  # 0.2 s: 6 frames at 30 fps
    slam.setup()
    period = 33_333_333

    def frame(i: int) -> Frame:
        return blank_frame(i, i * period)

    def odo(i: int):
        odometry[i].header.stamp_ns = i * period
        return odometry[i]

    def processed() -> list[int]:
        return [p.frame_index for p in slam.context.outputs("pose")]

    for i in range(10):  # odometry flows, each frame's arrives just after it
        slam.on_input("frames", frame(i))
        slam.on_input("odometry", odo(i))
    assert processed() == list(range(10))
    for i in range(10, 40):  # the base died after frame 9
        slam.on_input("frames", frame(i))
        assert len(slam.pending) <= 6  # held only until 0.2 s of silence, never max_pending (15)
    assert processed() == list(range(40))  # once silent, each frame goes on at once
    assert not slam.pending
    slam.on_input("frames", frame(40))
    slam.on_input("odometry", odo(40))  # the base is back
    slam.on_input("frames", frame(41))  # so a frame waits for its own odometry again
    assert processed()[-1] == 40 and len(slam.pending) == 1
    slam.on_input("odometry", odo(41))
    assert processed() == list(range(42))


class _TimedEvent(threading.Event):
    """Remembers when it was first set."""

    def set(self) -> None:
        if not self.is_set():
            self.at = time.monotonic()
        super().set()


def _frame_starts_and_mapping(clip, monkeypatch, wait: float) -> list[tuple[float, float]]:
    """Threaded, with a back end slowed by 0.2 s a keyframe: for each keyframe request, when it
    was mapped and when the tracker began the next frame."""
    scene, frames = clip
    requests, starts = [], []
    process, submit, track = Backend._process, Backend.submit, Tracker._track

    def slow_process(self, request):
        time.sleep(0.2)
        process(self, request)

    def timed_submit(self, request):
        request.mapped = _TimedEvent()
        requests.append((len(starts), request))
        submit(self, request)

    def timed_track(self, *args, **kwargs):
        starts.append(time.monotonic())
        return track(self, *args, **kwargs)

    monkeypatch.setattr(Backend, "_process", slow_process)
    monkeypatch.setattr(Backend, "submit", timed_submit)
    monkeypatch.setattr(Tracker, "_track", timed_track)
    run_frames(iter(frames), scene.fps, RunOptions(synchronous=False, max_frames=90, params={"wait_for_mapping": wait}))
    pairs = [(r.mapped.at, starts[n]) for n, r in requests if n < len(starts) and hasattr(r.mapped, "at")]
    assert len(pairs) >= 3
    return pairs


def test_waiting_for_mapping_holds_the_next_frame_until_its_keyframe_is_mapped(clip, monkeypatch):
    """wait_for_mapping: the frame after a keyframe request is tracked on the map with that
    keyframe mapped in it, as inline; without it the tracker runs ahead."""
    assert all(start >= mapped for mapped, start in _frame_starts_and_mapping(clip, monkeypatch, wait=10.0))
    assert any(start < mapped for mapped, start in _frame_starts_and_mapping(clip, monkeypatch, wait=0.0))


def test_bad_params_are_refused_with_the_reason():
    for params, name in (
        ({"floor_sigma": -0.01}, "floor_sigma"),
        ({"camera_height": 0.0}, "camera_height"),
        ({"people_radius": 0.0}, "people_radius"),
        ({"wait_for_mapping": -1.0}, "wait_for_mapping"),
        ({"fast_threshold": 0}, "fast_threshold"),
    ):
        with pytest.raises(ValueError, match=name):
            MonoSlam(params).setup()


def test_slam_run_set_reaches_every_param_typed_and_bounded(tmp_path, capsys):
    """``trailflow slam run --set KEY=VALUE``: values read as YAML, checked by the operator's
    Param declarations, and a bad one refused naming the key, before any input is opened."""
    params = slam_params(
        {"camera_height": 1.65},
        ["init_min_parallax_deg=1.5", "camera_tilt_deg=2", "reinitialise=true", "out_dir=null", "n_features=2000"],
    )
    slam = MonoSlam(params)
    slam.setup()
    assert slam.config.init.min_parallax_deg == 1.5 and slam.config.camera_tilt_deg == 2.0
    assert slam.config.reinitialise is True and slam.config.orb.n_features == 2000
    slam.teardown()
    for name, spec in MonoSlam.PARAMS.items():  # every param, given its default as text
        assert slam_params({}, [f"{name}={json.dumps(spec.default)}"])[name] == spec.default
    for assignment, message in (
        ("init_min_matches=1.5", "'init_min_matches': must be > 0 and < 1"),
        ("n_features=many", "'n_features': expected int"),
        ("no_such_param=1", "no param 'no_such_param'"),
        ("camera_tilt_deg", "expected KEY=VALUE"),
    ):
        assert slam_cli(["run", str(tmp_path / "missing"), "-o", str(tmp_path), "--set", assignment]) == 2
        assert message in capsys.readouterr().err


def test_a_distorted_cameras_frames_are_undistorted_as_cv2_undistort_does(clip):
    """With ``Camera rectify: false`` MonoSlam undoes the distortion itself, from maps made once."""
    import cv2

    _, frames = clip
    frame = frames[0][0]
    K = frame.intrinsics
    dist = [-0.25, 0.08, 0.0, 0.0]
    distorted = Frame(
        index=0, image=frame.image, intrinsics=Intrinsics(K.fx, K.fy, K.cx, K.cy, K.width, K.height, dist)
    )
    slam = MonoSlam({"synchronous": True})
    slam.setup()
    try:
        seen = slam._check(distorted)
        assert np.array_equal(seen, cv2.undistort(frame.image, K.K, np.array(dist)))
        assert not np.array_equal(seen, frame.image)
        assert slam._check(frame) is not None  # the same maps serve every later frame
    finally:
        slam.finish()
