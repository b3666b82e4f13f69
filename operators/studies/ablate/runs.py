"""One ablation run: a real ``trailflow run`` of the dataflow with overrides, in its own namespace.

A run is a scene, a seed, a combination of mappers (the others left out with ``--disable``; the
fusion fuses what is enabled) and optionally a labelled variant (another graph file, more
overrides, or both: an oracle reference beside the real pipeline). Its folder is
keyed by all of that, so a rerun finds what is already done; ``result.json`` in it marks a
finished run. Every operator the file gives an ``out_dir`` writes into the run's folder instead,
and the graph's map-quality sink's ``scores.json`` is the run's result. A run whose SLAM broke
(the sink says why) is a result of its own, ``slam_broke``: reported, kept apart from the means.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

from runtime import dataflow, launcher

MODULES = ("sfm", "pfh", "ho3")
COMBINATIONS: tuple[tuple[str, ...], ...] = (
    ("sfm", "pfh", "ho3"),
    ("sfm", "pfh"),
    ("sfm", "ho3"),
    ("pfh", "ho3"),
    ("sfm",),
    ("pfh",),
    ("ho3",),
)
_DISPLAY = {"sfm": "SfM", "pfh": "PfH", "ho3": "HO3"}
_PROGRESS = re.compile(r"progress: (.*)$")
_EXCEPTION = re.compile(r"^\[\s*([\w-]+)\] ([\w.]*(?:Error|Exception|error)\b:.*)$")  # "[  camera] ValueError: ..."


def combo_name(modules: tuple[str, ...]) -> str:
    """The paper's name of a combination: ``SfM+PfH+HO3``."""
    return "+".join(_DISPLAY[m] for m in modules)


def parse_combos(text: str) -> list[tuple[str, ...]]:
    """``all``, or comma-separated combinations like ``SfM+PfH,HO3`` (any case, any order)."""
    if text.strip().lower() == "all":
        return list(COMBINATIONS)
    out = []
    for part in text.split(","):
        names = tuple(n.strip().lower() for n in part.split("+") if n.strip())
        unknown = [n for n in names if n not in MODULES]
        if unknown or not names:
            raise ValueError(
                f"combination {part.strip()!r}: modules are {', '.join(_DISPLAY.values())} joined by '+', e.g. SfM+PfH"
            )
        combo = tuple(m for m in MODULES if m in names)
        if combo not in out:
            out.append(combo)
    return out


@dataclass(frozen=True)
class Variant:
    """A labelled graph and overrides (``--variant LABEL="[GRAPH.yaml] --set ..."``): the overrides
    apply on top of the study's, to ``graph`` instead of the study's file when it is given."""

    label: str = ""
    overrides: dataflow.Overrides = field(default_factory=dataflow.Overrides)
    graph: str = ""  # another dataflow file ("": the study's)

    def __hash__(self) -> int:
        return hash((self.label, tuple(self.args())))

    def path(self, study: str | Path) -> Path:
        """The dataflow file this variant's runs run."""
        return Path(self.graph or study)

    def args(self) -> list[str]:
        """What the variant changes, as given: the graph file (if any), then the overrides."""
        return [self.graph] * bool(self.graph) + self.overrides.as_args()


@dataclass(frozen=True)
class Run:
    scene: str
    seed: int
    modules: tuple[str, ...]
    variant: Variant = Variant()

    @property
    def name(self) -> str:
        """Human-readable: ``I s0 SfM+PfH [onnx]``."""
        label = f" [{self.variant.label}]" if self.variant.label else ""
        return f"{self.scene} s{self.seed} {combo_name(self.modules)}{label}"

    def folder(self, shared: dataflow.Overrides) -> str:
        """The run's folder name: scene, seed, combination, variant, and a hash of every override."""
        base = f"{self.scene}-s{self.seed}-{'-'.join(self.modules)}"
        if self.variant.label:
            base += f"-{re.sub(r'[^A-Za-z0-9_.-]+', '_', self.variant.label)}"
        extra = shared.as_args() + self.variant.args()
        if extra:
            base += "-" + hashlib.sha1(json.dumps(extra).encode()).hexdigest()[:8]
        return base


@dataclass
class Targets:
    """Which operators of the (overridden) graph a run parametrises, found from their classes."""

    scene: list[str]  # operators with a `scene` param (the sim camera, the oracle SLAM)
    seeded: list[str]  # of those, the ones with a `seed` param
    out_dir: list[str]  # operators the file gives an `out_dir` (and the scorer): they write into the run's folder
    scorer: str  # the map-quality sink whose scores.json is the run's result


