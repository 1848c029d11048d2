"""End-to-end CLI tests through click's runner, including the bad-input corpus."""
from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from nfrtool import __version__
from nfrtool.cli import cli
from nfrtool.exchange.mesh import read_mesh, write_mesh
from nfrtool.faces.procedural import IDENTITIES, expression_offsets, grid_face, keyframed_performance

GOOD = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3\nf 2 4 3\n"


def bad_corpus(d):
    """Files that must be rejected with a one-line error naming them."""
    d.mkdir(parents=True, exist_ok=True)
    files = {
        "empty.obj": b"",
        "truncated.obj": b"v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1\n",
        "truncated_face.obj": b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2\n",
        "nan.obj": b"v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n",
        "inf.obj": b"v 0 0 0\nv inf 0 0\nv 0 1 0\nf 1 2 3\n",
        "out_of_range.obj": b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 7\n",
        "garbage.obj": bytes(range(256)) * 8,
        "garbage.ply": b"ply\nformat binary_little_endian 1.0\n" + bytes(range(256)) * 4,
        "no_faces.obj": b"v 0 0 0\nv 1 0 0\nv 0 1 0\n",
        "two_vertices.obj": b"v 0 0 0\nv 1 0 0\n",
        "degenerate_only.obj": b"v 0 0 0\nv 0 0 0\nv 0 0 0\nf 1 2 3\n",
    }
    for name, data in files.items():
        (d / name).write_bytes(data)
    return [d / n for n in files]


def test_version_and_help():
    r = CliRunner().invoke(cli, ["--version"])
    assert r.exit_code == 0 and __version__ in r.output
    r = CliRunner().invoke(cli, ["--help"])
    assert r.exit_code == 0
    for cmd in ("demo", "transfer", "check", "aus"):
        assert cmd in r.output


@pytest.mark.parametrize("name", ["empty.obj", "truncated.obj", "truncated_face.obj", "nan.obj", "inf.obj",
                                  "out_of_range.obj", "garbage.obj", "garbage.ply", "no_faces.obj",
                                  "two_vertices.obj", "degenerate_only.obj"])
def test_bad_input_one_line_error_no_output(tmp_path, name):
    bad = tmp_path / "bad" / name
    bad_corpus(tmp_path / "bad")
    good = tmp_path / "good.obj"
    good.write_text(GOOD)
    out = tmp_path / "out.obj"
    for args in (["check", str(bad)], ["transfer", str(good), str(bad), str(good), "-o", str(out)],
                 ["transfer", str(bad), str(good), str(good), "-o", str(out)]):
        r = CliRunner().invoke(cli, args)
        assert r.exit_code == 1, (args, r.output)
        lines = [ln for ln in r.output.strip().splitlines() if ln.strip()]
        assert len(lines) == 1, r.output
        assert name in lines[0] and "Traceback" not in r.output
        assert not out.exists()
        assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]


def test_missing_file_and_usage_errors(tmp_path):
    r = CliRunner().invoke(cli, ["check", str(tmp_path / "nope.obj")])
    assert r.exit_code == 1 and "nope.obj" in r.output and "no such file" in r.output
    good = tmp_path / "good.obj"
    good.write_text(GOOD)
    r = CliRunner().invoke(cli, ["transfer", str(good), str(good), "-o", str(tmp_path / "o.obj")])
    assert r.exit_code == 2
    r = CliRunner().invoke(cli, ["transfer", "--bogus"])
    assert r.exit_code == 2


def test_verbose_shows_traceback(tmp_path):
    p = tmp_path / "nan.obj"
    p.write_text("v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n")
    r = CliRunner().invoke(cli, ["--verbose", "check", str(p)])
    assert r.exit_code == 1 and "Traceback" in r.output


def test_sequence_with_one_bad_frame_topology(tmp_path):
    v, f = grid_face(n=16)
    seq = tmp_path / "seq"
    for i in range(3):
        write_mesh(seq / f"f{i}.obj", vertices=v + 0.01 * i, faces=f if i != 2 else f[:-1])
    write_mesh(tmp_path / "n.obj", vertices=v, faces=f)
    r = CliRunner().invoke(cli, ["transfer", str(tmp_path / "n.obj"), str(seq), str(tmp_path / "n.obj"),
                                 "-o", str(tmp_path / "out")])
    assert r.exit_code == 1 and "f2.obj" in r.output and "topology" in r.output
    assert not (tmp_path / "out").exists() or not list((tmp_path / "out").iterdir())


