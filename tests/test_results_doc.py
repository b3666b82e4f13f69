"""docs/results.md and README's generated blocks are exactly what scripts/make_results.py makes
from the committed benchmarks/results/*.json: a number in the docs cannot drift from its JSON."""

from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path
from types import ModuleType

ROOT = Path(__file__).resolve().parents[1]


def make_results() -> ModuleType:
    """scripts/ is not a package: load the generator from its file."""
    spec = importlib.util.spec_from_file_location("make_results", ROOT / "scripts" / "make_results.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_committed_docs_match_the_committed_json() -> None:
    mr = make_results()
    assert mr.load_results(ROOT), "no benchmarks/results/*.json committed"
    for rel, expected in mr.render(ROOT).items():
        actual = (ROOT / rel).read_text(encoding="utf-8")
        assert actual == expected, f"{rel} is out of date: run .venv/bin/python scripts/make_results.py"


def test_generator_rewrites_only_between_markers_and_reports_every_result(tmp_path: Path) -> None:
    mr = make_results()
    shutil.copytree(ROOT / "benchmarks" / "results", tmp_path / "benchmarks" / "results")
    (tmp_path / "docs").mkdir()
    readme = (
        "# x\n\nbefore\n<!-- demo:begin -->\nold\n<!-- demo:end -->\n"
        "<!-- results:begin -->\nstale\n<!-- results:end -->\n<!-- table1:begin -->\nold table\n<!-- table1:end -->\n"
        "after\n"
    )
    (tmp_path / "README.md").write_text(readme, encoding="utf-8")
    (tmp_path / "benchmarks" / "results" / "newbench.json").write_text(json.dumps({"rows": []}), encoding="utf-8")
    (tmp_path / "benchmarks" / "results" / "hog_I_s0.json").write_text("[]", encoding="utf-8")  # a cache

    out = mr.render(tmp_path)

    new_readme = out[mr.README]
    assert new_readme.startswith("# x\n\nbefore\n<!-- demo:begin -->\n")
    assert new_readme.endswith("<!-- table1:end -->\nafter\n")
    assert "stale" not in new_readme and "\nold\n" not in new_readme and "old table" not in new_readme
    assert mr.headline(mr.load_results(tmp_path)) in new_readme
    doc = out[mr.RESULTS_DOC]
    assert "benchmarks/results/newbench.json" in doc  # a result with no table is named, not dropped
    assert "hog_I_s0" not in doc
    for name in mr.load_results(ROOT):
        assert f"benchmarks/{name}.py" in doc or f"`{name}`" in doc
