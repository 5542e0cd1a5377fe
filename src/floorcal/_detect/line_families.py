"""Lattice hypotheses from line families: LSD segments vote for two vanishing points;
each family's lines get a periodic fit and a one-dimensional projective line map.
"""

from __future__ import annotations

import copy
import functools
from dataclasses import dataclass

import numpy as np

from . import MIN_LINES
from .image import _first_level_of
from .lattice_map import _apply, _cell_px, _fit_homography, _jacobian
from .seeds import _SEED_IJ

# A floor lattice is two families of equally spaced lines, each family meeting at a
# vanishing point (at infinity when the lines are parallel in the image). Line segments
# (cv2's LSD) vote for the two points; mapping the line through both (the lattice's
# horizon) to infinity leaves the image an affine view of the floor, where the lines of
# each family are parallel and equally spaced: a periodic fit of their positions gives the
# spacing and phase, and a one-dimensional projective map (the cross-ratio of equally
# spaced lines, floorcal.LineMap) absorbs what the estimated horizon is off by. The
# lattice hypotheses then name the nodes to verify as seeds: every node at once, not
# only those where corner candidates happen to cluster.

# Segments shorter than this (px of the level they are found at) give no direction.
_MIN_SEGMENT_PX = 6.0
# A segment points at a vanishing point when the angle between them is under 1 degree,
# or under 1.5 px over its length (short segments), and is an inlier within twice that.
_VP_TOL_DEG = 1.0
_VP_TOL_PX = 1.5
_VP_SAMPLES = 200
# At most this many segments (the longest) take part.
_MAX_SEGMENTS = 400
_VP_COUNT = 3
# A pair of families' vanishing points is re-estimated, at most this many times, from
# their segments on the floor's side of the horizon through them.
_HORIZON_ROUNDS = 2
# The two lattice families must cross at 15 degrees or more at the image centre.
_MIN_FAMILY_ANGLE_DEG = 15.0
# Segments of a family closer than this (px, across the lines) are one line: the two
# edges of a grout line, or of a parquet's seam in the orientation field.
_MERGE_LINES_PX = 4.0
# A line lies on a lattice hypothesis within this (px), plus a fraction of the period for
# the error of the estimated horizon (which makes the periods drift slowly).
_PERIOD_TOL_PX = 2.0
_PERIOD_SLACK = 0.06
# Once the line map is fitted, lines are on it within _PERIOD_TOL_PX and this fraction of
# a period (a grout line's two edges either side of its centre).
_LINE_MAP_SLACK = 0.03
# Periods are tried from the differences of the positions of the strongest lines, over
# 1 to 3 cells; the phases at the strongest lines.
_PERIOD_LINES = 16
_PERIOD_PHASES = 8
_PERIOD_MAX_CELLS = 3
# Cells narrower than this (px) do not count as support: seeds need room.
_MIN_SUPPORT_CELL_PX = 8.0
# Nodes tried as the centre of a seed, per hypothesis (of the best periods, of an
# alternative period).
_SEED_CENTRES = 4
_SEED_CENTRES_ALTERNATIVE = 2
# The smallest cell of a seed, level-0 px.
_MIN_SEED_CELL_PX = 12.0


@dataclass
class _Hypothesis:
    score: float  # weight (segment px) of the lines on it, penalized for gaps
    kind: str  # the feature whose segments made it ("gray" or "orientation")
    lattice: tuple  # _lattice_homography's arguments: its H and nodes, made when asked for
    alternative: bool = False  # made with a family's second-best period

    # The homography is a least-squares fit over every node in the frame (a tenth of a
    # tile image's detection for all hypotheses), and at most _MAX_HYPOTHESES are tried.
    @functools.cached_property
    def _made(self):
        return _lattice_homography(*self.lattice)

    @property
    def H(self) -> np.ndarray:
        """(3, 3) lattice -> level-0 px, or None if degenerate."""
        return self._made[0]

    @property
    def nodes(self) -> np.ndarray:
        """(K, 2) lattice nodes ranked as seed centres, best first (None if degenerate)."""
        return self._made[1]


