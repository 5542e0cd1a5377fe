"""Worst-case floor errors of the four-point calibration: the paper's error analysis.

Each of the eight calibration coordinates (the floor points seen at the corners of the
frame, or of a calibration rectangle) is wrong by a fixed amount ``delta`` of unknown
sign. How wrong can the floor point of each pixel be? The paper answers with

- a **crude majorant** (:func:`majorant`): bounds on the triangular complexes and on
  every coefficient by logarithmic differentiation, which overshoot by far;
- **first-order variations** (:func:`first_order_variations`) of the complexes, of
  znam, kfc1, kfc2, of the eight coefficients and of a floor point x = u/w, y = -v/w;
- the **error field** (:func:`error_field`, the paper's 8-step algorithm): per pixel,
  the largest |dx| and |dy| over the 256 sign vectors, exactly (the map solved again
  for each perturbed quadrilateral) or linearized (then the maximum is the L1 norm of
  the pixel's sensitivity row, :func:`floor_sensitivity`);
- **calibration rectangles** (``rect=``, :func:`rectangle_scan`).

One step past the paper, :func:`box_worst_case` and ``error_field(method="box")``
look for the largest error over the whole box of errors, not only its 256 vertices, and
the Notes of :func:`box_worst_case` show why it is always a vertex (or unbounded).

Sign vectors (docs/conventions.md): vector n has bit i for coordinate i in the order
dx0, dy0, dx1, dy1, dx2, dy2, dx3, dy3; a set bit is a negative error. Vector 39 widens
the field of view, 216 = 255 - 39 narrows it.

Calibration rectangles follow the paper's steps 1 to 4: ``quad`` is always the floor
seen at the corners of the whole frame, which fixes the true map; a rectangle
(p3, q3)-(p0, q0) of the frame is calibrated with the floor points that map gives its
corners, and pixels are counted from its top-left corner inside the formulas.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ._arrays import as_points, as_positive
from .errors import DegenerateGeometryError, InputError
from .exact import closed_form, exact_map, rectangle_corners, triangular_complexes
from .fields import frame_grid, summarize, value_at
from .projective import ProjectiveMap
from .units import check_unit

#: The eight calibration coordinates, in the order of the bits of a sign vector.
COORDINATE_NAMES = ("dx0", "dy0", "dx1", "dy1", "dx2", "dy2", "dx3", "dy3")
#: The paper's sign vector that widens the field of view, and its opposite.
WIDENING_VECTOR = 39
NARROWING_VECTOR = 216
#: The methods of :func:`error_field`.
METHODS = ("exact", "linear", "box", "majorant")

# The exact field is scanned in float32 (twice the speed of float64 and half the
# memory traffic), then the error of the vector each pixel picked is computed again in
# float64. The scan works on the differences of the perturbed and nominal inverse maps,
# so its rounding is relative to the error itself (measured: below 3e-6 on the worked
# example and on random cameras, for errors of 1 mm to 1 cm). Each error is kept as an
# int32 key: the bits of |error| (ordered like the floats they are, for non-negative
# floats) with the lowest _KEY_BITS replaced by the map's number counted down, so one
# maximum keeps both the largest error and its vector (the smaller number on ties),
# and the truncation costs at most 2^-15 (3.1e-5) relative. Two vectors whose errors
# differ by less than SCAN_RTOL can be ranked the wrong way round, and the reported
# maximum can fall short of the true one by that much (tests/test_bounds.py).
SCAN_RTOL = 4e-5
_KEY_BITS = 8
_KEY_LAST = (1 << _KEY_BITS) - 1
_KEY_MASK = 0x7FFFFFFF & ~_KEY_LAST  # drops the sign bit too: the key of |error|
_INF_KEY = 0x7F800000  # float32 inf; keys at or above it mark pixels with no finite bound
# The linearized field is evaluated in float32 too: its relative rounding, measured
# against the float64 enumeration of the paper's first-order variations, is below 1e-6;
# sensitivities that small relative to the row can get the wrong sign bit, which changes
# the reported vector only between vectors that tie to that accuracy.
LINEAR_RTOL = 1e-5
# Pixels per block of work: small enough that a block's float32 buffers (about 1 MB)
# stay in the 2 MB L2 cache, large enough that numpy's per-call overhead stays small
# beside the arithmetic. Measured on a 1920 x 1080 frame: 2^14 pixels takes 2.05 s,
# 2^13 2.2 s, 2^16 3.0 s. The blocks run one after another: on this 2-core machine two
# threads took 1.6-2.4x the time of one (each numpy call on a block lasts microseconds,
# and handing the interpreter lock back and forth at that rate costs more than the
# second core gives; blocks large enough to amortize it no longer fit the cache).
_BLOCK_PIXELS = 1 << 14


# -- sign vectors ----------------------------------------------------------------------


def sign_vectors() -> np.ndarray:
    """The 256 sign vectors in the paper's numbering.

    Returns
    -------
    (256, 8) ndarray of +1.0 and -1.0
        Row n, column i: -1 where bit i of n is set (a negative error of coordinate i,
        in the order dx0, dy0, dx1, dy1, dx2, dy2, dx3, dy3).

    Examples
    --------
    >>> sign_vectors()[39]
    array([-1., -1., -1.,  1.,  1., -1.,  1.,  1.])
    """
    bits = (np.arange(256)[:, None] >> np.arange(8)) & 1
    return 1.0 - 2.0 * bits


def vector_number(signs) -> int:
    """The paper's number of a sign vector: bit i set where coordinate i is negative.

    Parameters
    ----------
    signs : (8,) array_like
        Signs (or errors) of dx0, dy0, dx1, dy1, dx2, dy2, dx3, dy3; zero counts as
        positive.

    Examples
    --------
    >>> vector_number([-1, -1, -1, 1, 1, -1, 1, 1])
    39
    """
    signs = np.asarray(signs, dtype=float)
    if signs.shape != (8,):
        raise InputError(f"a sign vector has 8 entries, got shape {signs.shape}")
    return int(np.sum((signs < 0) << np.arange(8)))


# -- the calibration being analysed ------------------------------------------------


@dataclass(frozen=True, eq=False)
class _Calibration:
    """The full-frame map, the calibration rectangle and its floor points."""

    map: ProjectiveMap  # the true map, full-frame pixels
    frame: tuple[float, float]
    rect: tuple[float, float, float, float]
    quad: np.ndarray  # (4, 2) floor points of the frame corners
    calibration_quad: np.ndarray  # (4, 2) floor points of the rectangle's corners

    @property
    def size(self) -> tuple[float, float]:
        p3, q3, p0, q0 = self.rect
        return p0 - p3, q0 - q3

    @property
    def centroid(self) -> np.ndarray:
        return self.calibration_quad.mean(axis=0)

    def shift(self) -> np.ndarray:
        """(3, 3): full-frame pixels (p, q, 1) to the rectangle's (p - p3, q - q3, 1)."""
        p3, q3 = self.rect[:2]
        return np.array([[1.0, 0.0, -p3], [0.0, 1.0, -q3], [0.0, 0.0, 1.0]])


def _calibration(quad, frame, rect) -> _Calibration:
    quad = as_points(quad, "quad", n=4)
    if frame is None or len(frame) != 2:
        raise InputError(f"frame must be (P, Q) in pixels, got {frame!r}")
    P, Q = as_positive(frame[0], "frame width P"), as_positive(frame[1], "frame height Q")
    H = exact_map(quad, frame=(P, Q))
    if rect is None:
        return _Calibration(H, (P, Q), (0.0, 0.0, P, Q), quad, quad)
    corners = rectangle_corners(rect)  # checks the order of the corners
    p3, q3 = corners[3]
    p0, q0 = corners[0]
    if not (0 <= p3 and p0 <= P and 0 <= q3 and q0 <= Q):
        raise InputError(
            f"the calibration rectangle ({p3:g}, {q3:g})-({p0:g}, {q0:g}) leaves the frame "
            f"0..{P:g} x 0..{Q:g} px; give corners inside it"
        )
    calibration_quad = H.to_floor(corners)
    try:
        exact_map(calibration_quad, rect=(p3, q3, p0, q0))
    except DegenerateGeometryError as exc:
        raise DegenerateGeometryError(
            f"the calibration rectangle ({p3:g}, {q3:g})-({p0:g}, {q0:g}) is too small: {exc}"
        ) from exc
    return _Calibration(H, (P, Q), (p3, q3, p0, q0), quad, calibration_quad)


def _perturbed_quads(cal: _Calibration, delta: float) -> np.ndarray:
    """(256, 4, 2): the calibration quadrilateral, centred, moved by each sign vector."""
    centred = cal.calibration_quad - cal.centroid
    quads = centred[None] + delta * sign_vectors().reshape(256, 4, 2)
    # Every perturbed quadrilateral must still be one a camera can see: its four turns
    # (the complexes, walked 0 -> 1 -> 3 -> 2) keep the nominal signs.
    turns = np.stack(triangular_complexes(quads), axis=-1) * [1, -1, 1, 1]
    nominal = np.sign(np.stack(triangular_complexes(centred), axis=-1) * [1, -1, 1, 1])
    bad = np.flatnonzero(np.any(np.sign(turns) != nominal, axis=-1))
    if bad.size:
        raise InputError(
            f"delta = {delta:g} is too large for this calibration quadrilateral: sign vector "
            f"{bad[0]} folds it or makes three vertices collinear; use a smaller delta"
        )
    return quads


