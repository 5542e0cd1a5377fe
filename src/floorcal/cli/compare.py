"""``floorcal compare``: worst case, linearized and MCMC floor errors side by side."""

from __future__ import annotations

from ._common import DelayedProgress, VertexHelpFormatter, frame_of, load_correspondences, prepare_out_dir, print_json

FIGURE = "compare.png"
POSTERIOR_FIGURES = ["posterior.png", "posterior_field.png"]

EPILOG = """\
the three errors, each a radius in floor units at every pixel of the frame:
  worst_case   the paper's exact four-corner calibration whose 8 vertex coordinates are
               each wrong by +-DELTA: the largest floor displacement over the 256 sign
               vectors (unbounded where a perturbed horizon passes below the pixel)
  linearized   the least-squares fit: the circle around the estimate holding 95% of its
               linearized (Gaussian) floor error
  mcmc         the same fit's posterior (emcee): the circle around the estimate holding
               95% of the posterior floor points

the table: max and median error over the lower 80% of the frame, the error at the frame
centre, and the share of the frame where the error is under 1 floor unit.

default input: the paper's worked example (176 x 144 px, cm), its exact four-corner
calibration against a least-squares calibration of the same camera from a 30 cm grid of
floor points over the field of view, measured with 1 cm floor noise and 0.5 px pixel
noise (seeded: --scene-seed).

with --points points.csv (the fit-points format): the least-squares fit of those points,
and for the worst case the four-corner calibration of the fitted map (its floor points at
the frame's corners, each coordinate wrong by +-DELTA).

with --image PHOTO --grid LENGTH: the calibration of floorcal fit (the detected grid's
corners, fitted robustly), and for the worst case the four-corner calibration of the
fitted map as above; floor units are those of --grid.

examples:
  floorcal compare
  floorcal compare --json
  floorcal compare --points corners.csv --sigma-px 0.3 --frame 640x480 --out cmp/
  floorcal compare --image data/examples/tiles.jpg --grid 30cm
"""


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "compare",
        help="the paper's worst case, the linearized and the MCMC floor errors side by side",
        description="Compare three answers to 'how wrong may the floor point of a pixel be?': "
        "the paper's worst case for the four-corner calibration, the least-squares fit's "
        "linearized 95% error, and its MCMC posterior's 95% credible error.",
        epilog=EPILOG,
        formatter_class=VertexHelpFormatter,
    )
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--points", metavar="points.csv",
                        help="fit these point pairs instead of the worked example (format: "
                        "floorcal fit-points --help)")
    source.add_argument("--image", metavar="PHOTO",
                        help="calibrate from this photo of a floor grid instead (needs --grid)")
    parser.add_argument("--grid", metavar="LENGTH",
                        help="with --image: the grid's spacing, e.g. 30cm (floorcal fit --help)")
    parser.add_argument("--sigma-px", type=float, metavar="PX",
                        help="with --points: pixel noise, px per coordinate (default: the "
                        "file's columns, or estimated when no noise is stated)")
    parser.add_argument("--sigma-floor", type=float, metavar="LEN",
                        help="with --points: floor noise, --unit per coordinate (default: the "
                        "file's columns, or exact)")
    parser.add_argument("--unit", default="cm", help="floor unit of --points (default: cm)")
    parser.add_argument("--frame", metavar="PxQ",
                        help="with --points: frame width x height in px (default: the smallest "
                        "frame from (0, 0) holding all the pixels)")
    parser.add_argument("--delta", type=float, default=1.0, metavar="LEN",
                        help="worst case: error of each vertex coordinate, floor units "
                        "(default: 1)")
    parser.add_argument("--step", type=float, metavar="PX",
                        help="grid spacing of the fields, px (default: 1/88 of the frame's "
                        "longer side, 2 px for the worked example)")
    parser.add_argument("--walkers", type=int, default=32, help="MCMC walkers (default: 32)")
    parser.add_argument("--steps", type=int,
                        help="MCMC steps per walker (default: until the chain is 50 "
                        "autocorrelation times long)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sampler (default: 0)")
    parser.add_argument("--scene-seed", type=int, default=2007,
                        help="seed of the worked example's measurement noise (default: 2007)")
    parser.add_argument("--progress", action="store_true", help="show a progress bar on stderr")
    parser.add_argument("--json", action="store_true",
                        help="print one JSON object: worst_case, linearized, mcmc (each with "
                        "max_error, median_error, center_error, area_below_1), unit, ...")
    parser.add_argument("--out", metavar="DIR",
                        help=f"write {FIGURE} (the three fields on one colour scale) and "
                        f"{', '.join(POSTERIOR_FIGURES)} (corner plot, MCMC field)")
    parser.add_argument("--force", action="store_true", help="overwrite files in --out")
    parser.set_defaults(run=run)


def _fit_points_file(args):
    from ..fit import fit_map

    corr = load_correspondences(args)
    return fit_map(corr), frame_of(args, corr.image_pq)


def _cell(value, unit: str) -> str:
    return "unbounded" if value is None else f"{value:.3g} {unit}"


