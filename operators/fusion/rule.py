"""The fusion rule: per-source evidence in log-odds, obstacle completion bounded by free space.

Each source gives evidence per cell: SfM obstacle points, PfH trail passes, HO3 pair segments
(each weighted by how sharply it places the person: 1 / its length in metres, at most 1). They
are weighted by the source's reliability and summed as log-odds; both sides saturate (a hundred
frames of one standing person are not a hundred independent observations):

    L = w_sfm min(n_sfm, cap) - min(w_pfh n_pfh + w_ho3 n_ho3, free_cap)

With the defaults one SfM point is overruled by people's evidence, two are not: a single point
in a walked corridor is an outlier, a cluster is furniture.

A cell is untraversable when ``L >= threshold``, traversable when ``L <= -threshold``, unknown
otherwise. SfM's points are sparse, so its obstacles are completed by a morphological closing
(gaps up to SfM's ``close_m``), but a completed cell stays open where people's evidence says it
is floor (``w_pfh n_pfh + w_ho3 n_ho3 >= threshold``): closing fills what nobody walked through.

Why not the paper's intersection of PfH and HO3: an intersection can only lose evidence (a
floor cell seen by one module is dropped), and it says nothing about SfM's false and missing
obstacles. Summed log-odds keep every source's evidence and let a strong source overrule a weak
one cell by cell; the weights say how much one observation of each source is worth (SfM points
are triangulated from several views; PfH places a foot to within a few tens of centimetres;
HO3 only says the person was somewhere on a segment).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from operators.messages import FREE, OCCUPIED, UNKNOWN
from operators.sfm import close_cells


@dataclass
class FusionRule:
    sfm_weight: float = 1.0
    pfh_weight: float = 0.7
    ho3_weight: float = 0.35
    cap: float = 3.0
    free_cap: float = 1.5
    threshold: float = 0.5

    def check(self) -> None:
        if min(self.sfm_weight, self.pfh_weight, self.ho3_weight) < 0 or min(self.cap, self.free_cap) <= 0 \
                or self.threshold <= 0:
            raise ValueError("fusion weights must be >= 0; cap, free_cap and threshold > 0")


def fuse(sfm: np.ndarray | None, pfh: np.ndarray | None, ho3: np.ndarray | None, rule: FusionRule,
         min_points: int = 1, close_m: float = 0.0, resolution: float = 0.1) -> np.ndarray:
    """int8 cells (0 / 100 / -1) from per-cell counts of each source (None: source absent)."""
    shape = next(a.shape for a in (sfm, pfh, ho3) if a is not None)
    zero = np.zeros(shape, np.float32)
    n_sfm = zero if sfm is None else np.where(sfm >= min_points, sfm, 0.0)
    occ = rule.sfm_weight * np.minimum(n_sfm, rule.cap)
    free = zero.copy()
    if pfh is not None:
        free += rule.pfh_weight * pfh
    if ho3 is not None:
        free += rule.ho3_weight * ho3
    free = np.minimum(free, rule.free_cap)
    L = occ - free
    occupied = L >= rule.threshold
    completed = close_cells(occupied, close_m, resolution) & ~occupied & (free < rule.threshold)
    occupied |= completed
    cells = np.full(shape, UNKNOWN, np.int8)
    cells[(L <= -rule.threshold) & ~occupied] = FREE
    cells[occupied] = OCCUPIED
    return cells
