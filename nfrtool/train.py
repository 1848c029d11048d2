"""Training NFR (paper Sec. "Multi-dataset training" and "Implementation Details").

Losses (per batch)::

    L_dec = 10 L_v + 1 L_g + 1 L_n
    L_v   = mean over vertices of |v_e - v_e*|^2   (cm^2, both zero-mean)
    L_g   = mean over triangles and the 9 entries of (g - g*)^2, in the *normalised* Jacobian
            units (training mean/std per entry; as the authors' release does); g* = decoder output
    L_n   = mean over vertices of |n_e - n_e*|^2   (area-weighted vertex normals)
    L_enc = |z_FACS - z*_FACS|^2 + |z*_ext|^2      (ICT samples; squared norms, batch mean)
          = sum L_r(z*_e)                          (scan samples: range penalty outside [0, 1])
    L     = 0.1 L_enc + L_dec

Stage 1 trains on the ICT datasets (every split-'train' sample of the given dataset folders);
for the first ``warmup_steps`` the decoder is fed the ground-truth z_e = [z_FACS, 0], then the
expression encoder's output. Stage 2 (``stage2_steps`` > 0 and ``scans`` given) alternates
batches of scan sequences (range penalty, no code supervision) with ICT-Real-AU batches.

Data pipeline: a batch holds frames of *one* identity (or scan subject), so the identity's
prepared mesh (DiffusionNet operators, features, rendering, Poisson factorisation, Jacobian
operator) is computed once and reused. Approximation (documented): the expression encoder
runs on the expression frame's positions/normals/rendering but with the *neutral's*
DiffusionNet operators (same topology), which avoids an eigen-decomposition per frame.

Learning rate: ``lr`` decayed x``lr_decay`` (0.75) every ``lr_decay_every`` steps (paper:
1e-4, every 100 epochs). The ``tiny`` preset uses lr 5e-3 (and warm-up for half its steps) so that it learns in minutes on a
CPU. Several processes (``torchrun``) train data-parallel: see :func:`_init_distributed`.

Budgets and speed-ups (all off by default, so ``--preset paper`` stays the paper's schedule):
``max_time_s`` stops the run at the first step past a wall-clock (``time_clock="wall"``) or
process-CPU (``"process"``: fair on a shared CPU) budget, with a checkpoint there;
``time_schedule`` makes warm-up and LR decay follow the fraction of that budget spent.
``jac_subset`` > 0 decodes only that many random triangles and supervises their Jacobians
(L_g, the rig gives exact targets) on all but every ``full_every``-th step, which is a full
step (all triangles, Poisson solve, L_v + L_g + L_n). ``decoder_out_scale`` < 1 shrinks the
decoder's initial output layer (start near the mean Jacobian, i.e. near the neutral face).
On CUDA the Poisson solve runs on the GPU (``device_solver``, :class:`DevicePoissonSolver`)
and ``amp`` turns on bfloat16 autocast (never on the CPU). Validation also stores the code
motion (:func:`nfrtool.evaluate.code_motion`) in the checkpoint's metrics.

Outputs in ``out``: ``checkpoint.pt`` (latest, atomic, every ``ckpt_every`` steps, used by
``resume``), ``model.pt`` (final), ``log.csv``, ``summary.json``, ``config.json``.
"""
from __future__ import annotations

import csv
import math
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch

from .aus import N_AU
from .core.fs import write_json
from .errors import NfrError, UsageError
from .geometry import JacobianOperator, vertex_normals
from .model import (
    NFR,
    PRESETS,
    Z_E,
    ModelConfig,
    default_device,
    load_checkpoint,
    mesh_features,
    prepare_mesh,
    save_checkpoint,
    torch_vertex_normals,
)
from .progress import info, progress_bar

__all__ = ["TrainConfig", "TRAIN_PRESETS", "train", "range_penalty", "load_config_file"]

#: per-preset training schedules (steps) and dataset sizes used when the data is built here
TRAIN_PRESETS: dict[str, dict] = {
    "tiny": dict(steps=240, warmup_steps=120, batch_size=4, lr=5e-3, lr_decay_every=100, ckpt_every=100,
                 val_every=60, val_samples=6,
                 dataset_sizes=dict(n_random_ids=3, n_random_aus=12, n_real_ids=2, n_real_frames=20)),
    "small": dict(steps=20000, warmup_steps=5000, batch_size=8, lr=3e-4, lr_decay_every=5000, ckpt_every=1000,
                  val_every=1000, val_samples=32,
                  dataset_sizes=dict(n_random_ids=8, n_random_aus=256, n_real_ids=22, n_real_frames=200)),
    # basis: the rig-structured decoder supervised by the rig's exact per-triangle Jacobian bases
    # (objective "basis", see _loop_basis); minutes to an hour on 2 CPU cores
    # (no Poisson steps: measured, L_v steps every 8th step kept the bases from learning at all;
    # half the identities on new triangulations: measured, high template 0.671 -> 0.502 mm)
    "basis": dict(objective="basis", steps=8000, warmup_steps=0, batch_size=4, lr=2e-3, lr_decay=0.5,
                  lr_decay_every=2000, ckpt_every=100, val_every=2000, val_samples=32, augment=0.25,
                  augment_pool=2, basis_pool=64, enc_every=4, full_every=0, clip_grad=10.0, retriangulate=0.5,
                  dataset_sizes=dict(n_random_ids=4, n_random_aus=64, n_real_ids=8, n_real_frames=200)),
    # paper: 300 epochs (100 warm-up), lr 1e-4 x0.75 every 100 epochs; steps derived from epochs
    "paper": dict(epochs=300, warmup_epochs=100, lr_decay_epochs=100, batch_size=8, lr=1e-4, ckpt_every=2000,
                  val_samples=256,
                  dataset_sizes=dict(n_random_ids=8, n_random_aus=5819, n_real_ids=22, n_real_frames=1630)),
}


