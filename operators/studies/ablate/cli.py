"""``trailflow ablate``: the paper's Table I (and any other ablation) as one command.

    trailflow ablate dataflow.yaml --scenes I,L,T --combos all --seeds 3 --compare-paper
    trailflow ablate dataflow.yaml --combos SfM+PfH+HO3 --set pfh.params.person_height=1.7
    trailflow ablate dataflow.yaml --combos SfM+PfH+HO3 --variant hog="--set detect.params.backend=hog" \\
        --variant yolox="--set detect.params.backend=onnx --set detect.params.model=yolox_nano.onnx"
    trailflow ablate dataflow.yaml --combos SfM+PfH+HO3 --variant real= --variant oracle=dataflow-oracle.yaml

Every run is a real ``trailflow run`` of the file with overrides (never an edited copy), in its
own namespace, ``--jobs`` at a time. Results go under ``--out`` (default
``out/ablate/<dataflow name>``): one folder per run (its maps, scores, log), and ``table.csv``,
``table.json``, ``table.png`` for the whole study. Finished runs are reused unless ``--force``.
A variant labelled ``oracle`` (or the one ``--reference`` names) is the reference: the table
gives every other variant's index as a ratio to it. A run whose SLAM broke is listed as such.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

from operators.studies.ablate.report import build_table, plot, table_text, write_csv, write_json
from operators.studies.ablate.runs import MODULES, Run, Variant, combo_name, find_targets, merge, parse_combos
from operators.studies.ablate.study import run_study
from runtime import dataflow
from runtime.cli import add_override_flags, overrides_of, plain
from runtime.problems import DataflowError


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="trailflow ablate",
        description=plain(__doc__.splitlines()[0]),
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=plain("\n".join(__doc__.splitlines()[2:])),
    )
    p.add_argument("dataflow", help="the dataflow file (e.g. dataflow.yaml)")
    p.add_argument("--scenes", default="I,L,T", help="comma-separated scenes (default I,L,T)")
    p.add_argument("--combos", default="all", help="'all' (Table I's seven) or e.g. SfM+PfH+HO3,PfH")
    p.add_argument("--seeds", default="1", help="a count N (seeds 0..N-1) or a comma list like 0,4,7")
    p.add_argument("--jobs", type=int, default=0, help="runs at a time (default: one per CPU core)")
    p.add_argument("--force", action="store_true", help="rerun runs that are already done")
    p.add_argument("--out", help="results folder (default out/ablate/<dataflow name>)")
    p.add_argument("--compare-paper", action="store_true", help="print the paper's Table I and both rank orders")
    p.add_argument("--timeout", type=float, default=1200.0, help="seconds before a run is stopped and failed")
    p.add_argument("--dry-run", action="store_true", help="list the runs and their folders, run nothing")
    p.add_argument(
        "--variant",
        action="append",
        default=[],
        metavar='LABEL="[GRAPH.yaml] [OVERRIDES]"',
        help="a labelled dataflow file (default: the study's) and overrides (--set/--swap/--link/--disable/"
        "--enable); each variant is run for every scene, seed and combination, side by side in the table",
    )
    p.add_argument(
        "--reference",
        metavar="LABEL",
        help="the variant the others' index is given as a ratio to (default: the one labelled oracle, if any)",
    )
    add_override_flags(p.add_argument_group("overrides for every run (as for trailflow run)"))
    return p


def parse_seeds(text: str) -> list[int]:
    """``3`` -> [0, 1, 2]; ``0,4,7`` -> [0, 4, 7]."""
    try:
        if "," in text:
            return [int(v) for v in text.split(",") if v.strip()]
        n = int(text)
    except ValueError:
        raise ValueError(f"--seeds {text!r}: give a count (3) or a list (0,4,7)") from None
    if n < 1:
        raise ValueError(f"--seeds {text!r}: at least one seed")
    return list(range(n))


def parse_variant(text: str) -> Variant:
    """``LABEL=[GRAPH.yaml] --set a.params.b=1 --swap c=m:C`` -> a Variant: another dataflow file
    (default: the study's) and the same flags as trailflow run."""
    label, eq, rest = text.partition("=")
    if not eq or not label.strip():
        raise ValueError(f'--variant {text!r}: expected LABEL="[GRAPH.yaml] --set ... --swap ..."')
    words = shlex.split(rest)
    graph = words.pop(0) if words and not words[0].startswith("-") else ""
    if graph and not Path(graph).is_file():
        raise ValueError(f"--variant {label}: no such dataflow file: {graph}")
    sub = argparse.ArgumentParser(prog=f"--variant {label}", add_help=False, exit_on_error=False)
    add_override_flags(sub)
    try:
        ns, unknown = sub.parse_known_args(words)
    except argparse.ArgumentError as exc:
        raise ValueError(f"--variant {label}: {exc}") from None
    if unknown:
        raise ValueError(f"--variant {label}: only --set, --swap, --link, --disable, --enable; got {' '.join(unknown)}")
    return Variant(label.strip(), overrides_of(ns), graph)


def _check_modules_untouched(ov: dataflow.Overrides, where: str) -> None:
    touched = [m for m in (*ov.disable, *ov.enable) if m in MODULES]
    if touched:
        raise ValueError(f"{where}: --disable/--enable {', '.join(touched)}: choose mappers with --combos")


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(sys.argv[1:] if argv is None else argv)
    path = Path(args.dataflow)
    if not path.is_file():
        print(f"trailflow ablate: no such dataflow file: {path}", file=sys.stderr)
        return 2
    try:
        scenes = [s.strip() for s in args.scenes.split(",") if s.strip()]
        combos = parse_combos(args.combos)
        seeds = parse_seeds(args.seeds)
        variants = [parse_variant(v) for v in args.variant] or [Variant()]
        if len({v.label for v in variants}) != len(variants):
            raise ValueError("--variant labels must differ")
        shared = overrides_of(args)
        _check_modules_untouched(shared, "overrides")
        for v in variants:
            _check_modules_untouched(v.overrides, f"--variant {v.label}")
        if not scenes:
            raise ValueError("--scenes: at least one scene")
        labels = [v.label for v in variants]
        reference = args.reference or ("oracle" if "oracle" in labels else None)
        if reference is not None and reference not in labels:
            raise ValueError(f"--reference {reference}: no variant of that label ({', '.join(labels)})")
        targets = {v: find_targets(v.path(path), merge(shared, v.overrides), combos) for v in variants}
    except DataflowError as exc:
        print(f"{exc}\ntrailflow ablate: refused; nothing was started", file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"trailflow ablate: {exc}", file=sys.stderr)
        return 2
    root = Path(args.out) if args.out else Path("out") / "ablate" / path.stem
    runs = [Run(s, seed, c, v) for v in variants for s in scenes for c in combos for seed in seeds]
    if args.dry_run:
        for run in runs:
            print(f"{run.name:40} {root / run.folder(shared)}")
        return 0
    root.mkdir(parents=True, exist_ok=True)
    start = time.monotonic()
    results = run_study(runs, path, targets, shared, root, jobs=args.jobs, force=args.force, timeout_s=args.timeout)
    table = build_table(results, scenes, [combo_name(c) for c in combos], labels, seeds, reference)
    print()
    print(table_text(table, paper=args.compare_paper))
    meta = {
        "dataflow": str(path),
        "overrides": shared.as_args(),
        "variants": {v.label: v.args() for v in variants if v.label},
        "wall_s": time.monotonic() - start,
    }
    write_csv(table, root / "table.csv")
    write_json(table, results, root / "table.json", meta)
    plot(table, root / "table.png")
    print(f"\nwrote {root / 'table.csv'}, {root / 'table.json'}, {root / 'table.png'}; each run's maps in its folder")
    return 1 if table.failed else 0


if __name__ == "__main__":
    sys.exit(main())
