"""A recorded run: the fusion's inputs for one synthetic scene, made in-process without Zenoh.

Two stages, so the expensive one runs once. :func:`perceive` runs the perception chain
(``OracleSlam`` or ``MonoSlam``, ``HumanDetector``, ``HumanTracker``) as plain operator classes on
a scene from the sim's disk cache and keeps SLAM's outputs and the tracks in arrival order (a
:class:`Perception`, picklable). MonoSlam runs its back end inline (deterministic), with the
detector's masks and the sim's wheel odometry, as ``dataflow.yaml`` wires it; its map is
in its own frame, so the perception keeps the true camera poses to align it to the truth by.
:func:`map_evidence` feeds that into the three mappers and keeps what the fusion would receive
(a :class:`Recording`). Tests replay a recording into
:class:`TraversabilityFusion` (re-projection must equal a rebuild), the re-projection benchmark
scales it, and ``benchmarks/table1.py`` fuses one perception run per scene and seed for every
module combination instead of running the whole graph once per combination.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

from operators.geometry import inv
from operators.mapping.ho3 import Ho3Mapper
from operators.mapping.pfh import PfhMapper
from operators.mapping.sfm import SfmMapper
from operators.messages import FrameTruth, GridMap
from operators.perception.detect import HumanDetector
from operators.perception.track import HumanTracker
from operators.sim import load_scene, render_cached
from operators.sim.operator import odometry_messages
from operators.slam import MonoSlam
from operators.slam.oracle import OracleSlam
from runtime.messages import Message
from runtime.operator import Operator

SLAM_PORTS = ("keyframes", "map_points", "pose_graph")
PERCEPTION_PORTS = ("pose", *SLAM_PORTS, "tracks")
EVIDENCE = {"sfm": ("sfm", "evidence"), "pfh": ("pfh", "evidence"), "ho3": ("ho3", "verdicts")}


@dataclass
class Perception:
    """SLAM's outputs and the tracker's, as (port, message) in arrival order; ``(END, index)``
    closes each frame. With the scene's true map, and, when SLAM works in its own frame, the true
    camera poses in the truth map's frame (``true_poses``, one ``FrameTruth`` a frame)."""

    log: list[tuple[str, Any]] = field(default_factory=list)
    truth: GridMap | None = None
    frames: int = 0
    fps: float = 30.0
    true_poses: list[FrameTruth] = field(default_factory=list)


END = "end_of_frame"


@dataclass
class Recording:
    """The fusion's inputs as (port, message) in arrival order, and the scene's true map."""

    log: list[tuple[str, Message]] = field(default_factory=list)
    truth: GridMap | None = None
    frames: int = 0
    true_poses: list[FrameTruth] = field(default_factory=list)  # as in :class:`Perception`

    def alignment_inputs(self) -> Iterator[tuple[str, Message]]:
        """What ``MapQuality`` with ``align: trajectory`` needs: SLAM's keyframes and their
        corrections, then the true poses (none when SLAM works in the truth's frame)."""
        if self.true_poses:
            yield from ((p, m) for p, m in self.log if p in ("keyframes", "pose_graph"))
            yield from (("true_pose", m) for m in self.true_poses)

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


