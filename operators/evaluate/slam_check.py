"""Did SLAM's trajectory hold? Maps placed by a broken trajectory measure SLAM's failure, not the mappers'.

Checked on what ``align: trajectory`` has, SLAM's keyframes matched to the true camera poses of the
same frames, and on SLAM's per-frame states when its ``pose`` is linked. SLAM broke when any of
these holds (docs/map_quality.md, "When SLAM broke"):

- fewer than ``MIN_PAIRS`` keyframes matched a true pose: there is no trajectory to align;
- tracking was lost for most of the run: in fewer than ``MIN_TRACKED`` of the frames SLAM published
  a pose for, it held the pose (``tracking`` or ``relocalised``);
- the alignment's residual is above ``MAX_RESIDUAL`` times the true path's spread (RMS distance
  of the true camera centres from their mean): the bound scales with the scene, so a long drive
  may err more in metres than a short one, and a residual near the spread itself means the
  alignment explained nothing of the path's shape.
"""

from __future__ import annotations

from operators.evaluate.align import MIN_PAIRS, PlanarAlignment

MAX_RESIDUAL = 0.2  # of the true path's spread
MIN_TRACKED = 0.5  # share of the frames with a pose SLAM holds


def slam_broke(matched: int, alignment: PlanarAlignment | None, tracked: float) -> str:
    """Why SLAM's trajectory cannot place the maps; empty when it held. ``tracked``: the share of
    frames SLAM held its pose in (nan: unknown, not checked)."""
    if matched < MIN_PAIRS or alignment is None:
        return f"too few keyframes: {matched} matched a true pose, aligning needs {MIN_PAIRS}"
    if tracked < MIN_TRACKED:  # nan (unknown) passes
        return (
            f"tracking lost for most of the run: SLAM held its pose in {100 * tracked:.0f} % of the frames "
            f"(at least {100 * MIN_TRACKED:.0f} % needed)"
        )
    if alignment.rmse_m > MAX_RESIDUAL * alignment.spread_m:
        return (
            f"trajectory residual {alignment.rmse_m:.2f} m after alignment, above {MAX_RESIDUAL:g} x the "
            f"true path's spread of {alignment.spread_m:.2f} m"
        )
    return ""
