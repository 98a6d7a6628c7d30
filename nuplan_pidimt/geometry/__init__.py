"""Geometry shared by every package, devkit-free.

* :mod:`nuplan_pidimt.geometry.planar` - numpy: angle wrapping, rotations and frame transforms (points, vectors,
  poses to local / global), polylines by arc length (lengths, resampling by count and by step, point at an arc
  length, vertex headings). Used by the features, the refiner, the generator and the devkit adapters.
* :mod:`nuplan_pidimt.geometry.path` - torch: path helpers of the plan post-processing (arc length,
  interpolation and placement along a plan's own path).
"""
