"""Classical, model-free ICT FaceKit rig fitting (the baseline NFR is compared with).

Everything here works on plain numpy arrays in the *canonical ICT frame*: centimetres,
face looking +z, up +y, roughly centred (what :func:`nfrtool.standardize.standardize_mesh`
produces). ``rig`` is an :class:`nfrtool.ict.ICTRig`, normally restricted to a template
(``rig.restrict(make_template(rig, 'high' | 'low'))``); the full rig works too but is slow.

* :func:`fit_neutral` -- similarity transform + identity (+ a little expression) by
  two-way closest-point ICP and regularised linear least squares (similarity linearised
  and solved with the coefficients), then a non-rigid
  refinement of the template onto the mesh (Laplacian-smooth offsets, decreasing
  stiffness), and the mesh -> fitted-template correspondence.
* :func:`blendshape_deltas` -- the 53 ICT expression displacements carried onto the mesh
  (deformation-gradient Poisson solve softly anchored to barycentric copying, with a
  distance falloff so far-away parts stay still).
* :func:`fit_expressions` -- inverse rig on a sequence of meshes of any topology, no
  neutral given: shared identity and pose, per-frame expression weights in [0, 1]. The
  frames' vertices are treated as material points: one embedding per vertex on the
  template, shared by all frames, fitted with the rig by variable-projected Gauss-Newton
  (closest points alone cannot see motion along the surface).
* :func:`retarget_with_rig` -- linear-rig retargeting between two meshes of any topology.

Model: the fitted template in the mesh's frame is
``X = s * (neutral + identity.T @ w_id + expression.T @ w_ex) @ R.T + t``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from nfrtool.geometry.mesh import edges_with_counts, vertex_normals
from nfrtool.geometry.proximity import Surface
from nfrtool.rigfit.openings import query_sided

# --------------------------------------------------------------------------- small helpers

def uniform_laplacian(faces: np.ndarray, n: int) -> sp.csr_matrix:
    e, _ = edges_with_counts(faces)
    A = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    A = (A + A.T).tocsr()
    deg = np.asarray(A.sum(axis=1)).reshape(-1)
    return (sp.eye(n) - sp.diags(1.0 / np.maximum(deg, 1)) @ A).tocsr()


def bary_matrix(tri: np.ndarray, bary: np.ndarray, faces: np.ndarray, n: int) -> sp.csr_matrix:
    rows = np.repeat(np.arange(len(tri)), 3)
    return sp.csr_matrix((bary.reshape(-1), (rows, faces[tri].reshape(-1))), shape=(len(tri), n))


def falloff_weights(d: np.ndarray, near: float, far: float) -> np.ndarray:
    """1 below ``near``, 0 beyond ``far``, smoothstep between."""
    x = np.clip((d - near) / max(far - near, 1e-12), 0.0, 1.0)
    return 1.0 - x * x * (3 - 2 * x)


def landmark_rows(rig) -> np.ndarray | None:
    """Template-local indices of LANDMARKS_68 (-1 where the template lacks one)."""
    from nfrtool.faces.ict import LANDMARKS_68

    lm = np.asarray(LANDMARKS_68, np.int64)
    if rig.vertex_ids is None:
        return lm
    pos = {int(g): i for i, g in enumerate(rig.vertex_ids)}
    return np.array([pos.get(int(g), -1) for g in lm], np.int64)


# --------------------------------------------------------------------------- the linear model

class RigModel:
    """The rig's selected modes as a dense (K, V, 3) basis around the neutral."""

    def __init__(self, rig, use_identity: bool = True, use_expression: bool = True):
        parts, self.kinds = [], []
        if use_identity:
            parts.append(rig.identity)
            self.kinds += ["id"] * rig.identity.shape[0]
        if use_expression:
            parts.append(rig.expression)
            self.kinds += ["ex"] * rig.expression.shape[0]
        self.B = np.concatenate(parts, axis=0) if parts else np.zeros((0,) + rig.neutral.shape)
        self.neutral = rig.neutral
        self.kinds = np.array(self.kinds)

    def shape(self, c: np.ndarray) -> np.ndarray:
        return self.neutral + np.tensordot(c, self.B, axes=1)


def _rows(B: np.ndarray, base: np.ndarray, corr_idx, corr_w, target, normal, w, beta):
    """Linear least-squares rows for correspondences in the rig frame.

    Model point = sum_k corr_w[:, k] * (base + B c)[corr_idx[:, k]]. Rows: point-to-plane
    (weight 1) + point-to-point (weight beta), each scaled by sqrt(w). Returns (A, b).
    """
    Bc = np.einsum("nk,jnkd->njd", corr_w, B[:, corr_idx])  # (n, K, 3)
    x0 = np.einsum("nk,nkd->nd", corr_w, base[corr_idx])  # (n, 3)
    r0 = target - x0
    sw = np.sqrt(w)[:, None]
    Ap = np.einsum("njd,nd->nj", Bc, normal) * sw
    bp = np.einsum("nd,nd->n", r0, normal) * sw[:, 0]
    Aq = (np.sqrt(beta) * sw[:, :, None] * np.transpose(Bc, (0, 2, 1))).reshape(-1, B.shape[0])
    bq = (np.sqrt(beta) * sw * r0).reshape(-1)
    return np.concatenate([Ap, Aq]), np.concatenate([bp, bq])


