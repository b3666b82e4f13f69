"""A recorded run: the fusion's inputs for one synthetic scene, made in-process without Zenoh.

The perception chain (``OracleSlam``, ``HumanDetector``, ``HumanTracker``) and the three mappers
run as plain operator classes on a scene from the sim's disk cache; what the fusion would receive
is kept in arrival order. Tests replay it into :class:`TraversabilityFusion` (re-projection must
equal a rebuild), the re-projection benchmark scales it, and tuning runs on it without paying for
perception again. The live graph (``dataflow.yaml``) is what produces the reported scores.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Iterable

from operators.detect import HumanDetector
from operators.ho3 import Ho3Mapper
from operators.messages import GridMap
from operators.oracle import OracleSlam
from operators.pfh import PfhMapper
from operators.sfm import SfmMapper
from operators.sim import load_scene, render_cached
from operators.track import HumanTracker
from runtime.messages import Message
from runtime.operator import Operator

SLAM_PORTS = ("keyframes", "map_points", "pose_graph")
EVIDENCE = {"sfm": ("sfm", "evidence"), "pfh": ("pfh", "evidence"), "ho3": ("ho3", "verdicts")}


@dataclass
class Recording:
    """The fusion's inputs as (port, message) in arrival order, and the scene's true map."""

    log: list[tuple[str, Message]] = field(default_factory=list)
    truth: GridMap | None = None
    frames: int = 0

    def replay(self, fusion: Operator, modules: Iterable[str] = ("sfm", "pfh", "ho3")) -> Operator:
        """Feed every message (evidence only of ``modules``) into a set-up fusion operator."""
        keep = set(modules)
        for port, msg in self.log:
            if port in SLAM_PORTS or port in keep:
                fusion.on_input(port, msg)
        return fusion


def _drain(op: Operator) -> list[tuple[str, Message]]:
    out = list(op.context.sent)
    op.context.sent.clear()
    return out


def record(scene: str = "I", seed: int = 0, duration_s: float | None = None, detector: dict[str, Any] | None = None,
           slam: dict[str, Any] | None = None, cache_dir: str | None = None, sfm_every: int = 15) -> Recording:
    """Run perception and the mappers on a scene; ``detector``/``slam`` are operator params."""
    sc = load_scene(scene, seed=seed, duration_s=duration_s)
    clip = render_cached(sc, cache_dir)
    det_params = {"backend": "oracle", **(detector or {})}
    ops = {
        "slam": OracleSlam({"scene": scene, "seed": seed, "fps": sc.fps, **(slam or {})}),
        "detect": HumanDetector(det_params),
        "track": HumanTracker({"fps": sc.fps}),
        "sfm": SfmMapper({}), "pfh": PfhMapper({"fps": sc.fps}), "ho3": Ho3Mapper({}),
    }
    for op in ops.values():
        op.setup()
    rec = Recording(truth=sc.truth_grid(0.1, frame="anchor"))
    oracle_detector = det_params["backend"] == "oracle"
    for frame, truth in clip.frames():
        rec.frames += 1
        ops["slam"].on_input("truth", truth)
        slam_out = _drain(ops["slam"])
        ops["detect"].on_input("frames", frame)
        if oracle_detector:
            ops["detect"].on_input("truth", truth)
        ops["track"].on_input("frames", frame)
        for port, msg in slam_out:
            if port == "pose":
                ops["track"].on_input("pose", msg)
        for _, msg in _drain(ops["detect"]):
            ops["track"].on_input("humans", msg)
        tracks = _drain(ops["track"])
        for port, msg in slam_out:
            for name in ("sfm", "pfh", "ho3"):
                if port in ops[name].INPUTS:
                    ops[name].on_input(port, msg)
            if port in SLAM_PORTS:
                rec.log.append((port, msg))
        for _, msg in tracks:
            ops["pfh"].on_input("tracks", msg)
            ops["ho3"].on_input("tracks", msg)
        if frame.index % sfm_every == 0:
            ops["sfm"].publish()
        _collect(ops, rec)
    ops["sfm"].publish()
    _collect(ops, rec)
    return rec


def _collect(ops: dict[str, Operator], rec: Recording) -> None:
    for module, (name, port) in EVIDENCE.items():
        rec.log += [(module, m) for p, m in _drain(ops[name]) if p == port]
