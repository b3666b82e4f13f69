"""``trailflow eval``: score maps against a ground-truth map with the journey-based index.

    trailflow eval --truth GT.yaml MAP.yaml [MAP2.yaml ...] [--users N --seed S --radius R]
                   [--unknown untraversable|traversable] [--penalty start|straight]
                   [--users-in surveyed|everywhere] [--format text|json|csv] [--out DIR]
                   [--map-pose X,Y,YAW_DEG | --align-tum SLAM.tum TRUTH.tum]

Maps are ROS map_server YAML files; they are resampled to the truth's cells when their
resolution or origin differ. ``--out`` writes scores.json, scores.csv, and each map as
YAML + PGM + a PNG with the first ``--draw`` users' paths (oracle green, user red).
Maps written by trailflow's fusion carry the area the observer surveyed (the ``surveyed`` key);
users are drawn inside it by default, as the graph's evaluator does, so the scores match.
A map built in a SLAM's own frame (a robot's ``MonoSlam`` map: anchored at its first keyframe) is
brought into the truth's by ``--map-pose`` (where that frame's origin and x axis lie on the truth
map, e.g. the robot's start marked on an annotated map) or ``--align-tum`` (SLAM's trajectory and
a true one, e.g. from motion capture, paired by stamp: operators/evaluate/align.py).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from operators.evaluate.align import PlanarAlignment, align_tum, map_in_truth_frame
from operators.evaluate.quality import PENALTIES, UNKNOWN_POLICIES, Evaluation, surveyed_region
from operators.evaluate.report import table_csv, table_json, table_text, to_message, write_outputs
from operators.evaluate.slam_check import slam_broke
from operators.mapping.gridmap import MapFormatError, load_map_server
from runtime.cli import plain


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="trailflow eval", description=plain(__doc__.split("\n\n")[0]))
    p.add_argument("maps", nargs="+", metavar="MAP.yaml", help="predicted maps (map_server YAML)")
    p.add_argument("--truth", required=True, metavar="GT.yaml", help="ground-truth map (map_server YAML)")
    p.add_argument("--users", type=int, default=100, help="number of start/goal pairs (default 100)")
    p.add_argument("--seed", type=int, default=0, help="seed of the start/goal pairs (default 0)")
    p.add_argument("--radius", type=float, default=0.5, help="robot radius in metres (default 0.5)")
    p.add_argument(
        "--unknown",
        choices=UNKNOWN_POLICIES,
        default="untraversable",
        help="how map users plan through unknown cells (default untraversable: conservative)",
    )
    p.add_argument(
        "--penalty",
        choices=PENALTIES,
        default="start",
        help="cost of a user who finds no path: the error of staying at the start (default) "
        "or of the straight start-goal line",
    )
    p.add_argument(
        "--users-in",
        choices=("surveyed", "everywhere"),
        default="surveyed",
        help="where starts and goals are drawn: inside the area the maps say the observer "
        "surveyed (default; as in the graph), or anywhere on the truth",
    )
    p.add_argument("--format", choices=("text", "json", "csv"), default="text", help="stdout format")
    p.add_argument("--out", metavar="DIR", help="write scores.json, scores.csv and map pictures here")
    p.add_argument("--draw", type=int, default=3, help="users drawn in each picture (default 3)")
    frame = p.add_mutually_exclusive_group()
    frame.add_argument(
        "--map-pose",
        metavar="X,Y,YAW_DEG",
        help="the maps' frame on the truth: its origin (m) and x axis (deg from the truth's x)",
    )
    frame.add_argument(
        "--align-tum",
        nargs=2,
        metavar=("SLAM.tum", "TRUTH.tum"),
        help="bring the maps into the truth's frame by aligning SLAM's trajectory to the true one",
    )
    return p


def _alignment(args: argparse.Namespace) -> PlanarAlignment | None:
    if args.align_tum:
        return align_tum(*args.align_tum)
    if args.map_pose:
        try:
            x, y, yaw = (float(v) for v in args.map_pose.split(","))
        except ValueError:
            raise ValueError(f"--map-pose {args.map_pose!r}: give X,Y,YAW_DEG, e.g. 1.5,-0.2,90") from None
        return PlanarAlignment(math.radians(yaw), (x, y), 0, math.nan)
    return None


def _names(paths: list[str]) -> list[str]:
    """Map names: file stems, or the paths as given when two stems collide."""
    stems = [Path(p).stem for p in paths]
    return [s if stems.count(s) == 1 else p for s, p in zip(stems, paths)]


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.users < 1:
            raise ValueError(f"--users must be >= 1, got {args.users}")
        if args.radius < 0:
            raise ValueError(f"--radius must be >= 0, got {args.radius}")
        truth = load_map_server(args.truth, source="truth")
        grids = {name: load_map_server(p, source=name) for name, p in zip(_names(args.maps), args.maps)}
        alignment = _alignment(args)
        if alignment is not None:
            grids = {name: map_in_truth_frame(g, alignment, truth) for name, g in grids.items()}
        region = surveyed_region(grids.values()) if args.users_in == "surveyed" else None
        if region is not None and not len(region):
            print("trailflow eval: no map says what area was surveyed; users are drawn everywhere", file=sys.stderr)
        ev = Evaluation(
            truth,
            radius=args.radius,
            users=args.users,
            seed=args.seed,
            unknown=args.unknown,
            penalty=args.penalty,
            region=region,
        )
    except (MapFormatError, ValueError, OSError) as exc:
        print(f"trailflow eval: error: {exc}", file=sys.stderr)
        return 2
    results = ev.score_all(list(grids.values()))
    msg = to_message(ev, results, truth_name=args.truth)
    msg.alignment = alignment.describe() if alignment is not None else ""
    if args.align_tum:  # the residual says whether SLAM's trajectory held (no stamps of the run to check tracking)
        msg.slam = slam_broke(alignment.pairs, alignment, math.nan)
    print({"text": table_text, "json": table_json, "csv": table_csv}[args.format](msg).rstrip("\n"))
    if args.out:
        write_outputs(args.out, ev, results, grids, msg, draw=args.draw)
    return 0


if __name__ == "__main__":
    sys.exit(main())