class _Hypotheses:
    """Lattice hypotheses, best first, of those with seed centres (in the frame, with a
    homography): a hypothesis's lattice is made when the list reaches it (a slice
    [:k], iteration, or truth), and `examined` counts those made so far. `on_lattice`, if
    given, makes the hypotheses of the same families whose vanishing points are refined on
    their lattice lines (on_lattice_hypotheses)."""

    def __init__(self, ranked: list, on_lattice=None):
        self._pending = list(ranked)
        self._kept: list = []
        self.examined = 0
        self._on_lattice = on_lattice

    def on_lattice_hypotheses(self) -> _Hypotheses:
        """The hypotheses of the same families with their vanishing points refined on
        their lattice lines (_on_lattice_hypotheses; none for a kind not in
        _ON_LATTICE_VP_KINDS)."""
        return self._on_lattice() if self._on_lattice is not None else _Hypotheses([])

    def _reach(self, k: float) -> None:
        while len(self._kept) < k and self._pending:
            hyp = self._pending.pop(0)
            self.examined += 1
            if hyp.H is not None and len(hyp.nodes):
                self._kept.append(hyp)

    def __getitem__(self, k):
        self._reach(np.inf if not isinstance(k, slice) or k.stop is None else k.stop)
        return self._kept[k]

    def __iter__(self):
        i = 0
        while True:
            self._reach(i + 1)
            if i >= len(self._kept):
                return
            yield self._kept[i]
            i += 1

    def __bool__(self) -> bool:
        self._reach(1)
        return bool(self._kept)


def _segments(image: np.ndarray, scale: float) -> np.ndarray:
    """LSD segments (N, 4) of a float image, as level-0 px (x0, y0, x1, y1).

    The image is stretched to 8 bits between its 0.5 and 99.5 percentiles (LSD's gradient
    thresholds are in gray levels); `scale` is the level's pixel size in level-0 px."""
    import cv2

    lo, hi = np.percentile(image, [0.5, 99.5])
    u8 = np.clip((image - lo) * (255.0 / max(hi - lo, 1e-12)), 0, 255).astype(np.uint8)
    found = cv2.createLineSegmentDetector(cv2.LSD_REFINE_NONE).detect(u8)[0]
    if found is None:
        return np.zeros((0, 4))
    seg = found.reshape(-1, 4).astype(float)
    length = np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])
    order = np.argsort(-length)[:_MAX_SEGMENTS]
    return seg[order[length[order] >= _MIN_SEGMENT_PX]] * scale


def _vp_angle(v: np.ndarray, mid: np.ndarray, d: np.ndarray) -> np.ndarray:
    """(K, N) sine of the angle between segments (midpoints mid, unit directions d, both
    (N, 2) normalized image coordinates) and the directions to points v (K, 3), homogeneous."""
    # (On the two coordinates of u = v[:2] - mid v[2] apart, in place: the same
    # arithmetic as on (K, N, 2) arrays and their norm, three times faster.)
    w = v[:, 2:3]
    u0 = v[:, 0:1] - mid[None, :, 0] * w
    u1 = v[:, 1:2] - mid[None, :, 1] * w
    cross = u0 * d[None, :, 1]
    cross -= u1 * d[None, :, 0]
    np.abs(cross, out=cross)
    u0 *= u0
    u1 *= u1
    u0 += u1
    np.sqrt(u0, out=u0)
    np.maximum(u0, 1e-300, out=u0)
    cross /= u0
    return cross


