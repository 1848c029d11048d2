"""What users come for: retarget, encode (inverse rig), rig, animate, blendshapes.

Every function takes meshes in the user's own frame, units and vertex order, moves them
into the model's canonical frame (standardization: centimetres, centred, looking +z, up +y,
interior parts set aside, eyes and mouth cut), runs a backend there and maps results back:
outputs keep the user's full vertex order and UVs; vertices that standardization set aside
(eyeballs, teeth, inner mouth, eyelashes) follow the nearest kept surface point.

Backends (``method``):

* ``nfr``: the Neural Face Rigging network (expression encoder + Jacobian decoder + Poisson).
  Default when a model is available (shipped in the package or ``--model``).
* ``rig``: classical ICT FaceKit rig fitting (:mod:`nfrtool.fit`): inverse rig by bounded
  least squares, blendshapes by fitting the ICT template and carrying its 53 expression
  Jacobians over. Needs an ICT-FaceKit folder (``--facekit`` or ``$NFRTOOL_FACEKIT``).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .aus import AU_NAMES, N_AU
from .errors import MeshError, NfrError, UsageError
from .io import (Mesh, check_face_size, check_surface, output_paths, read_mesh, read_sequence,
                 remove_stale_temps, resolve_inputs, units_scale, write_mesh)
from .progress import info, progress_bar

PACKAGE_MODEL = Path(__file__).parent / "assets" / "nfr-default.pt"


# --------------------------------------------------------------------------- frames


@dataclass
class Prepared:
    """A user mesh moved into the canonical frame.

    vertices (V', 3) float64 cm canonical; faces (F', 3); ``kept`` (V',) indices into the
    user's vertices; ``matrix`` 4x4 user -> canonical (similarity).
    """

    user: Mesh
    vertices: np.ndarray
    faces: np.ndarray
    kept: np.ndarray
    matrix: np.ndarray
    report: dict = field(default_factory=dict)
    _follow: tuple | None = None

    def to_canonical(self, frames_user: np.ndarray) -> np.ndarray:
        """User-topology frames (…, V, 3) -> canonical (…, V', 3)."""
        v = np.asarray(frames_user, np.float64)[..., self.kept, :]
        return v @ self.matrix[:3, :3].T + self.matrix[:3, 3]

    def to_user(self, canonical: np.ndarray) -> np.ndarray:
        """Canonical frames (…, V', 3) -> full user-topology frames (…, V, 3).

        Vertices not kept (parts standardization set aside: eyeballs, teeth, lashes…) follow
        the kept surface: each detached set-aside shell of 4+ vertices moves *rigidly*, by
        the rotation + translation that best fits the displacements of its vertices' nearest
        kept vertices (so an eyeball turns and shifts with the lids but is never crushed);
        other vertices (loose ones, the rims of cut openings) take their nearest kept vertex's
        displacement.
        """
        c = np.asarray(canonical, np.float64)
        A = self.matrix[:3, :3]
        back = (c - self.matrix[:3, 3]) @ np.linalg.inv(A).T
        out = np.broadcast_to(self.user.vertices, (*c.shape[:-2], *self.user.vertices.shape)).copy()
        out[..., self.kept, :] = back
        if len(self.kept) < self.user.n_vertices:
            rest_idx, near, parts = self._nearest()
            disp = back[..., near, :] - self.user.vertices[self.kept[near]]
            out[..., rest_idx, :] = self.user.vertices[rest_idx] + disp
            for part in parts:  # indices into rest_idx
                out[..., rest_idx[part], :] = _rigid_follow(self.user.vertices[rest_idx[part]], disp[..., part, :])
        return out

    def _nearest(self):
        if self._follow is None:
            from scipy.sparse.csgraph import connected_components
            from scipy.spatial import cKDTree

            n = self.user.n_vertices
            rest = np.setdiff1d(np.arange(n), self.kept)
            _, near = cKDTree(self.user.vertices[self.kept]).query(self.user.vertices[rest])
            # connected set-aside parts (edges of faces whose corners are all set aside)
            local = np.full(n, -1, np.int64)
            local[rest] = np.arange(len(rest))
            fu = np.asarray(self.user.faces, np.int64)
            inside = local[fu] >= 0
            f = local[fu[inside.all(axis=1)]]
            parts: list[np.ndarray] = []
            if len(f):
                import scipy.sparse as sp

                e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
                g = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(len(rest), len(rest)))
                _, lab = connected_components(g, directed=False)
                # parts sharing a triangle with the kept surface (the rims of cut eye/mouth
                # openings) deform with it vertex by vertex; only detached shells move rigidly
                mixed = fu[inside.any(axis=1) & ~inside.all(axis=1)]
                attached = np.unique(lab[local[mixed[local[mixed] >= 0]]]) if len(mixed) else np.zeros(0, np.int64)
                order = np.argsort(lab, kind="stable")
                cuts = np.flatnonzero(np.diff(lab[order])) + 1
                parts = [p for p in np.split(order, cuts) if len(p) >= 4 and not np.isin(lab[p[0]], attached)]
            self._follow = (rest, near, parts)
        return self._follow


def _rigid_follow(rest: np.ndarray, disp: np.ndarray) -> np.ndarray:
    """Rest points (P, 3) moved by the rigid motion closest to displacements (…, P, 3) (Kabsch)."""
    target = rest + disp
    c0 = rest.mean(axis=0)
    c1 = target.mean(axis=-2, keepdims=True)
    H = np.einsum("pi,...pj->...ij", rest - c0, target - c1)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.einsum("...ij,...jk->...ik", U, Vt)))
    D = np.broadcast_to(np.eye(3), H.shape).copy()
    D[..., 2, 2] = d
    R = np.einsum("...ji,...jk,...kl->...il", Vt, D, np.swapaxes(U, -1, -2))  # (…, 3, 3)
    return np.einsum("...ij,pj->...pi", R, rest - c0) + c1


