"""Real video from a static camera: detection -> tracking -> PfH, scored against ground-plane truth.

The protocol (``trailflow real-video CLIP``; docs/real_video.md). A clip folder holds
``video.mp4`` and a MOT15 ``gt.txt`` whose columns 8-9 are each person's position on the ground
plane in metres (a right-handed frame with z up, as trailflow's world is).

1. Calibrate on the first 30 % of the frames only, from their ground truth: the camera's pose
   (height, tilt, roll, place and heading on the ground plane) and focal length, by least-squares
   reprojection of the true floor points onto the bottom centres of the detector's boxes matched
   to the true ones (a pinhole with a centred principal point: what PfH assumes); then ``k = f·H``
   of the height model ``D = k / h`` as the median over those boxes of ``depth x box height``,
   i.e. the person height PfH starts from. A camera rather than a bare floor homography, because PfH needs a pose
   and intrinsics: its foot ray meets the floor and its head ray the person's height.
2. Run the real graph on the whole clip (a real detector and the tracker warm up from frame 0),
   with SLAM replaced by :class:`FixedPose`, which publishes the calibrated pose only from the
   first frame after the calibration frames: PfH places people only there.
3. Report on those frames only: :class:`FloorErrors` matches PfH's floor points to the true
   positions through the tracks' boxes (IoU >= 0.5 with the true boxes), giving the median and
   90th-percentile error; PfH's trail map is scored against a map of the true trails of the
   same frames by MapQuality (journeys that may use only known floor) and by cell overlap.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml
from scipy.optimize import least_squares, linear_sum_assignment

from operators.geometry import inv, transform
from operators.mapping import picture
from operators.mapping.gridmap import EvidenceGrid, load_map_server, resample, same_frame, save_map_server
from operators.mapping.pfh import free_grid
from operators.messages import FREE, CameraPose, FootObservations, Humans, Keyframe, MapPoints, Tracks
from operators.perception.detect import models
from operators.perception.detect.onnx_backend import OnnxDetector
from operators.perception.detect.operator import DEFAULT_SCORE, HumanDetector
from operators.perception.track.boxes import iou_matrix
from runtime.cli import plain
from runtime.operator import Operator, Param, ParamError, Port

CALIBRATION_SHARE = 0.3
TRAIL_WIDTH = 0.4  # metres: PfH's default footprint, for the true trails too


# ---- ground truth ------------------------------------------------------------------------------


@dataclass
class GroundTruth:
    """MOT15 rows with ground-plane positions: frame (from 1), id, xyxy box, world xy (metres)."""

    frames: np.ndarray  # (N,) int
    ids: np.ndarray  # (N,) int
    boxes: np.ndarray  # (N, 4)
    xy: np.ndarray  # (N, 2)

    @classmethod
    def read(cls, path: str | Path) -> GroundTruth:
        path = Path(path)
        try:
            data = np.loadtxt(path, delimiter=",", ndmin=2)
        except (OSError, ValueError) as exc:
            raise ValueError(f"{path}: not a MOTChallenge ground-truth file ({exc})") from None
        if data.shape[1] < 9:
            raise ValueError(f"{path}: {data.shape[1]} columns; need MOT15's 10 with world x, y in columns 8-9")
        data = data[data[:, 6] != 0]  # conf 0: "ignore" rows
        if not len(data) or not np.isfinite(data[:, 7:9]).all() or (data[:, 7:9] == -1).all():
            raise ValueError(f"{path}: no ground-plane positions in columns 8-9")
        boxes = np.c_[data[:, 2:4], data[:, 2:4] + data[:, 4:6]]
        return cls(data[:, 0].astype(int), data[:, 1].astype(int), boxes, data[:, 7:9].copy())

    def where(self, keep: np.ndarray) -> GroundTruth:
        return GroundTruth(self.frames[keep], self.ids[keep], self.boxes[keep], self.xy[keep])

    def feet_px(self) -> np.ndarray:
        """(N, 2) bottom centres of the boxes: where the feet touch the floor in the image."""
        return np.c_[(self.boxes[:, 0] + self.boxes[:, 2]) / 2, self.boxes[:, 3]]


# ---- calibration -------------------------------------------------------------------------------


@dataclass
class ScaleCalibration:
    """A static camera calibrated on the first frames' truth (see the module docstring)."""

    hfov_deg: float
    focal_px: float
    T_world_cam: list  # 4x4 camera-to-world, rows
    camera_height: float  # metres above the floor
    tilt_deg: float  # optical axis below the horizon
    person_height: float  # H of D = k/h with k = f H, metres
    k: float  # f * H, pixel metres
    rms_px: float  # reprojection error of the calibration points
    frames: int  # calibration frames: MOT frames 1..frames
    boxes: int  # boxes used (the detector's, matched to true ones)


