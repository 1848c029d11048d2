"""Mesh standardization: make any face mesh look like NFR's training template.

Pipeline (paper, "Data Augmentation and Standardization"; every step is reported):

1. optional decimation of huge inputs (fast-simplification; surviving original vertices only);
2. repair with pymeshlab: duplicate and unreferenced vertices, null and duplicate faces,
   non-manifold edges and vertices, coherent orientation. Original vertex indices ride
   along as a custom per-vertex scalar attribute, so every output vertex knows its input
   vertex (:attr:`StandardizeReport.kept_vertices`);
3. interior and floating parts: connected components that are small relative to the
   largest or hidden from outside (pymeshlab's CPU ambient occlusion) are dropped:
   eyeballs, teeth, tongue, eyelashes, floating scan shells;
4. canonical frame: units to centimetres, centring, orientation from PCA and the
   identity frame (24 axis rotations each) refined by a staged symmetric similarity ICP against
   the ICT ``high`` template (centred at its mean; face looking +z, up +y), plus a top-crop
   search for busts. Every distinct pose found is judged on the whole input by the same score:
   how well it covers the template's face core, its median fit, and independent evidence of the
   face — the depth relief of nose, eye sockets and mouth (front-most depth on a grid, quadratic
   trend removed, correlated with the template's; a sphere, a box or the back of a head has
   none). The lowest score wins; ``report.confidence`` says how clearly (relief and margin over
   the best other orientation), below 0.5 a warning names the ``--front/--up`` fix, and a mesh
   with no face evidence is refused (MeshError). ``up``/``front`` fix the axes;
5. eye and mouth cut: the template's eye and mouth openings (boundary loops), nudged
   locally onto the input, are projected in the front (xy) view; input faces inside an
   opening (and, within a larger margin, faces hidden by ambient occlusion: mouth bag,
   eye sockets) are removed, and only the outer surface is kept. Openings the input
   already has are left alone. ``cut_mask`` removes given vertices instead.

Large scans (more than :data:`LARGE_FACES` triangles): the ambient occlusion and the face landmarks'
renders run on a proxy, the input decimated to :data:`PROXY_FACES` triangles whose vertices are input
vertices (fast-simplification; each proxy vertex is an input vertex, each other input vertex takes the
inverse-distance mean occlusion of its nearest proxy vertices of its own part); repair, parts, pose, cut
and the output stay on the whole mesh, so the output is the full-resolution mesh and its ids are exact.
A step bar shows the progress (``report.repair["proxy"]`` says what the proxy was used for).

The output is ``standardized = report.apply(user_vertices)``, i.e.
``matrix @ [x, 1]`` on the kept vertices; :meth:`StandardizeReport.to_user` maps results
back. Sequences reuse one report on every frame (shared topology).
"""
from __future__ import annotations

import contextlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from nfrtool.core.errors import MeshError, NfrError, UsageError
from nfrtool.core.progress import Steps, warn
from nfrtool.exchange.mesh import Mesh
from nfrtool.exchange.units import units_scale
from nfrtool.faces.facekit import FaceKit
from nfrtool.geometry.align import apply_matrix, similarity_matrix
from nfrtool.geometry.mesh import (
    boundary_loops,
    connected_components,
    face_areas,
    face_centroids,
    face_normals,
    used_vertices,
)
from nfrtool.geometry.remesh import decimate_survivors
from nfrtool.standardize.axes import Pose
from nfrtool.standardize.cut import (
    component_filter,
    component_filter_small_hidden,
    count_facial_loops,
    cut_openings,
    load_cut_mask,
    subset,
)
from nfrtool.standardize.facefind import (
    entry_points,
    find_face,
    landmark_confidence,
    points_entry,
    snap_to_openings,
    trusted_landmarks,
)
from nfrtool.standardize.params import ALIGN, CUT, FACE_FIND, FACE_SIZE
from nfrtool.standardize.pose import align_pose, pose_confidence
from nfrtool.standardize.repair import ambient_occlusion, decimate, repair_mesh
from nfrtool.standardize.report import StandardizeReport
from nfrtool.standardize.template import StdTemplate, ict_template