def merge(*parts: dataflow.Overrides) -> dataflow.Overrides:
    """Overrides applied in order: later ``--set`` of the same key wins, as on the command line."""
    return dataflow.Overrides(
        **{f.name: [x for p in parts for x in getattr(p, f.name)] for f in fields(dataflow.Overrides)}
    )


def leave_out(modules: tuple[str, ...]) -> dataflow.Overrides:
    """The mappers not in the combination, disabled."""
    return dataflow.Overrides(disable=[m for m in MODULES if m not in modules])


def find_targets(
    path: str | Path, overrides: dataflow.Overrides, combos: list[tuple[str, ...]] = COMBINATIONS
) -> Targets:
    """Validate the graph with ``overrides`` for every combination and find the operators a run sets.

    Raises DataflowError (with file:line:col) before anything runs if any run would be refused.
    """
    from operators.evaluate import MapQuality

    resolved, _ = launcher.prepare(str(path), launcher.LaunchOptions(overrides))
    missing = [m for m in MODULES if m not in resolved.operators]
    if missing:
        raise ValueError(
            f"{path}: the graph has no enabled operator(s) {', '.join(missing)}: "
            f"a combination leaves mappers out by these ids"
        )
    for combo in combos:
        launcher.prepare(str(path), launcher.LaunchOptions(merge(overrides, leave_out(combo))))
    ops = resolved.operators.values()
    scene = [o.id for o in ops if "scene" in o.cls.PARAMS]
    scorers = [o.id for o in ops if issubclass(o.cls, MapQuality)]
    if len(scorers) != 1:
        raise ValueError(
            f"{path}: an ablation needs exactly one map-quality sink (operators.evaluate:MapQuality), "
            f"found {len(scorers)}"
        )
    return Targets(
        scene,
        [o for o in scene if "seed" in resolved.operators[o].cls.PARAMS],
        [o.id for o in ops if o.params.get("out_dir") or o.id == scorers[0]],
        scorers[0],
    )


def run_overrides(run: Run, targets: Targets, shared: dataflow.Overrides, run_dir: Path) -> dataflow.Overrides:
    """Everything ``trailflow run`` is told for this run: shared, variant, then the run's own."""
    own = [f"{op}.params.scene={run.scene}" for op in targets.scene]
    own += [f"{op}.params.seed={run.seed}" for op in targets.seeded]
    own += [f"{op}.params.out_dir={run_dir / op}" for op in targets.out_dir]
    return merge(shared, run.variant.overrides, dataflow.Overrides(set=own), leave_out(run.modules))


@dataclass
class AblationResult:
    """What one run gave: the fused map's index, each module map's, or why it failed."""

    run: str  # Run.name
    scene: str
    seed: int
    combo: str
    variant: str
    status: str  # "ok" | "slam_broke" (scored or not, the maps are SLAM's failure) | "failed"
    folder: str
    index: float = float("nan")  # the fused map's map-quality index (lower is better)
    failures: int = 0  # map users who found no path on the fused map
    collisions: int = 0  # map users whose path on the fused map drives into furniture
    users: int = 0  # map users drawn
    baseline: float = float("nan")  # index of a map that knows nothing
    maps: dict[str, float] = field(default_factory=dict)  # every scored map's index, by source
    empty: bool = False  # no fused map was ever published: scored as a map that knows nothing
    returncode: int | None = None
    wall_s: float = 0.0
    error: str = ""  # why it failed
    log_tail: list[str] = field(default_factory=list)  # the last lines of a failed run's output
    cached: bool = False

    @classmethod
    def load(cls, path: Path) -> AblationResult:
        data = json.loads(path.read_text(encoding="utf-8"))
        return cls(**{k: v for k, v in data.items() if k in cls.__dataclass_fields__})

    def save(self, path: Path) -> None:
        path.write_text(json.dumps(asdict(self), indent=2) + "\n", encoding="utf-8")


def finished(run_dir: Path) -> AblationResult | None:
    """The saved result of a run that finished well in ``run_dir``, else None."""
    path = run_dir / "result.json"
    if not path.is_file():
        return None
    try:
        result = AblationResult.load(path)
    except (ValueError, TypeError):
        return None
    return result if result.status in ("ok", "slam_broke") else None