def _K(f: float, width: int, height: int) -> np.ndarray:
    return np.array([[f, 0, width / 2.0], [0, f, height / 2.0], [0, 0, 1.0]])


def calibrate(gt: GroundTruth, width: int, height: int, frames: int) -> ScaleCalibration:
    """Focal length and pose from the truth of MOT frames 1..``frames`` (ValueError if unusable)."""
    cal = gt.where(gt.frames <= frames)
    if len(cal.frames) < 8:
        raise ValueError(f"only {len(cal.frames)} ground-truth boxes in the {frames} calibration frames; need 8")
    world = np.c_[cal.xy, np.zeros(len(cal.xy))]
    feet = cal.feet_px()
    best = None
    for hfov in np.arange(5.0, 121.0, 2.5):  # start from the field of view that fits best
        f = 0.5 * width / np.tan(np.radians(hfov) / 2)
        ok, r, t = cv2.solvePnP(world, feet, _K(f, width, height), None, flags=cv2.SOLVEPNP_IPPE)
        if not ok:
            continue
        proj, _ = cv2.projectPoints(world, r, t, _K(f, width, height), None)
        err = float(np.sqrt(np.mean(np.sum((proj[:, 0] - feet) ** 2, 1))))
        if best is None or err < best[0]:
            best = (err, f, r.ravel(), t.ravel())
    if best is None:
        raise ValueError("no camera pose fits the calibration frames' ground truth")

    def residuals(x: np.ndarray) -> np.ndarray:
        proj, _ = cv2.projectPoints(world, x[1:4], x[4:7], _K(x[0], width, height), None)
        return (proj[:, 0] - feet).ravel()

    fit = least_squares(residuals, np.r_[best[1], best[2], best[3]], loss="soft_l1", f_scale=2.0)
    f = float(fit.x[0])
    R_cw, _ = cv2.Rodrigues(fit.x[1:4])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R_cw.T, -R_cw.T @ fit.x[4:7]
    if T[2, 3] <= 0:
        raise ValueError("the fitted camera is below the ground plane: is the truth's frame left-handed?")
    depth = transform(inv(T), world)[:, 2]
    H = float(np.median(depth * (cal.boxes[:, 3] - cal.boxes[:, 1]) / f))
    return ScaleCalibration(
        hfov_deg=float(np.degrees(2 * np.arctan(0.5 * width / f))),
        focal_px=f,
        T_world_cam=T.tolist(),
        camera_height=float(T[2, 3]),
        tilt_deg=float(np.degrees(-np.arcsin(np.clip(T[2, 2], -1, 1)))),
        person_height=H,
        k=f * H,
        rms_px=float(np.sqrt(np.mean(fit.fun**2))),
        frames=int(frames),
        boxes=len(cal.frames),
    )


