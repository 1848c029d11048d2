"""retarget / encode / rig / animate / blendshapes end to end (CLI), on procedural faces.

Uses a freshly initialised tiny NFR checkpoint (plumbing, shapes, frames, atomicity); the
quality of the shipped model is measured in benchmarks and the model card.
"""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from nfrtool.cli import cli
from nfrtool.exchange.gltf import read_glb_targets
from nfrtool.exchange.mesh import Mesh, read_mesh, write_mesh
from nfrtool.exchange.names import AU_INDEX, AU_NAMES
from nfrtool.exchange.weights import read_weights, write_weights
from nfrtool.faces.procedural import IDENTITIES, delaunay_face, expression_offsets, grid_face, keyframed_performance
from nfrtool.jobs.retarget import Prepared
from nfrtool.nn.checkpoint import save_checkpoint
from nfrtool.nn.model import NFR, preset


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    torch.manual_seed(0)
    m = NFR(preset("tiny", use_image=False))
    p = tmp_path_factory.mktemp("model") / "tiny.pt"
    save_checkpoint(p, m, step=0, meta={"note": "untrained, for plumbing tests"})
    return p


@pytest.fixture(scope="module")
def faces_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("faces")
    sv, sf = grid_face(IDENTITIES["ada"], n=28)
    tv, tf = delaunay_face(IDENTITIES["bo"], n_points=900)
    write_mesh(d / "tgt.obj", vertices=tv, faces=tf)
    w = keyframed_performance(5)
    for i in range(5):
        write_mesh(d / "src" / f"f{i}.obj", vertices=sv + expression_offsets(sv, w[i]), faces=sf)
    return d


def _run(args):
    r = CliRunner().invoke(cli, ["--quiet", *args])
    assert r.exit_code == 0, r.output
    return r


def test_prepared_maps_back_and_set_aside_parts_follow():
    v, f = grid_face(n=12)
    extra = v[:5] + [0, 0, -1.0]  # a floating part the model does not see
    user = Mesh(np.concatenate([v, extra]) * 10.0, f)  # millimetres
    M = np.eye(4)
    M[:3, :3] *= 0.1
    p = Prepared(user, v, f, np.arange(len(v)), M)
    np.testing.assert_allclose(p.to_canonical(user.vertices), v, atol=1e-12)
    moved = v + [0, 0.5, 0]
    back = p.to_user(moved[None])[0]
    np.testing.assert_allclose(back[: len(v)], moved * 10, atol=1e-9)
    np.testing.assert_allclose(back[len(v):], extra * 10 + [0, 5, 0], atol=1e-9)  # follows nearest kept vertex


def test_retarget_cli_sequence(tmp_path, tiny_model, faces_dir):
    out = tmp_path / "out"
    _run(["retarget", str(faces_dir / "src"), str(faces_dir / "tgt.obj"), "-o", str(out), "--model", str(tiny_model),
          "--no-standardize", "--codes", str(tmp_path / "codes.csv"), "--json", str(tmp_path / "r.json")])
    tgt = read_mesh(faces_dir / "tgt.obj")
    outs = sorted(out.iterdir())
    assert [p.name for p in outs] == [f"f{i}.obj" for i in range(5)]
    for p in outs:
        m = read_mesh(p)
        assert m.n_vertices == tgt.n_vertices and np.array_equal(m.faces, tgt.faces)
        assert np.all(np.isfinite(m.vertices))
        assert abs(np.ptp(m.vertices[:, 1]) - np.ptp(tgt.vertices[:, 1])) < 0.5 * np.ptp(tgt.vertices[:, 1])
    w, frames = read_weights(tmp_path / "codes.csv")
    assert w.shape == (5, 53) and frames == [f"f{i}" for i in range(5)]
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["method"] == "nfr" and rep["written"] == 5
    _run(["retarget", str(faces_dir / "src"), str(faces_dir / "tgt.obj"), "-o", str(out), "--model", str(tiny_model),
          "--no-standardize", "--skip-existing", "--json", str(tmp_path / "r2.json")])
    assert json.loads((tmp_path / "r2.json").read_text())["skipped"] == 5


