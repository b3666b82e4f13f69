"""Trackers compared on the same detections: trailflow against the `trackers` package's ByteTrack and OC-SORT.

    .venv/bin/python benchmarks/tracking.py [--sim-seconds 30] [--mask-min-score S] [--own-input-size] [--out FILE]

Every tracker gets the same YOLOX-Nano detections (score >= 0.1, made once per clip and cached
under out/bench/tracking/), so the comparison is the tracker only. trailflow runs as
`trailflow track --model yolox-nano` does: its defaults, the images for appearance (with the
selfie masks of the people scoring >= its --mask-min-score), no camera pose; a second trailflow row on
the sim adds the true camera poses, as SLAM gives them in the graph (whose detector segments everyone:
``--mask-min-score 0``), and one without gap filling (``interpolate:
false``) shows what the offline fill adds on each clip. The peers run with their package's defaults
at the clip's frame rate. Scored with py-motmetrics (IoU >= 0.5): MOTA and IDF1 on TUD-Stadtmitte
(MOT15 truth) and the sim's I, L and T (4 people, the robot driving; people less than
MIN_IN_PICTURE inside the picture are ignored, as sim_tracking scores them). The `vs best peer`
column is trailflow's margin over the better peer of each metric.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import pickle  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable, Iterator  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from scipy.optimize import linear_sum_assignment  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from operators.messages import CameraPose, Frame, Humans, Intrinsics  # noqa: E402
from operators.perception.detect import HumanDetector, models  # noqa: E402
from operators.perception.track import HumanTracker  # noqa: E402
from operators.perception.track.boxes import iou_matrix  # noqa: E402
from operators.perception.track.cli import MASK_MIN_SCORE  # noqa: E402
from operators.perception.track.mot import Sequence, read_mot  # noqa: E402

TUD = ROOT / ".." / "shared" / "data" / "real" / "tud-stadtmitte"
CACHE = ROOT / "out" / "bench" / "tracking"
# as `trailflow track --model yolox-nano` runs it (its --mask-min-score; the graph's detector segments everyone)
DETECTOR = {"model": models.DEFAULT_DETECTOR, "fallback": "", "score_threshold": 0.1, "mask_min_score": MASK_MIN_SCORE}


@dataclass
class Clip:
    name: str
    fps: float
    frames: Callable[[], Iterator[Frame]]  # a fresh pass over the images
    gt: Sequence
    ignore: dict[int, np.ndarray]  # per MOT frame: boxes that are neither misses nor false positives
    poses: dict[int, np.ndarray] | None  # true camera poses by frame index (sim)


def tud_clip() -> Clip:
    video = TUD / "video.mp4"

    def frames() -> Iterator[Frame]:
        cap = cv2.VideoCapture(str(video))
        index = 0
        while (image := cap.read()[1]) is not None:
            yield Frame(index=index, image=image, intrinsics=Intrinsics.from_fov(image.shape[1], image.shape[0], 60.0))
            index += 1
        cap.release()

    fps = cv2.VideoCapture(str(video)).get(cv2.CAP_PROP_FPS) or 25.0
    return Clip("TUD-Stadtmitte", fps, frames, read_mot(TUD / "gt.txt"), {}, None)


def sim_clip(name: str, seconds: float) -> Clip:
    from operators.sim import load_scene
    from operators.sim.clip import render_cached
    from operators.studies.sim_tracking import truth_sequence

    scene = load_scene(name, people=4, duration_s=seconds)
    clip = render_cached(scene)
    truths = [truth for _, truth in clip.frames()]
    in_view = clip.in_view()
    first = next(clip.frames())[0].image
    inside = [{k: float(v) for k, v in in_view[t.frame_index].items()} for t in truths]
    gt, ignore = truth_sequence(truths, inside, first.shape[1], first.shape[0])
    poses = {t.frame_index: np.asarray(t.T_world_cam) for t in truths}
    return Clip(f"sim {name}", float(scene.fps), lambda: (f for f, _ in clip.frames()), gt, ignore, poses)


def detections(clip: Clip) -> list[Humans]:
    """YOLOX-Nano's people in every frame (with the default masks), cached per clip and model."""
    model = models.resolve(DETECTOR["model"])
    masks = DETECTOR["mask_min_score"]
    fit = DETECTOR.get("fit_input", HumanDetector.PARAMS["fit_input"].default)
    name = f"{clip.name.replace(' ', '_')}-{models.sha256(Path(model))[:12]}-{len(clip.gt)}-m{masks:g}-fit{fit:d}"
    path = CACHE / f"{name}.pkl"
    if path.is_file():
        return pickle.loads(path.read_bytes())
    det = HumanDetector(DETECTOR)
    det.setup()
    out = []
    for frame in clip.frames():
        det.on_input("frames", frame)
        out.extend(det.context.outputs("humans"))
        det.context.sent.clear()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps(out))
    return out


