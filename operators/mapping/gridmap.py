"""The traversability grid: map files (ROS map_server YAML + PGM, PNG), resampling, evidence.

Map files are written whole (:func:`write_atomic`), so they can be rewritten while a run goes on:
a reader, or a power cut, finds the previous map or the new one, never a part of one.

Cell values are those of ``operators.messages.GridMap`` (ROS OccupancyGrid): 0 traversable,
100 untraversable, -1 unknown; row 0 is the lowest y. Images (PGM, PNG) put the highest y on
their first row, as map_server does, so maps open the right way up in any viewer.

:class:`EvidenceGrid` is what mappers accumulate into: per-source evidence for traversable and
untraversable on a grid that grows as observations arrive, rasterised with vectorised numpy so
that a whole run can be re-rasterised after every SLAM pose-graph update.

Example
-------
>>> g = EvidenceGrid(resolution=0.1)
>>> g.add_segments("pfh", [[0.0, 0.0]], [[1.0, 0.0]], width=0.2, kind="traversable")
>>> int((g.to_message("pfh").cells == 0).sum())  # 2 rows x 12 columns
24
"""

from __future__ import annotations

import glob
import math
import os
import tempfile
from collections.abc import Iterable, Sequence
from pathlib import Path

import cv2
import numpy as np
import yaml

from operators.messages import FREE, OCCUPIED, UNKNOWN, GridMap
from runtime import yamlpos
from runtime.errors import TrailflowError
from runtime.problems import DataflowError

# Pixel values map_saver writes (and every map_server reads with the thresholds below).
PIXEL_FREE, PIXEL_OCCUPIED, PIXEL_UNKNOWN = 254, 0, 205
SAVE_OCCUPIED_THRESH, SAVE_FREE_THRESH = 0.65, 0.196
MODES = ("trinary", "scale", "raw")


class MapFormatError(TrailflowError, ValueError):
    """A map file that does not follow the map_server format; the message names file and fault."""


# ---- checks and geometry --------------------------------------------------------------------


def validate(grid: GridMap) -> None:
    """Raise ValueError unless ``grid`` is a well-formed map (operators call it on every input)."""
    cells = np.asarray(grid.cells)
    if cells.ndim != 2:
        raise ValueError(f"map {grid.source!r}: cells must be 2-D, got shape {cells.shape}")
    if not np.issubdtype(cells.dtype, np.integer):
        raise ValueError(f"map {grid.source!r}: cells must be integers, got {cells.dtype}")
    if cells.size and (cells.min() < -1 or cells.max() > 100):
        raise ValueError(f"map {grid.source!r}: cell values must be -1..100")
    if not (math.isfinite(grid.resolution) and grid.resolution > 0):
        raise ValueError(f"map {grid.source!r}: resolution must be > 0, got {grid.resolution}")
    if not (math.isfinite(grid.origin_x) and math.isfinite(grid.origin_y)):
        raise ValueError(f"map {grid.source!r}: origin must be finite")


def cell_centres(grid: GridMap) -> tuple[np.ndarray, np.ndarray]:
    """World x of each column centre (W,) and y of each row centre (H,)."""
    h, w = np.shape(grid.cells)
    xs = grid.origin_x + (np.arange(w) + 0.5) * grid.resolution
    ys = grid.origin_y + (np.arange(h) + 0.5) * grid.resolution
    return xs, ys