def test_rig_zero_weights_is_neutral(tmp_path, tiny_model, faces_dir):
    _run(["rig", str(faces_dir / "tgt.obj"), "--set", "jawOpen=0", "-o", str(tmp_path / "n.obj"),
          "--model", str(tiny_model), "--no-standardize"])
    np.testing.assert_allclose(read_mesh(tmp_path / "n.obj").vertices, read_mesh(faces_dir / "tgt.obj").vertices,
                               atol=1e-5)
    w = np.zeros((3, 53))
    w[:, AU_INDEX["jawOpen"]] = [0, 0.5, 1]
    write_weights(tmp_path / "w.csv", w, frames=["a", "b", "c"])
    _run(["rig", str(faces_dir / "tgt.obj"), "--weights", str(tmp_path / "w.csv"), "-o", str(tmp_path / "frames"),
          "--model", str(tiny_model), "--no-standardize"])
    assert sorted(p.name for p in (tmp_path / "frames").iterdir()) == ["a.obj", "b.obj", "c.obj"]
    # weight 0 is the neutral, a non-zero weight moves the face (even an untrained decoder's
    # decode(z) - decode(0) is not zero): a back end that returned the target would pass the above
    tgt = read_mesh(faces_dir / "tgt.obj").vertices
    a, c = (read_mesh(tmp_path / "frames" / f"{n}.obj").vertices for n in "ac")
    np.testing.assert_allclose(a, tgt, atol=1e-5)
    assert np.linalg.norm(c - tgt, axis=1).max() > 1e-3 * np.ptp(tgt, axis=0).max()


def test_animate_from_livelink(tmp_path, tiny_model, faces_dir, arkit_csv):
    _run(["animate", str(faces_dir / "tgt.obj"), "--arkit", str(arkit_csv), "--every", "500", "--end", "1500",
          "-o", str(tmp_path / "anim"), "--model", str(tiny_model), "--no-standardize"])
    assert sorted(p.name for p in (tmp_path / "anim").iterdir()) == ["frame_00000.obj", "frame_00500.obj",
                                                                    "frame_01000.obj"]
    # the frames are the take's rows 0, 500, 1000: the same rows, read here by header with the csv
    # module into a weights file, through `rig --weights`, give the same meshes
    import csv

    from nfrtool.exchange.names import ARKIT_NAMES

    rows = list(csv.DictReader(open(arkit_csv, newline="")))
    lines = [",".join(["frame", *ARKIT_NAMES])]
    for i in (0, 500, 1000):
        lines.append(",".join([f"r{i}", *(rows[i][n] for n in ARKIT_NAMES)]))
    (tmp_path / "rows.csv").write_text("\n".join(lines) + "\n")
    _run(["rig", str(faces_dir / "tgt.obj"), "--weights", str(tmp_path / "rows.csv"), "-o", str(tmp_path / "ref"),
          "--model", str(tiny_model), "--no-standardize"])
    tgt = read_mesh(faces_dir / "tgt.obj").vertices
    for i in (0, 500, 1000):
        got = read_mesh(tmp_path / "anim" / f"frame_{i:05d}.obj").vertices
        np.testing.assert_allclose(got, read_mesh(tmp_path / "ref" / f"r{i}.obj").vertices, atol=1e-5)
    assert np.abs(got - tgt).max() > 1e-3  # the take moves the face


def test_encode_csv_and_livelink(tmp_path, tiny_model, faces_dir):
    _run(["encode", str(faces_dir / "src"), "-o", str(tmp_path / "w.csv"), "--extended", "--model", str(tiny_model),
          "--no-standardize"])
    header = (tmp_path / "w.csv").read_text().splitlines()[0].split(",")
    assert header[0] == "frame" and header[1:54] == list(AU_NAMES) and len(header) == 1 + 128
    _run(["encode", str(faces_dir / "src"), "-o", str(tmp_path / "ll.csv"), "--format", "livelink",
          "--model", str(tiny_model), "--no-standardize"])
    w, _ = read_weights(tmp_path / "ll.csv")
    ext, _ = read_weights(tmp_path / "w.csv")  # the named columns of the --extended file
    pairs = [(AU_INDEX[f"{n}_L"], AU_INDEX[f"{n}_R"]) for n in ("browInnerUp", "cheekPuff")]
    for a, b in pairs:  # ARKit has one shape for each of these ICT pairs: the mean of the two
        ext[:, a] = ext[:, b] = (ext[:, a] + ext[:, b]) / 2
    assert w.shape == (5, 53) and np.abs(ext).max() > 1e-3
    np.testing.assert_allclose(w, ext, atol=2e-6)  # the same codes, by name, in both files


def test_blendshapes_obj_and_glb(tmp_path, tiny_model, faces_dir):
    out = tmp_path / "bs"
    _run(["blendshapes", str(faces_dir / "tgt.obj"), "-o", str(out), "--model", str(tiny_model), "--no-standardize",
          "--names", "ict"])  # the .glb defaults to ARKit names (tests/test_gltf.py)
    names = sorted(p.stem for p in out.glob("*.obj"))
    assert len(names) == 54 and "neutral" in names and "jawOpen" in names
    glb = next(out.glob("*.glb"))
    v, d, tn = read_glb_targets(glb)
    assert tn == list(AU_NAMES) and d.shape == (53, len(v), 3)
    jaw = read_mesh(out / "jawOpen.obj").vertices - read_mesh(out / "neutral.obj").vertices
    np.testing.assert_allclose(d[AU_INDEX["jawOpen"]], jaw, atol=1e-4)
    import trimesh

    scene = trimesh.load(glb)  # an independent reader opens it
    assert len(scene.geometry) == 1


