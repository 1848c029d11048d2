"""Model checkpoints: save, load with clear errors, parameter and FLOP counts."""
from __future__ import annotations

import json
from pathlib import Path

import torch
from torch import nn

from nfrtool.core.errors import NfrError, UsageError
from nfrtool.core.fs import atomic_path
from nfrtool.nn.diffusionnet import DiffusionNet
from nfrtool.nn.inputs import default_device
from nfrtool.nn.model import NFR, ModelConfig

__all__ = ['save_checkpoint', 'load_checkpoint', 'load_model', 'count_parameters', 'flops_per_frame']
CHECKPOINT_FORMAT = 1


# --------------------------------------------------------------------------- checkpoints

def _plain_state(module: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().clone() for k, v in module.state_dict().items()}


def save_checkpoint(path: str | Path, model: NFR, optimizer: torch.optim.Optimizer | None = None,
                    step: int = 0, meta: dict | None = None, extra_tensors: dict | None = None) -> Path:
    """Atomically write {format, config, model (tensors), optimizer, step, meta (JSON text)}.

    Loadable with ``torch.load(path, weights_only=True)``; ``meta`` must be JSON-serialisable.
    """
    meta = dict(meta or {})
    try:
        meta_text = json.dumps(meta)
    except TypeError as exc:
        raise UsageError(f"checkpoint metadata is not JSON-serialisable: {exc}") from None
    doc = {"format": CHECKPOINT_FORMAT, "kind": "nfrtool-nfr", "config": json.dumps(model.config.as_dict()),
           "model": _plain_state(model), "step": int(step), "meta": meta_text,
           "extra": {k: v.detach().cpu().clone() for k, v in (extra_tensors or {}).items()}}
    if optimizer is not None:
        doc["optimizer"] = optimizer.state_dict()
    path = Path(path)
    with atomic_path(path) as tmp:
        torch.save(doc, tmp)
    return path


def _checkpoint_problem(path: Path, exc: Exception) -> str:
    """Why ``torch.load(path, weights_only=True)`` refused a file, in one line (never PyTorch's advice)."""
    import pickle
    import re
    import zipfile

    if path.stat().st_size == 0:
        return "empty file, not an nfrtool checkpoint"
    with open(path, "rb") as fh:
        head = fh.read(4)
    torch_file = zipfile.is_zipfile(path) or head == b"\x80\x02\x8a\x0a"  # zip archive or legacy torch pickle
    if isinstance(exc, pickle.UnpicklingError) and torch_file:
        what = re.search(r"GLOBAL ([\w.]+)", str(exc))
        return ("checkpoint holds Python objects beyond tensors and plain data"
                + (f" ({what.group(1)})" if what else "") + "; nfrtool refuses to load arbitrary objects")
    if isinstance(exc, pickle.UnpicklingError):
        return "not an nfrtool checkpoint (not a PyTorch file)"
    first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return f"not a readable nfrtool checkpoint (truncated or damaged: {first})"


def load_checkpoint(path: str | Path, map_location="cpu") -> dict:
    """The checkpoint dict with ``config`` as :class:`ModelConfig` and ``meta`` as a dict."""
    path = Path(path)
    if not path.is_file():
        raise NfrError("no such model checkpoint", path)
    try:
        doc = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:
        raise NfrError(_checkpoint_problem(path, exc), path) from None
    if not isinstance(doc, dict) or doc.get("kind") != "nfrtool-nfr":
        raise NfrError("not an nfrtool NFR checkpoint", path)
    doc = dict(doc)
    try:
        doc["config"] = ModelConfig.from_dict(json.loads(doc["config"]))
        doc["meta"] = json.loads(doc["meta"])
        doc["model"], doc["step"] = dict(doc["model"]), int(doc.get("step", 0))
    except (KeyError, ValueError, TypeError, UsageError) as exc:
        raise NfrError(f"damaged nfrtool checkpoint (config, meta or weights unreadable: {exc})", path) from None
    return doc


def load_model(path: str | Path, device: str | torch.device | None = None) -> NFR:
    """NFR network from a checkpoint (eval mode, on ``device`` or the default device)."""
    doc = load_checkpoint(path)
    model = NFR(doc["config"])
    try:
        model.load_state_dict(doc["model"])
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0]
        raise NfrError(f"damaged nfrtool checkpoint (weights do not fit its config: {first})", path) from None
    model.meta = doc["meta"]
    model.step = doc["step"]
    return model.to(device if device is not None else default_device()).eval()


# --------------------------------------------------------------------------- size and cost

def count_parameters(model: NFR) -> dict[str, int]:
    parts = {"image_cnn": model.cnn, "identity_encoder": model.dn_i, "expression_encoder": model.dn_e,
             "decoder": model.decoder, "local_features": model.dn_f, "feature_grid": model.grid}
    out = {k: (sum(p.numel() for p in m.parameters()) if m is not None else 0) for k, m in parts.items()}
    out["total"] = sum(out.values())
    return out


def _dn_flops(dn: DiffusionNet, V: int, k: int) -> int:
    fl = 0
    for m in dn.modules():
        if isinstance(m, nn.Linear):
            fl += 2 * V * m.in_features * m.out_features
    fl += dn.n_block * 2 * (2 * V * k * dn.width)  # to / from the spectral basis per block
    return fl


def flops_per_frame(model: NFR, n_faces: int, n_vertices: int | None = None) -> dict[str, int]:
    """Matmul/conv FLOPs (2 per multiply-add) of one frame, analytically.

    Counts the expression encoder (per frame) and the decoder; the identity encoder and the
    identity image code are per mesh and reported separately. Sparse gradient products,
    norms and activations are not counted. ``n_vertices`` defaults to n_faces / 2.
    """
    cfg = model.config
    V = int(n_vertices if n_vertices is not None else max(3, n_faces // 2))
    F = int(n_faces)
    cnn = 0
    if model.cnn is not None:
        h = w = cfg.image_size
        for m in model.cnn.convs:
            if isinstance(m, nn.Conv2d):
                h, w = h // 2, w // 2
                cnn += 2 * h * w * m.in_channels * m.out_channels * 16
        cnn += 2 * model.cnn.fc.in_features * model.cnn.fc.out_features
    dec = model.decoder
    w = dec.first.out_features
    dec_fl = 2 * F * dec.n_tri * w + 2 * dec.n_code * w
    dec_fl += sum(2 * F * lin.in_features * lin.out_features for lin in dec.hidden) + 2 * F * w * 9
    enc_e = _dn_flops(model.dn_e, V, cfg.k_eig)
    enc_i = _dn_flops(model.dn_i, V, cfg.k_eig)
    return {"image_cnn": cnn, "expression_encoder": enc_e, "decoder": dec_fl, "identity_encoder_per_mesh": enc_i,
            "per_frame": cnn + enc_e + dec_fl}
