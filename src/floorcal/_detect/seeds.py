"""Seeds: corner candidates (saddles of a feature) and the 3 x 3 patches grown around
them, verified on one homography.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .arms import _MIN_PRESENCE, _line_presence
from .corner_tests import (
    _BOARD_STEP,
    _correlate,
    _is_board,
    _line_energy,
    _local_tests,
    _patches,
    _Settings,
    _Templates,
    _x_corners,
)
from .image import _Feature, _final_level, _orientation_field, _Pyramid, _sample
from .lattice_map import _apply, _cell_px, _fit_homography, _jacobian
from .refine import _refine, _refine_fine
from .refined import _Refined


def _saddle_response(channels, sigma: float) -> np.ndarray:
    """-sum over channels of det(Hessian) at scale `sigma`, scale-normalized."""
    import cv2

    total = None
    for C in channels:
        G = cv2.GaussianBlur(C, (0, 0), sigma)
        dpp = cv2.Sobel(G, cv2.CV_32F, 2, 0, ksize=3, scale=0.25)
        dqq = cv2.Sobel(G, cv2.CV_32F, 0, 2, ksize=3, scale=0.25)
        dpq = cv2.Sobel(G, cv2.CV_32F, 1, 1, ksize=3, scale=0.25)
        det = dpp * dqq - dpq * dpq
        total = -det if total is None else total - det
    return total * np.float32(sigma**4)


# Candidate kinds: 0, saddles of the gray image (checkerboards); 1, saddles of its
# orientation field (any grid whose lines change direction at the corners).


@dataclass
class _Candidates:
    pq: np.ndarray  # (N, 2) level-0 px
    level: np.ndarray  # (N,) pyramid level they were found at
    kind: np.ndarray  # (N,) 0: gray saddle, 1: orientation saddle
    rank: np.ndarray  # (N,) rank by strength within its level and kind (0 strongest)


def _peaks(R: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """The `count` strongest 5 x 5 local maxima of R, away from the border."""
    import cv2

    peaks = (R == cv2.dilate(R, np.ones((5, 5), np.uint8))) & (R > 0)
    peaks[:3, :] = peaks[-3:, :] = False
    peaks[:, :3] = peaks[:, -3:] = False
    q, p = np.nonzero(peaks)
    s = R[q, p]
    order = np.argsort(-s)[:count]
    return np.column_stack([p[order], q[order]]).astype(float), s[order]


def _candidates(pyr: _Pyramid, first: int, last: int, per_level: int, kinds=(0, 1)) -> _Candidates:
    """Local maxima of the saddle responses (`kinds`, see _Candidates) at pyramid levels
    first..last: at most one per 300 level px^2 (a lattice cell is larger) and at least
    5 % of the level's strongest response."""
    pqs, levels, kinds_out, ranks = [], [], [], []
    for l in range(first, last + 1):
        F = pyr.level(l)
        if min(F.shape) < 24:
            break
        count = int(min(per_level, F.size / 300.0))
        for kind in kinds:
            key = ("saddle peaks", l, kind, count)  # the board seeds' and the candidate seeds'
            if key not in pyr.shared:
                if kind == 0:
                    R = _saddle_response((F,), sigma=1.5)
                else:
                    R = _saddle_response(_orientation_field(F, pyr.level_noise(l), rho=1.5), sigma=1.5)
                pyr.shared[key] = _peaks(R, count)
            pq, strength = pyr.shared[key]
            pq = pq[strength >= 0.05 * strength.max()] if len(pq) else pq
            pqs.append(pq * 2.0**l)
            levels.append(np.full(len(pq), l))
            kinds_out.append(np.full(len(pq), kind))
            ranks.append(np.arange(len(pq)))
    if not pqs:
        return _Candidates(np.zeros((0, 2)), np.zeros(0, int), np.zeros(0, int), np.zeros(0, int))
    return _Candidates(np.concatenate(pqs), np.concatenate(levels), np.concatenate(kinds_out),
                       np.concatenate(ranks))


# -- seeds ---------------------------------------------------------------------------

_NEIGHBOURS_3x3 = np.array([(m, n) for m in (-1, 0, 1) for n in (-1, 0, 1) if (m, n) != (0, 0)])
_SEED_IJ = np.vstack([[0, 0], _NEIGHBOURS_3x3]).astype(float)