def test_missing_model_is_bad_data(tmp_path, faces_dir):
    """A --model file that does not exist is bad data (exit 1, naming the file), not a usage error."""
    r = CliRunner().invoke(cli, ["retarget", str(faces_dir / "src"), str(faces_dir / "tgt.obj"), "-o",
                                 str(tmp_path / "o"), "--model", str(tmp_path / "none.pt")])
    assert r.exit_code == 1 and "none.pt: no such file" in r.output


@pytest.mark.facekit
def test_auto_method_policy(tiny_model, tmp_path, monkeypatch, facekit_dir):
    """auto: an explicit model means NFR; the FaceKit given means the first of the preference list
    (transfer for retarget, the rig fit for rig/blendshapes); nothing available is a clear error; an
    unknown method is a usage error."""

    import nfrtool.backends as B
    from nfrtool.backends.nfr import NFRBackend
    from nfrtool.core.errors import UsageError

    assert isinstance(B.make_backend("auto", tiny_model, command="retarget"), NFRBackend)
    assert B.auto_choice("retarget", None, facekit_dir) == B.AUTO_PREFERENCE["retarget"][0] == "transfer"
    assert B.auto_choice("blendshapes", None, facekit_dir) == "rig"
    # the session's cache is empty and $NFRTOOL_FACEKIT unset (conftest): without --facekit, auto is nfr
    assert B.auto_choice("retarget", None, None) == "nfr"
    for name, info in list(B.REGISTRY.items()):
        monkeypatch.setitem(B.REGISTRY, name, dataclasses.replace(info, available=lambda model, facekit: False))
    with pytest.raises(UsageError, match="no back end"):
        B.make_backend("auto", None, command="retarget")
    with pytest.raises(UsageError, match="unknown method"):
        B.make_backend("magic")


def test_blendshapes_default_output_folder(tmp_path, tiny_model, faces_dir, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _run(["blendshapes", str(faces_dir / "tgt.obj"), "--model", str(tiny_model), "--no-standardize", "--no-glb"])
    assert len(list((tmp_path / "tgt_blendshapes").glob("*.obj"))) == 54


def test_set_aside_parts_move_rigidly():
    """A set-aside part with faces (an 'eyeball') moves rigidly even when the kept surface
    next to it deforms non-rigidly (a 'lid' sliding over half of it)."""
    from nfrtool.faces.procedural import grid_face

    v, f = grid_face(n=12)
    # a closed tetrahedron-ish part behind the surface
    ball = np.array([[0, 0, -1.0], [0.5, 0, -1.5], [-0.5, 0, -1.5], [0, 0.5, -1.5], [0, -0.5, -1.5]])
    bf = np.array([[0, 1, 3], [0, 3, 2], [0, 2, 4], [0, 4, 1], [1, 4, 2], [1, 2, 3]]) + len(v)
    user = Mesh(np.concatenate([v, ball]), np.concatenate([f, bf]))
    p = Prepared(user, v.copy(), f, np.arange(len(v)), np.eye(4))
    moved = v.copy()
    moved[v[:, 1] > 0] += [0, -0.4, 0]  # the upper half slides down
    out = p.to_user(moved[None])[0][len(v):]
    d = np.linalg.norm(out[:, None] - out[None], axis=-1)
    d0 = np.linalg.norm(ball[:, None] - ball[None], axis=-1)
    np.testing.assert_allclose(d, d0, atol=1e-9)  # distances preserved: rigid


def test_neutral_options(tmp_path, tiny_model, faces_dir):
    """--neutral / --source-neutral are read in the frames' canonical frame; a neutral of
    another topology is a one-line error naming it."""
    src = sorted((faces_dir / "src").glob("*.obj"))
    _run(["encode", str(src[1]), "--neutral", str(src[0]), "-o", str(tmp_path / "w.csv"), "--model", str(tiny_model),
          "--no-standardize"])
    assert read_weights(tmp_path / "w.csv")[0].shape == (1, 53)
    r = CliRunner().invoke(cli, ["--quiet", "retarget", str(src[1]), str(faces_dir / "tgt.obj"), "-o",
                                 str(tmp_path / "o.obj"), "--source-neutral", str(faces_dir / "tgt.obj"),
                                 "--model", str(tiny_model), "--no-standardize"])
    assert r.exit_code == 1 and "tgt.obj" in r.output and "topology" in r.output
    assert not (tmp_path / "o.obj").exists()


def test_cut_rims_follow_vertex_by_vertex():
    """Set-aside faces attached to the kept surface (a cut opening's rim) are not rigid."""
    from nfrtool.faces.procedural import grid_face

    v, f = grid_face(n=12)
    user = Mesh(v, f)
    drop = np.flatnonzero(v[:, 1] > np.percentile(v[:, 1], 80))  # the top rows are "cut"
    kept = np.setdiff1d(np.arange(len(v)), drop)
    p = Prepared(user, v[kept], f[np.isin(f, kept).all(axis=1)], kept, np.eye(4))
    moved = v[kept] + np.c_[np.zeros(len(kept)), np.zeros(len(kept)), 0.1 * v[kept, 0]]  # a shear
    out = p.to_user(moved[None])[0]
    # expected, computed here by brute force: each dropped vertex takes the shear of its nearest kept one
    near = np.argmin(np.linalg.norm(v[drop][:, None] - v[kept][None], axis=-1), axis=1)
    np.testing.assert_allclose(out[drop], v[drop] + np.c_[0 * near, 0 * near, 0.1 * v[kept][near, 0]], atol=1e-12)
    assert np.ptp(out[drop][:, 2] - v[drop][:, 2]) > 0.05  # not one rigid shift: the rim sheared too


def test_cut_rims_follow_the_kept_surface_smoothly(monkeypatch):
    """Set-aside faces attached to the kept surface (a cut opening's inside, a cut-off strip) are not
    rigid: they take the harmonic interpolation of the kept surface's motion (uniform graph
    Laplacian, the kept vertices as boundary). Known answers: a translation comes back exactly; a
    shear stays within the kept displacements (maximum principle), varies across the strip, and
    matches the brute-force harmonic solve (FollowParams.spread_cut_insides, off by default)."""
    import scipy.sparse as sp

    import nfrtool.standardize.frame as frame_module
    from nfrtool.standardize.frame import FollowParams

    monkeypatch.setattr(frame_module, "FOLLOW", FollowParams(spread_cut_insides=True))

    from nfrtool.faces.procedural import grid_face

    v, f = grid_face(n=12)
    user = Mesh(v, f)
    drop = np.flatnonzero(v[:, 1] > np.percentile(v[:, 1], 80))  # the top rows are "cut"
    kept = np.setdiff1d(np.arange(len(v)), drop)
    p = Prepared(user, v[kept], f[np.isin(f, kept).all(axis=1)], kept, np.eye(4))
    shift = p.to_user((v[kept] + [0.3, -0.2, 0.5])[None])[0]
    np.testing.assert_allclose(shift - v, np.broadcast_to([0.3, -0.2, 0.5], v.shape), atol=1e-12)
    dz = 0.1 * v[kept, 0]
    out = p.to_user((v[kept] + np.c_[0 * dz, 0 * dz, dz])[None])[0]
    d = out[drop, 2] - v[drop, 2]
    assert dz.min() - 1e-12 <= d.min() and d.max() <= dz.max() + 1e-12
    assert np.ptp(d) > 0.5 * np.ptp(dz)  # not one rigid shift: the strip sheared too
    # brute force: L u = 0 on the dropped vertices, u = dz on the kept ones
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    A = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(len(v), len(v))).toarray()
    A = ((A + A.T) > 0).astype(float)
    L = np.diag(A.sum(1)) - A
    u = np.linalg.solve(L[np.ix_(drop, drop)], -L[np.ix_(drop, kept)] @ dz)
    np.testing.assert_allclose(d, u, atol=1e-10)