#: inputs with more triangles than this are standardized with a decimated proxy for the ambient occlusion
#: and the face landmarks (see the module docstring); meshes up to this size take the plain path
LARGE_FACES = 300_000
#: the proxy's triangles
PROXY_FACES = 150_000
#: inputs with more triangles than this show a step bar (on stderr, unless quiet)
STEP_BAR_FACES = 200_000


def standardize_mesh(mesh: Mesh, template: StdTemplate | None = None, units: str = "auto",
                     up: str | None = None, front: str | None = None, cut: str = "auto",
                     cut_mask=None, max_faces: int | None = None,
                     facekit: FaceKit | str | Path | None = None, quiet: bool = False, *,
                     pose: Pose | None = None, proxy_faces: int | None = None,
                     steps: Steps | None = None) -> tuple[Mesh, StandardizeReport]:
    """Standardize one face mesh (see module docstring). Returns (Mesh in cm, template frame; report).

    units: 'mm'|'cm'|'m'|'auto'; up/front: axis overrides in the input frame ('+y', '-z', ...), or
    ``pose`` (:class:`~nfrtool.standardize.axes.Pose`, the same as one value; not with up/front);
    cut: 'auto' (cut eyes/mouth) or 'none'; cut_mask: vertex indices (array or file of
    integers / JSON list) to remove instead of the automatic cut; max_faces: decimate larger
    inputs first (the output keeps original vertices only, so the mapping stays exact).
    ``proxy_faces``: the large-scan proxy's triangles (None: :data:`PROXY_FACES` above :data:`LARGE_FACES`
    input triangles, else none; 0: never a proxy); ``steps``: a :class:`~nfrtool.core.progress.Steps` bar
    to show the steps on (None: one of its own, shown above :data:`STEP_BAR_FACES` input triangles).
    Warnings (poor fit, odd size) go to ``report.warnings`` and, unless ``quiet``, to stderr. A mesh
    that does not look like a face, or whose pose is uncertain, raises MeshError asking for the
    front/up axes (unless they are given).
    """
    if cut not in ("auto", "none"):
        raise UsageError(f"cut must be 'auto' or 'none', not {cut!r}")
    tpl = template if template is not None else ict_template(facekit)
    path = None if mesh.path is None else str(mesh.path)
    V0 = np.asarray(mesh.vertices, np.float64)
    F0 = np.asarray(mesh.faces, np.int64)
    rep = StandardizeReport(path=path, n_vertices_in=len(V0), n_faces_in=len(F0))
    axes = Pose.of(pose, front=front, up=up)
    k_units, uname = units_scale(units, V0[used_vertices(F0, len(V0))] if len(F0) else V0)
    rep.units, rep.units_factor = uname, float(k_units)
    own_bar = steps is None
    n_work = min(len(F0), max_faces) if max_faces is not None else len(F0)
    if proxy_faces is None:
        proxy_faces = PROXY_FACES if n_work > LARGE_FACES else 0
    names = (["proxy"] if proxy_faces else []) + ["repair", "parts", "landmarks", "pose", "cut", "report"]
    if steps is None:
        steps = Steps(f"standardize {Path(path).name if path else 'mesh'}", names,
                      disable=quiet or len(F0) <= STEP_BAR_FACES)
    else:  # the caller's bar (e.g. with its read and write steps): these steps join it, the caller closes it
        steps.names += [n for n in names if n not in steps.names]
        steps.total_changed()
    with steps if own_bar else contextlib.nullcontext():
        v, f, vid, fid, ao, px = _clean(V0, F0, max_faces, rep, path, int(proxy_faces), steps)
        err = _align(v, f, tpl, k_units, units, axes, rep, path, whole=(V0, F0) if px is None else px.whole,
                     proxy=None if px is None else px.clean, steps=steps)
        del px
        steps.next("cut")
        x = apply_matrix(rep.M, v)
        # outward orientation: normals point away from the head centre
        if float(np.sum(face_areas(x, f) * np.einsum("ij,ij->i", face_normals(x, f), face_centroids(x, f)))) < 0:
            f = f[:, [0, 2, 1]]
            rep.repair["flipped_orientation"] = True
        x, f, vid, fid = _cut(x, f, vid, fid, ao, tpl, cut, cut_mask, len(V0), rep, path)
        steps.next("report")
        _finish(x, f, vid, fid, tpl, units, err, rep)
    for w in rep.warnings if not quiet else ():
        warn(f"{path or 'mesh'}: standardization: {w}")
    uv, fuv = carried_uvs(mesh, F0, rep)
    out = Mesh(x, f, uv=uv, face_uv=fuv, path=mesh.path, meta={"standardize": rep})
    return out, rep


