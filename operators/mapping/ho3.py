"""``Ho3Mapper``: human–object occlusion ordering — between which map points did a person pass?

For each confirmed person with a mask, the SLAM map points projected into (and just below) the
box are sorted out:

- **in front**: tracked in this frame (SLAM saw the feature) inside the box where the person's
  silhouette is interrupted — on a row the mask does not reach, or below the visible mask — so
  the point hides the person (a table edge in front of the legs);
- **behind**: not tracked in this frame and projecting inside the visible mask: the person hides it;
- **undecided**: the rest (background seen beside the body, untracked points off the mask).

A person with points on both sides stood between them: the tightest pairs (the deepest point in
front with the shallowest point behind, in camera depth) are recorded as map-point id pairs and
the floor between them, at the person's footprint, is traversable. Pairs are ids, so a
pose-graph update only re-rasterises them. Each frame's verdicts are published for display.
"""

from __future__ import annotations

import cv2
import numpy as np

from operators.geometry import project
from operators.mapping.follower import COMMON_PARAMS, SLAM_INPUTS, FramePairer, SlamFollower, camera_model, usable_pose
from operators.mapping.gridmap import EvidenceGrid
from operators.mapping.pfh import free_grid
from operators.mapping.slammap import SlamMap
from operators.messages import (
    BEHIND,
    IN_FRONT,
    UNDECIDED,
    CameraPose,
    GridMap,
    OcclusionVerdict,
    OcclusionVerdicts,
    Tracks,
)
from runtime.operator import Param, Port


class PairStore:
    """Every (front, behind) id pair of a run, once each, with the footprint width and trim it came with."""

    def __init__(self) -> None:
        self.pairs: dict[tuple[int, int], tuple[float, float]] = {}
        self._cache: tuple[np.ndarray, np.ndarray] | None = None

    def add(self, msg: OcclusionVerdicts) -> int:
        pairs = np.asarray(msg.pairs, np.int64).reshape(-1, 2)
        if not (msg.width > 0 and msg.trim_m >= 0):
            raise ValueError(f"HO3 verdicts of frame {msg.frame_index}: need width > 0 and trim_m >= 0")
        before = len(self.pairs)
        for a, b in pairs:
            self.pairs.setdefault((int(a), int(b)), (float(msg.width), float(msg.trim_m)))
        if len(self.pairs) != before:
            self._cache = None
        return len(self.pairs) - before

    def __len__(self) -> int:
        return len(self.pairs)

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        if self._cache is None:
            keys = np.array(list(self.pairs), np.int64).reshape(-1, 2)
            self._cache = (keys, np.array(list(self.pairs.values()), np.float64).reshape(-1, 2))
        return self._cache

    def forget_removed(self, slam: SlamMap) -> None:
        """Drop the pairs with a point SLAM removed: an id the map no longer holds though a later
        one has arrived (SLAM's ids only rise, and its updates come in order); an id newer than
        any the map holds may still be on its way. A looped run's store thus follows SLAM's map."""
        pairs, _ = self.arrays()
        ids = slam.points()[0]
        if not len(pairs) or not len(ids):
            return
        gone = np.zeros(len(pairs), bool)
        for end in (0, 1):
            gone |= ~slam.lookup(pairs[:, end])[1] & (pairs[:, end] <= ids[-1])
        if gone.any():
            for a, b in pairs[gone].tolist():
                del self.pairs[(a, b)]
            self._cache = None

    def rasterise(self, grid: EvidenceGrid, slam: SlamMap, layer: str = "ho3") -> None:
        """Traversable evidence on the floor segment between each pair's current positions.

        The ends are trimmed (``trim_m`` of the verdicts): the points sit on the objects themselves.
        A pair places the person somewhere on its segment, so each adds 1 / its length (metres,
        at most 1) to the cells it covers: short segments are sharp evidence, long ones weak.
        Pairs with a point SLAM removed are forgotten (``forget_removed``).
        """
        self.forget_removed(slam)
        pairs, extra = self.arrays()
        width, trim = extra[:, 0], extra[:, 1]
        a, ka = slam.lookup(pairs[:, 0])
        b, kb = slam.lookup(pairs[:, 1])
        a, b = a[:, :2], b[:, :2]
        d = b - a
        length = np.linalg.norm(d, axis=1)
        ok = ka & kb & (length > 2 * trim)
        u = d[ok] / length[ok, None]
        t = trim[ok, None]
        sharpness = np.minimum(1.0, 1.0 / np.maximum(length[ok] - 2 * trim[ok], 1e-6))
        grid.add_segments(layer, a[ok] + t * u, b[ok] - t * u, width[ok], "traversable", sharpness)


def classify(
    mask_crop: np.ndarray,
    inner_crop: np.ndarray,
    x0: int,
    y0: int,
    box: np.ndarray,
    uv: np.ndarray,
    tracked: np.ndarray,
) -> np.ndarray:
    """IN_FRONT / BEHIND / UNDECIDED for points at pixels ``uv`` near one person (see module doc).

    ``inner_crop`` is the mask shrunk away from its uncertain edges, for the 'behind' test.
    """
    h, w = mask_crop.shape
    px = np.floor(uv).astype(np.int64)
    r, c = px[:, 1] - y0, px[:, 0] - x0
    inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
    in_mask = np.zeros(len(uv), bool)
    in_mask[inside] = mask_crop[r[inside], c[inside]]
    in_inner = np.zeros(len(uv), bool)
    in_inner[inside] = inner_crop[r[inside], c[inside]]
    rows_hit = mask_crop.any(axis=1)
    bottom = y0 + (np.flatnonzero(rows_hit)[-1] if rows_hit.any() else -1)
    row_ok = (r >= 0) & (r < h)
    gap_row = np.ones(len(uv), bool)  # the silhouette does not reach this row (or it is below the mask)
    gap_row[row_ok] = ~rows_hit[r[row_ok]]
    in_box = (uv[:, 0] >= box[0]) & (uv[:, 0] < box[2]) & (uv[:, 1] >= box[1])
    below = uv[:, 1] > bottom
    states = np.full(len(uv), UNDECIDED, np.int8)
    states[tracked & in_box & (gap_row | below) & ~in_mask] = IN_FRONT
    states[~tracked & in_inner] = BEHIND
    return states


