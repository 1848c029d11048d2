"""Procedural face geometry the package carries itself (no third-party meshes).

A parametric face mask in the canonical frame (centimetres, looking +z, up +y, centred)
with eye and mouth openings, in two unrelated triangulations (a regular grid and a jittered
Delaunay one), plus smooth procedural expressions defined as functions of rest position:
they apply to any triangulation, so a transfer between triangulations has ground truth.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nfrtool.exchange.names import AU_INDEX, N_AU

#: AUs the procedural rig implements (others are ignored).
PROCEDURAL_AUS = ("jawOpen", "eyeBlink_L", "eyeBlink_R", "mouthSmile_L", "mouthSmile_R",
                  "browInnerUp_L", "browInnerUp_R")


@dataclass(frozen=True)
class FaceParams:
    """Shape of a procedural face; lengths in centimetres."""

    width: float = 7.5  # half-width of the mask
    height: float = 11.0  # half-height
    depth: float = 6.0  # ellipsoid depth
    nose: float = 2.4  # nose height
    eye_x: float = 3.2
    eye_y: float = 2.6
    mouth_y: float = -4.6
    mouth_w: float = 2.3


IDENTITIES = {
    "ada": FaceParams(),
    "bo": FaceParams(width=8.2, height=10.4, depth=5.2, nose=2.9, eye_x=3.5, eye_y=2.3, mouth_y=-4.2, mouth_w=2.6),
}


def _height(p: FaceParams, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    r = np.clip(1 - (x / (p.width * 1.15)) ** 2 - (y / (p.height * 1.15)) ** 2, 0.02, None)
    z = p.depth * np.sqrt(r)
    z += p.nose * np.exp(-(x / 0.9) ** 2 - ((y - 0.2) / 2.2) ** 2) * np.clip((y + 2.2) / 3.0, 0, 1) ** 0.5
    z -= 0.9 * np.exp(-((np.abs(x) - p.eye_x) / 1.6) ** 2 - ((y - p.eye_y) / 1.1) ** 2)  # eye sockets
    z += 0.5 * np.exp(-((np.abs(x) - p.eye_x) / 2.0) ** 2 - ((y - p.eye_y - 1.7) / 0.6) ** 2)  # brows
    z += 0.45 * np.exp(-(x / p.mouth_w) ** 2 - ((y - p.mouth_y) / 0.9) ** 2)  # lips
    z += 0.6 * np.exp(-(x / 2.0) ** 2 - ((y - p.mouth_y + 3.6) / 1.2) ** 2)  # chin
    return z


def _inside_openings(p: FaceParams, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    eye = ((np.abs(x) - p.eye_x) / 1.25) ** 2 + ((y - p.eye_y) / 0.42) ** 2 < 1
    mouth = (x / p.mouth_w) ** 2 + ((y - p.mouth_y) / 0.28) ** 2 < 1
    return eye | mouth


def _finish(p: FaceParams, xy: np.ndarray, tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c = xy[tris].mean(axis=1)
    keep = ((c[:, 0] / p.width) ** 2 + (c[:, 1] / p.height) ** 2 < 1) & ~_inside_openings(p, c[:, 0], c[:, 1])
    tris = tris[keep]
    used = np.unique(tris)
    remap = -np.ones(len(xy), np.int64)
    remap[used] = np.arange(len(used))
    xy = xy[used]
    v = np.column_stack([xy, _height(p, xy[:, 0], xy[:, 1])])
    v -= v.mean(axis=0)
    return v, remap[tris]


def grid_face(params: FaceParams = IDENTITIES["ada"], n: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """Face mask on a regular n x n grid with alternating diagonals: (V,3) cm, (F,3)."""
    p = params
    xs = np.linspace(-p.width, p.width, n)
    ys = np.linspace(-p.height, p.height, int(n * p.height / p.width))
    X, Y = np.meshgrid(xs, ys)
    xy = np.column_stack([X.ravel(), Y.ravel()])
    W = len(xs)
    tris = []
    for j in range(len(ys) - 1):
        for i in range(W - 1):
            a, b, c, d = j * W + i, j * W + i + 1, (j + 1) * W + i, (j + 1) * W + i + 1
            tris += [(a, b, d), (a, d, c)] if (i + j) % 2 == 0 else [(a, b, c), (b, d, c)]
    return _finish(p, xy, np.array(tris, dtype=np.int64))


def delaunay_face(params: FaceParams = IDENTITIES["bo"], n_points: int = 3000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Face mask on jittered points, Delaunay-triangulated (a different topology): (V,3) cm, (F,3).

    Point rings along the outline and the openings keep the borders clean (no pinches).
    """
    from scipy.spatial import Delaunay

    p = params
    rng = np.random.default_rng(seed)
    side = int(np.sqrt(n_points * 4 / np.pi))
    g = np.linspace(-1, 1, side)
    X, Y = np.meshgrid(g, g)
    pts = np.column_stack([X.ravel(), Y.ravel()]) + rng.uniform(-0.35, 0.35, (side * side, 2)) * (g[1] - g[0])
    pts = pts[(pts ** 2).sum(1) < 0.96] * [p.width, p.height]
    step = (g[1] - g[0]) * p.width
    holes = [(-p.eye_x, p.eye_y, 1.3, 0.48), (p.eye_x, p.eye_y, 1.3, 0.48), (0.0, p.mouth_y, p.mouth_w * 1.06, 0.34)]
    for cx, cy, rx, ry in holes:
        r = ((pts[:, 0] - cx) / (rx + step)) ** 2 + ((pts[:, 1] - cy) / (ry + step)) ** 2
        pts = pts[r > 1]
    rings = []
    for cx, cy, rx, ry in holes:
        t = np.linspace(0, 2 * np.pi, 40, endpoint=False)
        rings.append(np.column_stack([cx + rx * np.cos(t), cy + ry * np.sin(t)]))
    n_out = int(2 * np.pi * p.height / step)
    t = np.linspace(0, 2 * np.pi, n_out, endpoint=False)
    rings.append(np.column_stack([p.width * np.cos(t), p.height * np.sin(t)]))
    ring_id = np.concatenate([np.full(len(pts), -1)] + [np.full(len(r), k) for k, r in enumerate(rings)])
    pts = np.concatenate([pts, *rings])
    tris = Delaunay(pts).simplices.astype(np.int64)
    a, b, c = pts[tris[:, 0]], pts[tris[:, 1]], pts[tris[:, 2]]
    cw = ((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0]) < 0
    tris[cw] = tris[cw][:, [0, 2, 1]]  # counter-clockwise in xy: normals towards +z
    rid = ring_id[tris]
    in_hole = (rid[:, 0] >= 0) & (rid[:, 0] < len(holes)) & (rid[:, 0] == rid[:, 1]) & (rid[:, 1] == rid[:, 2])
    tris = tris[~in_hole]
    used = np.unique(tris)
    remap = -np.ones(len(pts), np.int64)
    remap[used] = np.arange(len(used))
    xy = pts[used]
    v = np.column_stack([xy, _height(p, xy[:, 0], xy[:, 1])])
    return v - v.mean(axis=0), remap[tris]


