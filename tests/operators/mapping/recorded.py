"""One short recorded run of the mapping chain, made once per test session (plain module, no conftest)."""

from __future__ import annotations

import functools

from operators.studies.perception_record import Perception, Recording, map_evidence, perceive

SCENE, SEED, DURATION_S = "I", 0, 6.0
SLAM_NOISE = {"point_noise_m": 0.02, "outliers": 0.02, "pose_noise_m": 0.005, "pose_noise_deg": 0.1}


@functools.cache
def recorded_perception() -> Perception:
    """6 s of the I scene: oracle detector, tracker, slightly noisy oracle SLAM."""
    return perceive(SCENE, seed=SEED, duration_s=DURATION_S, slam=SLAM_NOISE)


@functools.cache
def recorded_run() -> Recording:
    """:func:`recorded_perception` through the three mappers."""
    return map_evidence(recorded_perception())
