"""Monocular visual SLAM after ORB-SLAM, on OpenCV and numpy/scipy (issue 5).

>>> from operators.slam import MonoSlam
>>> slam = MonoSlam({"camera_height": 0.85, "synchronous": True})
>>> slam.setup()

Feed ``frames`` (and optionally ``humans``, ``odometry``); read ``pose``, ``keyframes``,
``map_points`` and ``pose_graph`` (see ``operators/messages.py`` and ``docs/slam.md``).
``OrbSlam3Bag`` plays a recorded ORB-SLAM3 run (ROS bag) as the same outputs.
"""

from operators.slam.operator import MonoSlam
from operators.slam.orbslam3_bag import OrbSlam3Bag

__all__ = ["MonoSlam", "OrbSlam3Bag"]
