"""The ``nfr`` back end: the Neural Face Rigging network on canonical-frame meshes.

Expression encoder (DiffusionNet + image CNN) -> code (N, CODE_SIZE); identity encoder + per-triangle
Jacobian decoder + Poisson solve on a prepared target.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nfrtool.backends.base import CODE_SIZE
from nfrtool.backends.common import BLENDSHAPE_FLOOR_CM, estimate_neutral
from nfrtool.core.errors import UsageError
from nfrtool.core.paths import PACKAGE_MODEL
from nfrtool.core.progress import progress_bar
from nfrtool.exchange.names import N_AU
from nfrtool.faces.facekit import FaceKit


@dataclass(frozen=True)
class NFRParams:
    """Tunables of the NFR back end's solve on a target.

    anchor (1/cm^2): weight, per unit vertex area, that holds still the vertices whose place on
    the mean ICT face no ICT expression moves (a screened Poisson solve of the decoded Jacobian
    changes, :class:`nfrtool.geometry.ScreenedPoissonSolver`); 0 gives the paper's zero-mean
    solve, where the back of the head and the neck drift with the decoder's small Jacobian errors
    (measured: ICT identity, 36 real frames, error without centring 1.86 -> 0.76 mm).
    still_cm: a vertex's weight is ``exp(-(m / still_cm)^2)``, m the largest displacement (cm) of
    any ICT expression at its place on the mean face (the dense fit's template point).
    """

    anchor: float = 1.0
    still_cm: float = 0.05


class NFRBackend:
    """The NFR network on canonical-frame meshes (cm)."""

    name = "nfr"

    def __init__(self, model_path: str | Path | None = None, device=None, facekit=None,
                 params: NFRParams = NFRParams()):
        from nfrtool.nn.checkpoint import load_model

        path = Path(model_path) if model_path else PACKAGE_MODEL
        if not path.exists():
            raise UsageError(f"{path}: no NFR model (train one with `nfrtool train`, give a model, or use the rig back end)")
        self.model = load_model(path, device=device).eval()
        self.path = path
        self.k = getattr(self.model.config, "k_eig", 128)
        self._renderer = None  # (no global torch.set_grad_enabled(False): it leaked into training in the same process)
        self.facekit = FaceKit.of(facekit)
        self._rig = None  # the ICT rig whose dense fit places a basis model's meshes on the mean face
        self._warned = False
        self.params = params
        self._motion = None  # (Vt,) cm: the largest ICT expression displacement at each template vertex
        self._template_areas = None  # (Vt,) cm^2: the ICT template's vertex areas (code-fit weights)
        self._last_fit = None  # (content key, NeutralFit) of the last mesh fitted

    @property
    def renderer(self):
        if self._renderer is None and self.model.cnn is not None:
            from nfrtool.geometry.render import Renderer

            self._renderer = Renderer(size=self.model.config.image_size)
        return self._renderer

    def _prepare(self, vertices, faces, solver=True, place=True):
        from nfrtool.nn.inputs import prepare_mesh

        mesh = prepare_mesh(vertices, faces, renderer=self.renderer, k=self.k, device=self.model.device, solver=solver)
        if self.model.is_basis and place:
            mesh.template_points = self.template_points(np.asarray(vertices, np.float64), faces)
        return mesh

    def estimate_neutral(self, frames: np.ndarray, faces: np.ndarray) -> np.ndarray | None:
        """The frames' (N, V, 3) neutral (V, 3) as the transfer back end estimates it (an ICT-rig fit of
        the frames, see :func:`nfrtool.backends.common.estimate_neutral`), or None without the FaceKit."""
        if self._rig_or_none() is None:
            return None
        est, _ = estimate_neutral(frames, faces, self._rig)
        return est

    def _rig_or_none(self):
        if self._rig is None:
            try:
                self._rig = self.facekit.fit_rig()
            except UsageError:
                self._rig = False
        return self._rig or None

    def _dense_fit(self, vertices: np.ndarray, faces: np.ndarray):
        """The dense ICT fit (:class:`nfrtool.fit.NeutralFit`) of a canonical mesh, cached by
        content (as the rig back end's) and the last one kept in memory (a target asks twice:
        template points and ICT motion); None without the FaceKit."""
        from nfrtool.core.cache import cache_key
        from nfrtool.rigfit.fitcache import fit_neutral_cached

        if self._rig_or_none() is None:
            if not self._warned:
                from nfrtool.core.progress import info

                info("no ICT FaceKit: the NFR basis decoder reads canonical positions instead of a dense fit to "
                     "the ICT template (less accurate; give the FaceKit)")
                self._warned = True
            return None
        v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
        key = cache_key("nfr-dense-fit", [v, f], {})
        if self._last_fit is None or self._last_fit[0] != key:
            self._last_fit = (key, fit_neutral_cached(v, f, self._rig))
        return self._last_fit[1]

    def template_points(self, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray | None:
        """Where each vertex (V, 3) sits on the mean ICT face (canonical cm), from the dense ICT fit;
        None without the FaceKit (the basis decoder then reads canonical positions, which carry the
        identity's proportions: less accurate)."""
        fit = self._dense_fit(vertices, faces)
        return None if fit is None else fit.transfer(self._rig.neutral)

    def ict_motion(self, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray | None:
        """(V,) cm: the largest displacement any ICT expression gives each vertex's place on the
        mean face (0 where the face never moves: the back of the head); None without the FaceKit."""
        fit = self._dense_fit(vertices, faces)
        if fit is None:
            return None
        if self._motion is None:
            self._motion = np.linalg.norm(np.asarray(self._rig.expression, np.float64), axis=-1).max(axis=0)
        return fit.transfer(self._motion[:, None])[:, 0]

    def code_weights(self, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
        """(V,) weights of the vertex-space code fit on a canonical neutral
        (:func:`nfrtool.model.code_fit_weights`: areas x sqrt of the ICT template's density there,
        through the dense fit; plain areas without the FaceKit)."""
        from nfrtool.geometry.mesh import vertex_areas
        from nfrtool.nn.codefit import code_fit_weights

        areas = vertex_areas(vertices, faces)
        fit = self._dense_fit(vertices, faces)
        if fit is None:
            return code_fit_weights(areas)
        if self._template_areas is None:
            self._template_areas = vertex_areas(self._rig.neutral, self._rig.faces)
        return code_fit_weights(areas, fit.transfer(self._template_areas[:, None])[:, 0])

    def encode(self, frames: np.ndarray, faces: np.ndarray, batch: int = 16, neutral=None) -> np.ndarray:
        """Expression codes (N, CODE_SIZE) of canonical frames (N, V, 3) sharing ``faces``.

        A basis-decoder model fits the codes by analysis by synthesis through its decoder
        (:func:`nfrtool.model.fit_codes`) relative to the frames' ``neutral`` (V, 3), estimated from
        the frames when not given and the FaceKit is there (:meth:`estimate_neutral`); otherwise
        NFR's expression encoder reads each frame on its own."""
        import torch

        if neutral is None and self.model.is_basis:
            neutral = self.estimate_neutral(np.asarray(frames, np.float64), faces)
        if neutral is not None and self.model.is_basis:
            from nfrtool.nn.codefit import CodeFitter

            neutral = np.asarray(neutral, np.float64)
            mesh = self._prepare(neutral, faces)  # the vertex-space fit solves
            fitter = CodeFitter(self.model, mesh, vertex_weights=self.code_weights(neutral, faces))  # once per sequence
            out = []
            for s in progress_bar(range(0, len(frames), batch), desc="encode",
                                  total=(len(frames) + batch - 1) // batch):
                out.append(fitter(np.asarray(frames[s:s + batch], np.float64)))
            return np.concatenate(out)

        metrics = (getattr(self.model, "meta", None) or {}).get("metrics") or {}
        if metrics.get("codes_static"):
            from nfrtool.core.progress import warn

            warn(f"this model's expression encoder (DN_e) reads nearly the same codes for every frame (spread "
                 f"{100 * float(metrics.get('code_motion_ratio', 0.0)):.2g} % of the true one, measured at training): "
                 "give the source's neutral (retarget --source-neutral, encode --neutral) or the ICT FaceKit "
                 "(--facekit) for codes fitted through the decoder")
        mesh = self._prepare(frames[0], faces, solver=False, place=False)
        out = []
        for s in progress_bar(range(0, len(frames), batch), desc="encode", total=(len(frames) + batch - 1) // batch):
            with torch.no_grad():
                z = self.model.encode_expression_mesh(mesh, frames[s:s + batch], renderer=self.renderer)
            out.append(z.detach().cpu().numpy().astype(np.float64))
        return np.concatenate(out)

    def target(self, vertices: np.ndarray, faces: np.ndarray, landmarks: np.ndarray | None = None) -> NFRTarget:
        """A neutral target (V, 3), (F, 3) prepared once (operators, identity code, Poisson factor;
        ``landmarks``: unused, the network reads the surface)."""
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
            self.identity = m.identity(self.mesh)
            self.bases = m.bases(self.mesh, self.identity) if m.is_basis else None  # once per target
        self._zero = None
        self.screen = None  # the stillness-anchored solve (NFRParams.anchor), factorised once
        p = backend.params
        if p.anchor > 0 and self.mesh.solver is not None:
            from nfrtool.geometry.mesh import vertex_areas

            motion = backend.ict_motion(self.vertices, np.asarray(faces))
            still = np.zeros(len(self.vertices)) if motion is None else np.exp(-(motion / p.still_cm) ** 2)
            self.screen = self.mesh.solver.screened(p.anchor * still * vertex_areas(self.vertices, faces))

    def _decode(self, z: np.ndarray) -> np.ndarray:
        """Codes (B, CODE_SIZE) -> zero-mean vertices (B, V, 3), or with the stillness anchor the
        Jacobians (B, F, 3, 3) float64."""
        import torch

        m = self.backend.model
        zt = torch.as_tensor(np.asarray(z, np.float32), device=m.device)
        with torch.no_grad():
            if self.screen is not None:
                return m.jacobians(self.mesh, zt, self.identity, bases=self.bases)[0].double().cpu().numpy()
            return m.reconstruct(self.mesh, zt, self.identity, differentiable=False, bases=self.bases)

    def deform(self, codes: np.ndarray, batch: int = 32) -> np.ndarray:
        """Codes (N, CODE_SIZE) or AU weights (N, 53) -> canonical vertices (N, V, 3).

        Neutral-anchored: output = target + solve(decode(z) - decode(0)), so the decoder's
        residual at the neutral face does not leak into the result; with ``NFRParams.anchor`` the
        solve holds still what no ICT expression moves (else it keeps the mean).
        """
        z = np.atleast_2d(np.asarray(codes, np.float64))
        if z.shape[1] == N_AU:
            z = np.concatenate([z, np.zeros((len(z), CODE_SIZE - N_AU))], axis=1)
        if self._zero is None:
            self._zero = self._decode(np.zeros((1, z.shape[1])))[0]
        out = np.empty((len(z), *self.vertices.shape))
        for s in range(0, len(z), batch):
            d = self._decode(z[s:s + batch]) - self._zero
            out[s:s + batch] = self.vertices + (self.screen.solve(d) if self.screen is not None else d)
        return out

    def blendshapes(self) -> np.ndarray:
        """(53, V, 3) displacements of the 53 named shapes at weight 1, less far-field motion under
        the back ends' floor (``BLENDSHAPE_FLOOR_CM``: the Poisson solve spreads the decoder's
        small Jacobian errors over the whole face; ARKit face mesh vs its artist's targets with the
        basis model: median 1.27 -> 0.88)."""
        from nfrtool.rigfit.blendshapes import noise_floor

        return noise_floor(self.deform(np.eye(N_AU)) - self.vertices, BLENDSHAPE_FLOOR_CM)
