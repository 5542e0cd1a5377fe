"""The convex hull of points in the plane."""

from __future__ import annotations

import numpy as np


def convex_hull_indices(points) -> np.ndarray:
    """Indices of the vertices of the convex hull of (N, 2) points, counter-clockwise
    (x to the right, y up), from the point with the smallest x (then y); points on an
    edge between two vertices are not vertices. Andrew's monotone chain, in the points'
    own float64 coordinates (no tolerance: a lattice's rows are straight only up to
    its corners' noise)."""
    pts = np.asarray(points, dtype=float)
    order = np.lexsort((pts[:, 1], pts[:, 0]))
    if len(order) < 3:
        return order

    def half(seq):
        chain: list[int] = []
        for k in seq:
            while len(chain) >= 2:
                (ax, ay), (bx, by) = pts[chain[-2]], pts[chain[-1]]
                if (bx - ax) * (pts[k, 1] - ay) - (by - ay) * (pts[k, 0] - ax) > 0:
                    break
                chain.pop()
            chain.append(int(k))
        return chain[:-1]

    return np.array(half(order) + half(order[::-1]), dtype=int)
