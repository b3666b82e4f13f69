"""deploy/robot.yaml, the robot's dataflow, run as its header says to try it: on a recorded video
without the wheel base. Real camera operator (OpenCV on an MJPG file), MonoSlam, the default
detector (YOLOX-Nano where ../shared/data has it, else HOG), tracker, mappers and fusion, each in
its own process."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from operators.geometry import read_tum
from operators.mapping.gridmap import load_map_server
from operators.messages import FREE
from operators.sim import load_scene, render_cached
from tests.runtime.running import RunningGraph, unique_namespace

REPO = Path(__file__).resolve().parents[3]
START, FRAMES = 1200, 150  # the stretch the SLAM tests use: the floor is in view


def clip_of_i(out: Path) -> tuple[Path, Path]:
    """Frames START.. of the rendered I scene as a video file, and its calibration YAML."""
    render = render_cached(load_scene("I", seed=0, people=4)).path
    src = cv2.VideoCapture(str(render / "video.avi"))
    src.set(cv2.CAP_PROP_POS_FRAMES, START)
    video = out / "clip.avi"
    sink = None
    for _ in range(FRAMES):
        ok, image = src.read()
        assert ok, "the cached render is shorter than expected"
        if sink is None:
            h, w = image.shape[:2]
            sink = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (w, h))
        sink.write(image)
    sink.release()
    src.release()
    calibration = out / "intrinsics.yaml"
    shutil.copy(render / "intrinsics.yaml", calibration)
    return video, calibration


@pytest.mark.slow
def test_robot_dataflow_maps_a_recorded_video(tmp_path):
    video, calibration = clip_of_i(tmp_path)
    args = [
        "run",
        str(REPO / "deploy" / "robot.yaml"),
        "--disable",
        "base",
        "--set",
        f"camera.params.source={video}",
        "--set",
        f"camera.params.calibration={calibration}",
        "--set",
        f"slam.params.out_dir={tmp_path / 'slam'}",
        "--set",
        f"fusion.params.out_dir={tmp_path / 'maps'}",
    ]
    with RunningGraph(args, unique_namespace()) as g:
        assert g.wait(300) == 0, g.output()
    stamps, poses = read_tum(tmp_path / "slam" / "trajectory.tum")
    assert len(stamps) > 0.6 * FRAMES, g.output()  # MonoSlam initialised and tracked the clip
    true = load_scene("I", seed=0, people=4).poses[START : START + FRAMES, :3, 3]
    path, true_path = (np.linalg.norm(np.diff(x, axis=0), axis=1).sum() for x in (poses[:, :3, 3], true))
    fused = load_map_server(tmp_path / "maps" / "fused.yaml")
    assert (fused.cells == FREE).sum() * fused.resolution**2 > 1.0, g.output()  # square metres of floor
    # metric, from the camera's height (a monocular map's own scale is arbitrary)
    assert 0.5 < path / true_path < 1.5, g.output()
