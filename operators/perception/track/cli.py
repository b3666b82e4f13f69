"""``trailflow track VIDEO [--model NAME|FILE] -o results.txt``.

Runs detection and tracking alone over a video file or a folder of images and writes
MOTChallenge results (frame numbers from 1); with ``--gt`` also prints the MOT metrics and the
detector's recall and precision against that ground truth. The detector is YOLOX-Nano when it
is there (``trailflow models pull yolox-nano``), else HOG with a warning.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from operators.messages import Frame, Humans, Intrinsics
from operators.perception.detect import HumanDetector
from operators.perception.detect.operator import MASKS
from operators.perception.track.metrics import detection_recall_precision, evaluate
from operators.perception.track.mot import Sequence, read_mot
from operators.perception.track.operator import HumanTracker
from runtime.cli import plain
from runtime.operator import ParamError

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp"}
ASSUMED_FPS = 30.0
MASK_MIN_SCORE = 0.5  # a fifth of the detector's CPU; MOTA/IDF1 within 0.005 on the sim, better on TUD


def read_frames(path: Path) -> Iterator[np.ndarray]:
    """BGR images of a video file, or of the images in a folder in name order."""
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise ValueError(f"{path}: no images ({', '.join(sorted(IMAGE_SUFFIXES))})")
        for f in files:
            image = cv2.imread(str(f), cv2.IMREAD_COLOR)
            if image is None:
                raise ValueError(f"{f}: not a readable image")
            yield image
        return
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise ValueError(f"{path}: cannot open as a video")
    try:
        while True:
            ok, image = cap.read()
            if not ok:
                return
            yield image
    finally:
        cap.release()


def video_fps(path: Path) -> float | None:
    """The frame rate a video file declares (None for a folder of images, or a rate not given)."""
    if not path.is_file():
        return None
    cap = cv2.VideoCapture(str(path))
    fps = cap.get(cv2.CAP_PROP_FPS)
    cap.release()
    return float(fps) if fps and 1 <= fps <= 240 else None


def frame_rate(path: Path, given: float | None) -> float:
    """``--fps``, else the video's; else 30 with a warning: the time limits depend on it."""
    fps = given or video_fps(path)
    if fps is None:
        fps = ASSUMED_FPS
        print(
            f"trailflow track: warning: {path} gives no frame rate: assuming {fps:g} fps (set --fps); "
            "the tracker's time limits (occlusion, re-identification) depend on it",
            file=sys.stderr,
        )
    return fps


def check_gt(gt: Sequence, path: Path, size: tuple[int, int]) -> None:
    """Refuse ground truth whose boxes lie outside the picture: it is for another image size."""
    w, h = size
    if not gt:
        return
    boxes = np.concatenate([b for _, b in gt.values()])
    # MOTChallenge truth may overflow the border a little (people partly out of view)
    outside = (boxes[:, 0] >= w) | (boxes[:, 1] >= h) | (boxes[:, 2] <= 0) | (boxes[:, 3] <= 0)
    if outside.mean() > 0.01 or boxes[:, 2].max() > 1.5 * w or boxes[:, 3].max() > 1.5 * h:
        raise ValueError(
            f"{path}: {int(outside.sum())} of {len(boxes)} boxes lie outside the {w}x{h} picture "
            f"(boxes reach x {boxes[:, 2].max():.0f}, y {boxes[:, 3].max():.0f}): ground truth for another image size?"
        )


def parse(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="trailflow track", description=plain(__doc__.split("\n\n")[1].strip()))
    ap.add_argument("video", type=Path, help="video file or folder of images")
    ap.add_argument(
        "--detector",
        choices=("onnx", "hog"),
        help="detection backend (default: onnx with --model, else YOLOX-Nano if it is there, else HOG)",
    )
    ap.add_argument("--model", default="", help="ONNX detector: a name from `trailflow models list` or a file")
    ap.add_argument("--family", default="auto", help="detector family (default: from the model's outputs)")
    ap.add_argument("--mask-model", default="", help="ONNX person-segmentation model (name or file) for masks")
    ap.add_argument(
        "--masks",
        choices=MASKS,
        default="auto",
        help="auto: the segmentation model when it is there, else boxes only; grabcut: slow; none: boxes only",
    )
    ap.add_argument("--no-masks", action="store_true", help="boxes only (as --masks none)")
    ap.add_argument(
        "--mask-min-score",
        type=float,
        default=MASK_MIN_SCORE,
        help="segment only people this sure; weaker ones keep their box (default %(default)s: the tracker's "
        "high_score; without a camera pose a mask only refines appearance, and weak boxes are mostly false)",
    )
    ap.add_argument("--score-threshold", type=float, default=None, help="minimum detection score")
    ap.add_argument("--threads", type=int, default=1, help="onnxruntime threads")
    ap.add_argument("--every-n", type=int, default=1, help="detect on every N-th frame")
    ap.add_argument("--fps", type=float, default=None, help="frame rate (default: the video's; images: 30, warned)")
    ap.add_argument("--no-interpolate", action="store_true", help="no boxes filled in across occlusions")
    ap.add_argument("-o", "--output", type=Path, required=True, help="MOTChallenge results file to write")
    ap.add_argument("--gt", type=Path, help="MOTChallenge ground truth: print metrics against it")
    ap.add_argument("--metrics-json", type=Path, help="with --gt: also write the metrics as JSON here")
    return ap.parse_args(argv)


