"""Vanishing points of the line hypotheses (floorcal._detect.line_families) on
synthetic segments and on a held-out render with exact ground truth (the held-out
scenes they let the detector find are in test_corners.py)."""

import numpy as np

from floorcal._detect import line_families as LF
from floorcal._detect.image import _first_level, _load_gray, _noise_sigma, _Pyramid
from floorcal.synthetic import render, scene_suite

CENTRE = np.array([319.5, 239.5])
F = 320.0  # half the larger side of a 640 x 480 image, px


def _normalized(seg, centre=CENTRE, f=F):
    """Lines (N, 3), midpoints (N, 2), unit directions (N, 2) (normalized coordinates)
    and lengths (N,) px of segments (N, 4) px, as _line_hypotheses makes them."""
    a = np.column_stack([(seg[:, :2] - centre) / f, np.ones(len(seg))])
    b = np.column_stack([(seg[:, 2:] - centre) / f, np.ones(len(seg))])
    lines = np.cross(a, b)
    lines /= np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
    d = b[:, :2] - a[:, :2]
    length_px = np.linalg.norm(d, axis=1) * f
    return lines, 0.5 * (a[:, :2] + b[:, :2]), d / length_px[:, None] * f, length_px


def _render_segments(seed, name):
    """The render of suite scene `name` (seed `seed`), its gray image's LSD segments
    (N, 4) px as detect_grid finds them, and its shape."""
    r = render(**dict(scene_suite(60, seed=seed))[name])
    gray, shape, _ = _load_gray(r.image)
    pyr = _Pyramid(gray, _noise_sigma(gray))
    first = _first_level(pyr)
    return r, LF._segments(pyr.level(first), 2.0**first), shape


def _vp_px(v, centre=CENTRE, f=F):
    return v[:2] / v[2] * f + centre


def test_robust_vanishing_point_discounts_segments_off_the_family():
    rng = np.random.default_rng(3)
    true_vp = np.array([900.0, -700.0])  # px, finite
    # 60 segments of the family (0.3 px endpoint noise) and 15 as long pointing 8 degrees
    # off it (a rug's border, a reflection): their ends are 2-3 px off the lines through
    # the point, ten times the noise.
    mids = rng.uniform([50, 250], [600, 470], (75, 2))
    direction = true_vp - mids
    angle = np.arctan2(direction[:, 1], direction[:, 0])
    angle[60:] += np.radians(8.0)
    length = rng.uniform(20, 40, 75)
    d = np.column_stack([np.cos(angle), np.sin(angle)]) * length[:, None] / 2
    seg = np.column_stack([mids - d, mids + d]) + rng.normal(0.0, 0.3, (75, 4))
    lines, mid, _, length_px = _normalized(seg)
    plain = LF._meeting_point(lines, length_px)
    robust = LF._robust_vanishing_point(plain, lines, mid, length_px, F, LF._VP_CAUCHY_PX)
    err_plain = np.linalg.norm(_vp_px(plain) - true_vp)
    err_robust = np.linalg.norm(_vp_px(robust) - true_vp)
    # Measured: 44 px and 14 px (the point is 300-1200 px from the segments, whose
    # 0.3 px noise alone moves it by about 10 px).
    assert err_plain > 20.0
    assert err_robust < 0.5 * err_plain


def _max_angle_deg(v, t, f=F):
    """Largest angle (degrees) between the lines to vanishing points v and t (3,),
    normalized, from points over a 640 x 480 image."""
    P = np.stack(np.meshgrid(np.linspace(-1, 1, 9), np.linspace(-0.75, 0.75, 7)), -1).reshape(-1, 2)

    def dirs(v):
        u = v[None, :2] - P * v[2]
        return u / np.linalg.norm(u, axis=1, keepdims=True)

    return float(np.degrees(np.arccos(np.clip(np.abs(np.sum(dirs(v) * dirs(t), axis=1)), 0, 1))).max())


def test_robust_vanishing_points_of_a_held_out_render():
    # 56-tiles-hard of the suite of seed 2: reflections of the ceiling lights and a
    # rug's border lie along the grout lines for a while; the plain least-squares points
    # put the lines through them 5.7 and 2.7 degrees off, the robust ones 0.8 and 0.75.
    r, seg, _ = _render_segments(2, "56-tiles-hard")
    lines, mid, d, length_px = _normalized(seg)
    tol = np.maximum(np.sin(np.radians(LF._VP_TOL_DEG)), LF._VP_TOL_PX / length_px)
    Hm = r.floor_map.as_matrix()
    true = []
    for col in (0, 1):  # the lattice axes' vanishing points, normalized
        v = Hm[:, col]
        t = np.array([v[0] - CENTRE[0] * v[2], v[1] - CENTRE[1] * v[2], F * v[2]])
        true.append(t / np.linalg.norm(t))
    errors = {}
    for cauchy_px in (None, LF._VP_CAUCHY_PX):
        points = LF._vanishing_points(lines, mid, d, length_px, tol, F, np.random.default_rng(0), cauchy_px)
        errors[cauchy_px] = [min(_max_angle_deg(v, t) for v, _ in points[:2]) for t in true]
    assert max(errors[None]) > 2.0
    assert max(errors[LF._VP_CAUCHY_PX]) < 1.0