def detected_truth(video: Path, model: str, gt: GroundTruth, frames: int, min_iou: float = 0.5) -> GroundTruth:
    """The truth of MOT frames 1..``frames``, each true box replaced by the detector's box matched to it.

    The graph's detector (its default score and NMS, boxes only) puts a person's feet a few pixels
    from where the annotators did, and at 20-30 m a pixel is 0.16 m of depth: a camera calibrated
    on the boxes it will be used with absorbs that offset (on TUD-Stadtmitte the detector's box
    bottoms sit a median 2 px below the true ones).
    """
    detector = OnnxDetector(models.resolve(model))
    cap = cv2.VideoCapture(str(video))
    keep, boxes = [], []
    try:
        for frame in range(1, frames + 1):
            ok, image = cap.read()
            if not ok:
                break
            found, _, _ = detector.detect(image, DEFAULT_SCORE["onnx"], HumanDetector.PARAMS["nms_iou"].default)
            rows = np.flatnonzero(gt.frames == frame)
            for i, j in iou_pairs(found, gt.boxes[rows], min_iou):
                keep.append(rows[j])
                boxes.append(found[i])
    finally:
        cap.release()
    matched = gt.where(np.array(keep, int))
    return GroundTruth(matched.frames, matched.ids, np.array(boxes).reshape(-1, 4), matched.xy)


def floor_points(cal: ScaleCalibration, px: np.ndarray, width: int, height: int) -> np.ndarray:
    """(N, 2) floor points under image points (N, 2) through the calibrated camera (NaN above the horizon)."""
    T = np.asarray(cal.T_world_cam)
    rays = np.c_[px, np.ones(len(px))] @ np.linalg.inv(_K(cal.focal_px, width, height)).T @ T[:3, :3].T
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(rays[:, 2] < 0, -T[2, 3] / rays[:, 2], np.nan)
    return T[:2, 3] + s[:, None] * rays[:, :2]


def trail_map(gt: GroundTruth, resolution: float = 0.1, width: float = TRAIL_WIDTH, max_gap: int = 5):
    """The true trails as a map: floor along each person's consecutive positions, unknown elsewhere."""
    grid = EvidenceGrid(resolution)
    a, b = [], []
    for pid in np.unique(gt.ids):
        rows = np.flatnonzero(gt.ids == pid)
        rows = rows[np.argsort(gt.frames[rows])]
        linked = np.diff(gt.frames[rows]) <= max_gap
        a.append(gt.xy[rows[:-1][linked]])
        b.append(gt.xy[rows[1:][linked]])
        a.append(gt.xy[rows])  # every position is floor, linked or not
        b.append(gt.xy[rows])
    grid.add_segments("truth", np.vstack(a), np.vstack(b), width, "traversable")
    return free_grid(grid, grid.evidence(["truth"])[0] >= 1, "truth")


# ---- operators in the graph ----------------------------------------------------------------------


class FixedPose(Operator):
    """SLAM's place for a static camera: the same calibrated pose for every frame.

    From ``from_frame`` on, each frame gets a ``tracking`` CameraPose; before it the pose is
    ``initialising`` (not usable), so mappers place nothing there. One keyframe (id 0) at that pose
    and an empty map go out first, as a SLAM's first keyframe would. It follows the detector's
    output rather than the camera's, so its poses never run ahead of the tracks they pair with.
    """

    INPUTS = {"humans": Port(Humans, doc="the detector's output (only the frame indices are used)")}
    OUTPUTS = {"pose": CameraPose, "keyframes": Keyframe, "map_points": MapPoints}
    PARAMS = {
        "T_world_cam": Param(list, doc="4x4 camera-to-world pose (rows), world floor-aligned, z up"),
        "from_frame": Param(int, 0, "first frame index with a usable pose"),
    }

    def setup(self) -> None:
        T = np.asarray(self.params.T_world_cam, np.float64)
        if (
            T.shape != (4, 4)
            or not np.isfinite(T).all()
            or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)
        ):
            raise ParamError("T_world_cam must be a finite 4x4 rigid transform")
        self.T = T
        self.started = False

    def on_input(self, port: str, msg: Humans) -> None:
        index = int(msg.frame_index)
        usable = index >= self.params.from_frame
        if usable and not self.started:
            self.started = True
            empty = np.zeros(0, np.int64)
            self.send(
                "keyframes",
                Keyframe(
                    keyframe_id=0,
                    frame_index=index,
                    T_world_cam=self.T,
                    keypoints=np.zeros((0, 2), np.float32),
                    point_ids=empty,
                    map_version=1,
                ),
            )
            self.send(
                "map_points",
                MapPoints(map_version=1, ids=empty, positions=np.zeros((0, 3)), observations=np.zeros(0, np.int32)),
            )
        self.send(
            "pose",
            CameraPose(
                frame_index=index,
                T_world_cam=self.T,
                state="tracking" if usable else "initialising",
                reference_keyframe=0 if usable else -1,
                map_version=1 if usable else 0,
            ),
        )