def conclusion(summaries: dict, unit: str) -> str:
    """What the numbers say, in two sentences."""
    w, lin, mc = summaries["worst_case"], summaries["linearized"], summaries["mcmc"]
    parts = []
    if w["center_error"] is not None and mc["center_error"]:
        parts.append(f"At the frame centre the worst case of the four-corner calibration is "
                     f"{w['center_error'] / mc['center_error']:.2g} times the least-squares fit's "
                     f"95% credible error.")
    if lin["max_error"] and mc["max_error"] is not None:
        ratio = mc["max_error"] / lin["max_error"]
        if abs(ratio - 1) <= 0.1:
            parts.append("The linearized error agrees with the MCMC one within 10% over the lower "
                         "80% of the frame: the linearization can be trusted there.")
        elif ratio > 1:
            parts.append(f"The linearized error understates the MCMC one: its largest value over the "
                         f"lower 80% of the frame is {100 * (ratio - 1):.0f}% smaller; trust the MCMC "
                         f"field where they differ.")
        else:
            parts.append(f"The linearized error overstates the MCMC one by {100 * (1 / ratio - 1):.0f}% "
                         f"at its largest.")
    elif mc["max_error"] is None:
        parts.append("Part of the lower frame has no bounded MCMC error: some posterior samples see no "
                     "floor there (the horizon is barely known).")
    return " ".join(parts)


def run(args) -> int:
    import math

    from ..errors import InputError
    from ..units import check_unit

    unit = check_unit(args.unit)
    if not (math.isfinite(args.delta) and args.delta > 0):
        raise InputError(f"--delta must be a positive length, got {args.delta!r}")
    if args.step is not None and not (math.isfinite(args.step) and args.step > 0):
        raise InputError(f"--step must be a positive number of pixels, got {args.step!r}")
    if args.walkers < 16:
        raise InputError(f"--walkers: n_walkers must be at least 16 (twice the 8 parameters), got {args.walkers}")
    if args.steps is not None and args.steps < 1:
        raise InputError(f"--steps: n_steps must be at least 1, got {args.steps}")
    out = prepare_out_dir(args.out, [FIGURE, *POSTERIOR_FIGURES], args.force)
    progress = True if args.progress else None

    from ..compare import compare_uncertainty, compare_worked_example

    if (args.image is None) != (args.grid is None):
        raise InputError("--image and --grid go together: the photo and its grid's spacing")
    if args.points is None:
        for flag, value in (("--sigma-px", args.sigma_px), ("--sigma-floor", args.sigma_floor),
                            ("--frame", args.frame)):
            if value is not None:
                raise InputError(f"{flag} goes with --points (the worked example and photos "
                                 "state their own)")
    if args.image is not None:
        from ..calibrate import calibrate_image

        waiting = DelayedProgress("floorcal compare")
        try:
            calibration = calibrate_image(args.image, args.grid, progress=waiting)
        finally:
            waiting.close()
        frame = calibration.frame
        comparison = compare_uncertainty(
            calibration.fit, frame, delta=args.delta, step=args.step or max(frame) / 88.0,
            unit=calibration.unit, n_walkers=args.walkers, n_steps=args.steps, seed=args.seed,
            progress=progress,
            description=f"{len(calibration.corners)} grid corners detected in {args.image}")
    elif args.points is None:
        comparison = compare_worked_example(step=args.step or 2.0, delta=args.delta, n_walkers=args.walkers,
                                            n_steps=args.steps, seed=args.seed, progress=progress,
                                            scene_seed=args.scene_seed)
    else:
        fit, frame = _fit_points_file(args)
        comparison = compare_uncertainty(
            fit, frame, delta=args.delta, step=args.step or max(frame) / 88.0, unit=unit,
            n_walkers=args.walkers, n_steps=args.steps, seed=args.seed, progress=progress,
            description=f"{fit.correspondences.n} points from {args.points}, noise model {fit.model}")
    unit = comparison.unit
    written = []
    if out is not None:
        import matplotlib.pyplot as plt

        from ..plotting import plot_comparison, write_posterior_figures

        figure = plot_comparison(comparison)
        figure.savefig(out / FIGURE, dpi=90)
        plt.close(figure)
        write_posterior_figures(comparison.posterior, out, frame=comparison.frame, unit=unit,
                                step=comparison.step)
        written = [str(out / name) for name in (FIGURE, *POSTERIOR_FIGURES)]

    summaries = comparison.summaries()
    if args.json:
        document = comparison.as_dict()
        document["conclusion"] = conclusion(summaries, unit)
        if written:
            document["figures"] = written
        print_json(document)
        return 0

    print(f"floor error at each pixel, three ways ({comparison.description})")
    print(f"  frame {comparison.frame[0]:g} x {comparison.frame[1]:g} px, grid every {comparison.step:g} px")
    header = f"  {'':<12} {'max (lower 80%)':>16} {'median (lower 80%)':>19} {'centre':>11} {'area < 1 ' + unit:>11}"
    print(header)
    names = {"worst_case": "worst case", "linearized": "linearized", "mcmc": "mcmc"}
    for name, s in summaries.items():
        print(f"  {names[name]:<12} {_cell(s['max_error'], unit):>16} {_cell(s['median_error'], unit):>19} "
              f"{_cell(s['center_error'], unit):>11} {100 * s['area_below_1']:>10.1f}%")
    print(f"  worst case: +-{comparison.delta:g} {unit} on each vertex coordinate of the four-corner "
          "calibration; linearized and mcmc: 95% circles around the least-squares estimate")
    print(comparison.posterior.format(unit))
    print(conclusion(summaries, unit))
    for path in written:
        print(f"wrote {path}")
    return 0
