"""The basis objective: ICT subjects, the AU pool, stage-2 artist-rig subjects and their steps."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from nfrtool.core.errors import NfrError
from nfrtool.core.progress import info
from nfrtool.exchange.names import N_AU
from nfrtool.nn.inputs import torch_vertex_normals
from nfrtool.nn.model import NFR, Z_E
from nfrtool.nn.train.setup import Run, Source


class _BasisSubject:
    """A training identity for the basis objective: prepared neutral, rig shapes, target bases."""

    def __init__(self, src: Source, shapes: np.ndarray, targets: torch.Tensor, aug=None):
        self.src, self.shapes, self.targets, self.aug = src, shapes, targets, aug


def _basis_subject(run: Run, i: int, aug: int | None, retri: bool = False, targets: bool = True) -> _BasisSubject:
    """Identity ``i`` of the pool (N(0,1) on the training modes, seeded by i), on its own new
    triangulation when ``retri`` (:func:`nfrtool.augment.retriangulate`, ratio seeded by i),
    augmented by ``aug``: neutral + the rig's 53 shapes, and the target bases in normalised units,
    (F, 1 + 128, 9):
    b_0 = norm(J(neutral)), b_k = (J(neutral + delta_k) - J(neutral)) / std: (F, 54, 9) (zero beyond);
    without ``targets`` (the encoder objective) none are computed (``targets`` None)."""
    from nfrtool.nn.data import train_identities

    key = ("basis", i, aug, bool(retri)) if targets else ("encoder", i, aug, bool(retri))
    cache = run.data.basis_subjects
    if key in cache:
        return cache[key]
    rig = run.data.datasets[0].rig
    idw = train_identities(np.random.default_rng((run.cfg.seed, 104729, i)), 1)[0]
    neutral = rig.evaluate(idw, None)
    shapes = np.concatenate([neutral[None], neutral[None] + rig.expression])  # (54, V, 3)
    faces = rig.faces
    template = rig.neutral  # the mean face: every identity's template points
    if retri:
        from nfrtool.faces.augment import retriangulate

        lo, hi = (float(r) for r in run.cfg.retriangulate_ratio)
        ratio = float(np.random.default_rng((run.cfg.seed, 7127, i)).uniform(lo, hi))
        r = retriangulate(shapes, faces, ratio)
        shapes, faces, template = r.shapes, r.faces, np.asarray(r.weights @ template)
    if aug is not None:
        from nfrtool.faces.augment import Augmenter

        a = Augmenter(run.cfg.seed + 15485863 + 7919 * i)(shapes, faces, index=int(aug))
        shapes, faces, template = a.shapes, a.faces, template[a.kept_vertices]
    src = run.data.source(key, shapes[0], faces)
    src.mesh.template_points = template
    if not targets:
        subj = cache[key] = _BasisSubject(src, shapes, None, aug)
        return subj
    J = src.jop(shapes).reshape(len(shapes), len(faces), 9)  # (54, F, 9)
    std = run.model.jac_std.cpu().numpy().astype(np.float64)
    T = np.zeros((len(faces), 1 + N_AU, 9), np.float32)  # the extra entries' targets (zero) are implicit
    T[:, 0] = (J[0] - run.model.jac_mean.cpu().numpy()) / std
    T[:, 1:] = ((J[1:] - J[0][None]) / std).transpose(1, 0, 2)
    subj = _BasisSubject(src, shapes, torch.as_tensor(T, device=run.device), aug)
    cache[key] = subj
    return subj


def _au_pool(run: Run) -> np.ndarray:
    """Training AU vectors of the datasets (real ARKit and random), (N, 53)."""
    if run.data._au_pool is None:
        rows = []
        for ds in run.data.datasets:
            tr = ds.split("train")
            rows.append(tr._shared["samples"]["aus"][tr.indices].astype(np.float64))
        run.data._au_pool = np.concatenate(rows)
    return run.data._au_pool


def _basis_vertex_loss(model: NFR, subj: _BasisSubject, bases: torch.Tensor, ks: np.ndarray) -> torch.Tensor:
    """L_bv: the FACS bases ``ks`` (indices into the 53) of all triangles, ``bases`` (F, 1+K, 9)
    normalised, solved as displacements (a basis is a change of Jacobians: zero-mean Poisson solve
    on the subject's neutral) against the rig's shapes there, both zero mean: mean over those
    bases and the vertices of |x - delta|^2 (cm^2)."""
    ks = np.asarray(ks, np.int64)
    F = bases.shape[0]
    kt = torch.as_tensor(1 + ks, device=bases.device)
    dJ = (bases[:, kt] * model.jac_std).transpose(0, 1).reshape(len(ks), F, 3, 3)
    X = subj.src.mesh.solver.torch_solve(dJ)  # (k, V, 3), zero mean
    D = subj.shapes[1 + ks] - subj.shapes[0][None]
    D = torch.as_tensor(D - D.mean(axis=1, keepdims=True), dtype=X.dtype, device=X.device)
    return (X - D).square().sum(-1).mean()


def basis_step(run: Run, step: int, sched: int) -> tuple[dict, int, int]:
    """One step of the basis objective (losses, stage, samples):

    * L_b: the decoder's bases on ``basis_triangles`` random triangles of one pool identity
      against the rig's exact bases (all 1 + 128: the 75 extra entries' targets are zero);
    * L_enc: the expression encoder on ``batch_size`` frames of that identity (AU vectors from the
      training data or random), as the paper's L_enc;
    * every ``full_every``-th step (0: never, the preset's choice) also L_v + L_n: the frames
      decoded from their true codes through all triangles' bases and the Poisson solve;
    * every ``basis_vertex_every``-th step (0: never) also L_bv: ``basis_vertex_k`` random FACS
      bases of all triangles solved as displacements (zero mean) against the rig's shapes (cm^2).
      Small Jacobian errors that agree over a region integrate to drift no per-triangle loss sees
      (measured: browDown's 0.24 mm shape decodes with 0.35 mm of error over half the face).
    L = lambda_b L_b + lambda_e L_enc + lambda_v L_v + lambda_n L_n + lambda_bv L_bv.
    """
    cfg, model, rng = run.cfg, run.model, run.rng
    if cfg.rigs and step % max(1, cfg.rig_every) == 0:
        return _rig_step(run, step)
    aug = int(rng.integers(max(1, cfg.augment_pool))) if cfg.augment > 0 and rng.random() < cfg.augment else None
    retri = cfg.retriangulate > 0 and rng.random() < cfg.retriangulate
    aug = None if retri else aug  # a new triangulation is augmentation enough (and bounds the pool's cost)
    subj = _basis_subject(run, int(rng.integers(max(1, cfg.basis_pool))), aug, retri)
    mesh = subj.src.mesh
    z_i, c_i = model.identity(mesh)
    tri_in = model.triangle_input(mesh)
    F = len(mesh.faces)
    full = cfg.full_every > 0 and step % cfg.full_every == 0
    bv = cfg.basis_vertex_every > 0 and step % cfg.basis_vertex_every == 0 and cfg.lambda_bv > 0
    idx = torch.randint(F, (min(F, int(cfg.basis_triangles)),), device=run.device)
    if full or bv:
        bases = model.bases_from(tri_in, z_i, c_i)
        Bp = bases[0][idx]
    else:
        Bp = model.bases_from(tri_in[idx], z_i, c_i)[0]
    # mean over the 53 supervised bases (b_0 is the rest Jacobian by construction), plus the
    # extra entries' bases pulled to zero
    free = 1 + N_AU + int(cfg.rig_extras)  # the rigs' extra entries are theirs (_rig_step): not pulled to zero
    L_b = (Bp[:, 1:1 + N_AU] - subj.targets[idx, 1:1 + N_AU]).square().mean()
    if Bp.shape[1] > free:
        L_b = L_b + Bp[:, free:].square().mean() * (Bp.shape[1] - free) / (Bp.shape[1] - 1 - N_AU)
    zero = torch.zeros((), device=run.device)
    L_v = L_n = L_enc = L_bv = zero
    if bv:
        ks = np.sort(rng.choice(N_AU, size=min(N_AU, max(1, int(cfg.basis_vertex_k))), replace=False))
        L_bv = _basis_vertex_loss(model, subj, bases[0], ks)
    if not full and (cfg.lambda_e <= 0 or step % max(1, cfg.enc_every)):  # (the log's L_v column carries L_bv)
        return {"loss": cfg.lambda_b * L_b + cfg.lambda_bv * L_bv, "L_v": L_bv, "L_g": L_b, "L_n": L_n,
                "L_enc": L_enc}, 1, 1
    nb = max(1, int(cfg.batch_size))
    batch, z_gt = _expression_batch(run, subj, step, nb)
    if cfg.lambda_e > 0 and step % max(1, cfg.enc_every) == 0:
        L_enc = _encoder_loss(model.expression_code(batch["vfeat"], mesh.ops, batch["image"]), z_gt)
    if full:
        X = model.reconstruct(mesh, z_gt, bases=bases)
        L_v = (X - batch["v_gt"]).square().sum(-1).mean()
        L_n = (torch_vertex_normals(X, mesh.faces_t) - batch["n_gt"]).square().sum(-1).mean()
    loss = cfg.lambda_b * L_b + cfg.lambda_e * L_enc + cfg.lambda_v * L_v + cfg.lambda_n * L_n + cfg.lambda_bv * L_bv
    return {"loss": loss, "L_v": L_v + L_bv, "L_g": L_b, "L_n": L_n, "L_enc": L_enc}, 1, nb


def _expression_batch(run: Run, subj: _BasisSubject, step: int, nb: int) -> tuple[dict, torch.Tensor]:
    """``nb`` frames of one pool identity (AU vectors from the training data or random, half each) as the
    data pipeline builds them (features, renders): (batch, true codes (nb, Z_E): the AUs, zeros beyond)."""
    from nfrtool.nn.data import random_aus

    rng = run.rng
    aus = _au_pool(run)
    W = np.where(rng.random((nb, 1)) < 0.5, aus[rng.integers(len(aus), size=nb)], random_aus(rng, nb))
    frames = subj.shapes[0][None] + np.einsum("bk,kvd->bvd", W, subj.shapes[1:] - subj.shapes[0][None])
    batch = run.data._frames(subj.src, frames, [("basis", step, j) for j in range(nb)])
    z_gt = torch.zeros(nb, Z_E, device=run.device)
    z_gt[:, :N_AU] = torch.as_tensor(W, dtype=torch.float32, device=run.device)
    return batch, z_gt


def _encoder_loss(z_pred: torch.Tensor, z_gt: torch.Tensor) -> torch.Tensor:
    """L_enc: squared error of the predicted z_FACS against the true AUs, extra entries pulled to zero."""
    return (z_pred[:, :N_AU] - z_gt[:, :N_AU]).square().sum(-1).mean() + z_pred[:, N_AU:].square().sum(-1).mean()


def _encoder_subject(run: Run) -> _BasisSubject:
    cfg, rng = run.cfg, run.rng
    aug = int(rng.integers(max(1, cfg.augment_pool))) if cfg.augment > 0 and rng.random() < cfg.augment else None
    retri = cfg.retriangulate > 0 and rng.random() < cfg.retriangulate
    return _basis_subject(run, int(rng.integers(max(1, cfg.basis_pool))), None if retri else aug, retri, targets=False)


def encoder_step(run: Run, step: int, sched: int) -> tuple[dict, int, int]:
    """One step of the encoder objective: the expression encoder (DN_e and the image CNN) alone, L_enc on
    ``batch_size`` frames of ``encoder_identities`` pool identities (retriangulated and augmented as the
    basis objective's; one batch, so a pooled head's normalisation sees several identities),
    the rest of the model frozen (:func:`freeze_for_encoder`). The paper's stage 1 for DN_e, at the
    cost of the encoder and the data only: no decoder, no Poisson solve. The identity's spectral
    operators are its neutral's, reused for every expression of it (the DiffusionNet operators of a
    frame differ from its neutral's by the expression's metric change: a few per cent around the
    mouth and eyes)."""
    nb = max(1, int(run.cfg.batch_size))
    k = max(1, min(int(run.cfg.encoder_identities), nb))
    groups, truth = [], []
    for g, n in enumerate(np.diff(np.linspace(0, nb, k + 1).round().astype(int))):
        subj = _encoder_subject(run)
        batch, z_gt = _expression_batch(run, subj, step * 1000 + g, int(n))
        groups.append((batch["vfeat"], subj.src.mesh.ops, batch["image"]))
        truth.append(z_gt)
    L_enc = _encoder_loss(torch.cat(run.model.expression_codes(groups)), torch.cat(truth))
    zero = torch.zeros((), device=run.device)
    return {"loss": run.cfg.lambda_e * L_enc, "L_v": zero, "L_g": zero, "L_n": zero, "L_enc": L_enc}, 1, nb


def freeze_for_encoder(model: NFR) -> None:
    """Only the expression encoder (DN_e, the image CNN) learns: every other weight stops taking gradients."""
    for p in model.parameters():
        p.requires_grad_(False)
    for m in (model.dn_e, model.cnn):
        if m is not None:
            for p in m.parameters():
                p.requires_grad_(True)


@torch.no_grad()
def recalibrate_expression(run: Run, batches: int = 8) -> None:
    """A pooled expression head's normalisation statistics (:meth:`PooledExpressionEncoder.recalibrate`)
    recomputed with the final weights over ``batches`` batches of training frames; other heads: nothing."""
    from nfrtool.nn.model import PooledExpressionEncoder

    enc = run.model.dn_e
    if not isinstance(enc, PooledExpressionEncoder):
        return
    pooled = []
    for b in range(batches * max(1, int(run.cfg.encoder_identities))):  # many identities, as at inference
        subj = _encoder_subject(run)
        batch, _ = _expression_batch(run, subj, -1 - b, max(2, int(run.cfg.batch_size) // 2))
        x = run.model._dn_input(batch["vfeat"], run.model.image_code(batch["image"], batch["vfeat"].shape[0]))
        pooled.append(enc.pooled(x, subj.src.mesh.ops))
    enc.recalibrate(pooled)


class _RigSubject:
    """A stage-2 artist rig: prepared neutral, ARKit-name -> ICT map (A, 53), normalised target
    Jacobian deltas (F, A, 9) and which of the A = 52 ARKit names the rig has (A,)."""

    def __init__(self, src: Source, to_ict: torch.Tensor, targets: torch.Tensor, present: torch.Tensor):
        self.src, self.to_ict, self.targets, self.present = src, to_ict, targets, present


def _rig_subject(run: Run, r: int) -> _RigSubject:
    """``cfg.rigs[r]`` ({neutral: mesh file, targets: folder or zip of ARKit-named meshes}) standardized
    as a user's mesh would be, placed on the mean ICT face by the dense fit (as the nfr back end
    does), with its targets' exact Jacobian deltas."""
    from nfrtool.exchange.mesh import read_blendshape_set, read_mesh
    from nfrtool.exchange.names import ARKIT_NAMES, arkit_matrix
    from nfrtool.faces.ict import load_fit_rig
    from nfrtool.rigfit.fitcache import fit_neutral_cached
    from nfrtool.standardize.frame import prepare

    key = ("rig", r)
    cache = run.data.basis_subjects
    if key in cache:
        return cache[key]
    spec = run.cfg.rigs[r]
    neutral = read_mesh(spec["neutral"])
    targets = read_blendshape_set(spec["targets"], neutral.n_vertices)
    cf = prepare(neutral, True, "auto", run.cfg.facekit)
    if run.data.fit_rig is None:
        run.data.fit_rig = load_fit_rig(run.cfg.facekit)
    frig = run.data.fit_rig
    fit = fit_neutral_cached(cf.vertices, cf.faces, frig)
    src = run.data.source(key, cf.vertices, cf.faces)
    src.mesh.template_points = fit.transfer(frig.neutral)
    col = {n.lower(): j for j, n in enumerate(ARKIT_NAMES)}
    A, F = len(ARKIT_NAMES), len(cf.faces)
    M = arkit_matrix().astype(np.float32)  # (A, 53)
    std = run.model.jac_std.cpu().numpy().astype(np.float64)
    J0 = src.jop(cf.vertices[None]).reshape(F, 9)
    T = np.zeros((F, A, 9), np.float32)
    present = np.zeros(A, bool)
    for name, v in targets.items():
        j = col.get(name.lower())
        if j is None:
            continue
        T[:, j] = (src.jop(cf.to_canonical(v)[None]).reshape(F, 9) - J0) / std
        present[j] = True
    if not present.any():
        raise NfrError("no target is named by an ARKit blendshape name", spec["targets"])
    info(f"stage-2 rig {Path(spec['neutral']).name}: {int(present.sum())} ARKit targets")
    subj = _RigSubject(src, torch.as_tensor(M, device=run.device), torch.as_tensor(T, device=run.device),
                       torch.as_tensor(present, device=run.device))
    cache[key] = subj
    return subj


