"""The HumanDetector operator: frames in, people (boxes, scores, masks, head and foot) out."""

from __future__ import annotations

from collections import OrderedDict

import numpy as np

from operators.messages import Frame, FrameTruth, Human, Humans
from operators.perception.detect import models
from operators.perception.detect.decoders import FAMILIES
from operators.perception.detect.hog import HogDetector
from operators.perception.detect.masks import CropSegmenter, grabcut_mask, head_foot
from operators.perception.detect.onnx_backend import OnnxDetector
from operators.perception.detect.oracle import oracle_humans
from runtime.operator import Operator, Param, ParamError, Port

BACKENDS = ("onnx", "hog", "oracle")
DEFAULT_SCORE = {"onnx": 0.1, "hog": 0.5, "oracle": 0.0}
MASKS = ("auto", "model", "grabcut", "none")
PENDING = 64  # oracle: frames or truths waiting for their partner


class HumanDetector(Operator):
    """Detects people in each frame (or every N-th) with an ONNX model, HOG, or the sim's truth.

    ``model`` and ``mask_model`` take a known model's name (``trailflow models list``) or a path.
    The ONNX family is identified from the model's outputs at start-up (or checked against
    ``family``); a missing model falls back to ``fallback`` (HOG by default, with a warning), and
    a wrong input shape or an undecodable output refuses to start. Masks come from a
    segmentation head, else (``masks: auto``) ``mask_model`` run per person scoring at least
    ``mask_min_score`` when it is there, else none: boxes only. GrabCut (seconds per crowded
    frame) only when asked for.
    """

    INPUTS = {
        "frames": Port(Frame, doc="camera images"),
        "truth": Port(FrameTruth, optional=True, doc="sim ground truth, used by the oracle backend"),
    }
    OUTPUTS = {"humans": Humans}
    PARAMS = {
        "backend": Param(str, "onnx", "onnx, hog (built into OpenCV) or oracle (sim truth)", BACKENDS),
        "model": Param(str, models.DEFAULT_DETECTOR, "ONNX detector: a known model's name or a file (backend onnx)"),
        "fallback": Param(
            str, "hog", "backend to use when `model` is missing (empty: refuse to start)", ("",) + BACKENDS
        ),
        "family": Param(str, "auto", "detector output family, or auto from its shapes", ("auto",) + FAMILIES),
        "mask_model": Param(
            str, models.DEFAULT_SEGMENTER, "ONNX person-segmentation model (name or file) run on each person's crop"
        ),
        "masks": Param(
            (str, bool),
            "auto",
            "auto (mask_model if it is there, else boxes only), model (mask_model, required), grabcut, none",
            MASKS + (True, False),
        ),
        "mask_min_score": Param(
            float,
            0.0,
            "mask_model: only people this sure get a mask (0.5, the tracker's high_score: a quarter fewer crops "
            "on TUD-Stadtmitte; weaker ones are mostly false and only extend tracks); the others keep their box",
        ),
        "score_threshold": Param((float, type(None)), None, "minimum score; default 0.1 onnx, 0.5 hog"),
        "nms_iou": Param(float, 0.45, "IoU above which the weaker of two boxes is suppressed"),
        "every_n": Param(int, 1, "run on every N-th frame only", ge=1),
        "threads": Param(int, 1, "onnxruntime intra-op threads", ge=1),
        "classes": Param(list, [0], "class indices that are people (COCO: 0)"),
        "input_size": Param(int, 0, "network input size for models with a dynamic input"),
        "fit_input": Param(
            bool,
            True,
            "YOLOX: run on the smallest input holding the letterboxed frame (416x320 for 640x480), not the model's own",
        ),
        "min_visibility": Param(float, 0.1, "oracle: people only this visible (fraction) or less are not reported"),
    }

    def setup(self) -> None:
        p = self.params
        if not p.classes or not all(isinstance(c, int) for c in p.classes):
            raise ParamError(f"classes must be a non-empty list of ints, got {p.classes!r}")
        self.backend = self._backend()
        self.score = DEFAULT_SCORE[self.backend] if p.score_threshold is None else p.score_threshold
        self.onnx = (
            OnnxDetector(models.resolve(p.model), p.family, tuple(p.classes), p.threads, p.input_size, p.fit_input)
            if self.backend == "onnx"
            else None
        )
        self.hog = HogDetector() if self.backend == "hog" else None
        # a bool is the older form: True asked for masks (now: auto), False for boxes only
        self.masks = {True: "auto", False: "none"}.get(p.masks, p.masks)
        self.segmenter = None
        if self.masks == "model" or (self.masks == "auto" and self.backend != "oracle"):
            if self.masks == "model" or models.available(p.mask_model):
                self.segmenter = CropSegmenter(models.resolve(p.mask_model), p.threads)
            else:
                self.log.info("no %s: boxes without masks (`trailflow models pull %s`)", p.mask_model, p.mask_model)
        self.count = 0
        self.dropped = 0
        self.frames: OrderedDict[int, Frame] = OrderedDict()
        self.truths: OrderedDict[int, FrameTruth] = OrderedDict()

    def _backend(self) -> str:
        """The backend to run: ``fallback`` stands in for an ONNX model that is missing, so one
        dataflow file serves machines with and without the model (and says which ran)."""
        p = self.params
        if p.backend != "onnx" or not p.fallback or models.available(p.model):
            return p.backend
        get = f"get it with `trailflow models pull {p.model}`" if p.model in models.KNOWN else "no such file"
        self.log.warning("%s not found (%s): detecting with the %s backend instead", p.model, get, p.fallback)
        return p.fallback

    def on_input(self, port: str, msg) -> None:
        if port == "truth":
            if self.backend == "oracle":
                self._pair(self.truths, msg.frame_index, msg)
            return
        image = getattr(msg, "image", None)
        if not isinstance(image, np.ndarray) or image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            self._drop(
                f"frame {getattr(msg, 'index', '?')}: image must be HxWx3 uint8, got "
                f"{getattr(image, 'shape', None)} {getattr(image, 'dtype', type(image).__name__)}"
            )
            return
        self.count += 1
        if (self.count - 1) % self.params.every_n:
            return
        if self.backend == "oracle":
            self._pair(self.frames, msg.index, msg)
            return
        try:
            humans = self.detect(image)
        except Exception as exc:  # a bad frame must not stop the stream
            self._drop(f"frame {msg.index}: detection failed: {exc!r}")
            return
        self.send("humans", Humans(msg.index, humans, image.shape[1], image.shape[0], msg.intrinsics))

    def detect(self, image: np.ndarray) -> list[Human]:
        """People in one BGR image (onnx and hog backends)."""
        p = self.params
        if self.onnx is not None:
            boxes, scores, masks = self.onnx.detect(image, self.score, p.nms_iou)
        else:
            boxes, scores = self.hog.detect(image, self.score, p.nms_iou)
            masks = [None] * len(boxes)
        masks = list(masks)
        if self.segmenter is not None:
            todo = [i for i, (m, s) in enumerate(zip(masks, scores)) if m is None and s >= p.mask_min_score]
            for i, mask in zip(todo, self.segmenter.masks(image, [boxes[i] for i in todo])):
                masks[i] = mask
        out = []
        for box, score, mask in zip(boxes, scores, masks):
            if mask is None and self.masks == "grabcut":
                mask = grabcut_mask(image, box)
            head, foot = head_foot(box, mask)
            out.append(Human(box=box.astype(np.float32), score=float(score), mask=mask, head=head, foot=foot))
        return out

    def _pair(self, store: OrderedDict, index: int, msg) -> None:
        """Oracle: emit once both the frame and its truth are here (they come on two inputs)."""
        store[index] = msg
        while len(store) > PENDING:
            store.popitem(last=False)
        if index in self.frames and index in self.truths:
            frame, truth = self.frames.pop(index), self.truths.pop(index)
            humans = oracle_humans(truth, frame.intrinsics, self.params.min_visibility)
            h, w = frame.image.shape[:2]
            self.send("humans", Humans(index, humans, w, h, frame.intrinsics), stamp_ns=frame.header.stamp_ns)

    def _drop(self, reason: str) -> None:
        self.dropped += 1
        if self.dropped == 1 or self.dropped % 100 == 0:
            self.log.warning("dropped %d input(s); latest: %s", self.dropped, reason)