def prepare(mesh: Mesh, standardize: bool = True, units: str = "auto", facekit: str | Path | None = None) -> Prepared:
    """Move a user mesh into the canonical frame (see module docstring)."""
    check_surface(mesh)
    if not standardize:
        k, unit = units_scale(units, mesh.vertices)
        M = np.eye(4)
        M[:3, :3] *= k
        M[:3, 3] = -k * mesh.vertices.mean(axis=0)
        v = mesh.vertices @ M[:3, :3].T + M[:3, 3]
        check_face_size(v, unit, mesh.path)
        return Prepared(mesh, v, mesh.faces, np.arange(mesh.n_vertices), M, {"units": unit, "standardized": False})
    from .standardize import ict_template, standardize_mesh

    tpl = ict_template(facekit)
    std, rep = standardize_mesh(mesh, template=tpl, units=units)
    info(f"{Path(mesh.path).name if mesh.path else 'mesh'}: standardized (units {rep.units}"
         f"{' guessed' if units == 'auto' else ''}, {len(rep.kept_vertices)}/{mesh.n_vertices} vertices kept)")
    if rep.warnings:
        from .progress import warn

        for w in rep.warnings:
            warn(f"{mesh.path or 'mesh'}: standardization: {w}")
    return Prepared(mesh, std.vertices, std.faces, np.asarray(rep.kept_vertices, np.int64), rep.M,
                    {"standardized": True, **rep.as_dict()})


def prepare_sequence(first: Mesh, frames: np.ndarray, standardize: bool, units: str,
                     facekit) -> tuple[Prepared, np.ndarray]:
    """The same transform and cut for every frame: computed on the first frame."""
    p = prepare(first, standardize, units, facekit)
    return p, p.to_canonical(frames)


# --------------------------------------------------------------------------- backends


