"""ARKit conventions learned from several artist rigs: per shape, a displacement field on the ICT template.

ICT's 53 expressions carried one-to-one onto a head move the regions and amounts ICT's scans moved.
Artists' ARKit targets differ: localised (bones, sculpted falloffs), often smaller, and their own
idea of each name. A :class:`Convention` is, per ARKit name, one field C (Vt, 3) on the ICT fit
template (rig space, cm) that the head's dense correspondence carries over exactly as it carries
ICT's shapes (:func:`nfrtool.rigfit.blendshapes.blendshape_deltas` with ``shapes=``).

:func:`learn_convention` fits C jointly to every example rig (each head's artist deltas, pulled into
rig space through its :class:`~nfrtool.rigfit.neutral.NeutralFit`) and to ICT's own shape, minimising
the sum over rigs of each rig's *relative L1* error -- sum_v |T_r C - D_r|_v / sum_v |D_r|_v, the score
of ``tools/check_blendshapes.py`` -- plus a smoothness term on C minus ICT's shape. Iteratively
reweighted least squares; each step is one sparse SPD solve (conjugate gradients, Jacobi
preconditioned, warm started). The L1 form is what makes it a consensus: where most rigs keep a
vertex still the field is exactly still there, and where the rigs disagree on an amount it takes the
(weighted) median amount, which costs least when the next head's convention is unknown.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from nfrtool.core.errors import NfrError
from nfrtool.core.progress import progress_bar
from nfrtool.exchange.names import AU_NAMES, ict_to_arkit_name
from nfrtool.geometry.mesh import edges_with_counts
from nfrtool.rigfit.neutral import NeutralFit
from nfrtool.rigfit.solve import falloff_weights, uniform_laplacian

__all__ = ["Convention", "ConventionParams", "ProportionParams", "RigExample", "default_convention",
           "learn_convention", "proportion_scale", "template_operator"]

#: the packaged convention (learned by ``benchmarks/conventions.py --write-asset``)
ASSET = Path(__file__).resolve().parents[1] / "assets" / "conventions" / "arkit-convention.npz"


@dataclass(frozen=True)
class ConventionParams:
    """Tunables of :func:`learn_convention`.

    smooth: weight of |L (C - E)|^2 (uniform template Laplacian, E = ICT's shape) relative to the mean
    data weight; ict_weight: ICT's own shapes count as this many rigs; iters: IRLS steps; eps: the
    IRLS floor of a residual, as a fraction of the rig's mean displacement length; near, far (cm): the
    correspondence falloff of :func:`nfrtool.rigfit.blendshapes.blendshape_deltas` (vertices beyond
    ``far`` from the fitted template carry nothing); cg_iters, cg_tol: each step's solve; rings: the
    unknowns are the template vertices some rig reaches, grown by this many rings (ICT's shape beyond);
    post_smooth: the learned difference from ICT's shape is then diffused, (I + post_smooth L^T L)^-1
    (uniform template Laplacian): the per-vertex L1 consensus switches between rigs from vertex to
    vertex, which crumpled the ARKit face mesh's jawOpen and smile (0 = off; 30: its jawOpen 6 -> 0
    edges stretched over 3x, median 0.697 -> 0.707); still_weight: "doing nothing" (C = 0) counts as
    this many more rigs, with ICT's L1 size: where the rigs disagree on whether a vertex moves, or by
    how much, the field takes the smaller (an unseen artist's shape may be more local and smaller than
    any example's, and the score punishes an overshoot without bound but a shortfall by at most 1).
    Off: leave-one-out (``benchmarks/conventions.py --still-weight W``, median per held-out head, ARKit
    face mesh / Rocketbox / sloth) 0: 0.800 / 1.699 / 1.233; 1: 0.853 / 1.497 / 1.076; 3: 0.897 / 1.077 /
    1.014. It trades the head like ICT for the ones unlike it, and moves every head towards doing
    nothing (1.0); the best-gain medians stay 0.74-0.82 / 0.99 / 1.00, so the shapes are no better placed.
    """

    smooth: float = 1.0
    ict_weight: float = 1.0
    iters: int = 10
    eps: float = 0.02
    near: float = 0.3
    far: float = 1.5
    cg_iters: int = 150
    cg_tol: float = 1e-7
    rings: int = 3
    post_smooth: float = 30.0
    still_weight: float = 0.0


@dataclass(frozen=True)
class ProportionParams:
    """How far a head's exported shapes move relative to its own proportions (:func:`proportion_scale`).

    ICT's expressions are one set of displacements for every identity; carried onto a head they move as
    far as on ICT's generic face, scaled only by the head's overall size. A head whose features are
    smaller than that face's (a stylised snout, a game avatar's small mouth) moves them as far as a large
    face would. Each template vertex's displacements are scaled by how large the fitted identity is
    there against ICT's generic face at the fit's overall scale: the mean log ratio of its edges'
    lengths (each within ``edge_clip``), diffused by (I + smooth L^T L)^-1 (uniform template Laplacian),
    within ``clip``: at most 1, so no head's shapes move farther than on ICT's face (the score punishes
    an overshoot without bound; uncapped, MediaPipe's canonical face, whose mouth the identity fit makes
    larger than ICT's, went from 57 to 84 edges stretched over 3x in its 53 shapes, capped 65). The
    learned conventions are learned and applied per unit of that scale. ``on`` False: 1 everywhere.
    Measured (``benchmarks/conventions.py``, median per head, ARKit face mesh / Rocketbox / sloth): ICT's
    shapes one-to-one 0.606 / 2.334 / 1.592 -> 0.607 / 2.235 / 1.420; leave-one-out 0.800 / 1.699 / 1.233 ->
    0.792 / 1.628 / 1.124; packaged 0.679 / 0.728 / 1.233 -> 0.659 / 0.712 / 1.124 (the sloth held out).
    Uncapped: leave-one-out 0.793 / 1.618 / 1.124.
    ``deform`` (what the ICT inverse rig's weights mean) keeps ICT's exact deltas.
    """

    on: bool = True
    smooth: float = 20.0
    clip: tuple = (0.2, 1.0)
    edge_clip: tuple = (0.2, 5.0)


PROPORTIONS = ProportionParams()


def proportion_scale(fit: NeutralFit, rig, params: ProportionParams | None = None) -> np.ndarray:
    """(Vt,) the fitted identity's local size at each template vertex against ICT's generic face
    (``rig.neutral``) at the fit's overall ``scale`` (see :class:`ProportionParams`); 1 for ICT's generic
    face itself. ``params`` None: :data:`PROPORTIONS`."""
    params = PROPORTIONS if params is None else params
    G = np.asarray(rig.neutral, np.float64)
    Vt = len(G)
    if not params.on:
        return np.ones(Vt)
    F = np.asarray(rig.faces, np.int64)
    X = np.asarray(fit.model_vertices, np.float64)
    e, _ = edges_with_counts(F)
    lg = np.linalg.norm(G[e[:, 0]] - G[e[:, 1]], axis=1) * float(fit.scale)
    r = np.linalg.norm(X[e[:, 0]] - X[e[:, 1]], axis=1) / np.maximum(lg, 1e-12)
    lr = np.log(np.clip(r, *params.edge_clip))
    acc = np.bincount(e[:, 0], lr, Vt) + np.bincount(e[:, 1], lr, Vt)
    cnt = np.bincount(e[:, 0], None, Vt) + np.bincount(e[:, 1], None, Vt)
    lv = acc / np.maximum(cnt, 1)
    if params.smooth > 0:
        Lu = uniform_laplacian(F, Vt)
        lv = spla.splu((sp.eye(Vt) + params.smooth * (Lu.T @ Lu)).tocsc()).solve(lv)
    return np.exp(np.clip(lv, *np.log(params.clip)))


@dataclass
class RigExample:
    """One artist-rigged head: its neutral ``fit`` (canonical frame) and ``deltas`` {ARKit name (any
    case): (V, 3) canonical-frame cm displacements of the fitted mesh's vertices}; ``name`` for reports."""

    fit: NeutralFit
    deltas: dict
    name: str = ""


def template_operator(fit: NeutralFit, near: float = 0.3, far: float = 1.5) -> sp.csr_matrix:
    """(V, Vt) sparse: template fields -> the fitted mesh's vertices (barycentric on each vertex's
    closest fitted-template triangle, faded to 0 between ``near`` and ``far`` cm away)."""
    idx = fit.faces[fit.triangle]
    w = fit.bary * falloff_weights(fit.distance, near, far)[:, None]
    rows = np.repeat(np.arange(len(idx)), 3)
    return sp.csr_matrix((w.reshape(-1), (rows, idx.reshape(-1))), shape=(len(idx), int(fit.vertices.shape[0])))


def _arkit_key(name: str) -> str:
    return name.lower().replace("_", "")


def _ict_slots() -> dict[str, list[int]]:
    """{lower-case ARKit name: the ICT slots (1 or 2) it feeds}."""
    slots: dict[str, list[int]] = {}
    for i, n in enumerate(AU_NAMES):
        slots.setdefault(ict_to_arkit_name(n).lower(), []).append(i)
    return slots


def rig_checksum(rig) -> str:
    """A short hash of the fit template (vertex count and rounded neutral) a convention belongs to."""
    v = np.round(np.asarray(rig.neutral, np.float64), 3)
    return hashlib.sha1(v.tobytes() + np.asarray(rig.faces, np.int64).tobytes()).hexdigest()[:16]


@dataclass
class Convention:
    """Per ICT slot a field (53, Vt, 3) float32 on the ICT fit template (rig space, cm): what each
    shape moves on the template. ``learned`` (53,) bool: slots fitted to artist rigs (the others are
    ICT's own shape); ``sources``: the rigs it was learned from; ``checksum``: :func:`rig_checksum`."""

    fields: np.ndarray
    learned: np.ndarray
    sources: list = field(default_factory=list)
    checksum: str = ""
    params: dict = field(default_factory=dict)

    def save(self, path: str | Path) -> Path:
        """Write the convention, compressed, fields as float16 (cm: 1e-3 relative, far below a
        blendshape's 0.3 mm noise floor)."""
        from nfrtool.core.fs import save_npz

        return save_npz(path, compressed=True, fields=self.fields.astype(np.float16), learned=self.learned,
                        sources=np.asarray(self.sources, dtype=str), checksum=np.asarray(self.checksum),
                        params=np.asarray(repr(self.params)))

    @classmethod
    def load(cls, path: str | Path) -> Convention:
        """Read a convention file; NfrError naming the file when it is missing or broken."""
        try:
            with np.load(path, allow_pickle=False) as z:
                return cls(np.asarray(z["fields"], np.float32), np.asarray(z["learned"], bool),
                           [str(s) for s in z["sources"]], str(z["checksum"]), {"repr": str(z["params"])})
        except (OSError, KeyError, ValueError) as err:
            raise NfrError(f"{path}: not a readable ARKit convention file ({err})") from err

    def matches(self, rig) -> bool:
        """Whether the fields belong to this fit template."""
        return self.fields.shape[1] == len(rig.neutral) and self.checksum == rig_checksum(rig)


_DEFAULT: dict = {}


def default_convention(rig) -> Convention | None:
    """The packaged convention when it belongs to ``rig``'s template (else None: ICT's shapes are used)."""
    key = rig_checksum(rig)
    if key not in _DEFAULT:
        conv = Convention.load(ASSET) if ASSET.exists() else None
        _DEFAULT[key] = conv if conv is not None and conv.matches(rig) else None
    return _DEFAULT[key]


@dataclass
class _Term:
    """One rig's data for one name: operator T (V, Vt), rig-space target D (V, 3), its L1 size N."""

    T: sp.csr_matrix
    D: np.ndarray
    N: float


def _terms(examples: list[RigExample], key: str, ops: list[sp.csr_matrix]) -> list[_Term]:
    out = []
    for ex, T in zip(examples, ops):
        d = {_arkit_key(k): v for k, v in ex.deltas.items()}.get(key)
        if d is None:
            continue
        D = np.asarray(d, np.float64) @ ex.fit.rotation / ex.fit.scale  # canonical -> rig space
        D = D * (np.asarray(T.sum(axis=1)).ravel() > 0)[:, None]  # only where the template reaches
        N = float(np.linalg.norm(D, axis=1).sum())
        if N > 0:
            out.append(_Term(T, D, N))
    return out


def _irls(E: np.ndarray, terms: list[_Term], LtL: sp.csr_matrix, prm: ConventionParams,
          A_graph: sp.csr_matrix) -> np.ndarray:
    """The field C (Vt, 3) minimising sum_r |T_r C - D_r|_1 / N_r + ict_weight |C - E|_1 / N_E
    + smooth |L (C - E)|^2 (see the module docstring). Solved for R = C - E on the template vertices
    some rig reaches (grown by ``rings`` rings of ``A_graph``); R = 0 elsewhere, where nothing but ICT
    speaks (exactly the optimum there)."""
    Vt = len(E)
    reach = np.zeros(Vt, bool)
    for t in terms:
        reach |= np.asarray(abs(t.T).sum(axis=0)).ravel() > 0
    for _ in range(prm.rings):
        reach |= (A_graph @ reach.astype(np.float64)) > 0
    S = np.flatnonzero(reach)
    NE = max(float(np.linalg.norm(E, axis=1).sum()), 1e-12)
    TS = [t.T[:, S].tocsr() for t in terms]
    TSt = [T.T.tocsr() for T in TS]
    res0 = [t.D - t.T @ E for t in terms]  # what the rig wants beyond ICT's shape
    LSS = LtL[S][:, S].tocsr()
    R = np.zeros((len(S), 3))
    s = 0.0
    for it in range(prm.iters + 1):  # step 0: least squares (IRLS from C = E would stay at E)
        A = sp.csr_matrix((len(S), len(S)))
        rhs = np.zeros((len(S), 3))
        for t, T, Tt, b in zip(terms, TS, TSt, res0):
            floor = prm.eps * t.N / len(t.D)
            r = np.linalg.norm(T @ R - b, axis=1) if it else np.full(len(t.D), t.N / len(t.D))
            om = 1.0 / (t.N * np.maximum(r, floor))
            A = A + Tt @ sp.diags(om) @ T
            rhs += Tt @ (om[:, None] * b)
        r = np.linalg.norm(R, axis=1) if it else np.full(len(S), NE / Vt)
        A = A + sp.diags(prm.ict_weight / (NE * np.maximum(r, prm.eps * NE / Vt)))
        if prm.still_weight > 0:  # |C|_1 = |R + E|_1: doing nothing as one more voter
            c = np.linalg.norm(R + E[S], axis=1) if it else np.full(len(S), NE / Vt)
            om0 = prm.still_weight / (NE * np.maximum(c, prm.eps * NE / Vt))
            A = A + sp.diags(om0)
            rhs -= om0[:, None] * E[S]
        if not it:  # the smoothness scale: the least-squares step's mean data weight, then fixed
            s = float(A.diagonal().mean()) * prm.smooth
        A = (A + s * LSS).tocsr()
        M = sp.diags(1.0 / np.maximum(A.diagonal(), 1e-300))
        for j in range(3):
            R[:, j], _ = spla.cg(A, rhs[:, j], x0=R[:, j], rtol=prm.cg_tol, maxiter=prm.cg_iters, M=M)
    C = E.copy()
    C[S] += R
    return C


def learn_convention(examples: list[RigExample], rig, params: ConventionParams | None = None,
                     progress: bool = True, proportions: ProportionParams | None = None) -> Convention:
    """Fit one field per ARKit name to the ``examples`` and ICT's ``rig`` (see the module docstring):
    a :class:`Convention`. Names no example has keep ICT's shape. ``browInnerUp`` / ``cheekPuff``
    (one ARKit name, two ICT slots) are learned whole and split by ICT's own left/right shares."""
    prm = ConventionParams() if params is None else params
    Vt = len(rig.neutral)
    Lu = uniform_laplacian(rig.faces, Vt)
    LtL = (Lu.T @ Lu).tocsr()
    A_graph = (abs(Lu) > 0).astype(np.float64).tocsr()
    ops = [template_operator(ex.fit, prm.near, prm.far) @ sp.diags(proportion_scale(ex.fit, rig, proportions))
           for ex in examples]  # fields per unit of each head's own proportions
    E_all = np.asarray(rig.expression, np.float64)
    fields = E_all.astype(np.float32).copy()
    learned = np.zeros(len(E_all), bool)
    for key, slots in progress_bar(list(_ict_slots().items()), desc="convention", disable=not progress):
        terms = _terms(examples, key, ops)
        if not terms:
            continue
        E = E_all[slots].sum(axis=0)
        C = _irls(E, terms, LtL, prm, A_graph)
        if len(slots) == 1:
            fields[slots[0]] = C
        else:  # split by ICT's per-vertex shares of the pair
            mag = np.stack([np.linalg.norm(E_all[i], axis=1) for i in slots])
            share = np.where(mag.sum(0) > 0, mag / np.maximum(mag.sum(0), 1e-300), 1.0 / len(slots))
            for i, sh in zip(slots, share):
                fields[i] = C * sh[:, None]
        learned[slots] = True
    if prm.post_smooth > 0:
        lu = spla.splu((sp.eye(Vt) + prm.post_smooth * LtL).tocsc())
        for k in np.flatnonzero(learned):
            fields[k] = E_all[k] + lu.solve(fields[k] - E_all[k])
    return Convention(fields, learned, [ex.name for ex in examples], rig_checksum(rig),
                      {k: getattr(prm, k) for k in prm.__dataclass_fields__})
