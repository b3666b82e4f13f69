"""The paper's Table I: the map-quality index of all seven module combinations on I, L and T.

A thin wrapper over ``trailflow ablate`` (``operators/ablate``): each cell is one real run of
``dataflow.yaml`` with the mappers not in the combination left out (``--disable``), scored by
the graph's own MapQuality sink against the sim's ground truth. Lower is better; "knows nothing"
is a map with no information. Prints the table beside the paper's and writes JSON; runs are kept
under out/ablation/ and reused (pass --force to redo them).

    .venv/bin/python benchmarks/table1.py [--scenes I L T] [--seeds 1] [--force] [--set ...]
        [--out benchmarks/results/table1.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from operators.ablate.cli import main as ablate  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", default=["I", "L", "T"])
    ap.add_argument("--seeds", default="1", help="a count or a comma list, as for trailflow ablate")
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "table1.json"))
    args, extra = ap.parse_known_args(argv)  # anything else (--set, --force, --jobs) goes to ablate
    runs = REPO / "out" / "ablation"
    code = ablate([str(REPO / "dataflow.yaml"), "--scenes", ",".join(args.scenes), "--seeds", args.seeds,
                   "--compare-paper", "--out", str(runs), *extra])
    data = json.loads((runs / "table.json").read_text(encoding="utf-8"))
    full = [c for c in data["cells"] if c["modules"] == "SfM+PfH+HO3"]
    data["full_fusion_best"] = bool(full) and all(c["lowest"] for c in full)
    data["load_avg_1min"] = os.getloadavg()[0]
    print(f"full fusion best (or tied) on every scene: {data['full_fusion_best']}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
    print(f"wrote {args.out}")
    return code


if __name__ == "__main__":
    raise SystemExit(main())
