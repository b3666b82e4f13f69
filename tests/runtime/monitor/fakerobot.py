"""A tiny test operator that turns counter ticks into everything the monitor draws.

Each tick moves a square across a small synthetic image (a Frame), tracks it (Tracks with a
box and a mask), moves the camera along x (CameraPose with the square's corners as features),
adds a keyframe every ``keyframe_every`` ticks, grows a fused GridMap and, every
``loop_every`` ticks, sends a PoseGraphUpdate shifting every keyframe sideways. The map is published
until tick ``map_until`` and served on ``@ctl/<id>/map`` all along, as fusion does.
"""

from __future__ import annotations

import numpy as np

from operators.messages import (
    CameraPose,
    Frame,
    GridMap,
    Intrinsics,
    Keyframe,
    PackedMask,
    PoseGraphUpdate,
    Track,
    Tracks,
)
from runtime.messages import Count
from runtime.operator import Operator, Param

W, H = 320, 240
ROWS, COLS = 30, 60


class FakeRobot(Operator):
    INPUTS = {"tick": Count}
    OUTPUTS = {
        "frames": Frame,
        "tracks": Tracks,
        "pose": CameraPose,
        "keyframes": Keyframe,
        "pose_graph": PoseGraphUpdate,
        "map": GridMap,
    }
    PARAMS = {
        "keyframe_every": Param(int, 10, "ticks between keyframes"),
        "loop_every": Param(int, 60, "ticks between pose-graph updates"),
        "map_until": Param(int, 1_000_000, "publish the map up to this tick, then only serve it"),
        "source": Param(str, "fused", "source name of the map"),
        "only_map": Param(bool, False, "send the map only (no frames, tracks, poses)"),
    }

    def setup(self) -> None:
        self.cells = np.full((ROWS, COLS), -1, np.int8)
        self.keyframes: dict[int, np.ndarray] = {}
        self.version = 0
        self.serve("map", lambda params: self._map())

    def _map(self) -> GridMap:
        return GridMap(
            source=self.params.source,
            resolution=0.1,
            origin_x=-1.0,
            origin_y=-1.5,
            cells=self.cells.copy(),
            map_version=self.version,
        )

    def on_input(self, port: str, msg: Count) -> None:
        i = msg.value
        # the free band is swept, then un-swept, lap after lap: the map changes on every tick
        self.cells[10:20, i % COLS] = 0 if (i // COLS) % 2 == 0 else -1
        self.cells[5, : min(COLS, i)] = 100
        if i <= self.params.map_until:
            self.send("map", self._map())
        if not self.params.only_map:
            self._camera(i)

    def _camera(self, i: int) -> None:
        x = 20 + (i * 7) % (W - 60)
        image = np.zeros((H, W, 3), np.uint8)
        image[:, :, 0] = np.linspace(40, 120, W, dtype=np.uint8)[None]
        image[100:160, x : x + 40] = (40, 180, 255)
        self.send("frames", Frame(index=i, image=image, intrinsics=Intrinsics.from_fov(W, H, 60.0)))
        box = np.array([x, 100, x + 40, 160], np.float32)
        mask = PackedMask.from_crop(np.ones((60, 40), bool), x, 100)
        self.send(
            "tracks",
            Tracks(
                frame_index=i,
                width=W,
                height=H,
                tracks=[Track(track_id=7, box=box, state="confirmed", age=i, mask=mask)],
            ),
        )
        T = np.eye(4)
        T[0, 3] = 0.05 * i
        corners = np.array([[x, 100], [x + 40, 100], [x, 160], [x + 40, 160]], np.float32)
        kf = max(self.keyframes) if self.keyframes else -1
        self.send(
            "pose",
            CameraPose(
                frame_index=i,
                T_world_cam=T,
                state="tracking",
                tracked_points=4,
                reference_keyframe=kf,
                map_version=self.version,
                point_ids=np.arange(4, dtype=np.int64),
                keypoints=corners,
            ),
        )
        if i % self.params.keyframe_every == 0:
            self.keyframes[i] = T
            self.send(
                "keyframes",
                Keyframe(
                    keyframe_id=i,
                    frame_index=i,
                    T_world_cam=T,
                    keypoints=corners,
                    point_ids=np.arange(4, dtype=np.int64),
                    map_version=self.version,
                ),
            )
        if i % self.params.loop_every == 0 and i > 0:
            self.version += 1
            ids = np.array(sorted(self.keyframes), np.int64)
            shifted = np.stack([self.keyframes[k] for k in ids]).copy()
            shifted[:, 1, 3] += 0.4
            self.send(
                "pose_graph",
                PoseGraphUpdate(map_version=self.version, reason="loop_closure", keyframe_ids=ids, T_world_cam=shifted),
            )