def world_to_cell(grid: GridMap, xy: np.ndarray) -> np.ndarray:
    """(N, 2) integer (row, col) of the cells holding world points (may lie outside the grid)."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    col = np.floor((xy[:, 0] - grid.origin_x) / grid.resolution)
    row = np.floor((xy[:, 1] - grid.origin_y) / grid.resolution)
    return np.stack([row, col], axis=1).astype(np.int64)


def cell_to_world(grid: GridMap, rc: np.ndarray) -> np.ndarray:
    """(N, 2) world (x, y) of the centres of (row, col) cells."""
    rc = np.asarray(rc, dtype=np.float64).reshape(-1, 2)
    x = grid.origin_x + (rc[:, 1] + 0.5) * grid.resolution
    y = grid.origin_y + (rc[:, 0] + 0.5) * grid.resolution
    return np.stack([x, y], axis=1)


def resample(grid: GridMap, like: GridMap, like_to_grid: np.ndarray | None = None) -> GridMap:
    """``grid`` on the cells of ``like``: each cell takes the value of the cell under its centre.

    Cells of ``like`` outside ``grid`` become unknown. Nearest-cell lookup keeps the three states
    exact (no blending), so a coarser or shifted map moves walls by at most half a cell of either.
    ``like_to_grid`` (3x3, a rigid motion of the floor) maps ``like``'s xy into ``grid``'s frame
    when the two maps were built in different frames.
    """
    xs, ys = cell_centres(like)
    X, Y = np.meshgrid(xs, ys)
    A = np.eye(3) if like_to_grid is None else np.asarray(like_to_grid, np.float64)
    gx, gy = A[0, 0] * X + A[0, 1] * Y + A[0, 2], A[1, 0] * X + A[1, 1] * Y + A[1, 2]
    cols = np.floor((gx - grid.origin_x) / grid.resolution).astype(np.int64)
    rows = np.floor((gy - grid.origin_y) / grid.resolution).astype(np.int64)
    h, w = np.shape(grid.cells)
    ok = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    out = np.full(X.shape, UNKNOWN, dtype=np.int8)
    out[ok] = np.asarray(grid.cells)[rows[ok], cols[ok]]
    return GridMap(
        source=grid.source,
        resolution=like.resolution,
        origin_x=like.origin_x,
        origin_y=like.origin_y,
        cells=out,
        map_version=grid.map_version,
    )


def same_frame(a: GridMap, b: GridMap) -> bool:
    """True when both maps have the same cells (resolution, origin and shape)."""
    return (
        np.shape(a.cells) == np.shape(b.cells)
        and math.isclose(a.resolution, b.resolution)
        and math.isclose(a.origin_x, b.origin_x, abs_tol=1e-9)
        and math.isclose(a.origin_y, b.origin_y, abs_tol=1e-9)
    )


# ---- images ---------------------------------------------------------------------------------


def to_image(grid: GridMap) -> np.ndarray:
    """Greyscale picture (highest y on row 0) with map_saver's pixel values.

    Values 1..99 (a ``scale``-mode map) follow map_saver: <= 25 free, >= 65 occupied, else unknown.
    """
    cells = np.asarray(grid.cells).astype(np.int16)
    img = np.full(cells.shape, PIXEL_UNKNOWN, dtype=np.uint8)
    img[(cells >= 0) & (cells <= 25)] = PIXEL_FREE
    img[cells >= 65] = PIXEL_OCCUPIED
    return np.ascontiguousarray(img[::-1])


def _pgm_bytes(image: np.ndarray) -> bytes:
    """An 8-bit binary PGM (P5) of ``image``."""
    image = np.ascontiguousarray(image, dtype=np.uint8)
    h, w = image.shape
    return f"P5\n# trailflow map\n{w} {h}\n255\n".encode("ascii") + image.tobytes()


def write_pgm(path: str | Path, image: np.ndarray) -> None:
    """Write an 8-bit binary PGM (P5), atomically."""
    write_atomic(path, _pgm_bytes(image))


# ---- writing files whole --------------------------------------------------------------------


def _new_file(folder: Path, prefix: str, suffix: str, data: bytes) -> Path:
    """A new file with a unique name in ``folder`` holding ``data``, on disk before this returns."""
    fd, name = tempfile.mkstemp(dir=folder, prefix=prefix, suffix=suffix)
    try:
        os.fchmod(fd, 0o644)  # mkstemp makes 0600; map files are for other users' tools too
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    except BaseException:
        Path(name).unlink(missing_ok=True)
        raise
    return Path(name)


def _sync_folder(folder: Path) -> None:
    """Make the renames in ``folder`` last through a power cut."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: str | Path, data: bytes) -> None:
    """Replace ``path`` by ``data`` in one step: readers see the old file or the new one, whole.

    The bytes go to a hidden file in the same folder (``.NAME.XXXXXXXX.tmp``), reach the disk,
    and that file is renamed over ``path``; a failure leaves ``path`` as it was. Temporary files
    of ``path`` that a killed writer left behind are removed (one writer per file).
    """
    path = Path(path)
    tmp = _new_file(path.parent, f".{path.name}.", ".tmp", data)
    try:
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _sync_folder(path.parent)
    _remove(path.parent.glob(f".{glob.escape(path.name)}.*.tmp"))


def _remove(paths: Iterable[Path]) -> None:
    for stale in paths:
        stale.unlink(missing_ok=True)


