"""Person detection with any ONNX detector of a known family: letterbox, run, decode, NMS."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort

from operators.messages import PackedMask
from operators.perception.detect.decoders import REGISTRY, STRIDES, Layout, LayoutError, decode, identify
from operators.perception.detect.masks import int_box
from operators.perception.detect.nms import nms
from operators.perception.detect.preprocess import Letterbox, fitted_input, letterbox, sample_region
from operators.perception.detect.resize_input import with_input_size
from operators.perception.detect.session import ModelError, open_session, static_image_input

log = logging.getLogger(__name__)
KEPT_SESSIONS = 4  # fitted input sizes kept open at a time


class OnnxDetector:
    """One ONNX person detector, its family identified (or checked) by a dry run at load time.

    A family whose network has no input size inside (YOLOX) runs on the smallest input that holds
    the letterboxed image, at the scale of the model's own input: 416x320 for 640x480 in a 416x416
    model, a quarter less work for the same boxes. The session for it is made on the first image
    of each size, and checked by a dry run; a model it does not work for keeps its own size.
    """

    def __init__(
        self,
        path: str,
        family: str = "auto",
        classes: tuple[int, ...] = (0,),
        threads: int = 1,
        input_size: int = 0,
        fit: bool = True,
    ):
        self.path, self.threads = path, threads
        self.session = open_session(path, threads)
        self.input_name, nhwc, self.h, self.w = static_image_input(self.session, path, input_size)
        self.static = all(isinstance(d, int) for d in self.session.get_inputs()[0].shape[2:])
        if nhwc:
            raise ModelError(f"{path}: detector input must be NCHW, got {self.session.get_inputs()[0].shape}")
        dry = self.session.run(None, {self.input_name: np.zeros((1, 3, self.h, self.w), np.float32)})
        try:
            self.layout: Layout = identify(family, (self.h, self.w), [tuple(o.shape) for o in dry])
        except LayoutError as exc:
            raise ModelError(f"{path}: {exc}") from exc
        if max(classes) >= self.layout.num_classes or min(classes) < 0:
            raise ModelError(f"{path}: classes {list(classes)} outside the model's {self.layout.num_classes} classes")
        self.classes = tuple(classes)
        self.pre = REGISTRY[self.layout.family].preprocess
        self.fit = fit and REGISTRY[self.layout.family].any_input_size and not self.pre.stretch
        self.sessions: dict[tuple[int, int], tuple[ort.InferenceSession, int, int]] = {}

    def session_for(self, height: int, width: int) -> tuple[ort.InferenceSession, int, int]:
        """The session, and its input height and width, for images of this size."""
        h, w = fitted_input(height, width, self.h, self.w, max(STRIDES)) if self.fit else (self.h, self.w)
        if (h, w) not in self.sessions:
            if len(self.sessions) >= KEPT_SESSIONS:  # a folder of photos of every size: a few sizes at a time
                del self.sessions[next(iter(self.sessions))]
            self.sessions[h, w] = self._fitted(h, w)
        return self.sessions[h, w]

    def _fitted(self, h: int, w: int) -> tuple[ort.InferenceSession, int, int]:
        if (h, w) == (self.h, self.w):
            return self.session, h, w
        try:
            session = self.session
            if self.static:
                model = with_input_size(Path(self.path).expanduser().read_bytes(), self.input_name, h, w)
                session = open_session(self.path, self.threads, model)
            dry = session.run(None, {self.input_name: np.zeros((1, 3, h, w), np.float32)})
            if identify(self.layout.family, (h, w), [tuple(o.shape) for o in dry]) != self.layout:
                raise LayoutError("another layout")
        except Exception as exc:  # onnxruntime's own exception types: the graph has a size inside
            log.info("%s does not run at %dx%d (%s): keeping its %dx%d input", self.path, w, h, exc, self.w, self.h)
            self.fit = False
            return self.session, self.h, self.w
        return session, h, w

    def _blob(self, image: np.ndarray, h: int, w: int) -> tuple[np.ndarray, Letterbox]:
        canvas, lb = letterbox(image, h, w, center=self.pre.center, stretch=self.pre.stretch)
        if self.pre.rgb:
            canvas = cv2.cvtColor(canvas, cv2.COLOR_BGR2RGB)
        blob = canvas.transpose(2, 0, 1)[None].astype(np.float32)
        if self.pre.scale != 1.0:
            blob *= self.pre.scale
        return blob, lb

    def detect(
        self, image: np.ndarray, score_threshold: float, nms_iou: float
    ) -> tuple[np.ndarray, np.ndarray, list[PackedMask | None]]:
        """Boxes (N, 4) in image pixels, scores (N,), and masks (from a segmentation head, else None)."""
        H, W = image.shape[:2]
        session, h, w = self.session_for(H, W)
        blob, lb = self._blob(image, h, w)
        outputs = session.run(None, {self.input_name: blob})
        cand = decode(self.layout, outputs, (h, w), self.classes, score_threshold)
        keep = nms(cand.boxes, cand.scores, nms_iou)
        boxes = lb.to_image(cand.boxes[keep], H, W)
        scores = cand.scores[keep]
        masks: list[PackedMask | None] = [None] * len(keep)
        if cand.coeffs is not None:
            protos = np.asarray(outputs[self.layout.proto_output][0], np.float32)  # (M, ph, pw)
            logits = cand.coeffs[keep] @ protos.reshape(protos.shape[0], -1)
            for i, box in enumerate(boxes):
                ib = int_box(box, H, W)
                crop = sample_region(logits[i].reshape(protos.shape[1:]), np.array(ib), lb)
                masks[i] = PackedMask.from_crop(crop > 0, ib[0], ib[1])
        good = (boxes[:, 2] - boxes[:, 0] >= 1) & (boxes[:, 3] - boxes[:, 1] >= 1)
        return boxes[good], scores[good], [m for m, g in zip(masks, good) if g]
