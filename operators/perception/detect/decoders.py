"""Output decoders of the common one-stage detector families, and telling them apart.

Every family here predicts a dense set of candidates; a decoder turns the raw output tensors into
boxes in network-input pixels with a person score (the best of the wanted classes), before NMS.

- ``yolox``: one output (1, N, 5+C), N the grid cells of strides 8/16/32, per cell
  ``dx dy log(w) log(h) obj cls...`` (sigmoids applied): ``xy = (p + grid) * s``, ``wh = exp(p) * s``,
  score ``obj * cls``.
- ``yolov8`` (also YOLO11): one output (1, 4+C, N) of ``cx cy w h cls...`` in input pixels,
  class sigmoids applied, no objectness (an explicit family also accepts it transposed, (1, N, 4+C)).
- ``yolov8-seg``: (1, 4+C+M, N) with M mask coefficients, plus prototypes (1, M, H/4, W/4).
- ``fastestdet``: one output (1, 5+C, H/16, W/16): per cell ``obj tx ty tw th cls...``:
  score ``obj^0.6 * cls^0.4``, centre ``(cell + tanh(t)) / grid``, size ``sigmoid(t)``, all relative.

Each family is one class in :data:`REGISTRY`: what input it expects, whether it recognises a
model's output shapes, and how it decodes them. A model is identified by its shapes alone, as
exported models rarely say what they are; ``auto`` tries the families in the registry's order.
Adding a family is one class and one entry.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from functools import lru_cache
from typing import ClassVar

import numpy as np

from runtime.errors import TrailflowError

STRIDES = (8, 16, 32)


class LayoutError(TrailflowError, ValueError):
    """The model's outputs are not a layout of the requested (or any known) family."""


@dataclass(frozen=True)
class Preprocess:
    """How a family's networks expect their input."""

    rgb: bool  # channel order
    scale: float  # pixel multiplier (1/255 or 1)
    center: bool  # letterbox padding centred (else bottom-right)
    stretch: bool = False  # plain resize, aspect not kept


@dataclass(frozen=True)
class Layout:
    """What :func:`identify` learned from the output shapes."""

    family: str
    num_classes: int
    det_output: int = 0  # index of the detection tensor among the outputs
    proto_output: int = -1  # yolov8-seg: index of the prototypes
    num_coeffs: int = 0  # yolov8-seg: mask coefficients per candidate
    transposed: bool = False  # yolov8: (1, N, 4+C) instead of (1, 4+C, N)


@dataclass
class Candidates:
    """Decoded candidates in input pixels, before NMS."""

    boxes: np.ndarray  # (N, 4) float32 xyxy
    scores: np.ndarray  # (N,) float32
    coeffs: np.ndarray | None = None  # (N, M) yolov8-seg mask coefficients


Shapes = list[tuple[int, ...]]


class Family(ABC):
    """One detector family: its input convention, the output layout it recognises, its decoder."""

    name: ClassVar[str]
    preprocess: ClassVar[Preprocess]
    # the network has no input size inside (the grid is made here): it may run on any multiple of 32
    any_input_size: ClassVar[bool] = False

    @abstractmethod
    def expected(self, H: int, W: int) -> str:
        """The layout this family wants for an ``H`` x ``W`` input, for error messages."""

    @abstractmethod
    def identify(self, H: int, W: int, shapes: Shapes, explicit: bool) -> Layout | None:
        """The layout of these output shapes if they are this family's, else None; ``explicit``
        when the user named the family (then shapes that fit several families may be accepted)."""

    @abstractmethod
    def decode(self, layout: Layout, out: np.ndarray, H: int, W: int, cls: np.ndarray, threshold: float) -> Candidates:
        """Candidates of detection tensor ``out`` scoring at least ``threshold`` for a class in ``cls``."""