@dataclass
class TrainConfig:
    out: str = "run"
    preset: str = "tiny"
    data: list = field(default_factory=list)  #: dataset folders from build_dataset (built into out/data if empty)
    facekit: str | None = None
    arkit: list = field(default_factory=list)
    dataset_sizes: dict = field(default_factory=dict)
    template: str = "low"
    scans: list = field(default_factory=list)  #: stage-2 scan sequence folders (see data.load_scan_sequence)
    steps: int | None = None  #: stage-1 steps
    warmup_steps: int | None = None
    stage2_steps: int = 0
    epochs: int | None = None  #: alternative to steps (paper preset)
    warmup_epochs: int | None = None
    lr_decay_epochs: int | None = None
    batch_size: int = 4
    lr: float = 1e-4
    lr_decay: float = 0.75
    lr_decay_every: int = 100
    seed: int = 0
    ckpt_every: int = 100
    val_every: int | None = None  #: default: once per epoch
    val_samples: int = 16
    log_every: int = 1
    resume: bool = False
    device: str | None = None
    threads: int | None = None
    model: dict = field(default_factory=dict)  #: ModelConfig overrides of the preset
    clip_grad: float | None = 1.0  #: clip the global gradient norm (None: off); tames rare L_g spikes
    augment: float = 0.0  #: probability that a stage-1/2 ICT batch is augmented (shift, scale, masks, holes)
    augment_pool: int = 4  #: distinct augmentations per subject (each prepared once, then reused)
    ddp: bool = False  #: data-parallel over torchrun processes (also on when WORLD_SIZE > 1)
    lambda_v: float = 10.0
    lambda_g: float = 1.0
    lambda_n: float = 1.0
    lambda_e: float = 0.1
    cache_dir: str | None = None
    max_cached_images: int = 20000
    progress: bool = True
    max_time_s: float | None = None  #: wall-clock budget of this call (s): stop at the first step past it
    time_schedule: bool = False  #: warm-up and LR decay follow the fraction of max_time_s spent, not the step
    amp: bool = False  #: bfloat16 autocast of the encoders and decoder on CUDA (always off on the CPU)
    device_solver: str = "auto"  #: Poisson solve on the device (dense Cholesky): auto (on CUDA), on, off
    time_clock: str = "wall"  #: clock of max_time_s: wall, or process (CPU seconds of this process: fair on a shared CPU)
    decoder_out_scale: float = 1.0  #: scale of the decoder's initial output layer (< 1: start near the mean Jacobian)
    jac_subset: int = 0  #: > 0: decode only this many random triangles and supervise their Jacobians (L_g) ...
    full_every: int = 4  #: ... except every full_every-th step: all triangles, Poisson solve, L_v + L_g + L_n
    objective: str = "paper"  #: paper (the paper's losses) or basis (rig bases supervised directly: _loop_basis)
    basis_pool: int = 64  #: basis objective: distinct random training identities (each prepared once)
    basis_triangles: int = 2048  #: basis objective: random triangles whose 54 bases are supervised per step
    lambda_b: float = 1.0  #: basis objective: weight of the basis loss L_b
    basis_vertex_every: int = 0  #: basis objective: every n-th step also L_bv, bases through the Poisson solve (0: never)
    basis_vertex_k: int = 16  #: L_bv: random FACS bases solved per such step
    lambda_bv: float = 100.0  #: weight of L_bv (cm^2: its per-vertex errors are about 0.03 cm)
    grid_lr_mult: float = 30.0  #: learning-rate multiplier of the basis decoder's feature grid
    enc_every: int = 1  #: basis objective: train the expression encoder (L_enc) every enc_every-th step
    retriangulate: float = 0.0  #: basis objective: probability that a pool identity comes on its own new triangulation
    retriangulate_ratio: list = field(default_factory=lambda: [0.6, 3.0])  #: its face count / the template's (uniform)
    init: str | None = None  #: checkpoint whose weights (and model config) the run starts from (fine-tuning)
    rigs: list = field(default_factory=list)  #: basis objective, stage 2: artist rigs, [{neutral, targets}] (see _rig_step)
    rig_every: int = 2  #: with rigs: every rig_every-th step is a rig step
    rig_triangles: int = 2048  #: rig step: random triangles supervised
    lambda_r: float = 1.0  #: rig step: weight of the extra bases' loss L_r
    rig_huber: float = 1.0  #: rig step: L_r is quadratic below this deviation (normalised units), linear above
    rig_extras: int = 0  #: code entries after the FACS part that carry the rigs' ARKit residuals (set from rigs)

    @classmethod
    def from_preset(cls, preset: str = "tiny", **overrides) -> TrainConfig:
        if preset not in TRAIN_PRESETS:
            raise UsageError(f"unknown preset {preset!r} (use {', '.join(TRAIN_PRESETS)})")
        known = {f.name for f in fields(cls)}
        unknown = set(overrides) - known
        if unknown:
            raise UsageError(f"unknown training config keys: {', '.join(sorted(unknown))}")
        d = dict(TRAIN_PRESETS[preset])
        d.update({k: v for k, v in overrides.items() if v is not None})
        return cls(preset=preset, **d)


def load_config_file(path: str | Path) -> dict:
    """Training options from a TOML file (keys of :class:`TrainConfig`; ``[model]`` table for ModelConfig)."""
    import tomllib

    try:
        text = Path(path).read_bytes().decode("utf-8")
        doc = tomllib.loads(text)
    except UnicodeDecodeError:
        raise NfrError("not a TOML training config (binary data?)", path) from None
    except tomllib.TOMLDecodeError as exc:
        raise NfrError(f"broken TOML training config ({exc})", path) from None
    _check_config_types(doc, {f.name: f.type for f in fields(TrainConfig)} | {"preset": "str"}, path, "")
    if doc.get("preset", "tiny") not in TRAIN_PRESETS:
        raise NfrError(f"training config: unknown preset {doc['preset']!r} (use {', '.join(TRAIN_PRESETS)})", path)
    _check_config_types(doc.get("model", {}), {f.name: f.type for f in fields(ModelConfig)}, path, "model.")
    return doc


def _check_config_types(doc: dict, types: dict[str, str], path, prefix: str) -> None:
    """:class:`NfrError` naming ``path`` for a key not in ``types`` or a value of the wrong kind."""
    unknown = sorted(set(doc) - set(types))
    if unknown:
        raise NfrError(f"training config: unknown key(s) {', '.join(prefix + k for k in unknown)} "
                       f"(known: {', '.join(sorted(types))})", path)
    kinds = {"int": (int,), "float": (int, float), "bool": (bool,), "str": (str,), "list": (list,), "dict": (dict,)}
    for k, v in doc.items():
        names = [t.strip() for t in str(types[k]).split("|")]
        if v is None:
            continue
        ok = [kinds[n] for n in names if n in kinds]
        if ok and not any(isinstance(v, t) and not (isinstance(v, bool) and bool not in t) for t in ok):
            raise NfrError(f"training config: {prefix}{k} = {v!r} is not {' or '.join(n for n in names if n != 'None')}",
                           path)