def _face_with_ball():
    """A grid face with a closed 5-vertex shell (an 'eyeball') behind its centre, set aside."""
    v, f = grid_face(n=12)
    c = v.mean(0)
    ball = c + np.array([[0, 0, -1.0], [0.5, 0, -1.5], [-0.5, 0, -1.5], [0, 0.5, -1.5], [0, -0.5, -1.5]])
    bf = np.array([[0, 1, 3], [0, 3, 2], [0, 2, 4], [0, 4, 1], [1, 4, 2], [1, 2, 3]]) + len(v)
    user = Mesh(np.concatenate([v, ball]), np.concatenate([f, bf]))
    return Prepared(user, v.copy(), f, np.arange(len(v)), np.eye(4)), v, ball


def test_closed_shell_stays_when_only_its_lids_move():
    """A blink: the kept vertices nearest the eyeball (its 'lids') close over it; the rest of the
    face is still, so the eyeball must not move at all (it used to follow the lids)."""
    p, v, ball = _face_with_ball()
    lids = np.argsort(np.linalg.norm(v[:, :2] - ball[0, :2], axis=1))[:25]  # the eyeball's nearest kept vertices
    assert np.isin(np.unique(p._nearest()[1]), lids).all()
    upper = lids[v[lids, 1] > ball[0, 1]]
    moved = v.copy()
    moved[upper, 1] -= 0.8 * (v[upper, 1] - ball[0, 1])  # the upper lid closes, the lower one stays
    out = p.to_user(moved[None])[0]
    np.testing.assert_allclose(out[len(v):], ball, atol=1e-9)


