"""Every command's ``--json`` report has one schema (``nfrtool.cli.base.REPORT_KEYS``); optional
components are checked before any work (exit 3, the install command, nothing written); a request
for several rig formats writes all of them or none.

The commands run through click's CliRunner on procedural faces with an untrained tiny checkpoint
and ``--no-standardize`` (plumbing); standardization's pose and confidence are checked on the
shared Rocketbox head when ../shared and the ICT FaceKit are there.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from nfrtool.cli import cli
from nfrtool.cli.base import REPORT_KEYS
from nfrtool.core.errors import EXIT_MISSING
from nfrtool.exchange.names import ARKIT_NAMES
from nfrtool.exchange.weights import write_weights


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A tiny NFR checkpoint, a target, 4 source frames (one topology), weights, a Live Link take."""
    from conftest import write_plumbing_files

    d = tmp_path_factory.mktemp("reports")
    w = write_plumbing_files(d, n_points=600, grid_n=20)
    write_weights(d / "w.csv", w[:3], frames=["a", "b", "c"])
    rows = ["Timecode,BlendShapeCount," + ",".join(ARKIT_NAMES)]
    rows += [f"10:00:00:{i:02d}.000,52," + ",".join(["0.1"] * 52) for i in range(5)]
    (d / "take.csv").write_text("\n".join(rows) + "\n")
    return d


def _run(*args, code: int = 0):
    r = CliRunner().invoke(cli, ["-q", *map(str, args)])
    assert r.exit_code == code, r.output
    return r


def check_schema(path, command: str) -> dict:
    """The report at ``path``: every key of REPORT_KEYS, with the types the README promises."""
    rep = json.loads(path.read_text())
    missing = [k for k in REPORT_KEYS if k not in rep]
    assert not missing, (command, missing)
    assert rep["command"] == command
    assert isinstance(rep["inputs"], list) and all(isinstance(p, str) for p in rep["inputs"])
    assert isinstance(rep["outputs"], list) and all(isinstance(p, str) for p in rep["outputs"])
    assert rep["method"] is None or isinstance(rep["method"], str)
    assert isinstance(rep["seconds"], (int, float)) and rep["seconds"] >= 0
    for e in rep["standardization"]:
        assert {"mesh", "standardized", "pose", "confidence"} <= set(e), e
    return rep


def _job_cases(d, o):
    nfr = ["--model", d / "tiny.pt", "--no-standardize"]
    tgt = d / "tgt.obj"
    return {
        "retarget": ["retarget", d / "src", tgt, "-o", o / "ret", "--codes", o / "codes.csv", *nfr],
        "retarget-glb": ["retarget", d / "src", tgt, "-o", o / "ret.glb", *nfr],
        "encode": ["encode", d / "src", "-o", o / "w.csv", *nfr],
        "rig": ["rig", tgt, "--set", "jawOpen=0.5", "-o", o / "posed.obj", *nfr],
        "rig-glb": ["rig", tgt, "--weights", d / "w.csv", "-o", o / "w.glb", *nfr],
        "animate": ["animate", tgt, "--arkit", d / "take.csv", "-o", o / "take.glb", *nfr],
        "blendshapes": ["blendshapes", tgt, "-o", o / "bs", *nfr],
        "check": ["check", tgt, d / "src" / "f0.obj"],
        "transfer": ["transfer", d / "src" / "f0.obj", d / "src" / "f1.obj", d / "src" / "f0.obj", "-o", o / "t.obj"],
        "demo": ["demo", "--no-model", "-o", o / "demo"],
        "info": ["info", d / "tiny.pt", "--no-probe"],
    }


@pytest.mark.parametrize("case", list(_job_cases(Path("d"), Path("o"))))
def test_report_schema(case, files, tmp_path):
    args = _job_cases(files, tmp_path)[case]
    _run(*args, "--json", tmp_path / "r.json")
    rep = check_schema(tmp_path / "r.json", args[0])
    if args[0] in ("retarget", "rig", "animate", "blendshapes", "encode"):
        assert rep["method"] == "nfr" and rep["outputs"]
        assert str(files / ("src/f0.obj" if args[0] == "encode" else "tgt.obj")) in rep["inputs"]
        assert rep["standardization"] and all(e["standardized"] is False for e in rep["standardization"])
    if args[0] == "animate":
        assert str(files / "take.csv") in rep["inputs"] and rep["frames"] == 5
    if case.endswith("glb") or args[0] in ("animate", "blendshapes"):
        assert rep["axes"]["input"] == {"front": "+z", "up": "+y", "source": "canonical"}
        assert rep["axes"]["how"] == "none needed"
    for p in rep["outputs"]:
        assert Path(p).exists(), p


@pytest.mark.slow
@pytest.mark.facekit
def test_standardize_report_pose_and_confidence(tmp_path, facekit_dir):
    """``standardize`` and ``blendshapes`` on the Rocketbox head: the pose found (-y front, +z up) and
    a confidence per standardized mesh."""
    from conftest import require_shared

    src = require_shared("data/wild/rigged/rocketbox_f002_head_neutral.obj")
    _run("standardize", src, "-o", tmp_path / "std", "--facekit", facekit_dir, "--json", tmp_path / "s.json")
    rep = check_schema(tmp_path / "s.json", "standardize")
    (e,) = rep["standardization"]
    assert e["pose"] == {"front": "-y", "up": "+z"} and 0 < e["confidence"] <= 1 and e["mesh"] == str(src)
    assert rep["outputs"] == [str(tmp_path / "std" / src.name)]


