"""The typed values the layers pass down: FaceKit (found once, its rig loaded once), Pose (the axes
checked once), JobOptions (built by the CLI), and library errors that name no CLI flag."""
from __future__ import annotations

import ast
import re
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from nfrtool.core.errors import NfrError, UsageError
from nfrtool.faces.facekit import FaceKit
from nfrtool.standardize.axes import SAME_AXES, Pose, axes_rotation

PKG = Path(__file__).resolve().parents[1] / "nfrtool"


# --------------------------------------------------------------------------- FaceKit


def _fake_facekit(root: Path) -> Path:
    model = root / "FaceXModel"
    model.mkdir(parents=True)
    (model / "generic_neutral_mesh.obj").write_text("v 0 0 0\n")
    (model / "vertex_indices.json").write_text("{}")
    return root


class _FakeRig:
    def __init__(self, name="full"):
        self.name = name

    def restrict(self, template):
        return _FakeRig(f"restricted:{template}")


@pytest.fixture
def counted(monkeypatch):
    """Count resolutions of the FaceKit folder and loads of its rig (the real work stubbed)."""
    import nfrtool.core.paths as paths
    import nfrtool.faces.ict as ict

    calls = {"resolve": 0, "load": 0}
    real_resolve = paths.resolve_facekit

    def resolve(explicit=None):
        calls["resolve"] += 1
        return real_resolve(explicit)

    def load_rig(facekit, cache_dir=None, progress=True):
        calls["load"] += 1
        assert (Path(facekit) / "generic_neutral_mesh.obj").is_file()
        return _FakeRig()

    monkeypatch.setattr(paths, "resolve_facekit", resolve)
    monkeypatch.setattr(ict, "load_rig", load_rig)
    monkeypatch.setattr(ict, "make_template", lambda rig, name, cache_dir=None: name)
    return calls


def test_facekit_resolves_once_and_loads_once(tmp_path, counted):
    fk = FaceKit.resolve(_fake_facekit(tmp_path / "kit"))
    assert counted["resolve"] == 1
    assert fk.model_dir == tmp_path / "kit" / "FaceXModel" and fk.available
    full = fk.rig()
    assert fk.rig() is full and fk.rig("full") is full
    fit = fk.fit_rig()
    assert fit is fk.fit_rig() and fit.name == "restricted:high"
    assert fk.rig("high") is fit
    assert counted == {"resolve": 1, "load": 1}
    assert FaceKit.of(fk) is fk  # a FaceKit passes through the library's entry points unchanged


def test_facekit_shared_by_backends_loads_once(tmp_path, counted):
    """Auto's availability check, the rig back end and the transfer back end share one FaceKit."""
    from nfrtool.backends import make_backend

    fk = FaceKit.resolve(_fake_facekit(tmp_path / "kit"))
    a = make_backend("auto", facekit=fk, command="encode")
    b = make_backend("rig", facekit=fk)
    t = make_backend("transfer", facekit=fk)
    assert a.name == "rig" and a.rig is b.rig is t.ict_rig()
    assert counted == {"resolve": 1, "load": 1}


def test_facekit_missing_and_wrong(tmp_path, monkeypatch):
    monkeypatch.delenv("NFRTOOL_FACEKIT", raising=False)
    monkeypatch.setenv("NFRTOOL_CACHE", str(tmp_path / "cache"))
    none = FaceKit.resolve()
    assert none.model_dir is None and not none.available
    with pytest.raises(UsageError, match="needs the ICT FaceKit") as exc:
        none.fit_rig()
    assert "--" not in str(exc.value)
    (tmp_path / "empty").mkdir()
    wrong = FaceKit.resolve(tmp_path / "empty")  # the error is kept for the first use that needs the folder
    assert not wrong.available
    with pytest.raises(NfrError, match="not an ICT-FaceKit folder"):
        _ = wrong.model_dir
    with pytest.raises(UsageError, match="rig back end needs"):
        from nfrtool.backends.rig import RigBackend

        RigBackend(wrong)
    monkeypatch.setenv("NFRTOOL_FACEKIT", str(_fake_facekit(tmp_path / "env")))
    assert FaceKit.resolve().model_dir == tmp_path / "env" / "FaceXModel"


# --------------------------------------------------------------------------- Pose


def test_pose_known_answers():
    p = Pose("z", "+Y")
    assert (p.front, p.up) == ("+z", "+y") and p.fixed
    assert np.allclose(p.rotation(), np.eye(3))
    assert Pose() == Pose(None, None) and not Pose().fixed and len(Pose().rotations()) == 24
    assert len(Pose(up="+z").rotations()) == 4
    R = Pose("-y", "+z").rotation()  # a Z-up face looking -y
    assert np.allclose(R @ [0, -1, 0], [0, 0, 1]) and np.allclose(R @ [0, 0, 1], [0, 1, 0])
    assert np.allclose(axes_rotation("-y", "+z"), R)
    assert Pose.of(front="-y", up="+z") == Pose("-y", "+z")
    assert Pose.of(p) is p
    assert p.options() == {"front": "+z", "up": "+y"}


def test_pose_bad_input():
    with pytest.raises(UsageError, match="must be one of"):
        Pose("w")
    for front, up in (("+z", "+z"), ("+z", "-z"), ("x", "-x")):
        with pytest.raises(UsageError) as exc:
            Pose(front, up)
        assert str(exc.value) == SAME_AXES and "--" not in str(exc.value)
    with pytest.raises(UsageError):
        Pose.of(Pose("+z"), up="+y")