def test_closed_shell_moves_with_the_head():
    """The whole kept surface turns and shifts rigidly (a head motion): the eyeball goes with it exactly."""
    p, v, ball = _face_with_ball()
    a = 0.3
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    t = np.array([1.0, -2.0, 0.5])
    lids = np.argsort(np.linalg.norm(v[:, :2] - ball[0, :2], axis=1))[:25]
    upper = lids[v[lids, 1] > ball[0, 1]]
    blink = v.copy()
    blink[upper, 1] -= 0.8 * (v[upper, 1] - ball[0, 1])
    moved = blink @ R.T + t  # a blink on a turning head
    out = p.to_user(moved[None])[0]
    np.testing.assert_allclose(out[len(v):], ball @ R.T + t, atol=1e-9)


def test_rig_target_deform_is_linear_in_the_deltas():
    """The rig back end's prepared target: deform(w) = neutral + sum_k w_k delta_k (no fitting here)."""
    from nfrtool.backends.rig import RigTarget

    rng = np.random.default_rng(0)
    t = RigTarget.__new__(RigTarget)  # skip the fit: give it a neutral and 53 deltas directly
    t.vertices = rng.standard_normal((40, 3))
    t.deltas = rng.standard_normal((53, 40, 3))
    w = rng.uniform(0, 1, (3, 53))
    out = t.deform(np.concatenate([w, np.zeros((3, 75))], axis=1))
    np.testing.assert_allclose(out, t.vertices + np.einsum("nk,kvd->nvd", w, t.deltas), atol=1e-12)
    np.testing.assert_allclose(t.deform(np.zeros((1, 53)))[0], t.vertices, atol=0)


def test_source_standardization_is_computed_on_the_given_neutral(tmp_path):
    """With --source-neutral the source's transform comes from the neutral, not the (expressive) first frame."""
    from nfrtool.exchange.mesh import Mesh, write_mesh
    from nfrtool.faces.procedural import grid_face
    from nfrtool.jobs.options import JobOptions
    from nfrtool.jobs.retarget import _prepare_source

    opts = JobOptions(standardize=False, units="cm")
    v, f = grid_face(n=12)
    write_mesh(tmp_path / "neutral.obj", Mesh(v, f))
    frames = np.stack([v + [0.0, 0.0, 3.0], v + [0.0, 1.0, 3.0]])  # both far from the neutral
    sp, canon, neutral = _prepare_source(Mesh(frames[0], f), frames, tmp_path / "neutral.obj", opts)
    assert np.allclose(neutral.mean(axis=0), 0.0, atol=1e-6)  # centred on the neutral
    assert np.allclose(canon[0] - neutral, [0.0, 0.0, 3.0], atol=1e-5)  # OBJ stores ~7 digits
    sp2, canon2, n2 = _prepare_source(Mesh(frames[0], f), frames, None, opts)
    assert n2 is None and np.allclose(canon2[0].mean(axis=0), 0.0, atol=1e-9)


# --------------------------------------------------------------------------- known answers per command and format


@pytest.fixture(scope="module")
def small(tmp_path_factory, tiny_model):
    """A small target in centimetres and the same face in metres; 3 source frames (cm)."""
    d = tmp_path_factory.mktemp("small")
    tv, tf = grid_face(IDENTITIES["bo"], n=14)
    write_mesh(d / "cm.obj", vertices=tv, faces=tf)
    write_mesh(d / "m.obj", vertices=tv * 0.01, faces=tf)
    sv, sf = grid_face(IDENTITIES["ada"], n=12)
    w = keyframed_performance(3)
    for i in range(3):
        write_mesh(d / "src" / f"f{i}.obj", vertices=sv + expression_offsets(sv, w[i]), faces=sf)
    return d, ["--model", str(tiny_model), "--no-standardize"]


def _csv_columns(path):
    """A CSV read by the csv module: {header: column values} (floats where they parse)."""
    import csv

    rows = list(csv.DictReader(open(path, newline="")))

    def num(x):
        try:
            return float(x)
        except ValueError:
            return x
    return {k: np.array([num(r[k]) for r in rows]) if k != "frame" else [r[k] for r in rows] for k in rows[0]}