def execute(
    run: Run,
    path: str | Path,
    targets: Targets,
    shared: dataflow.Overrides,
    run_dir: Path,
    namespace: str,
    timeout_s: float,
    on_progress: Callable[[float], None] | None = None,
) -> AblationResult:
    """Run the graph once as a ``trailflow run`` subprocess; its output goes to ``run.log``.

    ``on_progress`` gets the sources' progress (0..1) from the launcher's progress lines. A run
    past ``timeout_s`` is stopped (SIGTERM, then SIGKILL) and fails; so does a run stopped by a signal.
    """
    run_dir.mkdir(parents=True, exist_ok=True)
    scores_path = run_dir / targets.scorer / "scores.json"
    for stale in (run_dir / "result.json", scores_path):  # a rerun must not read the last run's files
        stale.unlink(missing_ok=True)
    ov = run_overrides(run, targets, shared, run_dir)
    cmd = [sys.executable, "-m", "runtime.cli", "run", str(path), "--namespace", namespace, *ov.as_args()]
    (run_dir / "command.json").write_text(json.dumps(cmd, indent=2) + "\n", encoding="utf-8")
    result = AblationResult(
        run.name, run.scene, run.seed, combo_name(run.modules), run.variant.label, "failed", str(run_dir)
    )
    start = time.monotonic()
    tail: list[str] = []
    stopped = False  # the launcher was stopped (signal, timeout): its maps are partial
    cause = None  # the first exception an operator printed: usually why the run failed
    with open(run_dir / "run.log", "w", encoding="utf-8") as log:
        # same process group: a Ctrl-C reaches every launcher, which stops its graph cleanly
        proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1")
        )
        expired = threading.Event()
        timer = threading.Timer(timeout_s, lambda: (expired.set(), _stop(proc)))
        timer.start()
        try:
            for line in proc.stdout:
                log.write(line)
                tail = (tail + [line.rstrip()])[-12:]
                stopped |= line.startswith("trailflow: stopping")
                cause = cause or _EXCEPTION.match(line.rstrip())
                m = _PROGRESS.search(line)
                if m and on_progress is not None:
                    values = [float(v) for v in re.findall(r"(\d+)%", m.group(1))]
                    if values:
                        on_progress(min(values) / 100.0)
            proc.wait()
        finally:
            timer.cancel()
            if proc.poll() is None:
                _stop(proc)
    result.returncode = proc.returncode
    result.wall_s = time.monotonic() - start
    timed_out = expired.is_set()
    if proc.returncode != 0 or timed_out or stopped or not scores_path.is_file():
        why = f"timed out after {timeout_s:.0f} s" if timed_out else f"exit code {proc.returncode}"
        if proc.returncode == 0 and not timed_out:
            why = "stopped before the end" if stopped else f"no {scores_path.name} written"
        if cause:
            why += f"; first error: {cause.group(1)}: {cause.group(2)}"
        result.error, result.log_tail = why, tail
        result.save(run_dir / "result.json")
        return result
    read_scores(result, json.loads(scores_path.read_text(encoding="utf-8")))
    result.save(run_dir / "result.json")
    return result


def read_scores(result: AblationResult, scores: dict) -> None:
    """Fill ``result`` from the scorer's ``scores.json``. A run whose SLAM broke is ``slam_broke``
    with the scorer's reason (its index kept when the scorer could score). A scorer that could not
    score otherwise writes its numbers as null (JSON has no NaN): the run failed, with the scorer's
    reason and, when SLAM's trajectory placed the maps, its alignment to the truth."""
    maps = [m for m in scores.get("maps", []) if m.get("index") is not None]
    result.maps = {m["source"]: float(m["index"]) for m in maps}
    fused = next((m for m in maps if m["source"] == "fused"), None)
    baseline = scores.get("baseline")
    result.baseline = float("nan") if baseline is None else float(baseline)
    result.users = int(scores.get("users") or 0)
    if fused is not None:
        result.index, result.failures = float(fused["index"]), int(fused["failures"])
        result.collisions = int(fused.get("collisions") or 0)
    if scores.get("slam"):
        result.status, result.error = "slam_broke", scores["slam"]
    elif scores.get("error"):
        result.error = f"the scorer could not score: {scores['error']}"
        if scores.get("alignment"):
            result.error += f" (SLAM {scores['alignment']})"
    elif fused is None:  # the fusion never had evidence to publish: its map knows nothing
        result.status, result.index, result.empty = "ok", result.baseline, True
    else:
        result.status = "ok"


def _stop(proc: subprocess.Popen, grace_s: float = 15.0) -> None:
    """Stop a launcher: SIGTERM (it stops its graph, sources first), then SIGKILL (its operators
    die with it: the supervisor gives them PDEATHSIG)."""
    for sig, wait in ((signal.SIGTERM, grace_s), (signal.SIGKILL, 5.0)):
        try:
            proc.send_signal(sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=wait)
            return
        except subprocess.TimeoutExpired:
            continue
