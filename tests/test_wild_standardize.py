"""Standardization finds the face on the kinds of heads that used to come out backwards.

Cases are built in code from the wild heads in ../shared/data/wild and the ICT FaceKit:

* a game-avatar head: a FLAME head (coma template) decimated to ~2.5k vertices, in metres, +y up,
  +z front, with separate eyeballs (spheres) and a teeth shell, rotated into the 24 axis conventions;
* standing-height heads in cm far from the origin (the coma head, the Lee Perry-Smith bust);
* not faces: a sphere, a box, a hand-like blob — refused with one line, never cut;
* a wrong ``--front`` is reported (warning on stderr and in the report), never silent.
"""
from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from nfrtool.core.errors import MeshError
from nfrtool.exchange.mesh import Mesh, read_mesh, write_mesh
from nfrtool.geometry.mesh import boundary_loops
from nfrtool.standardize.pipeline import standardize_mesh
from nfrtool.standardize.pose import CUBE_ROTATIONS
from nfrtool.standardize.template import ict_template

pytestmark = pytest.mark.facekit


@pytest.fixture(scope="module")
def tpl(facekit_dir):
    return ict_template(facekit_dir)


@pytest.fixture(scope="module")
def tip_tpl(tpl):
    """The template's nose tip (cm, canonical frame): its most protruding face-core vertex."""
    core = tpl.vertices[tpl.core]
    return core[np.argmax(core[:, 2])]


def _icosphere(centre, radius, sub=2):
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=sub, radius=radius)
    return np.asarray(s.vertices) + centre, np.asarray(s.faces, np.int64)


def _teeth(centre, radius, height, n=14):
    """A half-cylinder shell (open at the back) around ``centre``, facing +z."""
    ang = np.linspace(-0.45 * np.pi, 0.45 * np.pi, n)
    ring = np.stack([radius * np.sin(ang), np.zeros(n), radius * (np.cos(ang) - 1)], axis=1)
    v = np.concatenate([ring - [0, height / 2, 0], ring + [0, height / 2, 0]]) + centre
    f = [[i, i + 1, n + i + 1] for i in range(n - 1)] + [[i, n + i + 1, n + i] for i in range(n - 1)]
    return v, np.asarray(f, np.int64)


def _concat(parts):
    vs, fs, n = [], [], 0
    for v, f in parts:
        vs.append(v)
        fs.append(f + n)
        n += len(v)
    return np.concatenate(vs), np.concatenate(fs)


@pytest.fixture(scope="module")
def avatar(wild_dir, tpl):
    """(Mesh in metres, +y up, +z front, centred; number of head vertices). Eyeballs and teeth are
    placed at the template's eye and mouth openings, mapped into the head's frame."""
    import fast_simplification

    m = read_mesh(wild_dir / "coma_template.obj")
    _, rep = standardize_mesh(m, tpl, quiet=True)
    centre = m.vertices.mean(axis=0)
    v, f = fast_simplification.simplify(m.vertices.astype(np.float32), m.faces.astype(np.int32),
                                        target_reduction=0.57)
    v = np.asarray(v, np.float64) - centre
    f = np.asarray(f, np.int64)
    n_head = len(v)
    parts = [(v, f)]
    for name in ("eye_left", "eye_right"):
        eye = rep.to_user(tpl.vertices[tpl.openings[name]].mean(axis=0) - [0, 0, 1.2]) - centre
        parts.append(_icosphere(eye, 0.012))
    mouth = rep.to_user(tpl.vertices[tpl.openings["mouth"]].mean(axis=0) - [0, 0, 1.0]) - centre
    parts.append(_teeth(mouth, 0.025, 0.012))
    v, f = _concat(parts)
    assert 2000 < len(v) < 3000
    return Mesh(v, f), n_head


@pytest.fixture(scope="module")
def avatar_ref(avatar, tpl):
    mesh, n_head = avatar
    return standardize_mesh(mesh, tpl, quiet=True)


def _nose_tip(out):
    """The output's most protruding point near the midline (cm)."""
    x = out.vertices
    mid = np.abs(x[:, 0]) < 2.0
    return x[mid][np.argmax(x[mid, 2])]


