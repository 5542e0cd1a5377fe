"""The exceptions floorcal raises.

Every error a user can cause is a :class:`FloorcalError`, so a caller (the CLI among
them) can catch the whole family and report one line. Each subclass carries the data
its caller needs to act on it.
"""

from __future__ import annotations


class FloorcalError(Exception):
    """Base of every error floorcal raises on purpose."""


class InputError(FloorcalError, ValueError):
    """An argument has the wrong shape, size, type or value (NaN, negative size, ...)."""


class DegenerateGeometryError(FloorcalError, ValueError):
    """Points that cannot define a projective map: collinear, coincident or folded.

    Attributes
    ----------
    points : tuple of int
        Indices of the offending points or vertices (may be empty).
    """

    def __init__(self, message: str, points: tuple[int, ...] = ()):
        super().__init__(message)
        self.points = tuple(points)


class CornerDetectionError(FloorcalError):
    """No usable floor grid was found in an image.

    Attributes
    ----------
    found : int
        Number of grid corners found.
    expected : int
        Smallest number of corners that would have been accepted.
    """

    def __init__(self, message: str, found: int = 0, expected: int = 0):
        super().__init__(message)
        self.found = found
        self.expected = expected


class ConvergenceError(FloorcalError):
    """An iterative solver stopped without converging.

    Attributes
    ----------
    result : object
        The last iterate, for inspection.
    """

    def __init__(self, message: str, result: object = None):
        super().__init__(message)
        self.result = result


class ChainTooShortError(FloorcalError):
    """An MCMC chain is too short for a reliable autocorrelation time.

    Attributes
    ----------
    tau : numpy.ndarray
        The autocorrelation-time estimate, per parameter, in steps.
    """

    def __init__(self, message: str, tau: object = None):
        super().__init__(message)
        self.tau = tau


class ChainTooShortWarning(UserWarning):
    """An MCMC chain is shorter than its autocorrelation time requires (a warning: the
    samples are usable, their intervals less reliable). Pass ``strict=True`` to
    :func:`floorcal.sample_posterior` to get :class:`ChainTooShortError` instead."""
