"""Hand-made roads: straight polylines and lanes of a given width around a centre line."""
from __future__ import annotations

import numpy as np

from nuplan_pidimt.features.raw import MapLane


def straight(x0, x1, y, n=50):
    x = np.linspace(x0, x1, n)
    return np.stack([x, np.full(n, float(y))], axis=-1)


def lane(lane_id, roadblock, centre, width=3.5):
    d = np.gradient(centre, axis=0)
    n = np.stack([-d[:, 1], d[:, 0]], axis=-1) / np.linalg.norm(d, axis=1, keepdims=True)
    return MapLane(lane_id, roadblock, centre, centre + width / 2 * n, centre - width / 2 * n, 10.0)
