"""All of floorcal's matplotlib code. Nothing else in the package imports matplotlib.

Functions draw on axes they are given or make a figure, and return the figure; saving
is the caller's business.
"""

from __future__ import annotations

import numpy as np

from .projective import ProjectiveMap

ROLES = ("near-right", "near-left", "far-right", "far-left")


def _figure(ncols: int, width: float = 5.0, height: float = 4.2):
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, ncols, figsize=(width * ncols, height), squeeze=False)
    return fig, axes[0]


def _floor_axes(ax, unit: str) -> None:
    """Top view of the floor: x forward (up the page), y to the left (left on the page)."""
    ax.set_xlabel(f"y [{unit}] (left is positive)")
    ax.set_ylabel(f"x [{unit}] (forward)")
    ax.invert_xaxis()
    ax.set_aspect("equal")


def _image_axes(ax, p_range, q_range) -> None:
    """Image axes with q growing down the page, as in the picture."""
    ax.set_xlim(*p_range)
    ax.set_ylim(max(q_range), min(q_range))
    ax.set_xlabel("p [px] (right)")
    ax.set_ylabel("q [px] (down)")
    ax.set_aspect("equal")


def draw_horizon(ax, H: ProjectiveMap, p_range) -> None:
    """The horizon line A*p + B*q + C = 0 across `p_range`, if it is not vertical."""
    A, B, C = H.horizon()
    if abs(B) < 1e-15:
        return
    p = np.array(p_range, dtype=float)
    ax.plot(p, -(A * p + C) / B, color="tab:red", lw=1.5, ls="--", label="horizon (w = 0)")


def plot_conventions(H: ProjectiveMap, quad, frame, unit: str = "cm", grid_step: float = 20.0):
    """The floor quadrilateral seen by the frame, and the frame it maps to.

    Left: a top view of the floor with the robot's axes, the calibration vertices 0..3
    and a floor grid. Right: the frame with the images of the same vertices and grid,
    and the horizon.
    """
    quad = np.asarray(quad, dtype=float)
    P, Q = frame
    fig, (floor, image) = _figure(2)
    ring = quad[[0, 1, 3, 2, 0]]
    x_lo, x_hi = 0.0, quad[:, 0].max() * 1.1
    y_lo, y_hi = quad[:, 1].min() * 1.15, quad[:, 1].max() * 1.15
    for x in np.arange(0.0, x_hi, grid_step):
        line = np.column_stack([np.full(50, x), np.linspace(y_lo, y_hi, 50)])
        floor.plot(line[:, 1], line[:, 0], color="0.85", lw=0.6)
        image.plot(*H.to_image(line).T, color="0.8", lw=0.6)
    for y in np.arange(np.ceil(y_lo / grid_step) * grid_step, y_hi, grid_step):
        line = np.column_stack([np.linspace(x_lo, x_hi, 50), np.full(50, y)])
        floor.plot(line[:, 1], line[:, 0], color="0.85", lw=0.6)
        image.plot(*H.to_image(line).T, color="0.8", lw=0.6)
    floor.fill(ring[:, 1], ring[:, 0], color="tab:blue", alpha=0.15, label="field of view")
    floor.plot(ring[:, 1], ring[:, 0], color="tab:blue", lw=1.5)
    floor.annotate("", xy=(0, 25), xytext=(0, 0), arrowprops=dict(arrowstyle="->", lw=1.5))
    floor.annotate("", xy=(25, 0), xytext=(0, 0), arrowprops=dict(arrowstyle="->", lw=1.5))
    floor.text(-3, 22, "x", fontsize=11)
    floor.text(25, 4, "y", fontsize=11)
    floor.plot(0, 0, "ko")
    corners = H.to_image(quad)
    frame_ring = np.array([[0, 0], [P, 0], [P, Q], [0, Q], [0, 0]])
    image.plot(frame_ring[:, 0], frame_ring[:, 1], color="tab:blue", lw=1.5, label="frame")
    for k in range(4):
        (x, y), (p, q) = quad[k], corners[k]
        floor.plot(y, x, "o", color="tab:blue")
        floor.annotate(f"{k} {ROLES[k]}\n({x:g}, {y:g})", (y, x), textcoords="offset points",
                       xytext=((6, -24), (-62, -24), (-62, 6), (6, 6))[k], fontsize=8)
        image.plot(p, q, "o", color="tab:blue")
        image.annotate(f"{k} ({p:.0f}, {q:.0f})", (p, q), textcoords="offset points",
                       xytext=(-40 if p > P / 2 else 6, 8 if q > Q / 2 else -12), fontsize=8)
    margin = 0.25 * max(P, Q)
    draw_horizon(image, H, (-margin, P + margin))
    _image_axes(image, (-margin, P + margin), (Q + margin, min(-margin, _horizon_top(H, P) - 10)))
    floor.set_ylim(-20, x_hi)
    _floor_axes(floor, unit)
    floor.set_title(f"floor, top view [{unit}]")
    image.set_title(f"frame {P:g} x {Q:g} px")
    floor.legend(loc="lower left", fontsize=8)
    image.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    return fig


def _horizon_top(H: ProjectiveMap, P: float) -> float:
    """The highest q of the horizon over the frame's width (for axis limits)."""
    A, B, C = H.horizon()
    if abs(B) < 1e-15:
        return 0.0
    return float(min(-C / B, -(A * P + C) / B))


# -- error fields over the frame ------------------------------------------------------