def test_hypotheses_are_made_when_reached_in_the_order_of_all():
    # A tile render's gray line hypotheses: reaching the first makes only as many
    # lattices as it takes to find one with seed centres; the whole list, made lazily,
    # is the eager one (every lattice made, the degenerate and centreless left out,
    # best first), in the same order.
    _, seg, shape = _render_segments(0, "04-tiles-moderate")
    lazy = LF._line_hypotheses(seg, shape, "gray", np.random.default_rng(0))
    assert lazy[:1] and lazy._pending  # one found, others not yet made
    made_for_one = lazy.examined
    every = list(lazy)
    eager = LF._line_hypotheses(seg, shape, "gray", np.random.default_rng(0))._pending
    eager = [h for h in eager if h.H is not None and len(h.nodes)]
    assert made_for_one < lazy.examined and len(every) == len(eager) >= 2
    assert [h.score for h in every] == [h.score for h in eager]
    assert all(np.array_equal(a.H, b.H) and np.array_equal(a.nodes, b.nodes) for a, b in zip(every, eager))
    keys = [(h.alternative, -h.score) for h in every]
    assert keys == sorted(keys)


def test_vanishing_point_on_its_lattice_lines():
    # A family of 12 equally spaced floor lines seen in perspective, 4 segments each
    # (0.2 px endpoint noise), and 30 segments of clutter pointing near the vanishing
    # point but lying between the lattice lines (grain, a rug's texture): the
    # least-squares point of all is pulled off; named by the periodic fit, the segments
    # on the lattice lines alone hold the point, whose lines are equally spaced.
    rng = np.random.default_rng(5)
    Hf = np.array([[40.0, 8.0, 100.0], [3.0, -20.0, 460.0], [0.001, 0.02, 1.0]])  # floor cells -> px

    def to_px(xy):
        p = np.column_stack([xy, np.ones(len(xy))]) @ Hf.T
        return p[:, :2] / p[:, 2:]

    segs = []
    for k in range(12):
        for y0 in rng.uniform(0.0, 10.0, 4):
            segs.append(np.concatenate(to_px(np.array([[k, y0], [k, y0 + 0.6]]))))
    for _ in range(30):  # clutter: 0.25-0.4 cells off the lines, turned a little
        x0 = rng.integers(0, 11) + rng.uniform(0.25, 0.4)
        y0 = rng.uniform(0.0, 10.0)
        segs.append(np.concatenate(to_px(np.array([[x0, y0], [x0 + rng.uniform(-0.15, 0.15), y0 + 0.6]]))))
    seg = np.array(segs) + rng.normal(0.0, 0.2, (len(segs), 4))
    inside = (seg[:, [0, 2]] >= 0).all(axis=1) & (seg[:, [0, 2]] <= 639).all(axis=1) \
        & (seg[:, [1, 3]] >= 0).all(axis=1) & (seg[:, [1, 3]] <= 479).all(axis=1)
    seg = seg[inside]
    lines, mid, _, length_px = _normalized(seg)

    def normalized_point(v):
        t = np.array([v[0] - CENTRE[0] * v[2], v[1] - CENTRE[1] * v[2], F * v[2]])
        return t / np.linalg.norm(t)

    true = normalized_point(Hf[:, 1])
    h = np.cross(true, normalized_point(Hf[:, 0]))
    h = h * np.sign(((mid @ h[:2] + h[2]) * length_px).sum()) / np.linalg.norm(h)
    plain = LF._meeting_point(lines, length_px)
    plain = plain if plain @ true >= 0 else -plain
    fits = LF._family_fit(plain, h, mid, length_px, F)
    assert fits
    refined = LF._on_lattice_point(plain, h, fits[0][0], lines, mid, length_px, F)
    err_plain, err_refined = _max_angle_deg(plain, true), _max_angle_deg(refined, true)
    # Measured: 2.9 and 0.014 degrees.
    assert err_plain > 1.0
    assert err_refined < 0.2


