"""Training: tiny preset on a small ICT set (loss falls >= 5x), resume, stage 2 on generated scans."""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
import torch

from nfrtool.nn.checkpoint import load_model
from nfrtool.nn.train.config import TRAIN_PRESETS, TrainConfig, range_penalty
from nfrtool.nn.train.loop import train

torch.set_num_threads(1)


def test_range_penalty():
    z = torch.tensor([-0.5, 0.0, 0.3, 1.0, 1.25])
    assert torch.allclose(range_penalty(z), torch.tensor([0.5, 0.0, 0.0, 0.0, 0.25]))


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory, facekit_dir, arkit_csv):
    from nfrtool.nn.data import build_dataset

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


@pytest.mark.slow  # > 3 s on 2 cores (quick tier: pytest -m 'not slow')
def test_tiny_training_loss_falls(tiny_run):
    out, s = tiny_run
    assert s["steps"] == 120 and s["cpu_s"] < 180  # process CPU time: the wall clock depends on the shared machine
    assert s["loss_ratio"] >= 5.0, s
    rows = list(csv.DictReader(open(out / "log.csv")))
    assert len(rows) == 120 and rows[-1]["val_mm"] != ""
    assert np.isfinite(float(rows[-1]["val_mm"]))
    model = load_model(out / "model.pt", device="cpu")
    assert model.meta["train"]["preset"] == "tiny"
    assert not torch.allclose(model.jac_std, torch.ones(9))  # normalisation stats were fitted
    assert (out / "summary.json").is_file() and (out / "checkpoint.pt").is_file()
    m = model.meta["metrics"]  # validation stores whether the codes move (nfrtool info reports it)
    assert m["code_motion_frames"] == 6 and {"code_motion_ratio", "code_motion_corr", "codes_static"} <= set(m)
    assert m["val_mean_mm"] == pytest.approx(float(rows[-1]["val_mm"]), abs=1e-3)


def test_stored_metrics_known_answer():
    """What a checkpoint stores (``nfrtool info``): the last validation, the best over the run and a
    resumed run's prior best, and the code motion copied from the validation's own measure."""
    from nfrtool.nn.evaluate import code_motion
    from nfrtool.nn.train.loop import _metrics

    assert _metrics([], {"val_best_mm": 1.5}) == {"val_best_mm": 1.5}
    out = _metrics([(60, 2.0), (120, 1.25)], {"val_best_mm": 1.5})
    assert out == {"val_mean_mm": 1.25, "val_step": 120, "val_best_mm": 1.25}
    assert _metrics([(60, 2.0)], {"val_best_mm": 1.5})["val_best_mm"] == 1.5
    true = np.tile(np.linspace(0, 1, 6)[:, None], (1, 53))
    motion = code_motion(0.2 * true, true)  # moves a fifth as much as the truth: static
    out = _metrics([(10, 3.0)], None, {**motion, "n_frames": 6})
    assert out["code_motion_ratio"] == pytest.approx(0.2) and out["codes_static"] is True
    assert out["code_motion_corr"] == pytest.approx(1.0) and out["code_motion_frames"] == 6
    moving = _metrics([(10, 3.0)], None, code_motion(0.9 * true, true))
    assert moving["code_motion_ratio"] == pytest.approx(0.9) and moving["codes_static"] is False


@pytest.mark.slow  # > 3 s on 2 cores (quick tier: pytest -m 'not slow')
def test_resume_continues(tiny_run, tiny_data):
    out, _ = tiny_run
    s = train(TrainConfig.from_preset("tiny", out=str(out), data=[str(tiny_data)], steps=126, warmup_steps=120,
                                      threads=1, progress=False, resume=True))
    assert s["start_step"] == 120 and s["steps"] == 126
    rows = list(csv.DictReader(open(out / "log.csv")))
    assert [int(r["step"]) for r in rows][-6:] == list(range(121, 127))


