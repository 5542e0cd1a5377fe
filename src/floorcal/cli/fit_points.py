"""``floorcal fit-points``: the least-squares map from many floor points and their pixels."""

from __future__ import annotations

from ._common import VertexHelpFormatter, frame_of, load_correspondences, prepare_out_dir, print_json

FIGURE = "uncertainty_field.png"

EPILOG = """\
points.csv: a header row, then one row per point (lines starting with # are skipped):
  x,y,p,q                 floor point (x forward, y left, in --unit) and its pixel (px)
  optional per point:     sigma_px  or  cov_pp,cov_pq,cov_qq     (pixel noise, px / px^2)
                          sigma_floor  or  cov_xx,cov_xy,cov_yy  (floor noise, unit / unit^2)

what is minimized:
  no noise given, or --sigma-px only   reprojection error in the image (pixel noise)
  --sigma-floor only                   floor error of the points seen at the pixels
  both                                 errors in variables (Gold Standard): pixel and
                                       floor errors, the true floor points fitted too

example:
  floorcal fit-points corners.csv --sigma-px 0.3 --sigma-floor 0.5 --loss cauchy --out fit/
"""


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "fit-points",
        help="the least-squares map from many floor points and their pixels, with its covariance",
        description="Fit the 8 parameters to N >= 4 pairs of floor points and pixels under "
        "the noise you state, with their covariance, outlier flags and (with --out) the "
        "uncertainty field over the frame.",
        epilog=EPILOG,
        formatter_class=VertexHelpFormatter,
    )
    parser.add_argument("points", metavar="points.csv", help="the point pairs (format below)")
    parser.add_argument("--sigma-px", type=float, metavar="PX",
                        help="pixel noise, standard deviation per coordinate in px (default: "
                        "none stated; with no noise stated at all it is estimated from the "
                        "residuals)")
    parser.add_argument("--sigma-floor", type=float, metavar="LEN",
                        help="floor noise, standard deviation per coordinate in --unit "
                        "(default: the floor points are exact)")
    parser.add_argument("--loss", default="linear", choices=("linear", "huber", "cauchy"),
                        help="linear: least squares; huber, cauchy: robust to outliers, with "
                        "a robust start (default: linear)")
    parser.add_argument("--estimate-scale", action="store_true",
                        help="scale the stated noise by a factor estimated from the residuals")
    parser.add_argument("--covariance", default="model", choices=("model", "sandwich"),
                        help="model: the covariance of the stated noise; sandwich: never less, "
                        "and more where the residuals scatter more than stated (for detected "
                        "corners; pixel or floor noise, not both) (default: model)")
    parser.add_argument("--unit", default="cm", help="floor unit of x, y (default: cm)")
    parser.add_argument("--frame", metavar="PxQ",
                        help="frame width x height in px, for the uncertainty field (default: "
                        "the smallest frame from (0, 0) holding all the pixels)")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the robust start's sampling (default: 0)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--out", metavar="DIR",
                        help=f"write {FIGURE}: the 95%% floor error over the frame")
    parser.add_argument("--force", action="store_true", help="overwrite files in --out")
    parser.set_defaults(run=run)


MODELS = {
    "pixel": "pixel noise: the reprojection error in the image",
    "floor": "floor noise: the floor error of the points seen at the pixels",
    "both": "pixel and floor noise: errors in variables (Gold Standard)",
}


def run(args) -> int:
    import math

    import numpy as np

    from ..fit import fit_map
    from ..report import fit_summary, format_map
    from ..units import check_unit

    unit = check_unit(args.unit)
    corr = load_correspondences(args)
    fit = fit_map(corr, loss=args.loss, estimate_scale=True if args.estimate_scale else None,
                  covariance=args.covariance, rng=args.seed)
    frame = frame_of(args, corr.image_pq)
    out = prepare_out_dir(args.out, [FIGURE], args.force)

    if out is not None:
        from ..plotting import plot_uncertainty_field

        field = fit.uncertainty_field(frame, step=max(frame) / 200.0)
        figure = plot_uncertainty_field(field, fit, unit=unit)
        figure.savefig(out / FIGURE, dpi=90)

    std = fit.std
    if args.json:
        document = {**fit_summary(fit, unit), "frame": list(frame)}
        if out is not None:
            document["figure"] = str(out / FIGURE)
        print_json(document)
        return 0

    print(f"least-squares map: floor ({unit}) -> image (px), {corr.n} points, loss {fit.loss}")
    print(f"  noise model: {MODELS[fit.model]}")
    if fit.scale_estimated:
        what = "pixel noise" if corr.cov_px is None and corr.cov_floor is None else "noise scale factor"
        scale = "n/a (no redundant points)" if math.isnan(fit.noise_scale) else f"{fit.noise_scale:.4g}"
        print(f"  {what} estimated from the residuals: {scale}" + (" px" if what == "pixel noise" and not math.isnan(fit.noise_scale) else ""))
    if fit.covariance_method == "sandwich":
        print("  covariance: the model's, raised where the residuals scatter more (sandwich)")
    print(f"  inliers: {fit.n_inliers} of {corr.n}; rms reprojection residual of the inliers "
          f"{fit.rms_residual_px:.4g} px")
    if fit.n_inliers < corr.n:
        outliers = np.flatnonzero(~fit.inliers)
        listed = ", ".join(str(i) for i in outliers[:20]) + (" ..." if len(outliers) > 20 else "")
        print(f"  outliers (rows, from 0): {listed}")
    print(f"  solver: {fit.convergence.iterations} iterations, final cost "
          f"{fit.convergence.cost:.6g} (about {2 * fit.n_inliers - 8} expected), gradient norm "
          f"{fit.convergence.gradient_norm:.3g}, next step would gain {fit.convergence.predicted_decrease:.2g}")
    print(format_map(fit.map, unit, frame=frame, std=None if np.isnan(std).any() else std))
    centre = (frame[0] / 2, frame[1] / 2)
    C = fit.floor_covariance(centre)
    if np.isfinite(C).all():
        print(f"floor point at the frame centre ({centre[0]:g}, {centre[1]:g}) px: "
              f"std x {math.sqrt(C[0, 0]):.3g} {unit}, std y {math.sqrt(C[1, 1]):.3g} {unit}")
    if out is not None:
        print(f"wrote {out / FIGURE}")
    return 0
