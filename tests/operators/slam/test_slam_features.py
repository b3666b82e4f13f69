"""The ORB extractor on faint texture: a close, low-contrast surface filling most of the view."""

import cv2
import numpy as np

from operators.slam.features import OrbConfig, OrbExtractor


def faint_and_busy(seed: int = 0) -> np.ndarray:
    """Left three quarters: smooth blotches of 7.5 grey levels' spread (T's cabinet seen from
    0.4 m), with 2 grey levels of sensor noise; right quarter: high-contrast clutter."""
    rng = np.random.default_rng(seed)
    blotches = cv2.GaussianBlur(rng.normal(0, 1, (480, 640)), (0, 0), 6)
    img = 105 + 7.5 * blotches / blotches.std() + rng.normal(0, 2, (480, 640))
    busy = cv2.resize(rng.integers(0, 2, (30, 20)).astype(float), (160, 480), interpolation=cv2.INTER_NEAREST)
    img[:, 480:] = 40 + 170 * busy
    return np.clip(img, 0, 255).astype(np.uint8)


def test_the_default_threshold_finds_corners_on_faint_texture_and_busy_cells_keep_theirs():
    img = faint_and_busy()
    on_faint = {}
    for threshold in (5, 12):
        feats = OrbExtractor(OrbConfig(fast_threshold=threshold)).extract(img)
        on_faint[threshold] = int((feats.xy[:, 0] < 470).sum())
        assert (feats.xy[:, 0] >= 480).sum() >= 150  # the clutter keeps its corners either way
    assert OrbConfig().fast_threshold == 5
    assert on_faint[5] >= 100, on_faint  # what tracks a camera passing close to such a surface
    assert on_faint[12] <= 0.1 * on_faint[5], on_faint  # the former default sees next to none