def _pgm_tokens(data: bytes, path: Path, count: int) -> tuple[list[bytes], int]:
    """The first ``count`` header tokens (comments skipped) and the offset just after them."""
    tokens: list[bytes] = []
    i, n = 0, len(data)
    while len(tokens) < count:
        while i < n and data[i : i + 1].isspace():
            i += 1
        if i < n and data[i : i + 1] == b"#":
            while i < n and data[i : i + 1] not in (b"\n", b"\r"):
                i += 1
            continue
        if i >= n:
            raise MapFormatError(f"{path}: PGM header ends early (need magic, width, height, maxval)")
        j = i
        while j < n and not data[j : j + 1].isspace() and data[j : j + 1] != b"#":
            j += 1
        tokens.append(data[i:j])
        i = j
    return tokens, i


def read_pgm(path: str | Path) -> np.ndarray:
    """An 8-bit greyscale image from a P5 (binary) or P2 (ASCII) PGM, values scaled to 0..255."""
    path = Path(path)
    data = path.read_bytes()
    magic = data[:2]
    if magic not in (b"P5", b"P2"):
        raise MapFormatError(f"{path}: not a PGM image (magic {magic!r}, expected P5 or P2)")
    tokens, off = _pgm_tokens(data, path, 4)
    try:
        w, h, maxval = (int(t) for t in tokens[1:])
    except ValueError:
        raise MapFormatError(
            f"{path}: bad PGM header {b' '.join(tokens)!r}: width, height and maxval must be integers"
        ) from None
    if w <= 0 or h <= 0 or not 0 < maxval < 65536:
        raise MapFormatError(f"{path}: bad PGM header: width {w}, height {h}, maxval {maxval}")
    if magic == b"P2":
        values = data[off:].split()
        if len(values) != w * h:
            raise MapFormatError(
                f"{path}: size mismatch: header says {w}x{h} = {w * h} pixels, file holds {len(values)}"
            )
        pix = np.array([int(v) for v in values], dtype=np.float64)
    else:
        body = data[off + 1 :]  # exactly one whitespace byte after maxval
        size = 1 if maxval < 256 else 2
        if len(body) != w * h * size:
            raise MapFormatError(
                f"{path}: size mismatch: header says {w}x{h} pixels of {size} byte(s) "
                f"= {w * h * size} bytes, file holds {len(body)}"
            )
        pix = np.frombuffer(body, dtype=np.uint8 if size == 1 else ">u2").astype(np.float64)
    if pix.max(initial=0) > maxval:
        raise MapFormatError(f"{path}: pixel values exceed maxval {maxval}")
    return np.rint(pix.reshape(h, w) * (255.0 / maxval)).astype(np.uint8)


def _read_image(path: Path) -> np.ndarray:
    """Greyscale or (H, W, C) image, channel order irrelevant: map_server averages channels."""
    if not path.is_file():
        raise MapFormatError(f"map image {path} does not exist")
    if path.suffix.lower() == ".pgm":
        return read_pgm(path)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise MapFormatError(f"{path}: cannot decode this image")
    if img.dtype == np.uint16:
        img = np.rint(img / 257.0).astype(np.uint8)
    return img


def _cells_from_image(img: np.ndarray, mode: str, negate: bool, occ_th: float, free_th: float) -> np.ndarray:
    """map_server's per-pixel rule (row order still the image's)."""
    img = img.astype(np.float64)
    if img.ndim == 2:
        avg, alpha = img, np.full(img.shape, 255.0)
    else:
        has_alpha = img.shape[2] in (2, 4)
        alpha = img[..., -1] if has_alpha else np.full(img.shape[:2], 255.0)
        # map_server averages every channel in trinary mode, all but alpha otherwise
        avg = img.mean(axis=2) if mode == "trinary" or not has_alpha else img[..., :-1].mean(axis=2)
    if negate:
        avg = 255.0 - avg
    if mode == "raw":
        raw = np.rint(avg).astype(np.int16)
        return np.where(raw > 100, UNKNOWN, raw).astype(np.int8)
    occ = (255.0 - avg) / 255.0
    cells = np.full(occ.shape, UNKNOWN, dtype=np.int8)
    cells[occ < free_th] = FREE
    if mode == "scale":
        mid = (occ >= free_th) & (occ <= occ_th) & (alpha >= 1.0)
        ratio = (occ[mid] - free_th) / max(occ_th - free_th, 1e-12)
        cells[mid] = np.rint(1 + 98 * ratio).astype(np.int8)
    cells[occ > occ_th] = OCCUPIED
    return cells


# ---- map_server YAML ------------------------------------------------------------------------


