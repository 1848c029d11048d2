"""Training: tiny preset on a small ICT set (loss falls >= 5x), resume, stage 2 on generated scans."""
from __future__ import annotations

import csv

import numpy as np
import pytest
import torch

from nfrtool.model import load_model
from nfrtool.train import TRAIN_PRESETS, TrainConfig, range_penalty, train

torch.set_num_threads(1)


def test_range_penalty():
    z = torch.tensor([-0.5, 0.0, 0.3, 1.0, 1.25])
    assert torch.allclose(range_penalty(z), torch.tensor([0.5, 0.0, 0.0, 0.0, 0.25]))


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory, facekit_dir, arkit_csv):
    from nfrtool.data import build_dataset

    out = tmp_path_factory.mktemp("nfr-data") / "ict"
    build_dataset(facekit_dir, out, [arkit_csv], seed=0, **TRAIN_PRESETS["tiny"]["dataset_sizes"])
    return out


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory, tiny_data):
    out = tmp_path_factory.mktemp("nfr-run")
    # the warm-up phase (decoder fed the true codes) of the tiny preset
    s = train(TrainConfig.from_preset("tiny", out=str(out), data=[str(tiny_data)], steps=120, warmup_steps=120,
                                      threads=1, progress=False, ckpt_every=60, val_every=60))
    return out, s


def test_tiny_training_loss_falls(tiny_run):
    out, s = tiny_run
    assert s["steps"] == 120 and s["time_s"] < 180
    assert s["loss_ratio"] >= 5.0, s
    rows = list(csv.DictReader(open(out / "log.csv")))
    assert len(rows) == 120 and rows[-1]["val_mm"] != ""
    assert np.isfinite(float(rows[-1]["val_mm"]))
    model = load_model(out / "model.pt", device="cpu")
    assert model.meta["train"]["preset"] == "tiny"
    assert not torch.allclose(model.jac_std, torch.ones(9))  # normalisation stats were fitted
    assert (out / "summary.json").is_file() and (out / "checkpoint.pt").is_file()
    m = model.meta["metrics"]  # validation stores whether the codes move (nfrtool info reports it)
    assert 0.0 <= m["code_motion_ratio"] < 10 and isinstance(m["codes_static"], bool)
    assert m["codes_static"] == (m["code_motion_ratio"] < 0.25) and m["code_motion_frames"] == 6


def test_resume_continues(tiny_run, tiny_data):
    out, _ = tiny_run
    s = train(TrainConfig.from_preset("tiny", out=str(out), data=[str(tiny_data)], steps=126, warmup_steps=120,
                                      threads=1, progress=False, resume=True))
    assert s["start_step"] == 120 and s["steps"] == 126
    rows = list(csv.DictReader(open(out / "log.csv")))
    assert [int(r["step"]) for r in rows][-6:] == list(range(121, 127))


def test_stage2_with_generated_scans(tmp_path, tiny_data):
    from nfrtool.aus import AU_INDEX, N_AU
    from nfrtool.io import write_mesh
    from nfrtool.procedural import expression_offsets, grid_face

    V, F = grid_face(n=20)
    scan = tmp_path / "scan"
    scan.mkdir()
    write_mesh(scan / "neutral.obj", vertices=V, faces=F)
    for i, a in enumerate(np.linspace(0.1, 0.9, 4)):
        w = np.zeros(N_AU)
        w[AU_INDEX["jawOpen"]] = a
        write_mesh(scan / f"frame_{i:03d}.obj", vertices=V + expression_offsets(V, w), faces=F)
    s = train(TrainConfig.from_preset("tiny", out=str(tmp_path / "run"), data=[str(tiny_data)], scans=[str(scan)],
                                      steps=2, warmup_steps=1, stage2_steps=4, threads=1, progress=False,
                                      model={"use_image": False}))
    assert s["stage2_steps"] == 4
    rows = list(csv.DictReader(open(tmp_path / "run" / "log.csv")))
    assert [r["stage"] for r in rows] == ["1", "1", "2", "2", "2", "2"]
    assert all(np.isfinite(float(r["loss"])) for r in rows)


def test_augmented_batches_and_gloo_world_size_1(tmp_path, tiny_data, monkeypatch):
    """The torch.distributed path (gloo, world size 1, as under `torchrun --nproc_per_node 1`)
    with augmentation on every batch: trains, all-reduces, writes a loadable model."""
    import torch.distributed as dist

    for k, v in dict(MASTER_ADDR="127.0.0.1", MASTER_PORT="29533", RANK="0", LOCAL_RANK="0",
                     WORLD_SIZE="1").items():
        monkeypatch.setenv(k, v)
    out = tmp_path / "run"
    s = train(TrainConfig.from_preset("tiny", out=str(out), data=[str(tiny_data)], steps=8, warmup_steps=4,
                                      threads=1, progress=False, ckpt_every=4, val_every=8, augment=1.0,
                                      augment_pool=2, ddp=True))
    assert not dist.is_initialized()  # cleaned up
    assert s["world_size"] == 1 and s["steps"] == 8
    assert np.isfinite(s["last_loss"])
    meta = load_model(out / "model.pt").meta
    assert meta["train"]["augment"] == 1.0 and meta["train"]["ddp"] is True


def test_augmented_batch_is_consistent(tiny_data):
    """An augmented batch: the neutral and every frame share the augmented faces, and the
    ground-truth Jacobians are those between them."""
    from nfrtool.model import ModelConfig, PRESETS
    from nfrtool.train import _Data

    cfg = TrainConfig.from_preset("tiny", data=[str(tiny_data)], augment=1.0)
    mc = ModelConfig.from_dict({**PRESETS["tiny"].as_dict(), "use_image": False})
    data = _Data(cfg, mc, torch.device("cpu"), np.random.default_rng(0))
    items = next(iter(data.train_groups.values()))[:3]
    plain = data.ict_batch(items)
    aug = data.ict_batch(items, aug=1)
    again = data.ict_batch(items, aug=1)
    F0 = len(plain["src"].mesh["faces"])
    Fa = len(aug["src"].mesh["faces"])
    assert Fa <= F0 and aug["J_gt"].shape[:2] == (3, Fa)
    assert aug["src"] is again["src"]  # prepared once, reused
    assert torch.equal(aug["v_gt"], again["v_gt"])
    assert aug["v_gt"].shape[1] == len(aug["src"].mesh["vertices"])


def test_info_shows_metrics_stored_at_training_time(tiny_run, tmp_path):
    """The checkpoint carries the validation figures training measured (``nfrtool info`` prints them)."""
    import json

    from click.testing import CliRunner

    from nfrtool.cli import cli

    out, _ = tiny_run
    vals = [(int(r["step"]), float(r["val_mm"])) for r in csv.DictReader(open(out / "log.csv")) if r["val_mm"]]
    assert vals, "training logged no validation"
    r = CliRunner().invoke(cli, ["--quiet", "info", str(out / "model.pt"), "--json", str(tmp_path / "i.json")])
    assert r.exit_code == 0, r.output
    m = json.loads((tmp_path / "i.json").read_text())["meta"]["metrics"]
    last_step, last_mm = vals[-1]  # (test_resume_continues may have trained on: the latest run's figures)
    assert m["val_step"] == last_step and abs(m["val_mean_mm"] - last_mm) < 1e-3, (m, vals)
    assert abs(m["val_best_mm"] - min(v for _, v in vals)) < 1e-3, (m, vals)
    assert f"val_mean_mm {m['val_mean_mm']}" in r.output