def range_penalty(z: torch.Tensor) -> torch.Tensor:
    """L_r: -x below 0, 0 in [0, 1], x - 1 above 1 (element-wise)."""
    return torch.relu(-z) + torch.relu(z - 1.0)


# --------------------------------------------------------------------------- data

class _Source:
    """One training subject: a prepared neutral mesh plus a way to fetch its frames."""

    def __init__(self, key, neutral: np.ndarray, faces: np.ndarray, model_cfg: ModelConfig, renderer, device,
                 cache_dir, device_solver: bool = False):
        self.key = key
        self.mesh = prepare_mesh(neutral, faces, renderer=renderer, k=model_cfg.k_eig, device=device,
                                 cache_dir=cache_dir)
        if device_solver:
            from .model import DevicePoissonSolver

            self.mesh.solver = DevicePoissonSolver(self.mesh.solver, device)
        self.jop = JacobianOperator(self.mesh.vertices, self.mesh.faces)


def use_device_solver(cfg: TrainConfig, device: torch.device) -> bool:
    """Whether the Poisson solve runs on ``device`` (``cfg.device_solver``: auto = on CUDA)."""
    mode = str(cfg.device_solver).lower()
    if mode not in ("auto", "on", "off"):
        raise UsageError(f"device_solver must be auto, on or off, not {cfg.device_solver!r}")
    return mode == "on" or (mode == "auto" and device.type == "cuda")


def use_amp(cfg: TrainConfig, device: torch.device) -> bool:
    """bfloat16 autocast: only when asked and on CUDA (never on the CPU: float32 there)."""
    return bool(cfg.amp) and device.type == "cuda"


class _Data:
    def __init__(self, cfg: TrainConfig, model_cfg: ModelConfig, device, rng):
        from .data import ICTDataset, load_scan_sequence

        self.cfg, self.model_cfg, self.device = cfg, model_cfg, device
        self.renderer = None
        if model_cfg.use_image:
            from .render import Renderer

            self.renderer = Renderer(model_cfg.image_size)
        self.datasets = [ICTDataset(p, facekit=cfg.facekit, cache_dir=cfg.cache_dir) for p in cfg.data]
        self.sources: dict = {}
        self.basis_subjects: dict = {}  # basis objective: subject key -> _BasisSubject / _RigSubject
        self._au_pool: np.ndarray | None = None  # basis objective: the training AU vectors
        self.fit_rig = None  # stage-2 rigs: the ICT rig their dense fits run against (ict.load_fit_rig)
        self._images: dict = {}
        # groups: identity key -> list of (dataset index, local index into ds.split(...))
        self.train_groups = self._groups("train")
        self.real_groups = self._groups("train", only="real_au")
        self.val_items = [it for g in self._groups("val").values() for it in g]
        if not self.train_groups:
            raise NfrError("no training samples in the given datasets")
        self.scans = []
        for i, folder in enumerate(cfg.scans):
            neutral, frames = load_scan_sequence(folder)
            self.scans.append((("scan", i), neutral.vertices, neutral.faces, frames))

    def _groups(self, split: str, only: str | None = None) -> dict:
        groups: dict = {}
        for di, ds in enumerate(self.datasets):
            view = ds.split(split)
            if only is not None:
                view = view.subset(only)
            ident = view._shared["samples"]["identity_index"][view.indices]
            for j, g in enumerate(view.indices):
                groups.setdefault((di, int(ident[j])), []).append((di, int(g)))
        return groups

    def source(self, key, neutral, faces) -> _Source:
        s = self.sources.get(key)
        if s is None:
            s = self.sources[key] = _Source(key, neutral, faces, self.model_cfg, self.renderer, self.device,
                                            self.cfg.cache_dir, use_device_solver(self.cfg, self.device))
        return s

    def _render(self, key, V: np.ndarray, faces) -> np.ndarray:
        img = self._images.get(key)
        if img is None:
            img = self.renderer.render_features(V, faces)
            if len(self._images) < self.cfg.max_cached_images:
                self._images[key] = img
        return img

    def ict_batch(self, items: list, aug: int | None = None) -> dict:
        """Frames of one identity -> tensors (all items share the dataset and identity).

        ``aug``: index of the subject's augmentation (see :class:`nfrtool.augment.Augmenter`),
        applied identically to the neutral and every frame (same faces kept, same affine), so
        encoders, decoder and targets all see the augmented surface.
        """
        di = items[0][0]
        ds = self.datasets[di]
        gidx = np.array([g for _, g in items])
        local = np.searchsorted(ds.indices, gidx)  # ds.indices is sorted (np.arange)
        b = ds.batch(local)
        ident = int(ds._shared["samples"]["identity_index"][gidx[0]])
        neutral, expression, faces = b["neutral"][0], b["expression"], ds.faces
        key = (di, ident)
        if aug is not None:
            from .augment import Augmenter

            a = Augmenter(self.cfg.seed + 7919 * (di + 1) + ident)(
                np.concatenate([neutral[None], expression]), faces, index=int(aug))
            neutral, expression, faces = a.shapes[0], a.shapes[1:], a.faces
            key = (di, ident, "aug", int(aug))
        src = self.source(key, neutral, faces)
        if self.model_cfg.decoder == "basis":  # its place on the mean ICT face (see model.triangle_input)
            src.mesh.template_points = ds.rig.neutral if aug is None else ds.rig.neutral[a.kept_vertices]
        batch = self._frames(src, expression, [("ict",) + key + (int(g),) for g in gidx])
        z = np.zeros((len(items), Z_E), np.float32)
        z[:, :N_AU] = b["aus"]
        batch["z_gt"] = torch.as_tensor(z, device=self.device)
        batch["identity"] = b["identity"]
        batch["aus"] = b["aus"]
        batch["expression_abs"] = b["expression"]
        return batch

    def scan_batch(self, si: int, frame_ids: np.ndarray) -> dict:
        key, neutral, faces, frames = self.scans[si]
        src = self.source(key, neutral, faces)
        return self._frames(src, frames[frame_ids], [("scan", si, int(f)) for f in frame_ids])

    def _frames(self, src: _Source, expression: np.ndarray, keys: list) -> dict:
        faces = src.mesh.faces
        E = expression - expression.mean(axis=1, keepdims=True)
        vf = np.stack([mesh_features(e, faces)[0] for e in E])
        out = {"src": src, "v_gt": torch.as_tensor(E, dtype=torch.float32, device=self.device),
               "n_gt": torch.as_tensor(np.stack([vertex_normals(e, faces) for e in E]), dtype=torch.float32,
                                       device=self.device),
               "J_gt": torch.as_tensor(src.jop(E), dtype=torch.float32, device=self.device),
               "vfeat": torch.as_tensor(vf, device=self.device), "image": None}
        if self.renderer is not None:
            out["image"] = torch.as_tensor(np.stack([self._render(k, e, faces) for k, e in zip(keys, E)]),
                                           device=self.device)
        return out

    def jacobian_stats(self, rng, n: int = 64) -> tuple[np.ndarray, np.ndarray]:
        items = [it for g in self.train_groups.values() for it in g]
        pick = rng.choice(len(items), size=min(n, len(items)), replace=False)
        Js = []
        for i in pick:
            di, g = items[i]
            ds = self.datasets[di]
            b = ds.batch(np.searchsorted(ds.indices, [g]))
            E = b["expression"] - b["expression"].mean(axis=1, keepdims=True)
            N = b["neutral"][0] - b["neutral"][0].mean(axis=0)
            Js.append(JacobianOperator(N, ds.faces)(E).reshape(-1, 9))
        J = np.concatenate(Js)
        return J.mean(axis=0), J.std(axis=0)


