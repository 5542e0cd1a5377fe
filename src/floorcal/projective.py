"""The projective map of the plane: floor (x, y) to image (p, q), and its 1-D cousin.

Conventions (docs/conventions.md): floor x forward, y to the left, in the user's floor
unit; image p to the right and q down, in pixels, origin at the top-left corner.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import DegenerateGeometryError, InputError

#: The order of the eight parameters wherever they form a vector.
PARAMETER_NAMES = ("a1", "b1", "c1", "a2", "b2", "c2", "a", "b")

# A matrix whose H[2, 2] is this small relative to its largest entry sends the floor
# origin (nearly) to infinity; the paper's normalization H[2, 2] = 1 cannot express it.
_H22_RTOL = 1e-12


def _as_coordinates(values, name: str) -> np.ndarray:
    array = np.asarray(values, dtype=float)
    if array.ndim == 0 or array.shape[-1] != 2:
        raise InputError(f"{name} must have shape (..., 2), got {array.shape}")
    return array


@dataclass(frozen=True)
class ProjectiveMap:
    """Floor (x, y) -> image (p, q) [px], an element of the plane's projective group.

    ::

        p = (a1*x + b1*y + c1) / (a*x + b*y + 1)
        q = (a2*x + b2*y + c2) / (a*x + b*y + 1)

    Parameters
    ----------
    a1, b1, a2, b2 : float
        Pixels per floor unit.
    c1, c2 : float
        Pixels: the image of the floor origin.
    a, b : float
        Per floor unit: the perspective terms.
    front : {1, -1}
        Sign of ``a*x + b*y + 1`` at floor points in front of the camera. It is +1
        whenever the floor origin is in front of the camera (the usual case); the eight
        parameters alone cannot tell the two sides of the horizon apart.

    Notes
    -----
    The inverse is the paper's formula: with

        w = (b*a2 - b2*a)*p + (b1*a - b*a1)*q + (b2*a1 - b1*a2) = A*p + B*q + C
        u = (b2 - b*c2)*p + (b*c1 - b1)*q + (b1*c2 - b2*c1)
        v = (a2 - a*c2)*p + (a*c1 - a1)*q + (a1*c2 - a2*c1)

    the floor point is x = u/w, y = -v/w. The line w = 0 is the image of the horizon;
    pixels on it or beyond it see no floor point.

    Examples
    --------
    >>> H = ProjectiveMap(0.7176, -8.2525, 149.98, -1.9952, -0.2728, 372.395, 0.0222, -0.0019)
    >>> np.allclose(H.to_image([44.0, 22.0]), [0.0, 144.0], atol=0.05)
    True
    """

    a1: float
    b1: float
    c1: float
    a2: float
    b2: float
    c2: float
    a: float
    b: float
    front: int = 1

    def __post_init__(self):
        # Plain float arithmetic: maps are built in inner loops (fits, samplers), where
        # numpy's per-call overhead would dominate.
        for name in PARAMETER_NAMES:
            value = getattr(self, name)
            try:
                value = float(value)
            except (TypeError, ValueError) as exc:
                raise InputError(f"parameter {name} must be a number, got {value!r}") from exc
            if not math.isfinite(value):
                raise InputError(f"parameter {name} must be finite, got {value!r}")
            object.__setattr__(self, name, value)
        if self.front not in (1, -1):
            raise InputError(f"front must be +1 or -1, got {self.front!r}")
        object.__setattr__(self, "front", int(self.front))
        # Only an exactly singular matrix is refused here: how near to singular a map may
        # be depends on the floor unit, and the solvers judge that from their data.
        if self._determinant() == 0.0 and np.linalg.slogdet(self._paper_matrix())[0] == 0:
            raise DegenerateGeometryError(
                "the map is singular (its matrix has no inverse): it sends the floor onto a line"
            )

    def _determinant(self) -> float:
        """Determinant of the paper's matrix [[a1, b1, c1], [a2, b2, c2], [a, b, 1]]."""
        a1, b1, c1, a2, b2, c2, a, b = (getattr(self, n) for n in PARAMETER_NAMES)
        return a1 * (b2 - c2 * b) - b1 * (a2 - c2 * a) + c1 * (a2 * b - b2 * a)

    # -- construction ------------------------------------------------------------

    @classmethod
    def identity(cls) -> ProjectiveMap:
        """The map that changes nothing: p = x, q = y."""
        return cls(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)

    @classmethod
    def from_matrix(cls, H_image_floor) -> ProjectiveMap:
        """Build from a 3x3 homogeneous matrix, mapping (x, y, 1) to (p, q, 1) up to scale.

        The matrix is scaled so that H[2, 2] == 1; its sign sets :attr:`front` (a matrix
        from :meth:`as_matrix` round-trips, and any positive multiple gives the same map).
        """
        H = np.array(H_image_floor, dtype=float)
        if H.shape != (3, 3):
            raise InputError(f"H_image_floor must have shape (3, 3), got {H.shape}")
        if not np.isfinite(H).all():
            raise InputError("H_image_floor has NaN or infinite entries")
        h22 = H[2, 2]
        if abs(h22) <= _H22_RTOL * np.abs(H).max():
            raise DegenerateGeometryError(
                "H[2, 2] is zero: the floor origin maps to infinity, so the map has no "
                "form with a*x + b*y + 1; move the floor origin to a point the camera sees"
            )
        H = H / h22
        return cls(*H[0], *H[1], H[2, 0], H[2, 1], front=1 if h22 > 0 else -1)

    @classmethod
    def from_vector(cls, parameters, front: int = 1) -> ProjectiveMap:
        """Build from the 8 parameters in the order a1, b1, c1, a2, b2, c2, a, b."""
        values = np.asarray(parameters, dtype=float)
        if values.shape != (8,):
            raise InputError(f"parameters must have shape (8,), got {values.shape}")
        return cls(*values, front=front)

    # -- representations ---------------------------------------------------------

    def _paper_matrix(self) -> np.ndarray:
        return np.array(
            [[self.a1, self.b1, self.c1], [self.a2, self.b2, self.c2], [self.a, self.b, 1.0]]
        )

    def as_matrix(self) -> np.ndarray:
        """A fresh 3x3 matrix H with (p, q, 1) * depth = H @ (x, y, 1), depth > 0 in front.

        It is the paper's matrix [[a1, b1, c1], [a2, b2, c2], [a, b, 1]] times
        :attr:`front`, usable as-is with ``cv2.warpPerspective``,
        ``cv2.perspectiveTransform`` and ``skimage.transform.ProjectiveTransform``.
        """
        return self.front * self._paper_matrix()

    def as_vector(self) -> np.ndarray:
        """The 8 parameters, in the order a1, b1, c1, a2, b2, c2, a, b."""
        return np.array([getattr(self, name) for name in PARAMETER_NAMES])

    def as_dict(self) -> dict[str, float]:
        """The 8 parameters by their paper names."""
        return {name: getattr(self, name) for name in PARAMETER_NAMES}

    # -- group operations --------------------------------------------------------

    def __matmul__(self, other: ProjectiveMap) -> ProjectiveMap:
        """Composition: ``(self @ other)(xy) == self(other(xy))``."""
        if not isinstance(other, ProjectiveMap):
            return NotImplemented
        return ProjectiveMap.from_matrix(self.as_matrix() @ other.as_matrix())

    def inverse(self) -> ProjectiveMap:
        """The map image (p, q) -> floor (x, y), as a ProjectiveMap."""
        return ProjectiveMap.from_matrix(np.linalg.inv(self.as_matrix()))

    # -- the horizon -------------------------------------------------------------

    def horizon(self) -> np.ndarray:
        """The paper's (A, B, C): the horizon's image is the line A*p + B*q + C = 0.

        A, B and C are the coefficients of the inverse map's denominator w.
        """
        a1, b1, a2, b2, a, b = self.a1, self.b1, self.a2, self.b2, self.a, self.b
        return np.array([b * a2 - b2 * a, b1 * a - b * a1, b2 * a1 - b1 * a2])

    def _visible_sign(self) -> float:
        # w = det(front*H) / depth, so a pixel sees the floor where sign(w) = sign(det).
        return math.copysign(1.0, self.front * self._determinant())

    def sees_floor(self, image_pq) -> np.ndarray:
        """True for pixels that see a floor point: those on the floor's side of the horizon.

        Parameters
        ----------
        image_pq : (..., 2) array_like, pixels

        Returns
        -------
        (...) bool array
        """
        pq = _as_coordinates(image_pq, "image_pq")
        A, B, C = self.horizon()
        w = A * pq[..., 0] + B * pq[..., 1] + C
        return self._visible_sign() * w > 0

    def in_front(self, floor_xy) -> np.ndarray:
        """True for floor points in front of the camera (those it can see).

        Parameters
        ----------
        floor_xy : (..., 2) array_like, floor units

        Returns
        -------
        (...) bool array
        """
        xy = _as_coordinates(floor_xy, "floor_xy")
        return self.front * (self.a * xy[..., 0] + self.b * xy[..., 1] + 1.0) > 0

    # -- the maps ----------------------------------------------------------------

    def to_image(self, floor_xy) -> np.ndarray:
        """Image point (p, q) [px] of each floor point.

        Parameters
        ----------
        floor_xy : (..., 2) array_like, floor units

        Returns
        -------
        image_pq : (..., 2) ndarray, pixels
            NaN for floor points not in front of the camera (see :meth:`in_front`).
        """
        xy = _as_coordinates(floor_xy, "floor_xy")
        x, y = xy[..., 0], xy[..., 1]
        denominator = self.a * x + self.b * y + 1.0
        with np.errstate(divide="ignore", invalid="ignore"):
            p = (self.a1 * x + self.b1 * y + self.c1) / denominator
            q = (self.a2 * x + self.b2 * y + self.c2) / denominator
        pq = np.stack([p, q], axis=-1)
        pq[~(self.front * denominator > 0)] = np.nan
        return pq

    def to_floor(self, image_pq) -> np.ndarray:
        """Floor point (x, y) seen at each pixel, by the paper's inverse formula.

        Parameters
        ----------
        image_pq : (..., 2) array_like, pixels

        Returns
        -------
        floor_xy : (..., 2) ndarray, floor units
            NaN for pixels on or beyond the horizon, which see no floor point
            (see :meth:`sees_floor`).
        """
        pq = _as_coordinates(image_pq, "image_pq")
        p, q = pq[..., 0], pq[..., 1]
        a1, b1, c1, a2, b2, c2, a, b = self.as_vector()
        A, B, C = self.horizon()
        w = A * p + B * q + C
        u = (b2 - b * c2) * p + (b * c1 - b1) * q + (b1 * c2 - b2 * c1)
        v = (a2 - a * c2) * p + (a * c1 - a1) * q + (a1 * c2 - a2 * c1)
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = np.stack([u / w, -v / w], axis=-1)
        xy[~(self._visible_sign() * w > 0)] = np.nan
        return xy

    def __call__(self, floor_xy) -> np.ndarray:
        """Same as :meth:`to_image`."""
        return self.to_image(floor_xy)