def _line_hypotheses(seg: np.ndarray, shape, kind: str, rng) -> _Hypotheses:
    """Lattice hypotheses from segments (N, 4) in an image of `shape`, best first."""
    hgt, wid = shape[:2]
    centre = np.array([(wid - 1) / 2.0, (hgt - 1) / 2.0])
    f = max(wid, hgt) / 2.0
    if len(seg) < 8:
        return _Hypotheses([])
    # Normalized coordinates (centre at 0, about +-1 over the image): the homogeneous
    # lines and points below stay well scaled, vanishing points at infinity included.
    a = np.column_stack([(seg[:, :2] - centre) / f, np.ones(len(seg))])
    b = np.column_stack([(seg[:, 2:] - centre) / f, np.ones(len(seg))])
    lines = np.cross(a, b)
    lines /= np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
    mid = 0.5 * (a[:, :2] + b[:, :2])
    d = b[:, :2] - a[:, :2]
    length_px = np.linalg.norm(d, axis=1) * f
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    tol = np.maximum(np.sin(np.radians(_VP_TOL_DEG)), _VP_TOL_PX / length_px)
    # Vanishing points (_vanishing_points), and the lattices of each pair. For the gray
    # image, twice: plain, and refined robustly (on the same random draws); the lattices
    # of both are tried, best first.
    robust_rng = copy.deepcopy(rng)
    cauchy_px = _VP_CAUCHY_PX * 2.0 ** _first_level_of(shape)
    out = []
    pairs = []
    for robust in ((False, True) if kind in _ROBUST_VP_KINDS else (False,)):
        points = _vanishing_points(lines, mid, d, length_px, tol, f, robust_rng if robust else rng,
                                   cauchy_px if robust else None)
        for ka in range(len(points)):
            for kb in range(ka + 1, len(points)):
                out.extend(_lattice_from_families(points[ka], points[kb], lines, mid, length_px, f, centre, shape,
                                                  kind, cauchy_px=cauchy_px if robust else None,
                                                  families=pairs if kind in _ON_LATTICE_VP_KINDS else None))
    # The best periods first: the alternatives only where those fail. (A stable sort:
    # the order among those with seed centres, which _Hypotheses keeps, is theirs.)
    out.sort(key=lambda h: (h.alternative, -h.score))
    on_lattice = None
    if kind in _ON_LATTICE_VP_KINDS:
        def on_lattice():
            return _on_lattice_hypotheses(pairs, lines, mid, length_px, f, centre, shape, kind)
    # A hypothesis without seed centres would only take a place among those tried.
    return _Hypotheses(out, on_lattice)


def _vanishing_points(lines, mid, d, length_px, tol, f, rng, cauchy_px=None) -> list:
    """Up to _VP_COUNT vanishing points of segments (lines (N, 3), midpoints (N, 2),
    unit directions (N, 2), normalized; lengths (N,) px; tolerances (N,), sines): a list
    of (point (3,), inlier mask (N,)). RANSAC over pairs of segments drawn by length,
    then the least-squares point of the inliers' lines (with `cauchy_px`, refined by
    _robust_vanishing_point at that scale); the inliers leave, the next is sought."""
    alive = np.ones(len(lines), bool)
    points = []
    for _ in range(_VP_COUNT):
        idx = np.flatnonzero(alive)
        if len(idx) < 4:
            break
        p = length_px[idx] / length_px[idx].sum()
        pairs = rng.choice(idx, (_VP_SAMPLES, 2), p=p)
        v = np.cross(lines[pairs[:, 0]], lines[pairs[:, 1]])
        norm = np.linalg.norm(v, axis=1)
        good = (pairs[:, 0] != pairs[:, 1]) & (norm > 1e-12)
        if not good.any():
            break
        v = v[good] / norm[good, None]
        score = ((_vp_angle(v, mid[idx], d[idx]) < tol[idx]) * length_px[idx]).sum(axis=1)
        best = v[np.argmax(score)]
        for _ in range(3):
            inl = alive & (_vp_angle(best[None], mid, d)[0] < 2.0 * tol)
            if inl.sum() < 2:
                break
            best = _meeting_point(lines[inl], length_px[inl])
        if cauchy_px is not None:
            inl = alive & (_vp_angle(best[None], mid, d)[0] < 2.0 * tol)
            if inl.sum() >= 2:
                best = _robust_vanishing_point(best, lines[inl], mid[inl], length_px[inl], f, cauchy_px)
        inl = alive & (_vp_angle(best[None], mid, d)[0] < 2.0 * tol)
        if inl.sum() < 4:
            break
        points.append((best, inl))
        alive &= ~inl
    return points


