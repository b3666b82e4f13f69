"""Letterboxing images into a network's input and mapping results back to the image.

A :class:`Letterbox` is the affine map image -> network input (a scale per axis, then an offset).
Every decoder returns boxes in input pixels; :meth:`Letterbox.to_image` undoes the map, and
:func:`sample_region` reads a low-resolution network map (mask prototypes, a segmentation output)
directly over one box of the image, so no full-frame mask is ever built.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class Letterbox:
    """``input_x = image_x * scale_x + dx`` (and likewise for y)."""

    scale_x: float
    scale_y: float
    dx: float
    dy: float
    input_h: int
    input_w: int

    def to_image(self, boxes: np.ndarray, height: int, width: int) -> np.ndarray:
        """Boxes (N, 4) xyxy from input pixels to image pixels, clipped to the image."""
        b = np.asarray(boxes, np.float32).reshape(-1, 4)
        out = np.empty_like(b)
        out[:, [0, 2]] = ((b[:, [0, 2]] - self.dx) / self.scale_x).clip(0, width)
        out[:, [1, 3]] = ((b[:, [1, 3]] - self.dy) / self.scale_y).clip(0, height)
        return out


def letterbox(
    image: np.ndarray, input_h: int, input_w: int, *, pad: int = 114, center: bool = True, stretch: bool = False
) -> tuple[np.ndarray, Letterbox]:
    """Resize ``image`` into an ``input_h x input_w`` canvas.

    The aspect ratio is kept and the rest padded with ``pad``: evenly on both sides when ``center``
    (Ultralytics), at the bottom-right otherwise (YOLOX's training pipeline). ``stretch`` resizes
    to the full input without keeping the aspect (FastestDet).
    """
    h, w = image.shape[:2]
    if stretch:
        resized = cv2.resize(image, (input_w, input_h), interpolation=cv2.INTER_LINEAR)
        return resized, Letterbox(input_w / w, input_h / h, 0.0, 0.0, input_h, input_w)
    scale = min(input_h / h, input_w / w)
    nh, nw = min(input_h, round(h * scale)), min(input_w, round(w * scale))
    canvas = np.full((input_h, input_w) + image.shape[2:], pad, dtype=image.dtype)
    dy, dx = ((input_h - nh) // 2, (input_w - nw) // 2) if center else (0, 0)
    canvas[dy : dy + nh, dx : dx + nw] = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_LINEAR)
    return canvas, Letterbox(scale, scale, float(dx), float(dy), input_h, input_w)


def fitted_input(height: int, width: int, input_h: int, input_w: int, stride: int) -> tuple[int, int]:
    """The smallest input, in multiples of ``stride``, that holds a ``height x width`` image
    letterboxed at the scale an ``input_h x input_w`` input gives it (640x480 in 416x416: 416x320)."""
    scale = min(input_h / height, input_w / width)
    return (
        min(input_h, math.ceil(height * scale / stride) * stride),
        min(input_w, math.ceil(width * scale / stride) * stride),
    )


def sample_region(values: np.ndarray, box: np.ndarray, lb: Letterbox) -> np.ndarray:
    """The map ``values`` (covering the whole network input, at any resolution) over ``box``.

    ``box`` is an integer image box [x0, y0, x1, y1); the result has shape (y1-y0, x1-x0), one
    bilinearly interpolated value per image pixel centre.
    """
    mh, mw = values.shape[:2]
    sx, sy = mw / lb.input_w, mh / lb.input_h
    x0, y0, x1, y1 = (int(v) for v in box)
    # crop pixel u -> image x0+u+0.5 -> input (..)*scale+d -> map (..)*s-0.5
    M = np.array(
        [
            [lb.scale_x * sx, 0, ((x0 + 0.5) * lb.scale_x + lb.dx) * sx - 0.5],
            [0, lb.scale_y * sy, ((y0 + 0.5) * lb.scale_y + lb.dy) * sy - 0.5],
        ],
        np.float64,
    )
    return cv2.warpAffine(
        np.ascontiguousarray(values, np.float32),
        M,
        (x1 - x0, y1 - y0),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REPLICATE,
    )