@dataclass(frozen=True)
class LineMap:
    """The projective map of a line: x -> p = (a1*x + c1) / (a*x + 1).

    Three pairs of points fix it (:meth:`from_points`). It preserves the cross-ratio of
    any four points, which makes it the tool for the positions of equally spaced grid
    lines along a transversal.
    """

    a1: float
    c1: float
    a: float

    def __post_init__(self):
        for name in ("a1", "c1", "a"):
            value = float(getattr(self, name))
            if not np.isfinite(value):
                raise InputError(f"parameter {name} must be finite, got {value!r}")
            object.__setattr__(self, name, value)
        if self.a1 - self.a * self.c1 == 0.0:
            raise DegenerateGeometryError("the line map is constant (a1 - a*c1 = 0)")

    @classmethod
    def from_points(cls, x, p) -> LineMap:
        """The map with p_i = map(x_i) for three pairs, by the paper's closed form.

        Parameters
        ----------
        x : (3,) array_like
            Points on the source line.
        p : (3,) array_like
            Their images.
        """
        x = np.asarray(x, dtype=float)
        p = np.asarray(p, dtype=float)
        if x.shape != (3,) or p.shape != (3,):
            raise InputError(f"x and p must each hold 3 numbers, got {x.shape} and {p.shape}")
        if not (np.isfinite(x).all() and np.isfinite(p).all()):
            raise InputError("x and p must be finite")
        for values, name in ((x, "x"), (p, "p")):
            for i, j in ((0, 1), (0, 2), (1, 2)):
                if values[i] == values[j]:
                    raise DegenerateGeometryError(
                        f"{name}{i} and {name}{j} coincide: three distinct points are needed",
                        (i, j),
                    )
        x0, x1, x2 = x
        p0, p1, p2 = p
        denominator = (p2 * x2 - p1 * x1) * (x0 - x1) - (p0 * x0 - p1 * x1) * (x2 - x1)
        if denominator == 0.0:
            raise DegenerateGeometryError("the three pairs fit no projective line map")
        a = ((p0 - p1) * (x2 - x1) - (p2 - p1) * (x0 - x1)) / denominator
        a1 = ((p0 - p1) * (x2 - x1) + a * (p0 * x0 - p1 * x1) * (x2 - x1)) / (
            (x0 - x1) * (x2 - x1)
        )
        c1 = p0 + a * p0 * x0 - a1 * x0
        return cls(a1, c1, a)

    def to_image(self, x) -> np.ndarray:
        """p = (a1*x + c1) / (a*x + 1); infinite where a*x + 1 = 0."""
        x = np.asarray(x, dtype=float)
        with np.errstate(divide="ignore", invalid="ignore"):
            return (self.a1 * x + self.c1) / (self.a * x + 1.0)

    def to_floor(self, p) -> np.ndarray:
        """The inverse, x = (p - c1) / (a1 - a*p)."""
        p = np.asarray(p, dtype=float)
        with np.errstate(divide="ignore", invalid="ignore"):
            return (p - self.c1) / (self.a1 - self.a * p)


def cross_ratio(points) -> np.ndarray:
    """Cross-ratio (t0, t1; t2, t3) = ((t2 - t0)(t3 - t1)) / ((t2 - t1)(t3 - t0)).

    Parameters
    ----------
    points : (..., 4) array_like
        Four positions on a line.
    """
    t = np.asarray(points, dtype=float)
    t0, t1, t2, t3 = np.moveaxis(t, -1, 0)
    return ((t2 - t0) * (t3 - t1)) / ((t2 - t1) * (t3 - t0))
