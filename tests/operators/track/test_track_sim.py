"""Oracle detections on the synthetic I/L/T scenes with 4 people: what is left is tracking error.

The first 15 s of each scene keep the default test run short; the whole 60 s runs are in
benchmarks/detect_track.py (and docs/tracking.md). Starts of runs weigh more in 15 s: people
who enter the picture hidden behind a table cannot be tracked before they are first seen.
"""

from __future__ import annotations

import pytest

sim = pytest.importorskip("operators.sim", reason="synthetic scenes (issue 3) not available")

from operators.track.scenes import track_scene  # noqa: E402


@pytest.mark.parametrize("name", ["I", "L", "T"])
def test_oracle_tracking_on_synthetic_scenes(name):
    scene = sim.load_scene(name, people=4, duration_s=15.0)
    r = track_scene(scene, {"backend": "oracle"})
    m = r.metrics
    assert r.detection_precision == 1.0  # the oracle reports no one who is not there
    assert m.id_switches <= 1
    assert m.mota >= 0.88 and m.idf1 >= 0.93, m  # measured I 0.968/0.984, L 0.902/0.950, T 0.957/0.978
