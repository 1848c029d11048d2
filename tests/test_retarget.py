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


def test_encode_csv_and_livelink(tmp_path, tiny_model, faces_dir):
    _run(["encode", str(faces_dir / "src"), "-o", str(tmp_path / "w.csv"), "--extended", "--model", str(tiny_model),
          "--no-standardize"])
    header = (tmp_path / "w.csv").read_text().splitlines()[0].split(",")
    assert header[0] == "frame" and header[1:54] == list(AU_NAMES) and len(header) == 1 + 128
    _run(["encode", str(faces_dir / "src"), "-o", str(tmp_path / "ll.csv"), "--format", "livelink",
          "--model", str(tiny_model), "--no-standardize"])
    w, _ = read_weights(tmp_path / "ll.csv")
    assert w.shape == (5, 53)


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
    from nfrtool.jobs.retarget import _prepare_source

    v, f = grid_face(n=12)
    write_mesh(tmp_path / "neutral.obj", Mesh(v, f))
    frames = np.stack([v + [0.0, 0.0, 3.0], v + [0.0, 1.0, 3.0]])  # both far from the neutral
    sp, canon, neutral = _prepare_source(Mesh(frames[0], f), frames, tmp_path / "neutral.obj", False, "cm",
                                         None, None, None)
    assert np.allclose(neutral.mean(axis=0), 0.0, atol=1e-6)  # centred on the neutral
    assert np.allclose(canon[0] - neutral, [0.0, 0.0, 3.0], atol=1e-5)  # OBJ stores ~7 digits
    sp2, canon2, n2 = _prepare_source(Mesh(frames[0], f), frames, None, False, "cm", None, None, None)
    assert n2 is None and np.allclose(canon2[0].mean(axis=0), 0.0, atol=1e-9)