def _sample(groups: dict, batch_size: int, rng) -> list:
    keys = list(groups)
    sizes = np.array([len(groups[k]) for k in keys], np.float64)
    g = groups[keys[rng.choice(len(keys), p=sizes / sizes.sum())]]
    pick = rng.choice(len(g), size=min(batch_size, len(g)), replace=False)
    return [g[i] for i in sorted(pick)]


# --------------------------------------------------------------------------- losses

def _step_losses(model: NFR, batch: dict, cfg: TrainConfig, use_gt_code: bool, scan: bool,
                 full: bool = True) -> dict:
    """The paper's losses; ``full=False`` with ``cfg.jac_subset``: L_g on random triangles only
    (no Poisson solve, L_v = L_n = 0) — the decoder runs on ``jac_subset`` triangles."""
    src: _Source = batch["src"]
    mesh = src.mesh
    z_pred = model.expression_code(batch["vfeat"], mesh.ops, batch["image"])
    z_dec = batch["z_gt"] if use_gt_code and not scan else z_pred
    if cfg.jac_subset and not full and not scan:
        idx = torch.randint(len(mesh.faces), (int(cfg.jac_subset),), device=mesh.tri.device)
        Jn = model.decode_normalised(mesh.tri[idx], z_dec, *model.identity(mesh))
        L_g = (Jn - model.normalise_jacobians(batch["J_gt"][:, idx])).square().mean()
        X, L_v, L_n = None, torch.zeros((), device=Jn.device), torch.zeros((), device=Jn.device)
    else:
        X, Jn = model.reconstruct(mesh, z_dec, return_normalised=True)
        L_v = (X - batch["v_gt"]).square().sum(-1).mean()
        L_g = (Jn - model.normalise_jacobians(batch["J_gt"])).square().mean()
        L_n = (torch_vertex_normals(X, mesh.faces_t) - batch["n_gt"]).square().sum(-1).mean()
    if scan:
        L_enc = range_penalty(z_pred).sum(-1).mean()
    else:
        z_gt = batch["z_gt"]
        L_enc = (z_pred[:, :N_AU] - z_gt[:, :N_AU]).square().sum(-1).mean() + z_pred[:, N_AU:].square().sum(-1).mean()
    L_dec = cfg.lambda_v * L_v + cfg.lambda_g * L_g + cfg.lambda_n * L_n
    return {"loss": cfg.lambda_e * L_enc + L_dec, "L_v": L_v, "L_g": L_g, "L_n": L_n, "L_enc": L_enc,
            "X": X, "z_pred": z_pred}


@torch.no_grad()
def _validate(model: NFR, data: _Data, items: list, stats: dict | None = None) -> float:
    """Mean per-vertex error (mm) of decoder(encoder(M_e)) on validation frames.

    ``stats``: filled with ``code_motion`` (:func:`nfrtool.evaluate.code_motion` of the predicted
    vs true AUs of these frames), stored in checkpoints so ``nfrtool info`` can report a model
    whose codes barely move."""
    if not items:
        return float("nan")
    model.eval()
    errs, z_all, a_all = [], [], []
    by_group: dict = {}
    for it in items:
        di, g = it
        ident = int(data.datasets[di]._shared["samples"]["identity_index"][g])
        by_group.setdefault((di, ident), []).append(it)
    for group in by_group.values():
        for s in range(0, len(group), 8):
            b = data.ict_batch(group[s:s + 8])
            mesh = b["src"].mesh
            z = model.expression_code(b["vfeat"], mesh.ops, b["image"])
            X = model.reconstruct(mesh, z)
            errs.append((X - b["v_gt"]).norm(dim=-1).mean(dim=-1).cpu().numpy() * 10.0)
            z_all.append(z[:, :N_AU].cpu().numpy())
            a_all.append(b["aus"])
    model.train()
    if stats is not None:
        from .evaluate import code_motion

        stats["code_motion"] = code_motion(np.concatenate(z_all), np.concatenate(a_all))
    return float(np.concatenate(errs).mean())


# --------------------------------------------------------------------------- driver

def _resolve(cfg: TrainConfig | dict) -> TrainConfig:
    if isinstance(cfg, dict):
        d = dict(cfg)
        cfg = TrainConfig.from_preset(d.pop("preset", "tiny"), **d)
    return cfg


