"""Person masks cropped to their box, and the head and foot points derived from them.

Three sources: a person-segmentation ONNX model run on each person's crop (full-frame selfie
models miss small distant people), GrabCut seeded by the box (no model needed), and an ellipse
prior when GrabCut has nothing to work with.
"""

from __future__ import annotations

from typing import cast

import cv2
import numpy as np

from operators.messages import PackedMask
from operators.perception.detect.preprocess import letterbox, sample_region
from operators.perception.detect.session import ModelError, open_session, static_image_input

SHARE = 0.6  # a person framed by a taller one's crop takes the mask from it when at least this tall


def int_box(box: np.ndarray, height: int, width: int) -> tuple[int, int, int, int]:
    """The smallest integer pixel box [x0, y0, x1, y1) covering ``box``, inside the image."""
    x0, y0 = max(0, int(np.floor(box[0]))), max(0, int(np.floor(box[1])))
    x1, y1 = min(width, int(np.ceil(box[2]))), min(height, int(np.ceil(box[3])))
    return x0, y0, max(x0, x1), max(y0, y1)


def ellipse_mask(w: int, h: int) -> np.ndarray:
    """The ellipse inscribed in a w x h box: a person-shaped prior."""
    yy, xx = np.mgrid[0:h, 0:w]
    return ((xx + 0.5 - w / 2) / max(w / 2, 0.5)) ** 2 + ((yy + 0.5 - h / 2) / max(h / 2, 0.5)) ** 2 <= 1.0