# -- the paper's formulas, vectorized ----------------------------------------------


def _split(quad):
    v = np.asarray(quad, dtype=float)
    return [v[..., i, 0] for i in range(4)], [v[..., i, 1] for i in range(4)]


def _adjugate(H: np.ndarray) -> np.ndarray:
    """(..., 3, 3) adjugates: rows (u, -v, w) of the paper's inverse, x = u/w, y = -v/w.

    Row i of adj(H) is the cross product of the other two columns of H.
    """
    c0, c1, c2 = H[..., :, 0], H[..., :, 1], H[..., :, 2]
    return np.stack([np.cross(c1, c2), np.cross(c2, c0), np.cross(c0, c1)], axis=-2)


def _paper_matrix(coefficients: np.ndarray) -> np.ndarray:
    """(..., 3, 3) [[a1, b1, c1], [a2, b2, c2], [a, b, 1]] from (..., 8)."""
    c = np.asarray(coefficients, dtype=float)
    ones = np.ones(c.shape[:-1] + (1,))
    return np.concatenate([c[..., :6], c[..., 6:8], ones], axis=-1).reshape(c.shape[:-1] + (3, 3))


def _variations(quad, size, dxy) -> dict:
    """The paper's first-order variations, as printed (with the repairs noted).

    quad (4, 2) is the calibration quadrilateral, size (P, Q) its rectangle's size and
    dxy (..., 8) the coordinate errors. Returns the nominal closed form under "nominal"
    and every variation, each (...).
    """
    (x0, x1, x2, x3), (y0, y1, y2, y3) = _split(quad)
    d = np.asarray(dxy, dtype=float)
    dx0, dy0, dx1, dy1, dx2, dy2, dx3, dy3 = np.moveaxis(d, -1, 0)
    P, Q = size
    nominal = closed_form(quad, size)
    C013, C021, C032, C132 = nominal.C013, nominal.C021, nominal.C032, nominal.C132
    znam, kfc1, kfc2 = nominal.znam, nominal.kfc1, nominal.kfc2
    a1, b1, c1, a2, b2, c2, a, b = nominal.coefficients
    dC013 = dx0 * (y1 - y3) + dx1 * (y3 - y0) + dx3 * (y0 - y1) + dy0 * (x3 - x1) + dy1 * (x0 - x3) + dy3 * (x1 - x0)
    dC021 = dx0 * (y2 - y1) + dx2 * (y1 - y0) + dx1 * (y0 - y2) + dy0 * (x1 - x2) + dy2 * (x0 - x1) + dy1 * (x2 - x0)
    dC032 = dx0 * (y3 - y2) + dx3 * (y2 - y0) + dx2 * (y0 - y3) + dy0 * (x2 - x3) + dy3 * (x0 - x2) + dy2 * (x3 - x0)
    dC132 = dx1 * (y3 - y2) + dx3 * (y2 - y1) + dx2 * (y1 - y3) + dy1 * (x2 - x3) + dy3 * (x1 - x2) + dy2 * (x3 - x1)
    dznam = (
        (dy1 * x0 + dx0 * y1 - dy0 * x1 - dx1 * y0) / C013 - dC013 * (x0 * y1 - x1 * y0) / C013**2
        + (dy2 * x1 + dx1 * y2 - dy1 * x2 - dx2 * y1) / C132 - dC132 * (x1 * y2 - x2 * y1) / C132**2
        + (dy0 * x2 + dx2 * y0 - dy2 * x0 - dx0 * y2) / C032 - dC032 * (x2 * y0 - x0 * y2) / C032**2
    )  # fmt: skip
    # The frame corners are exact pixels: dP = dQ = 0. The text labels the second line
    # "dkfc1" too (a misprint: it is dkfc2, with C032 where dkfc1 has C013).
    dkfc1 = kfc1 * (dC021 / C021 - dC132 / C132 - dC013 / C013 - dznam / znam)
    dkfc2 = kfc2 * (dC021 / C021 - dC132 / C132 - dC032 / C032 - dznam / znam)
    # The text writes da1 = a1 * ((dy3 - dy1)/(y3 - y1) + dkfc1/kfc1), and so on: the
    # product rule below is the same, and stays defined when a factor such as y3 - y1
    # is zero.
    da1 = (dy3 - dy1) * kfc1 + (y3 - y1) * dkfc1
    db1 = (dx1 - dx3) * kfc1 + (x1 - x3) * dkfc1
    dc1 = (dx3 * y1 + dy1 * x3 - dx1 * y3 - dy3 * x1) * kfc1 + (x3 * y1 - x1 * y3) * dkfc1
    da2 = (dy2 - dy3) * kfc2 + (y2 - y3) * dkfc2
    db2 = (dx3 - dx2) * kfc2 + (x3 - x2) * dkfc2
    dc2 = (dx2 * y3 + dy3 * x2 - dx3 * y2 - dy2 * x3) * kfc2 + (x2 * y3 - x3 * y2) * dkfc2
    da = (
        (dy0 - dy1) / C013 - dC013 * (y0 - y1) / C013**2
        + (dy1 - dy2) / C132 - dC132 * (y1 - y2) / C132**2
        + (dy2 - dy0) / C032 - dC032 * (y2 - y0) / C032**2
    ) / znam - dznam * a / znam  # fmt: skip
    # The text ends db with "- dznam * a / znam": damaged; b = (...)/znam gives b here.
    db = (
        (dx1 - dx0) / C013 - dC013 * (x1 - x0) / C013**2
        + (dx2 - dx1) / C132 - dC132 * (x2 - x1) / C132**2
        + (dx0 - dx2) / C032 - dC032 * (x0 - x2) / C032**2
    ) / znam - dznam * b / znam  # fmt: skip
    return {
        "nominal": nominal,
        "dC013": dC013, "dC021": dC021, "dC032": dC032, "dC132": dC132,
        "dznam": dznam, "dkfc1": dkfc1, "dkfc2": dkfc2,
        "dcoefficients": np.stack([da1, db1, dc1, da2, db2, dc2, da, db], axis=-1),
    }  # fmt: skip


def _floor_partials(coefficients, p, q):
    """The paper's partial derivatives of x = u/w and y = -v/w by the 8 coefficients.

    p, q (M,) are pixels counted from the calibration rectangle's corner. Returns two
    (M, 8) arrays, columns in the order a1, b1, c1, a2, b2, c2, a, b.
    """
    a1, b1, c1, a2, b2, c2, a, b = coefficients
    w = (b * a2 - b2 * a) * p + (b1 * a - b * a1) * q + (b2 * a1 - b1 * a2)
    u = (b2 - b * c2) * p + (b * c1 - b1) * q + (b1 * c2 - b2 * c1)
    v = (a2 - a * c2) * p + (a * c1 - a1) * q + (a1 * c2 - a2 * c1)
    w2 = w * w
    dx = [
        u * (b * q - b2) / w2,  # a1
        (c2 - q) / w + u * (a2 - a * q) / w2,  # b1
        (b * q - b2) / w,  # c1
        u * (b1 - b * p) / w2,  # a2
        (p - c1) / w + u * (a * p - a1) / w2,  # b2
        (b1 - b * p) / w,  # c2
        u * (b2 * p - b1 * q) / w2,  # a
        (c1 * q - c2 * p) / w + u * (a1 * q - a2 * p) / w2,  # b
    ]
    # The text's terms in da and db of dy are damaged ("v*(a2*p - b2*p)", "v*(b1*q -
    # a1*q)"); derived from y = -v/w: dy/da = (p*c2 - q*c1)/w + v*(b1*q - b2*p)/w^2 and
    # dy/db = v*(a2*p - a1*q)/w^2 (checked against casadi's derivatives in the tests).
    dy = [
        (q - c2) / w + v * (b2 - b * q) / w2,  # a1
        v * (a * q - a2) / w2,  # b1
        (a2 - q * a) / w,  # c1
        (c1 - p) / w + v * (b * p - b1) / w2,  # a2
        v * (a1 - a * p) / w2,  # b2
        (p * a - a1) / w,  # c2
        (p * c2 - q * c1) / w + v * (b1 * q - b2 * p) / w2,  # a
        v * (a2 * p - a1 * q) / w2,  # b
    ]
    return np.stack(dx, axis=-1), np.stack(dy, axis=-1)


