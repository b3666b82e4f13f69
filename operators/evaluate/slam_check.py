"""Did SLAM's trajectory hold? Maps placed by a broken trajectory measure SLAM's failure, not the mappers'.

Checked on what ``align: trajectory`` already has, SLAM's keyframes matched to the true camera
poses of the same frames. SLAM broke when any of these holds (docs/map_quality.md, "When SLAM broke"):

- fewer than ``MIN_PAIRS`` keyframes matched a true pose: there is no trajectory to align;
- tracking was lost for most of the run: keyframes cover less than ``MIN_TRACKED`` of the run's
  frames, a gap of more than ``MAX_GAP_S`` between keyframes (or before the first, after the last)
  counting as lost;
- the alignment's residual is above ``MAX_RESIDUAL`` times the true path's spread (RMS distance
  of the true camera centres from their mean): the bound scales with the scene, so a long drive
  may err more in metres than a short one, and a residual near the spread itself means the
  alignment explained nothing of the path's shape.
"""

from __future__ import annotations

import numpy as np

from operators.evaluate.align import MIN_PAIRS, PlanarAlignment

MAX_RESIDUAL = 0.25  # of the true path's spread
MIN_TRACKED = 0.5  # share of the run's frames with a keyframe nearby
MAX_GAP_S = 3.0  # longer without a keyframe: tracking was lost


def tracked_share(keyframe_frames: np.ndarray, true_frames: np.ndarray, true_stamps_ns: np.ndarray) -> float:
    """Share of the run (first to last true frame) within ``MAX_GAP_S``-short gaps between keyframes.

    nan when the true poses carry no usable stamps (the time between frames is unknown).
    """
    frames = np.asarray(true_frames, np.int64)
    stamps = np.asarray(true_stamps_ns, np.float64)
    order = np.argsort(frames)
    frames, stamps = frames[order], stamps[order]
    if len(frames) < 2 or stamps[-1] <= stamps[0] or frames[-1] == frames[0]:
        return float("nan")
    period_s = (stamps[-1] - stamps[0]) * 1e-9 / (frames[-1] - frames[0])
    kf = np.unique(np.asarray(keyframe_frames, np.int64))
    kf = kf[(kf >= frames[0]) & (kf <= frames[-1])]
    if not len(kf):
        return 0.0
    gaps = np.diff(np.concatenate([[frames[0]], kf, [frames[-1]]]))
    return float(gaps[gaps * period_s <= MAX_GAP_S].sum() / (frames[-1] - frames[0]))


def slam_broke(matched: int, alignment: PlanarAlignment | None, tracked: float) -> str:
    """Why SLAM's trajectory cannot place the maps; empty when it held."""
    if matched < MIN_PAIRS or alignment is None:
        return f"too few keyframes: {matched} matched a true pose, aligning needs {MIN_PAIRS}"
    if tracked < MIN_TRACKED:  # nan (unknown) passes
        return (
            f"tracking lost for most of the run: keyframes cover {100 * tracked:.0f} % of its frames "
            f"(a gap over {MAX_GAP_S:g} s counts as lost; at least {100 * MIN_TRACKED:.0f} % needed)"
        )
    if alignment.rmse_m > MAX_RESIDUAL * alignment.spread_m:
        return (
            f"trajectory residual {alignment.rmse_m:.2f} m after alignment, above {MAX_RESIDUAL:g} x the "
            f"true path's spread of {alignment.spread_m:.2f} m"
        )
    return ""