def _clean(V0: np.ndarray, F0: np.ndarray, max_faces: int | None, rep: StandardizeReport, path,
           proxy_faces: int = 0, steps: Steps | None = None):
    """Steps 1-3: decimation, floating parts, repair, components -> (v, f, vid, fid, ambient occlusion,
    proxy). ``proxy_faces``: the large-scan path, the occlusion from a :class:`_Proxy` of that many
    triangles (returned, with ``clean`` set; else None)."""
    steps = steps or Steps("", [], disable=True)
    v, f = V0, F0
    vid = np.arange(len(V0), dtype=np.int64)
    fid = np.arange(len(F0), dtype=np.int64)
    if max_faces is not None and len(F0) > max_faces:
        fd, _ = decimate(V0, F0, int(max_faces))
        rep.decimated_from = len(F0)
        f = fd
        fid = np.full(len(f), -1, np.int64)  # decimated faces have no input face
    px = None
    if proxy_faces and len(f) > proxy_faces:
        steps.next("proxy")
        px = _Proxy(v, f, proxy_faces)
        ao_in = px.occlusion()  # per input vertex
    steps.next("repair")
    # pre-merge floating parts (eyelashes etc. that touch the face only at duplicate
    # vertices): hidden and small components of the input's own topology
    ao0 = ambient_occlusion(v, f) if px is None else ao_in
    keep = component_filter_small_hidden(v, f, ao0)
    n_drop_pre = int((~keep).sum())
    if n_drop_pre:
        v, f, vid, fid, used = subset(v, f, vid, fid, keep)
        ao0 = ao0[used]
    v, f, vid, fid, rep.repair = repair_mesh(v, f, vid, fid, V0)
    if len(f) == 0:
        raise MeshError("no usable faces after repair", path)
    steps.next("parts")
    ao = ambient_occlusion(v, f) if px is None else ao_in[vid]
    keep = component_filter(v, f, ao)
    n_before = connected_components(f, len(v))[0]
    rep.removed_component_faces = int((~keep).sum()) + n_drop_pre
    v, f, vid, fid, used = subset(v, f, vid, fid, keep)
    ao = ao[used]
    rep.removed_components = n_before - connected_components(f, len(v))[0] + (1 if n_drop_pre else 0)
    if px is not None:
        px.on(v, f, vid)
        rep.repair["proxy"] = {"faces": int(len(px.faces)), "from_faces": int(len(px.f_in)),
                               "used_for": ["ambient occlusion", "face landmarks"]}
    return v, f, vid, fid, ao, px


