"""What the mappers and the fusion share: following SLAM's map, pairing inputs by frame, publishing.

A :class:`SlamFollower` keeps a :class:`SlamMap` current from SLAM's ``keyframes``,
``map_points`` and ``pose_graph`` outputs, re-rasterises its map at once on every pose-graph
event (never re-running perception: observations are stored against keyframe and map-point ids)
and otherwise publishes it at ``rate_hz`` when something changed, and a last time at the end.
With an ``out_dir`` it writes its latest maps there every ``checkpoint_s`` while running (those
that changed) and all of them at the end, each file replaced whole: a run killed at any moment
leaves maps at most ``checkpoint_s + 1 / rate_hz`` old.
"""

from __future__ import annotations

from collections import OrderedDict, deque
from pathlib import Path
from typing import Any

import numpy as np

from operators.mapping import picture
from operators.mapping.gridmap import EvidenceGrid, save_map_server
from operators.mapping.slammap import SlamMap
from operators.messages import POSE_OK, CameraPose, GridMap, Intrinsics, Keyframe, MapPoints, PoseGraphUpdate, Tracks
from runtime.operator import Operator, Param, Port

SLAM_INPUTS = {
    "keyframes": Port(Keyframe, doc="SLAM keyframes (their poses anchor the observations)"),
    "map_points": Port(MapPoints, doc="SLAM map-point updates"),
    "pose_graph": Port(PoseGraphUpdate, optional=True, doc="loop closures / global BA: re-project at once"),
}
COMMON_PARAMS = {
    "resolution": Param(float, 0.1, "cell size of the grid, metres", gt=0),
    "rate_hz": Param(float, 2.0, "how often a changed map is published", gt=0),
    "out_dir": Param(
        (str, type(None)), None, "folder for the map(s), map_server YAML + PGM and PNG: checkpoints and the final ones"
    ),
    "merge_m": Param(
        float,
        0.2,
        "a keyframe this near a stored one of an earlier pass (and facing within merge_deg) is merged "
        "into it: a robot going round the same rooms keeps its stored keyframes bounded, metres (0: off)",
        ge=0,
    ),
    "merge_deg": Param(float, 15.0, "largest angle between the optical axes of merged keyframes, degrees", ge=0),
    "reach_m": Param(
        float,
        15.0,
        "evidence farther than this beyond the keyframes' bounding box is dropped: a far outlier map "
        "point must not stretch every grid, metres (0: no bound)",
        ge=0,
    ),
    "checkpoint_s": Param(
        float,
        5.0,
        "while running, write the maps that changed to out_dir this often, seconds (0: only at the end)",
        ge=0,
    ),
}
BAD_INPUT = (ValueError, TypeError, AttributeError, IndexError, KeyError)  # a message dropped, not a crash


