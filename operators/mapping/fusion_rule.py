"""The fusion rule: per-source evidence as log-odds, one cell at a time.

Evidence per cell: SfM obstacle points (after SfM's density thresholds), SfM's floor (floor
points and the robot's own path: SLAM's keyframes), SfM's line of sight (rays from keyframes to
floor points that passed low over the cell), PfH (the number of distinct tracks whose trail
crossed the cell), HO3 pair segments (each weighted by how sharply it places the person: 1 / its
length in metres, at most 1). Each is weighted by how much one observation of that source is
worth (its reliability, as log-odds) and summed, each side saturating (a hundred frames of one
standing person, or a hundred rays from one pass, are not a hundred independent observations):

    seen   = w_path n_floor + min(w_sight n_sight, sight_cap)
    people = min(w_pfh n_pfh + min(w_ho3 n_ho3, ho3_cap), free_cap)
    L      = w_sfm min(n_sfm, cap) - seen - people

A cell is untraversable when ``L >= threshold``, traversable when ``L <= -threshold``, unknown
otherwise. With the defaults one person's trail or HO3's pairs (capped at the threshold) call
empty floor traversable; a single SfM point (an outlier that passed SfM's density test) is
overruled by three people's trails, or two and HO3 pairs; HO3 alone never overrules it (a
pair only says the person was somewhere between two objects, and the far end of its segment
often lies on the far object), and a cell holding two or more points is never overruled.
People's positions are good to a few tens of centimetres, so they may overrule SfM only where
SfM's evidence is small at that scale: a cell whose 5 x 5 neighbourhood (±0.2 m) holds more than
``overrule_max`` points is part of a piece of furniture; people's evidence is ignored on such
cells and inside the footprint they enclose (closed over ``enclose_m``), so a trail brushing a
table neither erases it nor calls its unseen inside floor, while the unknown floor right beside
it (the floor a table hides from the camera) is theirs to claim.

SfM's gaps are closed by SfM's own ``close_m``; where people were observed, ``complete_m`` (if
larger) closes wider gaps in the cells no free evidence claims. It is off by default: on the
tuning scenes (random layouts, seeds 1-4) it closed real passages nobody happened to walk.

A person's body sweeps the floor it walks over up to its height, wider than its feet (PfH's
``footprint``): where ``carve_tracks`` distinct people walked, SfM's points are taken out before
its density test (``carve_tracks`` 0: never). MonoSlam's wrong depths, matches sliding along a
table's front edge parallel to the camera's motion, land in that swept volume; real furniture
is where nobody walked.

Why not the paper's intersection of PfH and HO3: an intersection can only lose evidence (floor
seen by one module is dropped) and does nothing with SfM's false obstacles. Summed log-odds keep
every source's evidence and let agreeing sources overrule a weak one.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from operators.mapping.sfm import SfmRule, close_cells, supported
from operators.messages import FREE, OCCUPIED, UNKNOWN


@dataclass
class FusionRule:
    sfm_weight: float = 1.0
    pfh_weight: float = 0.5
    ho3_weight: float = 0.5
    path_weight: float = 2.0
    cap: float = 3.0
    ho3_cap: float = 0.5
    free_cap: float = 1.5
    threshold: float = 0.5
    complete_m: float = 0.0
    overrule_max: float = 4.0
    sight_weight: float = 0.5
    sight_cap: float = 1.0
    fill_m: float = 0.3
    enclose_m: float = 0.6
    carve_tracks: int = 0


def fuse(
    sfm: tuple[np.ndarray, ...] | None,
    pfh: np.ndarray | None,
    ho3: np.ndarray | None,
    rule: FusionRule,
    sfm_rule: SfmRule | None = None,
    resolution: float = 0.1,
) -> np.ndarray:
    """int8 cells (0 / 100 / -1) from per-cell evidence of each source (None: source absent).

    ``sfm`` is (obstacle points, floor evidence[, sight rays]); ``sfm_rule`` gives SfM's density
    thresholds and closing (default: none).
    """
    shape = next((a[0] if isinstance(a, tuple) else a).shape for a in (sfm, pfh, ho3) if a is not None)
    if 0 in shape:  # no evidence has reached the grid yet
        return np.full(shape, UNKNOWN, np.int8)
    zero = np.zeros(shape, np.float32)
    sfm_rule = sfm_rule or SfmRule(min_support=1, close_m=0.0)
    points = zero if sfm is None else carved(sfm[0], pfh, rule)
    n = supported(points, sfm_rule)
    furniture = cv2.boxFilter(n, -1, (5, 5), normalize=False, borderType=cv2.BORDER_CONSTANT) > rule.overrule_max
    occ = rule.sfm_weight * np.minimum(n, rule.cap)
    people = zero.copy()
    if pfh is not None:
        people += rule.pfh_weight * pfh
    if ho3 is not None:
        people += np.minimum(rule.ho3_weight * ho3, rule.ho3_cap)
    # people are too coarse to overrule furniture or to see into it: not on its points nor inside its
    # footprint (its point cells closed over enclose_m); the unknown floor beside it they may claim
    people[close_cells(furniture & (n > 0), rule.enclose_m, resolution)] = 0.0
    free = np.minimum(people, rule.free_cap)
    if sfm is not None:
        free = free + rule.path_weight * sfm[1]
        if len(sfm) > 2:
            free = free + np.minimum(rule.sight_weight * sfm[2], rule.sight_cap)
    L = occ - free
    occupied = (L >= rule.threshold) | ((n > 0) & furniture)
    reach = max(rule.complete_m, sfm_rule.close_m) if people.any() else sfm_rule.close_m
    occupied |= close_cells(occupied, reach, resolution) & (free < rule.threshold)
    free_cells = (L <= -rule.threshold) & ~occupied
    if rule.fill_m > 0:  # gaps between sparse floor evidence, where nothing was seen standing
        free_cells |= close_cells(free_cells, rule.fill_m, resolution) & ~occupied & (points == 0)
    cells = np.full(shape, UNKNOWN, np.int8)
    cells[free_cells] = FREE
    cells[occupied] = OCCUPIED
    return cells


def carved(points: np.ndarray, pfh: np.ndarray | None, rule: FusionRule) -> np.ndarray:
    """SfM's obstacle points per cell, without those in cells that ``carve_tracks`` people's bodies
    swept through (0: none removed): nothing in the robot's height band stood where a person
    walked, so a point there is a wrong depth (a match sliding along an edge parallel to the
    camera's motion lands in the aisle at the edge's height)."""
    if pfh is None or rule.carve_tracks <= 0:
        return points
    return np.where(pfh >= rule.carve_tracks, 0.0, points).astype(points.dtype)
