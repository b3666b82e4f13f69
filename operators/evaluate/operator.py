"""``MapQuality``: the dataflow sink that scores the run's maps against the scene's ground truth."""

from __future__ import annotations

import threading

import numpy as np

from operators.evaluate.align import MIN_PAIRS, PlanarAlignment, align_trajectory, map_in_truth_frame
from operators.evaluate.quality import PENALTIES, UNKNOWN_POLICIES, Evaluation, MapResult, surveyed_region
from operators.evaluate.report import table_text, to_message, write_outputs, write_scores
from operators.evaluate.slam_check import slam_broke
from operators.mapping.gridmap import load_map_server, validate
from operators.messages import POSE_OK, CameraPose, FrameTruth, GridMap, Keyframe, MapScores, PoseGraphUpdate
from runtime.operator import Operator, Param, Port


class MapQuality(Operator):
    """Keeps the latest map of every source and scores them all at the end of the stream.

    Maps of any number of sources (``fused``, ``sfm``, ``pfh``, ``ho3``, ...) arrive on ``maps``;
    the truth comes on ``truth`` (e.g. from the sim) or from the ``truth`` param. At ``finish``
    it prints the table, writes the maps, pictures and ``scores.json`` to ``out_dir`` and sends
    :class:`MapScores` on ``scores``. Mid-run, the query ``scores`` answers the same message for
    the maps received so far (its parameter: optional comma-separated sources to score).

    Maps built in a real SLAM's frame (anchored at its first keyframe) are brought into the truth's
    with ``align: trajectory``: SLAM's keyframes (corrected by its ``pose_graph`` events, as the
    maps are) and the true camera poses of the same frames give the rigid floor motion between the
    two (operators/evaluate/align.py). A trajectory that broke (too few keyframes, tracking lost for
    most of the run, a residual too large for the scene: operators/evaluate/slam_check.py) is said
    so in ``MapScores.slam`` (tracking is checked when SLAM's ``pose`` is linked); the maps are scored
    still when users can be drawn.
    """

    INPUTS = {
        "maps": Port(GridMap, doc="predicted maps; the latest of each source is kept"),
        "truth": Port(GridMap, optional=True, doc="ground-truth map (else the truth param)"),
        "keyframes": Port(Keyframe, optional=True, doc="SLAM's keyframes, for align: trajectory"),
        "pose_graph": Port(PoseGraphUpdate, optional=True, doc="SLAM's corrections of its keyframes"),
        "true_pose": Port(FrameTruth, optional=True, doc="the true camera poses, for align: trajectory"),
        "pose": Port(CameraPose, optional=True, doc="SLAM's per-frame states: did it track most of the run?"),
    }
    OUTPUTS = {"scores": MapScores}
    PARAMS = {
        "truth": Param((str, type(None)), None, "map_server YAML of the ground truth, if no truth input"),
        "radius": Param(float, 0.5, "robot radius in metres: obstacles are inflated by it", ge=0),
        "users": Param(int, 100, "number of seeded start/goal pairs", ge=1),
        "seed": Param(int, 0, "seed of the start/goal pairs"),
        "unknown": Param(str, "untraversable", "how map users plan through unknown cells", UNKNOWN_POLICIES),
        "penalty": Param(
            str,
            "start",
            "what a user who finds no path costs: stays at the start, or the straight start-goal line",
            PENALTIES,
        ),
        "users_in": Param(
            str,
            "surveyed",
            "where starts and goals are drawn: inside the hull of the observer's "
            "keyframes the maps carry (surveyed), or anywhere on the truth",
            ("surveyed", "everywhere"),
        ),
        "out_dir": Param((str, type(None)), None, "folder for maps (YAML+PGM+PNG) and scores.json"),
        "draw": Param(int, 3, "users whose paths are drawn in each PNG"),
        "align": Param(
            str,
            "none",
            "maps are in the truth's frame (none), or in SLAM's, brought over by "
            "matching SLAM's keyframes to the true poses (trajectory)",
            ("none", "trajectory"),
        ),
    }

    def setup(self) -> None:
        self.maps: dict[str, GridMap] = {}
        self.truth: GridMap | None = None
        self.truth_name = ""
        if self.params.truth:
            self.truth = load_map_server(self.params.truth, source="truth")
            self.truth_name = self.params.truth
        self._evaluation: Evaluation | None = None
        self._region_key = b""
        self._scored: dict[str, tuple[GridMap, MapResult]] = {}
        self.keyframes: dict[int, tuple[int, np.ndarray]] = {}  # id -> (frame, SLAM's camera centre xy)
        self.true: dict[int, np.ndarray] = {}  # frame -> the true camera centre (xy)
        self.tracked = [0, 0]  # SLAM's frames with a pose it holds, and all its frames
        self._slam = ""  # why SLAM's trajectory broke ("" while it holds)
        self._alignment: PlanarAlignment | None = None
        self._in_truth: dict[str, tuple[GridMap, GridMap]] = {}  # source -> (kept map, in the truth's frame)
        self.rejected = 0
        self._in_burst = False
        self._ended: set[str] = set()  # input ports whose stream has ended
        self._lock = threading.RLock()  # queries may be answered beside input dispatch
        self.serve("scores", self._query)

    def on_input(self, port: str, msg) -> None:
        if port == "pose":
            with self._lock:
                self.tracked[0] += msg.state in POSE_OK
                self.tracked[1] += 1
            return
        if port in ("keyframes", "pose_graph", "true_pose"):
            with self._lock:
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

    def on_end(self, port: str) -> None:
        self._ended.add(port)

    def _keep_pose(self, port: str, msg: Keyframe | PoseGraphUpdate | FrameTruth) -> None:
        try:
            T = np.asarray(msg.T_world_cam, np.float64).reshape(-1, 4, 4)
        except (TypeError, ValueError):
            T = np.full((1, 4, 4), np.nan)
        if not np.all(np.isfinite(T)) or len(T) != (len(msg.keyframe_ids) if port == "pose_graph" else 1):
            self.rejected += 1
            self.log.warning("dropping a %s message without usable poses (%d so far)", port, self.rejected)
        elif port == "true_pose":
            self.true[int(msg.frame_index)] = T[0, :2, 3].copy()
        elif port == "keyframes":
            self.keyframes[int(msg.keyframe_id)] = (int(msg.frame_index), T[0, :2, 3].copy())
        else:  # corrected poses of the keyframes: the maps moved with them
            for kf, pose in zip(np.asarray(msg.keyframe_ids).tolist(), T):
                if kf in self.keyframes:
                    self.keyframes[kf] = (self.keyframes[kf][0], pose[:2, 3].copy())
            self._alignment = None

    def _score(self, sources: list[str] | None = None) -> tuple[MapScores, list[MapResult]]:
        """Score the kept maps (or ``sources``); results are cached per received map."""
        p = self.params
        if self.truth is None:
            if "truth" in self._ended:
                return self._failed(
                    "the truth input ended before a ground-truth map arrived: its producer stopped early"
                )
            return self._failed("no ground-truth map: link the truth input or set the truth param")
        if p.align == "trajectory":
            if not self.true:
                return self._failed(
                    "align: trajectory: no true pose arrived (link the keyframes, pose_graph and true_pose inputs)"
                )
            self._align()
            if self._alignment is None:
                return self._failed("not scored: SLAM's trajectory cannot place the maps")
        region = self._region()
        if self._evaluation is not None and region.tobytes() != self._region_key:
            self._evaluation = None  # the observer surveyed more: new users
            self._scored.clear()
        try:
            if self._evaluation is None:
                self._region_key = region.tobytes()
                self._evaluation = Evaluation(
                    self.truth,
                    radius=p.radius,
                    users=p.users,
                    seed=p.seed,
                    unknown=p.unknown,
                    penalty=p.penalty,
                    region=region,
                )
        except ValueError as exc:
            return self._failed(f"not scored: {exc}" if self._slam else str(exc))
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
        msg.slam = self._slam
        return msg, results

    def _failed(self, error: str) -> tuple[MapScores, list[MapResult]]:
        p = self.params
        return MapScores(
            truth=self.truth_name,
            radius=p.radius,
            users=p.users,
            seed=p.seed,
            unknown=p.unknown,
            penalty=p.penalty,
            error=error,
            alignment=self._alignment.describe() if self._alignment else "",
            slam=self._slam,
        ), []

    def _align(self) -> None:
        """The alignment from the keyframes matched so far (kept until one arrives or moves; None
        with too few), and whether SLAM's trajectory held up to now."""
        pairs = [(xy, self.true[f]) for f, xy in self.keyframes.values() if f in self.true]
        if self._alignment is None or self._alignment.pairs != len(pairs):
            self._in_truth.clear()
            self._alignment = None
            if len(pairs) >= MIN_PAIRS:
                est = np.array([e for e, _ in pairs])
                self._alignment = align_trajectory(est, np.array([t for _, t in pairs]))
        tracked = self.tracked[0] / self.tracked[1] if self.tracked[1] else float("nan")
        self._slam = slam_broke(len(pairs), self._alignment, tracked)

    def _maps(self) -> dict[str, GridMap]:
        """The kept maps in the truth's frame (the same objects while map and alignment hold)."""
        if self._alignment is None:
            return self.maps
        for source, grid in self.maps.items():
            if source not in self._in_truth or self._in_truth[source][0] is not grid:
                self._in_truth[source] = (grid, map_in_truth_frame(grid, self._alignment, self.truth))
        return {source: pair[1] for source, pair in self._in_truth.items()}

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
        if self.params.out_dir:
            try:
                if msg.error or self._evaluation is None:
                    write_scores(self.params.out_dir, msg)  # why nothing was scored, for whoever reads it
                else:
                    write_outputs(
                        self.params.out_dir, self._evaluation, results, self._maps(), msg, draw=self.params.draw
                    )
                    print(
                        f"scores, maps and their PNGs (with map users' journeys) written to {self.params.out_dir}/",
                        flush=True,
                    )
            except OSError as exc:
                self.log.error("could not write results to %s: %s", self.params.out_dir, exc)
        self.send("scores", msg)