class Ho3Mapper(SlamFollower):
    """Occlusion ordering of people and map points; publishes verdicts + id pairs and its map."""

    INPUTS = {
        "tracks": Port(Tracks, doc="tracked people with masks"),
        "pose": Port(CameraPose, doc="SLAM's pose and the map points it tracked in each frame"),
        **SLAM_INPUTS,
    }
    OUTPUTS = {"grid": GridMap, "verdicts": OcclusionVerdicts}
    PARAMS = {
        **COMMON_PARAMS,
        "hfov_deg": Param(float, 70.0, "horizontal field of view of the camera (intrinsics from the image size)"),
        "footprint": Param(float, 0.4, "width of the floor a person covers, metres", gt=0),
        "below_ratio": Param(
            float,
            0.5,
            "the search region reaches this share of the box height below it "
            "(legs hidden behind a table are outside a visible-pixel box)",
            ge=0,
        ),
        "mask_erode_px": Param(
            int, 2, "shrink masks by this much before testing 'behind' (mask edges are unsure)", ge=0
        ),
        "pairs_per_person": Param(int, 2, "tightest pairs recorded per person and frame", ge=1),
        "min_gap_m": Param(float, 0.3, "a pair's behind point must be this much deeper than its front point", ge=0),
        "max_pair_m": Param(float, 3.0, "pairs farther apart on the floor than this are ignored", gt=0),
        "trim_m": Param(
            float, 0.15, "each end of a pair's segment is trimmed by this (the points are on objects)", ge=0
        ),
    }

    def setup(self) -> None:
        super().setup()
        self.pairer = FramePairer()
        self.store = PairStore()

    def observe(self, port: str, msg) -> bool:
        out = self.verdicts(*msg)
        if out is None:
            return False
        self.send("verdicts", out)
        return self.store.add(out) > 0

    def verdicts(self, tracks: Tracks, pose: CameraPose) -> OcclusionVerdicts | None:
        T = usable_pose(pose)
        ids, pos, _ = self.slam.points()
        if T is None or len(ids) == 0:
            return None
        p = self.params
        K = camera_model(tracks, p.hfov_deg).K
        uv, depth = project(K, T, pos)
        tracked = np.isin(ids, np.asarray(pose.point_ids, np.int64))
        kernel = np.ones((2 * p.mask_erode_px + 1,) * 2, np.uint8) if p.mask_erode_px else None
        humans, pairs, owners = [], [], []
        for tr in tracks.tracks:
            if tr.state != "confirmed" or tr.mask is None or tr.mask.w == 0 or tr.mask.h == 0:
                continue
            box = np.asarray(tr.box, np.float64)
            bottom = box[3] + p.below_ratio * (box[3] - box[1])
            near = (
                (depth > 0.1) & (uv[:, 0] >= box[0]) & (uv[:, 0] < box[2]) & (uv[:, 1] >= box[1]) & (uv[:, 1] < bottom)
            )
            idx = np.flatnonzero(near)
            if len(idx) == 0:
                continue
            crop = tr.mask.crop()
            inner = cv2.erode(crop.astype(np.uint8), kernel).astype(bool) if kernel is not None else crop
            states = classify(crop, inner, tr.mask.x0, tr.mask.y0, box, uv[idx], tracked[idx])
            humans.append(
                OcclusionVerdict(int(tr.track_id), ids[idx].astype(np.int64), states, uv[idx].astype(np.float32))
            )
            for a, b in self._pairs(idx, states, depth, pos):
                pairs.append((int(ids[a]), int(ids[b])))
                owners.append(int(tr.track_id))
        if not humans:
            return None
        return OcclusionVerdicts(
            frame_index=int(tracks.frame_index),
            humans=humans,
            pairs=np.array(pairs, np.int64).reshape(-1, 2),
            pair_tracks=np.array(owners, np.int64),
            width=p.footprint,
            trim_m=p.trim_m,
        )

    def _pairs(self, idx: np.ndarray, states: np.ndarray, depth: np.ndarray, pos: np.ndarray) -> list[tuple[int, int]]:
        """The tightest (front, behind) index pairs: deepest fronts with shallowest behinds."""
        p = self.params
        front = idx[states == IN_FRONT]
        behind = idx[states == BEHIND]
        if len(front) == 0 or len(behind) == 0:
            return []
        front = front[np.argsort(-depth[front])][: p.pairs_per_person]
        behind = behind[np.argsort(depth[behind])][: p.pairs_per_person]
        out = []
        for a, b in zip(front, behind):
            gap = np.linalg.norm(pos[b, :2] - pos[a, :2])
            if depth[b] - depth[a] >= p.min_gap_m and gap <= p.max_pair_m:
                out.append((a, b))
        return out

    def maps(self) -> list[tuple[str, GridMap]]:
        grid = self.grid()
        self.store.rasterise(grid, self.slam)
        return [("grid", free_grid(grid, grid.evidence(["ho3"])[0] > 0, "ho3"))]
