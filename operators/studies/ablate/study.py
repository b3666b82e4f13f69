"""A study: many ablation runs, up to ``jobs`` at a time, with progress; finished runs are reused.

Each run is its own ``trailflow run`` process tree in its own Zenoh namespace, so parallel runs
never see each other's messages. A failed run is reported and the others go on.
"""

from __future__ import annotations

import math
import os
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import TextIO

from operators.studies.ablate.runs import AblationResult, Run, Targets, combo_name, execute, finished
from runtime import dataflow


class Progress:
    """Prints a line when a run starts or ends, and the running runs' progress every ``every_s``."""

    def __init__(self, total: int, out: TextIO | None = None, every_s: float = 10.0):
        self.total, self.out, self.every_s = total, out or sys.stdout, every_s
        self.lock = threading.Lock()
        self.running: dict[str, float] = {}
        self.done = self.failed = 0
        self.last = time.monotonic()

    def say(self, text: str) -> None:
        with self.lock:
            self.out.write(f"ablate: {text}\n")
            self.out.flush()

    def started(self, run: Run) -> None:
        with self.lock:
            self.running[run.name] = 0.0
        self.say(f"started  {run.name}")

    def progress(self, run: Run, fraction: float) -> None:
        with self.lock:
            self.running[run.name] = fraction
            due = time.monotonic() - self.last >= self.every_s
            if due:
                self.last = time.monotonic()
        if due:
            parts = ", ".join(f"{name} {100 * f:.0f}%" for name, f in sorted(self.running.items()))
            self.say(f"[{self.done + self.failed}/{self.total} done, {self.failed} failed] running: {parts}")

    def ended(self, run: Run, result: AblationResult) -> None:
        with self.lock:
            self.running.pop(run.name, None)
            if result.status != "failed":
                self.done += 1
            else:
                self.failed += 1
            n = self.done + self.failed
        if result.status == "slam_broke":
            scored = "" if math.isnan(result.index) else f"; its index {result.index:.3f} is not counted"
            self.say(f"[{n}/{self.total}] {run.name}: SLAM broke, {result.error}{scored}; log {result.folder}/run.log")
        elif result.cached:
            self.say(f"[{n}/{self.total}] {run.name}: {result.index:.3f} (already done, {result.folder})")
        elif result.status == "ok":
            what = "no fused map: knows nothing" if result.empty else f"{result.failures} failures"
            what += f", {result.collisions} hit furniture" if result.collisions else ""
            self.say(f"[{n}/{self.total}] {run.name}: {result.index:.3f} ({what}) in {result.wall_s:.0f} s")
        else:
            tail = "".join(f"\n  | {line}" for line in result.log_tail)
            self.say(f"[{n}/{self.total}] {run.name}: FAILED, {result.error}{tail}\n  log: {result.folder}/run.log")


def run_study(
    runs: list[Run],
    path: str | Path,
    targets: dict,
    shared: dataflow.Overrides,
    root: Path,
    jobs: int = 0,
    force: bool = False,
    timeout_s: float = 1200.0,
    out: TextIO | None = None,
) -> list[AblationResult]:
    """Run (or reuse) every run; results in the order of ``runs``.

    ``targets`` maps each run's variant to the :class:`Targets` found for it (variants may swap
    operators). ``jobs`` 0 means one per CPU core.
    """
    jobs = jobs or os.cpu_count() or 1
    progress = Progress(len(runs), out)
    results: list[AblationResult | None] = [None] * len(runs)
    todo = []
    for i, run in enumerate(runs):
        cached = None if force else finished(root / run.folder(shared))
        if cached is not None:
            cached.cached = True
            results[i] = cached
            progress.ended(run, cached)
        else:
            todo.append(i)
    if todo:
        progress.say(f"{len(todo)} run(s) to do, {min(jobs, len(todo))} at a time; results under {root}")

    def one(i: int) -> None:
        run = runs[i]
        t: Targets = targets[run.variant]
        progress.started(run)
        namespace = f"ablate{os.getpid()}n{i}"
        try:
            result = execute(
                run,
                run.variant.path(path),
                t,
                shared,
                root / run.folder(shared),
                namespace,
                timeout_s,
                on_progress=lambda f: progress.progress(run, f),
            )
        except Exception as exc:  # a broken run must not stop the study
            result = AblationResult(
                run.name,
                run.scene,
                run.seed,
                combo_name(run.modules),
                run.variant.label,
                "failed",
                str(root / run.folder(shared)),
                error=f"{type(exc).__name__}: {exc}",
            )
        results[i] = result
        progress.ended(run, result)

    with ThreadPoolExecutor(max_workers=jobs) as pool:
        list(pool.map(one, todo))
    return [r for r in results if r is not None]