def field_levels(*fields, linear_max_ratio: float = 30.0, count: int = 12) -> np.ndarray:
    """Contour levels shared by one or more fields, in the paper's style.

    Linear steps in a round size (1 mm steps for errors of a few cm) when the finite
    values span less than `linear_max_ratio`; else 1-2-5 steps per decade (errors that
    run from centimetres to kilometres).
    """
    values = np.concatenate([np.asarray(f, dtype=float).ravel() for f in fields])
    values = values[np.isfinite(values) & (values > 0)]
    if values.size == 0:
        return np.array([0.0, 1.0])
    low, high = np.percentile(values, 0.5), values.max()
    if high <= linear_max_ratio * low:
        raw = (high - low) / count
        step = 10 ** np.floor(np.log10(raw))
        step *= min((1, 2, 5, 10), key=lambda m: abs(m * step - raw))
        return np.arange(np.floor(low / step) * step, high + step, step)
    decades = np.arange(np.floor(np.log10(low)), np.ceil(np.log10(high)) + 1)
    levels = np.array([m * 10**d for d in decades for m in (1, 2, 5)])
    return levels[(levels >= levels[levels <= low].max(initial=levels[0])) & (levels <= high * 5)]


def plot_field(values, grid, frame, *, ax=None, levels=None, unit: str = "cm",
               title: str | None = None, label: str = "floor error", rect=None,
               H: ProjectiveMap | None = None, cmap: str = "viridis"):
    """A per-pixel field as filled contours with isolines, q down, as in the paper.

    Parameters
    ----------
    values : (nq, np) array, floor units
    grid : (nq, np, 2) array, pixels (floorcal.fields.frame_grid)
    frame : (P, Q), pixels
    ax : matplotlib Axes, optional
    levels : array, optional
        Contour levels (floorcal.plotting.field_levels); give the same levels to fields
        shown side by side, so they share one colour scale.
    rect : (p3, q3, p0, q0), optional
        A calibration rectangle to outline.
    H : ProjectiveMap, optional
        Draws the horizon when it passes within half a frame of the top edge.
    """
    import matplotlib.colors as mcolors

    if ax is None:
        fig, (ax,) = _figure(1, width=6.0, height=4.8)
    else:
        fig = ax.figure
    values = np.asarray(values, dtype=float)
    levels = field_levels(values) if levels is None else np.asarray(levels)
    logarithmic = levels.size > 2 and levels[0] > 0 and levels[-1] / levels[0] > 100
    norm = mcolors.LogNorm(levels[0], levels[-1]) if logarithmic else None
    shown = np.clip(np.where(np.isfinite(values), values, levels[-1]), levels[0], levels[-1])
    filled = ax.contourf(grid[..., 0], grid[..., 1], shown, levels=levels, cmap=cmap, norm=norm,
                         extend="neither")
    lines = ax.contour(grid[..., 0], grid[..., 1], shown, levels=levels, colors="k",
                       linewidths=0.5, norm=norm)
    ax.clabel(lines, lines.levels[::2], fontsize=7, fmt="%g")
    colorbar = fig.colorbar(filled, ax=ax, shrink=0.85)
    colorbar.set_label(f"{label} [{unit}]")
    P, Q = frame
    if rect is not None:
        p3, q3, p0, q0 = rect
        ax.plot([p3, p0, p0, p3, p3], [q3, q3, q0, q0, q3], color="tab:red", lw=1.5,
                label="calibration rectangle")
    if H is not None and _horizon_top(H, P) > -0.5 * Q:
        draw_horizon(ax, H, (0, P))
    _image_axes(ax, (0, P), (0, Q))
    if rect is not None or H is not None:
        handles, _ = ax.get_legend_handles_labels()
        if handles:
            ax.legend(loc="lower right", fontsize=7)
    if title:
        ax.set_title(title, fontsize=10)
    return fig


def plot_fields_side_by_side(fields, grid, frame, titles, *, unit: str = "cm",
                             label: str = "floor error", rect=None, H=None):
    """Several fields on one colour scale (the same contour levels), in one row."""
    fig, axes = _figure(len(fields), width=5.2, height=4.4)
    levels = field_levels(*fields)
    for ax, values, title in zip(axes, fields, titles):
        plot_field(values, grid, frame, ax=ax, levels=levels, unit=unit, title=title,
                   label=label, rect=rect, H=H)
    fig.tight_layout()
    return fig


def plot_error_histogram(values, *, ax=None, unit: str = "cm", label: str = "floor error",
                         title: str | None = None):
    """Relative frequencies of error sizes over the frame (the paper's histograms)."""
    if ax is None:
        fig, (ax,) = _figure(1, width=5.0, height=3.5)
    else:
        fig = ax.figure
    values = np.asarray(values, dtype=float).ravel()
    values = values[np.isfinite(values)]
    levels = field_levels(values)
    low, high = values.min(), values.max()
    # Bins between the contour levels, clipped to the data (no empty slivers at the ends).
    tolerance = 1e-9 * max(high - low, abs(high))
    inner = levels[(levels > low + tolerance) & (levels < high - tolerance)]
    edges = np.concatenate([[low], inner, [high]]) if high > low else np.array([low, low + 1.0])
    counts, edges = np.histogram(values, bins=edges)
    ax.bar(np.arange(len(counts)), counts / counts.sum(), width=0.9, color="tab:blue")
    ax.set_xticks(np.arange(len(counts)))
    ax.set_xticklabels([f"{a:.3g}-{b:.3g}" for a, b in zip(edges[:-1], edges[1:])],
                       rotation=60, ha="right", fontsize=7)
    ax.set_xlabel(f"{label} [{unit}]")
    ax.set_ylabel("relative frequency")
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig


# -- synthetic renders (floorcal.synthetic) ----------------------------------------------