def _check_face(out, rep, tip_tpl, n_head=None):
    """Faces +z, upright, nose where the template's is, eyes and mouth opened in front."""
    assert rep.pose["front"] and rep.confidence >= 0.5, rep.pose_candidates
    tip = _nose_tip(out)
    assert np.linalg.norm(tip - tip_tpl) < 0.6, (tip, tip_tpl)  # cm
    assert rep.n_cut_loops == 3 and set(rep.openings.values()) <= {"cut", "existing"}, rep.openings
    fronts = [lp for lp in boundary_loops(out.faces) if out.vertices[lp, 2].mean() > 2.0
              and abs(out.vertices[lp, 0].mean()) < 5.0 and len(lp) >= 4]
    assert len(fronts) >= 3  # eye and mouth loops in front, not in the nape
    if n_head is not None:
        assert np.all(rep.kept_vertices < n_head)  # eyeballs and teeth set aside


@pytest.mark.slow  # > 3 s on 2 cores (quick tier: pytest -m 'not slow')
def test_avatar_head(avatar, avatar_ref, tip_tpl):
    out, rep = avatar_ref
    _check_face(out, rep, tip_tpl, avatar[1])
    assert rep.units == "m" and rep.pose == {**rep.pose, "front": "+z", "up": "+y"}
    assert rep.fit_error_cm < 0.5 and not rep.warnings


def _rotated(avatar, k, scale=1.0, shift=(0.0, 0.0, 0.0)):
    mesh, _ = avatar
    R = CUBE_ROTATIONS[k]
    return Mesh(mesh.vertices @ R.T * scale + np.asarray(shift), mesh.faces), R


def _same_place(out, rep, ref):
    """The same head vertices land where the unrotated standardization put them (cm)."""
    ref_out, ref_rep = ref
    pos = np.full((ref_rep.n_vertices_in, 3), np.nan)
    pos[ref_rep.kept_vertices] = ref_out.vertices
    d = np.linalg.norm(out.vertices - pos[rep.kept_vertices], axis=1)
    return float(np.nanmedian(d))


# identity, turned 180 degrees about up (the reported failure), lying on its back, upside down
QUICK_ROTATIONS = [0, next(i for i, R in enumerate(CUBE_ROTATIONS) if np.allclose(R, np.diag([-1, 1, -1]))),
                   next(i for i, R in enumerate(CUBE_ROTATIONS) if np.allclose(R @ [0, 1, 0], [0, 0, 1])
                        and np.allclose(R @ [0, 0, 1], [0, -1, 0]))]


@pytest.mark.parametrize("k", QUICK_ROTATIONS)
def test_avatar_axis_conventions_quick(avatar, avatar_ref, tpl, tip_tpl, k):
    m, R = _rotated(avatar, k)
    out, rep = standardize_mesh(m, tpl, quiet=True)
    _check_face(out, rep, tip_tpl, avatar[1])
    assert _same_place(out, rep, avatar_ref) < 0.1
    # the pose names the input's axes: the face looks along R^T z and points up along R^T y
    names = {"+x": [1, 0, 0], "-x": [-1, 0, 0], "+y": [0, 1, 0], "-y": [0, -1, 0], "+z": [0, 0, 1], "-z": [0, 0, -1]}
    assert np.allclose(names[rep.pose["front"]], R @ [0, 0, 1]) and np.allclose(names[rep.pose["up"]], R @ [0, 1, 0])


@pytest.mark.slow
@pytest.mark.parametrize("k", [k for k in range(24) if k not in QUICK_ROTATIONS])
def test_avatar_axis_conventions_all(avatar, avatar_ref, tpl, tip_tpl, k):
    m, _ = _rotated(avatar, k, scale=100.0, shift=(25.0, 140.0, -30.0))  # cm, standing height
    out, rep = standardize_mesh(m, tpl, quiet=True)
    assert rep.units == "cm"
    _check_face(out, rep, tip_tpl, avatar[1])
    assert _same_place(out, rep, avatar_ref) < 0.1


@pytest.mark.slow  # > 3 s on 2 cores (quick tier: pytest -m 'not slow')
def test_stylized_avatar_turned(avatar, tpl, tip_tpl):
    """An artist's head of other proportions (35 % wider, 20 % flatter), turned 180 degrees: the
    similarity fit alone prefers a sideways pose; the face relief keeps the right one in the search."""
    mesh, n_head = avatar
    v = mesh.vertices * [1.35, 1.0, 0.8]
    flip = np.diag([-1.0, 1.0, -1.0])
    out, rep = standardize_mesh(Mesh(v @ flip.T, mesh.faces), tpl, quiet=True)
    assert (rep.pose["front"], rep.pose["up"]) == ("-z", "+y"), rep.pose_candidates
    assert rep.confidence >= 0.5 and rep.n_cut_loops == 3
    assert np.all(rep.kept_vertices < n_head)
    assert np.linalg.norm((_nose_tip(out) - tip_tpl)[:2]) < 1.0  # where the template's is (flatter: less deep)