def _build_data_if_needed(cfg: TrainConfig, out: Path) -> None:
    if cfg.data:
        for p in cfg.data:
            if not (Path(p) / "manifest.json").is_file():
                raise NfrError("not an nfrtool dataset folder (no manifest.json)", p)
        return
    if not cfg.facekit:
        raise UsageError("give dataset folders (data) or --facekit to build one")
    from .data import build_dataset

    folder = out / "data"
    if not (folder / "manifest.json").is_file():
        sizes = dict(cfg.dataset_sizes)
        if not cfg.arkit:
            sizes["n_real_ids"] = 0
        info(f"building the training data in {folder}")
        build_dataset(cfg.facekit, folder, list(cfg.arkit), template=cfg.template, seed=cfg.seed,
                      cache_dir=cfg.cache_dir, **sizes)
    cfg.data = [str(folder)]


@dataclass
class _Run:
    """Everything one training run holds (built by :func:`_setup`, then resumed, looped, finished)."""

    cfg: TrainConfig
    out: Path
    rank: int
    world: int
    device: torch.device
    model_cfg: ModelConfig
    rng: np.random.Generator
    data: _Data
    n_train: int
    steps: int          # stage-1 steps
    warmup: int         # steps decoded from the true z_FACS
    decay_every: int
    val_every: int
    total: int          # stage 1 + stage 2
    model: NFR
    optimizer: torch.optim.Optimizer
    val_items: list
    start: int = 0
    val_prior: dict = field(default_factory=dict)  # metrics of the checkpoint resumed from
    val_motion: dict | None = None  # code motion of the last validation (evaluate.code_motion)
    stopped_at: int | None = None  # the step where the time budget (max_time_s) stopped the loop
    cpu_s: float | None = None  # process CPU seconds of the loop

    @property
    def end_step(self) -> int:
        """The step the run ended at (``total``, or where the time budget stopped it)."""
        return self.total if self.stopped_at is None else self.stopped_at

    @property
    def main_proc(self) -> bool:
        return self.rank == 0

    @property
    def dist_on(self) -> bool:
        return self.world > 1 or self.cfg.ddp

    @property
    def ckpt_path(self) -> Path:
        return self.out / "checkpoint.pt"

    def meta(self, step: int, metrics: dict | None = None) -> dict:
        """Checkpoint metadata (JSON): config, progress, RNG state, data, and validation metrics."""
        m = {"train": asdict(self.cfg), "step": step, "steps_total": self.total, "n_train": self.n_train,
             "rng": self.rng.bit_generator.state, "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
             "data": [str(p) for p in self.cfg.data]}
        if metrics:
            m["metrics"] = metrics
        return m


def _setup(cfg: TrainConfig) -> _Run:
    """Output folder, threads, device and ranks, the data set (built if needed), schedule, model."""
    torch.set_grad_enabled(True)  # whatever a caller in the same process left behind
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    device = torch.device(cfg.device) if cfg.device else default_device()
    rank, world, device = _init_distributed(cfg, device)
    if rank == 0:
        _build_data_if_needed(cfg, out)
    if world > 1:
        torch.distributed.barrier()
        if rank != 0:
            _build_data_if_needed(cfg, out)
    if cfg.preset not in PRESETS:
        raise UsageError(f"unknown preset {cfg.preset!r}")
    if cfg.rigs:
        from .aus import ARKIT_NAMES

        bad = [r for r in cfg.rigs if not isinstance(r, dict) or set(r) != {"neutral", "targets"}]
        if bad:
            raise UsageError(f"rigs entries need exactly the keys neutral and targets, not {bad[0]!r}")
        if cfg.objective != "basis":
            raise UsageError("rigs (stage 2 on artist rigs) need the basis objective (--preset basis)")
        cfg.rig_extras = len(ARKIT_NAMES)
        from .io import read_blendshape_set, read_mesh

        for r in cfg.rigs:  # a bad rig fails here, before any data is built
            read_blendshape_set(r["targets"], read_mesh(r["neutral"]).n_vertices)
    init_doc = None
    if cfg.init:
        init_doc = load_checkpoint(cfg.init)
        model_cfg = init_doc["config"]
        if cfg.model:
            model_cfg = ModelConfig.from_dict({**model_cfg.as_dict(), **cfg.model})
    else:
        model_cfg = ModelConfig.from_dict({**PRESETS[cfg.preset].as_dict(), **cfg.model})

    torch.manual_seed(cfg.seed)  # identical initial weights on every rank
    rng = np.random.default_rng(cfg.seed if rank == 0 else (cfg.seed, rank))
    data = _Data(cfg, model_cfg, device, rng)
    n_train = sum(len(g) for g in data.train_groups.values())
    steps_per_epoch = max(1, math.ceil(n_train / cfg.batch_size))
    steps = cfg.steps if cfg.steps is not None else (cfg.epochs or 1) * steps_per_epoch
    warmup = (cfg.warmup_steps if cfg.warmup_steps is not None
              else (cfg.warmup_epochs or 0) * steps_per_epoch)
    decay_every = cfg.lr_decay_every if cfg.lr_decay_epochs is None else cfg.lr_decay_epochs * steps_per_epoch
    val_every = cfg.val_every or steps_per_epoch
    total = steps + (cfg.stage2_steps if data.scans else 0)
    if cfg.stage2_steps and not data.scans:
        info("stage 2 skipped: no scan sequences given")
    model = NFR(model_cfg).to(device)
    if init_doc is not None:
        try:
            model.load_state_dict(init_doc["model"])
        except RuntimeError as exc:
            raise UsageError(f"{cfg.init}: its weights do not fit the model config "
                             f"({str(exc).strip().splitlines()[0]})") from None
        info(f"starting from the weights of {cfg.init} (step {init_doc['step']})")
    if cfg.decoder_out_scale != 1.0 and init_doc is None:
        with torch.no_grad():
            model.decoder.out.weight.mul_(float(cfg.decoder_out_scale))
    grid = list(model.grid.parameters()) if model.grid is not None else []
    rest = [p for p in model.parameters() if all(p is not g for g in grid)]
    groups = [{"params": rest, "lr_mult": 1.0}] + ([{"params": grid, "lr_mult": cfg.grid_lr_mult}] if grid else [])
    optimizer = torch.optim.Adam(groups, lr=cfg.lr)
    val_items = data.val_items
    if len(val_items) > cfg.val_samples:
        val_rng = np.random.default_rng(cfg.seed + 1)
        val_items = [val_items[i] for i in sorted(val_rng.choice(len(val_items), cfg.val_samples, replace=False))]
    return _Run(cfg, out, rank, world, device, model_cfg, rng, data, n_train, steps, warmup, decay_every,
                val_every, total, model, optimizer, val_items)