# -- the crude majorant ----------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Majorant:
    """The paper's crude majorant of the calibration errors' effect.

    Attributes
    ----------
    D : dict
        D013, D021, D032, D132 as the text defines them, e.g.
        D013 = |y1-y3| + |y3-y0| + |y0-y1| + 2|x0+x1+x3|, floor units: the bound on
        |dC013| per unit of error.
    D_tight : dict
        The smallest such bounds, the sums of the absolute partial derivatives, e.g.
        |y1-y3| + |y3-y0| + |y0-y1| + |x3-x1| + |x0-x3| + |x1-x0|: the largest |dC| over
        the 256 sign vectors, to first order.
    R : float
        The common term: a bound on |d znam / znam| per unit of error, per floor unit.
    coefficient_bounds : (8,) ndarray
        Bounds on |da1|, |db1|, |dc1|, |da2|, |db2|, |dc2|, |da|, |db| (units of each
        coefficient) for errors of size ``delta``.
    delta : float
        Size of the coordinate errors, floor units.
    pixel_error : (dP, dQ)
        Error of the rectangle's size, pixels (the text's dP/P and dQ/Q terms).
    calibration_quad : (4, 2) ndarray
        The vertices it was computed for, floor units.
    size : (P, Q)
        The calibration rectangle's size, pixels.
    """

    D: dict
    D_tight: dict
    R: float
    coefficient_bounds: np.ndarray
    delta: float
    pixel_error: tuple[float, float]
    calibration_quad: np.ndarray
    size: tuple[float, float]

    def __post_init__(self):
        self.coefficient_bounds.flags.writeable = False
        self.calibration_quad.flags.writeable = False


def _majorant(quad, size, delta: float, pixel_error=(0.0, 0.0)) -> Majorant:
    (x0, x1, x2, x3), (y0, y1, y2, y3) = _split(quad)
    nominal = closed_form(quad, size)
    C = dict(zip(("C013", "C021", "C032", "C132"), (nominal.C013, nominal.C021, nominal.C032, nominal.C132)))
    triangles = {"013": (0, 1, 3), "021": (0, 2, 1), "032": (0, 3, 2), "132": (1, 3, 2)}
    xs, ys = (x0, x1, x2, x3), (y0, y1, y2, y3)
    D, D_tight = {}, {}
    for name, (i, j, k) in triangles.items():
        # C_ijk = xi(yj - yk) + xj(yk - yi) + xk(yi - yj): its partial derivatives.
        by_y = abs(ys[j] - ys[k]) + abs(ys[k] - ys[i]) + abs(ys[i] - ys[j])
        D["D" + name] = float(by_y + 2 * abs(xs[i] + xs[j] + xs[k]))
        D_tight["D" + name] = float(by_y + abs(xs[k] - xs[j]) + abs(xs[i] - xs[k]) + abs(xs[j] - xs[i]))
    D013, D021, D032, D132 = D["D013"], D["D021"], D["D032"], D["D132"]
    S013, S021, S032, S132 = (float(C[n]) for n in ("C013", "C021", "C032", "C132"))  # signed
    C013, C021, C032, C132 = abs(S013), abs(S021), abs(S032), abs(S132)
    R = (
        (abs(x0) + abs(x1) + abs(y0) + abs(y1)) / C013 + D013 * abs(x0 * y1 - y0 * x1) / C013**2
        + (abs(x1) + abs(x2) + abs(y1) + abs(y2)) / C132 + D132 * abs(x1 * y2 - y1 * x2) / C132**2
        + (abs(x0) + abs(x2) + abs(y0) + abs(y2)) / C032 + D032 * abs(y0 * x2 - x0 * y2) / C032**2
    ) / abs(float(nominal.znam))  # fmt: skip
    P, Q = size
    dP, dQ = (float(e) for e in pixel_error)
    a1, b1, c1, a2, b2, c2, a, b = (float(c) for c in nominal.coefficients)
    kfc1_terms = D021 / C021 + D132 / C132 + D013 / C013
    kfc2_terms = D021 / C021 + D132 / C132 + D032 / C032
    # a = N_a / znam with N_a = (y0-y1)/C013 + (y1-y2)/C132 + (y2-y0)/C032, and
    # |d((y0-y1)/C013)| <= 2 delta/|C013| + |y0-y1| D013 delta / C013^2, and so on.
    a_numerator = (2 / C032 + D032 * abs(y2 - y0) / C032**2 + 2 / C013 + D013 * abs(y0 - y1) / C013**2
                   + 2 / C132 + D132 * abs(y1 - y2) / C132**2)
    # The text's db line repeats the y terms of da (damaged); b's numerator has the x
    # differences x0-x2, x1-x0, x2-x1 instead.
    b_numerator = (2 / C032 + D032 * abs(x0 - x2) / C032**2 + 2 / C013 + D013 * abs(x1 - x0) / C013**2
                   + 2 / C132 + D132 * abs(x2 - x1) / C132**2)
    # The text writes each bound as |coefficient| times its logarithmic variation, e.g.
    # |a1| {dP/P + delta [D021/|C021| + D132/|C132| + D013/|C013| + 2/|y3-y1| + R]}.
    # Since |a1| = |y3-y1| |kfc1|, the factor's own term |a1| 2/|y3-y1| is 2 |kfc1|:
    # written so, the bound stays defined when a factor (here y3 - y1) is zero.
    k1, k2, znam = abs(float(nominal.kfc1)), abs(float(nominal.kfc2)), abs(float(nominal.znam))
    bounds = np.array([
        abs(a1) * (dP / P + delta * (kfc1_terms + R)) + delta * 2 * k1,
        abs(b1) * (dP / P + delta * (kfc1_terms + R)) + delta * 2 * k1,
        # The text's c1 line is damaged ("+ D0", "|(y1*x3*y3*x1)|"): the factor of c1 is
        # x3*y1 - x1*y3, whose variation is at most delta*(|x1|+|x3|+|y1|+|y3|).
        abs(c1) * (dP / P + delta * (kfc1_terms + R)) + delta * (abs(x1) + abs(x3) + abs(y1) + abs(y3)) * k1,
        abs(a2) * (dQ / Q + delta * (kfc2_terms + R)) + delta * 2 * k2,
        abs(b2) * (dQ / Q + delta * (kfc2_terms + R)) + delta * 2 * k2,
        # The text repeats D013/|C013| in the c2 line from the c1 line; kfc2 has C032, as in
        # the a2 and b2 lines, so D032/|C032| is used (kfc2_terms).
        abs(c2) * (dQ / Q + delta * (kfc2_terms + R)) + delta * (abs(x2) + abs(x3) + abs(y2) + abs(y3)) * k2,
        # |a| * numerator / |N_a| = numerator / |znam|.
        delta * (a_numerator / znam + abs(a) * R),
        delta * (b_numerator / znam + abs(b) * R),
    ])  # fmt: skip
    return Majorant(D, D_tight, float(R), bounds, delta, (dP, dQ), np.array(quad, dtype=float), tuple(size))


def majorant(quad, frame, delta: float = 1.0, *, rect=None, pixel_error=(0.0, 0.0)) -> Majorant:
    """The paper's crude majorant: bounds on dC*** and on every coefficient.

    Parameters
    ----------
    quad : (4, 2) array_like, floor units
        Floor points seen at the frame's corners, vertices 0..3 (docs/conventions.md).
    frame : (P, Q)
        Frame size, pixels.
    delta : float
        Size of every coordinate's error, floor units.
    rect : (p3, q3, p0, q0), optional
        Calibrate on this rectangle of the frame (the floor points of its corners come
        from the full-frame map).
    pixel_error : (dP, dQ)
        Error of the calibration rectangle's size, pixels (0 for exact frame corners).

    Returns
    -------
    Majorant

    Notes
    -----
    The text bounds dC013 = dx0(y1-y3) + ... + dy0(x3-x1) + ... term by term,
    writing the x part as x0(dy1-dy3) + x1(dy3-dy0) + x3(dy0-dy1) <= 2|x0+x1+x3|
    delta. Taken literally (it is reproduced here) that is not a bound when the x
    have different signs, and it changes with the floor origin while dC does not; the
    correct term-by-term bound is 2(|x0|+|x1|+|x3|), and the tight one (the largest
    |dC| over the sign vectors, to first order) is in :attr:`Majorant.D_tight`. All
    coefficient bounds then follow the text's logarithmic differentiation with the
    common term R (repairs of damaged formulas are noted in the source).

    Examples
    --------
    >>> m = majorant([[44, -21], [44, 22], [198, -83], [182, 34]], (176, 144), 1.0)
    >>> m.D
    {'D013': 650.0, 'D021': 782.0, 'D032': 1082.0, 'D132': 1082.0}
    """
    cal = _calibration(quad, frame, rect)
    delta = as_positive(delta, "delta (the size of the calibration errors)")
    return _majorant(cal.calibration_quad, cal.size, delta, pixel_error)