def test_encode_values_by_column(tmp_path, small):
    """encode: each column, read by header with the csv module, holds the code the array API finds
    for that frame (named weights in their columns, ext_k = code 53+k with --extended; ARKit pairs
    averaged in a Live Link file)."""
    from nfrtool.exchange.names import ARKIT_NAMES
    from nfrtool.jobs.retarget import retarget_arrays

    d, opts = small
    frames = np.stack([read_mesh(d / "src" / f"f{i}.obj").vertices for i in range(3)])
    faces = read_mesh(d / "src" / "f0.obj").faces
    _, z = retarget_arrays(frames, faces, frames[0], faces, method="nfr", model=opts[1], standardize=False,
                           units="cm")
    assert np.abs(z[:, :53]).max() > 1e-3 and np.abs(z[:, 53:]).max() > 1e-3  # both parts carry something
    _run(["encode", str(d / "src"), "-o", str(tmp_path / "x.csv"), "--extended", "--units", "cm", *opts])
    cols = _csv_columns(tmp_path / "x.csv")
    assert cols["frame"] == ["f0", "f1", "f2"] and len(cols) == 1 + 128
    for j, name in enumerate(AU_NAMES):
        np.testing.assert_allclose(cols[name], z[:, j], atol=1e-6, err_msg=name)
    for k in range(75):
        np.testing.assert_allclose(cols[f"ext_{k}"], z[:, 53 + k], atol=1e-6, err_msg=f"ext_{k}")
    _run(["encode", str(d / "src"), "-o", str(tmp_path / "ll.csv"), "--format", "livelink", "--units", "cm", *opts])
    ll = _csv_columns(tmp_path / "ll.csv")
    assert list(ll)[:2] == ["Timecode", "BlendShapeCount"] and set(ARKIT_NAMES) <= set(ll)
    np.testing.assert_allclose(ll["JawOpen"], z[:, AU_INDEX["jawOpen"]], atol=1e-8)
    np.testing.assert_allclose(ll["EyeBlinkLeft"], z[:, AU_INDEX["eyeBlink_L"]], atol=1e-8)
    np.testing.assert_allclose(ll["CheekPuff"], z[:, [AU_INDEX["cheekPuff_L"], AU_INDEX["cheekPuff_R"]]].mean(1),
                               atol=1e-8)
    assert not ll["TongueOut"].any()


def _world_glb(path):
    """(neutral, targets, names, weights, independent read) in metres: positions x the node's scale."""
    from test_gltf import fallback_report, independent_glb

    assert fallback_report(path)["issues"]["numErrors"] == 0
    g = independent_glb(path)
    s = np.asarray(g["scale"], float)
    return g["positions"] * s, g["targets"] * s, g["names"], g["weights"], g


def test_rig_file_units_centimetre_and_metre(tmp_path, small):
    """rig --set into .glb and .usda, from the same face in cm and in m: the files say their unit
    (node scale 0.01 vs none; metersPerUnit 0.01 vs 1) and in metres hold the same face, the same
    shapes and the pose set (read with pygltflib and pxr, not nfrtool)."""
    pytest.importorskip("pxr")
    from test_usd import _pxr_read

    d, opts = small
    tv = read_mesh(d / "cm.obj").vertices
    got = {}
    for unit in ("cm", "m"):
        for fmt in ("glb", "usda"):
            out = tmp_path / f"{unit}.{fmt}"
            _run(["rig", str(d / f"{unit}.obj"), "--set", "jawOpen=0.7", "--set", "eyeBlinkLeft=0.25", "-o", str(out),
                  "--units", unit, *opts])
            got[unit, fmt] = out
    nc, tc, names, wc, gc = _world_glb(got["cm", "glb"])
    nm, tm, names_m, wm, gm = _world_glb(got["m", "glb"])
    assert gc["scale"] == [0.01] * 3 and gm["scale"] == [1.0, 1.0, 1.0]
    V = len(tv)
    np.testing.assert_allclose(nc[:V], tv * 0.01, atol=1e-7)
    np.testing.assert_allclose(nm[:V], tv * 0.01, atol=1e-7)
    assert names == names_m and len(names) == 52
    np.testing.assert_allclose(tm, tc, atol=1e-6)  # the same shapes in metres
    assert np.abs(tc[names.index("jawOpen")]).max() > 1e-5
    for w in (wc, wm):
        assert w[names.index("jawOpen")] == pytest.approx(0.7) and w[names.index("eyeBlinkLeft")] == pytest.approx(0.25)
        assert np.count_nonzero(w) == 2
    uc, um = _pxr_read(got["cm", "usda"]), _pxr_read(got["m", "usda"])
    assert uc["mpu"] == pytest.approx(0.01) and um["mpu"] == pytest.approx(1.0) and uc["up"] == um["up"] == "Y"
    np.testing.assert_allclose(uc["points"] * uc["mpu"], tv * 0.01, atol=1e-7)
    np.testing.assert_allclose(um["points"] * um["mpu"], tv * 0.01, atol=1e-7)


