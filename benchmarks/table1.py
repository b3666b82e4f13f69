"""The paper's Table I: the map-quality index of all seven module combinations on I, L and T.

One perception run per scene and seed (``operators.studies.perception_record.perceive``: the graph's SLAM,
detector and tracker with ``dataflow.yaml``'s params, as plain operator classes), cached under
out/table1/; its tracks and SLAM outputs go through the three mappers once, and the evidence is
fused for every combination by the real ``TraversabilityFusion`` (the mappers it leaves out are
simply absent, as with ``trailflow run --disable``) and scored by the graph's ``MapQuality``
settings under each map-user policy (conservative ``unknown: untraversable``, the default, Nav2's
``uninflated`` and optimistic). 63 full graph runs would repeat the same perception 7 times per
scene and seed. The default graph perceives with MonoSlam (back end inline, the detector's masks,
the sim's odometry) and scores its maps aligned to the truth by its keyframes; ``--graph
dataflow-oracle.yaml`` gives the upper reference (OracleSlam, the oracle detector).

The live graph's HOG detector takes the newest frame when it is free (``queue_size: 1``): 13 of
30 frames in ``benchmarks/pipeline.py``'s run; ``--detect-every`` (default 2) gives the recorded
detector about that share, so the tracker bridges the same gaps, but deterministically.

    .venv/bin/python benchmarks/table1.py [--scenes I L T] [--seeds 0,1,2] [--set op.params.k=v ...]
        [--detect-every 2] [--jobs 2] [--graph dataflow.yaml] [--out benchmarks/results/table1.json]
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import hashlib
import io
import json
import math
import os
import pickle
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from operators.evaluate import MapQuality  # noqa: E402
from operators.evaluate.quality import UNKNOWN_POLICIES  # noqa: E402
from operators.mapping.fusion import TraversabilityFusion  # noqa: E402
from operators.messages import GridMap  # noqa: E402
from operators.perception.detect import HumanDetector  # noqa: E402
from operators.studies.ablate.runs import COMBINATIONS, combo_name  # noqa: E402
from operators.studies.perception_record import Perception, Recording, map_evidence, perceive  # noqa: E402

PAPER = {
    "SfM+PfH+HO3": (2.35, 18.68, 15.77),
    "SfM+PfH": (0.89, 15.69, 14.67),
    "SfM+HO3": (4.53, 16.66, 10.53),
    "PfH+HO3": (7.54, 23.36, 17.56),
    "SfM": (3.62, 19.04, 29.89),
    "PfH": (12.03, 16.48, 18.77),
    "HO3": (13.38, 10.3, 16.45),
}
PAPER_SCENES = ("I", "L", "T")  # the columns of PAPER
GRAPH_OPS = ("slam", "detect", "track", "sfm", "pfh", "ho3", "fusion", "evaluate")


def graph_params(path: Path, sets: list[str]) -> dict[str, dict]:
    """Each operator's params from the dataflow file, with ``op.params.key=value`` overrides; the
    SLAM class the file uses is ``params["slam_class"]``."""
    spec = yaml.safe_load(path.read_text())["operators"]
    ops = {o["id"]: dict(o.get("params") or {}) for o in spec}
    for item in sets:
        key, _, value = item.partition("=")
        op, kind, name = key.split(".", 2)
        if kind != "params" or op not in ops:
            raise SystemExit(f"--set {item}: expected OP.params.NAME=VALUE with OP one of {', '.join(ops)}")
        ops[op][name] = yaml.safe_load(value)
    slam_uses = next(o["uses"] for o in spec if o["id"] == "slam")
    return {**{k: ops.get(k, {}) for k in GRAPH_OPS}, "slam_class": slam_uses.rpartition(":")[2]}


def perception_params(params: dict[str, dict], detect_every: int) -> dict:
    slam = {k: v for k, v in params["slam"].items() if k not in ("scene", "seed", "out_dir")}
    return {
        "slam": slam,
        "slam_class": params["slam_class"],
        # the detector's own default backend, not the recorder's oracle, unless the graph names one
        "detector": {"backend": HumanDetector.PARAMS["backend"].default, **params["detect"], "every_n": detect_every},
        "tracker": params["track"],
    }


PERCEPTION_CODE = (
    "operators/perception",
    "operators/sim",
    "operators/slam",
    "operators/geometry",
    "operators/messages.py",
    "operators/studies/perception_record.py",
)


def perception_code() -> str:
    """A digest of the code a perception run depends on: a cached run is stale once it changes."""
    digest = hashlib.sha1()
    for entry in PERCEPTION_CODE:
        path = REPO / entry
        for f in sorted(path.rglob("*.py")) if path.is_dir() else [path]:
            digest.update(f.relative_to(REPO).as_posix().encode() + b"\0" + f.read_bytes())
    return digest.hexdigest()[:10]


def cached_perception(scene: str, seed: int, pp: dict, root: Path) -> Path:
    """The perception run's pickle, made if missing (the key covers every param and the code)."""
    key = hashlib.sha1(json.dumps([scene, seed, pp, perception_code()], sort_keys=True).encode()).hexdigest()[:10]
    path = root / f"{scene}-s{seed}-{key}.pkl"
    if not path.is_file():
        t0 = time.monotonic()
        run = perceive(
            scene, seed, detector=pp["detector"], slam=pp["slam"], tracker=pp["tracker"], slam_class=pp["slam_class"]
        )
        tmp = path.with_suffix(f".tmp{os.getpid()}")
        tmp.write_bytes(pickle.dumps(run, protocol=pickle.HIGHEST_PROTOCOL))
        tmp.rename(path)
        print(f"table1: perceived {scene} s{seed} in {time.monotonic() - t0:.0f} s -> {path}", flush=True)
    return path