# -- first-order variations ----------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Variations:
    """First-order variations of the paper's quantities for given coordinate errors.

    Every variation has the leading shape of ``dxy`` (without its last axis).

    Attributes
    ----------
    dxy : (..., 8) ndarray, floor units
        The errors, in the order dx0, dy0, dx1, dy1, dx2, dy2, dx3, dy3.
    dC013, dC021, dC032, dC132 : (...) ndarray, floor units squared
    dznam, dkfc1, dkfc2 : (...) ndarray
    dcoefficients : (..., 8) ndarray
        da1, db1, dc1, da2, db2, dc2, da, db (units of each coefficient).
    pixels : (M..., 2) ndarray or None, pixels
        Full-frame pixels whose floor points were varied.
    dfloor : (..., M..., 2) ndarray or None, floor units
        First-order (dx, dy) of the floor point of each pixel.
    calibration_quad : (4, 2) ndarray, floor units
    rect : (p3, q3, p0, q0)
    """

    dxy: np.ndarray
    dC013: np.ndarray
    dC021: np.ndarray
    dC032: np.ndarray
    dC132: np.ndarray
    dznam: np.ndarray
    dkfc1: np.ndarray
    dkfc2: np.ndarray
    dcoefficients: np.ndarray
    pixels: np.ndarray | None
    dfloor: np.ndarray | None
    calibration_quad: np.ndarray
    rect: tuple[float, float, float, float]

    def __post_init__(self):
        for name in ("dxy", "dC013", "dC021", "dC032", "dC132", "dznam", "dkfc1", "dkfc2",
                     "dcoefficients", "pixels", "dfloor", "calibration_quad"):
            value = getattr(self, name)
            if isinstance(value, np.ndarray):
                value.flags.writeable = False


def first_order_variations(quad, frame, dxy, *, rect=None, pixels=None) -> Variations:
    """The paper's first-order variations for coordinate errors ``dxy``.

    Parameters
    ----------
    quad : (4, 2) array_like, floor units
        Floor points seen at the frame's corners (vertices 0..3).
    frame : (P, Q)
        Frame size, pixels.
    dxy : (..., 8) array_like, floor units
        Errors of dx0, dy0, dx1, dy1, dx2, dy2, dx3, dy3 (e.g. ``delta *
        sign_vectors()``), any leading shape.
    rect : (p3, q3, p0, q0), optional
        Calibrate on this rectangle; the errors are those of its corners' floor points.
    pixels : (M..., 2) array_like, optional
        Full-frame pixels (p, q) whose floor-point variation to compute.

    Returns
    -------
    Variations

    Notes
    -----
    The formulas are the text's: dC*** from the complexes' definitions; dznam from
    znam; dkfc1 = kfc1 (dC021/C021 - dC132/C132 - dC013/C013 - dznam/znam) and dkfc2
    likewise with C032; the coefficients by the product rule; da and db from their
    fractions; and the floor point from x = u/w, y = -v/w. Where the machine-read
    text is damaged, the source says what was derived instead. To first order
    everything is linear in ``dxy``, so opposite vectors give opposite variations.

    Examples
    --------
    >>> quad = [[44, -21], [44, 22], [198, -83], [182, 34]]
    >>> v = first_order_variations(quad, (176, 144), sign_vectors()[39])
    >>> [round(float(c)) for c in (v.dC013, v.dC021, v.dC032, v.dC132)]
    [-362, 394, -542, -510]
    """
    cal = _calibration(quad, frame, rect)
    d = np.asarray(dxy, dtype=float)
    if d.ndim == 0 or d.shape[-1] != 8:
        raise InputError(f"dxy must have shape (..., 8), got {d.shape}")
    if not np.isfinite(d).all():
        raise InputError("dxy has NaN or infinite entries")
    result = _variations(cal.calibration_quad, cal.size, d)
    dfloor = None
    if pixels is not None:
        pixels = np.array(pixels, dtype=float)
        if pixels.ndim == 0 or pixels.shape[-1] != 2:
            raise InputError(f"pixels must have shape (..., 2), got {pixels.shape}")
        flat = pixels.reshape(-1, 2)
        p3, q3 = cal.rect[:2]
        gx, gy = _floor_partials(result["nominal"].coefficients, flat[:, 0] - p3, flat[:, 1] - q3)
        dc = result["dcoefficients"]
        shape = dc.shape[:-1] + pixels.shape[:-1]
        dfloor = np.stack([(dc @ gx.T).reshape(shape), (dc @ gy.T).reshape(shape)], axis=-1)
    names = ("dC013", "dC021", "dC032", "dC132", "dznam", "dkfc1", "dkfc2", "dcoefficients")
    return Variations(
        d, *(np.asarray(result[name]) for name in names), pixels, dfloor,
        np.array(cal.calibration_quad), cal.rect,
    )  # fmt: skip


# -- sensitivity of the floor points: linear forms over the frame --------------------


def _sensitivity_forms(quad_centred, size, shift) -> tuple[np.ndarray, np.ndarray]:
    """Linear forms of the floor points' sensitivities, in full-frame pixels.

    For the calibration quadrilateral ``quad_centred`` (…, 4, 2) (floor origin at its
    centroid), returns

    - N (…, 3, 3): rows (U, V, W) with x = U.r / W.r and y = V.r / W.r, r = (p, q, 1);
    - L (…, 8, 3, 3): for coordinate i, rows (Lx, Ly, Lw) with
      dx/d(coordinate i) = (Lx.r + x Lw.r) / W.r and dy/d(...) = (Ly.r + y Lw.r) / W.r.

    The forms come from the paper's partial derivatives by the coefficients (see
    :func:`_floor_partials`), each of the shape (A.r + x B.r)/w, chained with the
    coefficients' derivatives by the vertex coordinates (:func:`_variations` applied to
    the eight unit errors).
    """
    quads = np.asarray(quad_centred, dtype=float)
    lead = quads.shape[:-2]
    flat = quads.reshape(-1, 4, 2)
    N = np.empty((len(flat), 3, 3))
    L = np.empty((len(flat), 8, 3, 3))
    zero = np.zeros(())
    for n, quad in enumerate(flat):
        v = _variations(quad, size, np.eye(8))
        a1, b1, c1, a2, b2, c2, a, b = v["nominal"].coefficients
        Dc = v["dcoefficients"]  # (8 coordinates, 8 coefficients)
        one = np.ones(())
        # Per coefficient (a1, b1, c1, a2, b2, c2, a, b): A for x, A for y, B shared.
        Ax = np.array([[zero, zero, zero], [zero, -one, c2], [zero, b, -b2], [zero, zero, zero],
                       [one, zero, -c1], [-b, zero, b1], [zero, zero, zero], [-c2, c1, zero]])
        Ay = np.array([[zero, one, -c2], [zero, zero, zero], [zero, -a, a2], [-one, zero, c1],
                       [zero, zero, zero], [a, zero, -a1], [c2, -c1, zero], [zero, zero, zero]])
        B = np.array([[zero, b, -b2], [zero, -a, a2], [zero, zero, zero], [-b, zero, b1],
                      [a, zero, -a1], [zero, zero, zero], [b2, -b1, zero], [-a2, a1, zero]])
        L[n] = np.stack([Dc @ Ax, Dc @ Ay, Dc @ B], axis=1)
        N[n] = _adjugate(_paper_matrix(v["nominal"].coefficients))
    N = N @ shift
    L = L @ shift
    return N.reshape(lead + (3, 3)), L.reshape(lead + (8, 3, 3))


