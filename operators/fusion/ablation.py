"""Module ablations (the paper's Table I): one real run of the graph per combination of mappers.

A combination leaves the other mappers out with the runtime's ``--disable`` override; the fusion
then fuses what is enabled, and its ``fused`` map is that combination's map. Each run is a real
``trailflow run`` in its own namespace, so runs never see each other's messages.
"""

from __future__ import annotations

import json
import subprocess
import sys
import uuid
from dataclasses import dataclass
from pathlib import Path

MODULES = ("sfm", "pfh", "ho3")
COMBINATIONS: tuple[tuple[str, ...], ...] = (
    ("sfm", "pfh", "ho3"), ("sfm", "pfh"), ("sfm", "ho3"), ("pfh", "ho3"), ("sfm",), ("pfh",), ("ho3",))
REPO = Path(__file__).resolve().parents[2]


@dataclass
class CombinationResult:
    modules: tuple[str, ...]
    scene: str
    index: float  # the fused map's map-quality index (lower is better)
    failures: int
    baseline: float  # index of a map that knows nothing
    scores: dict  # everything MapQuality wrote (scores.json)
    returncode: int
    out_dir: Path

    @property
    def name(self) -> str:
        return "+".join(m.upper() if m != "sfm" else "SfM" for m in self.modules).replace("PFH", "PfH")


def overrides(modules: tuple[str, ...], scene: str, seed: int, out_dir: Path,
              extra: list[str] = ()) -> list[str]:
    """The ``trailflow run`` arguments that run ``modules`` alone on ``scene``."""
    unknown = set(modules) - set(MODULES)
    if unknown or not modules:
        raise ValueError(f"modules must be a non-empty subset of {MODULES}, got {modules}")
    args = [f"--disable={m}" for m in MODULES if m not in modules]
    for s in (f"camera.params.scene={scene}", f"camera.params.seed={seed}", f"slam.params.scene={scene}",
              f"slam.params.seed={seed}", f"fusion.params.out_dir={out_dir / 'maps'}",
              f"evaluate.params.out_dir={out_dir / 'scores'}", *extra):
        args += ["--set", s]
    return args


def run_combination(modules: tuple[str, ...], scene: str = "I", seed: int = 0, out_dir: str | Path | None = None,
                    dataflow: str | Path = REPO / "dataflow.yaml", extra: list[str] = (),
                    timeout_s: float = 900.0) -> CombinationResult:
    """Run the graph once with only ``modules`` enabled and return the fused map's score."""
    name = "-".join(modules)
    out = Path(out_dir) if out_dir is not None else REPO / "out" / "ablation" / f"{scene}-s{seed}-{name}"
    cmd = [sys.executable, "-m", "runtime.cli", "run", str(dataflow), "--quiet",
           "--namespace", f"ablate{uuid.uuid4().hex[:8]}", *overrides(modules, scene, seed, out, extra)]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout_s)
    path = out / "scores" / "scores.json"
    if proc.returncode != 0 or not path.is_file():
        raise RuntimeError(f"run of {name} on {scene} failed (exit {proc.returncode}):\n{proc.stdout[-3000:]}"
                           f"\n{proc.stderr[-3000:]}")
    scores = json.loads(path.read_text(encoding="utf-8"))
    fused = next(m for m in scores["maps"] if m["source"] == "fused")
    return CombinationResult(tuple(modules), scene, float(fused["index"]), int(fused["failures"]),
                             float(scores["baseline"]), scores, proc.returncode, out)
