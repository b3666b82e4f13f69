"""Ground-truth "detections" from a synthetic frame, for ablations without detection errors."""

from __future__ import annotations

import numpy as np

from operators.geometry import project
from operators.messages import FrameTruth, Human, Intrinsics


def oracle_humans(truth: FrameTruth, intrinsics: Intrinsics, min_visibility: float) -> list[Human]:
    """The people at least ``min_visibility`` visible: visible box and mask, true head and foot.

    Head and foot are the projections of the true floor point and of the point ``height_m``
    above it, so they stay right when a table hides the legs.
    """
    out = []
    for h in truth.humans:
        box = np.asarray(h.box, np.float32)
        if h.visibility < min_visibility or box[2] <= box[0] or box[3] <= box[1]:
            continue
        foot_w = np.asarray(h.foot_world, np.float64).reshape(3)
        pts = np.stack([foot_w, foot_w + [0.0, 0.0, h.height_m]])
        uv, z = project(intrinsics.K, np.asarray(truth.T_world_cam, np.float64), pts)
        if np.all(z > 0):
            foot, head = (float(uv[0, 0]), float(uv[0, 1])), (float(uv[1, 0]), float(uv[1, 1]))
        else:
            cx = float(box[0] + box[2]) / 2
            head, foot = (cx, float(box[1])), (cx, float(box[3]))
        out.append(Human(box=box, score=1.0, mask=h.mask, head=head, foot=foot, truth_id=int(h.human_id)))
    return out
