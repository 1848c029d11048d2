"""ICT datasets and scan-sequence loaders."""
from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from nfrtool.core.errors import MeshError, NfrError
from nfrtool.exchange.mesh import Mesh, read_mesh, write_mesh
from nfrtool.exchange.names import AU_NAMES
from nfrtool.faces.ict import load_rig, make_template
from nfrtool.nn.data import ICTDataset, build_dataset, load_scan_sequence, random_aus, read_multiface_tracked

SIZES = dict(n_random_ids=8, n_random_aus=10, n_real_ids=4, n_real_frames=30)


@pytest.fixture(scope="module")
def rig(facekit_dir):
    return load_rig(facekit_dir, progress=False)


@pytest.fixture(scope="module")
def built(tmp_path_factory, facekit_dir, arkit_csv, rig):
    out = tmp_path_factory.mktemp("ictdata")
    manifest = build_dataset(facekit_dir, out, [arkit_csv], seed=3, rig=rig, **SIZES)
    return out, manifest


@pytest.fixture(scope="module")
def ds(built, rig):
    return ICTDataset(built[0], rig=rig)


def test_manifest_counts(built):
    out, m = built
    assert json.loads((out / "manifest.json").read_text()) == m
    assert m["counts"]["random_au"] == {"train": 60, "val": 10, "test": 10}  # 6/1/1 identities x 10
    ra = m["counts"]["real_au"]
    assert ra == {"train": 4 * 24, "val": 4 * 3, "test": 4 * 3}  # 8:1:1 on 30 frames x 4 ids
    assert m["counts"]["total"] == 80 + 120
    assert m["template"]["name"] == "low" and m["seed"] == 3
    assert m["sources"][0]["size"] > 0 and m["sources"][0]["frames"] > 30
    assert (out / "samples.npz").stat().st_size < 200_000


def test_test_identities_disjoint(built, ds):
    z = np.load(built[0] / "samples.npz")
    ids, split = z["identities"], z["split"]
    per_sample = ids[z["identity_index"]]
    trainval = per_sample[split != 2]
    test = per_sample[split == 2]
    assert np.all(trainval[:, 90:] == 0)            # held-out modes never used for train/val
    assert np.all(np.abs(test[:, 90:]).sum(1) > 0)  # every test identity uses them
    tv_rows = {r.tobytes() for r in trainval}
    assert not any(r.tobytes() in tv_rows for r in test)
    # Random-AU splits by identity: no identity index shared between splits
    ra = z["dataset"] == 0
    sets = [set(z["identity_index"][ra & (split == s)]) for s in range(3)]
    assert not (sets[0] & sets[1]) and not (sets[0] & sets[2]) and not (sets[1] & sets[2])
    # Real-AU splits on frames
    rl = z["dataset"] == 1
    fr = [set(z["frame"][rl & (split == s)]) for s in range(3)]
    assert not (fr[0] & fr[1]) and not (fr[0] & fr[2]) and not (fr[1] & fr[2])


def test_sample_equals_rig(ds, rig):
    assert len(ds) == 200
    low = ds.template
    for i in (0, 75, 199):
        s = ds[i]
        assert s["neutral"].shape == (low.n_vertices, 3) and s["neutral"].dtype == np.float64
        assert s["aus"].shape == (53,) and s["identity"].shape == (100,)
        full = rig.evaluate(s["identity"], s["aus"])[low.vertex_ids]
        assert np.abs(s["expression"] - full).max() < 1e-12
        assert np.abs(s["neutral"] - rig.evaluate(s["identity"])[low.vertex_ids]).max() < 1e-12
    b = ds.batch([0, 75])
    assert np.allclose(b["expression"][1], ds[75]["expression"], atol=1e-12)


def test_split_views(ds):
    assert len(ds.split("train")) + len(ds.split("val")) + len(ds.split("test")) == len(ds)
    te = ds.split("test")
    assert all(te[i]["split"] == "test" for i in range(len(te)))
    real_val = ds.subset("real_au").split("val")
    assert len(real_val) == 12 and real_val[0]["dataset"] == "real_au"


def test_real_au_values_from_csv(ds, arkit_csv):
    from nfrtool.exchange.weights import read_livelink

    w, _ = read_livelink(arkit_csv)
    z = ds._shared["samples"]
    g = int(np.nonzero(z["dataset"] == 1)[0][0])
    assert np.array_equal(z["aus"][g], w[z["frame"][g]].astype(np.float32))


def test_random_aus_properties():
    a = random_aus(np.random.default_rng(0), 500)
    active = (a > 0).sum(1)
    assert a.min() >= 0 and a.max() <= 1
    assert active.min() >= 1 and active.max() <= 16
    L, R = AU_NAMES.index("mouthSmile_L"), AU_NAMES.index("mouthSmile_R")
    assert ((a[:, L] > 0) & (a[:, R] > 0)).sum() > 0  # pairs often together


def test_deterministic(tmp_path, facekit_dir, arkit_csv, rig, built):
    m = build_dataset(facekit_dir, tmp_path / "again", [arkit_csv], seed=3, rig=rig, **SIZES)
    a, b = np.load(built[0] / "samples.npz"), np.load(tmp_path / "again" / "samples.npz")
    for k in a.files:
        assert np.array_equal(a[k], b[k]), k
    assert m["counts"] == built[1]["counts"]
    other = build_dataset(facekit_dir, tmp_path / "other", [arkit_csv], seed=4, rig=rig, **SIZES)
    assert not np.array_equal(np.load(tmp_path / "other" / "samples.npz")["identities"], a["identities"])
    assert other["seed"] == 4


