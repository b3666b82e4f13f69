"""The paper's Table I: the map-quality index of all seven module combinations on I, L and T.

Each cell is one real run of ``dataflow.yaml`` (``operators.fusion.ablation.run_combination``:
the mappers not in the combination are left out with ``--disable``), scored by the graph's own
MapQuality sink against the sim's ground truth. Lower is better; "baseline" is a map that knows
nothing. Prints the table beside the paper's and writes JSON.

    .venv/bin/python benchmarks/table1.py [--scenes I L T] [--seed 0] [--out benchmarks/results/table1.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from operators.fusion.ablation import COMBINATIONS, run_combination  # noqa: E402

PAPER = {"SfM+PfH+HO3": (2.35, 18.68, 15.77), "SfM+PfH": (0.89, 15.69, 14.67), "SfM+HO3": (4.53, 16.66, 10.53),
         "PfH+HO3": (7.54, 23.36, 17.56), "SfM": (3.62, 19.04, 29.89), "PfH": (12.03, 16.48, 18.77),
         "HO3": (13.38, 10.3, 16.45)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", default=["I", "L", "T"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", action="append", default=[], help="extra overrides for every run")
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "table1.json"))
    args = ap.parse_args(argv)

    results: dict[str, dict[str, dict]] = {}
    baselines: dict[str, float] = {}
    t0 = time.time()
    for scene in args.scenes:
        for combo in COMBINATIONS:
            r = run_combination(combo, scene, args.seed, extra=args.set)
            results.setdefault(r.name, {})[scene] = {"index": r.index, "failures": r.failures}
            baselines[scene] = r.baseline
            print(f"{scene} {r.name:12} {r.index:.3f} ({r.failures} failures)  [{time.time() - t0:.0f} s]", flush=True)
    best = {s: min(results[n][s]["index"] for n in results) for s in args.scenes}
    print(f"\nmap-quality index, lower is better (seed {args.seed}; paper's Table I in its own units)")
    head = "".join(f"{s:>9}" for s in args.scenes)
    print(f"{'modules':14}{head}   | paper" + "".join(f"{s:>7}" for s in ("I", "L", "T")))
    for name in results:
        row = "".join(f"{results[name][s]['index']:8.3f}{'*' if results[name][s]['index'] == best[s] else ' '}"
                      for s in args.scenes)
        print(f"{name:14}{row}   | " + "".join(f"{v:7.2f}" for v in PAPER[name]))
    print(f"{'(knows nothing)':14}" + "".join(f"{baselines[s]:8.3f} " for s in args.scenes))
    full_best = all(results["SfM+PfH+HO3"][s]["index"] <= best[s] + 1e-12 for s in args.scenes)
    print(f"full fusion best (or tied) on every scene: {full_best}   (* = best in its column)")
    out = {"seed": args.seed, "sets": args.set, "results": results, "baseline": baselines, "paper": PAPER,
           "full_fusion_best": full_best, "wall_s": time.time() - t0, "load_avg_1min": os.getloadavg()[0]}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n", encoding="utf-8")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