class Yolox(Family):
    name = "yolox"
    preprocess = Preprocess(rgb=False, scale=1.0, center=False)
    any_input_size = True

    def expected(self, H: int, W: int) -> str:
        return f"one output 1x{grid_cells(H, W)}x(5+C)"

    def identify(self, H: int, W: int, shapes: Shapes, explicit: bool) -> Layout | None:
        if len(shapes) == 1 and _batched(shapes, 3):
            _, rows, k = shapes[0]
            if rows == grid_cells(H, W) and k > 5:
                return Layout(self.name, k - 5)
        return None

    def decode(self, layout: Layout, out: np.ndarray, H: int, W: int, cls: np.ndarray, threshold: float) -> Candidates:
        p = out[0]
        grid, stride = _grid(H, W)
        scores = p[:, 4] * p[:, 5 + cls].max(axis=1)
        keep = scores >= threshold
        p, grid, stride, scores = p[keep], grid[keep], stride[keep], scores[keep]
        boxes = _xywh_to_xyxy((p[:, :2] + grid) * stride, np.exp(np.minimum(p[:, 2:4], 20.0)) * stride)
        return Candidates(boxes, scores)


class Yolov8(Family):
    name = "yolov8"
    preprocess = Preprocess(rgb=True, scale=1 / 255, center=True)

    def expected(self, H: int, W: int) -> str:
        return f"one output 1x(4+C)x{grid_cells(H, W)}"

    def identify(self, H: int, W: int, shapes: Shapes, explicit: bool) -> Layout | None:
        if len(shapes) == 1 and _batched(shapes, 3):
            n = grid_cells(H, W)
            _, a, b = shapes[0]
            if b == n and a > 4:
                return Layout(self.name, a - 4)
            if explicit and a == n and b > 4:
                return Layout(self.name, b - 4, transposed=True)
        return None

    def decode(self, layout: Layout, out: np.ndarray, H: int, W: int, cls: np.ndarray, threshold: float) -> Candidates:
        p, scores = self._kept(layout, out, cls, threshold)
        return Candidates(_xywh_to_xyxy(p[:, :2], p[:, 2:4]), scores)

    @staticmethod
    def _kept(layout: Layout, out: np.ndarray, cls: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
        """Rows (N, 4+C[+M]) scoring at least ``threshold``, and their scores."""
        p = out[0] if layout.transposed else out[0].T
        scores = p[:, 4 + cls].max(axis=1)
        keep = scores >= threshold
        return p[keep], scores[keep]


class Yolov8Seg(Yolov8):
    """YOLOv8 with a segmentation head: the same input and boxes, plus mask coefficients."""

    name = "yolov8-seg"

    def expected(self, H: int, W: int) -> str:
        return f"outputs 1x(4+C+M)x{grid_cells(H, W)} and 1xMx{H // 4}x{W // 4}"

    def identify(self, H: int, W: int, shapes: Shapes, explicit: bool) -> Layout | None:
        three, four = _batched(shapes, 3), _batched(shapes, 4)
        if len(shapes) == 2 and len(three) == 1 and len(four) == 1:
            d, p = three[0], four[0]
            _, k, rows = shapes[d]
            _, m, ph, pw = shapes[p]
            if rows == grid_cells(H, W) and (ph, pw) == (H // 4, W // 4) and k > 4 + m:
                return Layout(self.name, k - 4 - m, det_output=d, proto_output=p, num_coeffs=m)
        return None

    def decode(self, layout: Layout, out: np.ndarray, H: int, W: int, cls: np.ndarray, threshold: float) -> Candidates:
        p, scores = self._kept(layout, out, cls, threshold)
        return Candidates(_xywh_to_xyxy(p[:, :2], p[:, 2:4]), scores, p[:, 4 + layout.num_classes :])


class FastestDet(Family):
    name = "fastestdet"
    preprocess = Preprocess(rgb=False, scale=1 / 255, center=False, stretch=True)

    def expected(self, H: int, W: int) -> str:
        return f"one output 1x(5+C)x{H // 16}x{W // 16}"

    def identify(self, H: int, W: int, shapes: Shapes, explicit: bool) -> Layout | None:
        if len(shapes) == 1 and _batched(shapes, 4):
            _, k, gh, gw = shapes[0]
            if (gh, gw) == (H // 16, W // 16) and k > 5:
                return Layout(self.name, k - 5)
        return None

    def decode(self, layout: Layout, out: np.ndarray, H: int, W: int, cls: np.ndarray, threshold: float) -> Candidates:
        p = out[0]  # (5+C, gh, gw)
        gh, gw = p.shape[1:]
        obj = np.clip(p[0], 0, 1)
        cls_score = np.clip(p[5 + cls].max(axis=0), 0, 1)
        score_map = obj**0.6 * cls_score**0.4
        ys, xs = np.nonzero(score_map >= threshold)
        scores = score_map[ys, xs]
        cx = (xs + np.tanh(p[1, ys, xs])) / gw * W
        cy = (ys + np.tanh(p[2, ys, xs])) / gh * H
        w = 1 / (1 + np.exp(-p[3, ys, xs])) * W
        h = 1 / (1 + np.exp(-p[4, ys, xs])) * H
        return Candidates(_xywh_to_xyxy(np.stack([cx, cy], 1), np.stack([w, h], 1)), scores)


REGISTRY: dict[str, Family] = {f.name: f for f in (Yolox(), Yolov8(), Yolov8Seg(), FastestDet())}
FAMILIES = tuple(REGISTRY)  # ``auto`` tries them in this order: a (1, N, 4+C) YOLOv8 output also fits YOLOX


def grid_cells(input_h: int, input_w: int, strides: tuple[int, ...] = STRIDES) -> int:
    return sum((input_h // s) * (input_w // s) for s in strides)


def _batched(shapes: Shapes, rank: int) -> list[int]:
    """Indices of the outputs of this rank with a batch of one."""
    return [i for i, s in enumerate(shapes) if len(s) == rank and s[0] == 1]


def _describe(shapes: Shapes) -> str:
    return ", ".join("x".join(map(str, s)) for s in shapes)


def identify(family: str, input_hw: tuple[int, int], shapes: Shapes) -> Layout:
    """The layout of a model with these (actual) output shapes; ``family`` may be ``auto``.

    Raises :class:`LayoutError` naming each family tried and the layout it expects, when the
    shapes fit none.
    """
    H, W = input_hw
    if family != "auto" and family not in REGISTRY:
        raise LayoutError(f"unknown family {family!r}; known: auto, {', '.join(FAMILIES)}")
    tried = list(REGISTRY.values()) if family == "auto" else [REGISTRY[family]]
    for fam in tried:
        layout = fam.identify(H, W, shapes, explicit=family != "auto")
        if layout is not None:
            return layout
    want = "; ".join(f"{f.name}: {f.expected(H, W)}" for f in tried)
    raise LayoutError(f"cannot decode outputs {_describe(shapes)} for input {H}x{W} (family {family}); expected {want}")


@lru_cache(maxsize=8)
def _grid(input_h: int, input_w: int) -> tuple[np.ndarray, np.ndarray]:
    """Cell coordinates (N, 2) and strides (N, 1) in YOLOX/YOLOv8 output order (read-only: shared)."""
    cells, strides = [], []
    for s in STRIDES:
        ys, xs = np.meshgrid(np.arange(input_h // s), np.arange(input_w // s), indexing="ij")
        cells.append(np.stack([xs, ys], -1).reshape(-1, 2))
        strides.append(np.full((cells[-1].shape[0], 1), s))
    grid, stride = np.concatenate(cells).astype(np.float32), np.concatenate(strides).astype(np.float32)
    grid.flags.writeable = stride.flags.writeable = False
    return grid, stride


def _xywh_to_xyxy(c: np.ndarray, wh: np.ndarray) -> np.ndarray:
    return np.concatenate([c - wh / 2, c + wh / 2], axis=1).astype(np.float32)


def decode(
    layout: Layout,
    outputs: list[np.ndarray],
    input_hw: tuple[int, int],
    classes: tuple[int, ...],
    score_threshold: float,
) -> Candidates:
    """Candidates scoring at least ``score_threshold`` for any class in ``classes``."""
    family = REGISTRY.get(layout.family)
    if family is None:
        raise LayoutError(f"unknown family {layout.family!r}")
    H, W = input_hw
    cls = np.asarray(classes, dtype=np.intp)
    out = np.asarray(outputs[layout.det_output], dtype=np.float32)
    c = family.decode(layout, out, H, W, cls, score_threshold)
    return Candidates(c.boxes.reshape(-1, 4), np.asarray(c.scores, np.float32).reshape(-1), c.coeffs)
