"""Map-quality results as a table (text, CSV, JSON) and as files (maps, pictures with journeys).

Shared by ``trailflow eval`` and the ``MapQuality`` sink so both report the same way.
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
from dataclasses import asdict
from pathlib import Path

from operators.evaluate.quality import Evaluation, MapResult
from operators.mapping import picture
from operators.mapping.gridmap import save_map_server
from operators.messages import GridMap, MapScore, MapScores

COLUMNS = ("rank", "map", "index_m", "failures", "collisions", "users", "length_ratio", "error_reached_m")
ORACLE_COLOUR, USER_COLOUR = (0, 160, 0), (0, 0, 230)  # BGR: oracle green, user red


def to_message(ev: Evaluation, results: list[MapResult], truth_name: str) -> MapScores:
    """The dataflow message for a finished scoring (``results`` already sorted best first)."""
    return MapScores(
        truth=truth_name,
        radius=ev.radius,
        users=ev.users,
        seed=ev.seed,
        unknown=ev.unknown,
        scores=[r.score for r in results],
        baseline=float(ev.penalty.mean()),
        penalty=ev.penalty_rule,
        region=ev.region.round(3).tolist(),
    )


def _rows(scores: list[MapScore]) -> list[list]:
    return [
        [i + 1, s.source, s.index, s.failures, s.collisions, s.users, s.length_ratio, s.error_reached]
        for i, s in enumerate(scores)
    ]


def _fmt(v) -> str:
    if isinstance(v, float):
        return "-" if math.isnan(v) else f"{v:.3f}"
    return str(v)


def table_text(msg: MapScores) -> str:
    """A fixed-width table, best map first, with the settings it was scored under."""
    head = ["#", "map", "index [m]", "failures", "collisions", "users", "length ratio", "error reached [m]"]
    body = [[_fmt(v) for v in row] for row in _rows(msg.scores)]
    widths = [max(len(r[i]) for r in [head, *body]) for i in range(len(head))]
    lines = [
        f"map quality vs {msg.truth}: {msg.users} users, seed {msg.seed}, radius {msg.radius} m, "
        f"unknown = {msg.unknown}, penalty = {msg.penalty}; lower index is better, every user "
        f"failing scores {_fmt(msg.baseline)}; collisions: users driving into furniture, not charged by the index"
    ]
    if msg.alignment:
        lines.append(msg.alignment)
    if msg.slam:
        lines.append(f"SLAM broke: {msg.slam}; the scores measure that, not the mappers")
    if msg.error:
        lines.append(f"error: {msg.error}")
    lines.append("  ".join(h.rjust(w) if i != 1 else h.ljust(w) for i, (h, w) in enumerate(zip(head, widths))))
    for r in body:
        lines.append("  ".join(v.rjust(w) if i != 1 else v.ljust(w) for i, (v, w) in enumerate(zip(r, widths))))
    return "\n".join(lines)


def table_csv(msg: MapScores) -> str:
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(COLUMNS)
    for row in _rows(msg.scores):
        writer.writerow(["" if isinstance(v, float) and math.isnan(v) else v for v in row])
    return out.getvalue()


def table_json(msg: MapScores) -> str:
    """Settings and rows; NaN (no user reached the goal) becomes null."""

    def clean(d: dict) -> dict:
        return {k: None if isinstance(v, float) and math.isnan(v) else v for k, v in d.items()}

    data = clean({k: v for k, v in asdict(msg).items() if k not in ("header", "scores")})
    data["maps"] = [clean(asdict(s)) for s in msg.scores]
    return json.dumps(data, indent=2, allow_nan=False)


def safe_name(source: str) -> str:
    """A file-name stem for a map source name."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", source).strip("._") or "map"


def write_outputs(
    out_dir: str | Path,
    ev: Evaluation,
    results: list[MapResult],
    grids: dict[str, GridMap],
    msg: MapScores,
    draw: int = 3,
) -> list[Path]:
    """Write every map (YAML + PGM + PNG with the first ``draw`` journeys), the truth with its
    oracle paths, overview.png (them all side by side), and scores.json / scores.csv. Returns the
    files written. Every picture shows the same area: what the maps know, where the observer went."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    view = picture.known_view(list(grids.values())) or picture.known_view([ev.truth])
    oracle = picture.Overlay("oracle's journeys", ORACLE_COLOUR, list(ev.oracle[:draw]))
    save_map_server(ev.truth, out / "truth.yaml")
    pictures = [picture.draw(ev.truth, f"truth ({msg.truth})", view, [oracle])]
    picture.save(pictures[0].image, out / "truth.png")
    written += [out / "truth.yaml", out / "truth.pgm", out / "truth.png"]
    used = {"truth", "scores"}
    for result in results:
        name = base = safe_name(result.score.source)
        k = 1
        while name in used:  # two sources with the same file name, or one called "truth"
            k += 1
            name = f"{base}_{k}"
        used.add(name)
        grid = grids[result.score.source]
        save_map_server(grid, out / f"{name}.yaml")
        journeys = result.journeys[:draw]
        overlays = [
            picture.Overlay("oracle's journeys", ORACLE_COLOUR, [j.oracle for j in journeys]),
            picture.Overlay("map users' journeys", USER_COLOUR, [j.path for j in journeys]),
        ]
        s = result.score
        title = f"{s.source} map, version {s.map_version}: index {s.index:.3f} m, {s.failures}/{s.users} failing"
        pictures.append(picture.draw(grid, title, view, overlays))
        picture.save(pictures[-1].image, out / f"{name}.png")
        written += [out / f"{name}.yaml", out / f"{name}.pgm", out / f"{name}.png"]
    picture.save(picture.overview(pictures), out / "overview.png")
    return written + [out / "overview.png"] + write_scores(out, msg)


def write_scores(out_dir: str | Path, msg: MapScores) -> list[Path]:
    """scores.json and scores.csv alone: also when nothing could be scored (``msg.error`` says why)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "scores.json").write_text(table_json(msg) + "\n", encoding="utf-8")
    (out / "scores.csv").write_text(table_csv(msg), encoding="utf-8")
    return [out / "scores.json", out / "scores.csv"]