def fused_map(rec: Recording, modules: tuple[str, ...], fusion_params: dict) -> GridMap | None:
    """The fusion's final map when only ``modules`` feed it (None: it never had evidence)."""
    params = {k: v for k, v in fusion_params.items() if k != "out_dir"}
    fusion = TraversabilityFusion({**params, "module_maps": False})
    fusion.setup()
    rec.replay(fusion, modules)
    fusion.publish()
    return fusion.latest.get("fused")


@functools.lru_cache(maxsize=8)
def recorded_evidence(path: Path, mapper_params: str) -> Recording:
    """The mappers' evidence of one perception run (JSON of their params): a search over fusion
    params reuses it."""
    perception: Perception = pickle.loads(path.read_bytes())
    return map_evidence(perception, json.loads(mapper_params))


def score_run(
    path: Path, params: dict[str, dict], combos: tuple = COMBINATIONS, policies: tuple[str, ...] = UNKNOWN_POLICIES
) -> dict:
    """Index, failures and collisions of each combination on one perception run, under each policy,
    scored by the graph's own ``MapQuality`` sink (same users, region and penalty as a live run).
    Every combination's map carries the same surveyed area (the fusion's keyframes), so the users
    do not depend on ``combos``."""
    rec = recorded_evidence(path, json.dumps({m: params[m] for m in ("sfm", "pfh", "ho3")}, sort_keys=True))
    grids = {}
    for combo in combos:
        grid = fused_map(rec, combo, params["fusion"])
        if grid is not None:
            grid.source = combo_name(combo)
            grids[grid.source] = grid
    names = [combo_name(c) for c in combos] + ["_baseline"]
    out: dict[str, dict] = {name: {} for name in names}
    for policy in policies:
        sink = MapQuality({**{k: v for k, v in params["evaluate"].items() if k != "out_dir"}, "unknown": policy})
        sink.setup()
        sink.on_input("truth", rec.truth)
        for port, msg in rec.alignment_inputs():  # SLAM's own frame: aligned as the graph's sink does
            sink.on_input(port, msg)
        for grid in grids.values():
            sink.on_input("maps", grid)
        with contextlib.redirect_stdout(io.StringIO()):
            sink.finish()
        msg = sink.context.outputs("scores")[-1]
        if msg.error:
            raise RuntimeError(f"{path.name}: {msg.error}")
        scores = {sc.source: sc for sc in msg.scores}
        for name in names:
            sc = scores.get(name)  # absent: the fusion never had evidence, every user fails
            out[name][policy] = (
                {"index": sc.index, "failures": sc.failures, "collisions": sc.collisions}
                if sc is not None
                else {"index": msg.baseline, "failures": msg.users, "collisions": 0}
            )
        out["_region"] = msg.region
    return out


def _mean_std(values: list[float]) -> tuple[float, float]:
    a = np.asarray(values, float)
    return float(a.mean()), float(a.std(ddof=1)) if len(a) > 1 else 0.0