def plot_render(render, *, ax=None, title: str | None = None, marker_size: float = 14.0,
                legend: bool = True):
    """A synthetic render with its ground truth corners drawn over it.

    Visible corners are green circles, occluded ones (under furniture or the rug) red,
    the rest (beyond the wall, or grid lines too close to resolve) blue; the horizon is
    dashed when it crosses the frame.

    Parameters
    ----------
    render : floorcal.synthetic.Render
    ax : matplotlib Axes, optional
    """
    if ax is None:
        fig, (ax,) = _figure(1, width=6.4, height=5.0)
    else:
        fig = ax.figure
    image = render.image
    width, height = render.camera.size
    ax.imshow(image, cmap="gray" if image.ndim == 2 else None, vmin=0, vmax=255,
              interpolation="nearest", extent=(-0.5, width - 0.5, height - 0.5, -0.5))
    hidden = ~render.visible & ~render.occluded
    for mask, colour, label in ((render.visible, "lime", "visible"),
                                (render.occluded, "red", "occluded"),
                                (hidden, "deepskyblue", "beyond the wall or unresolved")):
        if mask.any():
            ax.scatter(*render.corners_pq[mask].T, s=marker_size, facecolors="none",
                       edgecolors=colour, linewidths=0.8, label=f"{label} ({int(mask.sum())})")
    if _horizon_top(render.floor_map, width) > 0:
        draw_horizon(ax, render.floor_map, (0, width - 1))
    ax.set_xlim(-0.5, width - 0.5)
    ax.set_ylim(height - 0.5, -0.5)
    ax.set_xticks([])
    ax.set_yticks([])
    if legend and ax.get_legend_handles_labels()[0]:
        ax.legend(loc="lower right", fontsize=7, framealpha=0.8)
    ax.set_title(title if title is not None else
                 f"{render.pattern}, {render.spacing:g} {render.unit}, {render.difficulty}", fontsize=9)
    return fig


# -- error analysis (bounds) --


def _millimetre(unit: str) -> float:
    """One millimetre in the floor unit `unit`."""
    from .units import METRES_PER_UNIT

    return 1e-3 / METRES_PER_UNIT[unit]


def error_levels(values, unit: str = "cm", max_levels: int = 40) -> np.ndarray:
    """Contour levels in the paper's style for a floor-error field.

    1 mm steps (2, 5, 10 mm ... when that would give more than `max_levels` lines) where
    the finite errors span less than a factor 30, as for full-frame calibration; else
    1-2-5 steps per decade (:func:`field_levels`), for errors that reach metres and
    kilometres.
    """
    values = np.asarray(values, dtype=float)
    finite = values[np.isfinite(values) & (values > 0)]
    if finite.size == 0:
        return np.array([0.0, 1.0])
    low, high = np.percentile(finite, 0.5), finite.max()
    if high > 30 * low:
        return field_levels(finite)
    step = _millimetre(unit)
    for factor in (2, 2.5, 2) * 6:
        if (high - low) / step <= max_levels:
            break
        step *= factor
    return np.arange(np.floor(low / step) * step, high + step, step)


def plot_error_field(field, *, coordinates=("x", "y"), levels=None, box=None):
    """The paper's MaxErX / MaxErY maps: filled contours with isolines, one per panel.

    Parameters
    ----------
    field : floorcal.ErrorField
    coordinates : sequence of {"x", "y"}
    levels : array, optional
        Contour levels for every panel (default: :func:`error_levels` of each).
    box : floorcal.BoxWorstCase, optional
        Marks the pixels where the box maximum was searched: a dot where it is a vertex,
        a cross where it beats every vertex.

    Pixels with no finite bound (some perturbed calibration sees no floor there) are
    hatched; the largest error is starred with its sign vector.
    """
    import matplotlib.patches as mpatches

    fig, axes = _figure(len(coordinates), width=5.6, height=4.6)
    full = tuple(field.rect) == (0.0, 0.0, *map(float, field.frame))
    for ax, c in zip(axes, coordinates):
        values = field.max_dx if c == "x" else field.max_dy
        finite = np.where(np.isfinite(values), values, np.nan)
        panel_levels = error_levels(finite, field.unit) if levels is None else levels
        vector = field.worst_vector(c)
        worst = field.max_error(c)
        where = field.argmax_pixel(c)
        told = "unbounded" if not np.isfinite(worst) else f"{worst:.3g} {field.unit}"
        title = f"MaxEr{c.upper()} ({field.method}, +-{field.delta:g} {field.unit}): max {told}"
        if vector >= 0 and np.isfinite(worst):
            title += f", vector {vector}"
        plot_field(values, field.grid, field.frame, ax=ax, levels=panel_levels, unit=field.unit,
                   title=title, label=f"|d{c}|", rect=None if full else field.rect, H=field.map)
        unbounded = np.isinf(values)
        if unbounded.any():
            ax.contourf(field.grid[..., 0], field.grid[..., 1], unbounded.astype(float), levels=[0.5, 1.5],
                        colors="none", hatches=["////"])
            ax.contour(field.grid[..., 0], field.grid[..., 1], unbounded.astype(float), levels=[0.5],
                       colors="tab:red", linewidths=1.0)
            handles, labels = ax.get_legend_handles_labels()
            handles.append(mpatches.Patch(facecolor="none", edgecolor="k", hatch="////"))
            labels.append("no bound: a perturbed horizon")
            ax.legend(handles, labels, loc="lower right", fontsize=7)
        elif np.isfinite(worst):
            ax.plot(*where, marker="*", color="w", markeredgecolor="k", markersize=12, clip_on=False)
        if box is not None:
            beats = ~box.at_vertex[:, 0 if c == "x" else 1]
            ax.plot(box.pixels[~beats, 0], box.pixels[~beats, 1], ".", color="w", markeredgecolor="k",
                    markersize=5, label="box max = vertex max")
            if beats.any():
                ax.plot(box.pixels[beats, 0], box.pixels[beats, 1], "x", color="tab:red", markersize=6,
                        label="box max > vertex max")
            ax.legend(loc="lower right", fontsize=7)
    fig.tight_layout()
    return fig