def floor_sensitivity(quad, frame, pixels, *, rect=None) -> np.ndarray:
    """Derivatives of each pixel's floor point by the eight calibration coordinates.

    Parameters
    ----------
    quad : (4, 2) array_like, floor units
        Floor points seen at the frame's corners (vertices 0..3).
    frame : (P, Q)
        Frame size, pixels.
    pixels : (M..., 2) array_like, pixels
        Full-frame pixels (p, q).
    rect : (p3, q3, p0, q0), optional
        Calibrate on this rectangle (its corners' floor points from the full-frame map).

    Returns
    -------
    (M..., 2, 8) ndarray, dimensionless (floor units per floor unit)
        ``J[..., 0, i]`` = dx/d(coordinate i), ``J[..., 1, i]`` = dy/d(...), coordinates
        in the order dx0, dy0, dx1, dy1, dx2, dy2, dx3, dy3. NaN for pixels that see no
        floor. The linearized error of sign vector s is ``delta * J @ s``.

    Examples
    --------
    >>> J = floor_sensitivity([[44, -21], [44, 22], [198, -83], [182, 34]], (176, 144), [0, 0])
    >>> np.allclose(J, [[0, 0, 0, 0, 0, 0, 1, 0], [0, 0, 0, 0, 0, 0, 0, 1]], atol=1e-12)
    True
    """
    cal = _calibration(quad, frame, rect)
    pixels = np.asarray(pixels, dtype=float)
    if pixels.ndim == 0 or pixels.shape[-1] != 2:
        raise InputError(f"pixels must have shape (..., 2), got {pixels.shape}")
    N, L = _normalized_forms(cal)
    r = np.concatenate([pixels, np.ones(pixels.shape[:-1] + (1,))], axis=-1)
    uvw = r @ N.T
    w = uvw[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = uvw[..., :2] / w[..., None]
        forms = np.einsum("...k,ijk->...ij", r, L)  # (M..., 8, 3)
        J = (forms[..., :2] + xy[..., None, :] * forms[..., 2:3]) / w[..., None, None]
    J = np.swapaxes(J, -1, -2)
    J[~(w > 0)] = np.nan
    return J


def _reference_pixel(cal: _Calibration) -> np.ndarray:
    """Homogeneous full-frame pixel of the calibration rectangle's centre."""
    p3, q3, p0, q0 = cal.rect
    return np.array([(p3 + p0) / 2, (q3 + q0) / 2, 1.0])


def _normalize(N, L, reference):
    """Scale inverse forms (and their sensitivity forms) so that W.reference = 1.

    The rectangle's centre sees the floor under every map analysed here, so after this
    the pixels that see the floor are exactly those with W.r > 0, and the perturbed
    maps' forms differ from the nominal ones by small amounts (the float32 scan relies
    on it). x = U.r / W.r is unchanged by the scale.
    """
    scale = N[..., 2, :] @ reference
    N = N / scale[..., None, None]
    L = None if L is None else L / scale[..., None, None, None]
    return N, L


def _normalized_forms(cal: _Calibration):
    N, L = _sensitivity_forms(cal.calibration_quad - cal.centroid, cal.size, cal.shift())
    return _normalize(N, L, _reference_pixel(cal))




# -- the error field -----------------------------------------------------------------


def _blocks(nq: int, npix: int) -> list[tuple[int, int]]:
    rows = max(1, _BLOCK_PIXELS // max(npix, 1))
    return [(i, min(i + rows, nq)) for i in range(0, nq, rows)]


def _run_blocks(work, blocks) -> None:
    """Run ``work(i0, i1)`` on every block of rows (see _BLOCK_PIXELS for why serially)."""
    for i0, i1 in blocks:
        work(i0, i1)


def _grid_axes(grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return grid[0, :, 0].copy(), grid[:, 0, 1].copy()


def _vertex_scan(N0, Nk, p, q):
    """Largest |x_k - x_0| and |y_k - y_0| over the maps k, on the grid p x q.

    N0 (3, 3) and Nk (K, 3, 3) are inverse forms in full-frame pixels, normalized so
    that W.r > 0 exactly where a map sees the floor (:func:`_normalize`). Returns
    max_dx, max_dy (nq, np) float64 and arg_x, arg_y (nq, np) int16: inf where some
    map k sees no floor at the pixel (no finite bound), NaN where the nominal map sees
    none.

    Per block of rows and per map, in float32 and preallocated buffers: the
    differences E_k = N_k - N_0 of the perturbed and nominal forms, each evaluated as
    one broadcast sum of a row and a column term, give
    x_k - x_0 = (E_k,u.r - x_0 E_k,w.r) / w_k (and likewise y, both at once), whose
    rounding is relative to the error itself rather than to the floor coordinates;
    then the running maximum and its vector in one int32 key per error (SCAN_RTOL).
    The winner of each pixel is evaluated again in float64.
    """
    if len(Nk) > _KEY_LAST + 1:
        raise ValueError(f"the scan numbers at most {_KEY_LAST + 1} maps in its keys, got {len(Nk)}")
    f32 = np.float32
    E = Nk - N0
    Ep = (E[:, :, 0, None] * p).astype(f32)  # (K, 3, np): the p terms of the differences
    corners = np.array([[p[0], q[0], 1.0], [p[-1], q[0], 1.0], [p[0], q[-1], 1.0], [p[-1], q[-1], 1.0]])
    crossing = np.any(corners @ Nk[:, 2].T <= 0, axis=0)  # w_k changes sign on the grid
    nq, npix = len(q), len(p)
    out = np.empty((2, nq, npix))
    out_arg = np.empty((2, nq, npix), np.int16)

    def work(i0: int, i1: int) -> None:
        qq = q[i0:i1]
        rows = i1 - i0
        u0, v0, w0 = (N0[c, 0] * p[None, :] + (N0[c, 1] * qq + N0[c, 2])[:, None] for c in range(3))
        with np.errstate(divide="ignore", invalid="ignore"):
            xy0 = np.stack([u0 / w0, v0 / w0])
        xy0_32, w0_32 = xy0.astype(f32), w0.astype(f32)
        Eq = (E[:, :, 1, None] * qq + E[:, :, 2, None]).astype(f32)  # (K, 3, rows): q and 1 terms
        euv, t = np.empty((2, rows, npix), f32), np.empty((2, rows, npix), f32)
        ew, wk = np.empty((rows, npix), f32), np.empty((rows, npix), f32)
        beyond = np.empty((rows, npix), bool)
        key = t.view(np.int32)
        best = np.zeros((2, rows, npix), np.int32)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            for k in range(len(Nk)):
                np.add(Ep[k, 2][None, :], Eq[k, 2][:, None], out=ew)
                np.add(w0_32, ew, out=wk)
                if crossing[k]:
                    np.less_equal(wk, 0, out=beyond)
                np.add(Ep[k, :2, None, :], Eq[k, :2, :, None], out=euv)
                np.multiply(xy0_32, ew, out=t)
                np.subtract(euv, t, out=t)
                np.divide(t, wk, out=t)
                if crossing[k]:
                    np.copyto(t, np.inf, where=beyond[None])
                # |t| and the map's number in one int32 key (see _KEY_BITS).
                np.bitwise_and(key, _KEY_MASK, out=key)
                np.bitwise_or(key, _KEY_LAST - k, out=key)
                np.maximum(best, key, out=best)
            arg = (_KEY_LAST - (best & _KEY_LAST)).astype(np.int16)
            unbounded = best >= _INF_KEY
            # The winners again, in float64 (each form's three numbers looked up per pixel).
            pp, qq2 = p[None, :], qq[:, None]

            def form(table, a):
                return np.take(table[:, 0], a) * pp + np.take(table[:, 1], a) * qq2 + np.take(table[:, 2], a)

            for row in (0, 1):
                a = arg[row]
                numerator = form(E[:, row], a) - xy0[row] * form(E[:, 2], a)
                value = np.abs(numerator / form(Nk[:, 2], a))
                value[unbounded[row]] = np.inf
                value[~(w0 > 0)] = np.nan
                out[row, i0:i1] = value
                out_arg[row, i0:i1] = a

    _run_blocks(work, _blocks(nq, npix))
    return out[0], out[1], out_arg[0], out_arg[1]


def _linear_scan(N0, L, p, q, delta: float):
    """delta * (L1 norm of each pixel's sensitivity row), and the vector attaining it.

    The worst vector of pixel i for x has bit j set where dx/d(coordinate j) < 0 (a
    negative error there): it and its opposite give the same error, and the one with
    bit 7 clear (the smaller number, which an enumeration meets first) is reported.
    Computed in float32 (LINEAR_RTOL), both coordinates at once, in blocks of rows.
    """
    f32 = np.float32
    nq, npix = len(q), len(p)
    out = np.empty((2, nq, npix))
    out_arg = np.empty((2, nq, npix), np.int16)
    Lp = (L[:, :, 0, None] * p).astype(f32)  # (8, 3, np)

    def work(i0: int, i1: int) -> None:
        qq = q[i0:i1]
        rows = i1 - i0
        Lq = (L[:, :, 1, None] * qq + L[:, :, 2, None]).astype(f32)  # (8, 3, rows)
        w = N0[2, 0] * p[None, :] + (N0[2, 1] * qq + N0[2, 2])[:, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = np.stack([N0[c, 0] * p[None, :] + (N0[c, 1] * qq + N0[c, 2])[:, None] for c in (0, 1)]) / w
        xy = xy.astype(f32)
        lw = np.empty((rows, npix), f32)
        a, t = np.empty((2, rows, npix), f32), np.empty((2, rows, npix), f32)
        sums = np.zeros((2, rows, npix), f32)
        negative = np.empty((2, rows, npix), bool)
        bits = np.zeros((2, rows, npix), np.uint8)
        with np.errstate(invalid="ignore"):
            for i in reversed(range(8)):  # the vector's number, from its highest bit: n = 2n + bit
                np.add(Lp[i, 2][None, :], Lq[i, 2][:, None], out=lw)
                np.add(Lp[i, :2, None, :], Lq[i, :2, :, None], out=a)
                np.multiply(xy, lw, out=t)
                np.add(a, t, out=a)
                np.less(a, 0, out=negative)
                np.add(bits, bits, out=bits)
                np.add(bits, negative, out=bits, casting="unsafe")
                np.abs(a, out=a)
                np.add(sums, a, out=sums)
        with np.errstate(divide="ignore", invalid="ignore"):
            np.multiply(sums, delta / w, out=out[:, i0:i1])
        if not (w > 0).all():
            out[:, i0:i1][:, ~(w > 0)] = np.nan
        n = bits.astype(np.int16)
        np.copyto(out_arg[:, i0:i1], np.where(n >= 128, 255 - n, n))

    _run_blocks(work, _blocks(nq, npix))
    return out[0], out[1], out_arg[0], out_arg[1]


def _majorant_field(cal: _Calibration, grid: np.ndarray, delta: float):
    """The floor-coordinate bound the crude majorant implies: sum_k |dx/dk| * bound_k."""
    m = _majorant(cal.calibration_quad, cal.size, delta)
    coefficients = closed_form(cal.calibration_quad, cal.size).coefficients
    p3, q3 = cal.rect[:2]
    flat = grid.reshape(-1, 2)
    gx, gy = _floor_partials(coefficients, flat[:, 0] - p3, flat[:, 1] - q3)
    shape = grid.shape[:-1]
    return (np.abs(gx) @ m.coefficient_bounds).reshape(shape), (np.abs(gy) @ m.coefficient_bounds).reshape(shape)


@dataclass(frozen=True, eq=False)
class ErrorField:
    """Worst-case floor errors of every pixel for calibration errors of size ``delta``.

    Attributes
    ----------
    grid : (nq, np, 2) ndarray, pixels
        Pixels (p, q) of the field (:func:`floorcal.fields.frame_grid`).
    max_dx, max_dy : (nq, np) ndarray, floor units
        The largest |dx| and |dy| (the paper's MaxErX, MaxErY). ``inf`` where some
        perturbed calibration sees no floor at the pixel (its horizon has moved past
        the pixel: no finite bound); NaN where the true map sees no floor.
    worst_vector_x, worst_vector_y : (nq, np) ndarray of int16
        The sign vector attaining it (paper numbering); -1 where no vertex of the error
        box attains it (``method="box"``) or the method names none (``"majorant"``).
    method : str
        "exact", "linear", "box" or "majorant" (see :func:`error_field`).
    delta : float
        Size of every coordinate's error, floor units.
    unit : str
        The floor unit.
    frame : (P, Q)
        Frame size, pixels.
    rect : (p3, q3, p0, q0)
        The calibration rectangle, pixels (the whole frame unless chosen).
    quad : (4, 2) ndarray, floor units
        Floor points of the frame's corners: they fix the true map.
    calibration_quad : (4, 2) ndarray, floor units
        Floor points of the rectangle's corners, whose coordinates carry the errors.
    map : ProjectiveMap
        The true (nominal) map, floor to full-frame pixels.
    notes : dict
        What a method adds: for ``"box"``, how many pixels it checked
        (``box_pixels``), at how many every vertex sees the floor
        (``box_pixels_certified``), how many pixel coordinates beat the best vertex
        (``box_exceeds``) and the largest excess, absolute and relative.
    """

    grid: np.ndarray
    max_dx: np.ndarray
    max_dy: np.ndarray
    worst_vector_x: np.ndarray
    worst_vector_y: np.ndarray
    method: str
    delta: float
    unit: str
    frame: tuple[float, float]
    rect: tuple[float, float, float, float]
    quad: np.ndarray
    calibration_quad: np.ndarray
    map: ProjectiveMap
    notes: dict = field(default_factory=dict)

    def __post_init__(self):
        for name in ("grid", "max_dx", "max_dy", "worst_vector_x", "worst_vector_y", "quad", "calibration_quad"):
            getattr(self, name).flags.writeable = False

    def _values(self, coordinate: str) -> np.ndarray:
        if coordinate not in ("x", "y"):
            raise InputError(f"coordinate must be 'x' or 'y', got {coordinate!r}")
        return self.max_dx if coordinate == "x" else self.max_dy

    def max_error(self, coordinate: str = "x") -> float:
        """The largest error over the frame, floor units (inf if unbounded somewhere)."""
        return float(np.nanmax(self._values(coordinate)))

    def argmax_pixel(self, coordinate: str = "x") -> tuple[float, float]:
        """Pixel (p, q) of the largest error (the first one, if several)."""
        values = np.where(np.isnan(self._values(coordinate)), -np.inf, self._values(coordinate))
        index = np.unravel_index(np.argmax(values), values.shape)
        return tuple(float(v) for v in self.grid[index])

    def worst_vector(self, coordinate: str = "x") -> int:
        """The sign vector attaining :meth:`max_error` (-1 if none does)."""
        values = np.where(np.isnan(self._values(coordinate)), -np.inf, self._values(coordinate))
        vectors = self.worst_vector_x if coordinate == "x" else self.worst_vector_y
        return int(vectors[np.unravel_index(np.argmax(values), values.shape)])

    @property
    def center_error(self) -> tuple[float, float]:
        """(|dx|, |dy|) at the frame's centre pixel, floor units."""
        centre = (self.frame[0] / 2, self.frame[1] / 2)
        return value_at(self.max_dx, self.grid, centre), value_at(self.max_dy, self.grid, centre)

    @property
    def unbounded_fraction(self) -> float:
        """Share of the pixels where some perturbed calibration sees no floor."""
        return float(np.mean(np.isinf(self.max_dx) | np.isinf(self.max_dy)))

    def max_finite_error(self, coordinate: str = "x") -> float:
        """The largest finite error, floor units."""
        values = self._values(coordinate)
        finite = values[np.isfinite(values)]
        return float(finite.max()) if finite.size else float("nan")

    def summary(self, threshold: float | None = None) -> dict:
        """JSON-ready numbers: maxima, where and by which vector, centre, summaries.

        ``max_error_x`` and ``max_error_y`` are None when unbounded (then
        ``unbounded_fraction`` > 0 and ``max_finite_error_*`` give the finite part).
        ``summary_x`` and ``summary_y`` are :func:`floorcal.fields.summarize` of each
        coordinate (max and median over the lower 80 % of the frame, share of the frame
        below ``threshold``, default 2 * delta).
        """
        threshold = 2 * self.delta if threshold is None else threshold
        out = {"method": self.method, "unit": self.unit, "delta": self.delta,
               "frame": list(self.frame), "rect": list(self.rect), "quad": self.quad.tolist(),
               "calibration_quad": self.calibration_quad.tolist()}  # fmt: skip
        for c in ("x", "y"):
            out[f"max_error_{c}"] = _number(self.max_error(c))
            out[f"max_finite_error_{c}"] = _number(self.max_finite_error(c))
            out[f"argmax_pixel_{c}"] = list(self.argmax_pixel(c))
            out[f"worst_vector_{c}"] = self.worst_vector(c)
        out["center_error"] = [_number(v) for v in self.center_error]
        out["unbounded_fraction"] = self.unbounded_fraction
        for c in ("x", "y"):
            s = summarize(self._values(c), self.grid, self.frame, threshold=threshold)
            out[f"summary_{c}"] = {k: _number(v) for k, v in s.items()}
        out["threshold"] = threshold
        out.update(self.notes)
        return out


def _number(value: float) -> float | None:
    """A float for JSON: None when infinite or NaN (no finite bound, or no floor)."""
    value = float(value)
    return value if np.isfinite(value) else None


def error_field(quad, frame, *, delta: float = 1.0, rect=None, method: str = "exact",
                step: float = 1.0, unit: str = "cm", rng=None) -> ErrorField:
    """The paper's error field: worst floor errors of every pixel of the frame.

    Parameters
    ----------
    quad : (4, 2) array_like, floor units
        Floor points seen at the frame's corners (vertices 0..3, docs/conventions.md);
        they fix the true map.
    frame : (P, Q)
        Frame size, pixels.
    delta : float
        Size of every calibration coordinate's error, floor units.
    rect : (p3, q3, p0, q0), optional
        Calibrate on this rectangle of the frame instead: its corners' floor points are
        taken from the full-frame map (the paper's steps 1 to 4) and carry the errors.
    method : {"exact", "linear", "box", "majorant"}
        "exact": the map solved again for each of the 256 perturbed quadrilaterals.
        "linear": first-order errors; their maximum over the 256 vectors is delta times
        the L1 norm of the pixel's sensitivity row (:func:`floor_sensitivity`).
        "box": the largest error over the whole box of errors, not only its vertices
        (:func:`box_worst_case`; slow: use a coarse ``step``). "majorant": the bound
        the paper's crude majorant implies (:func:`majorant`).
    step : float
        Spacing of the pixel grid, pixels (1: every pixel, corners included).
    unit : str
        Floor unit, for the record.
    rng : {numpy.random.Generator, int}, optional
        Seeds the random starts of ``method="box"``.

    Returns
    -------
    ErrorField

    Notes
    -----
    The exact field is the paper's algorithm: for each sign vector s, the calibration
    vertices move by ``delta * s``, the closed form gives the perturbed map, and each
    pixel's floor point under it is compared with the true one. It is computed as three
    linear forms u, v, w per map over blocks of rows, in float32 on the differences from
    the nominal forms, and each pixel's winning vector is evaluated again in float64 (the
    reported maxima may fall short by ``SCAN_RTOL`` relative where two vectors nearly
    tie). A 1920 x 1080 frame takes about 2 s, the linearized field about 0.15 s
    (benchmarks/bench_error_field.py).

    Examples
    --------
    >>> quad = [[44, -21], [44, 22], [198, -83], [182, 34]]
    >>> f = error_field(quad, (176, 144), delta=1.0)
    >>> round(f.max_error("x"), 2), f.argmax_pixel("x"), f.worst_vector("x")
    (3.89, (0.0, 39.0), 124)
    """
    if method not in METHODS:
        raise InputError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    cal = _calibration(quad, frame, rect)
    delta = as_positive(delta, "delta (the size of the calibration errors)")
    unit = check_unit(unit)
    grid = frame_grid(cal.frame, step)
    p, q = _grid_axes(grid)
    notes = {}
    reference = _reference_pixel(cal)
    if method == "majorant":
        max_dx, max_dy = _majorant_field(cal, grid, delta)
        arg_x = arg_y = np.full(grid.shape[:-1], -1, np.int16)
    elif method == "linear":
        N0, L = _normalized_forms(cal)
        max_dx, max_dy, arg_x, arg_y = _linear_scan(N0, L, p, q, delta)
    else:
        N0, Nk = _inverse_forms(cal, delta, reference)
        max_dx, max_dy, arg_x, arg_y = _vertex_scan(N0, Nk, p, q)
        if method == "box":
            box = _box_field(cal, delta, grid, (max_dx, max_dy, arg_x, arg_y), rng)
            max_dx, max_dy, arg_x, arg_y, notes = box
    return ErrorField(grid, max_dx, max_dy, arg_x, arg_y, method, delta, unit, cal.frame, cal.rect,
                      cal.quad, cal.calibration_quad, cal.map, notes)  # fmt: skip


def _inverse_forms(cal: _Calibration, delta: float, reference: np.ndarray, thetas=None):
    """Normalized inverse forms of the nominal and the perturbed calibrations.

    thetas (K, 8): the coordinate errors (default: delta times the 256 sign vectors).
    """
    centred = cal.calibration_quad - cal.centroid
    if thetas is None:
        quads = _perturbed_quads(cal, delta)
    else:
        quads = centred[None] + np.asarray(thetas, dtype=float).reshape(-1, 4, 2)
    shift = cal.shift()
    N0 = _adjugate(_paper_matrix(closed_form(centred, cal.size).coefficients)) @ shift
    Nk = _adjugate(_paper_matrix(closed_form(quads, cal.size).coefficients)) @ shift
    N0, _ = _normalize(N0, None, reference)
    Nk, _ = _normalize(Nk, None, reference)
    return N0, Nk


# -- beyond the paper: the worst case over the whole box -------------------------


def _basis_coordinates(cal: _Calibration, pixels) -> np.ndarray:
    """(M, 3) coordinates mu of full-frame pixels in the projective basis of the corners.

    With the rectangle's corners I_0..I_3 (vertex order) and A = [I_0 I_1 I_2] diag(alpha),
    alpha = [I_0 I_1 I_2]^-1 I_3, mu = A^-1 (p, q, 1). They depend on the pixels only,
    not on the floor points: see :func:`_floor_homogeneous`.
    """
    corners = np.concatenate([rectangle_corners(cal.rect), np.ones((4, 1))], axis=1)
    basis = corners[:3].T
    alpha = np.linalg.solve(basis, corners[3])
    A = basis * alpha
    r = np.concatenate([np.asarray(pixels, dtype=float), np.ones((len(pixels), 1))], axis=1)
    return np.linalg.solve(A, r.T).T


def _floor_homogeneous(vertices, mu, det3, array):
    """Homogeneous floor point X = sum_j beta_j mu_j F_j of pixels with basis coordinates mu.

    ``vertices`` are the floor points F_0..F_3 (homogeneous, (x, y, 1)) and
    beta = (det[F_3 F_1 F_2], det[F_0 F_3 F_2], det[F_0 F_1 F_3]) (Cramer's rule for
    [F_0 F_1 F_2]^-1 F_3, without the common factor). Each term is a product of three
    different vertices, so X is affine in each vertex's coordinates: along any one
    coordinate, x = X_0/X_2 is a linear-fractional function, monotone wherever X_2 has
    no zero. Works on numpy arrays and casadi symbols alike (``det3``, ``array``).
    """
    F0, F1, F2, F3 = vertices
    beta = (det3(F3, F1, F2), det3(F0, F3, F2), det3(F0, F1, F3))
    return array([sum(beta[j] * mu[j] * (F0, F1, F2)[j][i] for j in range(3)) for i in range(3)])


def _det3_numpy(a, b, c):
    return (a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0])
            + a[2] * (b[0] * c[1] - b[1] * c[0]))  # fmt: skip


def _casadi_box_problem(cal: _Calibration, delta: float):
    """IPOPT over the box for one calibration: minimize -sign * (coordinate - nominal) / delta.

    Parameters of the problem: the pixel's basis coordinates mu (3), the sign (+1 or -1),
    the coordinate (0 for x, 1 for y) and its nominal value (floor units, centred).
    """
    import casadi as ca

    theta = ca.SX.sym("theta", 8)
    params = ca.SX.sym("params", 6)
    centred = cal.calibration_quad - cal.centroid
    vertices = [(centred[k, 0] + theta[2 * k], centred[k, 1] + theta[2 * k + 1], 1.0) for k in range(4)]
    X = _floor_homogeneous(vertices, [params[0], params[1], params[2]], _det3_numpy, lambda v: ca.vertcat(*v))
    value = (1 - params[4]) * X[0] / X[2] + params[4] * X[1] / X[2]
    objective = -params[3] * (value - params[5]) / delta
    options = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
               "ipopt.tol": 1e-12, "ipopt.max_iter": 100}  # fmt: skip
    return ca.nlpsol("box", "ipopt", {"x": theta, "p": params, "f": objective}, options)


@dataclass(frozen=True, eq=False)
class BoxWorstCase:
    """The largest floor errors over the whole box of calibration errors, per pixel.

    Attributes
    ----------
    pixels : (M, 2) ndarray, pixels
    vertex_max : (M, 2) ndarray, floor units
        Largest |dx|, |dy| over the 256 vertices (the exact enumeration); inf where a
        vertex loses the floor.
    vertex_vector : (M, 2) ndarray of int
        The vertex attaining it (paper numbering).
    box_max : (M, 2) ndarray, floor units
        Largest |dx|, |dy| found over the box [-delta, delta]^8 (never below vertex_max).
    box_errors : (M, 2, 8) ndarray, floor units
        Coordinate errors (dx0, dy0, ..., dy3) attaining box_max.
    excess : (M, 2) ndarray, floor units
        box_max - vertex_max: how far the enumeration falls short (0 where unbounded).
    at_vertex : (M, 2) ndarray of bool
        No point of the box beat the best vertex by more than the optimizer's tolerance.
    certified : (M,) ndarray of bool
        Every vertex sees the floor at the pixel: then the box maximum is a vertex,
        proven (see :func:`box_worst_case`), and the optimizer only confirms it.
    delta : float
    rect : (p3, q3, p0, q0)
    calibration_quad : (4, 2) ndarray, floor units
    """

    pixels: np.ndarray
    vertex_max: np.ndarray
    vertex_vector: np.ndarray
    box_max: np.ndarray
    box_errors: np.ndarray
    excess: np.ndarray
    at_vertex: np.ndarray
    certified: np.ndarray
    delta: float
    rect: tuple[float, float, float, float]
    calibration_quad: np.ndarray

    def __post_init__(self):
        for name in ("pixels", "vertex_max", "vertex_vector", "box_max", "box_errors", "excess",
                     "at_vertex", "certified", "calibration_quad"):
            getattr(self, name).flags.writeable = False


# A box maximum counts as beating the vertex maximum only beyond this, relative to the
# error (or to delta, if larger): IPOPT's tolerance is 1e-12 on the objective, and the
# candidate is evaluated again by the closed form (rounding ~1e-13 relative).
_BOX_RTOL = 1e-9


def _box_search(cal: _Calibration, delta: float, pixels: np.ndarray, random_starts: int, rng):
    """Multi-start IPOPT at each pixel; returns the arrays of :class:`BoxWorstCase`."""
    rng = np.random.default_rng(rng)
    solver = _casadi_box_problem(cal, delta)
    reference = _reference_pixel(cal)
    N0, Nk = _inverse_forms(cal, delta, reference)
    mu = _basis_coordinates(cal, pixels)
    signs = sign_vectors()
    M = len(pixels)
    vertex_max, box_max = np.empty((M, 2)), np.empty((M, 2))
    vertex_vector = np.empty((M, 2), int)
    box_errors = np.empty((M, 2, 8))
    certified = np.empty(M, bool)
    for m, pixel in enumerate(pixels):
        errors = _point_errors(N0, Nk, pixel)  # (256, 2)
        certified[m] = bool(np.isfinite(errors).all())
        r = np.array([pixel[0], pixel[1], 1.0])
        nominal = (N0[:2] @ r) / (N0[2] @ r)
        for c in (0, 1):
            values = errors[:, c]
            k = int(np.argmax(np.abs(values)))
            vertex_max[m, c], vertex_vector[m, c] = abs(values[k]), k
            best, best_theta = abs(values[k]), delta * signs[k]
            if np.isfinite(best):
                starts = []
                for sigma in (1.0, -1.0):
                    order = np.argsort(-sigma * values)[:2]
                    starts += [(sigma, 0.99 * delta * signs[j]) for j in order]
                    starts += [(sigma, t) for t in rng.uniform(-delta, delta, (random_starts, 8))]
                found = []
                for sigma, start in starts:
                    result = solver(x0=start, lbx=-delta, ubx=delta, p=[*mu[m], sigma, c, nominal[c]])
                    found.append(np.clip(np.array(result["x"]).ravel(), -delta, delta))
                found = np.array(found)
                _, N = _inverse_forms(cal, delta, reference, found)
                candidates = np.abs(_point_errors(N0, N, pixel)[:, c])
                j = int(np.argmax(candidates))
                if candidates[j] > best:
                    best, best_theta = candidates[j], found[j]
            box_max[m, c], box_errors[m, c] = best, best_theta
    with np.errstate(invalid="ignore"):
        excess = np.where(np.isfinite(vertex_max), box_max - vertex_max, 0.0)
    at_vertex = excess <= _BOX_RTOL * np.maximum(vertex_max, delta)
    return vertex_max, vertex_vector, box_max, box_errors, excess, at_vertex, certified


def _point_errors(N0, N, pixel) -> np.ndarray:
    """(K, 2) floor-point differences x_k - x_0, y_k - y_0 at one pixel (inf: no floor)."""
    r = np.array([pixel[0], pixel[1], 1.0])
    nominal = (N0[:2] @ r) / (N0[2] @ r)
    w = N[:, 2] @ r
    with np.errstate(divide="ignore", invalid="ignore"):
        errors = (N[:, :2] @ r) / w[:, None] - nominal
    errors[w <= 0] = np.inf
    return errors


def box_worst_case(quad, frame, pixels, *, delta: float = 1.0, rect=None, random_starts: int = 2,
                   rng=None) -> BoxWorstCase:
    """The largest floor errors over the whole box of errors, at given pixels.

    The enumeration of the 256 sign vectors is the worst case only if the error is
    largest at a vertex of the box [-delta, delta]^8. Here each coordinate's error is
    maximized over the box by IPOPT (through casadi, with exact second derivatives),
    for each sign from the two best vertices and from ``random_starts`` random points,
    and compared with the vertices.

    Parameters
    ----------
    quad : (4, 2) array_like, floor units
        Floor points seen at the frame's corners.
    frame : (P, Q)
        Frame size, pixels.
    pixels : (M, 2) array_like, pixels
    delta : float
        Half-width of the box, floor units.
    rect : (p3, q3, p0, q0), optional
        Calibration rectangle (as in :func:`error_field`).
    random_starts : int
        Random starting points per pixel, coordinate and sign.
    rng : {numpy.random.Generator, int}, optional

    Returns
    -------
    BoxWorstCase

    Notes
    -----
    Why the vertices suffice. In the projective basis of the rectangle's corners a pixel
    has fixed coordinates mu, and its homogeneous floor point is
    X = sum_j beta_j mu_j F_j with beta = (det[F3 F1 F2], det[F0 F3 F2], det[F0 F1 F3]):
    every term is a product of three different vertices F, so X is affine in each
    calibration coordinate. Along any one coordinate, with the others fixed, x = X0/X2
    is then linear-fractional, hence monotone where X2 has no zero; and X2 itself,
    affine in each coordinate, takes its extremes over the box at vertices. So if every
    vertex sees the floor at the pixel, every point of the box does, and moving the
    coordinates one at a time to the better end of their intervals never lowers the
    error: the box maximum is a vertex. If some vertex loses the floor, the error is
    unbounded. IPOPT finds, numerically, what this proves; :attr:`BoxWorstCase.certified`
    says where the proof applies.
    """
    cal = _calibration(quad, frame, rect)
    delta = as_positive(delta, "delta (the size of the calibration errors)")
    pixels = as_points(pixels, "pixels")
    arrays = _box_search(cal, delta, pixels, int(random_starts), rng)
    return BoxWorstCase(pixels, *arrays, delta, cal.rect, np.array(cal.calibration_quad))


def _box_field(cal: _Calibration, delta: float, grid: np.ndarray, scan, rng):
    """The box method over a grid: IPOPT at every pixel, against the vertex scan."""
    shape = grid.shape[:-1]
    vertex_max, _, box_max, _, excess, at_vertex, certified = _box_search(
        cal, delta, grid.reshape(-1, 2), random_starts=1, rng=rng)
    values = np.maximum(box_max, np.stack([scan[0], scan[1]], axis=-1).reshape(-1, 2))
    vectors = np.stack([scan[2], scan[3]], axis=-1).reshape(-1, 2).copy()
    vectors[~at_vertex] = -1
    finite = np.isfinite(vertex_max)
    notes = {
        "box_pixels": int(len(values)),
        "box_pixels_certified": int(certified.sum()),
        "box_exceeds": int((~at_vertex).sum()),
        "box_largest_excess": float(excess[finite].max(initial=0.0)),
        "box_largest_relative_excess": float((excess[finite] / vertex_max[finite]).max(initial=0.0)),
    }
    values = values.reshape(shape + (2,))
    vectors = vectors.reshape(shape + (2,))
    return values[..., 0], values[..., 1], vectors[..., 0], vectors[..., 1], notes


# -- calibration rectangles ------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class RectangleScan:
    """Error fields of many calibration rectangles, summarized (:func:`rectangle_scan`).

    Attributes
    ----------
    layout : (n, 4) ndarray
        Per rectangle: width and height as fractions of the frame's, and its position
        indices i (0 = left ... positions-1 = right) and j (0 = top ... bottom).
    rects : (n, 4) ndarray, pixels
        (p3, q3, p0, q0) of each rectangle.
    max_error : (n, 2) ndarray, floor units
        Largest |dx|, |dy| over the frame (inf where some perturbed calibration loses
        the floor somewhere in the frame).
    max_finite_error : (n, 2) ndarray, floor units
    center_error : (n, 2) ndarray, floor units
        At the frame's centre pixel.
    median_error : (n, 2) ndarray, floor units
        Median over the lower 80 % of the frame (:func:`floorcal.fields.summarize`).
    unbounded_fraction : (n,) ndarray
        Share of the frame's pixels with no finite bound.
    method : str
    delta : float
    unit : str
    frame : (P, Q)
    quad : (4, 2) ndarray, floor units
    """

    layout: np.ndarray
    rects: np.ndarray
    max_error: np.ndarray
    max_finite_error: np.ndarray
    center_error: np.ndarray
    median_error: np.ndarray
    unbounded_fraction: np.ndarray
    method: str
    delta: float
    unit: str
    frame: tuple[float, float]
    quad: np.ndarray

    def __post_init__(self):
        for name in ("layout", "rects", "max_error", "max_finite_error", "center_error", "median_error",
                     "unbounded_fraction", "quad"):
            getattr(self, name).flags.writeable = False


def rectangle_scan(quad, frame, *, fractions=(1.0, 0.75, 0.5, 0.25), positions: int = 3,
                   delta: float = 1.0, method: str = "exact", step: float = 1.0,
                   unit: str = "cm") -> RectangleScan:
    """The error field for calibration rectangles of many sizes and positions.

    Every pair (width, height) of ``fractions`` of the frame's size, at ``positions`` x
    ``positions`` places from the top-left to the bottom-right corner of the frame (one
    place along a side the rectangle fills).

    Parameters
    ----------
    quad : (4, 2) array_like, floor units
        Floor points seen at the frame's corners.
    frame : (P, Q)
        Frame size, pixels.
    fractions : sequence of float in (0, 1]
    positions : int
        Places along each axis.
    delta, method, step, unit
        As in :func:`error_field`.

    Returns
    -------
    RectangleScan
    """
    if method not in ("exact", "linear"):
        raise InputError(f"rectangle_scan takes method 'exact' or 'linear', got {method!r}")
    fractions = [float(f) for f in fractions]
    if not fractions or any(not 0 < f <= 1 for f in fractions):
        raise InputError(f"fractions must lie in (0, 1], got {fractions!r}")
    positions = int(positions)
    if positions < 1:
        raise InputError(f"positions must be at least 1, got {positions}")
    cal = _calibration(quad, frame, None)
    P, Q = cal.frame
    layout, rects = [], []
    for fw in fractions:
        for fh in fractions:
            w, h = fw * P, fh * Q
            along_p = range(positions) if fw < 1 else [(positions - 1) // 2]
            along_q = range(positions) if fh < 1 else [(positions - 1) // 2]
            for i in along_p:
                for j in along_q:
                    p3 = (P - w) * (i / (positions - 1) if positions > 1 else 0.5)
                    q3 = (Q - h) * (j / (positions - 1) if positions > 1 else 0.5)
                    layout.append((fw, fh, i, j))
                    rects.append((p3, q3, p3 + w, q3 + h))
    fields = [error_field(cal.quad, cal.frame, delta=delta, rect=rect, method=method, step=step, unit=unit)
              for rect in rects]
    def both(f):
        return [f("x"), f("y")]
    return RectangleScan(
        np.array(layout, dtype=float), np.array(rects),
        np.array([both(f.max_error) for f in fields]),
        np.array([both(f.max_finite_error) for f in fields]),
        np.array([f.center_error for f in fields]),
        np.array([[summarize(v, f.grid, f.frame)["median_error"] for v in (f.max_dx, f.max_dy)] for f in fields]),
        np.array([f.unbounded_fraction for f in fields]),
        method, float(delta), unit, cal.frame, np.array(cal.quad),
    )  # fmt: skip