@pytest.mark.slow  # > 3 s on 2 cores (quick tier: pytest -m 'not slow')
def test_stage2_with_generated_scans(tmp_path, tiny_data):
    from nfrtool.exchange.mesh import write_mesh
    from nfrtool.exchange.names import AU_INDEX, N_AU
    from nfrtool.faces.procedural import expression_offsets, grid_face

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


@pytest.mark.slow  # > 3 s on 2 cores (quick tier: pytest -m 'not slow')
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
    from nfrtool.nn.model import PRESETS, ModelConfig
    from nfrtool.nn.train.setup import Data

    cfg = TrainConfig.from_preset("tiny", data=[str(tiny_data)], augment=1.0)
    mc = ModelConfig.from_dict({**PRESETS["tiny"].as_dict(), "use_image": False})
    data = Data(cfg, mc, torch.device("cpu"), np.random.default_rng(0))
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


@pytest.mark.slow  # its training fixture takes ~35 s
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


# --------------------------------------------------------------------------- the GPU run's code path, on the CPU

def _gpu_script():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu_train.py"
    spec = importlib.util.spec_from_file_location("gpu_train", path)
    mod = importlib.util.module_from_spec(spec)
    import sys

    sys.modules["gpu_train"] = mod  # (dataclasses look their module up)
    spec.loader.exec_module(mod)
    return mod


def test_device_selection_amp_and_solver_flags():
    from nfrtool.nn.train.config import use_amp, use_device_solver

    cpu, cuda = torch.device("cpu"), torch.device("cuda", 0)
    cfg = TrainConfig.from_preset("tiny", amp=True)
    assert use_amp(cfg, cuda) is True and use_amp(cfg, cpu) is False  # never half precision on the CPU
    assert use_device_solver(cfg, cuda) is True and use_device_solver(cfg, cpu) is False  # auto
    assert use_device_solver(TrainConfig.from_preset("tiny", device_solver="on"), cpu) is True
    with pytest.raises(Exception, match="device_solver"):
        use_device_solver(TrainConfig.from_preset("tiny", device_solver="gpu"), cpu)


def test_gpu_script_fails_fast_without_cuda(tmp_path, capsys):
    if torch.cuda.is_available():
        pytest.skip("a CUDA device is present")
    rc = _gpu_script().main(["-o", str(tmp_path / "out"), "--facekit", str(tmp_path)])
    assert rc == 2 and not (tmp_path / "out").exists()  # before any work
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: no CUDA device")


@pytest.mark.slow
@pytest.mark.facekit
def test_gpu_script_runs_its_code_path_on_cpu(tmp_path, facekit_dir, arkit_csv, monkeypatch):
    """benchmarks/gpu_train.py end to end on the CPU: data, a time-budgeted, time-scheduled run on
    the device solver (dense Cholesky, here on the CPU), AMP asked for but off, eval, outputs kept."""
    import json

    mod = _gpu_script()
    from pathlib import Path

    arkit = Path(arkit_csv).parent
    if not all((arkit / n).is_file() for n in mod.ARKIT_FILES):
        pytest.skip("the model card's ARKit recordings are not beside the test one")
    out = tmp_path / "gpu"
    import nfrtool.nn.train.config as T

    orig = T.TrainConfig.from_preset

    def on_device_solver(*a, **k):  # the CUDA default (auto -> on) forced on the CPU
        return orig(*a, **{**k, "device_solver": "on"})

    monkeypatch.setattr(T.TrainConfig, "from_preset", on_device_solver)
    rc = mod.main(["-o", str(out), "--facekit", str(facekit_dir), "--arkit-dir", str(arkit), "--device", "cpu",
                   "--preset", "tiny", "--minutes", "0.2", "--steps", "40", "--small-data", "--amp",
                   "--eval-samples", "3", "--threads", "1", "--batch-size", "2", "--no-image"])
    assert rc == 0
    s = json.loads((out / "run" / "summary.json").read_text())
    assert s["stopped_by_time"] is True and 0 < s["steps"] < 40 and s["time_s"] < 12 + 10
    assert s["amp"] is False and s["device_solver"] is True and s["device"] == "cpu"
    model = load_model(out / "run" / "model.pt", device="cpu")
    assert model.step == s["steps"] and model.meta["train"]["time_schedule"] is True
    assert model.config.use_image is False and model.meta["train"]["device_solver"] == "on"
    assert "code_motion_ratio" in model.meta["metrics"]
    ev = json.loads((out / "eval.json").read_text())
    assert ev["n_frames"] == 3 and "code_motion" in ev and ev["env"]["device"] == "cpu"
    assert (out / "eval.md").read_text().startswith("**Inverse rigging")
    assert "gpu_train: done" in (out / "gpu_train.log").read_text()
    rows = list(csv.DictReader(open(out / "run" / "log.csv")))
    assert int(rows[-1]["step"]) == s["steps"] and rows[-1]["val_mm"] != ""