def _number(meta: dict, key: str, path: Path, default: float | None = None) -> float:
    value = meta.get(key, default)
    if value is None:
        raise MapFormatError(f"{path}: missing {key!r}")
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise MapFormatError(f"{path}: {key!r} must be a number, got {value!r}")
    return float(value)


def load_map_server(yaml_path: str | Path, source: str | None = None) -> GridMap:
    """Read a ROS map_server map (YAML + image), honouring mode, negate and both thresholds.

    ``source`` names the map (default: the YAML file's stem). Origins with a non-zero yaw are
    refused: trailflow maps are axis-aligned with the world frame.
    """
    path = Path(yaml_path)
    if not path.is_file():
        raise MapFormatError(f"map file {path} does not exist")
    try:  # a user's file: refused, not loaded, when oversized, binary or an alias bomb
        meta = yamlpos.load(yamlpos.read_text(path), str(path)).data
    except DataflowError as exc:
        raise MapFormatError(f"map {exc}") from None
    if not isinstance(meta, dict):
        raise MapFormatError(f"{path}: expected a YAML mapping with image, resolution, origin")
    image = meta.get("image")
    if not isinstance(image, str) or not image:
        raise MapFormatError(f"{path}: missing 'image' (the map picture, relative to the YAML)")
    resolution = _number(meta, "resolution", path)
    if resolution <= 0:
        raise MapFormatError(f"{path}: 'resolution' must be > 0, got {resolution}")
    origin = meta.get("origin")
    if (
        not isinstance(origin, list)
        or len(origin) not in (2, 3)
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in origin)
    ):
        raise MapFormatError(f"{path}: 'origin' must be [x, y, yaw], got {origin!r}")
    if len(origin) == 3 and abs(origin[2]) > 1e-9:
        raise MapFormatError(
            f"{path}: origin yaw {origin[2]} rad is not supported; rotate the image "
            f"so the map is axis-aligned and set yaw to 0"
        )
    negate = meta.get("negate", 0)
    if negate not in (0, 1) and not isinstance(negate, bool):
        raise MapFormatError(f"{path}: 'negate' must be 0 or 1, got {negate!r}")
    occ_th = _number(meta, "occupied_thresh", path, 0.65)
    free_th = _number(meta, "free_thresh", path, SAVE_FREE_THRESH)
    if not 0.0 <= free_th <= occ_th <= 1.0:
        raise MapFormatError(f"{path}: need 0 <= free_thresh ({free_th}) <= occupied_thresh ({occ_th}) <= 1")
    mode = meta.get("mode", "trinary")
    if mode not in MODES:
        raise MapFormatError(f"{path}: 'mode' must be one of {', '.join(MODES)}, got {mode!r}")
    img_path = Path(image) if Path(image).is_absolute() else path.parent / image
    img = _read_image(img_path)
    cells = _cells_from_image(img, mode, bool(negate), occ_th, free_th)
    return GridMap(
        source=source or path.stem,
        resolution=resolution,
        origin_x=float(origin[0]),
        origin_y=float(origin[1]),
        cells=np.ascontiguousarray(cells[::-1]),
        surveyed=_surveyed(meta, path),
    )


def _surveyed(meta: dict, path: Path) -> np.ndarray:
    """trailflow's ``surveyed`` key (other map_server readers ignore it): the observer's area, (K, 2) xy."""
    value = meta.get("surveyed", [])
    try:
        xy = np.asarray(value, np.float64).reshape(-1, 2)
    except (TypeError, ValueError):
        xy = None
    if xy is None or not np.isfinite(xy).all():
        raise MapFormatError(f"{path}: 'surveyed' must be a list of [x, y] points, got {value!r}")
    return xy


def hull_of(points: np.ndarray) -> np.ndarray:
    """The convex hull (K, 2) of world points (N, 2), counter-clockwise."""
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    if len(pts) < 3 or not np.isfinite(pts).all():
        raise ValueError(f"a region needs at least 3 finite points, got {len(pts)}")
    return cv2.convexHull(pts.astype(np.float32)).reshape(-1, 2).astype(np.float64)


def surveyed_hull(grid: GridMap) -> np.ndarray:
    """The convex hull (K, 2) of the finite points of ``grid.surveyed``; (0, 2) with fewer than 3."""
    xy = np.asarray(grid.surveyed, np.float64).reshape(-1, 2)
    xy = xy[np.isfinite(xy).all(1)]
    return hull_of(xy) if len(xy) >= 3 else np.zeros((0, 2))