def iou_pairs(a: np.ndarray, b: np.ndarray, min_iou: float) -> list[tuple[int, int]]:
    """The best one-to-one IoU matching of boxes ``a`` with boxes ``b`` (xyxy), pairs below ``min_iou`` dropped."""
    if not len(a) or not len(b):
        return []
    iou = iou_matrix(a, b)
    r, c = linear_sum_assignment(-iou)
    return [(int(i), int(j)) for i, j in zip(r, c) if iou[i, j] >= min_iou]


def match_tracks(tracks: Tracks, gt: GroundTruth, min_iou: float) -> dict[int, int]:
    """Track id -> true id for one frame (confirmed tracks only)."""
    rows = np.flatnonzero(gt.frames == int(tracks.frame_index) + 1)  # MOT frames count from 1
    live = [t for t in tracks.tracks if t.state == "confirmed"]
    a = np.array([np.asarray(t.box, np.float64) for t in live]).reshape(-1, 4)
    return {int(live[i].track_id): int(gt.ids[rows[j]]) for i, j in iou_pairs(a, gt.boxes[rows], min_iou)}


class FloorErrors(Operator):
    """Scores PfH's floor points against the true ground-plane positions; writes ``floor_errors.json``."""

    INPUTS = {
        "tracks": Port(Tracks, doc="the tracks PfH saw (their boxes find the true person)"),
        "evidence": Port(FootObservations, doc="PfH's floor points"),
        "keyframes": Port(Keyframe, doc="the keyframes PfH's points are relative to"),
    }
    PARAMS = {
        "gt": Param(str, doc="MOT15 ground truth with world x, y in columns 8-9"),
        "from_frame": Param(int, 0, "first frame index scored"),
        "min_iou": Param(float, 0.5, "IoU of a track's box with a true box to count as that person"),
        "out_dir": Param((str, type(None)), None, "folder for floor_errors.json"),
    }

    def setup(self) -> None:
        self.gt = GroundTruth.read(self.params.gt)
        self.keyframes: dict[int, np.ndarray] = {}
        self.matches: dict[int, dict[int, int]] = {}  # frame -> track id -> true id
        self.pending: list[FootObservations] = []
        self.rows: list[tuple[int, int, int, float, float]] = []  # frame, track, true id, x, y

    def on_input(self, port: str, msg) -> None:
        if port == "keyframes":
            self.keyframes[int(msg.keyframe_id)] = np.asarray(msg.T_world_cam, np.float64)
        elif port == "tracks":
            if msg.frame_index >= self.params.from_frame:
                self.matches[int(msg.frame_index)] = match_tracks(msg, self.gt, self.params.min_iou)
        elif msg.frame_index >= self.params.from_frame:
            self.pending.append(msg)

    def finish(self) -> None:
        for obs in self.pending:  # tracks and evidence come on two inputs: pair them at the end
            match = self.matches.get(int(obs.frame_index), {})
            for tid, kf, rel in zip(obs.track_ids, obs.keyframe_ids, np.asarray(obs.positions).reshape(-1, 3)):
                T = self.keyframes.get(int(kf), np.eye(4) if kf < 0 else None)
                if T is None:
                    continue
                xy = transform(T, rel[None])[0, :2]
                self.rows.append((int(obs.frame_index), int(tid), match.get(int(tid), -1), float(xy[0]), float(xy[1])))
        summary = self.summary()
        print(
            "FloorErrors: "
            + ", ".join(
                f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}" for k, v in summary.items() if k != "errors"
            ),
            flush=True,
        )
        if self.params.out_dir:
            out = Path(self.params.out_dir)
            out.mkdir(parents=True, exist_ok=True)
            (out / "floor_errors.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")

    def summary(self) -> dict:
        truth = {(int(f), int(i)): xy for f, i, xy in zip(self.gt.frames, self.gt.ids, self.gt.xy)}
        errors = [
            float(np.hypot(x - truth[(f + 1, g)][0], y - truth[(f + 1, g)][1])) for f, _, g, x, y in self.rows if g >= 0
        ]
        scored = self.gt.frames > self.params.from_frame  # MOT frames from 1
        seen = {(f, g) for f, _, g, _, _ in self.rows if g >= 0}
        e = np.array(errors)
        return {
            "points": len(self.rows),
            "matched": len(errors),
            "unmatched": len(self.rows) - len(errors),
            "true_person_frames": int(scored.sum()),
            "covered": len(seen),
            "coverage": len(seen) / max(int(scored.sum()), 1),
            "median_m": float(np.median(e)) if len(e) else math.nan,
            "p90_m": float(np.percentile(e, 90)) if len(e) else math.nan,
            "mean_m": float(e.mean()) if len(e) else math.nan,
            "errors": errors,
        }


