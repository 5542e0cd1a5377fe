"""The lattice's homography: fitting it to corners, applying it, its Jacobian, and the
cell sizes and pyramid levels it implies.
"""

from __future__ import annotations

import numpy as np


def _fit_homography(ij: np.ndarray, pq: np.ndarray, weights=None) -> np.ndarray:
    """Least-squares H (3 x 3) with pq ~ H(ij): normalized DLT, then Gauss-Newton."""
    ij = np.asarray(ij, float)
    pq = np.asarray(pq, float)

    def normalizer(x):
        m = x.mean(axis=0)
        s = np.sqrt(2.0) / max(np.sqrt(((x - m) ** 2).sum(axis=1).mean()), 1e-12)
        return np.array([[s, 0, -s * m[0]], [0, s, -s * m[1]], [0, 0, 1.0]])

    Ta, Tb = normalizer(ij), normalizer(pq)
    a = ij * Ta[0, 0] + Ta[:2, 2]
    b = pq * Tb[0, 0] + Tb[:2, 2]
    n = len(a)
    w = np.ones(n) if weights is None else np.sqrt(np.asarray(weights, float))
    A = np.zeros((2 * n, 9))
    A[0::2, 0:2], A[0::2, 2] = a, 1
    A[0::2, 6:8] = -b[:, :1] * a
    A[0::2, 8] = -b[:, 0]
    A[1::2, 3:5], A[1::2, 5] = a, 1
    A[1::2, 6:8] = -b[:, 1:] * a
    A[1::2, 8] = -b[:, 1]
    A *= np.repeat(w, 2)[:, None]
    h = np.linalg.svd(A, full_matrices=False)[2][-1]
    Hn = h.reshape(3, 3)
    # A few Gauss-Newton steps on the geometric (pixel) error, in normalized coordinates.
    for _ in range(3):
        x = np.column_stack([a, np.ones(n)]) @ Hn.T
        if not (np.abs(x[:, 2]) > 1e-12).all():
            break  # a point on the line at infinity: keep the algebraic solution
        proj = x[:, :2] / x[:, 2:]
        r = (proj - b) * w[:, None]
        J = np.zeros((n, 2, 9))
        inv = 1.0 / x[:, 2]
        J[:, 0, 0:2], J[:, 0, 2] = a * inv[:, None], inv
        J[:, 1, 3:5], J[:, 1, 5] = a * inv[:, None], inv
        J[:, 0, 6:8] = -(proj[:, :1] * a) * inv[:, None]
        J[:, 0, 8] = -proj[:, 0] * inv
        J[:, 1, 6:8] = -(proj[:, 1:] * a) * inv[:, None]
        J[:, 1, 8] = -proj[:, 1] * inv
        J = (J * w[:, None, None]).reshape(2 * n, 9)
        try:
            step = np.linalg.lstsq(J, -r.reshape(-1), rcond=None)[0]
        except np.linalg.LinAlgError:
            break
        if not np.isfinite(step).all():
            break
        Hn = Hn + step.reshape(3, 3)
        Hn /= np.linalg.norm(Hn)
    H = np.linalg.inv(Tb) @ Hn @ Ta
    return H / np.linalg.norm(H)


def _apply(H: np.ndarray, ij: np.ndarray) -> np.ndarray:
    x = np.asarray(ij, float) @ H[:, :2].T + H[:, 2]
    return x[..., :2] / x[..., 2:]


def _jacobian(H: np.ndarray, ij: np.ndarray) -> np.ndarray:
    """(N, 2, 2): column 0 is d(pq)/di, column 1 d(pq)/dj, in px per cell."""
    x = np.asarray(ij, float) @ H[:, :2].T + H[:, 2]
    w = x[..., 2:3]
    pq = x[..., :2] / w
    # d(pq)/d(ij) = (H[:2, :2] - pq * H[2, :2]) / w
    return (H[None, :2, :2] - pq[..., :, None] * H[None, 2:3, :2]) / w[..., None]
    #                                covariance from the pixels' noise (_pixel_sandwich)


def _cell_px(J: np.ndarray) -> np.ndarray:
    """Smaller of the two lattice steps, px."""
    return np.minimum(np.linalg.norm(J[:, :, 0], axis=1), np.linalg.norm(J[:, :, 1], axis=1))


def _crossing_ratio(J: np.ndarray) -> np.ndarray:
    """(N,) the eigenvalue ratio of the structure of two crossing lines whose lattice
    steps are J's columns (N, 2, 2): (1 - |cos|) / (1 + |cos|) of the angle between them,
    what _fit_summary's ratio is at a true corner."""
    di = J[:, :, 0] / np.linalg.norm(J[:, :, 0], axis=1, keepdims=True)
    dj = J[:, :, 1] / np.linalg.norm(J[:, :, 1], axis=1, keepdims=True)
    cos = np.abs((di * dj).sum(axis=1))
    return (1.0 - cos) / (1.0 + cos)