def _resume(run: _Run) -> None:
    """Continue from ``out/checkpoint.pt`` when asked (weights, optimizer, step, RNGs); else set the
    Jacobian normalisation from the training data."""
    cfg = run.cfg
    if cfg.resume and run.ckpt_path.is_file():
        doc = load_checkpoint(run.ckpt_path)
        run.model.load_state_dict(doc["model"])
        if "optimizer" in doc:
            run.optimizer.load_state_dict(doc["optimizer"])
        run.start = int(doc["step"])
        run.val_prior = dict(doc["meta"].get("metrics") or {})
        st = doc["meta"].get("rng")
        if st and run.rank == 0:
            run.rng.bit_generator.state = st
        elif run.rank:
            run.rng = np.random.default_rng((cfg.seed, run.rank, run.start))
        if "torch_rng" in doc.get("extra", {}):
            torch.set_rng_state(doc["extra"]["torch_rng"])
        info(f"resuming from step {run.start}")
    elif not cfg.init:  # a fine-tuned model keeps its checkpoint's normalisation
        mean, std = run.data.jacobian_stats(np.random.default_rng(cfg.seed))  # same on every rank
        run.model.set_jacobian_stats(mean, std)


_LOG_COLUMNS = ["step", "stage", "lr", "loss", "L_v", "L_g", "L_n", "L_enc", "val_mm", "elapsed_s"]


def _batch(run: _Run, step: int) -> tuple[dict, bool, int]:
    """The batch of ``step``: (batch, is_scan, stage). Stage 2 alternates scans and ICT-Real-AU."""
    cfg, data, rng = run.cfg, run.data, run.rng
    stage = 1 if step < run.steps else 2
    scan = stage == 2 and step % 2 == 0
    if scan:
        si = int(rng.integers(len(data.scans)))
        nf = len(data.scans[si][3])
        return data.scan_batch(si, np.sort(rng.choice(nf, size=min(cfg.batch_size, nf), replace=False))), True, stage
    groups = data.real_groups if (stage == 2 and data.real_groups) else data.train_groups
    aug = None
    if cfg.augment > 0 and rng.random() < cfg.augment:
        aug = int(rng.integers(max(1, cfg.augment_pool)))
    return data.ict_batch(_sample(groups, cfg.batch_size, rng), aug=aug), False, stage


def _paper_step(run: _Run, step: int, sched: int) -> tuple[dict, int, int]:
    """One step of the paper's objective: (losses, stage, samples)."""
    batch, scan, stage = _batch(run, step)
    with torch.autocast(device_type=run.device.type, dtype=torch.bfloat16, enabled=use_amp(run.cfg, run.device)):
        res = _step_losses(run.model, batch, run.cfg, use_gt_code=sched < run.warmup, scan=scan,
                           full=not run.cfg.jac_subset or step % max(1, run.cfg.full_every) == 0)
    return res, stage, batch["v_gt"].shape[0]


