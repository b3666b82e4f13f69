"""Run :class:`MonoSlam` alone over a sequence of frames and summarise it (CLI and benchmark).

Frames come with their ground truth when they are synthetic: people masks can then come from the
truth (``masks=True``), and the summary scores the trajectory (ATE, scale), the loop closure (ATE
just before and after it) and the map (points inside the volume people walked through).
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from operators.geometry import floor_frame, transform, umeyama
from operators.messages import Frame, FrameTruth, Humans, Odometry
from operators.perception.detect.oracle import oracle_humans
from operators.slam.metrics import (
    anchored,
    lost_seconds,
    off_surface,
    points_in_paths,
    score_trajectory,
    triangulate_with_truth,
)
from operators.slam.operator import MonoSlam


@dataclass
class RunOptions:
    masks: bool = True  # people masks from the ground truth, when there is one
    synchronous: bool = True  # back end inline (deterministic) or in its thread
    pace_fps: float = 0.0  # feed frames at this rate (0: as fast as the operator takes them)
    max_frames: int | None = None
    params: dict = field(default_factory=dict)  # more MonoSlam params


ON_SURFACE_M = 0.1  # a true-pose position this close to a surface its observations see is on it


class StaticWorld(Protocol):
    """The static truth of a synthetic scene (``operators.sim.world.World``)."""

    def occupied_xy(self, xy: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Which floor points (N, 2) are inside furniture (grown by ``margin``) or outside the room."""

    def surface_depth(self, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Ray parameter of the first static surface along each ray."""


@dataclass
class SlamRun:
    slam: MonoSlam
    truth: dict[int, FrameTruth]
    fps: float
    wall_s: float
    world: StaticWorld | None = None  # the scene's furniture and surfaces, for the people check


def run_frames(
    frames: Iterable[tuple[Frame, FrameTruth | None]],
    fps: float,
    options: RunOptions,
    world: StaticWorld | None = None,
    odometry: list[Odometry] | None = None,
    humans: dict[int, Humans] | None = None,
) -> SlamRun:
    """Feed every frame (and its truth masks) to a fresh operator, then finish it.

    ``world`` (a synthetic scene's) tells furniture from free floor and where each pixel's static
    surface is, for the people check of the summary. ``odometry`` (one message per frame, e.g.
    ``odometry_messages(scene.odometry(), fps)``) goes in just before each frame, with its stamp.
    ``humans`` (by frame index: a detector's people) replace the truth's masks.
    """
    slam = MonoSlam({"synchronous": options.synchronous, **options.params})
    slam.setup()
    truth: dict[int, FrameTruth] = {}
    t0 = time.monotonic()
    try:
        for n, (frame, frame_truth) in enumerate(frames):
            if options.max_frames is not None and n >= options.max_frames:
                break
            if options.pace_fps > 0:
                delay = t0 + n / options.pace_fps - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            if humans is not None and options.masks:
                slam.on_input("humans", humans.get(frame.index, Humans(frame_index=frame.index)))
            if frame_truth is not None:
                truth[frame.index] = frame_truth
                if options.masks and humans is None:
                    people = oracle_humans(frame_truth, frame.intrinsics, 0.0)
                    slam.on_input(
                        "humans",
                        Humans(
                            frame_index=frame.index,
                            humans=people,
                            width=frame.intrinsics.width,
                            height=frame.intrinsics.height,
                        ),
                    )
            if odometry is not None:
                odo = odometry[n]
                odo.header.stamp_ns = frame.header.stamp_ns
                slam.on_input("odometry", odo)
            slam.on_input("frames", frame)
        slam.finish()
    finally:
        slam.teardown()
    return SlamRun(slam, truth, fps, time.monotonic() - t0, world)


def summarise(result: SlamRun) -> dict:
    """Tracking states, timing, keyframes, loops, pose-graph events; scores when truth exists."""
    slam, fps = result.slam, result.fps
    st, bs = slam.stats, slam.backend.stats if slam.backend is not None else None
    states = st.states
    first = next((i for i, s in enumerate(states) if s != "initialising"), None)
    events = slam.context.outputs("pose_graph")
    versions = [e.map_version for e in events]
    out: dict = {
        "frames": len(states),
        "rejected_frames": st.rejected,
        "tracking_errors": st.errors,
        "relocalisations_out_of_reach": slam.tracker.out_of_reach if slam.tracker is not None else 0,
        "states": {s: states.count(s) for s in sorted(set(states))},
        "initialised_at_frame": None if first is None else st.frame_indices[first],
        "lost_s": lost_seconds(states, fps),
        "frame_ms": _percentiles(st.wall_s),
        "frame_cpu_ms": _percentiles(st.cpu_s),
        "wall_s": result.wall_s,
        "keyframes": len(slam.map.keyframes),
        "map_points": int(len(slam.map.live_points())),
        "pose_graph_events": [
            {"version": e.map_version, "reason": e.reason, "keyframes": len(e.keyframe_ids)} for e in events
        ],
        "versions_increase": all(b > a for a, b in zip(versions, versions[1:])),
    }
    if bs is not None:
        out.update(
            {
                "keyframe_rate_hz": bs.keyframes / max(len(states) / fps, 1e-9),
                "culled_keyframes": bs.culled_keyframes,
                "keyframe_ms": _percentiles(bs.keyframe_s),
                "local_ba_ms": _percentiles(bs.ba_s),
                "loop_closure_ms": _percentiles(bs.loop_s),
                "global_ba_ms": _percentiles(bs.global_ba_s),
                "local_ba_floor_points": {
                    "with_prior": sum(n > 0 for n in bs.floor_points),
                    "of": len(bs.floor_points),
                    "p50": float(np.median(bs.floor_points)) if bs.floor_points else 0.0,
                },
                "loops": bs.loops,
                "restarts": bs.restarts,
                "floor_fits": bs.floor_fits,
                "floor_from_images": slam.backend.floor_from_images,
                "image_floor_pairs": len(slam.backend.image_floors),
                "people": {
                    "sightings": bs.people_sightings,
                    "bodies": bs.people_bodies,
                    "culled_points": bs.people_culled,
                },
                "backend_error": repr(bs.error) if slam.backend.error else None,
            }
        )
    if result.truth:
        out["truth"] = score_against_truth(result)
    return out


def score_against_truth(result: SlamRun) -> dict:
    slam, truth = result.slam, result.truth
    idx, _, poses = slam.trajectory()
    if len(idx) < 3 or not slam.map.keyframes:
        return {"error": "too few tracked frames to score"}
    anchor = truth[slam.map.keyframes[min(slam.map.keyframes)].frame_index].T_world_cam
    gt = anchored(np.array([truth[i].T_world_cam for i in idx]), anchor)
    out = {"trajectory": score_trajectory(poses, gt).as_dict()}
    loops = []
    for b_idx, _, b_poses in slam.stats.before_loops:  # each loop: the frames before it, then and at the end
        b_gt = anchored(np.array([truth[i].T_world_cam for i in b_idx]), anchor)
        keep = np.isin(idx, b_idx)
        loops.append(
            {
                "frame": int(b_idx[-1]),
                "before": score_trajectory(b_poses, b_gt).as_dict(),
                "after_same_frames": score_trajectory(poses[keep], gt[keep]).as_dict(),
            }
        )
    if loops:
        out["before_loop"], out["after_loop_same_frames"] = loops[0]["before"], loops[0]["after_same_frames"]
        out["loop_scores"] = [
            {
                "frame": x["frame"],
                "ate_before_m": x["before"]["ate_se3_m"],
                "ate_after_m": x["after_same_frames"]["ate_se3_m"],
            }
            for x in loops
        ]
    loop_event = _loop_event_check(result, anchor, dict(zip(idx.tolist(), poses)))
    if loop_event is not None:
        out["loop_event"] = loop_event
    out["points_on_people"] = _points_on_people(result, gt, poses)
    return out


def _loop_event_check(result: SlamRun, anchor: np.ndarray, final: dict[int, np.ndarray]) -> dict | None:
    """The first loop-closure ``pose_graph`` event against the truth and against the trajectory
    as it ended (later local BA only refines it: the two should agree to centimetres)."""
    slam, truth = result.slam, result.truth
    event = next((e for e in slam.context.outputs("pose_graph") if e.reason == "loop_closure"), None)
    if event is None:
        return None
    keyframes = slam.map.keyframes
    rows = [
        (T, keyframes[k].frame_index)
        for k, T in zip(event.keyframe_ids.tolist(), event.T_world_cam)
        if k in keyframes and keyframes[k].frame_index in truth
    ]
    if len(rows) < 3:
        return None
    T_event = np.array([T for T, _ in rows])
    gt = anchored(np.array([truth[f].T_world_cam for _, f in rows]), anchor)
    offsets = np.array([np.linalg.norm(T[:3, 3] - final[f][:3, 3]) for T, f in rows if f in final])
    return {
        "version": event.map_version,
        "keyframes": len(rows),
        "ate_se3_m": score_trajectory(T_event, gt).ate_se3_m,
        "offset_from_final_trajectory_m": {"median": float(np.median(offsets)), "max": float(offsets.max())},
    }


def _points_on_people(result: SlamRun, gt: np.ndarray, poses: np.ndarray) -> dict:
    """Checks that people did not enter the map.

    ``on_people_pixels``: map points most of whose keyframe observations fall on a person's true
    mask (exact, in the images). ``inside_paths``: map points whose true position (their
    observations triangulated with the true camera poses, ``triangulate_with_truth``) lies in the
    volume people swept, leaving out points within 10 cm of furniture (a table edge a person
    walked past is static) and the first 25 cm above the floor (floor under a walker). ``moving``:
    points that no static position explains (RMS reprojection error over 3 px with the true
    poses): features of people, or wrong matches. ``inside_paths_estimated``: the same volume test
    on the map's own positions after SE(3) alignment of the trajectory, which also counts static
    points SLAM misplaced there (its pose errors, which the ATE measures).

    With the scene's surfaces (``world``), ``inside_paths_on_a_surface`` counts those of
    ``inside_paths`` whose position is within ``ON_SURFACE_M`` of a static surface one of their
    observations sees (``off_surface``, an exact ray cast): real structure in a path. The rest
    are wrong matches whose rays cross in free space; the map holds them as phantom points.
    """
    slam, truth = result.slam, result.truth
    m = slam.map
    cams, uvs, pts = [], [], []
    with m.lock:
        live = m.live_points()
        points = m.pos[live].copy()
        votes = np.zeros(m.n_points, int)
        for kf in m.keyframes.values():
            frame_truth = truth.get(kf.frame_index)
            people = _people_mask(frame_truth, kf.feats)
            has = kf.point_ids >= 0
            votes[kf.point_ids[has]] += np.where(people[has], 1, -1)
            if frame_truth is not None:
                cams.append(np.repeat(frame_truth.T_world_cam[None], int(has.sum()), axis=0))
                uvs.append(kf.feats.xy[has].astype(float))
                pts.append(kf.point_ids[has])
        n_points = m.n_points
    anchor = truth[m.keyframes[min(m.keyframes)].frame_index].T_world_cam
    feet = np.array([h.foot_world for ft in truth.values() for h in ft.humans]).reshape(-1, 3)
    heights = np.array([h.height_m for ft in truth.values() for h in ft.humans])

    def inside(world: np.ndarray) -> np.ndarray:
        mask = points_in_paths(world, feet, heights, floor_margin=0.25)
        if result.world is not None and len(world):
            mask &= ~result.world.occupied_xy(world[:, :2], 0.1)
        return mask

    R, t, _ = umeyama(poses[:, :3, 3], gt[:, :3, 3], with_scale=False)
    estimated = inside(transform(floor_frame(anchor), points @ R.T + t))
    cams, uvs, pts = np.concatenate(cams), np.concatenate(uvs), np.concatenate(pts)
    X_all, rms = triangulate_with_truth(slam.K, cams, uvs, pts, n_points)
    X, rms = X_all[live], rms[live]
    static = rms <= 3.0
    true_inside = np.zeros(len(live), bool)
    true_inside[static] = inside(X[static])
    out = {
        "points": int(len(points)),
        "on_people_pixels": int((votes[live] > 0).sum()),
        "inside_paths": int(true_inside.sum()),
        "moving": int((rms > 3.0).sum()),
        "unlocated": int(np.isnan(rms).sum()),
        "inside_paths_estimated": int(estimated.sum()),
    }
    if result.world is not None:
        off = off_surface(slam.K, cams, uvs, pts, X_all, result.world.surface_depth)[live]
        out["inside_paths_on_a_surface"] = int((true_inside & (off <= ON_SURFACE_M)).sum())
    return out


def _people_mask(frame_truth: FrameTruth | None, feats) -> np.ndarray:
    """Which keypoints lie on a person's true (visible) mask."""
    out = np.zeros(len(feats), bool)
    if frame_truth is None:
        return out
    xy = feats.xy.astype(int)
    for h in frame_truth.humans:
        m = h.mask
        if m is None or not m.w or not m.h:
            continue
        c = m.crop()
        x, y = xy[:, 0] - m.x0, xy[:, 1] - m.y0
        ok = (x >= 0) & (x < m.w) & (y >= 0) & (y < m.h)
        out[ok] |= c[y[ok], x[ok]]
    return out


def _percentiles(values: list[float]) -> dict:
    if not values:
        return {"n": 0}
    v = np.asarray(values) * 1000.0
    return {
        "n": len(v),
        "mean": float(v.mean()),
        "p50": float(np.percentile(v, 50)),
        "p95": float(np.percentile(v, 95)),
        "max": float(v.max()),
    }


def write_outputs(result: SlamRun, out_dir: str | Path) -> dict:
    """``trajectory.tum``, ``map_points.ply`` and ``summary.json`` in ``out_dir``; returns the summary."""
    out = Path(out_dir)
    result.slam.write_results(out)
    summary = summarise(result)
    (out / "summary.json").write_text(json.dumps(summary, indent=1), encoding="utf-8")
    return summary