def _meeting_point(lines: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """The point (3,), homogeneous, unit norm, nearest to the lines (N, 3) in the
    weighted least-squares sense: a family's vanishing point."""
    return np.linalg.eigh((lines * weights[:, None]).T @ lines)[1][:, 0]


# A family's robust vanishing point (_robust_vanishing_point) weighs each segment by
# Cauchy's function of its endpoints' distance from the lines through the point, at
# _VP_CAUCHY_PX (px of the level the segments are found at, _first_level_of), over
# _VP_ROUNDS rounds. On the suites' tile renders it puts the lines through the
# vanishing points within 0.1-0.4 degrees where the plain point is degrees off (a rug's
# border, the reflections of ceiling lights, both along a family for a while); on
# parquet's orientation image it finds fewer corners (05-parquet-moderate of seed 0:
# 570 -> 333), so the gray image alone gets it.
_VP_CAUCHY_PX = 1.0
_VP_ROUNDS = 20
_ROBUST_VP_KINDS = ("gray",)


def _robust_vanishing_point(v, lines, mid, length_px, f, cauchy_px) -> np.ndarray:
    """The vanishing point v (3,) (homogeneous, normalized coordinates) refined from its
    segments (lines (N, 3), midpoints (N, 2) normalized, lengths (N,) px), robustly.

    A segment of length L whose line passes at distance e (normalized) from v, at
    distance D from its midpoint, has its endpoints at about e L / (2 D) from the line
    through its midpoint and v: the least-squares point of the segments' lines weighted
    by (L / 2 D)^2 minimizes those endpoint distances (the plain least-squares point
    weights far segments by D^2 more: a floor's far lines, short and many, are not
    heard). Segments of other things along the family for a while (a rug's border, a
    reflection, furniture) are down-weighted by Cauchy's function of their endpoint
    distance (px) at `cauchy_px`.
    """
    half = 0.5 * length_px / f
    for _ in range(_VP_ROUNDS):
        dist = np.maximum(np.linalg.norm(v[None, :2] - mid * v[2], axis=1), 1e-9)
        r_px = np.abs(lines @ v) * half / dist * f
        w = length_px / (1.0 + (r_px / cauchy_px) ** 2) * (half / dist) ** 2
        new = _meeting_point(lines, w)
        v = new if new @ v >= 0 else -new
    return v


def _family_direction(v: np.ndarray) -> np.ndarray:
    """Direction (2,) of the lines through vanishing point v near the image centre."""
    return v[:2] if abs(v[2]) < 1e-12 else v[:2] * np.sign(v[2])


def _lattice_from_families(fa, fb, lines, mid, length_px, f, centre, shape, kind, cauchy_px=None,
                           families=None) -> list:
    """The lattice hypotheses of two families of segments (vanishing point, inlier
    mask; of all segments' lines (N, 3), midpoints (N, 2), lengths (N,)): one per pair
    of the families' periodic fits (the best two periods of each), each lattice made
    when asked for (its H None if degenerate). Given `families` (a list), the two
    families' (point, inlier mask) pairs, horizon and fits are appended to it
    (_on_lattice_hypotheses starts from them)."""
    (va, ia), (vb, ib) = fa, fb
    for rounds in range(_HORIZON_ROUNDS + 1):
        da, db = _family_direction(va), _family_direction(vb)
        cos = abs(da @ db) / max(np.linalg.norm(da) * np.linalg.norm(db), 1e-300)
        if cos > np.cos(np.radians(_MIN_FAMILY_ANGLE_DEG)):
            return []
        h = np.cross(va, vb)
        # The floor is on the side of the horizon where its segments are.
        side = np.sign(((mid @ h[:2] + h[2]) * length_px).sum())
        h = h * side / np.linalg.norm(h)
        floor = mid @ h[:2] + h[2] > 0
        if rounds == _HORIZON_ROUNDS or (floor[ia].all() and floor[ib].all()):
            break
        # The vanishing points again from the segments on the floor's side of this
        # horizon: a ceiling's lights or a wall beyond it, nearly parallel to a family
        # but not of it, move a far vanishing point across infinity and turn the
        # horizon by degrees (56-tiles-hard of the suite of seed 1: 4 degrees).
        if (ia & floor).sum() < 4 or (ib & floor).sum() < 4:
            break
        if cauchy_px is not None:
            va = _robust_vanishing_point(va, lines[ia & floor], mid[ia & floor], length_px[ia & floor], f, cauchy_px)
            vb = _robust_vanishing_point(vb, lines[ib & floor], mid[ib & floor], length_px[ib & floor], f, cauchy_px)
        else:
            va = _meeting_point(lines[ia & floor], length_px[ia & floor])
            vb = _meeting_point(lines[ib & floor], length_px[ib & floor])
    fits = [_family_fit(v, h, mid[inl], length_px[inl], f) for v, inl in ((va, ia), (vb, ib))]
    if families is not None:
        families.append(((va, ia), (vb, ib), h, fits))
    return [_Hypothesis(min(a[3], b[3]), kind, (h, (a, b), f, centre, shape), alternative=ka + kb > 0)
            for ka, a in enumerate(fits[0]) for kb, b in enumerate(fits[1])]


# Vanishing points refined on their lattice lines (_on_lattice_point), for the
# orientation image's hypotheses, tried last (_find_lattice): its segments include the
# grain's and the blocks' noise where the cells are small or a rug's texture is, which
# pull the least-squares point by degrees (seed 1's 05-parquet-moderate: 2.0 degrees at
# the floor's points, and its family's lines are best fitted by twice their period,
# refused; 0.4 degrees off already tips its fit to twice the period); once the periodic
# fit names each segment's line, the equal spacing holds the point against segments
# between the lines (there 1.7 degrees, and the fits made again propose the floor's
# period: 81 % found). In place of the first
# points, the refinement from a wrong period loses more than it finds (seed 0's
# 05-parquet-moderate 95.7 -> 1.8 %, 4 wrong), hence last.
_ON_LATTICE_VP_KINDS = ("orientation",)
# Only the first pair of families (of the two strongest points, where they cross) is
# refined: a refused image pays for its fits (seed 1's 05- and 17-parquet-moderate were
# found on theirs).
_ON_LATTICE_PAIRS = 1


def _on_lattice_point(v, h, line_map, lines, mid, length_px, f):
    """Vanishing point v (3,) (homogeneous, normalized coordinates) of a family refined on
    its lattice lines: the segments (lines (N, 3), midpoints (N, 2) normalized, lengths
    (N,) px) on the line map (a1, c1, a) of the affine view of horizon h are named their
    line k, and the lines l_k = A + k B (the image of equally spaced lines: a pencil
    through A x B, linear in k) are fitted to their endpoints in the least-squares sense
    (weighted by length). None where fewer than MIN_LINES lines have segments."""
    a1, c1, a = line_map
    n = np.array([-v[1], v[0]])
    n /= max(np.linalg.norm(n), 1e-300)
    w = mid @ h[:2] + h[2]
    floor = w > 0
    nm = mid @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        u = nm / w
        k = np.round((u - c1) / (a1 - a * u))
        pred = (a1 * k + c1) / (a * k + 1.0)
        # u per px at each segment, as in _family_fit.
        per_px = np.linalg.norm(n[None] / w[:, None] - nm[:, None] * h[None, :2] / w[:, None] ** 2, axis=1) / f
        on = (floor & np.isfinite(pred) & (a * k + 1.0 > 0.2)
              & (np.abs(pred - u) < _PERIOD_TOL_PX * per_px + _LINE_MAP_SLACK * abs(a1)))
    if len(np.unique(k[on])) < MIN_LINES:
        return None
    along = np.column_stack([lines[on, 1], -lines[on, 0]]) * (0.5 * length_px[on] / f)[:, None]
    rows = []
    for end in (mid[on] + along, mid[on] - along):
        p = np.column_stack([end, np.ones(len(end))])
        rows.append(np.column_stack([p, k[on, None] * p]) * np.sqrt(length_px[on])[:, None])
    AB = np.linalg.svd(np.vstack(rows), full_matrices=False)[2][-1]
    out = np.cross(AB[:3], AB[3:])
    norm = np.linalg.norm(out)
    if not np.isfinite(norm) or norm < 1e-12:
        return None
    out /= norm
    return out if out @ v >= 0 else -out


def _on_lattice_hypotheses(families, lines, mid, length_px, f, centre, shape, kind) -> _Hypotheses:
    """The lattice hypotheses of `families` (as _lattice_from_families appends them: two
    (vanishing point, inlier mask), the horizon, the fits) with the points refined on the
    lines of their best fits (_on_lattice_point) and the fits made again, best first;
    only the pairs of periods that no pair of the first fits had (those were
    hypotheses already); of the first _ON_LATTICE_PAIRS families."""
    out = []
    for (va, ia), (vb, ib), h, fits in families[:_ON_LATTICE_PAIRS]:
        if not (fits[0] and fits[1]):
            continue
        va, vb = (_on_lattice_point(v, h, fit[0][0], lines[inl], mid[inl], length_px[inl], f)
                  for v, inl, fit in ((va, ia, fits[0]), (vb, ib, fits[1])))
        if va is None or vb is None:
            continue
        h = np.cross(va, vb)
        h = h * np.sign(((mid @ h[:2] + h[2]) * length_px).sum()) / np.linalg.norm(h)
        new = [_family_fit(v, h, mid[inl], length_px[inl], f) for v, inl in ((va, ia), (vb, ib))]

        def known(a, b):
            return any(abs(a[0][0] - x[0][0]) <= _PERIOD_DISTINCT * abs(x[0][0])
                       and abs(b[0][0] - y[0][0]) <= _PERIOD_DISTINCT * abs(y[0][0]) for x in fits[0] for y in fits[1])
        out.extend(_Hypothesis(min(a[3], b[3]), kind, (h, (a, b), f, centre, shape), alternative=ka + kb > 0)
                   for ka, a in enumerate(new[0]) for kb, b in enumerate(new[1]) if not known(a, b))
    out.sort(key=lambda h: (h.alternative, -h.score))
    return _Hypotheses(out)


def _family_fit(v, h, mid, length_px, f) -> list:
    """Spacings of one family in the affine view, best first: a list of (line map
    (a1, c1, a), normal (2,), inlier lines as (index k, u) rows, score), one per period of
    _periodic_fit that gives a line map (none, if none does).

    The family's lines through v map to parallel lines u = n . x' = const in the affine
    view x' = x / (h . x); their positions are u_k = (a1 k + c1) / (a k + 1).
    """
    n = np.array([-v[1], v[0]])
    n /= max(np.linalg.norm(n), 1e-300)
    w = mid @ h[:2] + h[2]
    # Segments beyond the horizon (a ceiling's lights and beams, which share the floor's
    # vanishing points) are not on the floor.
    floor = w > 0
    mid, length_px, w = mid[floor], length_px[floor], w[floor]
    nm = mid @ n
    u = nm / w
    # u per px at each segment: the gradient of u over the normalized coordinates, / f.
    grad = n[None] / w[:, None] - nm[:, None] * h[None, :2] / w[:, None] ** 2
    per_px = np.linalg.norm(grad, axis=1) / f
    # Lines: segments within _MERGE_LINES_PX across the family are one.
    order = np.argsort(u)
    U, W, S = [], [], []
    # (On Python floats: the same arithmetic, without numpy's per-element cost.)
    for uk, wk, sk in zip(u[order].tolist(), length_px[order].tolist(), per_px[order].tolist()):
        if U and uk - U[-1][-1] < _MERGE_LINES_PX * max(sk, S[-1]):
            U[-1].append(uk)
            W[-1].append(wk)
            S[-1] = min(S[-1], sk)
        else:
            U.append([uk])
            W.append([wk])
            S.append(sk)
    if len(U) < MIN_LINES:
        return []
    W_lines = [_float_sum(y) for y in W]
    U = np.array([_float_sum([a * b for a, b in zip(x, y)]) / w for x, y, w in zip(U, W, W_lines)])
    W = np.array(W_lines)
    S = np.array(S)
    out = []
    for T, phase, score in _periodic_fit(U, W, S):
        fit = _line_map_fit(U, W, S, T, phase)
        if fit is not None:
            out.append((fit[0], n, fit[1], score))
    return out


def _float_sum(values: list) -> float:
    """The sum of Python floats as numpy sums them (np.sum, np.average): in order, from
    0, for up to 7 values (numpy's pairwise summation adds 8 or more in another order;
    those go to numpy). A line's segments are a few: numpy's per-call cost was a tenth
    of _line_hypotheses'."""
    if len(values) >= 8:
        return float(np.sum(values))
    total = 0.0
    for v in values:
        total += v
    return total


# The periodic fits kept per family: the best, and the best whose period differs from it
# by more than _PERIOD_DISTINCT (a parquet's plank seams, or lines inside its blocks, can
# make a wrong period score best).
_PERIODS = 2
_PERIOD_DISTINCT = 0.1


def _periodic_fit(U, W, S) -> list:
    """The best _PERIODS (period, phase, score) of line positions U (L,) with weights W
    and u-per-px S, with periods _PERIOD_DISTINCT apart, best first (maybe none).

    A line is on (T, phase) when within _PERIOD_TOL_PX (+ _PERIOD_SLACK of T) of a
    multiple and the cells there are at least _MIN_SUPPORT_CELL_PX wide. The score is the
    weight on it times the square of the share of the lines it predicts (between its
    first and last supported ones) that are there: half the period would find the same
    lines but predict twice as many.
    """
    top = U[np.argsort(-W)[:_PERIOD_LINES]]
    iu = np.triu_indices(len(top), 1)
    diff = np.abs(top[:, None] - top[None, :])[iu]
    T = np.concatenate([diff / k for k in range(1, _PERIOD_MAX_CELLS + 1)])
    T = T[T > 0]
    if len(T) == 0:
        return []
    phases = top[:_PERIOD_PHASES]
    Tc = T[:, None, None]
    z = (U[None, None, :] - phases[None, :, None]) / Tc
    k = np.round(z)
    # r = |z - k| T, in place (the same arithmetic; the (T, P, L) temporaries cost).
    r = np.subtract(z, k, out=z)
    np.abs(r, out=r)
    r *= Tc
    on = r < _PERIOD_TOL_PX * S + _PERIOD_SLACK * Tc
    on &= Tc / S >= _MIN_SUPPORT_CELL_PX
    total = (on * W).sum(axis=2)
    big = 1e12
    # The lines' k rise with U (sorted, _family_fit; T > 0): the distinct k of those on
    # are the ones that differ from the last on before them (no sort needed), and the
    # smallest k on is the first's.
    last = np.where(on, k, -big)
    for i in range(1, last.shape[2]):
        # (np.maximum.accumulate along the lines, column by column: three times faster
        # on these short rows.)
        np.maximum(last[..., i], last[..., i - 1], out=last[..., i])
    distinct = on[..., 0] + (on[..., 1:] & (k[..., 1:] != last[..., :-1])).sum(axis=2)
    first_on = np.take_along_axis(k, np.argmax(on, axis=2)[..., None], axis=2)[..., 0]
    # (Where no line is on, distinct is 0 and the score below 0 whatever the span.)
    span = last[..., -1] - first_on + 1
    score = np.where(distinct >= MIN_LINES, total * (distinct / np.maximum(span, 1)) ** 2, 0.0)
    best = score.max(axis=1)
    phase = phases[np.argmax(score, axis=1)]
    out = []
    for a in np.argsort(-best):
        if best[a] <= 0 or len(out) == _PERIODS:
            break
        if all(abs(T[a] - t) > _PERIOD_DISTINCT * t for t, _, _ in out):
            out.append((float(T[a]), float(phase[a]), float(best[a])))
    return out


def _line_map_fit(U, W, S, T, phase):
    """The line map u_k = (a1 k + c1) / (a k + 1) through the lines on (T, phase):
    ((a1, c1, a), (K, 2) rows of (k, u) of the lattice lines seen), or None.

    The lines near each k (the two edges of a grout line, a seam's two sides) are merged
    into their weighted mean before the fit; lines are on the map within _PERIOD_TOL_PX
    plus _LINE_MAP_SLACK of a period."""
    a1, c1, a = T, phase, 0.0
    k = np.round((U - phase) / T)
    # Lines where the cells are narrower than _MIN_SUPPORT_CELL_PX (near the horizon,
    # where a small error of u is many cells) do not count, as in _periodic_fit.
    support = T / S >= _MIN_SUPPORT_CELL_PX
    on = (np.abs(U - phase - k * T) < _PERIOD_TOL_PX * S + _PERIOD_SLACK * T) & support
    rows = None
    for _ in range(4):
        # The lines on each k, in their order (a stable sort of the k of those on).
        sel = np.flatnonzero(on)
        sel = sel[np.argsort(k[sel], kind="stable")]
        ks, starts = np.unique(k[sel], return_index=True)
        if len(ks) < MIN_LINES:
            return None
        # Per k (reduceat over the runs of sel): the weighted mean position, the
        # weight, the finest u per px.
        Wk = np.add.reduceat(W[sel], starts)
        Uk = np.add.reduceat(U[sel] * W[sel], starts) / Wk
        Sk = np.minimum.reduceat(S[sel], starts)
        rows = np.column_stack([ks, Uk])
        # Linear in (a1, c1, a): u (a k + 1) = a1 k + c1, weighted by length / px size.
        w = np.sqrt(Wk) / Sk
        A = np.column_stack([ks, np.ones_like(ks), -ks * Uk]) * w[:, None]
        sol = np.linalg.lstsq(A, Uk * w, rcond=None)[0]
        if not np.isfinite(sol).all() or np.any(sol[2] * ks + 1.0 <= 0.2):
            break
        a1, c1, a = sol
        used_k, used_on = k, on
        with np.errstate(divide="ignore", invalid="ignore"):
            k = np.round((U - c1) / (a1 - a * U))
            pred = (a1 * k + c1) / (a * k + 1.0)
            on = (np.isfinite(pred) & (a * k + 1.0 > 0.2) & support
                  & (np.abs(pred - U) < _PERIOD_TOL_PX * S + _LINE_MAP_SLACK * abs(a1)))
        if np.array_equal(on, used_on) and k[on].tobytes() == used_k[on].tobytes():
            # The same lines on the same k (to the bit, signed zeros too): the next
            # rounds would fit the same map again.
            break
    if rows is None or len(rows) < MIN_LINES or np.ptp(rows[:, 0]) > 400:
        return None
    return (a1, c1, a), rows


def _lattice_homography(h, fits, f, centre, shape):
    """The homography lattice -> level-0 px through the intersections of the two fitted
    families, and the lattice nodes ranked as seed centres; (None, None) if degenerate."""
    (ma, na, la, _), (mb, nb, lb, _) = fits
    ka = np.arange(la[:, 0].min(), la[:, 0].max() + 1)
    kb = np.arange(lb[:, 0].min(), lb[:, 0].max() + 1)
    I, J = (g.ravel() for g in np.meshgrid(ka, kb, indexing="ij"))
    ua = (ma[0] * I + ma[1]) / (ma[2] * I + 1.0)
    ub = (mb[0] * J + mb[1]) / (mb[2] * J + 1.0)
    N = np.array([na, nb])
    if abs(np.linalg.det(N)) < 1e-9:
        return None, None
    xa = np.column_stack([ua, ub]) @ np.linalg.inv(N).T  # affine view
    # Back from the affine view: x = h2 x' / (1 - h01 . x').
    den = 1.0 - xa @ h[:2]
    with np.errstate(divide="ignore", invalid="ignore"):
        px = h[2] * xa / den[:, None] * f + centre
    hgt, wid = shape[:2]
    inside = (np.isfinite(px).all(axis=1) & (den * h[2] > 0) & (px[:, 0] >= 0) & (px[:, 0] <= wid - 1)
              & (px[:, 1] >= 0) & (px[:, 1] <= hgt - 1))
    ij = np.column_stack([I, J])[inside]
    if len(np.unique(ij[:, 0])) < 2 or len(np.unique(ij[:, 1])) < 2:
        return None, None
    H = _fit_homography(ij, px[inside])
    if not np.isfinite(H).all() or abs(np.linalg.det(H[:2, :2])) < 1e-12 * np.abs(H).max() ** 2:
        return None, None
    # Seed centres: nodes whose 3 x 3 lies in the frame with cells of _MIN_SEED_CELL_PX,
    # ranked by how many of the 6 lines through the 3 x 3 were seen, then by cell size.
    seen_a = np.isin(ij[:, 0:1] + np.array([-1, 0, 1]), la[:, 0]).sum(axis=1)
    seen_b = np.isin(ij[:, 1:2] + np.array([-1, 0, 1]), lb[:, 0]).sum(axis=1)
    nb9 = (ij[:, None, :] + _SEED_IJ[None].astype(int)).reshape(-1, 2)
    p9 = _apply(H, nb9).reshape(-1, 9, 2)
    cell = _cell_px(_jacobian(H, ij))
    fits_frame = ((p9[..., 0] >= 0) & (p9[..., 0] <= wid - 1) & (p9[..., 1] >= 0)
                  & (p9[..., 1] <= hgt - 1)).all(axis=1) & (cell >= _MIN_SEED_CELL_PX)
    order = np.lexsort((-cell, -(seen_a + seen_b)))
    order = order[fits_frame[order]]
    return H, ij[order]
