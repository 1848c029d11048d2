"""nn.train.setup."""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from nfrtool.core.errors import NfrError, UsageError
from nfrtool.core.progress import info
from nfrtool.exchange.names import N_AU
from nfrtool.geometry.mesh import vertex_normals
from nfrtool.geometry.operators import JacobianOperator
from nfrtool.nn.checkpoint import load_checkpoint
from nfrtool.nn.inputs import default_device, mesh_features, prepare_mesh
from nfrtool.nn.model import NFR, PRESETS, Z_E, ModelConfig
from nfrtool.nn.train.config import TrainConfig, use_device_solver
from nfrtool.nn.train.distributed import init_distributed

# --------------------------------------------------------------------------- data

class Source:
    """One training subject: a prepared neutral mesh plus a way to fetch its frames."""

    def __init__(self, key, neutral: np.ndarray, faces: np.ndarray, model_cfg: ModelConfig, renderer, device,
                 cache_dir, device_solver: bool = False):
        self.key = key
        self.mesh = prepare_mesh(neutral, faces, renderer=renderer, k=model_cfg.k_eig, device=device,
                                 cache_dir=cache_dir)
        if device_solver:
            from nfrtool.geometry.poisson import DevicePoissonSolver

            self.mesh.solver = DevicePoissonSolver(self.mesh.solver, device)
        self.jop = JacobianOperator(self.mesh.vertices, self.mesh.faces)


class Data:
    def __init__(self, cfg: TrainConfig, model_cfg: ModelConfig, device, rng):
        from nfrtool.nn.data import ICTDataset, load_scan_sequence

        self.cfg, self.model_cfg, self.device = cfg, model_cfg, device
        self.renderer = None
        if model_cfg.use_image:
            from nfrtool.geometry.render import Renderer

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

    def source(self, key, neutral, faces) -> Source:
        s = self.sources.get(key)
        if s is None:
            s = self.sources[key] = Source(key, neutral, faces, self.model_cfg, self.renderer, self.device,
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
            from nfrtool.faces.augment import Augmenter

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

    def _frames(self, src: Source, expression: np.ndarray, keys: list) -> dict:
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


def sample(groups: dict, batch_size: int, rng) -> list:
    keys = list(groups)
    sizes = np.array([len(groups[k]) for k in keys], np.float64)
    g = groups[keys[rng.choice(len(keys), p=sizes / sizes.sum())]]
    pick = rng.choice(len(g), size=min(batch_size, len(g)), replace=False)
    return [g[i] for i in sorted(pick)]


def _build_data_if_needed(cfg: TrainConfig, out: Path) -> None:
    if cfg.data:
        for p in cfg.data:
            if not (Path(p) / "manifest.json").is_file():
                raise NfrError("not an nfrtool dataset folder (no manifest.json)", p)
        return
    if not cfg.facekit:
        raise UsageError("give dataset folders (data) or the FaceKit to build one")
    from nfrtool.nn.data import build_dataset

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
class Run:
    """Everything one training run holds (built by :func:`setup_run`, then resumed, looped, finished)."""

    cfg: TrainConfig
    out: Path
    rank: int
    world: int
    device: torch.device
    model_cfg: ModelConfig
    rng: np.random.Generator
    data: Data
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


def setup_run(cfg: TrainConfig) -> Run:
    """Output folder, threads, device and ranks, the data set (built if needed), schedule, model."""
    torch.set_grad_enabled(True)  # whatever a caller in the same process left behind
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    device = torch.device(cfg.device) if cfg.device else default_device()
    rank, world, device = init_distributed(cfg, device)
    if rank == 0:
        _build_data_if_needed(cfg, out)
    if world > 1:
        torch.distributed.barrier()
        if rank != 0:
            _build_data_if_needed(cfg, out)
    if cfg.preset not in PRESETS:
        raise UsageError(f"unknown preset {cfg.preset!r}")
    if cfg.rigs:
        from nfrtool.exchange.names import ARKIT_NAMES

        bad = [r for r in cfg.rigs if not isinstance(r, dict) or set(r) != {"neutral", "targets"}]
        if bad:
            raise UsageError(f"rigs entries need exactly the keys neutral and targets, not {bad[0]!r}")
        if cfg.objective != "basis":
            raise UsageError("rigs (stage 2 on artist rigs) need the basis objective (the basis preset)")
        cfg.rig_extras = len(ARKIT_NAMES)
        from nfrtool.exchange.mesh import read_blendshape_set, read_mesh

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
    data = Data(cfg, model_cfg, device, rng)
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
        _load_init(model, init_doc, cfg.init, list(cfg.init_skip))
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
    return Run(cfg, out, rank, world, device, model_cfg, rng, data, n_train, steps, warmup, decay_every,
                val_every, total, model, optimizer, val_items)


def _load_init(model: NFR, doc: dict, path, skip: list | None = None) -> None:
    """The ``init`` checkpoint's weights into ``model``, but those whose names start with a ``skip``
    prefix (they keep their fresh initialisation); a model whose expression head differs from the
    checkpoint's (``model.expr_head`` given) starts its DN_e afresh too."""
    state = doc["model"]
    skip = tuple(skip or ()) + (("dn_e.",) if model.config.expr_head != doc["config"].expr_head else ())
    fresh = bool(skip)
    try:
        if fresh:
            missing, unexpected = model.load_state_dict({k: v for k, v in state.items()
                                                         if not k.startswith(skip)}, strict=False)
            bad = [k for k in missing if not k.startswith(skip)] + list(unexpected)
            if bad:
                raise RuntimeError(f"missing or unexpected weights: {', '.join(bad[:3])}")
        else:
            model.load_state_dict(state)
    except RuntimeError as exc:
        raise UsageError(f"{path}: its weights do not fit the model config "
                         f"({str(exc).strip().splitlines()[0]})") from None
    info(f"starting from the weights of {path} (step {doc['step']})"
         + (f"; fresh: {', '.join(p.rstrip('.') for p in skip)}" if fresh else ""))


def resume_run(run: Run) -> None:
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
