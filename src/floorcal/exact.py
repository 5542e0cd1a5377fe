"""The exact map from four points: the paper's closed form and a general 8x8 solve.

The paper matches the frame's corners to the vertices of the floor quadrilateral the
camera sees:

====== ================= ======================= ===========================
vertex floor point       frame corner (p, q)     for a forward-looking camera
====== ================= ======================= ===========================
0      (x0, y0)          (P, Q) bottom-right     near edge, right
1      (x1, y1)          (0, Q) bottom-left      near edge, left
2      (x2, y2)          (P, 0) top-right        far edge, right
3      (x3, y3)          (0, 0) top-left         far edge, left
====== ================= ======================= ===========================

A calibration rectangle (p3, q3)-(p0, q0) with sides parallel to the frame works the
same way after the paper's shift of the pixel origin to (p3, q3).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._arrays import as_points, as_positive
from .errors import DegenerateGeometryError, InputError
from .projective import ProjectiveMap

#: What each vertex of the floor quadrilateral is, and the frame corner it maps to.
VERTEX_ROLES = (
    "0 near-right -> frame corner (P, Q), bottom-right",
    "1 near-left  -> frame corner (0, Q), bottom-left",
    "2 far-right  -> frame corner (P, 0), top-right",
    "3 far-left   -> frame corner (0, 0), top-left",
)

# Area of a triangle of vertices, relative to the largest one, below which it counts as
# collinear. Both solutions divide by such areas, so rounding errors grow like
# eps / ratio: 1e-6 keeps the maps good to ~1e-10 (tests/test_exact.py measures it).
RELATIVE_AREA_TOL = 1e-6

# Point sets thinner than this (width over length) are slivers, refused.
MIN_ASPECT = 1e-3

# Points farther from their plane's origin than this many times their own size make the
# paper's coefficients (c1 = -(a1*x + b1*y) near the data, ...) cancel to fewer than
# about 1e-16 * 1e6 = 1e-10 relative: refuse rather than return a map that poor.
MAX_RELATIVE_OFFSET = 1e6

# The triangles of the paper's complexes, and the turn each one measures when the
# quadrilateral is walked 0 -> 1 -> 3 -> 2 (the frame's corners in order).
_TRIANGLES = {"C013": (0, 1, 3), "C021": (0, 2, 1), "C032": (0, 3, 2), "C132": (1, 3, 2)}
# vertex -> (complex, sign): the turn at the vertex is sign * complex.
_TURNS = {1: ("C013", 1), 3: ("C132", 1), 2: ("C032", 1), 0: ("C021", -1)}


def triangular_complexes(quad):
    """The paper's triangular complexes C013, C021, C032, C132 (twice signed areas).

    Parameters
    ----------
    quad : (..., 4, 2) array_like
        Floor vertices 0..3 (see the module docstring), any leading shape.

    Returns
    -------
    C013, C021, C032, C132 : (...) ndarray, floor units squared
    """
    v = np.asarray(quad, dtype=float)
    x0, x1, x2, x3 = (v[..., i, 0] for i in range(4))
    y0, y1, y2, y3 = (v[..., i, 1] for i in range(4))
    C013 = x0 * (y1 - y3) + x1 * (y3 - y0) + x3 * (y0 - y1)
    C021 = x0 * (y2 - y1) + x2 * (y1 - y0) + x1 * (y0 - y2)
    C032 = x0 * (y3 - y2) + x3 * (y2 - y0) + x2 * (y0 - y3)
    C132 = x1 * (y3 - y2) + x3 * (y2 - y1) + x2 * (y1 - y3)
    return C013, C021, C032, C132


@dataclass(frozen=True, eq=False)
class ClosedForm:
    """The paper's closed-form solution, with its intermediate quantities.

    All fields broadcast over the leading shape of the quadrilaterals given to
    :func:`closed_form`. ``coefficients[..., k]`` is parameter k in the order
    a1, b1, c1, a2, b2, c2, a, b, for pixels measured from the calibration rectangle's
    top-left corner (the paper's shifted origin).
    """

    C013: np.ndarray
    C021: np.ndarray
    C032: np.ndarray
    C132: np.ndarray
    znam: np.ndarray
    kfc1: np.ndarray
    kfc2: np.ndarray
    coefficients: np.ndarray


def closed_form(quad, size) -> ClosedForm:
    """The paper's formulas, as printed, vectorized over many quadrilaterals.

    No validation: degenerate input gives infinities or NaN. Use :func:`exact_map` for
    a checked solution.

    Parameters
    ----------
    quad : (..., 4, 2) array_like, floor units
        Vertices 0..3.
    size : (P, Q)
        Width and height of the calibration rectangle, pixels (the whole frame in the
        paper's main case).
    """
    v = np.asarray(quad, dtype=float)
    P, Q = (float(s) for s in size)
    x0, x1, x2, x3 = (v[..., i, 0] for i in range(4))
    y0, y1, y2, y3 = (v[..., i, 1] for i in range(4))
    C013, C021, C032, C132 = triangular_complexes(v)
    with np.errstate(divide="ignore", invalid="ignore"):
        znam = (x0 * y1 - x1 * y0) / C013 + (x1 * y2 - x2 * y1) / C132 + (x2 * y0 - x0 * y2) / C032
        kfc1 = P * C021 / (C132 * C013 * znam)
        kfc2 = Q * C021 / (C132 * C032 * znam)
        a = ((y0 - y1) / C013 + (y1 - y2) / C132 + (y2 - y0) / C032) / znam
        b = ((x1 - x0) / C013 + (x2 - x1) / C132 + (x0 - x2) / C032) / znam
    coefficients = np.stack(
        [
            (y3 - y1) * kfc1,
            (x1 - x3) * kfc1,
            (x3 * y1 - x1 * y3) * kfc1,
            (y2 - y3) * kfc2,
            (x3 - x2) * kfc2,
            (x2 * y3 - x3 * y2) * kfc2,
            a,
            b,
        ],
        axis=-1,
    )
    return ClosedForm(C013, C021, C032, C132, znam, kfc1, kfc2, coefficients)


def _rectangle(frame, rect) -> tuple[float, float, float, float]:
    """(p3, q3, p0, q0) of the calibration rectangle, checked."""
    if (frame is None) == (rect is None):
        raise InputError("give exactly one of frame=(P, Q) and rect=(p3, q3, p0, q0)")
    if frame is not None:
        if len(frame) != 2:
            raise InputError(f"frame must be (P, Q), got {frame!r}")
        P, Q = as_positive(frame[0], "frame width P"), as_positive(frame[1], "frame height Q")
        return 0.0, 0.0, P, Q
    if len(rect) != 4:
        raise InputError(f"rect must be (p3, q3, p0, q0), got {rect!r}")
    try:
        p3, q3, p0, q0 = (float(value) for value in rect)
    except (TypeError, ValueError) as exc:
        raise InputError(f"rect must be four numbers, got {rect!r}") from exc
    if not np.isfinite([p3, q3, p0, q0]).all():
        raise InputError(f"rect must be finite, got {rect!r}")
    if not (p0 > p3 and q0 > q3):
        raise InputError(
            f"rect (p3, q3, p0, q0) = {rect!r} must have its bottom-right corner (p0, q0) "
            "right of and below its top-left corner (p3, q3)"
        )
    return p3, q3, p0, q0


def _check_triangles(points: np.ndarray, what: str, triangles, origin: str) -> None:
    """Raise if any triangle of `points` is (nearly) collinear, or the points lie so far
    from the origin of their plane that the map's coefficients cannot hold them.

    A triangle counts as collinear when its area is below RELATIVE_AREA_TOL of the
    largest triangle's: a ratio of areas, unchanged by any affine map, so a quadrilateral
    that is long and thin is judged by its shape alone, unless it is a sliver (its width
    below MIN_ASPECT of its length).
    """
    centred = points - points.mean(axis=0)
    size2 = np.mean(np.sum(centred**2, axis=1))
    if size2 == 0.0:
        raise DegenerateGeometryError(f"all {what} coincide", tuple(range(len(points))))
    distance = np.abs(points.mean(axis=0)).max() / np.sqrt(size2)
    if distance > MAX_RELATIVE_OFFSET:
        raise DegenerateGeometryError(
            f"the {what} lie {distance:.1e} times their own size far from the {origin}: "
            "the map's coefficients would lose their precision; move the origin near them"
        )
    spread = np.linalg.eigvalsh(centred.T @ centred)
    if spread[0] <= (MIN_ASPECT**2) * spread[1]:
        raise DegenerateGeometryError(
            f"the {what} form a sliver more than {1 / MIN_ASPECT:.0f} times longer than "
            "wide: the map across it is not determined; spread the points out"
        )
    areas = {}
    for i, j, k in triangles:
        (xi, yi), (xj, yj), (xk, yk) = centred[i], centred[j], centred[k]
        areas[i, j, k] = abs(xi * (yj - yk) + xj * (yk - yi) + xk * (yi - yj))
    largest = max(areas.values())
    for (i, j, k), area in areas.items():
        if area <= RELATIVE_AREA_TOL * largest:
            i, j, k = sorted((i, j, k))
            raise DegenerateGeometryError(
                f"{what} {i}, {j} and {k} are collinear (or nearly): no projective map "
                "through them; use four points with no three on one line",
                (i, j, k),
            )


def _check_not_folded(quad: np.ndarray) -> None:
    """Raise unless the quadrilateral walked 0 -> 1 -> 3 -> 2 is convex."""
    complexes = dict(zip(_TRIANGLES, triangular_complexes(quad - quad.mean(axis=0))))
    turn = {vertex: sign * np.sign(complexes[name]) for vertex, (name, sign) in _TURNS.items()}
    if len(set(turn.values())) == 1:
        return
    positive = sorted(v for v, s in turn.items() if s > 0)
    negative = sorted(v for v, s in turn.items() if s < 0)
    odd = min(positive, negative, key=len)
    rest = positive if odd is negative else negative
    if len(odd) == 1:
        detail = f"vertex {odd[0]} lies inside the triangle of vertices {', '.join(map(str, rest))}"
    else:
        detail = f"the sides cross: vertices {odd[0]} and {odd[1]} look swapped"
    raise DegenerateGeometryError(
        f"the floor quadrilateral folds ({detail}); vertices must run 0 near-right, "
        "1 near-left, 3 far-left, 2 far-right around it",
        tuple(odd),
    )


def exact_map(quad, frame=None, *, rect=None) -> ProjectiveMap:
    """The exact map sending the four floor vertices to the frame's (or a rectangle's) corners.

    Parameters
    ----------
    quad : (4, 2) array_like, floor units
        Vertices 0 near-right, 1 near-left, 2 far-right, 3 far-left (module docstring).
    frame : (P, Q), optional
        Frame width and height, pixels: vertex 0 maps to (P, Q), 3 to (0, 0).
    rect : (p3, q3, p0, q0), optional
        A calibration rectangle instead: vertex 3 maps to (p3, q3), 0 to (p0, q0),
        1 to (p3, q0), 2 to (p0, q3).

    Returns
    -------
    ProjectiveMap
        Floor -> image in full-frame pixels.

    Raises
    ------
    DegenerateGeometryError
        Three vertices collinear, or the quadrilateral folds (wrong vertex order); the
        error's ``points`` name the offending vertices.

    Notes
    -----
    The paper's closed form (:func:`closed_form`) is evaluated with the floor origin
    moved to the vertices' centroid, which leaves the complexes unchanged and keeps
    products such as x0*y1 - x1*y0 free of cancellation for far-off coordinates; the
    result is then shifted back, and to the rectangle's pixel origin.

    Examples
    --------
    >>> H = exact_map([[44, -21], [44, 22], [198, -83], [182, 34]], frame=(176, 144))
    >>> round(H.a1, 4), round(H.c2, 3)
    (0.7176, 372.395)
    """
    quad = as_points(quad, "quad", n=4)
    p3, q3, p0, q0 = _rectangle(frame, rect)
    _check_triangles(quad, "vertices", _TRIANGLES.values(), "floor origin")
    _check_not_folded(quad)
    centroid = quad.mean(axis=0)
    coefficients = closed_form(quad - centroid, (p0 - p3, q0 - q3)).coefficients
    H_rect_centred = ProjectiveMap.from_vector(coefficients).as_matrix()
    shift_pixels = np.array([[1.0, 0.0, p3], [0.0, 1.0, q3], [0.0, 0.0, 1.0]])
    shift_floor = np.array([[1.0, 0.0, -centroid[0]], [0.0, 1.0, -centroid[1]], [0.0, 0.0, 1.0]])
    H = shift_pixels @ H_rect_centred @ shift_floor
    # The vertices lie in front of the camera: fix the sign of the matrix accordingly.
    depth = H[2, :2] @ quad[0] + H[2, 2]
    return ProjectiveMap.from_matrix(np.sign(depth) * H)


def rectangle_corners(rect) -> np.ndarray:
    """Pixels of the rectangle's corners in vertex order 0..3, shape (4, 2).

    Parameters
    ----------
    rect : (p3, q3, p0, q0)
    """
    p3, q3, p0, q0 = _rectangle(None, rect)
    return np.array([[p0, q0], [p3, q0], [p0, q3], [p3, q3]])


def normalize_points(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Whiten `points` for conditioning: centroid 0, covariance the identity.

    It is Hartley's normalization made anisotropic, so that long thin point sets (the far
    rows of a floor seen at a grazing angle) are as well conditioned as round ones.

    Parameters
    ----------
    points : (N, 2) ndarray, not all on one line

    Returns
    -------
    T : (3, 3) ndarray
        The affine normalization, acting on homogeneous (x, y, 1).
    normalized : (N, 2) ndarray
        The points after T, computed as W @ (x - centroid): centring first keeps the
        digits that W @ x - W @ centroid would cancel.
    """
    centroid = points.mean(axis=0)
    centred = points - centroid
    eigenvalues, eigenvectors = np.linalg.eigh(centred.T @ centred / len(points))
    W = eigenvectors.T / np.sqrt(eigenvalues)[:, None]
    T = np.eye(3)
    T[:2, :2] = W
    T[:2, 2] = -W @ centroid
    return T, centred @ W.T


_ALL_TRIANGLES = ((0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3))


def four_point_map(floor_xy, image_pq) -> ProjectiveMap:
    """The exact map through four floor points and their pixels, any layout.

    Solves the 8x8 linear system of the four correspondences in normalized coordinates
    (:func:`normalize_points` on both planes), with the normalized matrix's last
    entry fixed to 1.

    Parameters
    ----------
    floor_xy : (4, 2) array_like, floor units
    image_pq : (4, 2) array_like, pixels

    Raises
    ------
    DegenerateGeometryError
        Three points collinear on either plane, or a correspondence that folds (some
        points would be behind the camera while others are in front).
    """
    floor_xy = as_points(floor_xy, "floor_xy", n=4)
    image_pq = as_points(image_pq, "image_pq", n=4)
    _check_triangles(floor_xy, "floor points", _ALL_TRIANGLES, "floor origin")
    _check_triangles(image_pq, "image points", _ALL_TRIANGLES, "pixel origin")
    T_floor, xy = normalize_points(floor_xy)
    T_image, pq = normalize_points(image_pq)
    system = np.zeros((8, 8))
    rhs = np.zeros(8)
    for k, ((x, y), (p, q)) in enumerate(zip(xy, pq)):
        system[2 * k] = [x, y, 1, 0, 0, 0, -p * x, -p * y]
        system[2 * k + 1] = [0, 0, 0, x, y, 1, -q * x, -q * y]
        rhs[2 * k], rhs[2 * k + 1] = p, q
    if np.linalg.cond(system) > 1e12:
        raise DegenerateGeometryError("the four correspondences are too close to degenerate")
    h = np.linalg.solve(system, rhs)
    H_normalized = np.append(h, 1.0).reshape(3, 3)
    H = np.linalg.inv(T_image) @ H_normalized @ T_floor
    depth = floor_xy @ H[2, :2] + H[2, 2]
    if not (np.all(depth > 0) or np.all(depth < 0)):
        # Name the minority; on a 2-2 tie, the pair behind the camera of the first point.
        majority = np.sign(np.sign(depth).sum()) or np.sign(depth[0])
        behind = tuple(int(i) for i in np.flatnonzero(np.sign(depth) != majority))
        raise DegenerateGeometryError(
            "the correspondence folds: no camera sees floor points "
            f"{', '.join(map(str, behind))} on the same side as the others; check the point order",
            behind,
        )
    return ProjectiveMap.from_matrix(np.sign(depth[0]) * H)
