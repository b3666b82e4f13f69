"""Monocular visual SLAM after ORB-SLAM, on OpenCV and numpy/scipy (issue 5).

>>> from operators.slam import MonoSlam
>>> slam = MonoSlam({"camera_height": 0.85, "synchronous": True})
>>> slam.setup()

Feed ``frames`` (and optionally ``humans``, ``odometry``); read ``pose``, ``keyframes``,
``map_points`` and ``pose_graph`` (see ``operators/messages.py`` and ``docs/slam.md``).
"""

from operators.slam.operator import MonoSlam

__all__ = ["MonoSlam"]
