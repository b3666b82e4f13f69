"""Cheap appearance cue: hue-saturation histograms of a person's upper and lower body.

Clothing colour is what tells two walkers apart after an occlusion when their boxes are alike;
splitting the mask at mid-height keeps shirt and trousers from averaging into one colour.
"""

from __future__ import annotations

from collections import deque

import cv2
import numpy as np

from operators.messages import PackedMask

H_BINS, S_BINS = 16, 4


def _box_prior(h: int, w: int) -> np.ndarray:
    """Without a mask: the central half of the box's width, where the person usually is."""
    m = np.zeros((h, w), np.uint8)
    m[:, w // 4: w - w // 4] = 1
    return m


def histogram(image: np.ndarray, box: np.ndarray, mask: PackedMask | None) -> np.ndarray | None:
    """The L1-normalised (2, H_BINS*S_BINS) histogram of the person's pixels, or None if too few."""
    H, W = image.shape[:2]
    x0, y0 = max(0, int(box[0])), max(0, int(box[1]))
    x1, y1 = min(W, int(np.ceil(box[2]))), min(H, int(np.ceil(box[3])))
    if x1 - x0 < 4 or y1 - y0 < 8:
        return None
    if mask is not None and mask.w > 0 and mask.h > 0:
        full = np.zeros((y1 - y0, x1 - x0), np.uint8)
        crop = mask.crop()
        ox, oy = mask.x0 - x0, mask.y0 - y0
        sx0, sy0 = max(0, -ox), max(0, -oy)
        dx0, dy0 = max(0, ox), max(0, oy)
        w = min(crop.shape[1] - sx0, full.shape[1] - dx0)
        h = min(crop.shape[0] - sy0, full.shape[0] - dy0)
        if w > 0 and h > 0:
            full[dy0:dy0 + h, dx0:dx0 + w] = crop[sy0:sy0 + h, sx0:sx0 + w]
    else:
        full = _box_prior(y1 - y0, x1 - x0)
    hsv = cv2.cvtColor(np.ascontiguousarray(image[y0:y1, x0:x1]), cv2.COLOR_BGR2HSV)
    mid = (y1 - y0) // 2
    parts = []
    for sl in (slice(0, mid), slice(mid, None)):
        m = full[sl]
        if m.sum() < 8:
            return None
        hist = cv2.calcHist([np.ascontiguousarray(hsv[sl])], [0, 1], np.ascontiguousarray(m),
                            [H_BINS, S_BINS], [0, 180, 0, 256]).ravel()
        parts.append(hist / max(hist.sum(), 1e-9))
    return np.stack(parts).astype(np.float32)


def distance(a: np.ndarray, b: np.ndarray) -> float:
    """Bhattacharyya (Hellinger) distance in [0, 1], averaged over upper and lower body."""
    bc = np.sqrt(a * b).sum(axis=1)
    return float(np.sqrt(np.clip(1.0 - bc, 0.0, 1.0)).mean())


class Calibration:
    """What "same person" and "different people" distances look like in this video, learnt online.

    Colour statistics depend on the camera, light and clothes, so no fixed threshold fits every
    video. Negatives come free: two people seen apart in the same frame are different people.
    Positives are unambiguous frame-to-frame matches (high IoU, no other person near).
    """

    def __init__(self, window: int = 400, min_samples: int = 20):
        self.same: deque[float] = deque(maxlen=window)
        self.diff: deque[float] = deque(maxlen=window)
        self.min_samples = min_samples

    @property
    def ready(self) -> bool:
        return len(self.same) >= self.min_samples and len(self.diff) >= self.min_samples

    def score(self, d: float) -> float:
        """0 where ``d`` is typical of the same person, 1 where typical of different people."""
        s, o = float(np.median(self.same)), float(np.median(self.diff))
        if o <= s:
            return 0.5  # the cue does not separate people in this video: neutral
        return float(np.clip((d - s) / (o - s), 0.0, 1.0))