# --------------------------------------------------------------------------- check before working


def _nothing_written(tmp_path, before: set) -> None:
    assert {p for p in tmp_path.rglob("*")} == before


@pytest.mark.parametrize("how", ["blendshapes-formats", "rig-usdc", "retarget-usda"])
def test_missing_usd_core_exits_3_before_any_work(how, files, tmp_path, monkeypatch):
    """Without usd-core: exit 3, one line naming the install command, nothing written."""
    monkeypatch.setitem(sys.modules, "pxr", None)  # import pxr fails; find_spec says absent
    nfr = ["--model", files / "tiny.pt", "--no-standardize"]
    args = {"blendshapes-formats": ["blendshapes", files / "tgt.obj", "-o", tmp_path / "bs", "--format", "glb,usdc"],
            "rig-usdc": ["rig", files / "tgt.obj", "--set", "jawOpen=1", "-o", tmp_path / "r.usdc"],
            "retarget-usda": ["retarget", files / "src", files / "tgt.obj", "-o", tmp_path / "r.usda"]}[how]
    before = set(tmp_path.rglob("*"))
    r = _run(*args, *nfr, "--json", tmp_path / "r.json", code=EXIT_MISSING)
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and "pip install usd-core" in lines[0] and lines[0].startswith("error: ")
    _nothing_written(tmp_path, before)


def test_missing_blender_exits_3(files, tmp_path, monkeypatch):
    monkeypatch.setenv("NFRTOOL_BLENDER", str(tmp_path / "no-blender"))
    before = set(tmp_path.rglob("*"))
    for args in (["blendshapes", files / "tgt.obj", "-o", tmp_path / "bs", "--format", "glb,fbx"],
                 ["animate", files / "tgt.obj", "--arkit", files / "take.csv", "-o", tmp_path / "t.fbx"]):
        r = _run(*args, "--model", files / "tiny.pt", "--no-standardize", code=EXIT_MISSING)
        assert len(r.output.strip().splitlines()) == 1 and "apt-get install blender" in r.output
        _nothing_written(tmp_path, before)


def test_missing_landmark_model_exits_3(files, tmp_path, monkeypatch):
    """A standardizing job whose landmark model file is gone stops before reading any mesh (exit 3)."""
    from nfrtool.standardize import landmarks

    if not landmarks.runtime_available():
        pytest.skip("ai-edge-litert not installed: standardization does not use the landmark models")
    monkeypatch.setattr(landmarks, "MODEL_DIR", tmp_path / "gone")
    monkeypatch.delenv("NFRTOOL_LANDMARKS", raising=False)
    before = set(tmp_path.rglob("*"))
    for args in (["rig", files / "tgt.obj", "--set", "jawOpen=1", "-o", tmp_path / "r.obj", "--model", files / "tiny.pt"],
                 ["standardize", files / "tgt.obj", "-o", tmp_path / "std"]):
        r = _run(*args, code=EXIT_MISSING)
        assert "face_detection_short_range.tflite" in r.output and "pip install --force-reinstall" in r.output
        _nothing_written(tmp_path, before)


def test_writer_failing_midway_leaves_nothing(files, tmp_path, monkeypatch):
    """``--format glb,usda`` where the USD writer fails after the OBJs and the GLB were written: all of
    them are removed (the folder too, which this run made); exit 1."""
    pytest.importorskip("pxr")
    from nfrtool.core.errors import NfrError
    from nfrtool.exchange import usd

    def broken(path, *a, **k):
        raise NfrError("disk on fire", path)

    monkeypatch.setattr(usd, "write_usd", broken)
    before = set(tmp_path.rglob("*"))
    r = _run("blendshapes", files / "tgt.obj", "-o", tmp_path / "bs", "--format", "glb,usda", "--model",
             files / "tiny.pt", "--no-standardize", code=1)
    assert "disk on fire" in r.output
    _nothing_written(tmp_path, before)
    # into a folder that exists: it stays, with only what was there
    (tmp_path / "keep").mkdir()
    (tmp_path / "keep" / "mine.txt").write_text("x")
    _run("blendshapes", files / "tgt.obj", "-o", tmp_path / "keep", "--format", "glb,usda", "--model",
         files / "tiny.pt", "--no-standardize", code=1)
    assert [p.name for p in (tmp_path / "keep").iterdir()] == ["mine.txt"]


def test_unwritable_output_exits_1_nothing_written(files, tmp_path):
    (tmp_path / "afile").write_text("x")
    before = set(tmp_path.rglob("*"))
    r = _run("blendshapes", files / "tgt.obj", "-o", tmp_path / "afile" / "bs", "--format", "glb",
             "--model", files / "tiny.pt", "--no-standardize", code=1)
    assert len(r.output.strip().splitlines()) == 1
    _nothing_written(tmp_path, before)


def test_exit_codes_are_documented():
    """The README's exit-code contract lists every code of core.errors.EXIT_CODES."""
    from nfrtool.core.errors import EXIT_CODES

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    for code, meaning in EXIT_CODES.items():
        assert f"| {code} | {meaning}" in readme, (code, meaning)
    assert np.array_equal(sorted(EXIT_CODES), [0, 1, 2, 3])
