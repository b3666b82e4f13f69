"""MonoSlam over a sim clip played again and again, as a soak plays it: does the map stop growing?

One batch run per variant (back end inline, deterministic, truth masks, the sim's wheel odometry
as the default graph wires it), the clip's frames renumbered and restamped lap after lap (the
camera jumps back to the start as the sim camera's ``loops`` does). After each lap: keyframes,
keyframes culled, map points made so far and alive, point rows held, the process's RSS; at the
end the ATE of the whole trajectory. The variants are MonoSlam's defaults and the same with
``keyframe_culling: false``, in two processes side by side.

    .venv/bin/python benchmarks/slam_loops.py [--scene I] [--seed 0] [--laps 4] [--out PATH]
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import psutil

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from operators.messages import Humans  # noqa: E402
from operators.perception.detect.oracle import oracle_humans  # noqa: E402
from operators.sim import load_scene, render_cached  # noqa: E402
from operators.sim.operator import odometry_messages  # noqa: E402
from operators.slam.metrics import anchored, score_trajectory  # noqa: E402
from operators.slam.operator import MonoSlam  # noqa: E402

VARIANTS = {"culling": {}, "no culling": {"keyframe_culling": False}}


def laps(scene_name: str, seed: int, n_laps: int, params: dict) -> dict:
    scene = load_scene(scene_name, seed=seed)
    clip = render_cached(scene)
    odometry = odometry_messages(scene.odometry(), scene.fps)
    slam = MonoSlam({"synchronous": True, **params})
    slam.setup()
    truth, rows = {}, []
    try:
        for lap in range(n_laps):
            for j, (frame, frame_truth) in enumerate(clip.frames()):
                n = lap * len(odometry) + j
                frame.index = frame_truth.frame_index = n
                frame.header.stamp_ns = int(round(n * 1e9 / clip.fps))
                truth[n] = frame_truth
                people = oracle_humans(frame_truth, frame.intrinsics, 0.0)
                w, h = frame.intrinsics.width, frame.intrinsics.height
                slam.on_input("humans", Humans(frame_index=n, humans=people, width=w, height=h))
                odo = copy.deepcopy(odometry[j])
                odo.header.stamp_ns = frame.header.stamp_ns
                slam.on_input("odometry", odo)
                slam.on_input("frames", frame)
            m, states = slam.map, slam.stats.states[-len(odometry) :]
            rows.append(
                {
                    "lap": lap + 1,
                    "keyframes": len(m.keyframes),
                    "culled": slam.backend.stats.culled_keyframes,
                    "points_made": int(m.next_point_id),
                    "points_alive": int(len(m.live_points())),
                    "point_rows": int(m.n_points),
                    "loops": len(slam.backend.stats.loops),
                    "lost_frames": states.count("lost"),
                    "rss_mb": psutil.Process().memory_info().rss / 2**20,
                }
            )
        slam.finish()
        idx, _, poses = slam.trajectory()
        anchor = truth[slam.map.keyframes[min(slam.map.keyframes)].frame_index].T_world_cam
        score = score_trajectory(poses, anchored(np.array([truth[i].T_world_cam for i in idx]), anchor))
    finally:
        slam.teardown()
    return {"params": params, "laps": rows, "ate_se3_m": score.ate_se3_m, "path_m": score.path_m}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="I")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--laps", type=int, default=4)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "slam_loops.json"))
    args = ap.parse_args(argv)
    with ProcessPoolExecutor(2) as pool:
        futures = {k: pool.submit(laps, args.scene, args.seed, args.laps, p) for k, p in VARIANTS.items()}
        results = {k: f.result() for k, f in futures.items()}
    print(f"{args.scene} seed {args.seed}, {args.laps} laps")
    print(
        f"{'variant':<11} {'lap':>3} {'keyframes':>9} {'culled':>6} {'points made':>11} {'alive':>6} "
        f"{'rows':>6} {'RSS MB':>7}"
    )
    for k, r in results.items():
        for row in r["laps"]:
            print(
                f"{k:<11} {row['lap']:>3} {row['keyframes']:>9} {row['culled']:>6} {row['points_made']:>11} "
                f"{row['points_alive']:>6} {row['point_rows']:>6} {row['rss_mb']:>7.0f}"
            )
        print(f"{k:<11} ATE {r['ate_se3_m']:.3f} m over {r['path_m']:.0f} m")
    Path(args.out).write_text(
        json.dumps({"scene": args.scene, "seed": args.seed, "variants": results}, indent=1) + "\n", encoding="utf-8"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