def bounded_solve(H: np.ndarray, g: np.ndarray, lo: np.ndarray, hi: np.ndarray, x0=None,
                   max_iter: int = 100) -> np.ndarray:
    """min 1/2 c^T H c - g^T c subject to lo <= c <= hi (H SPD): projected Newton with an
    active set (Bertsekas) and a projected backtracking line search."""
    H = 0.5 * (H + H.T)
    if np.all(np.isinf(lo)) and np.all(np.isinf(hi)):
        return sla.solve(H, g, assume_a="pos")
    x = np.clip(sla.solve(H, g, assume_a="pos") if x0 is None else np.asarray(x0, np.float64), lo, hi)

    def f(z):
        return 0.5 * z @ H @ z - g @ z

    fx = f(x)
    for _ in range(max_iter):
        grad = H @ x - g
        eps = 1e-9
        act = ((x <= lo + eps) & (grad > 0)) | ((x >= hi - eps) & (grad < 0))
        free = ~act
        if not free.any():
            break
        d = np.zeros_like(x)
        try:
            d[free] = -sla.solve(H[np.ix_(free, free)], grad[free], assume_a="pos")
        except (np.linalg.LinAlgError, ValueError):
            d[free] = -grad[free]
        step, ok = 1.0, False
        for _ in range(30):
            xn = np.clip(x + step * d, lo, hi)
            fn = f(xn)
            if fn <= fx - 1e-4 * abs(grad @ (x - xn)) or fn < fx:
                ok = True
                break
            step *= 0.5
        if not ok:
            break
        converged = np.max(np.abs(xn - x)) < 1e-9
        x, fx = xn, fn
        if converged:
            break
    return x


# --------------------------------------------------------------------------- correspondences

@dataclass
class _Pairs:
    """Two-way correspondences between the posed template X and a mesh P (mesh frame)."""

    t_idx: np.ndarray  # template vertices matched to the mesh (template -> mesh)
    t_target: np.ndarray
    t_normal: np.ndarray  # mesh face normal at the target
    t_w: np.ndarray
    m_idx: np.ndarray  # (n, 3) template vertex ids of the closest template triangle (mesh -> template)
    m_bary: np.ndarray
    m_target: np.ndarray  # mesh vertex positions
    m_normal: np.ndarray  # mesh vertex normal
    m_w: np.ndarray
    median: float


def find_pairs(X, tf, mesh: Surface, mesh_vn, thr, cos_min, t_bmask, m_sub=None, t_sub=None, sides=None) -> _Pairs:
    """Two-way closest-point pairs; ``sides`` = (template labels (Vt,), mesh labels (V,)) keeps
    each labelled vertex on triangles of its own side (see :func:`side_labels`)."""
    t_lab, m_lab = sides if sides is not None else (None, None)
    tn = vertex_normals(X, tf)
    ti = np.arange(len(X)) if t_sub is None else t_sub
    used = np.zeros(len(X), bool)
    used[tf.reshape(-1)] = True
    ti = ti[used[ti]]
    c1 = query_sided(mesh, X[ti], None if t_lab is None else t_lab[ti], m_lab)
    n1 = mesh.face_normals[c1.triangle]
    dot1 = np.einsum("ij,ij->i", tn[ti], n1)
    ok1 = (c1.distance < thr) & (dot1 > cos_min) & ~c1.on_boundary
    tsurf = Surface(X, tf, t_bmask)
    mi = np.arange(len(mesh.v)) if m_sub is None else m_sub
    c2 = query_sided(tsurf, mesh.v[mi], None if m_lab is None else m_lab[mi], t_lab)
    n2 = tsurf.face_normals[c2.triangle]
    dot2 = np.einsum("ij,ij->i", mesh_vn[mi], n2)
    ok2 = (c2.distance < thr) & (dot2 > cos_min) & ~c2.on_boundary
    w1 = np.clip((dot1[ok1] - cos_min) / (1 - cos_min), 0.05, 1.0)
    w2 = np.clip((dot2[ok2] - cos_min) / (1 - cos_min), 0.05, 1.0)
    # equal say for both directions, normalised by count
    w1 = w1 / max(ok1.sum(), 1)
    w2 = w2 / max(ok2.sum(), 1)
    dd = np.concatenate([c1.distance[ok1], c2.distance[ok2]])
    return _Pairs(ti[ok1], c1.point[ok1], n1[ok1], w1, tf[c2.triangle[ok2]], c2.bary[ok2], mesh.v[mi][ok2],
                  mesh_vn[mi][ok2], w2, float(np.median(dd)) if len(dd) else np.inf)