def test_export_obj_and_cli(ds, built, tmp_path, facekit_dir):
    p = ds.export_obj(5, tmp_path / "s5.obj")
    m = read_mesh(p)
    assert m.n_faces == ds.template.n_faces
    assert np.abs(m.vertices - ds[5]["expression"]).max() < 1e-5
    from nfrtool.cli.data import data_group

    res = CliRunner().invoke(data_group, ["export", str(built[0]), "7", "--neutral", "-o", str(tmp_path / "n.obj"),
                                          "--facekit", str(facekit_dir)])
    assert res.exit_code == 0, res.output
    assert np.abs(read_mesh(tmp_path / "n.obj").vertices - ds[7]["neutral"]).max() < 1e-5
    res = CliRunner().invoke(data_group, ["export", str(built[0]), "9999", "-o", str(tmp_path / "x.obj")])
    assert res.exit_code == 2


def test_data_cli_build(tmp_path, facekit_dir, arkit_csv):
    from nfrtool.cli.data import data_group

    out = tmp_path / "d"
    res = CliRunner().invoke(data_group, ["ict", "--facekit", str(facekit_dir), "--arkit", str(arkit_csv),
                                          "--out", str(out), "--random-aus", "3", "--real-ids", "2",
                                          "--real-frames", "10", "--seed", "1"])
    assert res.exit_code == 0, res.output
    m = json.loads((out / "manifest.json").read_text())
    assert m["counts"]["total"] == 8 * 3 + 2 * 10


# --------------------------------------------------------------------------- scan sequences

def _reflip(faces: np.ndarray) -> np.ndarray:
    """Another triangulation of ICT's fan-triangulated quads: each quad (a,b,c),(a,c,d) is
    split along its other diagonal, (b,c,d),(b,d,a)."""
    f = faces.copy()
    i = np.nonzero((f[:-1, 0] == f[1:, 0]) & (f[:-1, 2] == f[1:, 1]))[0]
    i = i[np.concatenate([[True], np.diff(i) > 1])] if len(i) else i  # non-overlapping pairs
    a, b, c, d = faces[i, 0], faces[i, 1], faces[i, 2], faces[i + 1, 2]
    f[i] = np.stack([b, c, d], 1)
    f[i + 1] = np.stack([b, d, a], 1)
    return f


def _make_sequence(folder, rig, n=4, noise=0.01, seed=0, neutral_name="neutral.obj"):
    tm = make_template(rig, "high")
    small = rig.restrict(tm)
    faces = _reflip(tm.faces)
    assert np.sum(np.any(faces != tm.faces, axis=1)) > tm.n_faces // 2
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    wi = rng.standard_normal(100)
    neutral = small.evaluate(wi)
    if neutral_name:
        write_mesh(folder / neutral_name, Mesh(neutral, faces))
    frames = []
    for k in range(n):
        we = np.zeros(53)
        we[rng.integers(53)] = rng.uniform(0.3, 1)
        v = small.evaluate(wi, we) + rng.normal(0, noise, neutral.shape)
        write_mesh(folder / f"frame{k + 1}.obj", Mesh(v, faces))
        frames.append(v)
    return neutral, np.array(frames), faces


def test_scan_sequence_loader(tmp_path, rig):
    neutral, frames, faces = _make_sequence(tmp_path / "subj", rig)
    m, got = load_scan_sequence(tmp_path / "subj")
    assert got.shape == frames.shape and np.array_equal(m.faces, faces)
    assert np.abs(m.vertices - neutral).max() < 1e-5 and np.abs(got - frames).max() < 1e-5
    m2, got2 = load_scan_sequence(tmp_path / "subj", neutral_frame="frame2.obj")
    assert len(got2) == len(frames) and np.abs(m2.vertices - frames[1]).max() < 1e-5
    m3, _ = load_scan_sequence(tmp_path / "subj", neutral_frame=0)
    assert np.abs(m3.vertices - frames[0]).max() < 1e-5


def test_scan_sequence_topology_error(tmp_path, rig):
    _, frames, faces = _make_sequence(tmp_path / "subj", rig, n=3)
    # frame3 with another triangulation (one quad's diagonal flipped)
    bad = faces.copy()
    bad[0] = bad[0][::-1]
    write_mesh(tmp_path / "subj" / "frame3.obj", Mesh(frames[2], bad))
    with pytest.raises(MeshError, match="frame3.obj"):
        load_scan_sequence(tmp_path / "subj")
    (tmp_path / "subj" / "neutral.obj").unlink()
    with pytest.raises(NfrError, match="neutral"):
        load_scan_sequence(tmp_path / "subj")


def test_multiface_layout(tmp_path, rig):
    root = tmp_path / "m--20180227--0000--6795937--GHS"
    _, f1, faces = _make_sequence(root / "tracked_mesh" / "E001_Neutral_Eyes_Open", rig, n=2, neutral_name=None, seed=1)
    _, f2, _ = _make_sequence(root / "tracked_mesh" / "E057_Cheeks_Puffed", rig, n=2, neutral_name=None, seed=2)
    # the .bin variant for one frame, and a head-pose file
    (f2[0].astype(np.float32)).tofile(root / "tracked_mesh" / "E057_Cheeks_Puffed" / "frame1.bin")
    seq = read_multiface_tracked(root)
    assert seq.frames.shape == (4, f1.shape[1], 3)
    assert [e for e, _ in seq.labels] == ["E001_Neutral_Eyes_Open"] * 2 + ["E057_Cheeks_Puffed"] * 2
    assert np.abs(seq.frames[2] - f2[0]).max() < 1e-4 and np.abs(seq.neutral.vertices - f1[0]).max() < 1e-5
    assert seq.transforms is None
    sub = read_multiface_tracked(root / "tracked_mesh", expressions=["E057_Cheeks_Puffed"], max_frames=1)
    assert len(sub.frames) == 1
