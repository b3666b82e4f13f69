"""``MapQuality``: the dataflow sink that scores the run's maps against the scene's ground truth."""

from __future__ import annotations

import threading

import numpy as np

from runtime.operator import Operator, Param, Port

from operators.evaluate.quality import PENALTIES, UNKNOWN_POLICIES, Evaluation, MapResult, surveyed_region
from operators.evaluate.report import table_text, to_message, write_outputs
from operators.gridmap import load_map_server, validate
from operators.messages import GridMap, MapScores


class MapQuality(Operator):
    """Keeps the latest map of every source and scores them all at the end of the stream.

    Maps of any number of sources (``fused``, ``sfm``, ``pfh``, ``ho3``, ...) arrive on ``maps``;
    the truth comes on ``truth`` (e.g. from the sim) or from the ``truth`` param. At ``finish``
    it prints the table, writes the maps, pictures and ``scores.json`` to ``out_dir`` and sends
    :class:`MapScores` on ``scores``. Mid-run, the query ``scores`` answers the same message for
    the maps received so far (its parameter: optional comma-separated sources to score).
    """

    INPUTS = {
        "maps": Port(GridMap, doc="predicted maps; the latest of each source is kept"),
        "truth": Port(GridMap, optional=True, doc="ground-truth map (else the truth param)"),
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
        self.rejected = 0
        self._in_burst = False
        self._lock = threading.RLock()  # queries may be answered beside input dispatch
        self.serve("scores", self._query)

    def on_input(self, port: str, msg: GridMap) -> None:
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
            else:
                self.maps[msg.source] = msg

    def _score(self, sources: list[str] | None = None) -> tuple[MapScores, list[MapResult]]:
        """Score the kept maps (or ``sources``); results are cached per received map."""
        p = self.params
        if self.truth is None:
            return MapScores(truth="", radius=p.radius, users=p.users, seed=p.seed, unknown=p.unknown,
                             penalty=p.penalty,
                             error="no ground-truth map: link the truth input or set the truth param"), []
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
            return MapScores(truth=self.truth_name, radius=p.radius, users=p.users, seed=p.seed,
                             unknown=p.unknown, penalty=p.penalty, error=str(exc)), []
        results = []
        for source in sources if sources is not None else sorted(self.maps):
            grid = self.maps.get(source)
            if grid is None:
                continue
            cached = self._scored.get(source)
            if cached is None or cached[0] is not grid:
                cached = (grid, self._evaluation.score(grid))
                self._scored[source] = cached
            results.append(cached[1])
        results.sort(key=lambda r: (r.score.index, r.score.source))
        return to_message(self._evaluation, results, self.truth_name), results

    def _region(self) -> np.ndarray:
        if self.params.users_in == "everywhere":
            return np.zeros((0, 2))
        return surveyed_region(self.maps.values())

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
                write_outputs(self.params.out_dir, self._evaluation, results, self.maps, msg,
                              draw=self.params.draw)
                print(f"scores, maps and their PNGs (with map users' journeys) written to {self.params.out_dir}/",
                      flush=True)
            except OSError as exc:
                self.log.error("could not write results to %s: %s", self.params.out_dir, exc)
        self.send("scores", msg)