def save_map_server(grid: GridMap, yaml_path: str | Path) -> None:
    """Write ``grid`` as map_saver does: ``NAME.yaml`` and ``NAME.pgm`` beside it (trinary).

    It may replace a map that readers open at any moment, and a crash may stop it at any step:
    every file is replaced whole, and the YAML on disk always describes the image it names. So
    the new image is first written under a fresh name and the YAML pointed at it; only then is
    ``NAME.pgm`` replaced (no YAML names it at that moment) and the YAML pointed back at it.
    What a save cut short left behind goes with the next one.
    """
    validate(grid)
    path = Path(yaml_path)
    pgm = path.with_suffix(".pgm")
    image = _pgm_bytes(to_image(grid))
    staged = _new_file(path.parent, f".{pgm.stem}.staged-", ".pgm", image)
    try:
        write_atomic(path, _map_yaml(grid, staged.name))
    except BaseException:
        if _image_named_by(path) != staged.name:  # the YAML may name it already (only syncing failed)
            staged.unlink(missing_ok=True)
        raise
    write_atomic(pgm, image)
    write_atomic(path, _map_yaml(grid, pgm.name))
    _remove(path.parent.glob(f".{glob.escape(pgm.stem)}.staged-*.pgm"))  # this one, and a killed save's


def _image_named_by(yaml_path: Path) -> str | None:
    """The ``image`` a map_server YAML names, None if it names none."""
    try:
        meta = yaml.safe_load(yaml_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError):
        return None
    return meta.get("image") if isinstance(meta, dict) else None


def _map_yaml(grid: GridMap, image: str) -> bytes:
    """The map_server YAML of ``grid`` with its picture in the file ``image`` beside it."""
    meta = {
        "image": image,
        "mode": "trinary",
        "resolution": float(grid.resolution),
        "origin": [float(grid.origin_x), float(grid.origin_y), 0.0],
        "negate": 0,
        "occupied_thresh": SAVE_OCCUPIED_THRESH,
        "free_thresh": SAVE_FREE_THRESH,
    }
    hull = surveyed_hull(grid)  # all a map user needs of the surveyed area (see operators.evaluate)
    if len(hull):
        meta["surveyed"] = [[round(float(x), 3), round(float(y), 3)] for x, y in hull]
    return yaml.safe_dump(meta, sort_keys=False, default_flow_style=None).encode("utf-8")


# ---- evidence -------------------------------------------------------------------------------

KINDS = ("traversable", "untraversable")


