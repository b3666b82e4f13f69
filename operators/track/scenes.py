"""Detection and tracking over a synthetic scene, scored against its exact ground truth.

Ground truth follows MOT17: every person in view is annotated with their whole box, hidden or
not, so keeping a person through an occlusion counts and losing them is a miss.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from operators.detect import HumanDetector
from operators.detect.oracle import amodal_box
from operators.messages import CameraPose, FrameTruth
from operators.track.metrics import MotMetrics, detection_recall_precision, evaluate
from operators.track.mot import Sequence, rows_to_sequence
from operators.track.operator import HumanTracker


@dataclass
class SceneResult:
    metrics: MotMetrics
    detection_recall: float  # of all the detector's outputs
    detection_precision: float
    strong_recall: float  # of its detections scoring >= 0.5 (the tracker's first association)
    strong_precision: float
    frames: int
    detect_ms: float
    track_ms: float


def _area(b: np.ndarray) -> float:
    return float(max(b[2] - b[0], 0) * max(b[3] - b[1], 0))


def truth_sequence(truths: list[FrameTruth], width: int, height: int, in_view: float = 0.1) -> Sequence:
    """MOT ground truth (frames from 1) of every person in view, with their whole box.

    "In view": at least ``in_view`` of the whole box inside the picture (a sliver at the border
    is nobody yet), hidden or not.
    """
    out: Sequence = {}
    for t in truths:
        boxes = [amodal_box(h, width, height) for h in t.humans]
        keep = [k for k, b in enumerate(boxes) if _area(b) >= in_view * max(_area(t.humans[k].full_box), 1e-9)
                and _area(b) > 0]
        out[t.frame_index + 1] = (np.array([t.humans[k].human_id for k in keep], np.int64),
                                  np.array([boxes[k] for k in keep], np.float64).reshape(-1, 4))
    return out


def track_scene(scene, detector: dict, tracker: dict | None = None, start: int = 0, stop: int | None = None,
                use_pose: bool = True) -> SceneResult:
    """Run ``HumanDetector(detector)`` and ``HumanTracker(tracker)`` over frames start..stop-1.

    ``use_pose`` feeds the true camera pose to the tracker, as SLAM would, for ego-motion
    compensation. ``scene`` is an ``operators.sim.Scene``.
    """
    det = HumanDetector(detector)
    trk = HumanTracker({"fps": float(scene.fps), **(tracker or {})})
    det.setup()
    trk.setup()
    truths: list[FrameTruth] = []
    boxes: dict[int, np.ndarray] = {}
    strong: dict[int, np.ndarray] = {}
    t_det = t_trk = 0.0
    width = height = 0
    for frame, truth in scene.render(start, stop):
        height, width = frame.image.shape[:2]
        truths.append(truth)
        t0 = time.perf_counter()
        det.on_input("truth", truth)
        det.on_input("frames", frame)
        t1 = time.perf_counter()
        trk.on_input("frames", frame)
        if use_pose:
            trk.on_input("pose", CameraPose(frame_index=frame.index, T_world_cam=truth.T_world_cam, state="tracking"))
        for msg in det.context.outputs("humans"):
            boxes[msg.frame_index + 1] = np.array([h.box for h in msg.humans], np.float32).reshape(-1, 4)
            strong[msg.frame_index + 1] = np.array([h.box for h in msg.humans if h.score >= 0.5],
                                                   np.float32).reshape(-1, 4)
            trk.on_input("humans", msg)
        det.context.sent.clear()
        trk.context.sent.clear()
        t_det += t1 - t0
        t_trk += time.perf_counter() - t1
    n = max(len(truths), 1)
    gt = truth_sequence(truths, width, height)
    pred = rows_to_sequence([(f + 1, tid, b) for f, tid, b in trk.tracker.results(trk.params.interpolate)])
    recall, precision = detection_recall_precision(gt, boxes)
    strong_recall, strong_precision = detection_recall_precision(gt, strong)
    return SceneResult(evaluate(gt, pred), recall, precision, strong_recall, strong_precision, len(truths),
                       1000 * t_det / n, 1000 * t_trk / n)
