"""``MapQuality``: the dataflow sink that scores the run's maps against the scene's ground truth."""

from __future__ import annotations

import threading

import numpy as np

from runtime.operator import Operator, Param, Port

from operators.evaluate.align import MIN_PAIRS, PlanarAlignment, align_trajectory, map_in_truth_frame
from operators.evaluate.quality import PENALTIES, UNKNOWN_POLICIES, Evaluation, MapResult, surveyed_region
from operators.evaluate.report import table_text, to_message, write_outputs
from operators.gridmap import load_map_server, validate
from operators.messages import POSE_OK, CameraPose, FrameTruth, GridMap, MapScores


class MapQuality(Operator):
    """Keeps the latest map of every source and scores them all at the end of the stream.

    Maps of any number of sources (``fused``, ``sfm``, ``pfh``, ``ho3``, ...) arrive on ``maps``;
    the truth comes on ``truth`` (e.g. from the sim) or from the ``truth`` param. At ``finish``
    it prints the table, writes the maps, pictures and ``scores.json`` to ``out_dir`` and sends
    :class:`MapScores` on ``scores``. Mid-run, the query ``scores`` answers the same message for
    the maps received so far (its parameter: optional comma-separated sources to score).

    Maps built in a real SLAM's frame (anchored at its first keyframe) are brought into the truth's
    with ``align: trajectory``: SLAM's ``pose`` and the true ``true_pose`` of the same frames give
    the rigid floor motion between the two (operators/evaluate/align.py).
    """

    INPUTS = {
        "maps": Port(GridMap, doc="predicted maps; the latest of each source is kept"),
        "truth": Port(GridMap, optional=True, doc="ground-truth map (else the truth param)"),
        "pose": Port(CameraPose, optional=True, doc="SLAM's camera poses, for align: trajectory"),
        "true_pose": Port(FrameTruth, optional=True, doc="the true camera poses, for align: trajectory"),
    }
    OUTPUTS = {"scores": MapScores}
    PARAMS = {
        "truth": Param((str, type(None)), None, "map_server YAML of the ground truth, if no truth input"),
        "radius": Param(float, 0.5, "robot radius in metres: obstacles are inflated by it"),
        "users": Param(int, 100, "number of seeded start/goal pairs"),
        "seed": Param(int, 0, "seed of the start/goal pairs"),
        "unknown": Param(str, "untraversable", "how map users plan through unknown cells", UNKNOWN_POLICIES),
        "penalty": Param(str, "start", "what a user who finds no path costs: stays at the start, or the "
                                       "straight start-goal line", PENALTIES),
        "users_in": Param(str, "surveyed", "where starts and goals are drawn: inside the hull of the observer's "
                                           "keyframes the maps carry (surveyed), or anywhere on the truth",
                          ("surveyed", "everywhere")),
        "out_dir": Param((str, type(None)), None, "folder for maps (YAML+PGM+PNG) and scores.json"),
        "draw": Param(int, 3, "users whose paths are drawn in each PNG"),
        "align": Param(str, "none", "maps are in the truth's frame (none), or in SLAM's, brought over by "
                                    "matching the pose and true_pose inputs (trajectory)", ("none", "trajectory")),
    }

    def setup(self) -> None:
        if self.params.users < 1:
            raise ValueError(f"param 'users' must be >= 1, got {self.params.users}")
        if self.params.radius < 0:
            raise ValueError(f"param 'radius' must be >= 0, got {self.params.radius}")
        self.maps: dict[str, GridMap] = {}
        self.truth: GridMap | None = None
        self.truth_name = ""
        if self.params.truth:
            self.truth = load_map_server(self.params.truth, source="truth")
            self.truth_name = self.params.truth
        self._evaluation: Evaluation | None = None
        self._region_key = b""
        self._scored: dict[str, tuple[GridMap, MapResult]] = {}
        self.estimated: dict[int, np.ndarray] = {}  # frame -> SLAM's camera centre (xy)
        self.true: dict[int, np.ndarray] = {}  # frame -> the true one
        self._alignment: PlanarAlignment | None = None
        self._in_truth: dict[str, tuple[GridMap, GridMap]] = {}  # source -> (kept map, in the truth's frame)
        self.rejected = 0
        self._in_burst = False
        self._lock = threading.RLock()  # queries may be answered beside input dispatch
        self.serve("scores", self._query)

    def on_input(self, port: str, msg) -> None:
        if port in ("pose", "true_pose"):
            self._keep_pose(port, msg)
            return
        try:
            validate(msg)
        except ValueError as exc:
            self.rejected += 1
            if not self._in_burst:
                self.log.warning("dropping a bad map on %r (%d so far): %s", port, self.rejected, exc)
            self._in_burst = True
            return
        self._in_burst = False
        with self._lock:
            if port == "truth":
                self.truth, self.truth_name = msg, msg.source or "truth"
                self._evaluation = None
                self._scored.clear()
                self._in_truth.clear()
            else:
                self.maps[msg.source] = msg

    def _keep_pose(self, port: str, msg: CameraPose | FrameTruth) -> None:
        T = np.asarray(msg.T_world_cam, np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            self.rejected += 1
            self.log.warning("dropping a %s of frame %s without a usable pose", port, msg.frame_index)
            return
        if port == "true_pose" or msg.state in POSE_OK:
            with self._lock:
                (self.true if port == "true_pose" else self.estimated)[int(msg.frame_index)] = T[:2, 3].copy()

    def _score(self, sources: list[str] | None = None) -> tuple[MapScores, list[MapResult]]:
        """Score the kept maps (or ``sources``); results are cached per received map."""
        p = self.params
        if self.truth is None:
            return self._failed("no ground-truth map: link the truth input or set the truth param")
        if p.align == "trajectory":
            try:
                self._align()
            except ValueError as exc:
                return self._failed(f"align: trajectory: {exc} (link the pose and true_pose inputs)")
        region = self._region()
        if self._evaluation is not None and region.tobytes() != self._region_key:
            self._evaluation = None  # the observer surveyed more: new users
            self._scored.clear()
        try:
            if self._evaluation is None:
                self._region_key = region.tobytes()
                self._evaluation = Evaluation(self.truth, radius=p.radius, users=p.users, seed=p.seed,
                                              unknown=p.unknown, penalty=p.penalty, region=region)
        except ValueError as exc:
            return self._failed(str(exc))
        results = []
        maps = self._maps()
        for source in sources if sources is not None else sorted(maps):
            grid = maps.get(source)
            if grid is None:
                continue
            cached = self._scored.get(source)
            if cached is None or cached[0] is not grid:
                cached = (grid, self._evaluation.score(grid))
                self._scored[source] = cached
            results.append(cached[1])
        results.sort(key=lambda r: (r.score.index, r.score.source))
        msg = to_message(self._evaluation, results, self.truth_name)
        msg.alignment = self._alignment.describe() if self._alignment else ""
        return msg, results

    def _failed(self, error: str) -> tuple[MapScores, list[MapResult]]:
        p = self.params
        return MapScores(truth=self.truth_name, radius=p.radius, users=p.users, seed=p.seed, unknown=p.unknown,
                         penalty=p.penalty, error=error), []

    def _align(self) -> None:
        """The alignment from the poses matched so far; kept while no new pair arrived."""
        frames = sorted(self.estimated.keys() & self.true.keys())
        if self._alignment is not None and self._alignment.pairs == len(frames):
            return
        est = np.array([self.estimated[f] for f in frames]).reshape(-1, 2)
        true = np.array([self.true[f] for f in frames]).reshape(-1, 2)
        self._alignment = align_trajectory(est, true)
        self._in_truth.clear()

    def _maps(self) -> dict[str, GridMap]:
        """The kept maps in the truth's frame (the same objects while map and alignment hold)."""
        if self._alignment is None:
            return self.maps
        for source, grid in self.maps.items():
            if source not in self._in_truth or self._in_truth[source][0] is not grid:
                self._in_truth[source] = (grid, map_in_truth_frame(grid, self._alignment, self.truth))
        return {source: pair[1] for source, pair in self._in_truth.items() if source in self.maps}

    def _region(self) -> np.ndarray:
        if self.params.users_in == "everywhere":
            return np.zeros((0, 2))
        return surveyed_region(self._maps().values())

    def _query(self, params: str) -> MapScores:
        sources = [s.strip() for s in params.split(",") if s.strip()] if params else None
        with self._lock:
            return self._score(sources)[0]

    def finish(self) -> None:
        with self._lock:
            msg, results = self._score()
        print(table_text(msg), flush=True)
        if self.params.out_dir and self._evaluation is not None:
            try:
                write_outputs(self.params.out_dir, self._evaluation, results, self._maps(), msg,
                              draw=self.params.draw)
                print(f"scores, maps and their PNGs (with map users' journeys) written to {self.params.out_dir}/",
                      flush=True)
            except OSError as exc:
                self.log.error("could not write results to %s: %s", self.params.out_dir, exc)
        self.send("scores", msg)