def expression_offsets(rest: np.ndarray, weights: np.ndarray, params: FaceParams | None = None) -> np.ndarray:
    """Displacements (V,3) cm of a procedural expression; ``weights`` (53,) in ICT order.

    Smooth functions of the rest position (the mesh must be a procedural face, centred):
    jaw opening (rotation of the lower face), blinks (upper lids down), smiles (mouth
    corners up and back), inner brow raise.
    """
    w = np.asarray(weights, dtype=np.float64)
    x, y, z = rest[:, 0], rest[:, 1], rest[:, 2]
    # rest was centred: estimate the feature heights relative to the mask
    yc = y - (y.max() + y.min()) / 2
    xc = x - (x.max() + x.min()) / 2
    hh = (y.max() - y.min()) / 2
    s = hh / 11.0
    eye_y, eye_x, mouth_y = 2.5 * s, 3.3 * s, -4.5 * s
    d = np.zeros_like(rest)
    jaw = w[AU_INDEX["jawOpen"]]
    if jaw:
        below = 1 / (1 + np.exp((yc - mouth_y) / (0.35 * s)))
        ang = 0.30 * jaw * below
        piv = np.array([0.0, 1.0 * s, -4.0 * s])
        ry, rz = yc - piv[1], z - piv[2]
        d[:, 1] += (np.cos(ang) - 1) * ry - np.sin(ang) * rz
        d[:, 2] += np.sin(ang) * ry + (np.cos(ang) - 1) * rz
    for side, sign in (("_L", 1.0), ("_R", -1.0)):
        # ICT's _L is the subject's left = +x in the canonical frame (looking +z)
        blink = w[AU_INDEX["eyeBlink" + side]]
        if blink:
            lid = np.exp(-((xc - sign * eye_x) / (1.3 * s)) ** 2 - ((yc - eye_y - 0.7 * s) / (0.6 * s)) ** 2)
            d[:, 1] -= 0.75 * s * blink * lid
        smile = w[AU_INDEX["mouthSmile" + side]]
        if smile:
            corner = np.exp(-((xc - sign * 2.3 * s) / (1.2 * s)) ** 2 - ((yc - mouth_y) / (1.1 * s)) ** 2)
            d[:, 0] += sign * 0.5 * s * smile * corner
            d[:, 1] += 0.6 * s * smile * corner
            d[:, 2] -= 0.3 * s * smile * corner
        brow = w[AU_INDEX["browInnerUp" + side]]
        if brow:
            b = np.exp(-((xc - sign * 1.6 * s) / (1.2 * s)) ** 2 - ((yc - eye_y - 1.8 * s) / (0.9 * s)) ** 2)
            d[:, 1] += 0.6 * s * brow * b
    return d


def keyframed_performance(n_frames: int = 36) -> np.ndarray:
    """A short AU performance (n_frames, 53): blink, smile, jaw open, brows; smooth keyframes."""
    t = np.linspace(0, 1, n_frames)
    w = np.zeros((n_frames, N_AU))

    def bump(c: float, width: float) -> np.ndarray:
        return np.clip(1 - np.abs(t - c) / width, 0, 1) ** 2 * (3 - 2 * np.clip(1 - np.abs(t - c) / width, 0, 1))

    w[:, AU_INDEX["eyeBlink_L"]] = w[:, AU_INDEX["eyeBlink_R"]] = bump(0.15, 0.1)
    w[:, AU_INDEX["mouthSmile_L"]] = w[:, AU_INDEX["mouthSmile_R"]] = bump(0.42, 0.2)
    w[:, AU_INDEX["jawOpen"]] = bump(0.72, 0.2)
    w[:, AU_INDEX["browInnerUp_L"]] = w[:, AU_INDEX["browInnerUp_R"]] = 0.8 * bump(0.72, 0.2)
    w[:, AU_INDEX["eyeBlink_L"]] = np.maximum(w[:, AU_INDEX["eyeBlink_L"]], bump(0.92, 0.06))
    return w