@pytest.mark.slow  # > 3 s on 2 cores (quick tier: pytest -m 'not slow')
def test_triangle_subset_steps_and_small_output_init(tmp_path, tiny_data):
    """jac_subset: L_g alone on random triangles between full steps (Poisson, L_v, L_n every
    full_every-th step); decoder_out_scale shrinks the decoder's initial output layer; a
    process-time budget stops the run."""
    out = tmp_path / "run"
    s = train(TrainConfig.from_preset("tiny", out=str(out), data=[str(tiny_data)], steps=6, warmup_steps=3,
                                      threads=1, progress=False, model={"use_image": False}, jac_subset=64,
                                      full_every=3, decoder_out_scale=0.01))
    rows = list(csv.DictReader(open(out / "log.csv")))
    assert len(rows) == 6 and s["stopped_by_time"] is False and s["cpu_s"] > 0
    full = [float(r["L_v"]) > 0 for r in rows]
    assert full == [True, False, False, True, False, False]  # steps 0 and 3 are full
    assert all(np.isfinite(float(r["L_g"])) and float(r["L_g"]) > 0 for r in rows)
    # a 0.01-scaled output layer: the first step's Jacobians are close to the mean -> small L_v
    train(TrainConfig.from_preset("tiny", out=str(tmp_path / "r2"), data=[str(tiny_data)], steps=1,
                                  threads=1, progress=False, model={"use_image": False}))
    assert float(rows[0]["L_v"]) < 0.1 * float(next(csv.DictReader(open(tmp_path / "r2" / "log.csv")))["L_v"])
    s = train(TrainConfig.from_preset("tiny", out=str(tmp_path / "r3"), data=[str(tiny_data)], steps=1000,
                                      threads=1, progress=False, model={"use_image": False}, max_time_s=1.0,
                                      time_clock="process"))
    assert s["stopped_by_time"] is True and s["steps"] < 1000 and s["steps_planned"] == 1000
    with pytest.raises(Exception, match="time_clock"):
        train(TrainConfig.from_preset("tiny", out=str(tmp_path / "r4"), data=[str(tiny_data)], steps=1,
                                      threads=1, progress=False, model={"use_image": False}, time_clock="gpu"))