def perceive(
    scene: str = "I",
    seed: int = 0,
    duration_s: float | None = None,
    detector: dict[str, Any] | None = None,
    slam: dict[str, Any] | None = None,
    tracker: dict[str, Any] | None = None,
    cache_dir: str | None = None,
    slam_class: str = "OracleSlam",
) -> Perception:
    """Run SLAM, detection and tracking on every frame of a scene; ``detector``/``slam``/``tracker``
    are operator params (detector default: the oracle backend; ``every_n`` thins it); ``slam_class``
    is ``OracleSlam`` or ``MonoSlam``."""
    if slam_class not in ("OracleSlam", "MonoSlam"):
        raise ValueError(f"slam_class {slam_class!r}: OracleSlam or MonoSlam")
    sc = load_scene(scene, seed=seed, duration_s=duration_s)
    clip = render_cached(sc, cache_dir)
    det_params = {"backend": "oracle", **(detector or {})}
    mono = slam_class == "MonoSlam"
    if mono:
        slam_op = MonoSlam({**(slam or {}), "synchronous": True, "wait_for_humans": False, "out_dir": None})
        odometry = odometry_messages(sc.odometry(), sc.fps)
        to_anchor = inv(sc.anchor(0))
    else:
        slam_op = OracleSlam({"scene": scene, "seed": seed, "fps": sc.fps, **(slam or {})})
    detect, track = HumanDetector(det_params), HumanTracker({"fps": sc.fps, **(tracker or {})})
    for op in (slam_op, detect, track):
        op.setup()
    out = Perception(truth=sc.truth_grid(0.1, frame="anchor"), fps=sc.fps)
    oracle_detector = det_params["backend"] == "oracle"
    try:
        for n, (frame, truth) in enumerate(clip.frames()):
            out.frames += 1
            detect.on_input("frames", frame)
            if oracle_detector:
                detect.on_input("truth", truth)
            humans = [m for _, m in _drain(detect)]
            if mono:  # masks and odometry before the frame, as the graph's waits arrange
                for msg in humans:
                    slam_op.on_input("humans", msg)
                odometry[n].header.stamp_ns = frame.header.stamp_ns
                slam_op.on_input("odometry", odometry[n])
                slam_op.on_input("frames", frame)
                out.true_poses.append(FrameTruth(frame_index=frame.index, T_world_cam=to_anchor @ truth.T_world_cam))
            else:
                slam_op.on_input("truth", truth)
            slam_out = _drain(slam_op)
            track.on_input("frames", frame)
            for port, msg in slam_out:
                if port == "pose":
                    track.on_input("pose", msg)
            for msg in humans:
                track.on_input("humans", msg)
            out.log += [(p, m) for p, m in slam_out if p in PERCEPTION_PORTS]
            out.log += [("tracks", m) for _, m in _drain(track)]
            out.log.append((END, frame.index))
        slam_op.finish()  # MonoSlam's last global optimisation, if any
        out.log += [(p, m) for p, m in _drain(slam_op) if p in PERCEPTION_PORTS]
    finally:
        slam_op.teardown()
    return out


def map_evidence(
    perception: Perception, mappers: dict[str, dict[str, Any]] | None = None, sfm_every: int = 15
) -> Recording:
    """Feed a perception run into SfM, PfH and HO3 (``mappers``: their params by name); SfM
    publishes every ``sfm_every`` frames, as its timer would."""
    mappers = mappers or {}
    ops = {
        "sfm": SfmMapper(dict(mappers.get("sfm", {}))),
        "pfh": PfhMapper({"fps": perception.fps, **mappers.get("pfh", {})}),
        "ho3": Ho3Mapper(dict(mappers.get("ho3", {}))),
    }
    for op in ops.values():
        op.setup()
    rec = Recording(truth=perception.truth, frames=perception.frames, true_poses=perception.true_poses)
    for port, msg in perception.log:
        if port == END:
            if msg % sfm_every == 0:
                ops["sfm"].publish()
            _collect(ops, rec)
            continue
        for op in ops.values():
            if port in op.INPUTS:
                op.on_input(port, msg)
        if port in SLAM_PORTS:
            rec.log.append((port, msg))
    ops["sfm"].publish()
    _collect(ops, rec)
    return rec


def record(
    scene: str = "I",
    seed: int = 0,
    duration_s: float | None = None,
    detector: dict[str, Any] | None = None,
    slam: dict[str, Any] | None = None,
    cache_dir: str | None = None,
    sfm_every: int = 15,
) -> Recording:
    """Perception and the mappers on a scene, in one go; ``detector``/``slam`` are operator params."""
    return map_evidence(perceive(scene, seed, duration_s, detector, slam, cache_dir=cache_dir), sfm_every=sfm_every)


def _collect(ops: dict[str, Operator], rec: Recording) -> None:
    for module, (name, port) in EVIDENCE.items():
        rec.log += [(module, m) for p, m in _drain(ops[name]) if p == port]