def plot_error_histograms(field, *, coordinates=("x", "y")):
    """Relative frequencies of the error sizes over the frame, one panel per coordinate."""
    fig, axes = _figure(len(coordinates), width=4.6, height=3.6)
    for ax, c in zip(axes, coordinates):
        values = field.max_dx if c == "x" else field.max_dy
        share = np.mean(np.isinf(values))
        title = f"|d{c}| over the frame ({field.method})"
        if share > 0:
            title = f"|d{c}| ({field.method}); {100 * share:.1f}% unbounded, not shown"
        plot_error_histogram(values, ax=ax, unit=field.unit, label=f"|d{c}|", title=title)
    fig.tight_layout()
    return fig


def plot_rectangle_scan(scan, *, coordinate: str = "x"):
    """Worst and centre errors of calibration rectangles against their area and place.

    Left: the largest error over the frame; right: the error at the frame's centre.
    Colour: the rectangle's vertical place (top, middle, bottom); marker: its shape
    (wide, square in frame proportions, tall). Unbounded fields sit on the top edge.
    """
    c = 0 if coordinate == "x" else 1
    fig, (worst, centre) = _figure(2, width=5.2, height=4.0)
    area = scan.layout[:, 0] * scan.layout[:, 1]
    rows = scan.layout[:, 3]
    places = sorted(set(rows))
    colours = {j: col for j, col in zip(places, ("tab:blue", "tab:green", "tab:red", "tab:purple", "tab:brown"))}
    names = {places[0]: "top", places[-1]: "bottom"} if len(places) > 1 else {places[0]: "middle"}
    shape = np.sign(scan.layout[:, 0] - scan.layout[:, 1])
    markers = {1.0: ">", 0.0: "s", -1.0: "^"}
    finite = scan.max_error[:, c][np.isfinite(scan.max_error[:, c])]
    ceiling = 10 * (finite.max() if finite.size else 1.0)
    for j in places:
        for s, marker in markers.items():
            pick = (rows == j) & (shape == s)
            if not pick.any():
                continue
            label = f"{names.get(j, 'middle')}, {dict(((1.0, 'wide'), (0.0, 'square'), (-1.0, 'tall')))[s]}"
            values = np.where(np.isfinite(scan.max_error[pick, c]), scan.max_error[pick, c], ceiling)
            worst.scatter(area[pick], values, color=colours[j], marker=marker, s=28, label=label)
            centre.scatter(area[pick], scan.center_error[pick, c], color=colours[j], marker=marker, s=28)
    worst.axhline(ceiling, color="0.5", lw=0.8, ls=":")
    worst.text(area.min(), ceiling, " unbounded", va="bottom", fontsize=7, color="0.4")
    for ax, what in ((worst, f"largest |d{coordinate}| over the frame"),
                     (centre, f"|d{coordinate}| at the frame centre")):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("rectangle area / frame area")
        ax.set_ylabel(f"{what} [{scan.unit}]")
        ax.grid(True, which="both", lw=0.3, color="0.85")
    worst.set_title(f"calibration errors +-{scan.delta:g} {scan.unit} ({scan.method})", fontsize=10)
    worst.legend(fontsize=6, loc="upper right", ncol=2)
    fig.tight_layout()
    return fig


# -- least squares (fit) -----------------------------------------------------------------


def plot_uncertainty_field(field, fit=None, *, ax=None, levels=None, unit: str = "cm",
                           title: str | None = None, label: str = "95% floor error radius"):
    """The 95% floor error radius over the frame (floorcal.fit.UncertaintyField), with the
    calibration points: inliers as white dots, outliers as red crosses.

    Parameters
    ----------
    field : UncertaintyField
    fit : FitResult or CramerRaoBound, optional
        Draws its points and horizon.
    levels : array, optional
        Contour levels shared with other panels.
    """
    H = getattr(fit, "map", None)
    if title is None and fit is not None and hasattr(fit, "correspondences"):
        title = f"{fit.correspondences.n} points, loss {fit.loss}, noise model: {fit.model}"
    fig = plot_field(field.radius95, field.grid, field.frame, ax=ax, levels=levels, unit=unit,
                     title=title, label=label, H=H)
    ax = fig.axes[0] if ax is None else ax
    if fit is not None:
        if hasattr(fit, "correspondences"):
            pixels, good = fit.correspondences.image_pq, fit.inliers
        else:
            pixels = fit.map.to_image(fit.floor_xy)
            good = np.ones(len(pixels), dtype=bool)
        ax.plot(*pixels[good].T, "o", ms=3, mfc="white", mec="k", mew=0.5, label="calibration points")
        if (~good).any():
            ax.plot(*pixels[~good].T, "x", ms=5, color="tab:red", label="outliers")
        ax.set_xlim(0, field.frame[0])
        ax.set_ylim(field.frame[1], 0)
        ax.legend(loc="lower right", fontsize=7)
    return fig


def plot_study_panels(fields, grid, frame, titles, points=None, *, unit: str = "cm",
                      label: str = "floor error", H: ProjectiveMap | None = None):
    """Error fields side by side on one colour scale, each with its calibration pixels.

    Parameters
    ----------
    fields : list of (nq, np) arrays, floor units
    grid : (nq, np, 2) array, pixels
    frame : (P, Q)
    titles : list of str
    points : list of (N, 2) arrays of pixels or None, optional
        The calibration points of each panel (white dots).
    """
    fig, axes = _figure(len(fields), width=4.3, height=3.7)
    levels = field_levels(*fields)
    points = points if points is not None else [None] * len(fields)
    for ax, values, title, pixels in zip(axes, fields, titles, points):
        plot_field(values, grid, frame, ax=ax, levels=levels, unit=unit, title=title, label=label, H=H)
        if pixels is not None:
            ax.plot(*np.asarray(pixels).T, "o", ms=3, mfc="white", mec="k", mew=0.5, clip_on=False)
            ax.set_xlim(0, frame[0])
            ax.set_ylim(frame[1], 0)
    fig.tight_layout()
    return fig