def test_animate_livelink_shuffled_partial_columns(tmp_path, small):
    """animate from a Live Link take whose columns are reordered and partial: the .glb sampler
    (times at the take's 60 fps) and the .usda time samples (codes 0..N-1) hold each CSV column's
    values on its own shape, 0 on the missing ones."""
    pytest.importorskip("pxr")
    from test_usd import _pxr_read

    from nfrtool.exchange.names import ARKIT_NAMES

    d, opts = small
    rng = np.random.default_rng(3)
    cols = [n for n in ARKIT_NAMES if n not in ("MouthSmileLeft", "BrowInnerUp")]
    rng.shuffle(cols)
    vals = rng.uniform(0, 1, (5, len(cols))).round(3)
    lines = [",".join(["Timecode", *cols[:30], "BlendShapeCount", *cols[30:]])]
    for i in range(5):
        lines.append(",".join([f"10:00:00:{i:02d}.000", *map(str, vals[i, :30]), "50", *map(str, vals[i, 30:])]))
    (tmp_path / "take.csv").write_text("\n".join(lines) + "\n")
    by = {n[0].lower() + n[1:]: vals[:, k] for k, n in enumerate(cols)}  # ARKit CSV -> glTF target names
    _run(["animate", str(d / "cm.obj"), "--arkit", str(tmp_path / "take.csv"), "-o", str(tmp_path / "take.glb"),
          "--units", "cm", *opts])
    *_, names, _, g = _world_glb(tmp_path / "take.glb")
    np.testing.assert_allclose(g["times"], np.arange(5) / 60.0, atol=1e-7)
    assert g["scale"] == [0.01] * 3
    for name in ("jawOpen", "eyeBlinkLeft", "mouthSmileRight", "cheekPuff"):
        np.testing.assert_allclose(g["animation"][:, names.index(name)], by[name], atol=1e-6, err_msg=name)
    assert not g["animation"][:, names.index("mouthSmileLeft")].any()
    assert not g["animation"][:, names.index("browInnerUp")].any()
    _run(["animate", str(d / "cm.obj"), "--arkit", str(tmp_path / "take.csv"), "-o", str(tmp_path / "take.usda"),
          "--units", "cm", *opts])
    u = _pxr_read(tmp_path / "take.usda")
    assert u["times"] == [0.0, 1.0, 2.0, 3.0, 4.0] and u["tcps"] == 60.0 and u["mpu"] == pytest.approx(0.01)
    for name in ("jawOpen", "eyeBlinkLeft", "mouthSmileRight"):
        np.testing.assert_allclose(u["samples"][:, u["names"].index(name)], by[name], atol=1e-6, err_msg=name)
    assert not u["samples"][:, u["names"].index("mouthSmileLeft")].any()


@pytest.mark.slow
def test_blendshapes_and_retarget_files_known_answers(tmp_path, small):
    """blendshapes --format glb,usda from a cm and an m face, retarget -o .glb/.usda: each file,
    read with pygltflib/pxr, holds the OBJ shapes (in metres the same for both units), the codes
    retarget found (mapped to ARKit by name) at time i/fps (glTF) or code i (USD)."""
    pytest.importorskip("pxr")
    from test_usd import _pxr_read

    from nfrtool.exchange.names import ARKIT_SHAPE_NAMES, ict_to_arkit
    from nfrtool.jobs.retarget import retarget_arrays

    d, opts = small
    world = {}
    for unit in ("cm", "m"):
        out = tmp_path / unit
        _run(["blendshapes", str(d / f"{unit}.obj"), "-o", str(out), "--format", "glb,usda", "--units", unit, *opts])
        neutral, targets, names, _, _ = _world_glb(out / f"{unit}_blendshapes.glb")
        k = 0.01 if unit == "cm" else 1.0
        V = read_mesh(out / "neutral.obj").n_vertices
        jaw = read_mesh(out / "jawOpen.obj").vertices - read_mesh(out / "neutral.obj").vertices
        np.testing.assert_allclose(targets[names.index("jawOpen"), :V], jaw * k, atol=1e-7)
        u = _pxr_read(out / f"{unit}_blendshapes.usda")
        assert u["mpu"] == pytest.approx(k)
        np.testing.assert_allclose(u["points"] * u["mpu"], neutral[:V], atol=1e-7)
        world[unit] = targets
    np.testing.assert_allclose(world["m"], world["cm"], atol=1e-6)
    _run(["retarget", str(d / "src"), str(d / "cm.obj"), "-o", str(tmp_path / "ret.glb"), "--codes",
          str(tmp_path / "codes.csv"), "--fps", "24", "--units", "cm", *opts])
    frames = np.stack([read_mesh(d / "src" / f"f{i}.obj").vertices for i in range(3)])
    tgt = read_mesh(d / "cm.obj")
    _, z = retarget_arrays(frames, read_mesh(d / "src" / "f0.obj").faces, tgt.vertices, tgt.faces, method="nfr",
                           model=opts[1], standardize=False, units="cm")
    *_, names, _, g = _world_glb(tmp_path / "ret.glb")
    assert names == list(ARKIT_SHAPE_NAMES) and g["scale"] == [0.01] * 3
    np.testing.assert_allclose(g["times"], np.arange(3) / 24.0, atol=1e-7)
    np.testing.assert_allclose(g["animation"], ict_to_arkit(z[:, :53]), atol=1e-5)
    _run(["retarget", str(d / "src"), str(d / "cm.obj"), "-o", str(tmp_path / "ret.usda"), "--fps", "24",
          "--units", "cm", *opts])
    u = _pxr_read(tmp_path / "ret.usda")
    assert u["times"] == [0.0, 1.0, 2.0] and u["tcps"] == 24.0 and u["mpu"] == pytest.approx(0.01)
    np.testing.assert_allclose(u["samples"], ict_to_arkit(z[:, :53]), atol=1e-5)


