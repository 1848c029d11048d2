"""Cutting the eyes and mouth open and keeping the face component."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from nfrtool.core.errors import NfrError
from nfrtool.geometry.align import similarity_transform
from nfrtool.geometry.mesh import boundary_loops, connected_components, face_areas, face_centroids, used_vertices
from nfrtool.standardize.params import CUT, CutParams
from nfrtool.standardize.template import StdTemplate


def _points_in_polygon(p: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Even-odd rule: (N,2) points inside the closed (M,2) polygon."""
    lo, hi = poly.min(axis=0), poly.max(axis=0)
    box = np.flatnonzero((p[:, 0] >= lo[0]) & (p[:, 0] <= hi[0]) & (p[:, 1] >= lo[1]) & (p[:, 1] <= hi[1]))
    if len(box) < len(p):  # outside the polygon's box a point is outside (an even count): test the rest only
        out = np.zeros(len(p), bool)
        out[box] = _points_in_polygon(p[box], poly) if len(box) else False
        return out
    x, y = p[:, 0][:, None], p[:, 1][:, None]
    x1, y1 = poly[:, 0][None], poly[:, 1][None]
    x2, y2 = np.roll(poly[:, 0], -1)[None], np.roll(poly[:, 1], -1)[None]
    cond = (y1 > y) != (y2 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xint = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
    return (np.sum(cond & (x < xint), axis=1) % 2) == 1


# --------------------------------------------------------------------------- cut

def _nudge_loop(tpl: StdTemplate, loop: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Move a template opening loop onto the (aligned) input by a local similarity ICP."""
    tv = tpl.vertices
    lc = tv[loop].mean(axis=0)
    c = CUT
    rad = float(np.max(np.linalg.norm(tv[loop][:, :2] - lc[:2], axis=1)))
    r = max(c.nudge_radius * rad, c.nudge_min_cm)
    patch = tv[np.linalg.norm(tv - lc, axis=1) < r]
    near = x[np.linalg.norm(x - lc, axis=1) < c.nudge_near * r]
    loop_pts = tv[loop]
    if len(near) < c.nudge_min_points or len(patch) < c.nudge_min_points:
        return loop_pts
    tree = cKDTree(near)
    s, R, t = 1.0, np.eye(3), np.zeros(3)
    for _ in range(c.nudge_iters):
        y = s * patch @ R.T + t
        d, j = tree.query(y)
        m = d <= max(np.quantile(d, c.nudge_quantile), 1e-9)
        s, R, t = similarity_transform(patch[m], near[j[m]], scale_range=c.nudge_scale)
    shift = s * lc @ R.T + t - lc
    ang = math.degrees(math.acos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
    if np.linalg.norm(shift) > c.nudge_max_shift * r or ang > c.nudge_max_angle_deg:  # implausible: keep the rigid placement
        return loop_pts
    return s * loop_pts @ R.T + t


_CORNERS = {"mouth": (48, 54), "eye_right": (36, 39), "eye_left": (42, 45)}


def _landmark_loop(tpl: StdTemplate, name: str, loop: np.ndarray, placed: np.ndarray, landmarks: np.ndarray | None,
                   params: CutParams) -> np.ndarray | None:
    """The template's opening ``loop`` placed by the face landmarks' corners (a similarity in the
    image plane and the corners' depth), when the template's own placement ``placed`` (K, 3) is that far
    off them (``landmark_override_*``); None otherwise."""
    ab = _CORNERS.get(name)
    if landmarks is None or ab is None or tpl.landmarks is None or (tpl.landmarks[list(ab)] < 0).any():
        return None
    L = np.asarray(landmarks, np.float64)[list(ab)]
    if not np.isfinite(L).all():
        return None
    T = tpl.vertices[tpl.landmarks[list(ab)]]
    width = float(np.linalg.norm(T[1] - T[0]))
    ends = placed[[np.argmin(placed[:, 0]), np.argmax(placed[:, 0])]]
    off = float(np.linalg.norm((ends.mean(0) - L.mean(0))[:2])) / max(width, 1e-9)
    if off <= (params.landmark_override_mouth if name == "mouth" else params.landmark_override_eye):
        return None
    # 2D similarity (complex numbers) taking the template's corners onto the landmarks'
    t0, t1 = complex(*T[0, :2]), complex(*T[1, :2])
    l0, l1 = complex(*L[0, :2]), complex(*L[1, :2])
    k = (l1 - l0) / (t1 - t0) if t1 != t0 else 1.0
    q = (tpl.vertices[loop, 0] + 1j * tpl.vertices[loop, 1] - t0) * k + l0
    z = tpl.vertices[loop, 2] + float(np.mean(L[:, 2] - T[:, 2]))
    return np.stack([q.real, q.imag, z], axis=1)


def cut_openings(x: np.ndarray, f: np.ndarray, ao: np.ndarray, tpl: StdTemplate,
                  params: CutParams = CUT, landmarks: np.ndarray | None = None,
                  placed: list | None = None) -> tuple[np.ndarray, dict]:
    """Mask of faces to remove for the eye/mouth openings, and per-opening status.

    ``landmarks`` (68, 3) canonical (NaN rows: none): an opening whose template placement they disagree
    with (:func:`_landmark_loop`) is placed by them; its name is appended to ``placed``."""
    c = params
    remove = np.zeros(len(f), bool)
    status = {}
    if not tpl.openings:
        return remove, status
    cen = face_centroids(x, f)
    hidden_face = np.all(ao[f] < c.ao_hidden, axis=1)
    loops = boundary_loops(f)
    for name, loop in tpl.openings.items():
        lp = _nudge_loop(tpl, loop, x)
        by_lm = _landmark_loop(tpl, name, loop, lp, landmarks, c)
        if by_lm is not None:
            lp = by_lm
            if placed is not None:
                placed.append(name)
        c2 = lp[:, :2].mean(axis=0)
        poly = lp[:, :2]
        zc = float(lp[:, 2].mean())
        size = float(np.max(np.linalg.norm(poly - c2, axis=1)))
        depth = c.eye_depth_cm if name.startswith("eye") else c.mouth_depth_cm
        # an opening the input already has?
        have = False
        big = c2 + (poly - c2) * c.existing_grow
        for bl in loops:
            pc = x[bl].mean(axis=0)
            ext = float(np.max(np.ptp(x[bl][:, :2], axis=0)))
            if (_points_in_polygon(pc[None, :2], big)[0] and zc - depth < pc[2] < zc + c.existing_front_cm
                    and ext < c.existing_max_size * size and len(bl) >= c.existing_min_loop):
                have = True
                break
        zwin = (cen[:, 2] > zc - depth) & (cen[:, 2] < zc + c.front_window_cm)
        inner = c2 + (poly - c2) * (1.0 + c.margin)
        inside = zwin & _points_in_polygon(cen[:, :2], inner)
        wide = c2 + (poly - c2) * c.hidden_grow
        deep = (cen[:, 2] > zc - 2 * depth) & (cen[:, 2] < zc + c.front_window_cm)
        hid = hidden_face & deep & _points_in_polygon(cen[:, :2], wide)
        if have:
            sel = hid
            status[name] = "existing"
        else:
            sel = inside | hid
            status[name] = "cut" if inside.any() else "missing"
        remove |= sel
    return remove, status


def component_filter(v: np.ndarray, f: np.ndarray, ao: np.ndarray | None,
                      min_area: float = CUT.min_component_area) -> np.ndarray:
    """Mask of faces to keep: components >= min_area * largest and not hidden."""
    if len(f) == 0:
        return np.zeros(0, bool)
    n, lab = connected_components(f, len(v))
    if n <= 1:
        return np.ones(len(f), bool)
    flab = lab[f[:, 0]]
    area = np.bincount(flab, weights=face_areas(v, f), minlength=n)
    keep_c = area >= min_area * area.max()
    if ao is not None:
        vis = np.bincount(lab[lab >= 0], weights=(ao[lab >= 0] >= CUT.ao_hidden).astype(float), minlength=n)
        cnt = np.bincount(lab[lab >= 0], minlength=n)
        frac = vis / np.maximum(cnt, 1)
        big = int(np.argmax(area))
        keep_c &= (frac >= CUT.min_visible_fraction) | (np.arange(n) == big)
    return keep_c[flab]


def subset(v, f, vid, fid, keep_face):
    f2 = f[keep_face]
    used = used_vertices(f2, len(v))
    remap = np.full(len(v), -1, np.int64)
    remap[used] = np.arange(len(used))
    return v[used], remap[f2], vid[used], fid[keep_face], used


# --------------------------------------------------------------------------- main API

def load_cut_mask(cut_mask) -> np.ndarray:
    if isinstance(cut_mask, (str, Path)):
        p = Path(cut_mask)
        try:
            text = p.read_bytes().decode("utf-8")
        except OSError as exc:
            raise NfrError(f"cannot read cut mask ({exc.strerror})", p) from None
        except UnicodeDecodeError:
            raise NfrError("not a text cut mask (binary data?)", p) from None
        try:
            if p.suffix.lower() == ".json":
                data = json.loads(text)
                if isinstance(data, dict):
                    data = data.get("vertices", data.get("indices", []))
                idx = np.asarray(data, np.int64).reshape(-1)
            else:
                lines = [ln.split("#", 1)[0] for ln in text.splitlines()]
                idx = np.asarray([int(t) for ln in lines for t in ln.replace(",", " ").split()], np.int64)
        except (ValueError, TypeError, OverflowError):
            raise NfrError("cut mask must list integer vertex indices", p) from None
        if len(idx) == 0:
            raise NfrError("empty cut mask: lists no vertex indices", p)
        return idx
    return np.asarray(cut_mask, np.int64).reshape(-1)


def component_filter_small_hidden(v, f, ao) -> np.ndarray:
    """Before merging duplicate vertices: drop small components that are hidden or that
    touch other components only at part of their border (eyelashes, lacrimal and occlusion
    meshes glued to the eyelids); UV-seam fragments share their whole border and stay."""
    n, lab = connected_components(f, len(v))
    if n <= 1:
        return np.ones(len(f), bool)
    flab = lab[f[:, 0]]
    area = np.bincount(flab, weights=face_areas(v, f), minlength=n)
    small = area < CUT.min_component_area * area.max()
    if not small.any():
        return np.ones(len(f), bool)
    vis = np.bincount(lab[lab >= 0], weights=(ao[lab >= 0] >= CUT.ao_visible_premerge).astype(float), minlength=n)
    cnt = np.bincount(lab[lab >= 0], minlength=n)
    hidden = vis / np.maximum(cnt, 1) < CUT.min_visible_fraction
    # border vertices whose position also occurs in another component
    _, inv = np.unique(np.round(v, 9), axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    lab_ok = lab >= 0
    # positions seen in >1 component: check both directions
    lo = np.full(inv.max() + 1, np.iinfo(np.int64).max, np.int64)
    hi = np.full(inv.max() + 1, -1, np.int64)
    np.minimum.at(lo, inv[lab_ok], lab[lab_ok])
    np.maximum.at(hi, inv[lab_ok], lab[lab_ok])
    multi = lo != hi
    border = np.zeros(len(v), bool)
    for L in boundary_loops(f):
        border[L] = True
    bcnt = np.bincount(lab[border & lab_ok], minlength=n)
    bsh = np.bincount(lab[border & lab_ok], weights=multi[inv[border & lab_ok]].astype(float), minlength=n)
    shared = bsh / np.maximum(bcnt, 1)
    glued = (bsh > 0) & (shared < CUT.glued_shared_max)
    drop = small & (hidden | glued)
    return ~drop[flab]


def count_facial_loops(x: np.ndarray, loops: list[np.ndarray], tpl: StdTemplate) -> int:
    """Boundary loops that sit at one of the template's eye/mouth openings."""
    k = 0
    for lp in tpl.openings.values():
        poly = tpl.vertices[lp]
        c2 = poly[:, :2].mean(axis=0)
        big = c2 + (poly[:, :2] - c2) * CUT.loop_count_grow
        zc = poly[:, 2].mean()
        for bl in loops:
            pc = x[bl].mean(axis=0)
            if _points_in_polygon(pc[None, :2], big)[0] and abs(pc[2] - zc) < CUT.loop_count_depth_cm:
                k += 1
                break
    return k