class _Proxy:
    """A large scan's proxy: (v, f) decimated to about ``n_faces`` triangles (fast-simplification) over
    surviving input vertices ``ids`` (proxy vertex i is input vertex ``ids[i]``); ``whole`` its
    (vertices, faces), and after :meth:`on` ``clean`` the same on the cleaned mesh's kept parts."""

    def __init__(self, v: np.ndarray, f: np.ndarray, n_faces: int):
        fd = decimate_survivors(v, f, int(n_faces))  # faces in input vertex ids
        self.v_in, self.f_in = v, f
        self.ids = used_vertices(fd, len(v))
        remap = np.full(len(v), -1, np.int64)
        remap[self.ids] = np.arange(len(self.ids))
        self.faces = remap[fd]
        self.vertices = v[self.ids]
        self.whole = (self.vertices, self.faces)
        self.clean: tuple | None = None

    def occlusion(self, k: int = 4) -> np.ndarray:
        """Ambient occlusion (as :func:`ambient_occlusion`) per input vertex: the proxy's own at its
        vertices; elsewhere the inverse-distance mean over its ``k`` nearest proxy vertices in the same
        connected part (the nearest at all where the decimation left that part none). Smooth: the
        nearest vertex alone, or the most visible of the k, leave specks of hidden faces that the cut
        opens as small holes (70k-triangle head, 20k proxy: 12 boundary loops against the plain path's 5;
        this: 5, and 0.8 % more faces kept)."""
        from scipy.spatial import cKDTree

        ao_p = ambient_occlusion(self.vertices, self.faces)
        _, lab = connected_components(self.f_in, len(self.v_in))
        d, j = cKDTree(self.vertices).query(self.v_in, k=k)
        same = lab[self.ids][j] == lab[:, None]
        w = np.where(same, 1.0 / np.maximum(d, 1e-12), 0.0)
        out = (w * ao_p[j]).sum(axis=1) / np.maximum(w.sum(axis=1), 1e-300)
        out = np.where(same.any(axis=1), out, ao_p[j[:, 0]])
        out[self.ids] = ao_p
        return out

    def on(self, v: np.ndarray, f: np.ndarray, vid: np.ndarray) -> None:
        """Sets ``clean``: the proxy on the cleaned mesh (v, f), whose vertex i is input vertex ``vid[i]``,
        at cleaned vertices' positions; a proxy vertex that repair merged into another input vertex is
        found by its position; proxy faces on dropped parts are dropped (none left: ``clean`` stays None)."""
        from scipy.spatial import cKDTree

        to_clean = np.full(len(self.v_in), -1, np.int64)
        to_clean[vid] = np.arange(len(vid))
        m = to_clean[self.ids]
        lost = np.flatnonzero(m < 0)
        if len(lost):
            span = float(np.max(np.ptp(v, axis=0))) or 1.0
            d, j = cKDTree(v).query(self.vertices[lost])
            m[lost] = np.where(d <= 1e-9 * span, j, -1)
        fp = m[self.faces]
        fp = fp[np.all(fp >= 0, axis=1)]
        if len(fp) == 0:  # nothing of the proxy on the kept parts: the landmarks look at the whole mesh
            return
        used = used_vertices(fp, len(v))
        remap = np.full(len(v), -1, np.int64)
        remap[used] = np.arange(len(used))
        self.clean = (v[used], remap[fp])


def _align(v, f, tpl: StdTemplate, k_units: float, units: str, axes: Pose, rep: StandardizeReport,
           path, whole: tuple | None = None, proxy: tuple | None = None, steps: Steps | None = None) -> float:
    """Step 4: the pose (from the face's landmarks where the runtime is installed, else the search),
    its confidence and the refusals; fills the report's pose, rotation, translation and matrix.
    ``whole``: the input's (vertices, faces) with every part, for the landmarks' second look.
    ``proxy``: (vertices, faces) the landmarks are found on instead of (v, f) (a large scan's).
    Returns the median fit (cm)."""
    steps = steps or Steps("", [], disable=True)
    fixed = axes.fixed
    ext = float(np.max(np.ptp(v[used_vertices(f, len(v))], axis=0))) * k_units if len(f) else 0.0
    lo, hi = FACE_SIZE.explicit_extent_cm
    if units != "auto" and not lo < ext < hi:  # the given units make it no face-sized thing
        raise MeshError(f"does not look like a face in units {units}: {ext:.3g} cm across (a face with some "
                        f"head is {lo:g}-{hi:g} cm); check the units (or units auto)", path)
    steps.next("landmarks")
    lv, lf = (v, f) if proxy is None else proxy
    lmk, inits, rep.landmarks = find_face(lv, lf, tpl, k_units, (axes.front_vector, axes.up_vector), path,
                                          whole=whole)
    if rep.landmarks.get("warning"):
        rep.warnings.append(rep.landmarks["warning"])
    steps.next("pose")
    pose, cands = align_pose(v, f, tpl, k_units, units == "auto", axes, inits=inits)
    s, R, t, err = pose.s, pose.R, pose.t, pose.fit_cm
    rep.scale, rep.fit_error_cm = float(s), err
    rep.pose = {**pose.summary(), "face_evidence": round(pose.evidence, 3)}
    rep.pose_candidates = [c.summary() for c in cands[:4]]
    rep.confidence, other = pose_confidence(pose, cands)
    if lmk is not None:
        rep.confidence = landmark_confidence(lmk, rep.landmarks, tpl, s * k_units, R, t, inits[0][1])
    if pose.evidence < ALIGN.face_min_evidence or pose.fit_cm > ALIGN.face_max_fit_cm:
        what = (f"no face found (nose, eye and mouth relief {pose.relief_scaled:.2f}, template face coverage "
                f"{pose.coverage_cm:.2f} cm, fit {pose.fit_cm:.2f} cm)")
        # with the user's axes, or a face the landmark model placed (its confidence decides below),
        # it is taken as a face, with a warning: relief and coverage are measured against ICT's
        # proportions, which a stylised head does not have
        if not fixed and (lmk is None or lmk.source != "landmarks"):
            raise MeshError(f"does not look like a face: {what}; if it is one, give its front/up axes", path)
        rep.warnings.append(f"{what}: is the mesh a face?")
    if rep.confidence < FACE_FIND.refuse_below and not fixed:
        hint = (f"give its axes, e.g. front {other.summary()['front']} up {other.summary()['up']} if that is it"
                if other is not None and lmk is None else "give its front/up axes")
        raise MeshError(f"uncertain pose (confidence {rep.confidence:.2f}): the face looks {rep.pose['front']}, up "
                        f"{rep.pose['up']}?; nothing written: {hint}", path)
    if rep.confidence < ALIGN.confidence_warn:
        rep.warnings.append(f"low confidence {rep.confidence:.2f} with the given --front/--up "
                            f"(landmarks: {rep.landmarks.get('source')}, score {rep.landmarks.get('score', 0):.2f})")
    rep.rotation = R.tolist()
    rep.translation = t.tolist()
    rep.matrix = similarity_matrix(s * k_units, R, t).tolist()
    return err