def _loop(run: _Run, step_fn=None) -> tuple[list[float], list[tuple[int, float]], int, float]:
    """The optimisation loop: returns (losses, validation history, samples seen, seconds).
    ``step_fn(run, step, sched) -> (losses, stage, samples)``: the objective (default the paper's)."""
    step_fn = step_fn or _paper_step
    cfg, model, optimizer = run.cfg, run.model, run.optimizer
    log_path = run.out / "log.csv"
    new_log = not (cfg.resume and log_path.is_file() and run.start > 0)
    if run.main_proc:
        write_json(run.out / "config.json", {"train": asdict(cfg), "model": run.model_cfg.as_dict(),
                                             "world_size": run.world})
        log_f = open(log_path, "w" if new_log else "a", newline="")
    else:
        import io as _io

        log_f = _io.StringIO()
    writer = csv.writer(log_f)
    if new_log:
        writer.writerow(_LOG_COLUMNS)
    tb = _tensorboard(run.out) if run.main_proc else None
    losses: list[float] = []
    val_hist: list[tuple[int, float]] = []
    t0 = time.perf_counter()
    samples = 0
    model.train()
    bar = progress_bar(range(run.start, run.total), desc="train", total=run.total - run.start,
                       disable=not (cfg.progress and run.main_proc))
    last_val = float("nan")
    vstats: dict = {}
    done = run.start
    if cfg.time_clock not in ("wall", "process"):
        raise UsageError(f"time_clock must be wall or process, not {cfg.time_clock!r}")
    clock = time.process_time if cfg.time_clock == "process" else time.perf_counter
    c0, cpu0 = clock(), time.process_time()
    try:
        for step in bar:
            elapsed = clock() - c0
            if cfg.max_time_s is not None and step > run.start and elapsed >= cfg.max_time_s:
                run.stopped_at = done  # out of time: the last finished step gets the checkpoint below
                break
            sched = step
            if cfg.time_schedule and cfg.max_time_s:
                sched = int(run.steps * min(1.0, elapsed / float(cfg.max_time_s)))
            lr = cfg.lr * cfg.lr_decay ** (sched // max(1, run.decay_every))
            for g in optimizer.param_groups:
                g["lr"] = lr * g.get("lr_mult", 1.0)
            res, stage, n_samples = step_fn(run, step, sched)
            optimizer.zero_grad(set_to_none=True)
            res["loss"].backward()
            if run.dist_on:
                _allreduce_grads(model, run.world)
            if cfg.clip_grad:
                torch.nn.utils.clip_grad_norm_(model.parameters(), float(cfg.clip_grad))
            optimizer.step()
            loss = float(res["loss"].detach())
            if not math.isfinite(loss):
                raise NfrError(f"training diverged at step {step} (loss {loss})")
            losses.append(loss)
            samples += n_samples
            val_mm = ""
            done = step + 1
            if run.main_proc and (done % run.val_every == 0 or done == run.total):
                last_val = _validate(model, run.data, run.val_items, vstats)
                val_hist.append((done, last_val))
                run.val_motion = vstats.get("code_motion")
                val_mm = f"{last_val:.4f}"
            if done % cfg.log_every == 0 or val_mm:
                writer.writerow([done, stage, f"{lr:.3g}", f"{loss:.6g}"]
                                + [f"{float(res[k].detach()):.6g}" for k in ("L_v", "L_g", "L_n", "L_enc")]
                                + [val_mm, f"{time.perf_counter() - t0:.2f}"])
                log_f.flush()
                if tb is not None:
                    for k in ("loss", "L_v", "L_g", "L_n", "L_enc"):
                        tb.add_scalar(f"train/{k}", float(res[k].detach()), done)
                    if val_mm:
                        tb.add_scalar("val/mean_mm", last_val, done)
            if hasattr(bar, "set_postfix"):
                bar.set_postfix(loss=f"{loss:.4f}", val_mm=f"{last_val:.3f}", stage=stage)
            if run.main_proc and (done % cfg.ckpt_every == 0 or done == run.total):
                save_checkpoint(run.ckpt_path, model, optimizer, done,
                                run.meta(done, _metrics(val_hist, run.val_prior, run.val_motion)),
                                extra_tensors={"torch_rng": torch.get_rng_state()})
        if run.stopped_at is not None and run.main_proc:
            if not val_hist or val_hist[-1][0] != done:
                last_val = _validate(model, run.data, run.val_items, vstats)
                val_hist.append((done, last_val))
                run.val_motion = vstats.get("code_motion")
                writer.writerow([done, stage, f"{lr:.3g}", f"{loss:.6g}"]
                                + [f"{float(res[k].detach()):.6g}" for k in ("L_v", "L_g", "L_n", "L_enc")]
                                + [f"{last_val:.4f}", f"{time.perf_counter() - t0:.2f}"])
            info(f"time budget {cfg.max_time_s:.0f} s reached after step {done} of {run.total} "
                 f"(--resume continues)")
            save_checkpoint(run.ckpt_path, model, optimizer, done,
                            run.meta(done, _metrics(val_hist, run.val_prior, run.val_motion)),
                            extra_tensors={"torch_rng": torch.get_rng_state()})
    finally:
        log_f.close()
        if tb is not None:
            tb.close()
    run.cpu_s = time.process_time() - cpu0
    return losses, val_hist, samples, time.perf_counter() - t0


class _BasisSubject:
    """A training identity for the basis objective: prepared neutral, rig shapes, target bases."""

    def __init__(self, src: _Source, shapes: np.ndarray, targets: torch.Tensor, aug=None):
        self.src, self.shapes, self.targets, self.aug = src, shapes, targets, aug


def _basis_subject(run: _Run, i: int, aug: int | None, retri: bool = False) -> _BasisSubject:
    """Identity ``i`` of the pool (N(0,1) on the training modes, seeded by i), on its own new
    triangulation when ``retri`` (:func:`nfrtool.augment.retriangulate`, ratio seeded by i),
    augmented by ``aug``: neutral + the rig's 53 shapes, and the target bases in normalised units,
    (F, 1 + 128, 9):
    b_0 = norm(J(neutral)), b_k = (J(neutral + delta_k) - J(neutral)) / std: (F, 54, 9) (zero beyond)."""
    from .data import train_identities

    key = ("basis", i, aug, bool(retri))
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
        from .augment import retriangulate

        lo, hi = (float(r) for r in run.cfg.retriangulate_ratio)
        ratio = float(np.random.default_rng((run.cfg.seed, 7127, i)).uniform(lo, hi))
        r = retriangulate(shapes, faces, ratio)
        shapes, faces, template = r.shapes, r.faces, np.asarray(r.weights @ template)
    if aug is not None:
        from .augment import Augmenter

        a = Augmenter(run.cfg.seed + 15485863 + 7919 * i)(shapes, faces, index=int(aug))
        shapes, faces, template = a.shapes, a.faces, template[a.kept_vertices]
    src = run.data.source(key, shapes[0], faces)
    src.mesh.template_points = template
    J = src.jop(shapes).reshape(len(shapes), len(faces), 9)  # (54, F, 9)
    std = run.model.jac_std.cpu().numpy().astype(np.float64)
    T = np.zeros((len(faces), 1 + N_AU, 9), np.float32)  # the extra entries' targets (zero) are implicit
    T[:, 0] = (J[0] - run.model.jac_mean.cpu().numpy()) / std
    T[:, 1:] = ((J[1:] - J[0][None]) / std).transpose(1, 0, 2)
    subj = _BasisSubject(src, shapes, torch.as_tensor(T, device=run.device), aug)
    cache[key] = subj
    return subj


def _au_pool(run: _Run) -> np.ndarray:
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


def _basis_step(run: _Run, step: int, sched: int) -> tuple[dict, int, int]:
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
    from .data import random_aus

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
    aus = _au_pool(run)
    W = np.where(rng.random((nb, 1)) < 0.5, aus[rng.integers(len(aus), size=nb)], random_aus(rng, nb))
    frames = subj.shapes[0][None] + np.einsum("bk,kvd->bvd", W, subj.shapes[1:] - subj.shapes[0][None])
    batch = run.data._frames(subj.src, frames, [("basis", step, j) for j in range(nb)])
    z_gt = torch.zeros(nb, Z_E, device=run.device)
    z_gt[:, :N_AU] = torch.as_tensor(W, dtype=torch.float32, device=run.device)
    if cfg.lambda_e > 0 and step % max(1, cfg.enc_every) == 0:
        z_pred = model.expression_code(batch["vfeat"], mesh.ops, batch["image"])
        L_enc = (z_pred[:, :N_AU] - z_gt[:, :N_AU]).square().sum(-1).mean() + z_pred[:, N_AU:].square().sum(-1).mean()
    if full:
        X = model.reconstruct(mesh, z_gt, bases=bases)
        L_v = (X - batch["v_gt"]).square().sum(-1).mean()
        L_n = (torch_vertex_normals(X, mesh.faces_t) - batch["n_gt"]).square().sum(-1).mean()
    loss = cfg.lambda_b * L_b + cfg.lambda_e * L_enc + cfg.lambda_v * L_v + cfg.lambda_n * L_n + cfg.lambda_bv * L_bv
    return {"loss": loss, "L_v": L_v + L_bv, "L_g": L_b, "L_n": L_n, "L_enc": L_enc}, 1, nb


class _RigSubject:
    """A stage-2 artist rig: prepared neutral, ARKit-name -> ICT map (A, 53), normalised target
    Jacobian deltas (F, A, 9) and which of the A = 52 ARKit names the rig has (A,)."""

    def __init__(self, src: _Source, to_ict: torch.Tensor, targets: torch.Tensor, present: torch.Tensor):
        self.src, self.to_ict, self.targets, self.present = src, to_ict, targets, present


def _rig_subject(run: _Run, r: int) -> _RigSubject:
    """``cfg.rigs[r]`` ({neutral: mesh file, targets: folder or zip of ARKit-named meshes}) standardized
    as a user's mesh would be, placed on the mean ICT face by the dense fit (as the nfr back end
    does), with its targets' exact Jacobian deltas."""
    from .aus import ARKIT_NAMES, arkit_matrix
    from .fitcache import fit_neutral_cached
    from .frame import prepare
    from .ict import load_fit_rig
    from .io import read_blendshape_set, read_mesh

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


def _rig_step(run: _Run, step: int) -> tuple[dict, int, int]:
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


def _metrics(val_hist: list[tuple[int, float]], prior: dict | None = None, motion: dict | None = None) -> dict:
    """Validation metrics stored in checkpoints (what ``nfrtool info`` shows); ``prior``: those of
    the checkpoint a resumed run started from (the best is over the whole run, and a resumed run
    that has not validated yet keeps them); ``motion``: the last validation's code motion
    (``code_motion_ratio``: predicted/true AU spread, ``codes_static``: below the threshold)."""
    prior = dict(prior or {})
    if not val_hist:
        return prior
    step, mm = val_hist[-1]
    best = min(v for _, v in val_hist)
    if "val_best_mm" in prior:
        best = min(best, float(prior["val_best_mm"]))
    out = {"val_mean_mm": round(float(mm), 4), "val_step": int(step), "val_best_mm": round(float(best), 4)}
    if motion and motion.get("ratio") is not None:
        out.update(code_motion_ratio=motion["ratio"], code_motion_corr=motion["corr"],
                   codes_static=motion["static"], code_motion_frames=motion["n_frames"])
    return out


def _finish(run: _Run, losses: list[float], val_hist: list, samples: int, elapsed: float) -> dict:
    """Final model, summary.json, process group torn down; returns the summary."""
    if run.dist_on:
        samples *= run.world
        torch.distributed.barrier()
        if not run.main_proc:
            torch.distributed.destroy_process_group()
            return {"rank": run.rank, "world_size": run.world, "steps": run.total}
    final = save_checkpoint(run.out / "model.pt", run.model, None, run.end_step,
                            run.meta(run.end_step, _metrics(val_hist, run.val_prior, run.val_motion)))
    k = max(1, len(losses) // 5)
    summary = {"steps": run.end_step, "steps_planned": run.total, "start_step": run.start, "stage1_steps": run.steps, "warmup_steps": run.warmup,
               "stage2_steps": run.total - run.steps, "time_s": round(elapsed, 2),
               "samples_per_s": round(samples / elapsed, 3) if elapsed > 0 else None,
               # initial = mean of the first 3 steps; final = mean of the last 20 % of the steps
               "first_loss": float(np.mean(losses[:3])) if losses else None,
               "last_loss": float(np.mean(losses[-k:])) if losses else None,
               "val_mm": val_hist, "model": str(final), "checkpoint": str(run.ckpt_path),
               "log": str(run.out / "log.csv"), "n_train": run.n_train, "device": str(run.device),
               "world_size": run.world, "amp": use_amp(run.cfg, run.device),
               "device_solver": use_device_solver(run.cfg, run.device), "time_budget_s": run.cfg.max_time_s,
               "stopped_by_time": run.stopped_at is not None,
               "cpu_s": round(run.cpu_s, 2) if run.cpu_s is not None else None}
    if losses:
        summary["loss_ratio"] = summary["first_loss"] / max(summary["last_loss"], 1e-30)
    write_json(run.out / "summary.json", summary)
    if run.dist_on:
        torch.distributed.destroy_process_group()
    return summary


def train(config: TrainConfig | dict) -> dict:
    """Train (or resume) a model; returns a summary dict (also written to ``out/summary.json``).

    Four steps: :func:`_setup` (device, ranks, data, schedule, model), :func:`_resume`
    (checkpoint or Jacobian statistics), :func:`_loop`, :func:`_finish` (model.pt, summary).
    """
    run = _setup(_resolve(config))
    _resume(run)
    if run.cfg.objective == "basis":
        return _finish(run, *_loop(run, _basis_step))
    if run.cfg.objective != "paper":
        raise UsageError(f"objective must be paper or basis, not {run.cfg.objective!r}")
    return _finish(run, *_loop(run))


def _init_distributed(cfg: TrainConfig, device: torch.device) -> tuple[int, int, torch.device]:
    """(rank, world size, device) — torch.distributed under ``torchrun`` (or ``cfg.ddp``).

    Backend NCCL on CUDA, gloo on CPU; each rank takes GPU ``LOCAL_RANK``. Every rank starts
    from the same weights (same seed) and draws its own batches; gradients are all-reduced
    (averaged) every step, so the ranks stay in lock-step. Rank 0 alone validates, logs and
    writes checkpoints.
    """
    import os

    world = int(os.environ.get("WORLD_SIZE", "1"))
    if not (cfg.ddp or world > 1):
        return 0, 1, device
    import torch.distributed as dist

    if not dist.is_initialized():
        os.environ.setdefault("MASTER_ADDR", "127.0.0.1")
        os.environ.setdefault("MASTER_PORT", "29517")
        os.environ.setdefault("RANK", "0")
        os.environ.setdefault("WORLD_SIZE", "1")
        backend = "nccl" if device.type == "cuda" else "gloo"
        dist.init_process_group(backend=backend)
    rank, world = dist.get_rank(), dist.get_world_size()
    if device.type == "cuda":
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", rank)) % torch.cuda.device_count())
        torch.cuda.set_device(device)
    return rank, world, device


def _allreduce_grads(model: torch.nn.Module, world: int) -> None:
    """Average gradients over the ranks (one flat all-reduce)."""
    import torch.distributed as dist

    for p in model.parameters():  # the same flat layout on every rank
        if p.grad is None and p.requires_grad:
            p.grad = torch.zeros_like(p)
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat)
    flat /= world
    i = 0
    for g in grads:
        n = g.numel()
        g.copy_(flat[i:i + n].view_as(g))
        i += n


def _tensorboard(out: Path):
    """A SummaryWriter under out/tb when TensorBoard is installed, else None."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except Exception:  # tensorboard not installed
        return None
    return SummaryWriter(str(out / "tb"))