# ---- the protocol --------------------------------------------------------------------------------


def cell_overlap(predicted_yaml: Path, truth_yaml: Path) -> dict:
    """Precision, recall and IoU of the predicted map's floor cells against the true trails' floor."""
    truth = load_map_server(truth_yaml)
    pred = load_map_server(predicted_yaml)
    pred = pred if same_frame(pred, truth) else resample(pred, truth)
    p, t = np.asarray(pred.cells) == FREE, np.asarray(truth.cells) == FREE
    both = int((p & t).sum())
    return {
        "precision": both / max(int(p.sum()), 1),
        "recall": both / max(int(t.sum()), 1),
        "iou": both / max(int((p | t).sum()), 1),
        "predicted_cells": int(p.sum()),
        "true_cells": int(t.sum()),
    }


def protocol_dataflow(
    clip: Path,
    model: str,
    cal: ScaleCalibration,
    from_frame: int,
    fps: float,
    out: Path,
    truth_yaml: Path,
    radius: float,
    pace: float = 10.0,
) -> dict:
    """The graph of the protocol: camera, fixed pose, detector, tracker, PfH, and the two scorers."""

    def link(source: str) -> dict:
        return {"source": source, "queue_size": 16, "queue_policy": "block"}  # lossless

    slam = {k: link(f"slam/{k}") for k in ("pose", "keyframes", "map_points")}
    return {
        "name": "real-video",
        "namespace": "realvideo",
        "description": f"detection -> tracking -> PfH on {clip} (static camera; SLAM replaced by its calibrated pose)",
        "operators": [
            # played at `pace` fps, slower than the clip's own rate, so that even a loaded machine's
            # detector keeps up and the tracker finds each detection's frame (it keeps 16)
            {
                "id": "camera",
                "uses": "operators.perception.camera:Camera",
                "params": {"source": str(clip / "video.mp4"), "fps": pace, "hfov_deg": cal.hfov_deg},
            },
            {
                "id": "slam",
                "uses": "operators.studies.real_video:FixedPose",
                "params": {"T_world_cam": cal.T_world_cam, "from_frame": from_frame},
                "inputs": {"humans": link("detect/humans")},
            },
            {
                "id": "detect",
                "uses": "operators.perception.detect:HumanDetector",
                # a known model not downloaded falls back to HOG, with a warning saying how to get it
                "params": {"backend": "onnx", "model": model, "masks": False},
                "inputs": {"frames": link("camera/frames")},
            },
            {
                "id": "track",
                "uses": "operators.perception.track:HumanTracker",
                "params": {"fps": fps, "results_path": str(out / "tracks.txt")},
                "inputs": {"humans": link("detect/humans"), "frames": link("camera/frames")},
            },
            {
                "id": "pfh",
                "uses": "operators.mapping.pfh:PfhMapper",
                "params": {
                    "person_height": cal.person_height,
                    "hfov_deg": cal.hfov_deg,
                    "fps": fps,
                    "max_range": 100.0,
                    "reach_m": 100.0,  # people 20-30 m from the one keyframe, as far as max_range lets them be
                    "out_dir": str(out / "maps"),
                },
                "inputs": {"tracks": link("track/tracks"), **slam},
            },
            {
                "id": "floor",
                "uses": "operators.studies.real_video:FloorErrors",
                "params": {"gt": str(clip / "gt.txt"), "from_frame": from_frame, "out_dir": str(out)},
                "inputs": {
                    "tracks": link("track/tracks"),
                    "evidence": link("pfh/evidence"),
                    "keyframes": link("slam/keyframes"),
                },
            },
            {
                "id": "evaluate",
                "uses": "operators.evaluate:MapQuality",
                "params": {
                    "truth": str(truth_yaml),
                    "radius": radius,
                    "unknown": "untraversable",
                    "out_dir": str(out / "scores"),
                },
                "inputs": {"maps": link("pfh/grid")},
            },
        ],
    }