def test_ablation_arms_are_valid_configs_and_paper_stays_paper(tmp_path):
    """benchmarks/train_profile.py's arms load through the TOML config path; the paper preset keeps
    every speed-up off (all triangles and the Poisson solve every step, no budget, paper init, lr 1e-4)."""
    import importlib.util
    import sys
    from pathlib import Path

    from nfrtool.nn.train.config import load_config_file

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "train_profile.py"
    spec = importlib.util.spec_from_file_location("train_profile", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["train_profile"] = mod
    spec.loader.exec_module(mod)
    for arm in mod.ARMS:
        f = tmp_path / f"{arm}.toml"
        f.write_text(mod._toml(mod.ablation_config(arm, 100)))
        cfg = TrainConfig.from_preset("small", **load_config_file(f))
        assert cfg.max_time_s == 100.0 and cfg.time_clock == "process" and cfg.time_schedule is True
        assert (cfg.jac_subset > 0) == ("subset" in arm or arm == "combo")
    paper = TrainConfig.from_preset("paper")
    assert (paper.jac_subset, paper.max_time_s, paper.time_schedule, paper.decoder_out_scale, paper.amp) == \
        (0, None, False, 1.0, False)
    assert paper.lr == 1e-4 and paper.epochs == 300 and paper.lr_decay == 0.75


@pytest.mark.slow  # ~20 s: prepares two identities and evaluates
def test_basis_objective_trains_bases_encoder_and_full_steps(tmp_path, tiny_data):
    """objective 'basis': L_b (logged as L_g) every step, the encoder every enc_every-th step, the
    Poisson solve (L_v, L_n) every full_every-th step; the model evaluates with ABS rows."""
    from nfrtool.nn.evaluate import METHODS_ABS, evaluate

    out = tmp_path / "run"
    small = dict(width=16, k_eig=16, image_size=32, dec_width=32, dec_depth=3, groups=4, n_freq=3,
                 local_features=8, residual_width=16)
    s = train(TrainConfig.from_preset("basis", out=str(out), data=[str(tiny_data)], steps=6, threads=1,
                                      progress=False, model=small, basis_pool=2, basis_triangles=256,
                                      full_every=3, enc_every=2, augment=0.0, retriangulate=0.0, val_every=6,
                                      val_samples=4))
    rows = list(csv.DictReader(open(out / "log.csv")))
    assert len(rows) == 6 and s["steps"] == 6
    assert [float(r["L_v"]) > 0 for r in rows] == [True, False, False, True, False, False]
    assert [float(r["L_enc"]) > 0 for r in rows] == [True, False, True, False, True, False]
    assert all(float(r["L_g"]) > 0 for r in rows)
    model = load_model(out / "model.pt", device="cpu")
    assert model.is_basis and model.meta["train"]["objective"] == "basis"
    r = evaluate(model, tiny_data, max_samples=4, baseline=False, progress=False)
    for name in METHODS_ABS:
        assert name in r["results"] and np.isfinite(r["results"][name]["mean"])
    assert "code_motion_abs" in r
    with pytest.raises(Exception, match="objective"):
        train(TrainConfig.from_preset("tiny", out=str(tmp_path / "x"), data=[str(tiny_data)], steps=1, threads=1,
                                      progress=False, objective="magic"))


def _memoized_retriangulate(monkeypatch):
    """``nfrtool.faces.augment.retriangulate`` remembered by its inputs (it is deterministic:
    test_augment.py::test_retriangulate_carries_every_shape checks that), so two runs that draw the same
    identity on the same triangulation pay for it once; returns the list of computed calls."""
    import hashlib

    import nfrtool.faces.augment as augment

    real, memo, calls = augment.retriangulate, {}, []

    def retriangulate(shapes, faces, ratio=1.5, **kw):
        h = hashlib.sha1(np.ascontiguousarray(shapes, np.float64).tobytes())
        h.update(np.ascontiguousarray(faces, np.int64).tobytes())
        key = (h.hexdigest(), float(ratio), tuple(sorted(kw.items())))
        if key not in memo:
            calls.append(key)
            memo[key] = real(shapes, faces, ratio, **kw)
        return memo[key]

    monkeypatch.setattr(augment, "retriangulate", retriangulate)
    return calls


@pytest.mark.slow  # > 10 s on 2 cores (quick tier: pytest -m 'not slow')
def test_basis_fine_tune_from_init_on_retriangulated_identities(tmp_path, tiny_data, monkeypatch):
    """--init starts from a checkpoint's weights and config (its normalisation kept); retriangulate 1
    trains only on identities on their own new triangulations (subjects cached per triangulation)."""
    retri_calls = _memoized_retriangulate(monkeypatch)  # the final train() redraws identity 0 (~15 s each)
    small = dict(width=16, k_eig=16, image_size=32, dec_width=32, dec_depth=3, groups=4, n_freq=3,
                 local_features=8, residual_width=16)
    base = dict(data=[str(tiny_data)], threads=1, progress=False, basis_pool=1, basis_triangles=128,
                full_every=0, enc_every=0, augment=0.0, val_every=100, val_samples=2)
    train(TrainConfig.from_preset("basis", out=str(tmp_path / "a"), steps=2, model=small, retriangulate=0.0, **base))
    first = load_model(tmp_path / "a" / "model.pt", device="cpu")
    cfg = TrainConfig.from_preset("basis", out=str(tmp_path / "b"), steps=2, init=str(tmp_path / "a" / "model.pt"),
                                  retriangulate=1.0, retriangulate_ratio=[1.4, 1.6], **base)
    from nfrtool.nn.train.basis import _basis_subject
    from nfrtool.nn.train.setup import resume_run, setup_run

    run = setup_run(cfg)
    resume_run(run)
    assert run.model.config.dec_width == 32
    for k, v in first.state_dict().items():
        assert torch.equal(v, run.model.state_dict()[k]), k
    subj = _basis_subject(run, 0, None, True)
    low = _basis_subject(run, 0, None, False)
    assert 1.3 < len(subj.src.mesh.faces) / len(low.src.mesh.faces) < 1.7
    assert subj.targets.shape[0] == len(subj.src.mesh.faces) and torch.isfinite(subj.targets).all()
    assert subj.src.mesh.template_points.shape == (len(subj.shapes[0]), 3)
    assert _basis_subject(run, 0, None, True) is subj
    s = train(cfg)
    assert s["steps"] == 2
    assert len(retri_calls) == 1  # train() retriangulated the same identity with the same ratio (memo hit)
    with pytest.raises(Exception, match="weights do not fit"):
        train(TrainConfig.from_preset("basis", out=str(tmp_path / "c"), steps=1, init=str(tmp_path / "a" / "model.pt"),
                                      **(base | {"model": {"dec_width": 64}})))


def test_basis_vertex_loss_is_zero_for_the_rig_bases_and_logged_every_nth_step(tmp_path, tiny_data):
    """L_bv solves bases as displacements: the rig's own target bases give (nearly) zero, a 10 %
    scaling of them gives 1 % of the shapes' mean square; basis_vertex_every=2 logs it (in L_v)
    on every 2nd step only, with gradients into the decoder."""
    from nfrtool.nn.train.basis import _basis_subject, _basis_vertex_loss
    from nfrtool.nn.train.setup import setup_run

    small = dict(width=16, k_eig=16, image_size=32, dec_width=32, dec_depth=3, groups=4, n_freq=3,
                 local_features=8, residual_width=16)
    base = dict(data=[str(tiny_data)], threads=1, progress=False, model=small, basis_pool=1, basis_triangles=128,
                full_every=0, enc_every=0, augment=0.0, retriangulate=0.0, val_every=100, val_samples=2)
    run = setup_run(TrainConfig.from_preset("basis", out=str(tmp_path / "a"), steps=1, **base))
    subj = _basis_subject(run, 0, None, False)
    ks = np.array([3, 26, 40])
    T = subj.targets
    D = subj.shapes[1 + ks] - subj.shapes[0][None]
    ms = float(np.square(D - D.mean(axis=1, keepdims=True)).sum(-1).mean())
    assert float(_basis_vertex_loss(run.model, subj, T, ks)) < 1e-8 * ms + 1e-12
    scaled = T.clone()
    scaled[:, 1:] *= 1.1
    assert float(_basis_vertex_loss(run.model, subj, scaled, ks)) == pytest.approx(0.01 * ms, rel=1e-3)
    out = tmp_path / "b"
    train(TrainConfig.from_preset("basis", out=str(out), steps=4, basis_vertex_every=2, basis_vertex_k=4, **base))
    rows = list(csv.DictReader(open(out / "log.csv")))
    assert [float(r["L_v"]) > 0 for r in rows] == [True, False, True, False]  # steps 0 and 2 (logged 1-based)


@pytest.mark.slow  # standardizes and fits the ARKit face mesh (~20 s)
def test_stage2_rig_steps_train_the_extra_bases(tmp_path, tiny_data, wild_dir, facekit_dir):
    """--rig: every rig_every-th step supervises the extras on an artist rig (ARKit face mesh + its
    51 targets); the model records 52 rig extras and fit_codes then fits them next to z_FACS."""
    from nfrtool.exchange.names import ARKIT_NAMES, AU_INDEX
    from nfrtool.nn.codefit import fit_codes
    from nfrtool.nn.train.basis import _rig_subject
    from nfrtool.nn.train.setup import resume_run, setup_run

    small = dict(width=16, k_eig=16, image_size=32, dec_width=32, dec_depth=3, groups=4, n_freq=3,
                 local_features=8, residual_width=16)
    rig = {"neutral": str(wild_dir / "arkit_reference_neutral.obj"),
           "targets": str(wild_dir / "arkit_reference_blendshapes.zip")}
    cfg = TrainConfig.from_preset("basis", out=str(tmp_path / "r"), data=[str(tiny_data)], steps=4, threads=1,
                                  progress=False, model=small, basis_pool=1, basis_triangles=128, full_every=0,
                                  enc_every=100, augment=0.0, retriangulate=0.0, val_every=100, val_samples=2, rigs=[rig],
                                  rig_every=2, facekit=str(facekit_dir))
    run = setup_run(cfg)
    resume_run(run)
    subj = _rig_subject(run, 0)
    assert int(subj.present.sum()) == 51 and not bool(subj.present[ARKIT_NAMES.index("TongueOut")])
    j = ARKIT_NAMES.index("JawOpen")
    assert float(subj.to_ict[j, AU_INDEX["jawOpen"]]) == 1.0 and float(subj.to_ict[j].sum()) == 1.0
    assert float(subj.to_ict[ARKIT_NAMES.index("BrowInnerUp")].sum()) == 2.0
    assert subj.targets.shape == (len(subj.src.mesh.faces), 52, 9) and torch.isfinite(subj.targets).all()
    assert subj.src.mesh.template_points.shape == subj.src.mesh.vertices.shape
    s = train(cfg)
    rows = list(csv.DictReader(open(tmp_path / "r" / "log.csv")))
    assert [r["stage"] for r in rows].count("2") == 2 and s["steps"] == 4
    model = load_model(tmp_path / "r" / "model.pt", device="cpu")
    assert model.meta["train"]["rig_extras"] == 52
    from click.testing import CliRunner

    from nfrtool.cli import cli

    res = CliRunner().invoke(cli, ["info", str(tmp_path / "r" / "model.pt"), "--no-probe"])
    assert res.exit_code == 0 and "stage 2 on 1 artist rig(s): 52 extra code entries" in res.output, res.output
    mesh = subj.src.mesh
    z = fit_codes(model, mesh, mesh.vertices[None] + 0.0)
    assert z.shape == (1, 128) and np.allclose(z[:, 53 + 52:], 0)
    with pytest.raises(Exception, match="neutral and targets"):
        train(TrainConfig.from_preset("basis", out=str(tmp_path / "x"), data=[str(tiny_data)], steps=1,
                                      progress=False, rigs=[{"neutral": "a.obj"}]))


def test_gpu_script_default_run_is_the_packaged_models_configuration(tmp_path):
    mod = _gpu_script()
    cfg = mod.train_config(mod.RUNS["basis"], tmp_path / "run", tmp_path / "data", "cpu", False, 1, minutes=8)
    assert cfg.objective == "basis" and cfg.lr == 2e-3 and cfg.warmup_steps == 0 and cfg.batch_size == 4
    assert cfg.retriangulate == 0.5 and cfg.max_time_s == 480 and cfg.time_schedule is True
    assert mod.RUNS["small"].preset == "small"
    enc = mod.train_config(mod.RUNS["encoder"], tmp_path / "run", tmp_path / "data", "cpu", False, 1, minutes=8)
    assert enc.objective == "encoder" and enc.model == {"expr_head": "pooled"} and enc.init_skip == ["dn_e."]
    assert Path(enc.init).is_file() and enc.init.endswith("nfr-default.pt")


@pytest.mark.slow  # ~15 s: prepares an identity and trains a few steps
def test_encoder_objective_trains_only_the_expression_encoder(tmp_path, tiny_data):
    """objective 'encoder' from an init checkpoint with a new (pooled) expression head: L_enc every step,
    every weight but DN_e's and the CNN's exactly as in the checkpoint, the head's normalisation
    recalibrated at the end; init_skip starts named weights afresh."""
    import torch

    from nfrtool.nn.checkpoint import load_checkpoint

    small = dict(width=16, k_eig=16, image_size=32, dec_width=32, dec_depth=3, groups=4, n_freq=3,
                 local_features=8, residual_width=16)
    base = tmp_path / "base"
    train(TrainConfig.from_preset("basis", out=str(base), data=[str(tiny_data)], steps=1, threads=1, progress=False,
                                  model=small, basis_pool=1, basis_triangles=64, augment=0.0, retriangulate=0.0,
                                  val_every=100, val_samples=2))
    out = tmp_path / "enc"
    s = train(TrainConfig.from_preset("basis", out=str(out), data=[str(tiny_data)], steps=4, threads=1, progress=False,
                                      objective="encoder", init=str(base / "model.pt"), model={"expr_head": "pooled"},
                                      basis_pool=2, batch_size=3, lambda_e=1.0, augment=0.0, retriangulate=0.0,
                                      val_every=100, val_samples=2))
    rows = list(csv.DictReader(open(out / "log.csv")))
    assert len(rows) == 4 == s["steps"] and all(float(r["L_enc"]) > 0 and float(r["L_g"]) == 0 for r in rows)
    a, b = load_checkpoint(base / "model.pt")["model"], load_checkpoint(out / "model.pt")
    assert b["config"].expr_head == "pooled"
    w = b["model"]
    for k, v in a.items():
        if not k.startswith(("dn_e.", "cnn.")):
            assert torch.equal(v, w[k]), k
    assert any(not torch.equal(a[k], w[k]) for k in a if k.startswith("cnn."))
    rm, rv = w["dn_e.norm.running_mean"], w["dn_e.norm.running_var"]
    assert rm.abs().sum() > 0 and not torch.allclose(rv, torch.ones_like(rv))  # recalibrated, not the fresh 0 / 1
    # init_skip: the same head, DN_e afresh (its weights differ from the checkpoint's before any step)
    out2 = tmp_path / "skip"
    train(TrainConfig.from_preset("basis", out=str(out2), data=[str(tiny_data)], steps=1, threads=1, progress=False,
                                  objective="encoder", init=str(base / "model.pt"), init_skip=["dn_e."], lr=0.0,
                                  basis_pool=1, batch_size=2, augment=0.0, retriangulate=0.0, val_every=100,
                                  val_samples=2))
    c = load_checkpoint(out2 / "model.pt")["model"]
    assert not torch.equal(c["dn_e.first.weight"], a["dn_e.first.weight"])
    assert torch.equal(c["dn_i.first.weight"], a["dn_i.first.weight"])