def detector_params(args: argparse.Namespace) -> dict:
    """HumanDetector params: a model named on the command line must be there (no stand-in)."""
    params = {
        "backend": args.detector or "onnx",
        "family": args.family,
        "masks": "none" if args.no_masks else "model" if args.mask_model and args.masks == "auto" else args.masks,
        "score_threshold": args.score_threshold,
        "mask_min_score": args.mask_min_score,
        "threads": args.threads,
        "every_n": args.every_n,
    }
    if args.model:
        params.update(model=args.model, fallback="")
    if args.mask_model:
        params["mask_model"] = args.mask_model
    return params


def run(args: argparse.Namespace) -> dict:
    """Detect and track over the whole input; returns a summary (and metrics with --gt)."""
    if not args.video.exists():
        raise ValueError(f"{args.video}: no such file or folder")
    if args.gt is not None and not args.gt.is_file():
        raise ValueError(f"{args.gt}: no such file")
    fps = frame_rate(args.video, args.fps)
    detector = HumanDetector(detector_params(args))
    tracker = HumanTracker({"fps": fps, "results_path": str(args.output), "interpolate": not args.no_interpolate})
    detector.setup()
    tracker.setup()
    detections: dict[int, np.ndarray] = {}
    intrinsics = None
    t_det = t_trk = 0.0
    n = 0

    def detect(frame: Frame) -> tuple[list[Humans], float]:
        t0 = time.perf_counter()
        detector.on_input("frames", frame)
        out = list(detector.context.outputs("humans"))
        detector.context.sent.clear()
        return out, time.perf_counter() - t0

    def track(frame: Frame, detected: Future) -> None:
        nonlocal t_det, t_trk
        humans, seconds = detected.result()
        t0 = time.perf_counter()
        tracker.on_input("frames", frame)
        for msg in humans:
            detections[msg.frame_index + 1] = np.array([h.box for h in msg.humans], np.float32).reshape(-1, 4)
            tracker.on_input("humans", msg)
        tracker.context.sent.clear()
        t_det += seconds
        t_trk += time.perf_counter() - t0

    start, cpu_start = time.perf_counter(), time.process_time()
    # the next frame is read and detected while this one is tracked: onnxruntime and OpenCV
    # release the GIL, so a second core shortens the run by the tracker's and the decoder's time
    with ThreadPoolExecutor(max_workers=1) as pool:
        pending: tuple[Frame, Future] | None = None
        for index, image in enumerate(read_frames(args.video)):
            if intrinsics is None:
                intrinsics = Intrinsics.from_fov(image.shape[1], image.shape[0], 60.0)  # unused by 2-D tracking
            frame = Frame(index=index, image=image, intrinsics=intrinsics)
            submitted = (frame, pool.submit(detect, frame))
            if pending is not None:
                track(*pending)
            pending = submitted
            n += 1
        if pending is not None:
            track(*pending)
    if n == 0:
        raise ValueError(f"{args.video}: no frames")
    tracker.finish()
    summary = {
        "frames": n,
        "fps": fps,
        "end_to_end_fps": n / (time.perf_counter() - start),  # reading, detecting, tracking, the results
        "cpu_fps": n / max(time.process_time() - cpu_start, 1e-9),  # the same per second of CPU: load aside
        "detect_ms": 1000 * t_det / n,
        "track_ms": 1000 * t_trk / n,
        "results": str(args.output),
    }
    if args.gt:
        gt = read_mot(args.gt)
        check_gt(gt, args.gt, (intrinsics.width, intrinsics.height))
        m = evaluate(gt, read_mot(args.output))
        recall, precision = detection_recall_precision(gt, detections)
        summary.update(metrics=m.as_dict(), detection_recall=recall, detection_precision=precision)
    return summary


def main(argv: list[str]) -> int:
    """Detection and tracking alone over a video or images, written as MOTChallenge results."""
    args = parse(argv)
    try:
        summary = run(args)
    except (ValueError, ParamError, OSError) as exc:
        print(f"trailflow track: error: {exc}", file=sys.stderr)
        return 2
    print(
        f"{summary['frames']} frames at {summary['fps']:g} fps: detection {summary['detect_ms']:.1f} ms/frame, "
        f"tracking {summary['track_ms']:.1f} ms/frame; end to end {summary['end_to_end_fps']:.1f} frames/s "
        f"({summary['cpu_fps']:.1f} per CPU second) -> {summary['results']}"
    )
    if "metrics" in summary:
        m = summary["metrics"]
        print(
            f"MOTA {m['mota']:.3f}  IDF1 {m['idf1']:.3f}  HOTA {m['hota']:.3f}  IDSW {m['id_switches']}  "
            f"FP {m['fp']}  FN {m['fn']}  (tracks: recall {m['recall']:.3f}, precision {m['precision']:.3f})"
        )
        print(f"detector: recall {summary['detection_recall']:.3f}  precision {summary['detection_precision']:.3f}")
        if args.metrics_json:
            args.metrics_json.parent.mkdir(parents=True, exist_ok=True)
            args.metrics_json.write_text(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
