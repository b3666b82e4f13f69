"""Map-quality evaluation: the journey-based index (``quality``), its planner, reports, the
``trailflow eval`` command and the ``MapQuality`` dataflow sink."""

from operators.evaluate.operator import MapQuality

__all__ = ["MapQuality"]