class EvidenceGrid:
    """Per-source evidence for traversable / untraversable on a growing floor grid.

    Every layer (``"sfm"``, ``"pfh"``, ...) holds two float32 arrays of accumulated weights. Cells
    are fixed in the world (cell ``(j, i)`` covers ``[i*res, (i+1)*res) x [j*res, (j+1)*res)``),
    so layers always align and growing never moves a cell. A cell is untraversable when its
    untraversable evidence reaches ``occupied_min`` and is at least its traversable evidence,
    traversable when its traversable evidence reaches ``free_min`` and exceeds the other, else
    unknown. Shapes reaching farther than ``limit_m`` from the world origin (a lost SLAM, a NaN),
    or out of ``bounds`` (xmin, ymin, xmax, ymax), are dropped and counted in :attr:`dropped`
    instead of allocating a huge grid.
    """

    def __init__(
        self,
        resolution: float = 0.1,
        *,
        free_min: float = 1.0,
        occupied_min: float = 1.0,
        limit_m: float = 200.0,
        margin_cells: int = 16,
        bounds: tuple[float, float, float, float] | None = None,
    ):
        if not resolution > 0:
            raise ValueError(f"resolution must be > 0, got {resolution}")
        if not (free_min > 0 and occupied_min > 0):
            raise ValueError("free_min and occupied_min must be > 0")
        self.resolution = float(resolution)
        self.free_min, self.occupied_min = float(free_min), float(occupied_min)
        self.limit_m = float(limit_m)
        self._lo, self._hi = np.full(2, -self.limit_m), np.full(2, self.limit_m)  # the world box kept
        if bounds is not None:
            self._lo, self._hi = np.maximum(bounds[:2], self._lo), np.minimum(bounds[2:], self._hi)
        self.margin = int(margin_cells)
        self.row0 = self.col0 = 0  # world cell index of array cell (0, 0)
        self.shape = (0, 0)
        self.layers: dict[str, np.ndarray] = {}  # name -> (2, H, W) float32 [traversable, untraversable]
        self.dropped = 0

    @property
    def origin_x(self) -> float:
        return round(self.col0 * self.resolution, 12)

    @property
    def origin_y(self) -> float:
        return round(self.row0 * self.resolution, 12)

    # ---- extent ----
    def include(self, xmin: float, ymin: float, xmax: float, ymax: float) -> None:
        """Grow the grid (never shrink) so that it covers this world rectangle."""
        res = self.resolution
        (xmin, ymin), (xmax, ymax) = np.maximum([xmin, ymin], self._lo), np.minimum([xmax, ymax], self._hi)
        if xmin <= xmax and ymin <= ymax:
            self._grow(math.floor(ymin / res), math.floor(xmin / res), math.floor(ymax / res), math.floor(xmax / res))

    def _grow(self, rmin: int, cmin: int, rmax: int, cmax: int) -> None:
        h, w = self.shape
        if h and w and rmin >= self.row0 and cmin >= self.col0 and rmax < self.row0 + h and cmax < self.col0 + w:
            return
        if h and w:
            rmin, cmin = min(rmin, self.row0), min(cmin, self.col0)
            rmax, cmax = max(rmax, self.row0 + h - 1), max(cmax, self.col0 + w - 1)
        lim = int(math.ceil(self.limit_m / self.resolution))
        rmin, cmin = max(rmin - self.margin, -lim), max(cmin - self.margin, -lim)
        rmax, cmax = min(rmax + self.margin, lim), min(cmax + self.margin, lim)
        new_h, new_w = rmax - rmin + 1, cmax - cmin + 1
        for name, arr in self.layers.items():
            out = np.zeros((2, new_h, new_w), np.float32)
            out[:, self.row0 - rmin : self.row0 - rmin + h, self.col0 - cmin : self.col0 - cmin + w] = arr
            self.layers[name] = out
        self.row0, self.col0, self.shape = rmin, cmin, (new_h, new_w)

    def _layer(self, name: str) -> np.ndarray:
        if name not in self.layers:
            self.layers[name] = np.zeros((2, *self.shape), np.float32)
        return self.layers[name]

    # ---- rasterisation ----
    @staticmethod
    def _check_kind(kind: str) -> None:
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")

    def _accumulate(self, layer: str, kind: str, rows: np.ndarray, cols: np.ndarray, weights: np.ndarray) -> None:
        """Add ``weights`` at world cells (rows, cols); the grid has been grown to hold them."""
        arr = self._layer(layer)
        if len(rows) == 0:
            return
        h, w = self.shape
        flat = (rows - self.row0) * w + (cols - self.col0)
        target = arr[KINDS.index(kind)].reshape(-1)  # a view: the layer is contiguous
        if len(flat) * 8 < h * w:  # few cells of a large grid: skip the full-size histogram
            np.add.at(target, flat, weights.astype(np.float32))
        else:
            target += np.bincount(flat, weights=weights, minlength=h * w).astype(np.float32)

    def _keep(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Which shapes (world bounding boxes lo..hi, (N, 2)) are finite and within the bounds."""
        ok = np.isfinite(lo).all(1) & np.isfinite(hi).all(1)
        ok &= (lo >= self._lo).all(1) & (hi <= self._hi).all(1)
        self.dropped += int((~ok).sum())
        if ok.any():
            res = self.resolution
            self._grow(
                int(np.floor(lo[ok, 1].min() / res)),
                int(np.floor(lo[ok, 0].min() / res)),
                int(np.floor(hi[ok, 1].max() / res)),
                int(np.floor(hi[ok, 0].max() / res)),
            )
        return ok

    @staticmethod
    def _weights(weight: float | np.ndarray, n: int) -> np.ndarray:
        return np.broadcast_to(np.asarray(weight, dtype=np.float64), (n,))

    def add_points(self, layer: str, xy: np.ndarray, kind: str, weight: float | np.ndarray = 1.0) -> None:
        """Add evidence to the cell holding each (N, 2) world point."""
        self._check_kind(kind)
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        wts = self._weights(weight, len(xy))
        ok = self._keep(xy, xy)
        cells = np.floor(xy[ok] / self.resolution).astype(np.int64)
        self._accumulate(layer, kind, cells[:, 1], cells[:, 0], wts[ok])

    def add_discs(
        self, layer: str, centres: np.ndarray, radius: float | np.ndarray, kind: str, weight: float | np.ndarray = 1.0
    ) -> None:
        """Add evidence once to every cell whose centre lies within ``radius`` of each centre.

        The cell holding the centre always counts, so small discs never vanish.
        """
        centres = np.asarray(centres, dtype=np.float64).reshape(-1, 2)
        self.add_segments(layer, centres, centres, 2 * np.asarray(radius, dtype=np.float64), kind, weight)

    def add_polyline(
        self, layer: str, xy: np.ndarray, width: float, kind: str, weight: float | np.ndarray = 1.0
    ) -> None:
        """Add evidence along a polyline (N, 2); shared vertices count once per segment."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if len(xy) == 1:
            self.add_discs(layer, xy, width / 2, kind, weight)
        elif len(xy) > 1:
            self.add_segments(layer, xy[:-1], xy[1:], width, kind, weight)

    def add_segments(
        self,
        layer: str,
        a: np.ndarray,
        b: np.ndarray,
        width: float | np.ndarray,
        kind: str,
        weight: float | np.ndarray = 1.0,
    ) -> None:
        """Add evidence once to every cell whose centre is within ``width / 2`` of segment a-b.

        Widths under one cell count as one cell, so thin segments stay 8-connected lines; the
        cells holding the end points always count. Exact and loop-free: each segment is cut
        into per-row spans of its capsule, which are then expanded to cells.
        """
        self._check_kind(kind)
        a = np.asarray(a, dtype=np.float64).reshape(-1, 2)
        b = np.asarray(b, dtype=np.float64).reshape(-1, 2)
        if a.shape != b.shape:
            raise ValueError(f"segment ends differ in shape: {a.shape} vs {b.shape}")
        n = len(a)
        res = self.resolution
        rho = np.maximum(np.broadcast_to(np.asarray(width, dtype=np.float64), (n,)) / 2, res / 2)
        wts = self._weights(weight, n)
        ok = self._keep(np.minimum(a, b) - rho[:, None], np.maximum(a, b) + rho[:, None])
        rows, cols, seg = _capsule_cells(a[ok] / res, b[ok] / res, rho[ok] / res)
        self._accumulate(layer, kind, rows, cols, wts[ok][seg])

    def least(self, layer: str, a: np.ndarray, b: np.ndarray, width: float, kind: str = "traversable") -> float:
        """The smallest ``kind`` evidence of ``layer`` over the cells segment a-b would add to
        (as :meth:`add_segments` counts them); 0 if any lies outside the grid."""
        self._check_kind(kind)
        a = np.asarray(a, dtype=np.float64).reshape(1, 2)
        b = np.asarray(b, dtype=np.float64).reshape(1, 2)
        if layer not in self.layers or not (np.isfinite(a).all() and np.isfinite(b).all()):
            return 0.0
        res = self.resolution
        rows, cols, _ = _capsule_cells(a / res, b / res, np.array([max(width / 2, res / 2) / res]))
        r, c = rows - self.row0, cols - self.col0
        h, w = self.shape
        if ((r < 0) | (r >= h) | (c < 0) | (c >= w)).any():
            return 0.0
        return float(self.layers[layer][KINDS.index(kind)][r, c].min())

    def clear(self, layer: str | None = None) -> None:
        """Forget the evidence of one layer (or all), keeping the extent: before re-rasterising."""
        for name in [layer] if layer is not None else list(self.layers):
            if name in self.layers:
                self.layers[name][:] = 0.0

    # ---- states ----
    def evidence(
        self, layers: Sequence[str] | None = None, weights: dict[str, float] | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Summed (traversable, untraversable) evidence over ``layers`` (default all), optionally weighted."""
        names = list(self.layers) if layers is None else list(layers)
        free = np.zeros(self.shape, np.float32)
        occ = np.zeros(self.shape, np.float32)
        for name in names:
            if name in self.layers:
                k = 1.0 if weights is None else float(weights.get(name, 1.0))
                free += k * self.layers[name][0]
                occ += k * self.layers[name][1]
        return free, occ

    def states(self, layers: Sequence[str] | None = None, weights: dict[str, float] | None = None) -> np.ndarray:
        """int8 cells (0 / 100 / -1) derived from the evidence with the grid's thresholds."""
        free, occ = self.evidence(layers, weights)
        cells = np.full(self.shape, UNKNOWN, np.int8)
        cells[(free >= self.free_min) & (free > occ)] = FREE
        cells[(occ >= self.occupied_min) & (occ >= free)] = OCCUPIED
        return cells

    def to_message(
        self,
        source: str,
        layers: Sequence[str] | None = None,
        weights: dict[str, float] | None = None,
        map_version: int = 0,
    ) -> GridMap:
        """The map of one layer (``layers`` default: ``[source]`` if it is a layer, else all)."""
        if layers is None:
            layers = [source] if source in self.layers else None
        return GridMap(
            source=source,
            resolution=self.resolution,
            origin_x=self.origin_x,
            origin_y=self.origin_y,
            cells=self.states(layers, weights),
            map_version=map_version,
        )


def _solve_linear(
    coef: np.ndarray, const: np.ndarray, lo: float | np.ndarray, hi: float | np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Interval of x with ``lo <= coef*x + const <= hi`` (empty as lo > hi)."""
    flat = np.abs(coef) < 1e-12
    safe = np.where(flat, 1.0, coef)
    x1, x2 = (lo - const) / safe, (hi - const) / safe
    left, right = np.minimum(x1, x2), np.maximum(x1, x2)
    inside = (const >= lo) & (const <= hi)
    left = np.where(flat, np.where(inside, -np.inf, np.inf), left)
    right = np.where(flat, np.where(inside, np.inf, -np.inf), right)
    return left, right


def _capsule_cells(a: np.ndarray, b: np.ndarray, rho: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World (row, col, segment) of the cells whose centres lie in each capsule, in cell units.

    A capsule is convex, so its cut by a row's centre line is one interval: the hull of the cuts
    of its two end discs and of its rectangle. Requires ``rho >= 0.5`` (each row of the span then
    meets the capsule and the end cells are adjacent to their row's interval).
    """
    ymin, ymax = np.minimum(a[:, 1], b[:, 1]), np.maximum(a[:, 1], b[:, 1])
    rlo = np.ceil(ymin - rho - 0.5).astype(np.int64)
    rhi = np.floor(ymax + rho - 0.5).astype(np.int64)
    nrows = rhi - rlo + 1
    seg = np.repeat(np.arange(len(a)), nrows)
    row = np.repeat(rlo, nrows) + _ramp(nrows)
    yc = row + 0.5
    ax, ay, bx, by, r = a[seg, 0], a[seg, 1], b[seg, 0], b[seg, 1], rho[seg]
    lo = np.full(len(seg), np.inf)
    hi = np.full(len(seg), -np.inf)
    for ex, ey in ((ax, ay), (bx, by)):
        h2 = r * r - (yc - ey) ** 2
        half = np.sqrt(np.maximum(h2, 0.0))
        hit = h2 >= 0
        lo = np.where(hit, np.minimum(lo, ex - half), lo)
        hi = np.where(hit, np.maximum(hi, ex + half), hi)
    length = np.hypot(bx - ax, by - ay)
    has_len = length > 1e-12
    safe = np.where(has_len, length, 1.0)
    tx, ty = np.where(has_len, (bx - ax) / safe, 0.0), np.where(has_len, (by - ay) / safe, 0.0)
    # |(P - A) . n| <= r with n = (-ty, tx), and 0 <= (P - A) . t <= length, for P = (x, yc)
    l1, h1 = _solve_linear(-ty, ax * ty + (yc - ay) * tx, -r, r)
    l2, h2_ = _solve_linear(tx, -ax * tx + (yc - ay) * ty, 0.0, length)
    sl, sh = np.maximum(l1, l2), np.minimum(h1, h2_)
    strip = has_len & (sl <= sh)
    lo = np.where(strip, np.minimum(lo, sl), lo)
    hi = np.where(strip, np.maximum(hi, sh), hi)
    clo = np.ceil(lo - 0.5)
    chi = np.floor(hi - 0.5)
    # the cell holding each end point always counts (its row's interval reaches it)
    for ex, ey in ((ax, ay), (bx, by)):
        own = row == np.floor(ey)
        ecol = np.floor(ex)
        clo = np.where(own, np.minimum(clo, ecol), clo)
        chi = np.where(own, np.maximum(chi, ecol), chi)
    empty = ~(clo <= chi)
    ncols = np.where(empty, 0, chi - clo + 1).astype(np.int64)
    cseg = np.repeat(seg, ncols)
    crow = np.repeat(row, ncols)
    ccol = np.repeat(np.where(empty, 0, clo).astype(np.int64), ncols) + _ramp(ncols)
    return crow, ccol, cseg


def _ramp(counts: np.ndarray) -> np.ndarray:
    """``concatenate([arange(c) for c in counts])`` without the loop."""
    total = int(counts.sum())
    starts = np.repeat(np.cumsum(counts) - counts, counts)
    return np.arange(total, dtype=np.int64) - starts
