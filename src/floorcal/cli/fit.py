"""``floorcal fit``: the main job, a camera calibrated from one photo of a floor grid."""

from __future__ import annotations

from ._common import DelayedProgress, VertexHelpFormatter, prepare_out_dir, print_json

FILES = ("result.json", "overlay.png", "uncertainty.png", "birdseye.png")
MCMC_FILES = ("posterior.png", "posterior_field.png")

EPILOG = """\
floor frame of the results: x forward (the grid direction closest to the camera's viewing
direction), y to the left, origin at the detected grid corner nearest the bottom centre
of the image, in the unit of --grid. Pixels: p right, q down, integer values at pixel
centres (as in OpenCV).

--out DIR writes:
  result.json      everything --json prints
  overlay.png      the detected corners with their indices, the fitted grid, the horizon
  uncertainty.png  the 95% floor error of the calibration at every pixel
  birdseye.png     the floor rectified to a top view, with a scale bar
with --mcmc also:
  posterior.png        corner plot of the eight parameters' posterior (emcee)
  posterior_field.png  the 95% credible floor error at every pixel

With --intrinsics FILE (the camera's OpenCV calibration) the photo is undistorted first,
and every pixel is the undistorted photo's. Without it, a photo whose corners bend as a
lens bends straight lines gets a warning: the projective map cannot follow the bend.
--lens radial is for a camera without a calibration: where the corners bend, the radial
term fitted to them with the map undistorts the photo, which is fitted again (the term's
uncertainty is part of every floor point's); where they do not, the photo is left as it is.

example:
  floorcal fit data/examples/tiles.jpg --grid 30cm --out calib/
"""


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "fit",
        help="calibrate the camera from one photo of a floor grid (the main job)",
        description="Detect the floor grid's corners in the photo, fit the floor-to-image "
        "map robustly over all of them (each weighted by its uncertainty), and report the "
        "eight coefficients with their standard deviations, the horizon, and the "
        "cross-validated floor error of the fit against the paper's exact four-corner "
        "calibration.",
        epilog=EPILOG,
        formatter_class=VertexHelpFormatter,
    )
    parser.add_argument("image", help="the photo (PNG, JPEG, TIFF, ...)")
    parser.add_argument("--grid", required=True, metavar="LENGTH",
                        help="the grid's spacing with its unit: 30cm, 0.3m, 300mm, 12in; the "
                        "floor coordinates are reported in that unit")
    parser.add_argument("--intrinsics", metavar="FILE",
                        help="the camera's calibration from OpenCV (XML or YAML with camera_matrix "
                        "and distortion_coefficients): the photo is undistorted with it first, "
                        "and every pixel reported is the undistorted photo's")
    parser.add_argument("--lens", default="pinhole", choices=("pinhole", "radial"),
                        help="pinhole (default): fit the projective map to the photo as it is, and "
                        "warn if the corners bend as a lens does; radial: where they bend, "
                        "undistort the photo with one radial term fitted to them and fit again "
                        "(every pixel reported is then the undistorted photo's)")
    parser.add_argument("--loss", default="cauchy", choices=("cauchy", "huber", "linear"),
                        help="loss of the fit (default: cauchy, robust to bad corners)")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the robust start's sampling (default: 0)")
    parser.add_argument("--mcmc", action="store_true",
                        help="also sample the posterior of the eight parameters (emcee) and "
                        "report its 95%% credible intervals")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--out", metavar="DIR", help="write the result and figures there")
    parser.add_argument("--force", action="store_true", help="overwrite files in --out")
    parser.set_defaults(run=run)


def run(args) -> int:
    from ..calibrate import calibrate_image
    from ..errors import InputError
    from ..images import read_image
    from ..lens import read_intrinsics
    from ..units import parse_length

    grid = parse_length(args.grid)
    if args.lens == "radial" and args.intrinsics is not None:
        raise InputError("--intrinsics gives the lens and --lens radial fits it to the corners: use one")
    files = list(FILES) + (list(MCMC_FILES) if args.mcmc else [])
    out = prepare_out_dir(args.out, files, args.force, create=False)
    intrinsics = None if args.intrinsics is None else read_intrinsics(args.intrinsics)
    image = read_image(args.image)
    progress = DelayedProgress("floorcal fit")
    posterior = None
    try:
        calibration = calibrate_image(image, grid, loss=args.loss, rng=args.seed, progress=progress,
                                      source=args.image, intrinsics=intrinsics, lens=args.lens)
        if calibration.intrinsics is not None:
            image = calibration.intrinsics.undistort(image)
        progress("cross-validating (corners left out in turn)")
        document = calibration.summary()
        if args.mcmc:
            from ..posterior import sample_posterior

            progress("sampling the posterior (emcee)")
            posterior = sample_posterior(calibration.fit, seed=args.seed)
            document["posterior"] = posterior.summary()
        if out is not None:
            progress("writing the figures")
            _write_outputs(out, image, calibration, document, posterior)
    finally:
        progress.close()
    if args.json:
        print_json(document)
    else:
        print(_text(calibration, out, files, radial=args.lens == "radial"))
        if posterior is not None:
            print(posterior.format(calibration.unit))
    return 0