def grabcut_mask(image: np.ndarray, box: np.ndarray, iterations: int = 3, work_height: int = 96) -> PackedMask:
    """GrabCut seeded by the box: outside is background, inside probably person.

    Runs on a crop around the box scaled to ``work_height`` rows (GrabCut is O(pixels)), with a
    fixed RNG seed so that results are reproducible.
    """
    H, W = image.shape[:2]
    x0, y0, x1, y1 = int_box(box, H, W)
    bw, bh = x1 - x0, y1 - y0
    if bw < 2 or bh < 2:
        return PackedMask.from_crop(np.ones((bh, bw), bool), x0, y0)
    mx, my = max(4, bw // 5), max(4, bh // 10)
    cx0, cy0, cx1, cy1 = max(0, x0 - mx), max(0, y0 - my), min(W, x1 + mx), min(H, y1 + my)
    s = min(1.0, work_height / (cy1 - cy0))
    crop = cv2.resize(np.ascontiguousarray(image[cy0:cy1, cx0:cx1]), None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
    ch, cw = crop.shape[:2]
    rx0, ry0 = int((x0 - cx0) * s), int((y0 - cy0) * s)
    rect = (rx0, ry0, max(1, min(cw - rx0, int(np.ceil(bw * s)))), max(1, min(ch - ry0, int(np.ceil(bh * s)))))
    gc = np.zeros((ch, cw), np.uint8)
    fg = None
    if rect[2] < cw or rect[3] < ch:  # GrabCut needs some background pixels
        cv2.setRNGSeed(0)
        try:
            cv2.grabCut(crop, gc, rect, np.zeros((1, 65)), np.zeros((1, 65)), iterations, cv2.GC_INIT_WITH_RECT)
            fg = ((gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)).astype(np.uint8)
        except cv2.error:
            fg = None
    if fg is None or not fg.any():
        return PackedMask.from_crop(ellipse_mask(bw, bh), x0, y0)
    full = cv2.resize(fg, (cx1 - cx0, cy1 - cy0), interpolation=cv2.INTER_NEAREST)
    return PackedMask.from_crop(full[y0 - cy0 : y1 - cy0, x0 - cx0 : x1 - cx0].astype(bool), x0, y0)


class CropSegmenter:
    """A person-segmentation ONNX model (e.g. MediaPipe selfie segmentation) run on person crops.

    Input: one RGB 0..1 image, NHWC or NCHW, static size; output: one person-probability channel
    over the input (any resolution). The crop is the box with a margin, widened with the image
    around it to the model's aspect ratio: black letterbox bars instead of context make selfie
    models miss most people.
    """

    def __init__(self, path: str, threads: int = 1, margin: float = 0.05, threshold: float = 0.5):
        self.session = open_session(path, threads)
        self.name, self.nhwc, self.h, self.w = static_image_input(self.session, path)
        self.margin, self.threshold = margin, threshold
        out = self.session.run(None, {self.name: self._blob(np.zeros((self.h, self.w, 3), np.uint8))})[0]
        if out.ndim not in (3, 4) or out.shape[0] != 1 or (out.ndim == 4 and 1 not in (out.shape[1], out.shape[3])):
            raise ModelError(
                f"{path}: output shape {out.shape}, expected one probability channel (1xHxW, 1xHxWx1 or 1x1xHxW)"
            )

    def _blob(self, rgb_input: np.ndarray) -> np.ndarray:
        x = rgb_input.astype(np.float32)[None] / 255.0
        return x if self.nhwc else x.transpose(0, 3, 1, 2).copy()

    def masks(self, image: np.ndarray, boxes: list[np.ndarray]) -> list[PackedMask]:
        """Every person's mask, one model run per crop shared by the people it frames.

        The crop made for the tallest person not yet masked also frames others wholly inside it;
        those at least ``SHARE`` of that height take their mask from the same run (at that scale
        they keep most of the pixels their own crop would give them). In a crowd this saves half
        the runs or more; a lone person costs what it did.
        """
        H, W = image.shape[:2]
        ints = [int_box(b, H, W) for b in boxes]
        out: list[PackedMask | None] = [None] * len(boxes)
        for i in sorted(range(len(ints)), key=lambda k: ints[k][1] - ints[k][3]):  # tallest first
            if out[i] is not None:
                continue
            x0, y0, x1, y1 = ints[i]
            if x1 - x0 < 1 or y1 - y0 < 1:
                out[i] = PackedMask.from_crop(np.zeros((y1 - y0, x1 - x0), bool), x0, y0)
                continue
            ch = int(round((y1 - y0) * (1 + 2 * self.margin)))
            cw = max(x1 - x0, int(round(ch * self.w / self.h)))
            rx0, ry0 = (x0 + x1 - cw) // 2, (y0 + y1 - ch) // 2
            region = np.zeros((ch, cw, 3), np.uint8)
            ix0, iy0, ix1, iy1 = max(0, rx0), max(0, ry0), min(W, rx0 + cw), min(H, ry0 + ch)
            region[iy0 - ry0 : iy1 - ry0, ix0 - rx0 : ix1 - rx0] = image[iy0:iy1, ix0:ix1]
            canvas, lb = letterbox(cv2.cvtColor(region, cv2.COLOR_BGR2RGB), self.h, self.w, pad=0, center=True)
            prob = np.squeeze(self.session.run(None, {self.name: self._blob(canvas)})[0][0])
            for j, (a0, b0, a1, b1) in enumerate(ints):
                framed = rx0 <= a0 and ry0 <= b0 and a1 <= rx0 + cw and b1 <= ry0 + ch
                if j == i or (out[j] is None and framed and a1 > a0 and b1 - b0 >= SHARE * (y1 - y0)):
                    values = sample_region(prob, np.array([a0 - rx0, b0 - ry0, a1 - rx0, b1 - ry0]), lb)
                    out[j] = PackedMask.from_crop(values >= self.threshold, a0, b0)
        return cast(list[PackedMask], out)  # every entry was set: each person is the tallest of its own turn


def head_foot(box: np.ndarray, mask: PackedMask | None) -> tuple[tuple[float, float], tuple[float, float]]:
    """Image points of the top of the head and of the floor contact between the feet.

    From the mask when it has pixels (the mean column of its top and bottom 5 % of rows), else the
    top and bottom centres of the box.
    """
    if mask is not None and mask.w > 0 and mask.h > 0:
        crop = mask.crop()
        rows = np.nonzero(crop.any(axis=1))[0]
        if len(rows):
            top, bottom = rows[0], rows[-1]
            band = max(1, int(0.05 * (bottom - top + 1)))
            head_x = np.nonzero(crop[top : top + band].any(axis=0))[0].mean()
            foot_x = np.nonzero(crop[bottom - band + 1 : bottom + 1].any(axis=0))[0].mean()
            return (
                (mask.x0 + head_x + 0.5, float(mask.y0 + top)),
                (mask.x0 + foot_x + 0.5, float(mask.y0 + bottom + 1)),
            )
    cx = float(box[0] + box[2]) / 2
    return (cx, float(box[1])), (cx, float(box[3]))