def run_protocol(
    clip: str | Path,
    model: str | Path,
    out: str | Path,
    share: float = CALIBRATION_SHARE,
    radius: float = 0.1,
    pace: float = 10.0,
    namespace: str | None = None,
    progress: bool = True,
) -> dict:
    """Calibrate, run the graph, score; returns (and writes to ``out/summary.json``) the report."""
    from runtime import launcher

    clip, out = Path(clip).resolve(), Path(out).resolve()
    model = str(model) if str(model) in models.KNOWN else str(Path(model).resolve())
    for need in (clip / "video.mp4", clip / "gt.txt", *([] if model in models.KNOWN else [Path(model)])):
        if not need.is_file():
            raise FileNotFoundError(f"{need} not found")
    if not 0 < share < 1:
        raise ValueError(f"the calibration share must be within (0, 1), got {share}")
    cap = cv2.VideoCapture(str(clip / "video.mp4"))
    width, height = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    n_frames, fps = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)), float(cap.get(cv2.CAP_PROP_FPS) or 25.0)
    cap.release()
    if width <= 0 or n_frames <= 0:
        raise ValueError(f"{clip / 'video.mp4'}: OpenCV cannot read it")
    gt = GroundTruth.read(clip / "gt.txt")
    n_cal = int(round(share * n_frames))
    cal = calibrate(detected_truth(clip / "video.mp4", model, gt, n_cal), width, height, n_cal)
    out.mkdir(parents=True, exist_ok=True)
    (out / "calibration.json").write_text(json.dumps(asdict(cal), indent=2) + "\n", encoding="utf-8")
    report = gt.where(gt.frames > n_cal)
    truth = trail_map(report)
    # what calibration alone costs: the true boxes' feet through a camera calibrated on the true boxes
    on_true = calibrate(gt, width, height, n_cal)
    calib_err = np.hypot(*(floor_points(on_true, report.feet_px(), width, height) - report.xy).T)
    truth_yaml = out / "truth_trails.yaml"
    save_map_server(truth, truth_yaml)
    picture.save(picture.draw(truth, f"{clip.name}: people's trails (truth)").image, truth_yaml.with_suffix(".png"))
    flow = protocol_dataflow(clip, model, cal, n_cal, fps, out, truth_yaml, radius, pace)
    flow_path = out / "real_video.yaml"
    flow_path.write_text(yaml.safe_dump(flow, sort_keys=False), encoding="utf-8")
    code = launcher.run(str(flow_path), launcher.LaunchOptions(namespace=namespace, progress=progress))
    if code != 0:
        raise RuntimeError(f"the graph {flow_path} failed (exit code {code})")
    floor = json.loads((out / "floor_errors.json").read_text(encoding="utf-8"))
    scores = json.loads((out / "scores" / "scores.json").read_text(encoding="utf-8"))
    trail = next((m for m in scores["maps"] if m["source"] == "pfh"), None)
    summary = {
        "clip": str(clip),
        "frames": n_frames,
        "calibration_frames": f"1-{n_cal}",
        "report_frames": f"{n_cal + 1}-{n_frames}",
        "calibration": asdict(cal),
        "floor_error": {k: v for k, v in floor.items() if k != "errors"},
        "true_boxes_floor_error": {
            "median_m": float(np.nanmedian(calib_err)),
            "p90_m": float(np.nanpercentile(calib_err, 90)),
        },
        "trail_map": {
            "index": trail["index"] if trail else math.nan,
            "failures": trail["failures"] if trail else None,
            "users": scores["users"],
            "knows_nothing": scores["baseline"],
            "radius": radius,
            **cell_overlap(out / "maps" / "pfh.yaml", truth_yaml),
        },
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    return summary


def summary_text(s: dict) -> str:
    c, f, t = s["calibration"], s["floor_error"], s["trail_map"]
    return "\n".join(
        [
            f"calibrated on frames {s['calibration_frames']} ({c['boxes']} detector boxes matched to true ones): "
            f"camera {c['camera_height']:.2f} m high, tilted {c['tilt_deg']:.1f} deg down, "
            f"hfov {c['hfov_deg']:.1f} deg, "
            f"reprojection {c['rms_px']:.2f} px; "
            f"k = f H = {c['k']:.0f} px m (H = {c['person_height']:.2f} m)",
            f"floor positions on frames {s['report_frames']}: median {f['median_m']:.2f} m, 90th percentile "
            f"{f['p90_m']:.2f} m over {f['matched']} points ({f['unmatched']} on no true person); "
            f"{100 * f['coverage']:.0f} % of {f['true_person_frames']} true person-frames placed (the true boxes' "
            f"feet through a camera calibrated on them: median {s['true_boxes_floor_error']['median_m']:.2f} m, 90th "
            f"percentile {s['true_boxes_floor_error']['p90_m']:.2f} m)",
            f"trail map vs true trails: index {t['index']:.3f} m ({t['failures']} of {t['users']} users failed; "
            f"a map that knows nothing: {t['knows_nothing']:.3f}), cells precision {t['precision']:.2f}, "
            f"recall {t['recall']:.2f}, IoU {t['iou']:.2f}",
        ]
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="trailflow real-video", description=plain(__doc__.splitlines()[0]))
    p.add_argument("clip", help="folder with video.mp4 and a MOT15 gt.txt with ground-plane positions")
    p.add_argument(
        "--model",
        default=models.DEFAULT_DETECTOR,
        help=f"ONNX person detector: a name from `trailflow models list` or a file (default {models.DEFAULT_DETECTOR})",
    )
    p.add_argument("--out", default="out/real-video", help="results folder (default out/real-video)")
    p.add_argument("--share", type=float, default=CALIBRATION_SHARE, help="share of frames to calibrate on")
    p.add_argument("--radius", type=float, default=0.1, help="robot radius for the trail-map journeys, metres")
    p.add_argument(
        "--pace",
        type=float,
        default=10.0,
        help="playback rate, frames/s (results do not depend on it while the detector keeps up)",
    )
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        summary = run_protocol(args.clip, args.model, args.out, args.share, args.radius, args.pace)
    except (FileNotFoundError, ValueError, RuntimeError) as exc:
        print(f"trailflow real-video: {exc}", file=sys.stderr)
        return 2
    print(summary_text(summary))
    print(f"wrote {Path(args.out) / 'summary.json'} (graph: {Path(args.out) / 'real_video.yaml'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