def _write_outputs(out, image, calibration, document, posterior) -> None:
    import json

    import matplotlib.pyplot as plt

    from ..plotting import (plot_birdseye, plot_calibration_overlay, plot_uncertainty_field,
                            write_posterior_figures)

    out.mkdir(parents=True, exist_ok=True)
    (out / "result.json").write_text(json.dumps(document, indent=2, allow_nan=False) + "\n")
    field = calibration.uncertainty_field()
    top, per_pixel, extent = calibration.birdseye(image)
    figures = {
        "overlay.png": plot_calibration_overlay(image, calibration),
        "uncertainty.png": plot_uncertainty_field(field, calibration.fit, unit=calibration.unit),
        "birdseye.png": plot_birdseye(top, per_pixel, extent, unit=calibration.unit),
    }
    for name, figure in figures.items():
        figure.savefig(out / name, dpi=100)
        plt.close(figure)
    if posterior is not None:
        write_posterior_figures(posterior, out, frame=calibration.frame, unit=calibration.unit)


def _text(calibration, out, files, radial: bool) -> str:
    import math

    import numpy as np

    from ..report import format_map

    corners, fit, unit = calibration.corners, calibration.fit, calibration.unit
    intrinsics, check, fitted_lens = calibration.intrinsics, calibration.distortion, calibration.lens_fitted
    height, width = corners.image_shape[:2]
    origin = corners.image_pq[np.flatnonzero((corners.grid_ij == 0).all(axis=1))[0]]
    lines = [
        f"floorcal fit: {corners.source or 'image'}, {width} x {height} px; grid "
        f"{calibration.grid} (floor coordinates in {unit})",
        f"floor frame: x forward (the grid direction closest to the viewing direction), y to "
        f"the left, origin at the grid corner nearest the bottom centre of the image "
        f"(pixel {origin[0]:.1f}, {origin[1]:.1f})",
        *([f"intrinsics: the photo undistorted with {intrinsics.source} (OpenCV's model, "
           f"distortion {', '.join(f'{d:.4g}' for d in intrinsics.distortion)}); every pixel here "
           f"is the undistorted photo's"] if intrinsics is not None and not fitted_lens else []),
        *([f"lens: radial distortion k1 = {intrinsics.distortion[0]:.4g}"
           + (f" +- {check.k1_std:.2g}" if check is not None else "")
           + f" fitted to the corners (it moves the frame's corners by "
           f"{abs(intrinsics.distortion[0]) * intrinsics.matrix[0, 0]:.3g} px); the photo undistorted "
           f"with it, so every pixel here is the undistorted photo's"
           + ("; no grid was found in the undistorted photo, so the corners are the bent photo's, "
              "moved by the lens" if "moved_to_k1" in corners.diagnostics else "")] if fitted_lens else []),
        f"corners: {len(corners)} found ({corners.kind}), {fit.n_inliers} used"
        + (f", {len(corners) - fit.n_inliers} set aside as outliers" if fit.n_inliers < len(corners) else "")
        + f"; RMS residual {fit.rms_residual_px:.3g} px",
    ]
    if check is not None:
        lines.append(("warning: " if check.significant else "lens: ")
                     + ("after undistorting, " if fitted_lens else "") + check.message()
                     + ("; --lens radial left the photo as it is" if radial and not fitted_lens else ""))
    std = fit.std
    lines.append(format_map(fit.map, unit, frame=calibration.frame,
                            std=None if np.isnan(std).any() else std))
    cv = calibration.cross_validation.summary()
    lsq, exact = cv["least_squares"], cv["exact_four_corners"]
    lines += [
        f"cross-validated floor error ({cv['n_left_out']} corners left out in turn):",
        f"  least squares over the other corners:     RMS {lsq['rms']:.3g} {unit}, max {lsq['max']:.3g} {unit}",
        f"  exact map from 4 well-spread corners:     RMS {exact['rms']:.3g} {unit}, max {exact['max']:.3g} {unit}",
    ]
    centre = (calibration.frame[0] / 2, calibration.frame[1] / 2)
    C = calibration.floor_covariance(centre)
    if np.isfinite(C).all():
        from ..fit import error_ellipse

        radius, _, _ = error_ellipse(C, 0.95)
        lines.append(f"95% floor error at the image centre: {float(radius):.3g} {unit} "
                     f"(std x {math.sqrt(C[0, 0]):.3g}, std y {math.sqrt(C[1, 1]):.3g} {unit})")
    if out is not None:
        lines.append(f"wrote {', '.join(str(out / name) for name in files)}")
    return "\n".join(lines)

