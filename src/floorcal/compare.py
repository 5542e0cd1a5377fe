"""Three answers to "how wrong may the floor point of this pixel be?", side by side.

(a) the paper's worst case: the exact four-corner calibration whose eight vertex
coordinates are each wrong by +-delta (all 256 sign vectors), (b) the least-squares
fit's linearized 95% error, (c) the MCMC posterior's 95% credible error. All three are
radii, in floor units, of the floor error at every pixel of the same grid:

- worst case: the largest distance, over the 256 sign vectors, between the floor point
  a perturbed calibration sees at the pixel and the true one (infinite where some
  perturbed horizon passes below the pixel);
- linearized: the radius of the circle around the estimate that holds 95% of the
  fit's Gaussian floor error (:func:`floorcal.posterior.gaussian_radius`);
- MCMC: the radius of the circle around the estimate that holds 95% of the posterior
  floor points (:attr:`floorcal.posterior.PosteriorField.radius95`).

:func:`compare_uncertainty` computes them for a fit; :func:`worked_example_scene` makes the
default scene of ``floorcal compare`` (the paper's camera calibrated from a 30 cm grid).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from .bounds import sign_vectors
from .correspondences import Correspondences
from .errors import InputError
from .exact import exact_map
from .fields import frame_grid, summarize
from .fit import FitResult, fit_map
from .posterior import Posterior, PosteriorField, gaussian_radius, sample_posterior
from .projective import ProjectiveMap
from .synthetic import Camera

#: The three methods, in the order they are reported.
METHODS = ("worst_case", "linearized", "mcmc")

#: The default scene (``floorcal compare`` with no input): the worked example's camera,
#: floor points every GRID_STEP floor units over the field of view, floor noise
#: SIGMA_FLOOR (floor units) and pixel noise SIGMA_PX (px), seeded with SCENE_SEED.
GRID_STEP = 30.0
SIGMA_FLOOR = 1.0
SIGMA_PX = 0.5
SCENE_SEED = 2007


def corner_quad(H: ProjectiveMap, frame) -> np.ndarray:
    """The floor points (4, 2) a map sees at the frame's corners, vertices 0..3
    (docs/conventions.md): (P, Q), (0, Q), (P, 0), (0, 0)."""
    P, Q = float(frame[0]), float(frame[1])
    corners = np.array([[P, Q], [0.0, Q], [P, 0.0], [0.0, 0.0]])
    if not H.sees_floor(corners).all():
        raise InputError("the horizon crosses the frame: the four-corner calibration of the paper "
                         "needs a floor point at every corner of the frame")
    return H.to_floor(corners)


def worst_case_errors(quad, frame, *, delta: float = 1.0, step: float = 1.0):
    """The paper's worst case over the 256 sign vectors, as distances and per coordinate.

    Parameters
    ----------
    quad : (4, 2) array_like, floor units
        Floor points seen at the frame's corners (vertices 0..3): the true calibration.
    frame : (P, Q), pixels
    delta : float
        Error of each of the eight vertex coordinates, floor units.
    step : float
        Grid spacing, pixels.

    Returns
    -------
    grid : (nq, np, 2) ndarray, pixels
    radius : (nq, np) ndarray, floor units
        The largest distance between the floor point a perturbed calibration sees and the
        true one; inf where some perturbed calibration sees no floor at the pixel.
    max_dx, max_dy : (nq, np) ndarray, floor units
        The largest |dx| and |dy| (the paper's MaxErX, MaxErY; ``floorcal.error_field``
        with ``method="exact"`` gives the same).
    """
    if not (np.isfinite(delta) and delta > 0):
        raise InputError(f"delta must be a positive error size in floor units, got {delta!r}")
    quad = np.asarray(quad, dtype=float)
    truth = exact_map(quad, frame=frame)
    grid = frame_grid(frame, step)
    flat = grid.reshape(-1, 2)
    true_xy = truth.to_floor(flat)
    radius = np.zeros(len(flat))
    max_dx = np.zeros(len(flat))
    max_dy = np.zeros(len(flat))
    for signs in sign_vectors():
        perturbed = exact_map(quad + delta * signs.reshape(4, 2), frame=frame)
        d = perturbed.to_floor(flat) - true_xy
        seen = perturbed.sees_floor(flat)
        d[~seen] = np.inf
        np.maximum(radius, np.hypot(d[:, 0], d[:, 1]), out=radius)
        np.maximum(max_dx, np.abs(d[:, 0]), out=max_dx)
        np.maximum(max_dy, np.abs(d[:, 1]), out=max_dy)
    shape = grid.shape[:-1]
    unseen = ~truth.sees_floor(flat)
    for values in (radius, max_dx, max_dy):
        values[unseen] = np.nan
    return grid, radius.reshape(shape), max_dx.reshape(shape), max_dy.reshape(shape)


@dataclass(frozen=True, eq=False)
class Scene:
    """A synthetic calibration with its ground truth.

    Attributes
    ----------
    truth : ProjectiveMap
        The true floor -> image map.
    frame : (P, Q), pixels
    quad : (4, 2) ndarray, floor units
        The true floor points at the frame's corners (the paper's calibration).
    floor_xy_true : (N, 2) ndarray, floor units
    correspondences : Correspondences
        The noisy measurements, with their noise.
    unit : str
    description : str
    """

    truth: ProjectiveMap
    frame: tuple[float, float]
    quad: np.ndarray
    floor_xy_true: np.ndarray
    correspondences: Correspondences
    unit: str
    description: str


def _grid_scene(truth: ProjectiveMap, frame, x, y, sigma_floor, sigma_px, rng, unit: str,
                what: str) -> Scene:
    """The floor points of the grid x times y whose pixels lie in the frame, measured."""
    xy = np.array([[a, b] for a in x for b in y], dtype=float)
    pq = truth.to_image(xy)
    inside = (truth.in_front(xy) & (pq[:, 0] >= 0) & (pq[:, 0] <= frame[0])
              & (pq[:, 1] >= 0) & (pq[:, 1] <= frame[1]))
    xy, pq = xy[inside], pq[inside]
    seed_text = str(rng) if isinstance(rng, (int, np.integer)) else "a given generator"
    rng = np.random.default_rng(rng)
    measured_xy = xy + rng.normal(0.0, sigma_floor, xy.shape) if sigma_floor else xy
    measured_pq = pq + rng.normal(0.0, sigma_px, pq.shape) if sigma_px else pq
    corr = Correspondences.from_sigmas(measured_xy, measured_pq, sigma_px or None, sigma_floor or None)
    description = (f"{what}, {len(xy)} floor points every {x[1] - x[0]:g} {unit} over the field of "
                   f"view, floor noise {sigma_floor:g} {unit}, pixel noise {sigma_px:g} px (seed {seed_text})")
    quad = corner_quad(truth, frame) if truth.sees_floor(
        np.array([[0.0, 0.0], [frame[0], 0.0]])).all() else np.full((4, 2), np.nan)
    return Scene(truth, (float(frame[0]), float(frame[1])), quad, xy, corr, unit, description)


def worked_example_scene(*, grid_step: float = GRID_STEP, sigma_floor: float = SIGMA_FLOOR,
                         sigma_px: float = SIGMA_PX, rng=SCENE_SEED) -> Scene:
    """The paper's camera calibrated by least squares from a grid of floor points.

    The worked example's true map (the reconciled vertices of ``data/trikol.json``,
    176 x 144 px, cm); floor points every `grid_step` cm whose pixels lie in the frame;
    each measured with Gaussian floor noise `sigma_floor` (cm, per coordinate) and pixel
    noise `sigma_px` (px), seeded by `rng`. With the defaults: 13 points, x 60 to 180 cm.
    """
    from .datasets import worked_example

    example = worked_example()
    frame = (float(example.frame[0]), float(example.frame[1]))
    truth = exact_map(example.quad, frame=frame)
    x = np.arange(grid_step, 2 * example.quad[:, 0].max() + grid_step / 2, grid_step)
    y_max = np.abs(example.quad[:, 1]).max() * 2
    y = np.arange(-np.floor(y_max / grid_step) * grid_step, y_max + grid_step / 2, grid_step)
    scene = _grid_scene(truth, frame, x, y, sigma_floor, sigma_px, rng, example.unit,
                        f"the worked example's camera ({frame[0]:g} x {frame[1]:g} px)")
    return dataclasses.replace(scene, quad=np.array(example.quad, dtype=float))


#: The near-horizon scene: a robot camera HORIZON_CAMERA (cm, px) calibrated from a grid
#: out to HORIZON_REACH cm; its horizon crosses the frame at q = 154 px.
HORIZON_CAMERA = Camera(height=40.0, pitch_deg=12.0, focal_px=400.0, size=(640, 480))
HORIZON_REACH = 210.0


def horizon_scene(*, grid_step: float = GRID_STEP, sigma_floor: float = SIGMA_FLOOR,
                  sigma_px: float = SIGMA_PX, rng=SCENE_SEED) -> Scene:
    """A forward-looking robot camera whose horizon crosses the frame, calibrated nearby.

    :data:`HORIZON_CAMERA` (40 cm high, pitched 12 degrees down, 640 x 480 px, focal
    length 400 px): the horizon crosses the frame at q = 154 px. Floor points every
    `grid_step` cm out to 210 cm (44 points with the default grid) whose pixels lie in the
    frame, with floor noise `sigma_floor` cm and pixel noise `sigma_px` px. The floor
    points of pixels a few rows below the horizon lie 10 to 60 m away, where the
    calibration is an extrapolation by a factor 5 to 30 and the error of a floor
    point is 5 to 30% of its distance. Its ``quad`` is NaN: the paper's four-corner
    calibration cannot see the frame's top corners.
    """
    truth = HORIZON_CAMERA.floor_map()
    x = np.arange(grid_step, HORIZON_REACH + grid_step / 2, grid_step)
    y = np.arange(-20 * grid_step, 20 * grid_step + grid_step / 2, grid_step)
    return _grid_scene(truth, HORIZON_CAMERA.size, x, y, sigma_floor, sigma_px, rng, "cm",
                       "a robot camera 40 cm high pitched 12 degrees down (640 x 480 px, the horizon "
                       "at q = 154 px)")


@dataclass(frozen=True, eq=False)
class Comparison:
    """The worst-case, linearized and MCMC floor errors over one grid of pixels.

    Attributes
    ----------
    frame : (P, Q), pixels
    step : float, pixels
    grid : (nq, np, 2) ndarray, pixels
    worst_case, linearized, mcmc : (nq, np) ndarray, floor units
        The three error radii (see the module's docstring); inf where unbounded, NaN
        where the map sees no floor.
    worst_dx, worst_dy : (nq, np) ndarray, floor units
        The worst case per coordinate (the paper's MaxErX, MaxErY).
    quad : (4, 2) ndarray, floor units
        The four-corner calibration whose vertices carry the worst-case errors.
    delta : float, floor units
    fit : FitResult
    posterior : Posterior
    posterior_field : PosteriorField
    unit : str
    description : str
        What was compared, in words.
    """

    frame: tuple[float, float]
    step: float
    grid: np.ndarray
    worst_case: np.ndarray
    linearized: np.ndarray
    mcmc: np.ndarray
    worst_dx: np.ndarray
    worst_dy: np.ndarray
    quad: np.ndarray
    delta: float
    fit: FitResult
    posterior: Posterior
    posterior_field: PosteriorField
    unit: str
    description: str = ""
    truth: ProjectiveMap | None = field(default=None)

    def __post_init__(self):
        for name in ("grid", "worst_case", "linearized", "mcmc", "worst_dx", "worst_dy", "quad"):
            getattr(self, name).flags.writeable = False

    def fields(self) -> dict[str, np.ndarray]:
        """The three radius fields by method name."""
        return {"worst_case": self.worst_case, "linearized": self.linearized, "mcmc": self.mcmc}

    def summaries(self, threshold: float = 1.0) -> dict[str, dict]:
        """Per method: ``max_error`` and ``median_error`` over the lower 80% of the frame,
        ``center_error`` at the frame's centre, ``area_below_1``: the share of the frame
        where the error is under `threshold` floor units (1: one floor unit). None for an
        unbounded (infinite) value."""
        out = {}
        for name, values in self.fields().items():
            s = summarize(values, self.grid, self.frame, threshold=threshold)
            out[name] = {"max_error": _number(s["max_error"]), "median_error": _number(s["median_error"]),
                         "center_error": _number(s["center_error"]), "area_below_1": s["area_below"]}
        return out

    def as_dict(self) -> dict:
        """JSON-ready: the summaries by method, the unit, and what was compared."""
        doc = self.summaries()
        doc["unit"] = self.unit
        doc["definitions"] = {
            "worst_case": f"largest floor displacement over the 256 sign vectors of +-{self.delta:g} "
                          f"{self.unit} errors of the four-corner calibration's vertices",
            "linearized": "radius of the circle around the least-squares estimate holding 95% of "
                          "its linearized (Gaussian) floor error",
            "mcmc": "radius of the circle around the least-squares estimate holding 95% of the "
                    "posterior floor points",
            "region": "max_error and median_error over the lower 80% of the frame; area_below_1: "
                      "share of the frame with error under 1 " + self.unit,
        }
        doc["frame"] = list(self.frame)
        doc["step"] = self.step
        doc["delta"] = self.delta
        doc["quad"] = self.quad.tolist()
        doc["n_points"] = self.fit.correspondences.n
        doc["model"] = self.fit.model
        doc["description"] = self.description
        doc["posterior"] = self.posterior.summary()
        return doc


def _number(value: float) -> float | None:
    value = float(value)
    return value if np.isfinite(value) else None


def compare_uncertainty(fit: FitResult, frame, *, quad=None, delta: float = 1.0, step: float = 2.0,
                        unit: str = "cm", n_walkers: int = 32, n_steps: int | None = None, seed=0,
                        progress: bool | None = None, description: str = "",
                        truth: ProjectiveMap | None = None) -> Comparison:
    """The worst-case, linearized and MCMC floor errors of a calibration, on one grid.

    Parameters
    ----------
    fit : FitResult
        The least-squares calibration (linearized and MCMC errors).
    frame : (P, Q), pixels
    quad : (4, 2) array_like, floor units, optional
        The four-corner calibration for the worst case (vertices 0..3). Default: the
        floor points the fitted map sees at the frame's corners.
    delta : float
        Error of each vertex coordinate for the worst case, floor units.
    step : float
        Grid spacing, pixels.
    n_walkers, n_steps, seed, progress :
        Passed to :func:`floorcal.sample_posterior`.
    description : str
        What is compared, for the record.
    truth : ProjectiveMap, optional
        The true map, when known (synthetic scenes).

    Returns
    -------
    Comparison
    """
    if not isinstance(fit, FitResult):
        raise InputError(f"compare_uncertainty needs a FitResult, got {type(fit).__name__}")
    quad = corner_quad(fit.map, frame) if quad is None else np.asarray(quad, dtype=float)
    grid, worst, worst_dx, worst_dy = worst_case_errors(quad, frame, delta=delta, step=step)
    linearized = gaussian_radius(fit.uncertainty_field(frame, step).covariance)
    posterior = sample_posterior(fit, n_walkers=n_walkers, n_steps=n_steps, seed=seed, progress=progress)
    post_field = posterior.uncertainty_field(frame, step)
    return Comparison((float(frame[0]), float(frame[1])), float(step), grid, worst, linearized,
                      np.array(post_field.radius95), worst_dx, worst_dy, quad, float(delta), fit,
                      posterior, post_field, unit, description, truth)


def compare_worked_example(*, step: float = 2.0, delta: float = 1.0, n_walkers: int = 32,
                           n_steps: int | None = None, seed=0, progress: bool | None = None,
                           scene_seed=SCENE_SEED) -> Comparison:
    """The default comparison: the paper's exact four-corner calibration with +-delta cm
    vertex errors against a least-squares calibration of the same camera from
    :func:`worked_example_scene` (linearized and MCMC)."""
    scene = worked_example_scene(rng=scene_seed)
    fit = fit_map(scene.correspondences)
    return compare_uncertainty(fit, scene.frame, quad=scene.quad, delta=delta, step=step,
                               unit=scene.unit, n_walkers=n_walkers, n_steps=n_steps, seed=seed,
                               progress=progress, description=scene.description, truth=scene.truth)