@pytest.mark.slow  # > 3 s on 2 cores (quick tier: pytest -m 'not slow')
def test_standing_height_head_cm(wild_dir, tpl, tip_tpl):
    """A head scan in cm at standing height (y 131..163 cm), far off the origin sideways too."""
    m = read_mesh(wild_dir / "coma_template.obj")
    m = Mesh(m.vertices * 100.0 + [60.0, 0.0, -45.0], m.faces)
    out, rep = standardize_mesh(m, tpl, quiet=True)
    assert rep.units == "cm" and abs(rep.scale - 1.0) < 0.15
    _check_face(out, rep, tip_tpl)
    assert rep.fit_error_cm < 0.4


@pytest.mark.slow
def test_standing_height_bust_cm(wild_dir, tpl, tip_tpl):
    """A closed bust (head, neck, shoulders) in real cm at standing height: found by the top-crop search."""
    m = read_mesh(wild_dir / "leeperrysmith_head.obj")
    m = Mesh((m.vertices - m.vertices.mean(axis=0)) * 4.9 + [30.0, 150.0, -20.0], m.faces)
    out, rep = standardize_mesh(m, tpl, quiet=True)
    assert rep.units == "cm" and rep.pose["front"] == "+z" and rep.pose["up"] == "+y"
    _check_face(out, rep, tip_tpl)
    assert rep.fit_error_cm < 1.0 and not rep.warnings


def _sphere():
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=3, radius=10.0)
    return Mesh(np.asarray(s.vertices), np.asarray(s.faces, np.int64))


def _box():
    import trimesh

    s = trimesh.creation.box((16.0, 22.0, 18.0)).subdivide().subdivide().subdivide()
    return Mesh(np.asarray(s.vertices), np.asarray(s.faces, np.int64))


def _hand():
    """A palm (flattened ellipsoid), four fingers and a thumb (capsules): a hand-like blob, cm."""
    import trimesh

    palm = trimesh.creation.icosphere(3, radius=1.0)
    palm.apply_scale([4.5, 5.0, 1.5])
    parts = [palm]
    for i, x in enumerate([-3.3, -1.1, 1.1, 3.3]):
        c = trimesh.creation.capsule(height=6.0 + (i % 2), radius=0.8)
        c.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))
        c.apply_translation([x, 5.5, 0.0])
        parts.append(c)
    th = trimesh.creation.capsule(height=4.5, radius=0.9)
    th.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    th.apply_translation([-6.0, -1.0, 0.0])
    parts.append(th)
    m = trimesh.util.concatenate(parts)
    return Mesh(np.asarray(m.vertices), np.asarray(m.faces, np.int64))


@pytest.mark.parametrize("make", [pytest.param(_sphere, marks=pytest.mark.slow), _box,  # the CLI test has a sphere
                                  pytest.param(_hand, marks=pytest.mark.slow)])
def test_not_a_face_is_refused(make, tpl):
    with pytest.raises(MeshError, match="does not look like a face"):
        standardize_mesh(make(), tpl, quiet=True)


@pytest.mark.slow  # > 3 s on 2 cores (quick tier: pytest -m 'not slow')
def test_not_a_face_cli_one_line(tpl, tmp_path, facekit_dir):
    from nfrtool.cli.standardize import standardize_cmd

    p = tmp_path / "sphere.obj"
    write_mesh(p, _sphere())
    r = CliRunner().invoke(standardize_cmd, [str(p), "-o", str(tmp_path / "out"), "--facekit", str(facekit_dir)])
    assert r.exit_code == 1
    err = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(err) == 1 and "sphere.obj" in err[0] and "does not look like a face" in err[0], r.output
    assert not (tmp_path / "out" / "sphere.obj").exists()


@pytest.mark.slow  # > 3 s on 2 cores (quick tier: pytest -m 'not slow')
def test_wrong_front_is_reported(avatar, tpl, capsys):
    """Forced the wrong way round (--front -z on a +z face): kept as asked, but said loudly."""
    mesh, _ = avatar
    out, rep = standardize_mesh(mesh, tpl, front="-z", up="+y")
    assert rep.pose["front"] == "-z" and rep.confidence < 0.5
    assert rep.warnings and any("--front" in w for w in rep.warnings)
    err = capsys.readouterr().err
    assert "warning:" in err and "standardization" in err
