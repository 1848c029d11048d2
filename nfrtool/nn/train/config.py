"""Training configuration: presets, the TrainConfig dataclass, config files."""
from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path

import torch

from nfrtool.core.errors import NfrError, UsageError
from nfrtool.nn.model import ModelConfig

__all__ = ['TrainConfig', 'TRAIN_PRESETS', 'range_penalty', 'load_config_file']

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
    objective: str = "paper"  #: paper (the paper's losses), basis (rig bases supervised directly: _loop_basis) or encoder (DN_e alone on L_enc: encoder_step)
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
    encoder_identities: int = 4  #: encoder objective: identities per batch (batch_size frames shared among them)
    init_skip: list = field(default_factory=list)  #: weight-name prefixes not taken from init (e.g. ["dn_e."]: a fresh DN_e)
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


def use_device_solver(cfg: TrainConfig, device: torch.device) -> bool:
    """Whether the Poisson solve runs on ``device`` (``cfg.device_solver``: auto = on CUDA)."""
    mode = str(cfg.device_solver).lower()
    if mode not in ("auto", "on", "off"):
        raise UsageError(f"device_solver must be auto, on or off, not {cfg.device_solver!r}")
    return mode == "on" or (mode == "auto" and device.type == "cuda")


def use_amp(cfg: TrainConfig, device: torch.device) -> bool:
    """bfloat16 autocast: only when asked and on CUDA (never on the CPU: float32 there)."""
    return bool(cfg.amp) and device.type == "cuda"


# --------------------------------------------------------------------------- driver

def resolve(cfg: TrainConfig | dict) -> TrainConfig:
    if isinstance(cfg, dict):
        d = dict(cfg)
        cfg = TrainConfig.from_preset(d.pop("preset", "tiny"), **d)
    return cfg