def test_different_axes_checked_once():
    """The 'different axes' error lives in one place (axes.py)."""
    hits = [p for p in PKG.rglob("*.py") if "different axes" in p.read_text() and p.parts[-2] != "cli"]
    assert [p.name for p in hits] == ["axes.py"]


def test_standardize_mesh_keeps_up_front_keywords():
    from nfrtool.exchange.mesh import Mesh
    from nfrtool.standardize.pipeline import standardize_mesh
    from nfrtool.standardize.template import make_std_template

    tpl = make_std_template(np.eye(3), np.array([[0, 1, 2]]))
    mesh = Mesh(np.eye(3), np.array([[0, 1, 2]]))
    with pytest.raises(UsageError, match=f"^{SAME_AXES}$"):
        standardize_mesh(mesh, tpl, up="+y", front="-y")


# --------------------------------------------------------------------------- JobOptions through the CLI


def test_job_options_round_trip(tmp_path, monkeypatch, counted):
    import nfrtool.jobs.retarget as jobs
    from nfrtool.cli.jobs import rig_cmd
    from nfrtool.jobs.options import JobOptions

    kit = _fake_facekit(tmp_path / "kit")
    tgt = tmp_path / "t.obj"
    tgt.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    seen = {}

    def fake_rig_frames(target, weights, out, frame_names, options=None, **kw):
        seen.update(options=options, kw=kw)
        return {"summary": "ok"}

    monkeypatch.setattr(jobs, "rig_frames", fake_rig_frames)
    args = [str(tgt), "--set", "jawOpen=0.5", "-o", str(tmp_path / "o.obj"), "--method", "rig", "--facekit", str(kit),
            "--units", "mm", "--front", "z", "--up", "-y", "--no-standardize", "--fps", "24", "--names", "ict"]
    res = CliRunner().invoke(rig_cmd, args)
    assert res.exit_code == 0, res.output
    o = seen["options"]
    assert isinstance(o, JobOptions)
    assert (o.method, o.units, o.standardize, o.pose, o.fps, o.names, o.batch) == (
        "rig", "mm", False, Pose("+z", "-y"), 24.0, "ict", 16)
    assert o.facekit.model_dir == kit / "FaceXModel" and counted["resolve"] == 1
    assert seen["kw"] == {"skip_existing": False}
    bad = CliRunner().invoke(rig_cmd, [*args[:-7], "--up", "-z"])
    assert bad.exit_code == 2 and "--up and --front must be different axes" in bad.output


def test_job_options_of_keywords():
    from nfrtool.jobs.options import JobOptions

    o = JobOptions.of(method="nfr", front="+z", up=None, units="cm")
    assert o.pose == Pose("+z") and isinstance(o.facekit, FaceKit) and o.facekit.path is None
    assert JobOptions.of(o, front="+x") is o


# --------------------------------------------------------------------------- flag-free library errors


FLAG = re.compile(r"(?<![\w-])--[a-z][a-z0-9-]*")


def _raise_strings(tree: ast.AST):
    for node in ast.walk(tree):
        if isinstance(node, ast.Raise) and node.exc is not None:
            for c in ast.walk(node.exc):
                if isinstance(c, ast.Constant) and isinstance(c.value, str):
                    yield node.lineno, c.value


def test_library_errors_name_no_cli_flag():
    bad = [f"{p.relative_to(PKG)}:{line}: {text!r}"
           for p in sorted(PKG.rglob("*.py")) if "cli" not in p.relative_to(PKG).parts
           for line, text in _raise_strings(ast.parse(p.read_text())) if FLAG.search(text)]
    assert not bad, "library errors naming CLI flags (say it in words; cli/base.py FLAG_TERMS adds the flag):\n" + \
        "\n".join(bad)


@pytest.mark.parametrize("library, cli", [
    ("up and front must be different axes", "--up and --front must be different axes"),
    ("does not look like a face: x; if it is one, give its front/up axes",
     "does not look like a face: x; if it is one, pass its --front/--up"),
    ("uncertain pose: give its axes, e.g. front +x up -z if that is it",
     "uncertain pose: pass its axes, e.g. --front +x --up -z if that is it"),
    ("this needs the ICT FaceKit: give the FaceKit folder or set NFRTOOL_FACEKIT",
     "this needs the ICT FaceKit: pass --facekit DIR or set NFRTOOL_FACEKIT"),
    ("the rig back end needs the ICT FaceKit: give the FaceKit folder or set NFRTOOL_FACEKIT",
     "--method rig needs the ICT FaceKit: pass --facekit DIR or set NFRTOOL_FACEKIT"),
    ("wrong units? (a face is 15-35 cm; use units mm|cm|m)", "wrong units? (a face is 15-35 cm; use --units mm|cm|m)"),
    ("weight assignment 'x': unknown blendshape", "--set 'x': unknown blendshape"),
    ("identity weights: 3 values given, the rig has 2", "--identity-weights: 3 values given, the rig has 2"),
    ("extended codes: the 75 learned entries exist only for the nfr back end",
     "--extended: the 75 learned entries exist only for --method nfr"),
])
def test_cli_names_the_flags(library, cli):
    from nfrtool.cli.base import cli_message

    assert cli_message(library) == cli


def test_cli_error_policy_names_the_flags():
    from nfrtool.cli.base import command

    @command("x")
    def x():
        Pose("+z", "-z")

    res = CliRunner().invoke(x, [])
    assert res.exit_code == 2 and res.output.strip() == "error: --up and --front must be different axes"