def save_map(grid: GridMap, out_dir: str | Path) -> Path:
    """Write ``<source>.yaml`` + ``.pgm`` + ``.png`` into ``out_dir``; the YAML's path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{grid.source}.yaml"
    save_map_server(grid, path)
    title = f"{grid.source} map, version {grid.map_version}"
    picture.save(picture.draw(grid, title).image, path.with_suffix(".png"))
    return path


class SlamFollower(Operator):
    """Base of the mappers and the fusion; subclasses implement :meth:`observe` and :meth:`maps`.

    A mapper that sets :attr:`pairer` observes ``("frame", (tracks, pose))``, with SLAM's map as
    it was in that frame.
    """

    pairer: FramePairer | None = None

    def setup(self) -> None:
        p = self.params
        self.slam = SlamMap(p.merge_m, p.merge_deg)
        self.dirty = False
        self.rejected = 0
        self.reprojections = 0
        self.latest: dict[str, GridMap] = {}
        self.written: dict[str, GridMap] = {}  # by source: the map last written to out_dir
        self.write_failed = False
        self.every(1.0 / p.rate_hz, self.tick)
        if p.out_dir and p.checkpoint_s > 0:
            self.every(p.checkpoint_s, self.checkpoint)

    # ---- to implement ----
    def observe(self, port: str, msg: Any) -> bool:
        """Take one non-SLAM input (or one paired frame); True if the map changed."""
        raise NotImplementedError

    def maps(self) -> list[tuple[str, GridMap]]:
        """(output port, map) pairs to publish, rasterised from the current state."""
        raise NotImplementedError

    def grid(self) -> EvidenceGrid:
        """An empty grid for :meth:`maps`, bounded to ``reach_m`` around the keyframes."""
        r, kfs = self.params.reach_m, self.slam.keyframes
        if r <= 0 or not kfs:
            return EvidenceGrid(self.params.resolution)
        xy = np.array([T[:2, 3] for T in kfs.values()])
        lo, hi = xy.min(0) - r, xy.max(0) + r
        return EvidenceGrid(self.params.resolution, bounds=(lo[0], lo[1], hi[0], hi[1]))

    # ---- inputs ----
    def on_input(self, port: str, msg: Any) -> None:
        if self.pairer is None:
            self.take(port, msg)
            return
        try:
            ready = self.pairer.add(port, msg)
        except BAD_INPUT as exc:
            self.reject(port, exc)
            return
        for port, msg in ready:
            self.take(port, msg)

    def take(self, port: str, msg: Any) -> None:
        """Apply one input: a SLAM map update, or what :meth:`observe` takes."""
        try:
            if port == "keyframes":
                self.slam.add_keyframe(msg)
                return
            if port == "map_points":
                self.slam.update_points(msg)
                self.dirty = True
                return
            if port == "pose_graph":
                self.slam.apply(msg)
                self.reprojections += 1
                self.publish()
                return
            self.dirty |= bool(self.observe(port, msg))
        except BAD_INPUT as exc:
            self.reject(port, exc)

    def reject(self, port: str, exc: Exception) -> None:
        self.rejected += 1
        if self.rejected == 1 or self.rejected % 100 == 0:
            self.log.warning("dropped %d bad input(s); latest on %r: %s", self.rejected, port, exc)

    # ---- output ----
    def tick(self) -> None:
        if self.dirty:
            self.publish()

    def publish(self) -> None:
        self.dirty = False
        try:
            maps = self.maps()
        except Exception:  # a rasterisation bug must not stop the run: log it, keep the last maps
            self.log.exception("could not build the map(s); keeping the previous ones")
            return
        surveyed = np.array([T[:2, 3] for _, T in sorted(self.slam.keyframes.items())]).reshape(-1, 2)
        for port, grid in maps:
            grid.map_version = self.slam.map_version
            grid.surveyed = surveyed
            self.latest[grid.source] = grid
            self.send(port, grid)

    def checkpoint(self) -> None:
        """Write the maps published since the last write, so that a killed run leaves them on disk."""
        for grid in list(self.latest.values()):
            if self.written.get(grid.source) is not grid and grid.cells.size:
                self.write(grid)

    def finish(self) -> None:
        if self.pairer is not None:
            for port, msg in self.pairer.flush():
                self.take(port, msg)
        self.publish()
        if self.params.out_dir:
            self.write_failed = False  # the final maps' failures are told even if a checkpoint's were
            for grid in self.latest.values():
                if not grid.cells.size:  # nothing was ever seen (e.g. the camera failed at start)
                    self.log.warning("%s map is empty: not written", grid.source)
                    continue
                path = self.write(grid)
                if path is not None:
                    print(f"{type(self).__name__}: wrote {grid.source} map to {path} (+ .pgm, .png)", flush=True)

    def write(self, grid: GridMap) -> Path | None:
        """Write one map to ``out_dir``; its YAML's path, None if it could not (logged once until it can)."""
        try:
            path = save_map(grid, self.params.out_dir)
        except OSError as exc:
            if not self.write_failed:
                self.log.error("could not write map %s to %s: %s", grid.source, self.params.out_dir, exc)
            self.write_failed = True
            return None
        self.written[grid.source] = grid
        self.write_failed = False
        return path


