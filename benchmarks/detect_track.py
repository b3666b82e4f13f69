"""Detection and tracking: speed per backend at 640x480, and quality on the real and synthetic clips.

    .venv/bin/python benchmarks/detect_track.py [--sim-seconds 60] [--hog-seconds 20] [--out FILE]

Speed: ms/frame of each detection backend (and of the tracker) on the 179 frames of the real
TUD-Stadtmitte clip (640x480), single-threaded, wall and CPU (process time); the same-run baseline
is YOLOX-Nano's plain inference, so the ratio column is less sensitive to machine load than the
milliseconds.
Quality: on TUD-Stadtmitte (MOT15 ground truth) the tracker's MOTA / IDF1 / HOTA and each
detector's recall and precision (IoU >= 0.5); on the synthetic I/L/T scenes with 4 people, the
oracle detector (tracking errors only), the HOG default and YOLOX-Nano (shorter runs, HOG is slow).
Models and the clip come from ../shared/data; backends whose files are missing are skipped.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import psutil  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from operators.messages import Frame, Intrinsics  # noqa: E402
from operators.perception.detect import HumanDetector  # noqa: E402
from operators.perception.track import HumanTracker  # noqa: E402
from operators.perception.track.metrics import detection_recall_precision, evaluate  # noqa: E402
from operators.perception.track.mot import read_mot  # noqa: E402

SHARED = ROOT / ".." / "shared" / "data"
MODELS = SHARED / "models"
CLIP = SHARED / "real" / "tud-stadtmitte"
SELFIE = MODELS / "selfie_segmentation_landscape.onnx"

BACKENDS = {  # name -> HumanDetector params (model paths checked before use); the default: yolox-nano+selfie
    "yolox-nano, boxes": {"backend": "onnx", "model": str(MODELS / "yolox_nano.onnx"), "masks": "none"},
    "yolox-nano 416x416, boxes": {  # the model's own input, not fitted to the frame (416x320)
        "backend": "onnx",
        "model": str(MODELS / "yolox_nano.onnx"),
        "masks": "none",
        "fit_input": False,
    },
    "yolox-nano+selfie": {"backend": "onnx", "model": str(MODELS / "yolox_nano.onnx"), "mask_model": str(SELFIE)},
    "yolox-nano+selfie, sure": {  # the weak boxes (< 0.5) not segmented
        "backend": "onnx",
        "model": str(MODELS / "yolox_nano.onnx"),
        "mask_model": str(SELFIE),
        "mask_min_score": 0.5,
    },
    "yolox-nano+grabcut": {"backend": "onnx", "model": str(MODELS / "yolox_nano.onnx"), "masks": "grabcut"},
    "fastestdet, boxes": {"backend": "onnx", "model": str(MODELS / "FastestDet.onnx"), "masks": "none"},
    "fastestdet@0.5, boxes": {
        "backend": "onnx",
        "model": str(MODELS / "FastestDet.onnx"),
        "masks": "none",
        "score_threshold": 0.5,
    },
    "fastestdet@0.5+selfie": {
        "backend": "onnx",
        "model": str(MODELS / "FastestDet.onnx"),
        "mask_model": str(SELFIE),
        "score_threshold": 0.5,
    },
    "hog, boxes": {"backend": "hog", "masks": "none"},
    "hog+grabcut": {"backend": "hog", "masks": "grabcut"},
}


def available(params: dict) -> bool:
    return all(Path(params[k]).is_file() for k in ("model", "mask_model") if params.get(k))


def clip_frames() -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(CLIP / "video.mp4"))
    frames = []
    while True:
        ok, image = cap.read()
        if not ok:
            return frames
        frames.append(image)


def run_detector(params: dict, frames: list[np.ndarray]) -> tuple[list, float, float]:
    """The Humans messages, the detection ms/frame, and its CPU ms/frame (process time: what a
    loaded machine inflates least)."""
    det = HumanDetector({"threads": 1, **params})
    det.setup()
    intr = Intrinsics.from_fov(frames[0].shape[1], frames[0].shape[0], 60)
    out, t, cpu = [], 0.0, 0.0
    for i, image in enumerate(frames):
        t0, c0 = time.perf_counter(), time.process_time()
        det.on_input("frames", Frame(index=i, image=image, intrinsics=intr))
        t, cpu = t + time.perf_counter() - t0, cpu + time.process_time() - c0
        out.extend(det.context.outputs("humans"))
        det.context.sent.clear()
    return out, 1000 * t / len(frames), 1000 * cpu / len(frames)


def run_tracker(humans: list, frames: list[np.ndarray], fps: float) -> tuple[dict, float]:
    """The tracker's MOT sequence (its results file) over the detections, and its ms/frame
    (appearance included)."""
    tmp = tempfile.TemporaryDirectory()
    trk = HumanTracker({"fps": fps, "results_path": str(Path(tmp.name) / "results.txt")})
    trk.setup()
    intr = Intrinsics.from_fov(frames[0].shape[1], frames[0].shape[0], 60)
    t = 0.0
    for msg in humans:
        t0 = time.perf_counter()
        trk.on_input("frames", Frame(index=msg.frame_index, image=frames[msg.frame_index], intrinsics=intr))
        trk.on_input("humans", msg)
        t += time.perf_counter() - t0
        trk.context.sent.clear()
    trk.finish()
    with tmp:
        return read_mot(trk.params.results_path), 1000 * t / len(frames)


def real_clip(results: dict) -> None:
    if not (CLIP / "video.mp4").is_file():
        print(f"(skipping the real clip: {CLIP.resolve()} not found)")
        return
    frames = clip_frames()
    gt = read_mot(CLIP / "gt.txt")
    fps = cv2.VideoCapture(str(CLIP / "video.mp4")).get(cv2.CAP_PROP_FPS) or 25.0
    rows = []
    for name, params in BACKENDS.items():
        if not available(params):
            print(f"(skipping {name}: model file missing)")
            continue
        humans, det_ms, det_cpu_ms = run_detector(params, frames)
        pred, trk_ms = run_tracker(humans, frames, fps)
        m = evaluate(gt, pred)
        boxes = {msg.frame_index + 1: np.array([h.box for h in msg.humans]).reshape(-1, 4) for msg in humans}
        strong = {
            msg.frame_index + 1: np.array([h.box for h in msg.humans if h.score >= 0.5]).reshape(-1, 4)
            for msg in humans
        }
        r_all, p_all = detection_recall_precision(gt, boxes)
        r_05, p_05 = detection_recall_precision(gt, strong)
        rows.append(
            dict(
                backend=name,
                detect_ms=det_ms,
                detect_cpu_ms=det_cpu_ms,
                track_ms=trk_ms,
                det_recall=r_all,
                det_precision=p_all,
                det_recall_05=r_05,
                det_precision_05=p_05,
                **{
                    k: getattr(m, k) for k in ("mota", "idf1", "hota", "id_switches", "fp", "fn", "recall", "precision")
                },
            )
        )
    base = next((r["detect_ms"] for r in rows if r["backend"] == "yolox-nano, boxes"), None)
    print(f"\nTUD-Stadtmitte, {len(frames)} frames 640x480 (ratio: x YOLOX-Nano inference in this run)")
    print(
        f"{'backend':26} {'det ms':>7} {'cpu ms':>7} {'ratio':>6} {'trk ms':>7} {'rec':>6} {'prec':>6} {'rec.5':>6} "
        f"{'prec.5':>6} {'MOTA':>6} {'IDF1':>6} {'HOTA':>6} {'IDSW':>5}"
    )
    for r in rows:
        r["ratio_to_yolox"] = r["detect_ms"] / base if base else None
        ratio = f"{r['ratio_to_yolox']:6.2f}" if base else "     -"
        print(
            f"{r['backend']:26} {r['detect_ms']:7.1f} {r['detect_cpu_ms']:7.1f} {ratio} {r['track_ms']:7.1f} "
            f"{r['det_recall']:6.3f} {r['det_precision']:6.3f} {r['det_recall_05']:6.3f} {r['det_precision_05']:6.3f} "
            f"{r['mota']:6.3f} {r['idf1']:6.3f} {r['hota']:6.3f} {r['id_switches']:5d}"
        )
    results["tud_stadtmitte"] = rows


def synthetic(results: dict, sim_seconds: float, hog_seconds: float) -> None:
    try:
        from operators.sim import load_scene
    except ImportError as exc:
        print(f"(skipping synthetic scenes: {exc})")
        return
    from operators.studies.sim_tracking import track_scene

    oracle = {"backend": "oracle"}
    runs = [
        ("oracle", oracle, {}, sim_seconds),  # name, detector params, tracker params, seconds
        ("oracle+floor", oracle, {"floor_prediction": True}, sim_seconds),
        ("hog, boxes", BACKENDS["hog, boxes"], {}, hog_seconds),
    ]
    if available(BACKENDS["yolox-nano, boxes"]):  # does it find the sim's rendered people better than HOG?
        runs.append(("yolox-nano, boxes", {"threads": 1, **BACKENDS["yolox-nano, boxes"]}, {}, hog_seconds))
    rows = []
    for backend, params, tracker, seconds in runs:
        for name in "ILT":
            scene = load_scene(name, people=4, duration_s=seconds)
            r = track_scene(scene, params, tracker)
            m = r.metrics
            rows.append(
                dict(
                    scene=name,
                    backend=backend,
                    seconds=seconds,
                    frames=r.frames,
                    mota=m.mota,
                    idf1=m.idf1,
                    hota=m.hota,
                    id_switches=m.id_switches,
                    fp=m.fp,
                    fn=m.fn,
                    det_recall=r.detection_recall,
                    det_precision=r.detection_precision,
                    det_recall_05=r.strong_recall,
                    det_precision_05=r.strong_precision,
                    detect_ms=r.detect_ms,
                    track_ms=r.track_ms,
                )
            )
            print(f"  {backend:7} {name}: {rows[-1]['frames']} frames", flush=True)
    print(
        "\nsynthetic scenes, 4 people (truth: whole boxes of everyone with >= 0.1 of their silhouette in the picture, "
        "hidden or not; slivers at the border ignored)"
    )
    print(
        f"{'backend':12} {'scene':5} {'s':>4} {'MOTA':>6} {'IDF1':>6} {'HOTA':>6} {'IDSW':>5} {'FP':>5} {'FN':>5} "
        f"{'rec':>6} {'prec':>6} {'rec.5':>6} {'prec.5':>6} {'det ms':>7} {'trk ms':>7}"
    )
    for r in rows:
        print(
            f"{r['backend']:12} {r['scene']:5} {r['seconds']:4.0f} {r['mota']:6.3f} {r['idf1']:6.3f} {r['hota']:6.3f} "
            f"{r['id_switches']:5d} {r['fp']:5d} {r['fn']:5d} {r['det_recall']:6.3f} {r['det_precision']:6.3f} "
            f"{r['det_recall_05']:6.3f} {r['det_precision_05']:6.3f} {r['detect_ms']:7.1f} {r['track_ms']:7.1f}"
        )
    results["synthetic"] = rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sim-seconds", type=float, default=60.0, help="length of the oracle runs on I/L/T")
    ap.add_argument("--hog-seconds", type=float, default=20.0, help="length of the HOG and YOLOX-Nano runs on I/L/T")
    ap.add_argument("--no-sim", action="store_true", help="real clip only")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "detect_track.json")
    args = ap.parse_args()
    results: dict = {
        "machine": {
            "cpu_count": os.cpu_count(),
            "load_avg_1m": os.getloadavg()[0],
            "python": platform.python_version(),
            "cpu_percent_before": psutil.cpu_percent(1.0),
        }
    }
    real_clip(results)
    if not args.no_sim:
        synthetic(results, args.sim_seconds, args.hog_seconds)
    results["machine"]["load_avg_1m_after"] = os.getloadavg()[0]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2))
    print(
        f"\nload average {results['machine']['load_avg_1m']:.2f} -> {results['machine']['load_avg_1m_after']:.2f} "
        f"on {os.cpu_count()} cores; wrote {args.out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
