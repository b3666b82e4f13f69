"""Fusion of the SfM, PfH and HO3 maps, and what the mappers share (SLAM map, base operator).

``TraversabilityFusion`` is imported lazily: the mappers import this package's helpers, and the
fusion operator imports the mappers.
"""

__all__ = ["TraversabilityFusion"]


def __getattr__(name: str):
    if name == "TraversabilityFusion":
        from operators.fusion.operator import TraversabilityFusion
        return TraversabilityFusion
    raise AttributeError(f"module 'operators.fusion' has no attribute {name!r}")