def plot_error_growth(rows, references, *, unit: str = "cm"):
    """Floor error against the number of calibration points, one line per grid spacing.

    Parameters
    ----------
    rows : list of dict
        Each with "n", "spacing", "max_error", "center_error" and "kind" ("whole grid" is
        drawn as a star at the end of its spacing's line).
    references : dict
        Label -> (max_error, center_error) of reference calibrations (horizontal lines).
    """
    fig, axes = _figure(2, width=5.2, height=4.0)
    colours = ("tab:blue", "tab:orange", "tab:green", "tab:purple")
    for ax, key, what in zip(axes, ("max_error", "center_error"),
                             ("largest, lower 80% of the frame", "at the frame centre")):
        spacings = sorted({r["spacing"] for r in rows}, reverse=True)
        for colour, spacing in zip(colours, spacings):
            mine = sorted((r for r in rows if r["spacing"] == spacing), key=lambda r: r["n"])
            ax.plot([r["n"] for r in mine], [r[key] for r in mine], "o-", color=colour, ms=4,
                    label=f"{spacing:g} {unit} grid: centred patches, then the whole grid")
            whole = [r for r in mine if r["kind"] == "whole grid"]
            ax.plot([r["n"] for r in whole], [r[key] for r in whole], "*", color=colour, ms=12)
        for (name, values), style in zip(references.items(), ("--", ":")):
            ax.axhline(values[0 if key == "max_error" else 1], color="k", ls=style, lw=1, label=name)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("calibration points N")
        ax.set_ylabel(f"floor error [{unit}]")
        ax.set_title(what, fontsize=10)
        ax.grid(True, which="both", lw=0.3, color="0.85")
    axes[0].legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    return fig


# -- posterior (mcmc) --