class FramePairer:
    """Pairs each frame's tracks with its pose, and orders SLAM's map updates around the pairs.

    Tracks come from the tracker and everything else from SLAM, on separate links: which comes
    first depends on the machine's load. So each pair is taken against the map as SLAM had it
    when it tracked that frame (``pose.map_version``): a map update of a later version waits
    while a pose before it may still meet its tracks. A pose stops waiting when tracks of a later
    frame come (each link is in order: its own never will) or when ``keep`` newer poses wait
    behind it. A mapper's output then does not depend on how the tracker's and SLAM's links
    interleave. (SLAM's own outputs can still arrive in another order than sent, one link
    overtaking another: ``map_version`` counts pose-graph events, not every update.)

    :meth:`add` gives what to apply now, in order: ``(port, message)`` for map updates and
    ``("frame", (tracks, pose))`` for pairs.
    """

    UPDATES = ("keyframes", "map_points", "pose_graph")

    def __init__(self, keep: int = 300) -> None:
        self.keep = keep  # poses (10 s at 30 fps): a tracker lagging SLAM under load loses none
        self.tracks: OrderedDict[int, Tracks] = OrderedDict()
        self.poses: OrderedDict[int, CameraPose] = OrderedDict()
        self.updates: deque[tuple[str, Any]] = deque()  # map updates held back, in arrival order
        self.newest_tracks = -1  # frame index of the newest tracks

    def add(self, port: str, msg: Any) -> list[tuple[str, Any]]:
        if port != "tracks":
            int(msg.map_version)  # refused here, before it can hold anything back
        if port in self.UPDATES:
            self.updates.append((port, msg))
        elif port == "tracks":
            frame = int(msg.frame_index)
            self.tracks[frame] = msg
            self.newest_tracks = max(self.newest_tracks, frame)
            while len(self.tracks) > self.keep:
                self.tracks.popitem(last=False)
        else:
            self.poses[int(msg.frame_index)] = msg
        return self._ready()

    def flush(self) -> list[tuple[str, Any]]:
        """Every held update (the streams ended: no pose waits for its tracks any more)."""
        self.poses.clear()
        return self._updates_until(None)

    def _ready(self) -> list[tuple[str, Any]]:
        out: list[tuple[str, Any]] = []
        while self.poses:
            frame, pose = next(iter(self.poses.items()))
            waits = frame not in self.tracks and frame > self.newest_tracks and len(self.poses) <= self.keep
            out += self._updates_until(int(pose.map_version))
            if waits:
                return out
            del self.poses[frame]
            tracks = self.tracks.pop(frame, None)
            for old in [i for i in self.tracks if i < frame]:  # their poses are gone: never paired
                del self.tracks[old]
            if tracks is not None:
                out.append(("frame", (tracks, pose)))
        return out + self._updates_until(None)

    def _updates_until(self, version: int | None) -> list[tuple[str, Any]]:
        out = []
        while self.updates and (version is None or int(self.updates[0][1].map_version) <= version):
            out.append(self.updates.popleft())
        return out


def camera_model(tracks: Tracks, hfov_deg: float) -> Intrinsics:
    """The pinhole model of the images the tracks come from (centred principal point)."""
    if tracks.width <= 0 or tracks.height <= 0:
        raise ValueError(f"tracks of frame {tracks.frame_index} carry no image size")
    return Intrinsics.from_fov(int(tracks.width), int(tracks.height), hfov_deg)


def usable_pose(pose: CameraPose) -> np.ndarray | None:
    """``T_world_cam`` if SLAM was tracking in that frame, else None."""
    if pose.state not in POSE_OK:
        return None
    T = np.asarray(pose.T_world_cam, np.float64)
    return T if T.shape == (4, 4) and np.isfinite(T).all() else None
