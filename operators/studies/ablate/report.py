"""A study's results as Table I: mean ± std over seeds, printed, as CSV and JSON, and as a bar chart.

Lower is better; the lowest mean of each scene is marked. ``compare_text`` sets the paper's
Table I beside ours with the rank order of the combinations in both (and Kendall's tau between
them): the paper's units differ from ours, so ranks are what compare.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from operators.studies.ablate.paper import TABLE_I
from operators.studies.ablate.runs import AblationResult

TIE = 1e-9  # means closer than this are tied


@dataclass
class Cell:
    values: list[float]  # one per seed that finished with SLAM holding
    seeds: list[int] = field(default_factory=list)  # the seed of each value
    collisions: list[int] = field(default_factory=list)  # map users driving into furniture, per seed
    broken: int = 0  # seeds whose SLAM broke: reported, not in the mean

    @property
    def n(self) -> int:
        return len(self.values)

    @property
    def mean(self) -> float:
        return float(np.mean(self.values)) if self.values else math.nan

    @property
    def std(self) -> float:
        """Sample standard deviation over seeds (0 for a single seed)."""
        return float(np.std(self.values, ddof=1)) if self.n > 1 else 0.0

    @property
    def hit(self) -> float:
        """Mean over seeds of the map users who drive into furniture."""
        return float(np.mean(self.collisions)) if self.collisions else math.nan


@dataclass
class Table:
    """Rows (combination, variant) x scene columns of the fused map's index.

    With a ``reference`` variant (the oracle), every other row's index is also given as a ratio
    to the reference's index of the same combination, scene and seed.
    """

    scenes: list[str]
    rows: list[tuple[str, str]]
    cells: dict[tuple[str, str, str], Cell]
    baseline: dict[str, Cell]
    seeds: list[int]
    failed: list[AblationResult] = field(default_factory=list)
    broken: list[AblationResult] = field(default_factory=list)  # runs whose SLAM broke
    reference: str | None = None  # the variant the others are measured against
    users: int = 0  # map users per run

    def cell(self, row: tuple[str, str], scene: str) -> Cell:
        return self.cells.get((*row, scene), Cell([]))

    def ratios(self, row: tuple[str, str], scene: str) -> dict[int, float]:
        """Per seed, the row's index over the reference's (same combination, scene and seed)."""
        if self.reference is None or row[1] == self.reference:
            return {}
        ours = self.cell(row, scene)
        ref = self.cell((row[0], self.reference), scene)
        by_seed = dict(zip(ref.seeds, ref.values))
        return {s: v / by_seed[s] for s, v in zip(ours.seeds, ours.values) if by_seed.get(s, 0) > 0}

    def ratio(self, row: tuple[str, str], scene: str) -> float:
        """The mean of :meth:`ratios` (nan without a reference seed to compare)."""
        r = self.ratios(row, scene)
        return float(np.mean(list(r.values()))) if r else math.nan

    def best(self, scene: str) -> list[tuple[str, str]]:
        """The row(s) with the lowest mean in ``scene`` (ties all count)."""
        means = {r: self.cell(r, scene).mean for r in self.rows}
        finite = [m for m in means.values() if not math.isnan(m)]
        if not finite:
            return []
        low = min(finite)
        return [r for r, m in means.items() if not math.isnan(m) and m <= low + TIE]

    def ranks(self, scene: str, variant: str) -> list[list[str]]:
        """Combinations of one variant, best first, tied ones grouped."""
        means = sorted(((self.cell(r, scene).mean, r[0]) for r in self.rows if r[1] == variant), key=lambda mc: mc[0])
        groups: list[list[str]] = []
        last = None
        for mean, combo in means:
            if math.isnan(mean):
                continue
            if last is not None and mean <= last + TIE:
                groups[-1].append(combo)
            else:
                groups.append([combo])
                last = mean
        return groups


def build_table(
    results: list[AblationResult],
    scenes: list[str],
    combos: list[str],
    variants: list[str],
    seeds: list[int],
    reference: str | None = None,
) -> Table:
    cells: dict[tuple[str, str, str], Cell] = {}
    baseline: dict[str, Cell] = {s: Cell([]) for s in scenes}
    seen_baseline: set[tuple[str, int]] = set()
    for r in results:
        cell = cells.setdefault((r.combo, r.variant, r.scene), Cell([]))
        if r.status == "slam_broke":
            cell.broken += 1
        if r.status != "ok":
            continue
        cell.values.append(r.index)
        cell.seeds.append(r.seed)
        cell.collisions.append(r.collisions)
        if (r.scene, r.seed) not in seen_baseline and not math.isnan(r.baseline):
            seen_baseline.add((r.scene, r.seed))
            baseline[r.scene].values.append(r.baseline)
    rows = [(c, v) for v in variants for c in combos]
    by = {status: [r for r in results if r.status == status] for status in ("failed", "slam_broke")}
    users = max((r.users for r in results if r.status == "ok"), default=0)
    return Table(scenes, rows, cells, baseline, seeds, by["failed"], by["slam_broke"], reference, users)


def _label(row: tuple[str, str]) -> str:
    return f"{row[0]} [{row[1]}]" if row[1] else row[0]


def _fmt(cell: Cell, marked: bool) -> str:
    if not cell.n:
        return "SLAM broke" if cell.broken else "failed"
    text = f"{cell.mean:.3f} ± {cell.std:.3f}" if cell.n > 1 else f"{cell.mean:.3f}"
    text += f" ({cell.broken} broke)" if cell.broken else ""
    return text + (" *" if marked else "")


def _nan_or(value: float, fmt: str) -> str:
    return "" if math.isnan(value) else format(value, fmt)


def table_text(table: Table, paper: bool = False) -> str:
    """The printed table; with ``paper``, the paper's Table I beside it.

    Each scene has the index, ``hit`` (map users of the fused map who drive into furniture, mean
    over seeds) and, with a reference variant, ``x REF`` (the index over the reference's).
    """
    paper_scenes = [s for s in table.scenes if s in TABLE_I["SfM"]]
    best = {s: table.best(s) for s in table.scenes}
    ref = table.reference
    users = f"{table.users} " if table.users else ""
    lines = [
        f"map-quality index of the fused map [m], lower is better; mean ± std over "
        f"{len(table.seeds)} seed(s) {table.seeds}; * lowest in its column",
        f"hit: of the {users}conservative map users, those who drive into furniture, mean over seeds "
        "(the index does not charge them: read both, docs/map_quality.md)",
    ]
    if ref:
        lines.append(f"x {ref}: the index over the {ref} reference's of the same combination, scene and seed, mean")
    head = ["modules"]
    for s in table.scenes:
        head += [s, "hit"] + ([f"x {ref}"] if ref else [])
    body = []
    for row in [*table.rows, None]:
        if row is None:  # the map that knows nothing
            line = ["(knows nothing)"]
            for s in table.scenes:
                line += [_fmt(table.baseline[s], False), ""] + ([""] if ref else [])
        else:
            line = [_label(row)]
            for s in table.scenes:
                c = table.cell(row, s)
                line += [_fmt(c, row in best[s]), _nan_or(c.hit, ".1f")]
                line += [_nan_or(table.ratio(row, s), ".2f")] if ref else []
        body.append(line)
    widths = [max(len(r[i]) for r in [head, *body]) for i in range(len(head))]
    for k, line in enumerate([head, *body]):
        text = "  ".join(v.ljust(w) if i == 0 else v.rjust(w) for i, (v, w) in enumerate(zip(line, widths)))
        if paper:
            row = table.rows[k - 1] if 0 < k <= len(table.rows) else None
            values = TABLE_I.get(row[0], {}) if row else {}
            text += ("   | paper " if k == 0 else "   |       ") + "".join(
                f"{s:>7}" if k == 0 else (f"{values[s]:7.2f}" if s in values else f"{'':7}") for s in paper_scenes
            )
        lines.append(text.rstrip())
    for r in table.broken:
        lines.append(f"SLAM broke: {r.run} ({r.error}); log {r.folder}/run.log")
    for r in table.failed:
        lines.append(f"failed: {r.run} ({r.error or 'no result'}); log {r.folder}/run.log")
    if paper:
        lines += ["", "rank order, best first ('=' ties; Kendall's tau between ours and the paper's):"]
        for variant in dict.fromkeys(v for _, v in table.rows):
            for s in paper_scenes:
                ours = table.ranks(s, variant)
                combos = [c for g in ours for c in g if c in TABLE_I]
                theirs = _paper_ranks(s, combos)
                tag = f"{s} [{variant}]" if variant else s
                lines.append(f"  {tag:<6} ours : {_order(ours)}")
                tau = _tau(table, s, variant, combos)
                tau_text = "n/a (ours all tied, or fewer than 2)" if math.isnan(tau) else f"{tau:+.2f}"
                lines.append(f"  {'':<6} paper: {_order(theirs)}   tau {tau_text}")
    return "\n".join(lines)


def _paper_ranks(scene: str, combos: list[str]) -> list[list[str]]:
    return [[c] for c in sorted(combos, key=lambda c: TABLE_I[c][scene])]


def _order(groups: list[list[str]]) -> str:
    return " < ".join(" = ".join(g) for g in groups) or "(no results)"


def _tau(table: Table, scene: str, variant: str, combos: list[str]) -> float:
    from scipy.stats import kendalltau

    if len(combos) < 2:
        return math.nan
    ours = [table.cell((c, variant), scene).mean for c in combos]
    return float(kendalltau(ours, [TABLE_I[c][scene] for c in combos]).statistic)


def write_csv(table: Table, path: Path) -> None:
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["modules", "variant", "scene", "mean", "std", "n", "values", "hit", "slam_broke", "ratio", "paper"])
        for row in table.rows:
            for s in table.scenes:
                c = table.cell(row, s)
                w.writerow(
                    [
                        row[0],
                        row[1],
                        s,
                        f"{c.mean:.6f}",
                        f"{c.std:.6f}",
                        c.n,
                        ";".join(f"{v:.6f}" for v in c.values),
                        _nan_or(c.hit, ".2f"),
                        c.broken,
                        _nan_or(table.ratio(row, s), ".4f"),
                        TABLE_I.get(row[0], {}).get(s, ""),
                    ]
                )
        for s in table.scenes:
            c = table.baseline[s]
            w.writerow(
                [
                    "(knows nothing)",
                    "",
                    s,
                    f"{c.mean:.6f}",
                    f"{c.std:.6f}",
                    c.n,
                    ";".join(f"{v:.6f}" for v in c.values),
                    "",
                    "",
                    "",
                    "",
                ]
            )


def write_json(table: Table, results: list[AblationResult], path: Path, meta: dict) -> None:
    cells = [
        {
            "modules": r[0],
            "variant": r[1],
            "scene": s,
            "mean": table.cell(r, s).mean,
            "std": table.cell(r, s).std,
            "n": table.cell(r, s).n,
            "values": table.cell(r, s).values,
            "seeds": table.cell(r, s).seeds,
            "collisions": table.cell(r, s).collisions,
            "slam_broke": table.cell(r, s).broken,
            "ratio": table.ratio(r, s),
            "ratios": table.ratios(r, s),
            "lowest": r in table.best(s),
        }
        for r in table.rows
        for s in table.scenes
    ]
    variants = list(dict.fromkeys(v for _, v in table.rows))
    ranks = {v or "-": {s: table.ranks(s, v) for s in table.scenes} for v in variants}
    data = {
        **meta,
        "scenes": table.scenes,
        "seeds": table.seeds,
        "cells": cells,
        "baseline": {s: {"mean": c.mean, "std": c.std, "n": c.n} for s, c in table.baseline.items()},
        "ranks": ranks,
        "reference": table.reference,
        "users": table.users,
        "paper": TABLE_I,
        "runs": [asdict(r) for r in results],
    }
    path.write_text(json.dumps(data, indent=2, allow_nan=True) + "\n", encoding="utf-8")


def plot(table: Table, path: Path) -> None:
    """Grouped bars: one group per scene, one bar per row, std as error bars, lowest starred."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(table.rows)
    width = 0.8 / max(n, 1)
    fig, ax = plt.subplots(figsize=(max(6.0, 1.2 + 0.35 * n * len(table.scenes)), 4.0))
    colours = plt.get_cmap("tab10" if n <= 10 else "tab20")
    x = np.arange(len(table.scenes))
    for i, row in enumerate(table.rows):
        cells = [table.cell(row, s) for s in table.scenes]
        means = [c.mean for c in cells]
        ax.bar(
            x - 0.4 + (i + 0.5) * width,
            means,
            width,
            yerr=[c.std for c in cells],
            capsize=2,
            label=_label(row),
            color=colours(i % colours.N),
        )
        for j, s in enumerate(table.scenes):
            if row in table.best(s):
                ax.annotate(
                    "*",
                    (x[j] - 0.4 + (i + 0.5) * width, means[j] + cells[j].std),
                    ha="center",
                    va="bottom",
                    fontsize=12,
                )
    for j, s in enumerate(table.scenes):
        if table.baseline[s].n:
            ax.hlines(
                table.baseline[s].mean,
                x[j] - 0.42,
                x[j] + 0.42,
                colors="grey",
                linestyles="dashed",
                label="knows nothing" if j == 0 else None,
            )
    ax.set_xticks(x, table.scenes)
    ax.set_ylabel("map-quality index [m] (lower is better)")
    ax.set_title(f"fused map per module combination, {len(table.seeds)} seed(s)")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