@dataclass
class _Seed:
    ij: np.ndarray  # (9, 2) lattice indices
    pq: np.ndarray  # (9, 2) level-0 px
    H: np.ndarray  # (3, 3) lattice -> level-0 px
    templates: _Templates


def _directions_batch(feat: _Feature, pq: np.ndarray, level: int, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """The two line directions through corners at `pq` (N, 2), level-0 px: the two
    strongest orientations of the feature's gradients in an annulus of `radius` around
    each (a histogram of their double angle, then the weighted mean direction near each
    peak). Returns the directions (N, 2, 2), NaN where there is no second peak, and the
    share of the gradient energy within the two peaks (N,)."""
    n = len(pq)
    S = feat.sampler(level)
    C = feat.channels
    scale = 2.0**-level
    key = (radius, scale)
    if key not in _RINGS:
        r = np.linspace(0.3, 1.0, 4)[:, None] * radius * scale
        angle = np.linspace(0.0, 2 * np.pi, 64, endpoint=False)[None, :]
        _RINGS[key] = np.stack([r * np.cos(angle), r * np.sin(angle)], axis=-1).reshape(-1, 2)
    ring = _RINGS[key]
    g = _sample(S, pq[:, None, :] * scale + ring[None])
    gp, gq = g[..., C:2 * C].reshape(n, -1), g[..., 2 * C:].reshape(n, -1)
    weight = gp**2 + gq**2
    double = np.arctan2(2 * gp * gq, gp**2 - gq**2)  # twice the gradient angle
    bins = 72
    # (double % 2 pi as numpy's remainder makes it for double in [-pi, pi], at a fifth of
    # its cost; only -0.0 stays -0.0, in bin 0 either way.)
    wrapped = np.where(double < 0, double + np.float32(2 * np.pi), double)
    k = (wrapped / (2 * np.pi) * bins).astype(int) % bins
    flat = (np.arange(n)[:, None] * bins + k).ravel()
    hist = np.bincount(flat, weight.ravel(), n * bins).reshape(n, bins)
    half = 0.5 * hist  # (hist + half rolled by 1 + half rolled by -1, in that order)
    hist = hist + np.concatenate([half[:, -1:], half[:, :-1]], axis=1)
    hist += np.concatenate([half[:, 1:], half[:, :1]], axis=1)
    first = np.argmax(hist, axis=1)
    masked = hist.copy()
    offsets = np.arange(-9, 10)  # the second peak at least 25 degrees (of line angle) away
    masked[np.arange(n)[:, None], (first[:, None] + offsets[None]) % bins] = 0.0
    second = np.argmax(masked, axis=1)
    weak = masked[np.arange(n), second] < 0.2 * hist[np.arange(n), first]
    normals = np.zeros((n, 2))
    share = np.zeros(n)
    total = np.maximum(weight.sum(axis=1), 1e-30)
    sin_double, cos_double = np.sin(double), np.cos(double)  # (the same for both peaks)
    for col, peak in enumerate((first, second)):
        centre = (peak + 0.5) * 2 * np.pi / bins
        # The cosine only where the sample's bin leaves it in doubt (_NEAR_BY_BINS).
        near_by_bins = _NEAR_BY_BINS[k - peak[:, None] + bins]
        near = near_by_bins == 1
        doubt = np.nonzero(near_by_bins == 2)
        near[doubt] = np.cos(double[doubt] - centre[doubt[0]]) > np.cos(np.radians(24))
        wn = weight * near
        normals[:, col] = 0.5 * np.arctan2((wn * sin_double).sum(axis=1), (wn * cos_double).sum(axis=1))
        share += wn.sum(axis=1) / total
    # A line runs perpendicular to its gradients.
    dirs = np.stack([-np.sin(normals), np.cos(normals)], axis=-1)  # (n, 2 lines, 2)
    dirs[weak] = np.nan
    return dirs, share


# _directions_batch's sample rings, by radius and scale.
_RINGS: dict = {}
# Whether a sample lies within 24 degrees (of double angle) of a peak's centre, by the
# difference of their bins (5 degrees) plus 72: 1, within 3 bins (17.5 degrees at most,
# 22.5 if the sample's bin is one off by rounding); 0, 7 bins or more apart (32.5 degrees
# at least, 27.5); 2, in doubt (the cosine decides).
_BIN_APART = np.abs(np.arange(-72, 73)) % 72
_BIN_APART = np.minimum(_BIN_APART, 72 - _BIN_APART)
_NEAR_BY_BINS = np.where(_BIN_APART <= 3, 1, np.where(_BIN_APART >= 7, 0, 2)).astype(np.int8)


def _directions(feat: _Feature, pq: np.ndarray, level: int, radius: float) -> np.ndarray | None:
    """The two line directions (2, 2) through one corner (see _directions_batch)."""
    dirs, _ = _directions_batch(feat, np.asarray(pq, float)[None], level, radius)
    return None if np.isnan(dirs).any() else dirs[0]


def _same_lines(a: np.ndarray, b: np.ndarray, tol_deg: float) -> bool:
    """Whether two pairs of line directions (2, 2) agree, in some order, up to sign."""
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        return False
    cos = np.abs(a @ b.T)
    tol = np.cos(np.radians(tol_deg))
    return bool((cos[0, 0] > tol and cos[1, 1] > tol) or (cos[0, 1] > tol and cos[1, 0] > tol))


def _cached_directions(feat: _Feature, cand: _Candidates, ks, ahead=None) -> np.ndarray:
    """The line directions at candidates `ks` (an index, or an array of them; see
    _directions_batch), computed once per feature and candidate, and only for those
    asked for (the board stage looks at 30 of a level's 200), in one batch per level;
    when some are missing, the candidates `ahead` (indices: those to be asked for next)
    are computed in the same batch. Each candidate's directions depend on it alone, so
    the batching does not change them."""
    dirs, done = cand.__dict__.setdefault("_dirs", {}).setdefault(
        id(feat), (np.full((len(cand.pq), 2, 2), np.nan), np.zeros(len(cand.pq), bool)))
    ks = np.asarray(ks, int)
    if done[ks].all():
        return dirs[ks]
    want = np.unique(np.concatenate([np.ravel(ks), [] if ahead is None else np.ravel(ahead)]).astype(int))
    want = want[~done[want]]
    for l in np.unique(cand.level[want]):
        sel = want[cand.level[want] == l]
        dirs[sel], _ = _directions_batch(feat, cand.pq[sel], int(l), 8.0 * 2.0**l)
        done[sel] = True
    return dirs[ks]


# The candidate stage computes candidates' line directions this many at a time, in the
# order it tries them (it tries a few dozen of each feature's 1000).
_DIRECTIONS_AHEAD = 32


def _seed_rays(feat: _Feature, cand: _Candidates, by_level: dict, c: int, settings: _Settings,
               board_only: bool = False) -> _Seed | None:
    """A verified 3 x 3 patch of lattice around candidate `c`, or None.

    The two line directions through the candidate come from the gradients around it.
    Along each line, in both directions, the two nearest candidates of the same level
    near the line are the possible neighbours; each combination is a hypothesis for the
    five points on the two lines. Those whose five points pass the local tests give a
    homography that predicts the four diagonal corners, and the smallest cell whose nine
    corners pass, look alike and have their lines where the pattern is wins.
    `by_level` maps each level to the indices of its candidates.
    """
    import itertools

    level = int(cand.level[c])
    dirs = _cached_directions(feat, cand, c)
    if np.isnan(dirs).any():
        return None
    sel = by_level[cand.level[c]]
    w = cand.pq[sel] - cand.pq[c]
    dist = np.linalg.norm(w, axis=1)
    nears = []
    for axis in (0, 1):
        d = dirs[axis]
        along = w @ d
        lateral = np.abs(w @ np.array([-d[1], d[0]]))
        for sign in (1.0, -1.0):
            ok = (sign * along > max(1.5 * settings.min_spacing_px, 4.0 * 2.0**level)) & (lateral < np.maximum(2.5 * 2.0**level, 0.12 * dist))
            near = np.flatnonzero(ok)[np.argsort(dist[ok])][:6]
            if len(near) == 0:
                return None
            nears.append((axis, sign, near))
    # The neighbours' line directions in one batch (a batch costs about as much as one).
    _cached_directions(feat, cand, sel[np.concatenate([near for _, _, near in nears])])
    rays = []
    for axis, sign, near in nears:
        near_dirs = _cached_directions(feat, cand, sel[near])
        same = [m for m, nd in zip(near, near_dirs) if _same_lines(dirs, nd, 10.0)]
        if not same:
            return None  # no corner of the same two lines along this line
        rays.append((axis, sign, cand.pq[sel[np.array(same[:3])]]))
    # Refine every possible neighbour as a corner, in a window shaped by the two lines
    # and the hop's length: the candidates clustered around a corner all move onto it.
    hops = np.vstack([pts for _, _, pts in rays])
    owner = np.concatenate([np.full(len(pts), k) for k, (_, _, pts) in enumerate(rays)])
    length = np.linalg.norm(hops - cand.pq[c], axis=1)
    Hh = np.zeros((len(hops), 3, 3))
    for k, (axis, _, _) in enumerate(rays):
        m = owner == k
        Hh[m, :2, 0] = dirs[axis] * length[m, None]
        Hh[m, :2, 1] = dirs[1 - axis] * length[m, None]
    Hh[:, :2, 2], Hh[:, 2, 2] = hops, 1.0
    hop_ref = _refine(feat, Hh, np.zeros((len(hops), 2)), iterations=4, target=12.0)
    hop_ok = _local_tests(hop_ref, np.zeros((len(hops), 2)), settings)
    options = []
    for k in range(4):
        m = np.flatnonzero((owner == k) & hop_ok)
        if len(m) == 0:
            return None
        unique: list[np.ndarray] = []
        for q in hop_ref.pq[m][np.argsort(length[m])]:
            if all(np.hypot(*(q - u)) > 0.08 * np.hypot(*(q - cand.pq[c])) for u in unique):
                unique.append(q)
        options.append(np.array(unique[:2]))
    combos = list(itertools.product(*options))
    five_ij = np.array([[0, 0], [1, 0], [-1, 0], [0, 1], [0, -1]], float)
    pts = np.array([np.vstack([cand.pq[c], *combo]) for combo in combos])  # (P, 5, 2)
    # Too skewed or too unequal steps on the two sides: not a lattice.
    a1, a2 = pts[:, 1] - pts[:, 0], pts[:, 0] - pts[:, 2]
    b1, b2 = pts[:, 3] - pts[:, 0], pts[:, 0] - pts[:, 4]
    la1, la2, lb1, lb2 = (np.linalg.norm(v, axis=1) for v in (a1, a2, b1, b2))
    plausible = (np.maximum(la1, la2) < 2.0 * np.minimum(la1, la2)) & (np.maximum(lb1, lb2) < 2.0 * np.minimum(lb1, lb2))
    area = np.abs((a1 + a2)[:, 0] * (b1 + b2)[:, 1] - (a1 + a2)[:, 1] * (b1 + b2)[:, 0])
    # Smallest cell first; each hypothesis is refined only when its turn comes (the
    # first that verifies ends the search).
    for h in np.flatnonzero(plausible)[np.argsort(area[plausible])]:
        Hh = _fit_homography(five_ij, pts[h])
        ref = _refine(feat, Hh, five_ij, iterations=4, target=12.0)
        if not _local_tests(ref, five_ij, settings).all():
            continue
        H = _fit_homography(five_ij, ref.pq)
        if board_only and not _is_board(feat.pyr, H, _SEED_IJ):
            continue
        seed = _verify_seed(feat, H, settings, first_uncertainty_cells=0.06)
        if seed is not None:
            return seed
    return None


def _verify_seed(feat: _Feature, H: np.ndarray, settings: _Settings, *,
                 first_uncertainty_cells: float, one_may_fail: bool = False,
                 eight: list | None = None, stopped: list | None = None,
                 coarse_nodes: list | None = None) -> _Seed | None:
    """The 3 x 3 patch of lattice nodes around node (0, 0) of the lattice H (lattice ->
    level-0 px), refined and tested, or None.

    The nine nodes are refined twice (from H, good to `first_uncertainty_cells` of a cell,
    then from the homography through the refined ones); the patch is a seed if all nine
    pass the local tests (eight when the ninth is out of the frame), lie on one
    homography to 8 % of a cell, have the pattern on their lattice lines rather than half
    a cell away, look alike, and, for a printed board, are X-corners throughout (the
    last three for the point model; the arms models test each line at each corner).
    With `one_may_fail` (a lattice that line families already support), the ninth may
    also be a faint corner: every test passed but the contrast over the noise, which
    reaches _FAINT_SNR of settings.min_snr. Given `eight` (a list), a seed with
    `one_may_fail` whose ninth node fails some other test, and which passes every test
    after that, is appended to it (without the ninth), and None is returned: a last
    resort (_find_lattice) where no seed has nine (grout crossings; and parquet's block
    corners on the grain, the point model, whose far nodes in a noisy photo fall under
    the contrast: seed 0's 17-parquet-moderate). Given
    `stopped` (a list), True is appended to it when the refinement stops at its coarsest
    level for want of _SEED_COARSE_MIN nodes, or (the arms models) with the lines of at
    most _SEED_COARSE_SHOWN_MAX nodes showing there. Given `coarse_nodes` (a list), the
    number of nodes that count at the coarsest level (passing, or out of the frame) is
    appended to it.
    """
    x1 = _SEED_IJ.copy()
    cell = _cell_px(_jacobian(H, x1))
    final = _final_level(feat)

    def hopeful(ref: _Refined) -> bool:
        # Most hypotheses are no lattice (the gray image's lines on parquet, periods
        # that are off): their nodes fail already at the coarsest level, and stop there.
        # A node counts if it passes the tests but the lines' presence (measured at the
        # finest level only), or is out of the frame; on the 60 suite scenes every
        # seed that verifies has all nine, most that fail have under _SEED_COARSE_MIN.
        passing = _local_tests(ref if feat.model == "point" else replace(ref, lines=np.full(len(x1), np.inf)),
                               x1, settings)
        counted = int((passing | (ref.valid < settings.min_valid)).sum())
        if coarse_nodes is not None:
            coarse_nodes.append(counted)
        if counted < _SEED_COARSE_MIN:
            if stopped is not None:
                stopped.append(True)
            return False
        if feat.model == "point":
            return True
        # The arms models: eight nodes must show both lines at the end (the gray image's
        # lines of a parquet's block seams are steps, not ridges, and most of their seeds
        # pass every other test); at the coarse positions already, they show at least
        # _SEED_COARSE_PRESENCE of that.
        shown = int((_line_presence(feat, H, ref.x).min(axis=1) >= _SEED_COARSE_PRESENCE * _MIN_PRESENCE).sum())
        if shown <= _SEED_COARSE_SHOWN_MAX and stopped is not None:
            stopped.append(True)  # (no lattice of lines here: see _SEED_COARSE_SHOWN_MAX)
        return shown >= 8

    ref2 = _refine_fine(feat, H, x1, uncertainty_px=first_uncertainty_cells * cell, final_level=final,
                        presence=False, coarse_test=hopeful)
    if ref2 is None or not np.isfinite(ref2.pq).all():
        return None
    if feat.model != "point":
        # The lines' presence costs a fifth of the refinement and can only fail more
        # nodes: it is measured only when the other tests leave eight (most failing
        # hypotheses fail there already).
        if _local_tests(replace(ref2, lines=np.full(len(x1), np.inf)), x1, settings).sum() < 8:
            return None
        ref2.lines = _line_presence(feat, H, ref2.x).min(axis=1)
    first_ok = _local_tests(ref2, x1, settings)
    if first_ok.sum() < 8:
        return None
    H = _fit_homography(_SEED_IJ, ref2.pq)
    if feat.model == "point":
        # The point model's lines must stand out at the end (settings.min_line_contrast,
        # below): on this homography already, by _SEED_FIRST_LINE_CONTRAST of that.
        e = _line_energy(feat, H, _SEED_IJ[first_ok]).sum(axis=0)
        if (e[:, 0] / np.maximum(e[:, 1], 1e-30)).min() < _SEED_FIRST_LINE_CONTRAST * settings.min_line_contrast:
            return None
    ref2 = _refine_fine(feat, H, x1, uncertainty_px=0.02 * cell, final_level=final)
    ok2 = _local_tests(ref2, x1, settings)
    # All nine, or eight when the ninth is out of the frame (or faint, if it may fail).
    faint = one_may_fail & _local_tests(ref2, x1, replace(settings, min_snr=_FAINT_SNR * settings.min_snr))
    if ok2.sum() < 8:
        return None
    nine = ok2.all() or (ref2.valid[~ok2] < settings.min_valid).all() or faint[~ok2].all()
    if not nine and (eight is None or not one_may_fail):
        return None
    ij9, pq9 = _SEED_IJ[ok2], ref2.pq[ok2]
    H = _fit_homography(ij9, pq9)
    cell = _cell_px(_jacobian(H, ij9)).min()
    if np.linalg.norm(_apply(H, ij9) - pq9, axis=1).max() > 0.08 * cell:
        return None
    patches, mask = _patches(feat, H, ij9)
    templates = _Templates()
    parity = (ij9.sum(axis=1) % 2).astype(int)
    templates.add(patches, parity)
    if feat.model != "point":
        # Lines of the pattern midway between the lattice's (grout as strong as at the
        # corners): a lattice of every other line, whose nodes are all corners and
        # pass every test of the arms.
        n9 = len(ij9)
        shown = _line_presence(feat, H, np.vstack([ij9, ij9 + [0.5, 0.0], ij9 + [0.0, 0.5]]))
        for family in (0, 1):
            at = np.median(shown[:n9, family])
            mid = np.median(shown[(1 + family) * n9:(2 + family) * n9, family])
            if mid >= max(_MIN_PRESENCE, _MIDLINE_RATIO * at):
                return None
    if feat.model == "point":
        # (The arms models have tested each line at each corner already.)
        e = _line_energy(feat, H, ij9).sum(axis=0)
        contrast = e[:, 0] / np.maximum(e[:, 1], 1e-30)
        if contrast.min() < settings.min_line_contrast:
            return None
        if _correlate(patches, mask, templates.get(parity)).min() < settings.min_correlation:
            return None
    if templates.alternating() and feat.kind == "gray":
        # A printed board: a seed across its border has corners that are not X-corners.
        passing, step = _x_corners(feat.pyr, H, ij9, with_step=True)
        if float(np.max(step)) >= _BOARD_STEP and not passing.all():
            return None
    seed = _Seed(ij9.astype(int), pq9, H, templates)
    if not nine:
        eight.append(seed)
        return None
    return seed


# A seed's ninth corner on a line hypothesis may be this faint (fraction of min_snr).
_FAINT_SNR = 0.75
# A seed's refinement goes on past its coarsest level only with this many of its nine
# nodes passing there (or out of the frame): eight must pass at the end.
_SEED_COARSE_MIN = 6
# ... and, for the arms models, with eight of its nodes' lines showing at least this
# fraction of _MIN_PRESENCE there (at the coarse positions, at the finest level). On the
# three suites (seeds 0, 1, 2) the eighth strongest node of every seed that passes the
# presence test at the end shows 1.6 or more at the coarse positions (3.0 or more at the
# fine ones); 80 % of the seeds that pass the other coarse tests but fail later show
# under 1.0 (the gray image's block seams of parquet, periods that are off on tiles).
_SEED_COARSE_PRESENCE = 0.4
# ... and a seed whose lines show so at no more than this many of its nine nodes counts
# as stopped (`stopped`: its line hypothesis is abandoned, growth._find_lattice). On the
# three suites every line hypothesis with a seed of nine or eight of grout crossings
# whose first seed centre fails this presence test shows 6 or more there (seed 0's 40-
# and 56-tiles, seed 1's 16-, seed 2's 40-tiles); the gray image's block seams of
# parquet 0-7 (53 of the 84 parquet hypotheses whose first centre fails there show 4
# or fewer), planks 0-7.
_SEED_COARSE_SHOWN_MAX = 4
# A point-model seed is refined again only if, on the homography of its first
# refinement, its lines' contrast (_line_energy) reaches this fraction of
# settings.min_line_contrast at the nodes that passed. On the three suites every seed
# that verifies has 2.1 or more of it there (checkerboards; parquet 7 or more); half the
# parquet seeds refined again that fail later have under 1.
_SEED_FIRST_LINE_CONTRAST = 0.5
# Lines midway between a seed's show at most this fraction of its own lines' presence
# (a tile's own pattern may show there, faintly; another grout line shows as strongly).
_MIDLINE_RATIO = 0.3
