"""``TraversabilityFusion``: one traversability map from the enabled mappers, kept current with SLAM.

It stores every mapper's evidence in a form a pose-graph update cannot invalidate — SfM's
trusted map-point ids, PfH's keyframe-relative foot points, HO3's id pairs — and rasterises it
through the current keyframe poses and map-point positions. On every ``pose_graph`` event it
re-projects at once (never re-running perception); otherwise it publishes at ``rate_hz`` when
something changed. The fused map goes on ``map``; ``maps`` carries the fused map and each
module's own (the same rule with only that module), for scoring; the latest of each is served
on the ``map`` queryable (parameter: a source name, default ``fused``) so a late-joining monitor
gets it at once.

With an ``out_dir`` it writes them all there as map_server YAML + PGM and PNG: every
``checkpoint_s`` while running (the maps that changed) and at the end, each file replaced whole,
so a killed run leaves maps about ``checkpoint_s`` old at most. These files are its output, never
its input. A fusion that starts again (restarted by policy, or its machine's launcher rerun while
the robot's operators go on) gets SLAM's and the mappers' whole history from its ``recover``
links, rebuilds its maps from it, and its checkpoints replace the old files as it catches up. A
run started over has no such history: its sources begin again, and a monocular SLAM sets up a new
world frame. Loading the old files as a prior would be wrong either way: they hold decided cells
without the evidence behind them, which can neither follow a pose-graph update nor be weighed
against new evidence, and a source that starts over would have its observations counted twice.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from operators.mapping.follower import COMMON_PARAMS, SLAM_INPUTS, SlamFollower
from operators.mapping.fusion_rule import FusionRule, fuse
from operators.mapping.gridmap import EvidenceGrid
from operators.mapping.ho3 import PairStore
from operators.mapping.pfh import Trails
from operators.mapping.sfm import SfmRule
from operators.mapping.sfm import evidence as sfm_evidence
from operators.messages import FootObservations, GridMap, ObstaclePoints, OcclusionVerdicts
from runtime.operator import Param, Port

MODULES = ("sfm", "pfh", "ho3")
RULE = FusionRule()  # the rule's defaults are the params' defaults


class TraversabilityFusion(SlamFollower):
    """Fuses SfM obstacles with PfH and HO3 floor evidence (rule: ``operators.mapping.fusion_rule``)."""

    INPUTS = {
        **SLAM_INPUTS,
        "sfm": Port(ObstaclePoints, optional=True, doc="SfM: trusted obstacle point ids"),
        "pfh": Port(FootObservations, optional=True, doc="PfH: keyframe-relative foot points"),
        "ho3": Port(OcclusionVerdicts, optional=True, doc="HO3: verdicts with (front, behind) id pairs"),
    }
    OUTPUTS = {"map": GridMap, "maps": GridMap}
    PARAMS = {
        **COMMON_PARAMS,
        "sfm_weight": Param(float, RULE.sfm_weight, "log-odds of one SfM obstacle point in a cell", ge=0),
        "pfh_weight": Param(
            float, RULE.pfh_weight, "log-odds of floor for each distinct track whose trail crossed a cell", ge=0
        ),
        "ho3_weight": Param(float, RULE.ho3_weight, "log-odds of one HO3 pair segment over a cell", ge=0),
        "cap": Param(float, RULE.cap, "SfM points of a cell count up to this many", gt=0),
        "ho3_cap": Param(
            float, RULE.ho3_cap, "HO3's log-odds for floor saturate at this (too little to overrule a point)", gt=0
        ),
        "free_cap": Param(
            float, RULE.free_cap, "people's log-odds for floor saturate at this (observations are correlated)", gt=0
        ),
        "path_weight": Param(
            float, RULE.path_weight, "log-odds of floor per pass of the robot's own path or floor point", ge=0
        ),
        "overrule_max": Param(
            float,
            RULE.overrule_max,
            "people may overrule SfM only where the 5x5 cells around hold at most this many points",
        ),
        "complete_m": Param(
            float,
            RULE.complete_m,
            "with people observed, SfM gaps up to this wide are closed where no free evidence "
            "says otherwise, metres (0: SfM's close_m only)",
            ge=0,
        ),
        "threshold": Param(
            float, RULE.threshold, "|log-odds| needed to call a cell traversable or untraversable", gt=0
        ),
        "sight_weight": Param(
            float, RULE.sight_weight, "log-odds of floor per SfM sight ray that passed low over a cell", ge=0
        ),
        "sight_cap": Param(float, RULE.sight_cap, "SfM's line-of-sight log-odds for floor saturate at this", gt=0),
        "fill_m": Param(
            float,
            RULE.fill_m,
            "unknown gaps up to this wide between traversable cells, holding no SfM point, are "
            "traversable, metres (0: off)",
            ge=0,
        ),
        "enclose_m": Param(
            float,
            RULE.enclose_m,
            "people's evidence is ignored inside furniture: its point cells closed over gaps up to this wide, metres",
            ge=0,
        ),
        "carve_tracks": Param(
            int,
            RULE.carve_tracks,
            "SfM points in cells this many people's trails crossed are not obstacles (a body walked there; 0: off)",
            ge=0,
        ),
        "module_maps": Param(bool, True, "also publish each module's own map on 'maps'"),
    }

    def setup(self) -> None:
        super().setup()
        p = self.params
        self.rule = FusionRule(**{f.name: getattr(p, f.name) for f in dataclasses.fields(FusionRule)})
        self.sfm: ObstaclePoints | None = None
        self.trails = Trails()
        self.pairs = PairStore()
        self.seen: set[str] = set()
        self.serve("map", self._query)

    def observe(self, port: str, msg) -> bool:
        if port == "sfm":
            ids = msg.point_ids.reshape(-1)
            if not msg.z_min < msg.z_max:
                raise ValueError(f"SfM evidence: z_min {msg.z_min} must be below z_max {msg.z_max}")
            self.sfm = msg
            msg.point_ids = ids
        elif port == "pfh":
            self.trails.add(msg)
        elif port == "ho3":
            self.pairs.add(msg)
        else:
            return False
        self.seen.add(port)
        return True

    @property
    def observations(self) -> int:
        """Stored evidence items: SfM ids, PfH foot points and HO3 pairs."""
        return (len(self.sfm.point_ids) if self.sfm is not None else 0) + len(self.trails) + len(self.pairs)

    def counts(self, grid: EvidenceGrid) -> dict[str, object]:
        """Rasterise every module's evidence into ``grid``; per-module evidence (None if absent).

        SfM gives (obstacle points, floor seen or driven on, sight rays); PfH and HO3 their floor
        evidence.
        """
        if self.sfm is not None:
            sfm_evidence(grid, self.slam, self.sfm.point_ids, SfmRule.of(self.sfm))
        if "pfh" in self.seen:
            self.trails.rasterise(grid, self.slam)
        if "ho3" in self.seen:
            self.pairs.rasterise(grid, self.slam)
        layers = grid.layers
        zero = np.zeros(grid.shape, np.float32)
        sight = layers["sfm/sight"][0] if "sfm/sight" in layers else zero
        return {
            "sfm": (layers["sfm"][1], layers["sfm"][0], sight) if "sfm" in layers else None,
            "pfh": layers["pfh"][0] if "pfh" in layers else None,
            "ho3": layers["ho3"][0] if "ho3" in layers else None,
        }

    def maps(self) -> list[tuple[str, GridMap]]:
        grid = self.grid()
        counts = self.counts(grid)
        if all(v is None for v in counts.values()):
            return []
        extra = dict(sfm_rule=SfmRule.of(self.sfm) if self.sfm is not None else None, resolution=grid.resolution)
        out = [
            ("map", self._grid(grid, fuse(counts["sfm"], counts["pfh"], counts["ho3"], self.rule, **extra), "fused"))
        ]
        if self.params.module_maps:
            for name in MODULES:
                if counts[name] is not None:
                    alone = {m: (counts[m] if m == name else None) for m in MODULES}
                    out.append(
                        (
                            "maps",
                            self._grid(grid, fuse(alone["sfm"], alone["pfh"], alone["ho3"], self.rule, **extra), name),
                        )
                    )
        out.append(("maps", out[0][1]))
        return out

    @staticmethod
    def _grid(grid: EvidenceGrid, cells, source: str) -> GridMap:
        return GridMap(
            source=source, resolution=grid.resolution, origin_x=grid.origin_x, origin_y=grid.origin_y, cells=cells
        )

    def _query(self, params: str) -> GridMap | None:
        return self.latest.get(params.strip() or "fused")