def table(runs: dict[tuple[str, int], dict], scenes: list[str], policy: str) -> tuple[str, dict]:
    """Mean ± std over seeds per scene and combination; the strict-best check of the full fusion."""
    cells: dict[str, dict[str, dict]] = {}
    for name in [combo_name(c) for c in COMBINATIONS] + ["_baseline"]:  # _baseline: every user fails
        cells[name] = {}
        for s in scenes:
            vals = [r[name][policy]["index"] for (sc, _), r in runs.items() if sc == s]
            fails = [r[name][policy]["failures"] for (sc, _), r in runs.items() if sc == s]
            hits = [r[name][policy]["collisions"] for (sc, _), r in runs.items() if sc == s]
            m, sd = _mean_std(vals)
            cells[name][s] = {
                "mean": m,
                "std": sd,
                "n": len(vals),
                "values": vals,
                "failures": fails,
                "collisions": hits,
            }
    best = {}
    for s in scenes:
        means = {n: cells[n][s]["mean"] for n in cells if n != "_baseline"}
        full = means.pop("SfM+PfH+HO3")
        best[s] = bool(full < min(means.values()))
    lines = [
        f"Table I, map users with unknown: {policy} (index in metres, mean ± std over seeds, (mean failures, "
        f"mean collisions); lower is better; paper's values in its units)",
        f"{'modules':<14}"
        + "".join(f"{s:>26}" for s in scenes)
        + "   paper "
        + " / ".join(s for s in scenes if s in PAPER_SCENES),
    ]
    for name, row in cells.items():
        label = "all users fail" if name == "_baseline" else name
        text = "".join(
            f"{row[s]['mean']:>9.3f} ± {row[s]['std']:.3f} ({np.mean(row[s]['failures']):>3.0f}f"
            f"{np.mean(row[s]['collisions']):>3.0f}c)"
            for s in scenes
        )
        paper = (
            " / ".join(f"{PAPER[name][PAPER_SCENES.index(s)]}" for s in scenes if s in PAPER_SCENES)
            if name in PAPER
            else ""
        )
        lines.append(f"{label:<14}{text}   {paper}")
    lines.append("full fusion strictly best: " + ", ".join(f"{s} {'yes' if best[s] else 'NO'}" for s in scenes))
    return "\n".join(lines), {"cells": cells, "full_fusion_strictly_best": best}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", default=["I", "L", "T"])
    ap.add_argument("--seeds", default="0,1,2", help="comma list of seeds")
    ap.add_argument("--set", action="append", default=[], metavar="OP.params.K=V", help="override a graph param")
    ap.add_argument("--detect-every", type=int, default=2, help="the detector sees every N-th frame (default 2)")
    ap.add_argument("--jobs", type=int, default=2, help="perception runs at a time")
    ap.add_argument("--graph", default=str(REPO / "dataflow.yaml"))
    ap.add_argument("--cache", default=str(REPO / "out" / "table1"))
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "table1.json"))
    args = ap.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]
    params = graph_params(Path(args.graph), args.set)
    pp = perception_params(params, args.detect_every)
    root = Path(args.cache)
    root.mkdir(parents=True, exist_ok=True)
    keys = [(s, seed) for s in args.scenes for seed in seeds]
    t0 = time.monotonic()
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        paths = list(pool.map(cached_perception, *zip(*[(s, seed, pp, root) for s, seed in keys])))
        t1 = time.monotonic()
        scored = list(pool.map(score_run, paths, [params] * len(paths)))
    runs = dict(zip(keys, scored))
    data = {
        "graph": os.path.relpath(args.graph, REPO),
        "scenes": args.scenes,
        "seeds": seeds,
        "sets": args.set,
        "detect_every": args.detect_every,
        "perception_s": t1 - t0,
        "fusion_and_scoring_s": time.monotonic() - t1,
        "load_avg_1min": os.getloadavg()[0],
        "policies": {},
    }
    for policy in UNKNOWN_POLICIES:
        text, result = table(runs, args.scenes, policy)
        print(text + "\n", flush=True)
        data["policies"][policy] = result
    data["full_fusion_best"] = all(data["policies"][UNKNOWN_POLICIES[0]]["full_fusion_strictly_best"].values())
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(
        json.dumps(data, indent=2, default=lambda o: None if isinstance(o, float) and math.isnan(o) else o) + "\n",
        encoding="utf-8",
    )
    print(
        f"perception {data['perception_s']:.0f} s, fusion + scoring {data['fusion_and_scoring_s']:.0f} s; "
        f"wrote {args.out}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