def _snap_landmarks(x: np.ndarray, f: np.ndarray, rep: StandardizeReport) -> None:
    """The report's landmarks moved onto the surface's own eye openings (canonical ``x``, ``f``;
    :func:`~nfrtool.standardize.facefind.snap_to_openings`); the report's ``landmarks`` says which."""
    pts = (rep.landmarks or {}).get("points_68")
    if not FACE_FIND.snap_openings or not pts or len(pts) != 68:
        return
    P, done = snap_to_openings(entry_points(pts), x, f)
    if done:
        rep.landmarks["points_68"] = points_entry(P)
        rep.landmarks["snapped_to_openings"] = done


def _cut(x, f, vid, fid, ao, tpl: StdTemplate, cut: str, cut_mask, n_in: int, rep: StandardizeReport, path):
    """Step 5: the eye/mouth cut (or the user's cut mask) -> (x, f, vid, fid)."""
    if cut_mask is not None:
        idx = load_cut_mask(cut_mask)
        if len(idx) and (idx.min() < 0 or idx.max() >= n_in):
            if isinstance(cut_mask, (str, Path)):  # a file's content: bad data naming the file
                raise NfrError(f"cut mask index out of range (0..{n_in - 1})", cut_mask)
            raise UsageError(f"cut mask index out of range (0..{n_in - 1})")
        drop_v = np.isin(vid, idx)
        rm = np.any(drop_v[f], axis=1)
        rep.cut_mask_vertices = int(len(np.unique(idx)))
        rep.cut_faces = int(rm.sum())
        rep.openings = {"mask": "cut"}
    elif cut == "auto":
        _snap_landmarks(x, f, rep)
        lm = trusted_landmarks(rep.landmarks)
        placed: list = []
        rm, rep.openings = cut_openings(x, f, ao, tpl, landmarks=lm, placed=placed)
        if placed:
            rep.landmarks["cuts_placed"] = placed  # the openings the template's placement missed
        rep.cut_faces = int(rm.sum())
    else:
        rm = np.zeros(len(f), bool)
    if rm.any():
        x, f, vid, fid, used = subset(x, f, vid, fid, ~rm)
        keep = component_filter(x, f, None, min_area=CUT.post_cut_min_area)
        x, f, vid, fid, used = subset(x, f, vid, fid, keep)
    if len(f) == 0:
        raise MeshError("nothing left after standardization (wrong up/front axes or cut mask?)", path)
    return x, f, vid, fid