class NFRBackend:
    """The NFR network on canonical-frame meshes (cm)."""

    name = "nfr"

    def __init__(self, model_path: str | Path | None = None, device=None):
        from .model import load_model

        path = Path(model_path) if model_path else PACKAGE_MODEL
        if not path.exists():
            raise UsageError(f"{path}: no NFR model (train one with `nfrtool train`, pass --model, or use --method rig)")
        self.model = load_model(path, device=device).eval()
        self.path = path
        self.k = getattr(self.model.config, "k_eig", 128)
        self._renderer = None  # (no global torch.set_grad_enabled(False): it leaked into training in the same process)

    @property
    def renderer(self):
        if self._renderer is None and self.model.cnn is not None:
            from .render import Renderer

            self._renderer = Renderer(size=self.model.config.image_size)
        return self._renderer

    def _prepare(self, vertices, faces, solver=True):
        from .model import prepare_mesh

        return prepare_mesh(vertices, faces, renderer=self.renderer, k=self.k, device=self.model.device, solver=solver)

    def encode(self, frames: np.ndarray, faces: np.ndarray, batch: int = 16, neutral=None) -> np.ndarray:
        """Expression codes (N, 128) of canonical frames (N, V, 3) sharing ``faces``.

        ``neutral`` is accepted for symmetry with the rig back end and not needed: NFR's
        expression encoder reads each frame on its own."""
        import torch

        mesh = self._prepare(frames[0], faces, solver=False)
        out = []
        for s in progress_bar(range(0, len(frames), batch), desc="encode", total=(len(frames) + batch - 1) // batch):
            with torch.no_grad():
                z = self.model.encode_expression_mesh(mesh, frames[s:s + batch], renderer=self.renderer)
            out.append(z.detach().cpu().numpy().astype(np.float64))
        return np.concatenate(out)

    def target(self, vertices: np.ndarray, faces: np.ndarray) -> "NFRTarget":
        return NFRTarget(self, vertices, faces)


class NFRTarget:
    """A neutral target prepared once (operators, image, identity code, Poisson factor)."""

    def __init__(self, backend: NFRBackend, vertices: np.ndarray, faces: np.ndarray):
        import torch

        self.backend = backend
        self.vertices = np.asarray(vertices, np.float64)
        self.mesh = backend._prepare(self.vertices, faces)
        m = backend.model
        with torch.no_grad():
            self.z_i, self.c_i = m.identity_code(self.mesh["vfeat"], self.mesh["ops"], self.mesh.get("image"))
        self._zero = None

    def _decode(self, z: np.ndarray) -> np.ndarray:
        import torch

        m = self.backend.model
        zt = torch.as_tensor(np.asarray(z, np.float32), device=m.device)
        with torch.no_grad():
            J = m.decode(self.mesh["tri"], zt, self.z_i, self.c_i)
        return self.mesh["solver"].solve(J.detach().cpu().double().numpy())

    def deform(self, codes: np.ndarray, batch: int = 32) -> np.ndarray:
        """Codes (N, 128) or AU weights (N, 53) -> canonical vertices (N, V, 3).

        Neutral-anchored: output = target + decode(z) - decode(0), so the decoder's
        residual at the neutral face does not leak into the result.
        """
        z = np.atleast_2d(np.asarray(codes, np.float64))
        if z.shape[1] == N_AU:
            z = np.concatenate([z, np.zeros((len(z), 128 - N_AU))], axis=1)
        if self._zero is None:
            self._zero = self._decode(np.zeros((1, z.shape[1])))[0]
        out = np.empty((len(z), *self.vertices.shape))
        for s in range(0, len(z), batch):
            out[s:s + batch] = self.vertices + (self._decode(z[s:s + batch]) - self._zero)
        return out

    def blendshapes(self) -> np.ndarray:
        """(53, V, 3) displacements of the 53 named shapes at weight 1."""
        return self.deform(np.eye(N_AU)) - self.vertices


class RigBackend:
    """Classical ICT rig fitting (no network)."""

    name = "rig"

    def __init__(self, facekit: str | Path | None = None):
        from .ict import load_rig, make_template
        from .standardize import _candidate_facekits

        cands = [Path(facekit)] if facekit else _candidate_facekits()
        for c in cands:
            try:
                full = load_rig(c)
                break
            except NfrError:
                continue
        else:
            raise UsageError("--method rig needs the ICT FaceKit: pass --facekit DIR or set NFRTOOL_FACEKIT")
        self.rig = full.restrict(make_template(full, "high"))

    def encode(self, frames: np.ndarray, faces: np.ndarray, batch: int = 16,
               neutral: np.ndarray | None = None) -> np.ndarray:
        """Codes (N, 128) (53 weights, zeros after) of canonical frames (N, V, 3). With the
        subject's ``neutral`` (V, 3) identity and pose come from it (far more reliable for one
        or a few frames); without, they are estimated jointly from all frames (one subject)."""
        from .fit import fit_expressions, fit_neutral

        info(f"fitting the ICT rig to {len(frames)} frame(s) (inverse rig)")
        if neutral is not None:
            nf = fit_neutral(np.asarray(neutral, np.float64), faces, self.rig)
            weights = fit_expressions(frames, faces, self.rig, neutral_fit=nf, fit_identity=False).weights
        else:
            weights = fit_expressions(frames, faces, self.rig).weights
        return np.concatenate([weights, np.zeros((len(weights), 128 - N_AU))], axis=1)

    def target(self, vertices: np.ndarray, faces: np.ndarray) -> "RigTarget":
        return RigTarget(self, vertices, faces)


class RigTarget:
    def __init__(self, backend: RigBackend, vertices: np.ndarray, faces: np.ndarray):
        from .fit import blendshape_deltas, fit_neutral

        self.vertices = np.asarray(vertices, np.float64)
        info(f"fitting the ICT rig to the target ({len(self.vertices)} vertices)")
        fit = fit_neutral(self.vertices, faces, backend.rig)
        self.deltas = blendshape_deltas(fit, backend.rig, self.vertices, faces)  # (53, V, 3)

    def deform(self, codes: np.ndarray, batch: int = 0) -> np.ndarray:
        w = np.atleast_2d(np.asarray(codes, np.float64))[:, :N_AU]
        return self.vertices + np.einsum("nk,kvd->nvd", w, self.deltas)

    def blendshapes(self) -> np.ndarray:
        return self.deltas.copy()


#: what ``--method auto`` runs for each command, best measured first (README, "Measured quality"):
#: the ICT-rig fit when the ICT FaceKit is at hand, else the packaged NFR model.
AUTO_ORDER: dict[str, tuple[str, ...]] = {
    "retarget": ("rig", "nfr"), "encode": ("rig", "nfr"), "rig": ("rig", "nfr"), "animate": ("rig", "nfr"),
    "blendshapes": ("rig", "nfr"),
}


def make_backend(method: str = "auto", model: str | Path | None = None, facekit=None, command: str | None = None):
    """The back end for ``method``: ``nfr``, ``rig`` or ``auto``.

    ``auto``: an explicit ``model`` means NFR; otherwise the first available of
    :data:`AUTO_ORDER` [``command``] (the rig needs the ICT FaceKit, NFR the packaged model).
    """
    if method == "nfr":
        return NFRBackend(model)
    if method == "rig":
        return RigBackend(facekit)
    if method != "auto":
        raise UsageError(f"unknown method {method!r} (use auto, nfr or rig)")
    if model:
        return NFRBackend(model)
    for m in AUTO_ORDER.get(command or "", ("nfr", "rig")):
        if m == "nfr" and PACKAGE_MODEL.exists():
            return NFRBackend(None)
        if m == "rig":
            try:
                return RigBackend(facekit)
            except UsageError:
                continue
    raise UsageError("no back end available: pass --model, or point --facekit / $NFRTOOL_FACEKIT at the ICT FaceKit")


# --------------------------------------------------------------------------- commands as functions


def _mesh_outputs(inputs: list[Path], out: Path, suffix: str) -> list[Path]:
    if len(inputs) == 1 and out.suffix.lower() in (".obj", ".ply"):
        return [out]
    if out.suffix.lower() in (".obj", ".ply"):
        raise UsageError(f"{out}: several frames need an output folder, not a file")
    return output_paths(inputs, out, suffix=suffix)


def _suffix(m: Mesh) -> str:
    return m.path.suffix.lower() if m.path is not None and m.path.suffix.lower() in (".obj", ".ply") else ".obj"


def retarget(sources: list[str], target: str | Path, out: str | Path, method: str = "auto",
             model=None, facekit=None, standardize: bool = True, units: str = "auto",
             codes: str | Path | None = None, skip_existing: bool = False, batch: int = 16,
             source_neutral: str | Path | None = None) -> dict:
    """Transfer the expression of each source frame onto the neutral ``target``.

    ``source_neutral``: the source subject's neutral (same topology as the frames); the rig
    back end then reads the expressions relative to it (recommended for single frames).

    Writes meshes in the target's topology (full vertex order, UVs) to ``out`` (a file
    for one frame, else a folder mirroring the source names); ``codes`` writes the AU
    weights found per frame (CSV/JSON by suffix).
    """
    from .aus import write_weights

    t0 = time.perf_counter()
    backend = make_backend(method, model, facekit, command="retarget")
    src_paths = resolve_inputs(sources)
    tgt = read_mesh(target)
    outs = _mesh_outputs(src_paths, Path(out), _suffix(tgt))
    todo = [i for i, p in enumerate(outs) if not (skip_existing and p.exists())]
    remove_stale_temps([outs[i] for i in todo])  # what a killed run left half-written
    # resuming without --codes: read and encode only frame 0 (it fixes the standardization and the
    # encoder's operators, as in a full run) and the missing frames; no target preparation when none is
    need = list(range(len(src_paths))) if codes else sorted({0, *todo})
    first, frames = read_sequence([src_paths[i] for i in need], progress=True)
    sp, src_canon = prepare_sequence(first, frames, standardize, units, facekit)
    tp = prepare(tgt, standardize, units, facekit)
    z = np.zeros((len(src_paths), 128))
    z[need] = backend.encode(src_canon, sp.faces, batch=batch, neutral=_neutral_canon(source_neutral, first, sp))
    rig = backend.target(tp.vertices, tp.faces) if todo else None
    for s in progress_bar(range(0, len(todo), batch), desc="retarget", total=(len(todo) + batch - 1) // batch):
        idx = todo[s:s + batch]
        canon = rig.deform(z[idx])
        user = tp.to_user(canon)
        for k, i in enumerate(idx):
            write_mesh(outs[i], tgt.with_vertices(user[k]))
    if codes:
        write_weights(codes, z[:, :N_AU], frames=[p.stem for p in src_paths])
    dt = time.perf_counter() - t0
    return {"command": "retarget", "method": backend.name, "frames": len(src_paths), "written": len(todo),
            "skipped": len(outs) - len(todo), "target": str(target), "seconds": round(dt, 3),
            "source_standardization": sp.report, "target_standardization": tp.report,
            "summary": f"retargeted {len(todo)} frame(s) onto {Path(target).name} with {backend.name} in {dt:.1f} s"}


def _neutral_canon(path: str | Path | None, first: Mesh, prepared: Prepared) -> np.ndarray | None:
    """The subject's neutral mesh (same topology as ``first``) in ``prepared``'s canonical frame."""
    if path is None:
        return None
    m = read_mesh(path)
    if m.n_vertices != first.n_vertices or not np.array_equal(m.faces, first.faces):
        raise MeshError(f"neutral topology ({m.n_vertices} vertices) differs from the frames' "
                        f"({first.n_vertices})", path)
    return prepared.to_canonical(m.vertices)


def encode(meshes: list[str], out: str | Path, method: str = "auto", model=None, facekit=None,
           standardize: bool = True, units: str = "auto", extended: bool = False, fmt: str = "csv",
           fps: float = 30.0, neutral: str | Path | None = None) -> dict:
    """Inverse rig: the 53 named weights (and with ``extended`` the 75 learned extras) per mesh.

    ``neutral``: the subject's neutral mesh (same topology): expressions are read relative to it.
    """
    from .aus import write_livelink, write_weights

    backend = make_backend(method, model, facekit, command="encode")
    if extended and backend.name != "nfr":
        raise UsageError("--extended: the 75 learned entries exist only for --method nfr")
    paths = resolve_inputs(meshes)
    try:
        first, frames = read_sequence(paths, progress=True)
        groups = [(list(range(len(paths))), first, frames)]
    except NfrError:
        groups = []  # unrelated meshes: one at a time
        for i, p in enumerate(paths):
            m = read_mesh(p)
            groups.append(([i], m, m.vertices[None]))
    z = np.zeros((len(paths), 128))
    for idx, m, fr in groups:
        p, canon = prepare_sequence(m, fr, standardize, units, facekit)
        z[idx] = backend.encode(canon, p.faces, neutral=_neutral_canon(neutral, m, p))
    names = [p.stem for p in paths]
    if fmt == "livelink":
        write_livelink(out, z[:, :N_AU], fps=fps)
    else:
        write_weights(out, z[:, :N_AU], frames=names, extra=z[:, N_AU:] if extended else None)
    top = [AU_NAMES[j] for j in np.argsort(-z[:, :N_AU].mean(0))[:3]]
    return {"command": "encode", "method": backend.name, "meshes": len(paths), "output": str(out),
            "summary": f"encoded {len(paths)} mesh(es) into {out} (most active: {', '.join(top)})"}


def rig_frames(target: str | Path, weights: np.ndarray, out: str | Path, frame_names: list[str],
               method: str = "auto", model=None, facekit=None, standardize: bool = True,
               units: str = "auto", skip_existing: bool = False, batch: int = 16) -> dict:
    """Deform a neutral target by AU weights (N, 53) and write one mesh per frame."""
    t0 = time.perf_counter()
    backend = make_backend(method, model, facekit, command="rig")
    tgt = read_mesh(target)
    out = Path(out)
    suffix = _suffix(tgt)
    if len(weights) == 1 and out.suffix.lower() in (".obj", ".ply"):
        outs = [out]
    elif out.suffix.lower() in (".obj", ".ply"):
        raise UsageError(f"{out}: several frames need an output folder, not a file")
    else:
        outs = [out / f"{n}{suffix}" for n in frame_names]
    todo = [i for i, p in enumerate(outs) if not (skip_existing and p.exists())]
    remove_stale_temps([outs[i] for i in todo])  # what a killed run left half-written
    tp = prepare(tgt, standardize, units, facekit)
    rig = backend.target(tp.vertices, tp.faces) if todo else None  # nothing missing: no target preparation
    for s in progress_bar(range(0, len(todo), batch), desc="rig", total=(len(todo) + batch - 1) // batch):
        idx = todo[s:s + batch]
        user = tp.to_user(rig.deform(weights[idx]))
        for k, i in enumerate(idx):
            write_mesh(outs[i], tgt.with_vertices(user[k]))
    dt = time.perf_counter() - t0
    return {"command": "rig", "method": backend.name, "frames": len(outs), "written": len(todo),
            "skipped": len(outs) - len(todo), "seconds": round(dt, 3),
            "summary": f"wrote {len(todo)} frame(s) of {Path(target).name} with {backend.name} in {dt:.1f} s"}


def blendshapes(target: str | Path, out: str | Path, method: str = "auto", model=None, facekit=None,
                standardize: bool = True, units: str = "auto", glb: bool = True) -> dict:
    """The 53 ARKit-named blendshapes of a neutral face: one OBJ per shape + neutral.obj (+ .glb)."""
    t0 = time.perf_counter()
    backend = make_backend(method, model, facekit, command="blendshapes")
    tgt = read_mesh(target)
    out = Path(out)
    if out.suffix:
        raise UsageError(f"{out}: blendshapes are written into a folder")
    tp = prepare(tgt, standardize, units, facekit)
    deltas = backend.target(tp.vertices, tp.faces).blendshapes()
    shapes = tp.to_user(tp.vertices[None] + deltas)  # (53, V, 3) user frame
    suffix = _suffix(tgt)
    write_mesh(out / f"neutral{suffix}", tgt)
    for j, name in enumerate(progress_bar(AU_NAMES, desc="blendshapes")):
        write_mesh(out / f"{name}{suffix}", tgt.with_vertices(shapes[j]))
    report = {"command": "blendshapes", "method": backend.name, "shapes": N_AU, "output": str(out)}
    if glb:
        from .gltf import write_glb

        write_glb(out / f"{Path(target).stem}_blendshapes.glb", tgt, shapes - tgt.vertices, list(AU_NAMES))
        report["glb"] = str(out / f"{Path(target).stem}_blendshapes.glb")
    dt = time.perf_counter() - t0
    report["summary"] = f"wrote 53 blendshapes of {Path(target).name} into {out}/ with {backend.name} in {dt:.1f} s"
    return report
