"""`trailflow track` end to end on TUD-Stadtmitte (640x480, YOLOX-Nano): frames/s and CPU ms a frame.

    .venv/bin/python benchmarks/track_speed.py [--base REF] [--rounds 3] [--out FILE]

Each round runs the command of this checkout and of ``--base`` (a git ref, checked out in a
temporary worktree; default: the last commit that `main` of the lead's repository and this one
share, ``git merge-base HEAD origin/main``, else ``HEAD~1``), one after the other, with its defaults (selfie masks),
with ``--no-masks``, and with ``--threads 2``. Reported per configuration: the medians over the
rounds of the frames per CPU second (process time of the detect-and-track loop, as the command
prints it: what a machine shared with other work inflates least), CPU ms a frame, wall frames/s
(meaningful only when the load average is well below the 2 cores), the ratio to the base in the
same run, and MOTA / IDF1 against the MOT15 ground truth. The load average before and after goes
into the JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CLIP = ROOT / ".." / "shared" / "data" / "real" / "tud-stadtmitte"
MODEL = ROOT / ".." / "shared" / "data" / "models" / "yolox_nano.onnx"
CONFIGS = {"defaults (selfie masks)": [], "--no-masks": ["--no-masks"], "--threads 2": ["--threads", "2"]}


def git(*args: str, cwd: Path = ROOT) -> str:
    return subprocess.run(["git", *args], cwd=cwd, check=True, capture_output=True, text=True).stdout.strip()


def default_base() -> str:
    """The commit this clone branched from the lead's `main`, else (no such remote) the one before HEAD."""
    try:
        return git("merge-base", "HEAD", "origin/main")
    except subprocess.CalledProcessError:
        return "HEAD~1"


def track(checkout: Path, extra: list[str]) -> dict:
    """One `trailflow track` run of ``checkout`` (its own code, this interpreter): its summary."""
    with tempfile.TemporaryDirectory() as tmp:
        summary = Path(tmp) / "summary.json"
        cmd = [sys.executable, "-m", "runtime.cli", "track", str(CLIP / "video.mp4"), "-o", str(Path(tmp) / "r.txt")]
        cmd += ["--model", str(MODEL), "--gt", str(CLIP / "gt.txt"), "--metrics-json", str(summary), *extra]
        # the models by name from ../shared/data, whichever checkout runs (a worktree has none beside it)
        env = dict(os.environ, PYTHONPATH=str(checkout), TRAILFLOW_MODEL_PATH=str(MODEL.parent.resolve()))
        subprocess.run(cmd, cwd=checkout, env=env, check=True, stdout=subprocess.DEVNULL)
        return json.loads(summary.read_text())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", help="git ref to compare with (default: merge-base of HEAD and origin/main, else HEAD~1)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "track_speed.json")
    args = ap.parse_args()
    if not (CLIP / "video.mp4").is_file() or not MODEL.is_file():
        print(f"(skipped: {CLIP.resolve()} or {MODEL.resolve()} not found)")
        return 0
    base = git("rev-parse", args.base or default_base())
    head = git("rev-parse", "HEAD")
    load_before = os.getloadavg()[0]
    runs: dict[tuple[str, str], list[dict]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        worktree = Path(tmp) / "base"
        git("worktree", "add", "--detach", str(worktree), base)
        try:
            for r in range(args.rounds):
                for name, extra in CONFIGS.items():
                    for side, checkout in (("base", worktree), ("this", ROOT)):
                        runs.setdefault((name, side), []).append(track(checkout, extra))
                print(f"  round {r + 1}/{args.rounds} done, load {os.getloadavg()[0]:.1f}", flush=True)
        finally:
            git("worktree", "remove", "--force", str(worktree))
    rows = []
    for (name, side), summaries in runs.items():
        cpu_fps = statistics.median(s["cpu_fps"] for s in summaries)
        rows.append(
            dict(
                config=name,
                code=side,
                cpu_fps=cpu_fps,
                cpu_ms_per_frame=1000 / cpu_fps,
                wall_fps=statistics.median(s["end_to_end_fps"] for s in summaries),
                mota=summaries[0]["metrics"]["mota"],
                idf1=summaries[0]["metrics"]["idf1"],
                rounds=[{k: s[k] for k in ("cpu_fps", "end_to_end_fps", "detect_ms", "track_ms")} for s in summaries],
            )
        )
    load_after = os.getloadavg()[0]
    print(f"\n`trailflow track` on TUD-Stadtmitte, 179 frames 640x480, YOLOX-Nano; medians of {args.rounds} rounds")
    print(f"base {base[:10]}, this {head[:10]}; load average {load_before:.1f} -> {load_after:.1f}")
    print(f"{'config':24} {'code':5} {'fps/CPU s':>9} {'CPU ms/f':>8} {'x base':>6} {'wall fps':>8} {'MOTA':>6} IDF1")
    for r in rows:
        b = next(o for o in rows if o["config"] == r["config"] and o["code"] == "base")
        r["cpu_fps_x_base"] = r["cpu_fps"] / b["cpu_fps"]
        print(
            f"{r['config']:24} {r['code']:5} {r['cpu_fps']:9.1f} {r['cpu_ms_per_frame']:8.1f} "
            f"{r['cpu_fps_x_base']:6.2f} {r['wall_fps']:8.1f} {r['mota']:6.3f} {r['idf1']:6.3f}"
        )
    result = dict(base=base, head=head, rounds=args.rounds, load_avg_1m=[load_before, load_after], rows=rows)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