@pytest.mark.slow  # two ICT-rig fits of the frames and one of the target (~1-2 min on 2 cores)
@pytest.mark.facekit
def test_file_and_array_retarget_agree_on_ict_made_motion_without_a_neutral(tmp_path, facekit_dir):
    """ICT-made frames (low template), no source neutral: ``retarget`` (files) and ``retarget_arrays``
    share one code path, so both see that the ICT rig explains the motion, drive the target by its
    weights and give the same frames (before, the array API transferred the motion relative to an
    estimated neutral: 1.3 mm apart)."""
    from nfrtool.exchange.names import AU_INDEX
    from nfrtool.faces.ict import load_rig, make_template
    from nfrtool.jobs.retarget import retarget, retarget_arrays

    full = load_rig(facekit_dir, progress=False)
    low = full.restrict(make_template(full, "low"))
    rng = np.random.default_rng(0)
    W = np.zeros((3, 53))
    for name in ("jawOpen", "mouthSmile_L", "eyeBlink_R", "browInnerUp_L"):
        W[:, AU_INDEX[name]] = rng.random(3) * 0.8
    a, b = np.eye(100)[3], np.eye(100)[7]
    for j, v in enumerate(low.evaluate(np.tile(a, (3, 1)), W)):
        write_mesh(tmp_path / "src" / f"f{j}.obj", vertices=v, faces=low.faces)
    write_mesh(tmp_path / "tgt.obj", vertices=low.evaluate(b), faces=low.faces)
    opts = dict(method="transfer", facekit=facekit_dir, standardize=False, units="cm")
    rep = retarget([str(tmp_path / "src")], tmp_path / "tgt.obj", tmp_path / "out", **opts)
    assert rep["motion"] == "rig weights"
    files = np.stack([read_mesh(tmp_path / "out" / f"f{j}.obj").vertices for j in range(3)])
    src = np.stack([read_mesh(tmp_path / "src" / f"f{j}.obj").vertices for j in range(3)])  # the same input
    tgt = read_mesh(tmp_path / "tgt.obj")
    arrays, z = retarget_arrays(src, low.faces, tgt.vertices, tgt.faces, **opts)
    np.testing.assert_allclose(arrays, files, atol=1e-5)  # OBJ's 8 significant digits
    assert np.abs(z[:, :53] - W).max() < 0.01  # the rig's weights (measured 0.004)
    gt = low.evaluate(np.tile(b, (3, 1)), W)
    assert np.linalg.norm(arrays - gt, axis=-1).mean() < 0.01  # cm: the target posed by the same weights


def test_json_reports_name_their_command_and_the_standardization(tmp_path, tiny_model, faces_dir, arkit_csv):
    """rig / animate / blendshapes --json: the command that ran (animate used to say 'rig') and what
    standardization did to the target (here none: --no-standardize)."""
    tgt = str(faces_dir / "tgt.obj")
    common = ["--model", str(tiny_model), "--no-standardize"]
    _run(["rig", tgt, "--set", "jawOpen=0.5", "-o", str(tmp_path / "r.obj"), "--json", str(tmp_path / "r.json"), *common])
    _run(["animate", tgt, "--arkit", str(arkit_csv), "--every", "500", "--end", "1000", "-o", str(tmp_path / "a"),
          "--json", str(tmp_path / "a.json"), *common])
    _run(["blendshapes", tgt, "-o", str(tmp_path / "b"), "--no-glb", "--json", str(tmp_path / "b.json"), *common])
    for name, command in (("r", "rig"), ("a", "animate"), ("b", "blendshapes")):
        rep = json.loads((tmp_path / f"{name}.json").read_text())
        assert rep["command"] == command and rep["target_standardization"] == {"standardized": False}, rep
    assert json.loads((tmp_path / "a.json").read_text())["recording"] == str(arkit_csv)


def test_standardization_summary_carries_pose_confidence_and_landmarks():
    from nfrtool.standardize.frame import CanonicalFrame

    report = {"standardized": True, "pose": {"front": "-y", "up": "+z", "score": 1.2}, "confidence": 0.91,
              "units": "cm", "landmarks": {"source": "landmarks", "score": 0.93, "residual_cm": 0.6,
                                           "points_68": [[0, 0, 0]] * 68}}
    frame = CanonicalFrame(Mesh(np.zeros((3, 3)), np.array([[0, 1, 2]])), np.zeros((3, 3)), np.array([[0, 1, 2]]),
                           np.arange(3), np.eye(4), report)
    assert frame.summary() == {"standardized": True, "pose": {"front": "-y", "up": "+z"}, "confidence": 0.91,
                               "units": "cm", "landmarks": {"source": "landmarks", "score": 0.93, "residual_cm": 0.6},
                               "lips_split": False}