def run_trailflow(clip: Clip, humans: list[Humans], pose: bool, **params) -> tuple[Sequence, float]:
    """trailflow's results file over the cached detections, and its ms/frame."""
    with tempfile.TemporaryDirectory() as tmp:
        trk = HumanTracker({"fps": clip.fps, "results_path": str(Path(tmp) / "results.txt"), **params})
        trk.setup()
        by_index = {m.frame_index: m for m in humans}
        t = 0.0
        for frame in clip.frames():
            t0 = time.perf_counter()
            trk.on_input("frames", frame)
            if pose and clip.poses is not None:
                trk.on_input("pose", CameraPose(frame.index, clip.poses[frame.index], state="tracking"))
            if frame.index in by_index:
                trk.on_input("humans", by_index[frame.index])
            t += time.perf_counter() - t0
            trk.context.sent.clear()
        trk.finish()
        return read_mot(trk.params.results_path), 1000 * t / max(len(humans), 1)


def run_peer(make: Callable[[float], object], clip: Clip, humans: list[Humans]) -> tuple[Sequence, float]:
    """A `trackers` tracker over the same boxes and scores (MOT frames from 1)."""
    import supervision as sv

    tracker = make(clip.fps)
    out: Sequence = {}
    t = 0.0
    for msg in humans:
        boxes = np.array([h.box for h in msg.humans], np.float32).reshape(-1, 4)
        scores = np.array([h.score for h in msg.humans], np.float32)
        t0 = time.perf_counter()
        tracked = tracker.update(sv.Detections(xyxy=boxes, confidence=scores, class_id=np.zeros(len(boxes), int)))
        t += time.perf_counter() - t0
        keep = tracked.tracker_id >= 0
        if keep.any():
            out[msg.frame_index + 1] = (tracked.tracker_id[keep].astype(np.int64), tracked.xyxy[keep].astype(float))
    return out, 1000 * t / max(len(humans), 1)


def without_ignored(pred: Sequence, gt: Sequence, ignore: dict[int, np.ndarray]) -> Sequence:
    """Predictions minus those that match an ignored box (IoU >= 0.5) in a joint assignment with
    the evaluated ones, as TrackEval removes what matches MOTChallenge's distractors."""
    out: Sequence = {}
    for f, (ids, boxes) in pred.items():
        ign = ignore.get(f, np.zeros((0, 4)))
        if not len(ign) or not len(boxes):
            out[f] = (ids, boxes)
            continue
        truth = np.concatenate([gt.get(f, (None, np.zeros((0, 4))))[1], ign])
        iou = iou_matrix(boxes, truth)
        rows, cols = linear_sum_assignment(-np.where(iou >= 0.5, iou, 0.0))
        n_eval = len(truth) - len(ign)
        drop = {r for r, c in zip(rows, cols) if iou[r, c] >= 0.5 and c >= n_eval}
        keep = np.array([i not in drop for i in range(len(ids))], bool)
        out[f] = (ids[keep], boxes[keep])
    return out


def motmetrics_scores(gt: Sequence, pred: Sequence) -> dict:
    """py-motmetrics' MOTA, IDF1, ID switches, FP and FN at IoU >= 0.5 (its IoU distance is
    computed here: motmetrics 1.4's own uses np.asfarray, gone from NumPy 2)."""
    import motmetrics as mm

    acc = mm.MOTAccumulator(auto_id=False)
    empty = (np.zeros(0, np.int64), np.zeros((0, 4)))
    for f in sorted(set(gt) | set(pred)):
        (gi, gb), (pi, pb) = gt.get(f, empty), pred.get(f, empty)
        iou = iou_matrix(np.asarray(gb, np.float64).reshape(-1, 4), np.asarray(pb, np.float64).reshape(-1, 4))
        acc.update(list(gi), list(pi), np.where(iou >= 0.5, 1.0 - iou, np.nan), frameid=f)
    names = ["mota", "idf1", "num_switches", "num_false_positives", "num_misses"]
    row = mm.metrics.create().compute(acc, metrics=names, name="x").iloc[0]
    return {"mota": float(row["mota"]), "idf1": float(row["idf1"]), "id_switches": int(row["num_switches"]),
            "fp": int(row["num_false_positives"]), "fn": int(row["num_misses"])}  # fmt: skip