def _line_spacing_px(J: np.ndarray) -> np.ndarray:
    """Distance between neighbouring grid lines near each corner, the smaller of the
    two families (px): the cell's area over its longer side."""
    area = np.abs(J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0])
    longest = np.maximum(np.linalg.norm(J[:, :, 0], axis=1), np.linalg.norm(J[:, :, 1], axis=1))
    return area / np.maximum(longest, 1e-12)


def _level_for(J: np.ndarray, target: float, pyr) -> np.ndarray:
    """Pyramid level where the shorter lattice step (level-0 px) spans target..2*target
    px (or level 0 if it is shorter)."""
    short = _cell_px(J)
    pyr = getattr(pyr, "pyr", pyr)
    top = max(0, int(np.log2(max(min(pyr.shape(0)), 2) / 16.0)))
    with np.errstate(divide="ignore"):
        level = np.floor(np.log2(np.maximum(short, 1e-9) / target))
    return np.clip(level, 0, top).astype(int)


def _project(H: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Images (N, K, 2) of lattice points x (N, K, 2) under per-corner homographies H
    (N, 3, 3): _map without the Jacobians."""
    out = np.empty(x.shape)
    out[..., 0], out[..., 1] = _project_columns(H, x[..., 0], x[..., 1])
    return out


def _project_columns(H: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """_project of the points (u, v), each (N, K): their images' coordinates p, q (N, K),
    contiguous (callers that sample them need no (N, K, 2) array)."""
    h = _entries(H)
    u, v = np.ascontiguousarray(u), np.ascontiguousarray(v)
    w = _affine(h[2], u, v)
    return _affine(h[0], u, v) / w, _affine(h[1], u, v) / w


def _entries(H: np.ndarray) -> list:
    """H's (N, 3, 3) entries h[r][c], each (N, 1) contiguous: the operations of _map and
    _project on them and on contiguous coordinates are those on broadcast strided
    views, in the same order, several times faster for large N K."""
    Hc = np.ascontiguousarray(np.asarray(H, float).reshape(-1, 9).T)[:, :, None]  # (9, N, 1)
    return [[Hc[3 * r + c] for c in range(3)] for r in range(3)]


def _entries_repeated(H: np.ndarray, k: int) -> list:
    """_entries of H (N, 3, 3), each repeated to (N, k) contiguous: for a caller that maps
    (N, k) points through the same H again and again (the iterations of a refinement).
    numpy's products with an (N, 1) column broadcast along the rows cost up to twice
    those of whole arrays; the products are the same."""
    Hc = np.ascontiguousarray(np.asarray(H, float).reshape(-1, 9).T)[:, :, None].repeat(k, axis=2)  # (9, N, k)
    return [[Hc[3 * r + c] for c in range(3)] for r in range(3)]


def _affine(hr, u, v) -> np.ndarray:
    """hr[0] u + hr[1] v + hr[2], in place."""
    out = hr[0] * u
    out += hr[1] * v
    out += hr[2]
    return out


def _map(H: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Images (N, K, 2) and Jacobians (N, K, 2, 2) of lattice points x (N, K, 2) under
    per-corner homographies H (N, 3, 3); the Jacobian's column b is d(pq)/d(x_b)."""
    (p, q), Jab = _map_columns(H, x[..., 0], x[..., 1])
    J = np.empty(x.shape[:-1] + (2, 2))
    for a in range(2):
        for b in range(2):
            J[..., a, b] = Jab[a][b]
    return np.stack([p, q], axis=-1), J


def _map_columns(H, u: np.ndarray, v: np.ndarray):
    """_map of the points (u, v), each (N, K): the images' coordinates (p, q) and the
    Jacobian's entries J[a][b] (d p_a / d x_b), each (N, K) contiguous: the same
    arithmetic, without gathering them into (N, K, 2) and (N, K, 2, 2) arrays (the
    refinements take them apart again). H (N, 3, 3), or its _entries (a caller that
    maps through the same H again and again)."""
    h = H if isinstance(H, list) else _entries(H)
    u, v = np.ascontiguousarray(u), np.ascontiguousarray(v)
    w = _affine(h[2], u, v)
    p = _affine(h[0], u, v)
    p /= w
    q = _affine(h[1], u, v)
    q /= w
    J = [[None, None], [None, None]]
    for a, (num, row) in enumerate(((p, 0), (q, 1))):
        for b in range(2):
            t = num * h[2][b]
            np.subtract(h[row][b], t, out=t)
            t /= w
            J[a][b] = t
    return (p, q), J


def _subsample(n: int, limit: int = 200) -> np.ndarray:
    return np.arange(n) if n <= limit else np.linspace(0, n - 1, limit).round().astype(int)


def _fit_lattice(ij: np.ndarray, pq: np.ndarray) -> np.ndarray:
    sub = _subsample(len(ij))
    return _fit_homography(ij[sub], pq[sub])


def _to_lattice(H: np.ndarray, pq: np.ndarray) -> np.ndarray:
    return _apply(np.linalg.inv(H), pq)


def _translated(H: np.ndarray, node) -> np.ndarray:
    """H with its lattice origin moved to `node`."""
    T = np.eye(3)
    T[:2, 2] = node
    return H @ T
