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
