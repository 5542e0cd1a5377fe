"""The convex hull of points in the plane."""

from __future__ import annotations

import numpy as np


# Three points that turn by less than this (the sine of the angle, relative to the
# points' extent) are taken for collinear: float64 rounding of computed coordinates is
# a few 1e-16 of it.
_COLLINEAR = 1e-10


def convex_hull_indices(points, collinear: float = _COLLINEAR) -> np.ndarray:
    """Indices of the vertices of the convex hull of (N, 2) points, counter-clockwise
    (x to the right, y up), from the point with the smallest x (then y); points on an
    edge between two vertices are not vertices, nor those off it by rounding alone (a
    noise-free lattice's rows: within `collinear` of the points' extent, as for Qhull).
    Andrew's monotone chain."""
    pts = np.asarray(points, dtype=float)
    order = np.lexsort((pts[:, 1], pts[:, 0]))
    if len(order) < 3:
        return order
    tol = collinear * float(np.ptp(pts, axis=0).max()) ** 2

    def half(seq):
        chain: list[int] = []
        for k in seq:
            while len(chain) >= 2:
                (ax, ay), (bx, by) = pts[chain[-2]], pts[chain[-1]]
                if (bx - ax) * (pts[k, 1] - ay) - (by - ay) * (pts[k, 0] - ax) > tol:
                    break
                chain.pop()
            chain.append(int(k))
        return chain[:-1]

    return np.array(half(order) + half(order[::-1]), dtype=int)