def _periodic_fit_reference(U, W, S):
    """_periodic_fit as it was before its faster form: np.maximum.accumulate for the
    last line on, a concatenation for the one before, the minimum over those on."""
    top = U[np.argsort(-W)[:LF._PERIOD_LINES]]
    iu = np.triu_indices(len(top), 1)
    diff = np.abs(top[:, None] - top[None, :])[iu]
    T = np.concatenate([diff / k for k in range(1, LF._PERIOD_MAX_CELLS + 1)])
    T = T[T > 0]
    if len(T) == 0:
        return []
    phases = top[:LF._PERIOD_PHASES]
    Tc = T[:, None, None]
    z = (U[None, None, :] - phases[None, :, None]) / Tc
    k = np.round(z)
    r = np.abs(z - k) * Tc
    on = (r < LF._PERIOD_TOL_PX * S + LF._PERIOD_SLACK * Tc) & (Tc / S >= LF._MIN_SUPPORT_CELL_PX)
    total = (on * W).sum(axis=2)
    big = 1e12
    last = np.maximum.accumulate(np.where(on, k, -big), axis=2)
    before = np.concatenate([np.full(last.shape[:2] + (1,), -big), last[..., :-1]], axis=2)
    distinct = (on & (k != before)).sum(axis=2)
    span = last[..., -1] - np.min(np.where(on, k, big), axis=2) + 1
    score = np.where(distinct >= LF.MIN_LINES, total * (distinct / np.maximum(span, 1)) ** 2, 0.0)
    best = score.max(axis=1)
    phase = phases[np.argmax(score, axis=1)]
    out = []
    for a in np.argsort(-best):
        if best[a] <= 0 or len(out) == LF._PERIODS:
            break
        if all(abs(T[a] - t) > LF._PERIOD_DISTINCT * t for t, _, _ in out):
            out.append((float(T[a]), float(phase[a]), float(best[a])))
    return out


def test_periodic_fit_is_the_reference_to_the_bit():
    # Lines of a family in the affine view (sorted positions, weights, u per px): some
    # on a period with gaps and jitter, some off it, cells from 5 to 40 px; the faster
    # form must give the same periods, phases and scores, not merely close ones.
    rng = np.random.default_rng(7)
    for trial in range(60):
        period = rng.uniform(0.05, 0.3)
        k = np.sort(rng.choice(np.arange(-8, 12), rng.integers(4, 16), replace=False))
        U = np.concatenate([0.1 + period * k + rng.normal(0.0, 0.004, len(k)), rng.uniform(-2, 2, rng.integers(0, 8))])
        U = np.sort(U)
        W = rng.uniform(5.0, 300.0, len(U))
        S = period / rng.uniform(5.0, 40.0, len(U))
        assert LF._periodic_fit(U, W, S) == _periodic_fit_reference(U, W, S), trial


def test_float_sum_is_numpys():
    # A line's position is the weighted mean of its segments' (np.average before):
    # the same to the bit for any number of segments.
    rng = np.random.default_rng(3)
    for n in range(1, 13):
        for _ in range(200):
            v = list(rng.random(n) * 10.0 ** rng.uniform(-3, 3, n))
            assert LF._float_sum(v) == float(np.sum(v))


def test_line_map_fit_stops_where_it_would_fit_the_same_map_again():
    # _line_map_fit stops at its fixed point; fitted again with that stop disabled
    # (every one of its rounds), the map and the lines on it are the same to the bit
    # (signed zeros too), on families of lines seen in perspective.
    rng = np.random.default_rng(5)
    for _ in range(30):
        period = rng.uniform(0.05, 0.3)
        k = np.sort(rng.choice(np.arange(-8, 12), rng.integers(4, 16), replace=False)).astype(float)
        U = np.sort(0.1 + period * k / (1.0 + 0.02 * k) + rng.normal(0.0, 0.002, len(k)))
        W = rng.uniform(5.0, 300.0, len(U))
        S = period / rng.uniform(9.0, 40.0, len(U))
        a = LF._line_map_fit(U, W, S, period, 0.1)
        b = _line_map_fit_every_round(U, W, S, period, 0.1)
        assert (a is None) == (b is None)
        if a is not None:
            assert a[0] == b[0] and a[1].tobytes() == b[1].tobytes()


def _line_map_fit_every_round(U, W, S, T, phase):
    """_line_map_fit without its stop at the fixed point (np.array_equal patched to say
    the lines changed)."""
    real = np.array_equal
    try:
        LF.np.array_equal = lambda *a, **k: False
        return LF._line_map_fit(U, W, S, T, phase)
    finally:
        LF.np.array_equal = real