def pair_points(pr: _Pairs, X: np.ndarray):
    """(template points, mesh points, weights) of all pairs at template positions X."""
    src = np.concatenate([X[pr.t_idx], np.einsum("nk,nkd->nd", pr.m_bary, X[pr.m_idx])])
    dst = np.concatenate([pr.t_target, pr.m_target])
    return src, dst, np.concatenate([pr.t_w, pr.m_w])


def subsample(n: int, m: int | None, seed: int = 0) -> np.ndarray | None:
    if m is None or n <= m:
        return None
    return np.sort(np.random.default_rng(seed).choice(n, m, replace=False))


def pose_basis(Y: np.ndarray, c0: np.ndarray) -> np.ndarray:
    """(7, Vt, 3) first-order effect on rig-space points Y (Vt, 3) of a small similarity about
    c0 (3,): rotation vector (3, radians), translation (3, cm), log-scale (1)."""
    d = Y - c0
    z = np.zeros(len(Y))
    rot = [np.stack([z, -d[:, 2], d[:, 1]], 1), np.stack([d[:, 2], z, -d[:, 0]], 1),
           np.stack([-d[:, 1], d[:, 0], z], 1)]  # e_k x d
    tr = [np.broadcast_to(np.eye(3)[k], Y.shape) for k in range(3)]
    return np.stack(rot + tr + [d])


def apply_pose_step(s, R, t, p, c0):
    """Compose the similarity (s, R, t) with the small rig-space step p (7,) of :func:`pose_basis`."""
    from scipy.spatial.transform import Rotation

    Rw = Rotation.from_rotvec(p[:3]).as_matrix()
    k = float(np.exp(p[6]))
    # x_rig -> k Rw (x_rig - c0) + c0 + tau, then the old similarity
    return s * k, R @ Rw, t + s * R @ (c0 + p[3:6] - k * Rw @ c0)


def solve_coeffs(model: RigModel, pr: _Pairs, s, R, t, c, reg, lo, hi, lm_t=None, lm_p=None, lm_w=0.1,
                  beta: float = 0.1, pose: bool = False):
    """One regularised (bounded) least-squares update of the rig coefficients c (K,).

    With ``pose`` the similarity is linearised and solved jointly (Gauss-Newton step);
    returns (c, s, R, t)."""
    B = model.B
    if pose:
        Y = model.shape(c)
        c0 = Y.mean(axis=0)
        B = np.concatenate([B, pose_basis(Y, c0)])
        reg = np.concatenate([reg, np.full(7, 1e-9)])
        lo = np.concatenate([lo, np.full(7, -np.inf)])
        hi = np.concatenate([hi, np.full(7, np.inf)])
        c = np.concatenate([c, np.zeros(7)])
    base = model.neutral
    A, b = normal_eq(B, base, pr, s, R, t, beta)
    H, g = A, b
    if lm_t is not None and len(lm_t):
        tgt = (lm_p - t) @ R / s
        idx = lm_t[:, None]
        Al, bl = _rows(B, base, idx, np.ones((len(lm_t), 1)), tgt, np.zeros_like(tgt),
                       np.full(len(lm_t), lm_w / len(lm_t)), 1.0)
        H, g = H + Al.T @ Al, g + Al.T @ bl
    H = H + np.diag(reg)
    x = bounded_solve(H, g, lo, hi, c)
    if not pose:
        return x, s, R, t
    s, R, t = apply_pose_step(s, R, t, x[-7:], c0)
    return x[:-7], s, R, t


def normal_eq(B, base, pr: _Pairs, s, R, t, beta=0.1):
    """Normal equations (H, g) of the two-way correspondences, in rig space, scaled by s^2."""
    # mesh-frame targets -> rig frame; residuals then scale by 1/s, so weight by s^2 to stay in cm
    tt = (pr.t_target - t) @ R / s
    tn = pr.t_normal @ R
    mt = (pr.m_target - t) @ R / s
    mn = pr.m_normal @ R
    A1, b1 = _rows(B, base, pr.t_idx[:, None], np.ones((len(pr.t_idx), 1)), tt, tn, pr.t_w * s * s, beta)
    A2, b2 = _rows(B, base, pr.m_idx, pr.m_bary, mt, mn, pr.m_w * s * s, beta)
    A = np.concatenate([A1, A2]).astype(np.float32)
    return (A.T @ A).astype(np.float64), np.concatenate([A1, A2]).T @ np.concatenate([b1, b2])
