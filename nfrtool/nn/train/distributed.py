"""Multi-process training helpers (torch.distributed) and TensorBoard logging."""
from __future__ import annotations

from pathlib import Path

import torch

from nfrtool.nn.train.config import TrainConfig


def init_distributed(cfg: TrainConfig, device: torch.device) -> tuple[int, int, torch.device]:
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


def allreduce_grads(model: torch.nn.Module, world: int) -> None:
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


def open_tensorboard(out: Path):
    """A SummaryWriter under out/tb when TensorBoard is installed, else None."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except Exception:  # tensorboard not installed
        return None
    return SummaryWriter(str(out / "tb"))