def _rig_step(run: Run, step: int) -> tuple[dict, int, int]:
    """Stage 2 on an artist rig (paper: non-ICT motion): its ARKit targets' exact Jacobian deltas T_a
    against the decoder's ICT bases for the same names (held fixed) plus one extra basis per ARKit
    name: L_r = huber(sum_k M_ak sg(b_k) + b_{53+a} - T_a) on ``rig_triangles`` random triangles (the
    remaining extra entries pulled to zero). So a rig frame w decodes as the code [w M, w]: the
    FACS part stays ICT's, the extras carry what the artist's shapes do beyond ICT's. Logged as L_g."""
    cfg, model, rng = run.cfg, run.model, run.rng
    subj = _rig_subject(run, int(rng.integers(len(cfg.rigs))))
    mesh = subj.src.mesh
    z_i, c_i = model.identity(mesh)
    F = len(mesh.faces)
    idx = torch.randint(F, (min(F, int(cfg.rig_triangles)),), device=run.device)
    Bp = model.bases_from(model.triangle_input(mesh)[idx], z_i, c_i)[0]  # (n, 1 + 128, 9)
    A = subj.to_ict.shape[0]
    ict = torch.einsum("ak,nkd->nad", subj.to_ict, Bp[:, 1:1 + N_AU].detach())
    ext = Bp[:, 1 + N_AU:1 + N_AU + A]
    # Huber, not squares: an artist's collapsed eyelid slivers and the decoder's out-of-distribution
    # triangles reach 100x the typical delta, and squares of those wrecked the shared network (measured)
    L_r = torch.nn.functional.smooth_l1_loss((ict + ext)[:, subj.present], subj.targets[idx][:, subj.present],
                                             beta=float(cfg.rig_huber))
    if Bp.shape[1] > 1 + N_AU + A:
        L_r = L_r + Bp[:, 1 + N_AU + A:].square().mean()
    zero = torch.zeros((), device=run.device)
    return {"loss": cfg.lambda_r * L_r, "L_v": zero, "L_g": L_r, "L_n": zero, "L_enc": zero}, 2, 1