def peers() -> dict[str, Callable[[float], object]]:
    from trackers import ByteTrackTracker, OCSORTTracker

    return {
        "ByteTrack (trackers)": lambda fps: ByteTrackTracker(frame_rate=fps),
        "OC-SORT (trackers)": lambda fps: OCSORTTracker(frame_rate=fps),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sim-seconds", type=float, default=30.0, help="length of the sim runs")
    ap.add_argument("--scenes", default="ILT", help="sim scenes")
    ap.add_argument(
        "--mask-min-score",
        type=float,
        help=f"the detector's mask_min_score (default {MASK_MIN_SCORE}, trailflow track's)",
    )
    ap.add_argument(
        "--own-input-size", action="store_true", help="YOLOX on its own 416x416 input (fit_input: false), as before"
    )
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "tracking.json")
    args = ap.parse_args()
    if args.mask_min_score is not None:
        DETECTOR["mask_min_score"] = args.mask_min_score
    if args.own_input_size:
        DETECTOR["fit_input"] = False
    if not models.available(DETECTOR["model"]):
        print(f"(skipped: {DETECTOR['model']} not found; `trailflow models pull {DETECTOR['model']}`)")
        return 0
    clips = [tud_clip()] if (TUD / "video.mp4").is_file() else []
    if not clips:
        print(f"(skipping TUD-Stadtmitte: {TUD.resolve()} not found)")
    clips += [sim_clip(name, args.sim_seconds) for name in args.scenes]
    rows = []
    for clip in clips:
        humans = detections(clip)
        runs = {
            "trailflow": lambda c=clip, h=humans: run_trailflow(c, h, pose=False),
            "trailflow, no gap fill": lambda c=clip, h=humans: run_trailflow(c, h, pose=False, interpolate=False),
        }
        if clip.poses is not None:
            runs["trailflow + pose"] = lambda c=clip, h=humans: run_trailflow(c, h, pose=True)
        runs.update({name: (lambda m=make, c=clip, h=humans: run_peer(m, c, h)) for name, make in peers().items()})
        for tracker, run in runs.items():
            pred, ms = run()
            m = motmetrics_scores(clip.gt, without_ignored(pred, clip.gt, clip.ignore))
            rows.append({"clip": clip.name, "tracker": tracker, "frames": len(humans), "track_ms": ms, **m})
            print(f"  {clip.name}: {tracker} done", flush=True)
    print("\nsame YOLOX-Nano detections (score >= 0.1) for every tracker; py-motmetrics, IoU >= 0.5")
    head = f"{'clip':16} {'tracker':22} {'MOTA':>6} {'IDF1':>6} {'IDSW':>5} {'FP':>5} {'FN':>5} {'ms/f':>6}"
    print(head + " vs best peer")
    for r in rows:
        others = [o for o in rows if o["clip"] == r["clip"] and "trailflow" not in o["tracker"]]
        margin = ""
        if "trailflow" in r["tracker"] and others:
            r["mota_margin"] = r["mota"] - max(o["mota"] for o in others)
            r["idf1_margin"] = r["idf1"] - max(o["idf1"] for o in others)
            margin = f"MOTA {r['mota_margin']:+.3f} IDF1 {r['idf1_margin']:+.3f}"
        print(
            f"{r['clip']:16} {r['tracker']:22} {r['mota']:6.3f} {r['idf1']:6.3f} {r['id_switches']:5d} {r['fp']:5d} "
            f"{r['fn']:5d} {r['track_ms']:6.1f} {margin}"
        )
    result = {"detector": DETECTOR, "sim_seconds": args.sim_seconds, "load_avg_1m": os.getloadavg()[0], "rows": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
