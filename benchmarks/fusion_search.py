"""Choose mapper and fusion params on tuning scenes: the full fusion's index (and collisions) for every point of a grid.

The perception runs are Table I's (``benchmarks/table1.py``'s cache, made if missing); only the
mappers, the fusion and the scoring run per grid point, so a grid of dozens of points costs
minutes. Tune on scenes that Table I does not report (the default: random layouts, seeds 2-4),
then report the chosen params with ``benchmarks/table1.py --set ...``.

    .venv/bin/python benchmarks/fusion_search.py --grid pfh.params.footprint=0.4,0.6 \\
        --grid fusion.params.pfh_weight=0.5,1.0 [--scenes random] [--seeds 2,3,4] [--set OP.params.K=V ...]
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.table1 import cached_perception, graph_params, perception_params, score_run  # noqa: E402
from operators.studies.ablate.runs import COMBINATIONS, combo_name  # noqa: E402

FULL = "SfM+PfH+HO3"
FULL_COMBO = next(c for c in COMBINATIONS if combo_name(c) == FULL)
POLICY = "untraversable"  # the default, conservative map user


def parse_grid(items: list[str]) -> list[tuple[str, list[str]]]:
    grid = []
    for item in items:
        key, eq, values = item.partition("=")
        if not eq or not values:  # the key itself is checked by graph_params
            raise SystemExit(f"--grid {item}: expected OP.params.NAME=V1,V2,...")
        grid.append((key, values.split(",")))
    return grid


def chunk(grid: list[tuple[str, list[str]]]) -> int:
    """How many consecutive points differ only in fusion params (the last grid keys)."""
    n = 1
    for key, values in reversed(grid):
        if not key.startswith("fusion."):
            break
        n *= len(values)
    return n


def score_point(paths: list[Path], graph: Path, sets: list[str]) -> list[dict]:
    """The full fusion's index, failures and collisions on each perception run."""
    params = graph_params(graph, sets)
    return [score_run(p, params, combos=(FULL_COMBO,), policies=(POLICY,))[FULL][POLICY] for p in paths]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grid", action="append", default=[], metavar="OP.params.K=V1,V2", required=True)
    ap.add_argument("--scenes", nargs="+", default=["random"])
    ap.add_argument("--seeds", default="2,3,4")
    ap.add_argument("--set", action="append", default=[], metavar="OP.params.K=V", help="fixed overrides")
    ap.add_argument("--detect-every", type=int, default=2)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--graph", default=str(REPO / "dataflow.yaml"))
    ap.add_argument("--cache", default=str(REPO / "out" / "table1"))
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "fusion_search.json"))
    args = ap.parse_args(argv)
    grid = parse_grid(args.grid)
    graph = Path(args.graph)
    pp = perception_params(graph_params(graph, args.set), args.detect_every)
    runs = [(s, int(seed)) for s in args.scenes for seed in args.seeds.split(",")]
    t0 = time.monotonic()
    paths = [cached_perception(s, seed, pp, Path(args.cache)) for s, seed in runs]
    points = [dict(zip([k for k, _ in grid], combo)) for combo in itertools.product(*[v for _, v in grid])]
    point_sets = [args.set + [f"{k}={v}" for k, v in pt.items()] for pt in points]
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        # points that share the mappers' params are adjacent, so a worker reuses their evidence
        scores = list(
            pool.map(score_point, [paths] * len(points), [graph] * len(points), point_sets, chunksize=chunk(grid))
        )
    rows = sorted(
        (
            {
                "params": pt,
                "values": [r["index"] for r in sc],
                "mean": float(np.mean([r["index"] for r in sc])),
                "collisions": [r["collisions"] for r in sc],
            }
            for pt, sc in zip(points, scores)
        ),
        key=lambda r: r["mean"],
    )
    names = [k for k, _ in grid]
    print(f"{FULL} index, map users {POLICY}, on " + ", ".join(f"{s} s{seed}" for s, seed in runs))
    print("".join(f"{n.replace('.params.', '.'):>22}" for n in names) + f"{'mean':>8}  per run (collisions)")
    for r in rows:
        print(
            "".join(f"{r['params'][n]:>22}" for n in names)
            + f"{r['mean']:>8.3f}  "
            + " ".join(f"{v:.3f} ({c}c)" for v, c in zip(r["values"], r["collisions"]))
        )
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(
        json.dumps({"runs": runs, "fixed": args.set, "rows": rows, "seconds": time.monotonic() - t0}, indent=2) + "\n"
    )
    print(f"{len(points)} points in {time.monotonic() - t0:.0f} s; wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