def plot_corner(posterior, *, unit: str = "cm", bins: int = 40):
    """Corner plot of the eight parameters' posterior (floorcal.Posterior).

    Each parameter is shown in the fit's linearized standard deviations from the
    least-squares value, (theta - theta_LS) / sigma_LS, so that every panel has the same
    scale and the linearized Gaussian is the unit normal (drawn in red on the diagonal;
    the red circles below it are its 1- and 2-sigma contours when the parameters are
    uncorrelated). Where the posterior is Gaussian and agrees with the linearization,
    the histograms follow the red curves.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    from .projective import PARAMETER_NAMES
    from .report import parameter_units

    fit = posterior.fit
    sigma = fit.std
    z = (posterior.samples - fit.map.as_vector()) / sigma
    z_lin = np.linalg.cholesky(fit.covariance / np.outer(sigma, sigma))  # correlation factor
    units = parameter_units(unit)
    intervals = posterior.intervals()
    n = z.shape[1]
    fig, axes = plt.subplots(n, n, figsize=(11, 11))
    low, high = np.percentile(z, 0.5, axis=0), np.percentile(z, 99.5, axis=0)
    span = np.maximum(high - low, 1e-12)
    low, high = low - 0.1 * span, high + 0.1 * span
    t = np.linspace(0, 2 * np.pi, 100)
    circle = np.stack([np.cos(t), np.sin(t)])
    for i in range(n):
        for j in range(n):
            ax = axes[i, j]
            if j > i:
                ax.set_visible(False)
                continue
            if i == j:
                ax.hist(z[:, i], bins=bins, range=(low[i], high[i]), density=True, color="tab:blue",
                        histtype="stepfilled", alpha=0.6)
                grid = np.linspace(low[i], high[i], 200)
                ax.plot(grid, np.exp(-0.5 * grid**2) / np.sqrt(2 * np.pi), color="tab:red", lw=1.0)
                lo, mid, hi = np.quantile(z[:, i], [0.025, 0.5, 0.975])
                for v in (lo, mid, hi):
                    ax.axvline(v, color="k", lw=0.7, ls="--" if v != mid else "-")
                ax.set_yticks([])
                lo_i, mid_i, hi_i = intervals[i]
                ax.set_title(f"{PARAMETER_NAMES[i]} = {mid_i:.4g}\n[{lo_i:.4g}, {hi_i:.4g}] "
                             f"{units[PARAMETER_NAMES[i]]}", fontsize=7)
            else:
                ax.hist2d(z[:, j], z[:, i], bins=bins, range=[[low[j], high[j]], [low[i], high[i]]],
                          cmap="Blues", cmin=1)
                # The linearized Gaussian's 1- and 2-sigma contours in this pair.
                C = (z_lin @ z_lin.T)[np.ix_([j, i], [j, i])]
                L = np.linalg.cholesky(C + 1e-12 * np.eye(2))
                for k in (1.0, 2.0):
                    ax.plot(*(k * L @ circle), color="tab:red", lw=0.7)
                ax.plot(0, 0, "+", color="tab:red", ms=6)
                ax.set_ylim(low[i], high[i])
            ax.set_xlim(low[j], high[j])
            ax.tick_params(labelsize=6)
            if i < n - 1:
                ax.set_xticklabels([])
            else:
                ax.set_xlabel(f"{PARAMETER_NAMES[j]} [sigma]", fontsize=8)
            if j == 0 and i > 0:
                ax.set_ylabel(f"{PARAMETER_NAMES[i]} [sigma]", fontsize=8)
            elif i != j:
                ax.set_yticklabels([])
    fig.suptitle(f"posterior of the eight parameters, in linearized standard deviations from the "
                 f"least-squares fit (red: the linearized Gaussian)\n{posterior.n_samples} samples, "
                 f"{posterior.n_walkers} walkers x {posterior.n_steps} steps, acceptance "
                 f"{np.mean(posterior.acceptance_fraction):.2f}, tau {posterior.autocorr_time.max():.0f} steps",
                 fontsize=9)
    fig.subplots_adjust(left=0.07, right=0.98, bottom=0.06, top=0.92, wspace=0.08, hspace=0.25)
    return fig


def plot_posterior_field(field, fit=None, *, unit: str = "cm"):
    """The MCMC floor error over the frame (floorcal.PosteriorField), in two panels.

    Left: the 95% credible floor error (radius of the circle around the estimate holding
    95% of the posterior floor points). Right: the far reach of the 95% interval of x
    over its near reach, ``dx_plus / dx_minus``: 1 where the posterior is symmetric,
    large where it has a long tail away from the camera (near the horizon).
    """
    fig, (left, right) = _figure(2, width=5.4, height=4.4)
    H = getattr(fit, "map", None)
    plot_field(field.radius95, field.grid, field.frame, ax=left, unit=unit, H=H,
               title="MCMC: 95% credible floor error", label="95% floor error radius")
    with np.errstate(divide="ignore", invalid="ignore"):
        skew = field.dx_plus / field.dx_minus
    finite = skew[np.isfinite(skew)]
    ladder = np.array([0.2, 0.33, 0.5, 0.67, 0.8, 0.9, 1.0, 1.1, 1.25, 1.5, 2.0, 3.0, 5.0, 10.0, 100.0])
    low, high = (float(finite.min()), float(finite.max())) if finite.size else (0.9, 1.1)
    first = max(0, int(np.searchsorted(ladder, low, side="right")) - 1)
    last = min(len(ladder), int(np.searchsorted(ladder, high, side="left")) + 1)
    levels = ladder[first:max(last, first + 2)]
    plot_field(skew, field.grid, field.frame, ax=right, unit="ratio", levels=levels, H=H,
               title="tail of x: far reach / near reach of its 95% interval", label="dx+ / dx-",
               cmap="magma")
    _mark_no_floor(left, field.grid, field.radius95)
    _mark_no_floor(right, field.grid, field.radius95)
    if fit is not None and hasattr(fit, "correspondences"):
        for ax in (left, right):
            ax.plot(*fit.correspondences.image_pq.T, "o", ms=3, mfc="white", mec="k", mew=0.5)
            ax.set_xlim(0, field.frame[0])
            ax.set_ylim(field.frame[1], 0)
    fig.tight_layout()
    return fig


def _mark_no_floor(ax, grid, values) -> None:
    """Grey where the estimate sees no floor (NaN), hatched where the error is unbounded
    (inf: more than 5% of the posterior samples see no floor there)."""
    import matplotlib.patches as mpatches

    values = np.asarray(values, dtype=float)
    handles, labels = ax.get_legend_handles_labels()
    for mask, style, label in ((np.isnan(values), dict(colors=["0.75"]), "sees no floor"),
                               (np.isposinf(values), dict(colors="none", hatches=["////"]), "unbounded")):
        if mask.any():
            ax.contourf(grid[..., 0], grid[..., 1], mask.astype(float), levels=[0.5, 1.5], **style)
            patch = (mpatches.Patch(facecolor="0.75") if label == "sees no floor"
                     else mpatches.Patch(facecolor="none", edgecolor="k", hatch="////"))
            handles.append(patch)
            labels.append(label)
    if handles:
        ax.legend(handles, labels, loc="lower right", fontsize=7)


def plot_comparison(comparison):
    """The worst-case, linearized and MCMC floor errors side by side on one colour scale
    (floorcal.compare.Comparison)."""
    c = comparison
    titles = [f"(a) worst case, exact 4-corner calibration,\nvertex errors +-{c.delta:g} {c.unit}",
              "(b) least squares, linearized 95%", "(c) least squares, MCMC 95% credible"]
    fig = plot_fields_side_by_side([c.worst_case, c.linearized, c.mcmc], c.grid, c.frame, titles,
                                   unit=c.unit, label="floor error radius", H=c.fit.map)
    for ax in fig.axes[1:3]:  # the panels (b) and (c); the colour bars come after them
        ax.plot(*c.fit.correspondences.image_pq.T, "o", ms=3, mfc="white", mec="k", mew=0.5)
        ax.set_xlim(0, c.frame[0])
        ax.set_ylim(c.frame[1], 0)
    return fig


def write_posterior_figures(posterior, out, *, frame, unit: str = "cm", step: float | None = None,
                            dpi: int = 90):
    """Write ``posterior.png`` (the corner plot) and ``posterior_field.png`` (the MCMC
    floor error over the frame) to the folder `out`; return the posterior field.

    `step` is the grid spacing in pixels (default: 1/100 of the frame's longer side).
    """
    from pathlib import Path

    import matplotlib.pyplot as plt

    out = Path(out)
    step = max(frame) / 100.0 if step is None else step
    field = posterior.uncertainty_field(frame, step)
    for name, fig in (("posterior.png", plot_corner(posterior, unit=unit)),
                      ("posterior_field.png", plot_posterior_field(field, posterior.fit, unit=unit))):
        fig.savefig(out / name, dpi=dpi)
        plt.close(fig)
    return field


def plot_interval_tails(distance, estimate, linear_halfwidth, low, high, *, unit: str = "cm", ax=None,
                        title: str | None = None):
    """95% intervals of x along a line of pixels toward the horizon, linearized and MCMC.

    Parameters
    ----------
    distance : (n,) array, floor units
        The true floor x of each pixel (the horizontal axis).
    estimate : (n,) array, floor units
        The least-squares floor x.
    linear_halfwidth : (n,) array, floor units
        1.96 times the linearized standard deviation.
    low, high : (n,) arrays, floor units
        The MCMC equal-tailed interval (high may be inf: some samples see no floor).

    The reaches are drawn relative to the distance, so that errors of a few per cent at
    2 m and of tens of per cent at 40 m share one axis.
    """
    if ax is None:
        fig, (ax,) = _figure(1, width=6.0, height=4.2)
    else:
        fig = ax.figure
    d = np.asarray(distance, dtype=float)
    far = np.where(np.isfinite(high), high - estimate, np.nan) / d
    near = (estimate - np.asarray(low)) / d
    ax.plot(d, 100 * far, "o-", color="tab:blue", label="MCMC: far reach (x_high - x)")
    ax.plot(d, -100 * near, "o-", color="tab:cyan", label="MCMC: near reach (x_low - x)")
    ax.plot(d, 100 * np.asarray(linear_halfwidth) / d, "s--", color="tab:red", label="linearized: +-1.96 sigma")
    ax.plot(d, -100 * np.asarray(linear_halfwidth) / d, "s--", color="tab:red")
    ax.axhline(0, color="k", lw=0.6)
    ax.set_xscale("log")
    ax.set_xticks(d)
    ax.set_xticks([], minor=True)
    ax.set_xticklabels([f"{v:g}" for v in d], fontsize=8)
    ax.set_xlabel(f"distance of the floor point seen [{unit}]")
    ax.set_ylabel("95% interval of x, relative to the distance [%]")
    ax.grid(True, which="both", lw=0.3, color="0.85")
    ax.legend(fontsize=7, loc="upper left")
    if title:
        ax.set_title(title, fontsize=9)
    return fig


def plot_coverage(rows, *, ax=None, title: str | None = None):
    """Coverage of 95% intervals, linearized beside MCMC, one pair of bars per row.

    Parameters
    ----------
    rows : list of (label, linearized, mcmc, trials)
        Coverages as fractions; `trials` sets the binomial error bars (2 standard errors).
    """
    if ax is None:
        fig, (ax,) = _figure(1, width=6.0, height=4.2)
    else:
        fig = ax.figure
    labels = [r[0] for r in rows]
    k = np.arange(len(rows))
    for offset, index, colour, name in ((-0.2, 1, "tab:red", "linearized"), (0.2, 2, "tab:blue", "MCMC")):
        values = np.array([r[index] for r in rows])
        errors = 2 * np.sqrt(0.95 * 0.05 / np.array([r[3] for r in rows]))
        ax.bar(k + offset, 100 * values, width=0.38, color=colour, label=name, yerr=100 * errors,
               error_kw=dict(lw=0.8, capsize=2))
    ax.axhline(95, color="k", lw=0.8)
    ax.axhspan(92, 98, color="0.9", zorder=0, label="95% +- 3%")
    ax.set_xticks(k)
    ax.set_xticklabels(labels, rotation=30, ha="right", fontsize=8)
    low = min(80.0, 100 * min(min(r[1], r[2]) for r in rows) - 3)
    ax.set_ylim(low, 100)
    ax.set_ylabel("true floor point inside the 95% interval [%]")
    ax.legend(fontsize=7, loc="lower left")
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return fig


# -- detection --------------------------------------------------------------------------


def plot_grid_corners(image, corners, *, ax=None, truth_pq=None, label_every: int = 1,
                      title: str | None = None):
    """The image with the detected corners, their grid indices and the grid frame's axes.

    Parameters
    ----------
    image : (H, W) or (H, W, 3) array
        The image the corners were found in (RGB for colour).
    corners : GridCorners
    truth_pq : (M, 2) array, pixels, optional
        True corner positions, drawn as open circles.
    label_every : int
        Write the index (i, j) of every corner with i and j multiples of this.
    """
    fig = None
    if ax is None:
        fig, axes = _figure(1, width=7.0, height=5.4)
        ax = axes[0]
    ax.imshow(image, cmap="gray" if np.ndim(image) == 2 else None, interpolation="nearest")
    if truth_pq is not None and len(truth_pq):
        t = np.asarray(truth_pq)
        ax.plot(t[:, 0], t[:, 1], "o", mfc="none", mec="tab:red", ms=7, mew=0.8, label="truth")
    pq, ij = corners.image_pq, corners.grid_ij
    ax.plot(pq[:, 0], pq[:, 1], "+", color="lime", ms=6, mew=1.2, label=f"floorcal ({len(pq)} corners)")
    for (p, q), (i, j) in zip(pq, ij):
        if i % label_every == 0 and j % label_every == 0:
            ax.text(p + 3, q - 3, f"{i},{j}", color="yellow", fontsize=5)
    origin = corners.grid_map.to_image([0.0, 0.0])
    for axis, colour, name in (([1.0, 0.0], "tab:red", "x"), ([0.0, 1.0], "tab:cyan", "y")):
        tip = corners.grid_map.to_image(axis)
        ax.annotate("", xy=tip, xytext=origin, arrowprops=dict(arrowstyle="->", color=colour, lw=2))
        ax.text(*tip, f" {name}", color=colour, fontsize=9, fontweight="bold")
    height, width = corners.image_shape[:2]
    ax.set_xlim(-0.5, width - 0.5)
    ax.set_ylim(height - 0.5, -0.5)
    ax.set_title(title or f"{corners.kind}: {len(pq)} corners", fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    ax.set_axis_off()
    return fig if fig is not None else ax.figure


# -- calibration from a photo (floorcal fit) ---------------------------------------------


def _show_image(ax, image) -> None:
    """A photo as OpenCV loads it (BGR or gray), pixel centres at integer coordinates."""
    image = np.asarray(image)
    if image.ndim == 3:
        image = image[:, :, 2::-1] if image.shape[2] >= 3 else image[:, :, 0]
    height, width = image.shape[:2]
    ax.imshow(image, cmap="gray" if image.ndim == 2 else None,
              extent=(-0.5, width - 0.5, height - 0.5, -0.5), interpolation="nearest")


def plot_calibration_overlay(image, calibration, *, label_every: int | None = None):
    """The photo with the detected corners and their indices, the fitted grid, the horizon.

    Inliers are green dots, corners set aside by the robust fit red crosses; thin lines
    are the grid lines of the fitted map, drawn over the detected lattice's extent (plus
    one spacing); orange arrows are the inliers' residuals (where the map puts each
    corner's floor point, from the corner), magnified by the gain in the legend.
    """
    fig, (ax,) = _figure(1, width=9.0, height=7.0)
    _show_image(ax, image)
    corners, fit = calibration.corners, calibration.fit
    H, spacing = fit.map, calibration.grid.value
    ij = corners.grid_ij
    (i_lo, j_lo), (i_hi, j_hi) = ij.min(axis=0) - 1, ij.max(axis=0) + 1
    t = np.linspace(0.0, 1.0, 60)
    for i in range(i_lo, i_hi + 1):
        line = np.column_stack([np.full_like(t, i), j_lo + t * (j_hi - j_lo)]) * spacing
        ax.plot(*H.to_image(line).T, color="tab:cyan", lw=0.6, alpha=0.8)
    for j in range(j_lo, j_hi + 1):
        line = np.column_stack([i_lo + t * (i_hi - i_lo), np.full_like(t, j)]) * spacing
        ax.plot(*H.to_image(line).T, color="tab:cyan", lw=0.6, alpha=0.8)
    pq, inliers = corners.image_pq, fit.inliers
    # The residuals, magnified to be seen: a lens's bend shows as a radial pattern.
    residuals = fit.residuals_px[inliers]
    gain = _residual_gain(residuals, min(corners.image_shape[:2]))
    ax.quiver(*pq[inliers].T, *(gain * residuals).T, angles="xy", scale_units="xy", scale=1.0,
              color="orange", width=0.002, label=f"residuals x {gain:g}")
    ax.plot(*pq[inliers].T, "o", ms=3, color="lime", label=f"corners used ({inliers.sum()})")
    if (~inliers).any():
        ax.plot(*pq[~inliers].T, "x", ms=6, color="red", label=f"set aside ({(~inliers).sum()})")
    step = label_every or max(1, int(np.ceil(len(pq) / 120)))
    for k in range(0, len(pq), step):
        ax.annotate(f"{ij[k, 0]},{ij[k, 1]}", pq[k], textcoords="offset points", xytext=(3, 3),
                    fontsize=6, color="yellow")
    origin = pq[(ij == 0).all(axis=1)]
    if len(origin):
        ax.plot(*origin[0], "s", ms=7, mfc="none", mec="magenta", label="origin (0, 0)")
    height, width = corners.image_shape[:2]
    if _horizon_top(H, width) > -0.5 * height:  # only a horizon near the photo is worth a line
        draw_horizon(ax, H, (-0.5, width - 0.5))
    ax.set_xlim(-0.5, width - 0.5)
    ax.set_ylim(height - 0.5, -0.5)
    ax.set_xlabel("p [px]")
    ax.set_ylabel("q [px]")
    ax.legend(loc="lower right", fontsize=7)
    ax.set_title(f"{len(pq)} corners ({corners.kind}), grid {calibration.grid}; "
                 f"labels: lattice index (i, j)", fontsize=9)
    fig.tight_layout()
    return fig


def _residual_gain(residuals: np.ndarray, size_px: float) -> float:
    """A round magnification (1, 2 or 5 times a power of ten) that draws the 90th
    percentile of the residuals (N, 2), px, about 4% of `size_px` long."""
    typical = float(np.percentile(np.linalg.norm(residuals, axis=1), 90)) if len(residuals) else 0.0
    if not typical > 0:
        return 1.0
    # (_scale_bar_length rounds a fifth of the span it is given.)
    return _scale_bar_length(5.0 * 0.04 * size_px / typical)


def _scale_bar_length(span: float) -> float:
    """A round length (1, 2 or 5 times a power of ten) near a fifth of `span`."""
    raw = span / 5.0
    base = 10 ** np.floor(np.log10(raw))
    return float(min((m * base for m in (1, 2, 5, 10)), key=lambda v: abs(v - raw)))


def plot_birdseye(top, per_pixel: float, extent, *, unit: str = "cm"):
    """The rectified top view (Calibration.birdseye) with floor axes and a scale bar."""
    x_min, x_max, y_min, y_max = extent
    fig, (ax,) = _figure(1, width=7.0, height=7.0)
    top = np.asarray(top)
    shown = top[:, :, 2::-1] if top.ndim == 3 else top
    # Top-view column u is floor y (decreasing to the right), row v floor x (decreasing down).
    ax.imshow(shown, cmap="gray" if top.ndim == 2 else None,
              extent=(y_max, y_max - top.shape[1] * per_pixel, x_max - top.shape[0] * per_pixel, x_max))
    length = _scale_bar_length(y_max - y_min)
    y0, x0 = y_max - 0.05 * (y_max - y_min), x_max - top.shape[0] * per_pixel + 0.05 * (x_max - x_min)
    ax.plot([y0, y0 - length], [x0, x0], color="white", lw=4, solid_capstyle="butt")
    ax.plot([y0, y0 - length], [x0, x0], color="black", lw=1.5, solid_capstyle="butt")
    ax.text(y0 - length / 2, x0 + 0.02 * (x_max - x_min), f"{length:g} {unit}", ha="center",
            va="bottom", fontsize=9, color="black",
            bbox=dict(facecolor="white", alpha=0.7, edgecolor="none", pad=1))
    ax.set_xlabel(f"y [{unit}] (left is positive)")
    ax.set_ylabel(f"x [{unit}] (forward)")
    ax.set_title(f"top view, {per_pixel:.3g} {unit} per pixel", fontsize=10)
    fig.tight_layout()
    return fig