def _finish(x, f, vid, fid, tpl: StdTemplate, units: str, err: float, rep: StandardizeReport) -> None:
    """Step 6: the report's counts, loops, size and the size/fit/units warnings."""
    loops = boundary_loops(f)
    rep.n_boundary_loops = len(loops)
    rep.n_cut_loops = count_facial_loops(x, loops, tpl)
    rep.kept_vertices = vid
    rep.kept_faces = fid
    rep.faces = f
    rep.n_vertices_out, rep.n_faces_out = len(x), len(f)
    rep.size_cm = np.ptp(x, axis=0).round(3).tolist()
    ext = float(np.max(np.ptp(x, axis=0)))
    lo, hi = FACE_SIZE.output_extent_cm
    if not lo < ext < hi:
        rep.warnings.append(f"implausible size after standardization ({ext:.1f} cm): check --units")
    if err > ALIGN.poor_fit_cm:
        rep.warnings.append(f"poor fit to the template (median {err:.2f} cm): check --up/--front")
    s_lo, s_hi = FACE_SIZE.explicit_units_scale
    if units != "auto" and not s_lo <= rep.scale <= s_hi:
        rep.warnings.append(f"the face fitted at {rep.scale:.3g}x its size in the given --units {units}: "
                            "the units are probably wrong (or try --units auto)")


def carried_uvs(mesh: Mesh, faces_in: np.ndarray, rep: StandardizeReport) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The input's texture coordinates on the standardized faces: (uv (T, 2), face_uv (F', 3)) or (None, None).

    Each kept face takes its input face's UV corners, matched corner by corner through
    ``kept_vertices`` (repair may have re-oriented a face).
    """
    if mesh.uv is None or mesh.face_uv is None or len(rep.kept_faces) == 0:
        return None, None
    fid = np.asarray(rep.kept_faces, np.int64)
    src = np.asarray(faces_in, np.int64)[fid]  # (F', 3) input vertex ids
    want = np.asarray(rep.kept_vertices, np.int64)[np.asarray(rep.faces, np.int64)]  # (F', 3)
    eq = src[:, None, :] == want[:, :, None]  # (F', corner out, corner in)
    pos = np.where(eq.any(axis=2), np.argmax(eq, axis=2), np.arange(3)[None, :])
    return np.asarray(mesh.uv), np.take_along_axis(np.asarray(mesh.face_uv, np.int64)[fid], pos, axis=1)


def standardize_sequence(meshes: Sequence[Mesh] | np.ndarray, faces: np.ndarray | None = None,
                         neutral: Mesh | np.ndarray | None = None, **kw) -> tuple[list[Mesh], StandardizeReport]:
    """Standardize frames sharing one topology with one transform and one cut.

    ``meshes``: Mesh objects, or an (N, V, 3) array with ``faces``. The report is computed
    on ``neutral`` (default: the first frame) and applied to every frame.
    """
    if isinstance(meshes, np.ndarray):
        if faces is None:
            raise UsageError("standardize_sequence: give faces with a vertex array")
        frames = np.asarray(meshes, np.float64)
        first = Mesh(frames[0], np.asarray(faces, np.int64))
    else:
        if len(meshes) == 0:
            raise UsageError("standardize_sequence: no frames")
        first = meshes[0]
        frames = np.stack([np.asarray(m.vertices, np.float64) for m in meshes])
        for m in meshes[1:]:
            if m.n_vertices != first.n_vertices or not np.array_equal(m.faces, first.faces):
                raise MeshError("topology differs from the first frame", m.path)
    ref = first
    if neutral is not None:
        ref = neutral if isinstance(neutral, Mesh) else Mesh(np.asarray(neutral, np.float64), first.faces)
        if ref.n_vertices != first.n_vertices:
            raise MeshError("neutral's vertex count differs from the sequence's", ref.path)
    _, rep = standardize_mesh(ref, **kw)
    out_v = rep.apply(frames)
    paths = [None] * len(frames) if isinstance(meshes, np.ndarray) else [m.path for m in meshes]
    uv, fuv = carried_uvs(ref if ref.uv is not None else first, first.faces, rep)
    outs = [Mesh(out_v[i], rep.faces.copy(), uv=uv, face_uv=fuv, path=paths[i], meta={"standardize": rep})
            for i in range(len(frames))]
    return outs, rep
