"""Regenerate the pictures of docs/scenes.md: a bird's-eye plan and a contact sheet of frames for
each built-in configuration (I, L, T). The images are not committed; run this to see them.

    .venv/bin/python scripts/make_docs_pictures.py [--out docs/images/scenes] [--seed 0]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from operators.sim import load_scene  # noqa: E402
from operators.sim.show import bird_eye, contact_sheet  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "images" / "scenes")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--people", type=int, default=4)
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for name in ("I", "L", "T"):
        scene = load_scene(name, seed=args.seed, people=args.people)
        bird_eye(scene, args.out / f"{name}.png")
        contact_sheet(scene, args.out / f"{name}_frames.png")
        print(args.out / f"{name}.png", args.out / f"{name}_frames.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