def test_transfer_end_to_end(tmp_path):
    v, f = grid_face(IDENTITIES["ada"], n=24)
    tv = v * [1.08, 0.95, 0.9] + [0, 0, 0.3] * np.exp(-(v[:, :1] ** 2) / 4)  # same topology, other identity
    write_mesh(tmp_path / "src.obj", vertices=v, faces=f)
    write_mesh(tmp_path / "tgt.obj", vertices=tv, faces=f)
    w = keyframed_performance(6)
    for i in range(6):
        write_mesh(tmp_path / "posed" / f"p{i}.obj", vertices=v + expression_offsets(v, w[i]), faces=f)
    r = CliRunner().invoke(cli, ["transfer", str(tmp_path / "src.obj"), str(tmp_path / "posed"),
                                 str(tmp_path / "tgt.obj"), "-o", str(tmp_path / "out"),
                                 "--json", str(tmp_path / "r.json")])
    assert r.exit_code == 0, r.output
    outs = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert outs == [f"p{i}.obj" for i in range(6)]
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["frames"] == 6 and rep["written"] == 6
    # every frame against the performance played on the target identity (cm)
    err, nothing = [], []
    for i in range(6):
        out = read_mesh(tmp_path / "out" / f"p{i}.obj").vertices
        truth = tv + expression_offsets(tv, w[i])
        err.append(np.linalg.norm(out - truth, axis=1).mean())
        nothing.append(np.linalg.norm(tv - truth, axis=1).mean())
    err, nothing = np.array(err), np.array(nothing)
    still = nothing == 0  # frames 0 and 5 are neutral: the output is the target itself
    assert still.sum() == 2 and err[still].max() < 1e-5, err  # measured 4e-8
    assert np.all(err[~still] < 0.9 * nothing[~still]), (err, nothing)  # measured ratios 0.68, 0.43, 0.052, 0.051
    assert err.sum() < 0.13 * nothing.sum(), (err, nothing)  # measured 0.067 of doing nothing (0.048 / 0.71 cm)
    # resume: nothing rewritten
    r = CliRunner().invoke(cli, ["transfer", str(tmp_path / "src.obj"), str(tmp_path / "posed"),
                                 str(tmp_path / "tgt.obj"), "-o", str(tmp_path / "out"), "--skip-existing",
                                 "--json", str(tmp_path / "r2.json")])
    assert r.exit_code == 0 and json.loads((tmp_path / "r2.json").read_text())["skipped"] == 6


def test_transfer_single_file_with_correspondence(tmp_path):
    v, f = grid_face(n=20)
    perm = np.random.default_rng(0).permutation(len(v))
    write_mesh(tmp_path / "src.obj", vertices=v, faces=f)
    write_mesh(tmp_path / "posed.obj", vertices=v * 1.05, faces=f)
    write_mesh(tmp_path / "tgt.obj", vertices=v[perm], faces=np.argsort(perm)[f])
    np.savetxt(tmp_path / "corr.txt", perm, fmt="%d")
    r = CliRunner().invoke(cli, ["transfer", str(tmp_path / "src.obj"), str(tmp_path / "posed.obj"),
                                 str(tmp_path / "tgt.obj"), "-o", str(tmp_path / "o.obj"),
                                 "--correspondence", str(tmp_path / "corr.txt")])
    assert r.exit_code == 0, r.output
    out = read_mesh(tmp_path / "o.obj").vertices
    np.testing.assert_allclose(out, (v * 1.05)[perm], atol=0.02)


def test_check_and_aus(tmp_path):
    (tmp_path / "g.obj").write_text(GOOD)
    r = CliRunner().invoke(cli, ["check", str(tmp_path / "g.obj"), "--json", str(tmp_path / "c.json")])
    assert r.exit_code == 0 and "2 triangles" in r.output
    assert json.loads((tmp_path / "c.json").read_text())["meshes"][0]["n_faces"] == 2
    r = CliRunner().invoke(cli, ["aus", "--arkit"])
    assert r.exit_code == 0 and len(r.output.strip().splitlines()) == 53 and "EyeBlinkLeft" in r.output


@pytest.mark.slow  # ~40 s on 2 loaded cores
@pytest.mark.gl
def test_demo_runs(tmp_path):
    r = CliRunner().invoke(cli, ["--quiet", "demo", "-o", str(tmp_path / "demo"), "--json", str(tmp_path / "d.json")])
    assert r.exit_code == 0, r.output
    rep = json.loads((tmp_path / "d.json").read_text())
    assert rep["error_mm"]["mean"] < 0.5 * rep["doing_nothing_mm"]["mean"]
    assert (tmp_path / "demo" / "weights.csv").exists()
    assert len(list((tmp_path / "demo" / "retargeted").iterdir())) == rep["frames"]
    from nfrtool.jobs.retarget import PACKAGE_MODEL

    if PACKAGE_MODEL.exists():  # the packaged model runs too and is scored
        assert len(list((tmp_path / "demo" / "retargeted_nfr").iterdir())) == rep["frames"]
        assert rep["nfr"]["error_mm"]["mean"] > 0 and 0 <= rep["nfr"]["au_mae"] < 1
        assert (tmp_path / "demo" / "weights_nfr.csv").exists()


@pytest.mark.gl
def test_render_command(tmp_path):
    v, f = grid_face(n=20)
    w = keyframed_performance(4)
    for i in range(4):
        write_mesh(tmp_path / "seq" / f"f{i}.obj", vertices=v + expression_offsets(v, w[i] + 0.5), faces=f)
    r = CliRunner().invoke(cli, ["render", str(tmp_path / "seq"), "-o", str(tmp_path / "sheet.png")])
    assert r.exit_code == 0, r.output
    from PIL import Image

    im = np.asarray(Image.open(tmp_path / "sheet.png"))
    assert im.ndim == 3 and im.shape[0] >= 256 and im.std() > 5  # something was drawn
    r = CliRunner().invoke(cli, ["render", str(tmp_path / "seq"), "-o", str(tmp_path / "a.gif"), "--view", "front"])
    assert r.exit_code == 0 and (tmp_path / "a.gif").stat().st_size > 1000
    r = CliRunner().invoke(cli, ["render", str(tmp_path / "seq" / "f3.obj"), "--compare", str(tmp_path / "seq" / "f0.obj"),
                                 "-o", str(tmp_path / "heat.png")])
    assert r.exit_code == 0 and "distance mean" in r.output
    r = CliRunner().invoke(cli, ["render", str(tmp_path / "seq"), "-o", str(tmp_path / "x.jpg")])
    assert r.exit_code == 2
