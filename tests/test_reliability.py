"""Reliability: every user command on a corpus of bad inputs, and resuming killed sequence jobs.

For each (command, bad input) pair the command must exit with the documented code -- 1 for bad
data (a missing, empty, binary, truncated or wrongly laid out file; an unwritable output), 2 for
usage -- with ONE line ``error: <file>: <problem>`` (no traceback) and leave nothing behind: no
output file or folder, no temp file, nothing new in a pre-existing output folder.

NFR commands run with ``--no-standardize`` and a tiny untrained checkpoint (plumbing only).
Commands that need the ICT FaceKit use the ``facekit_dir`` fixture (skipped locally when the
shared data is absent, failing under CI=true).
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from nfrtool.cli import cli
from nfrtool.exchange.mesh import read_mesh, write_mesh
from nfrtool.exchange.sequence import resolve_inputs
from nfrtool.exchange.weights import write_livelink, write_weights
from nfrtool.faces.procedural import IDENTITIES, delaunay_face, expression_offsets, grid_face, keyframed_performance
from nfrtool.nn.checkpoint import save_checkpoint
from nfrtool.nn.model import NFR, preset

# --------------------------------------------------------------------------- the corpus


def _obj_text(v, f) -> str:
    return ("".join(f"v {p[0]:.6f} {p[1]:.6f} {p[2]:.6f}\n" for p in v)
            + "".join(f"f {t[0] + 1} {t[1] + 1} {t[2] + 1}\n" for t in f))


def _mess(v, f) -> str:
    """Non-manifold mess: every triangle grows a fin on an edge, half of them are doubled."""
    apex = v[f].mean(axis=1) + [0.0, 0.0, 0.3]
    fins = np.column_stack([f[:, 0], f[:, 1], len(v) + np.arange(len(f))])
    return _obj_text(np.concatenate([v, apex]), np.concatenate([f, fins, f[: len(f) // 2][:, [1, 2, 0]]]))


#: bad mesh name -> a word of the expected problem
MESH_PROBLEMS = {
    "missing.obj": "no such file",
    "empty.obj": "empty file",
    "index_out_of_range.obj": "out of range",
    "cut_midline.obj": "truncated",
    "nan.obj": "NaN",
    "degenerate.obj": "zero area",
    "nonmanifold.obj": "non-manifold",
    "garbage.obj": "binary",
}


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("corpus")
    sv, sf = grid_face(IDENTITIES["ada"], n=20)
    tv, tf = delaunay_face(IDENTITIES["bo"], n_points=500)
    write_mesh(d / "src.obj", vertices=sv, faces=sf)
    write_mesh(d / "tgt.obj", vertices=tv, faces=tf)
    w = keyframed_performance(3)
    for i in range(3):
        pose = sv + expression_offsets(sv, w[i])
        write_mesh(d / "seq" / f"f{i}.obj", vertices=pose, faces=sf)
        write_mesh(d / "mismatch" / f"f{i}.obj", vertices=pose, faces=sf if i < 2 else sf[:-3])
    good = _obj_text(sv, sf)
    lines = good.splitlines(keepends=True)
    nv = len(sv)
    half = "".join(lines[: nv // 2])
    files = {
        "empty.obj": b"",
        "index_out_of_range.obj": (good + f"f 1 2 {nv + 5}\n").encode(),
        "cut_midline.obj": (half + "v 0.1 0.").encode(),  # killed writer: stops mid-line
        "nan.obj": "".join(lines[:3] + ["v nan 0 0\n"] + lines[4:]).encode(),
        "degenerate.obj": b"v 0 0 0\nv 1 0 0\nv 2 0 0\nv 3 0 0\nf 1 2 3\nf 2 3 4\nf 1 3 4\n",  # collinear
        "nonmanifold.obj": _mess(sv, sf).encode(),
        "garbage.obj": bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8)),
        # a face 20 m across (file in mm, read as cm / m) and one 0.2 mm across
        "huge.obj": _obj_text(tv * 100.0, tf).encode(),
        "tiny.obj": _obj_text(tv * 0.001, tf).encode(),
    }
    for name, data in files.items():
        (d / name).write_bytes(data)
    # non-mesh inputs
    (d / "garbage.csv").write_bytes(files["garbage.obj"])
    (d / "empty.csv").write_bytes(b"")
    write_weights(d / "nan_weights.csv", np.zeros((3, 53)), frames=["a", "b", "c"])
    rows = (d / "nan_weights.csv").read_text().splitlines()
    rows[2] = ",".join(rows[2].split(",")[:1] + ["nan"] + rows[2].split(",")[2:])
    (d / "nan_weights.csv").write_text("\n".join(rows) + "\n")
    write_livelink(d / "live.csv", np.zeros((3, 53)))
    rows = (d / "live.csv").read_text().splitlines()
    (d / "live_cut.csv").write_text("\n".join(rows[:2]) + "\n" + rows[2][:30])
    torch.manual_seed(0)
    save_checkpoint(d / "tiny.pt", NFR(preset("tiny", use_image=False)), meta={"note": "untrained"})
    blob = (d / "tiny.pt").read_bytes()
    (d / "truncated.pt").write_bytes(blob[: len(blob) // 2])
    (d / "garbage.pt").write_bytes(files["garbage.obj"])
    (d / "empty.pt").write_bytes(b"")
    (d / "emptydir").mkdir()
    (d / "broken_dataset").mkdir()
    (d / "broken_dataset" / "manifest.json").write_text('{"format": 1, "samp')
    (d / "fake_facekit" / "FaceXModel").mkdir(parents=True)
    (d / "fake_facekit" / "FaceXModel" / "generic_neutral_mesh.obj").write_bytes(b"")
    (d / "broken.toml").write_text("[model\nwidth = ")
    (d / "bad_scans").mkdir()
    shutil.copy(d / "garbage.obj", d / "bad_scans" / "neutral.obj")
    shutil.copy(d / "garbage.obj", d / "bad_scans" / "f0.obj")
    return d


# --------------------------------------------------------------------------- the checks


def _snapshot(root: Path) -> dict[str, int | None]:
    """Every path under ``root`` (hidden ones too): files with their mtime, folders with None."""
    return {str(p.relative_to(root)): None if p.is_dir() else p.stat().st_mtime_ns for p in root.rglob("*")}


def expect_clean_failure(args: list[str], work: Path, names: str | list[str], problem: str | None = None, *,
                         code: int):
    """Run ``nfrtool -q ARGS``: exit ``code``, one ``error:`` line naming ``names`` [and ``problem``], no traces."""
    assert code in (1, 2)
    before = _snapshot(work)
    r = CliRunner().invoke(cli, ["-q", *args])
    assert r.exit_code == code, (args, r.exit_code, r.output)
    assert isinstance(r.exception, SystemExit), (args, repr(r.exception), r.output)
    assert "Traceback" not in r.output
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1, (args, r.output)
    assert lines[0].startswith("error: "), lines[0]
    for n in [names] if isinstance(names, str) else names:
        assert n in lines[0], (n, lines[0])
    if problem:
        assert problem.lower() in lines[0].lower(), (problem, lines[0])
    after = _snapshot(work)
    assert after == before, f"left behind: {sorted(set(after) - set(before))}"
    return lines[0]


@pytest.fixture(params=["fresh", "existing"])
def work(tmp_path, request) -> Path:
    """Output area: ``out`` does not exist (fresh) or exists with a file in it (existing)."""
    w = tmp_path / "work"
    w.mkdir()
    if request.param == "existing":
        (w / "out").mkdir()
        (w / "out" / "keep.txt").write_text("mine")
    return w


def _nfr(corpus: Path) -> list[str]:
    return ["--model", str(corpus / "tiny.pt"), "--no-standardize"]


# --------------------------------------------------------------------------- bad meshes, every command

MESH_COMMANDS = {
    # command name -> args given (bad mesh, corpus, out)
    "transfer-posed": lambda b, c, o: ["transfer", str(c / "src.obj"), b, str(c / "src.obj"), "-o", o],
    "transfer-neutral": lambda b, c, o: ["transfer", b, str(c / "seq"), str(c / "src.obj"), "-o", o],
    "transfer-target": lambda b, c, o: ["transfer", str(c / "src.obj"), str(c / "seq"), b, "-o", o],
    "render": lambda b, c, o: ["render", b, "-o", o + ".png"],
    "render-compare": lambda b, c, o: ["render", str(c / "src.obj"), "--compare", b, "-o", o + ".png"],
    "check": lambda b, c, o: ["check", b, "--json", o + ".json"],
    "retarget-source": lambda b, c, o: ["retarget", b, str(c / "tgt.obj"), "-o", o, *_nfr(c)],
    "retarget-target": lambda b, c, o: ["retarget", str(c / "seq"), b, "-o", o, "--codes", o + ".csv", *_nfr(c)],
    "encode": lambda b, c, o: ["encode", b, "-o", o + ".csv", *_nfr(c)],
    "rig": lambda b, c, o: ["rig", b, "--set", "jawOpen=1", "-o", o + ".obj", *_nfr(c)],
    "rig-weights": lambda b, c, o: ["rig", b, "--weights", str(c / "weights.csv"), "-o", o, *_nfr(c)],
    "animate": lambda b, c, o: ["animate", b, "--arkit", str(c / "live.csv"), "-o", o, *_nfr(c)],
    "blendshapes": lambda b, c, o: ["blendshapes", b, "-o", o, *_nfr(c)],
    "augment": lambda b, c, o: ["augment", b, "-o", o, "-n", "2"],
    "augment-expression": lambda b, c, o: ["augment", str(c / "src.obj"), b, "-o", o, "-n", "2"],
}

#: (command, bad mesh) pairs that fail for another reason than the mesh's own problem
OTHER_PROBLEM = {
    # a non-manifold mess is still a valid mesh to draw or to check; transfer sees its topology first
    ("transfer-posed", "nonmanifold.obj"): "topology",
    ("transfer-neutral", "nonmanifold.obj"): "topology",
    ("transfer-target", "nonmanifold.obj"): "topology",
    ("render-compare", "nonmanifold.obj"): "topology",
    ("augment-expression", "nonmanifold.obj"): "topology",
}
#: pairs that are usage errors (exit 2): a readable target of another topology needs --correspondence
USAGE = {("transfer-target", "nonmanifold.obj")}
#: pairs where the bad mesh is accepted on purpose (see test_nonmanifold_is_fine_where_no_surface_is_needed)
ACCEPTED = {("render", "nonmanifold.obj"), ("check", "nonmanifold.obj")}


@pytest.fixture(scope="module", autouse=True)
def _weights_file(corpus):
    write_weights(corpus / "weights.csv", np.zeros((2, 53)), frames=["a", "b"])


@pytest.mark.parametrize("command,bad", [(c, b) for c in MESH_COMMANDS for b in MESH_PROBLEMS if (c, b) not in ACCEPTED])
def test_bad_mesh(command, bad, corpus, work):
    args = MESH_COMMANDS[command](str(corpus / bad), corpus, str(work / "out" / "result"))
    problem = OTHER_PROBLEM.get((command, bad), MESH_PROBLEMS[bad])
    expect_clean_failure(args, work, bad, problem, code=2 if (command, bad) in USAGE else 1)


def test_nonmanifold_is_fine_where_no_surface_is_needed(corpus, tmp_path):
    """``check`` reports a non-manifold mess and ``render`` draws it; neither needs a 2-manifold."""
    r = CliRunner().invoke(cli, ["-q", "check", str(corpus / "nonmanifold.obj")])
    assert r.exit_code == 0 and "non manifold edges" in r.output
    r = CliRunner().invoke(cli, ["-q", "render", str(corpus / "nonmanifold.obj"), "-o", str(tmp_path / "m.png")])
    assert r.exit_code == 0 and (tmp_path / "m.png").stat().st_size > 0


@pytest.mark.parametrize("command", ["standardize", "standardize-json"])
@pytest.mark.parametrize("bad", list(MESH_PROBLEMS))
def test_bad_mesh_standardize(command, bad, corpus, work, facekit_dir):
    args = ["standardize", str(corpus / bad), "-o", str(work / "out"), "--facekit", str(facekit_dir)]
    if command == "standardize-json":
        args += ["--json", str(work / "out" / "r.json")]
    expect_clean_failure(args, work, bad, MESH_PROBLEMS[bad], code=1)


# --------------------------------------------------------------------------- sequences with mismatched topology

SEQUENCE_COMMANDS = {
    "transfer": lambda s, c, o: ["transfer", str(c / "src.obj"), s, str(c / "src.obj"), "-o", o],
    "render-gif": lambda s, c, o: ["render", s, "-o", o + ".gif"],
    "retarget": lambda s, c, o: ["retarget", s, str(c / "tgt.obj"), "-o", o, "--codes", o + ".csv", *_nfr(c)],
    "augment": lambda s, c, o: ["augment", str(Path(s) / "f0.obj"), str(Path(s) / "f1.obj"), str(Path(s) / "f2.obj"),
                                "-o", o],
}


@pytest.mark.parametrize("command", list(SEQUENCE_COMMANDS))
def test_sequence_with_mismatched_topology(command, corpus, work):
    args = SEQUENCE_COMMANDS[command](str(corpus / "mismatch"), corpus, str(work / "out" / "result"))
    expect_clean_failure(args, work, "f2.obj", "topology", code=1)


def test_sequence_with_one_bad_frame_writes_nothing(corpus, work):
    seq = work.parent / "seq"
    shutil.copytree(corpus / "seq", seq)
    shutil.copy(corpus / "nan.obj", seq / "f1.obj")
    expect_clean_failure(["retarget", str(seq), str(corpus / "tgt.obj"), "-o", str(work / "out"), *_nfr(corpus)],
                         work, "f1.obj", "NaN", code=1)


# --------------------------------------------------------------------------- wrong units


@pytest.mark.parametrize("mesh,units", [("tgt.obj", "m"), ("tgt.obj", "mm"), ("huge.obj", "auto"),
                                        ("huge.obj", "cm"), ("tiny.obj", "auto")])
@pytest.mark.parametrize("command", ["retarget", "encode", "rig", "blendshapes"])
def test_wrong_units(command, mesh, units, corpus, work):
    c, o = corpus, str(work / "out")
    m = str(c / mesh)
    args = {"retarget": ["retarget", m, str(c / "tgt.obj"), "-o", o],
            "encode": ["encode", m, "-o", o + ".csv"],
            "rig": ["rig", m, "--set", "jawOpen=1", "-o", o + ".obj"],
            "blendshapes": ["blendshapes", m, "-o", o]}[command]
    expect_clean_failure([*args, *_nfr(c), "--units", units], work, mesh, "wrong units", code=1)


# --------------------------------------------------------------------------- weights, recordings, models, folders

def _cases(c: Path, o: str, tgt: str) -> dict[str, tuple[list[str], str, str]]:
    """name -> (args, file the error must name, problem word); every case is bad data (exit 1)."""
    nfr = _nfr(c)
    model = lambda p: ["--model", str(c / p), "--no-standardize"]  # noqa: E731
    return {
        "rig-weights-garbage": (["rig", tgt, "--weights", str(c / "garbage.csv"), "-o", o, *nfr], "garbage.csv", "binary"),
        "rig-weights-empty": (["rig", tgt, "--weights", str(c / "empty.csv"), "-o", o, *nfr], "empty.csv", "empty"),
        "rig-weights-nan": (["rig", tgt, "--weights", str(c / "nan_weights.csv"), "-o", o, *nfr], "nan_weights.csv",
                            "non-finite"),
        "rig-weights-missing": (["rig", tgt, "--weights", str(c / "none.csv"), "-o", o, *nfr], "none.csv", "no such file"),
        "animate-garbage": (["animate", tgt, "--arkit", str(c / "garbage.csv"), "-o", o, *nfr], "garbage.csv", "binary"),
        "animate-empty": (["animate", tgt, "--arkit", str(c / "empty.csv"), "-o", o, *nfr], "empty.csv", "no frames"),
        "animate-cut": (["animate", tgt, "--arkit", str(c / "live_cut.csv"), "-o", o, *nfr], "live_cut.csv", "line 3"),
        "animate-missing": (["animate", tgt, "--arkit", str(c / "none.csv"), "-o", o, *nfr], "none.csv", "no such file"),
        "animate-not-livelink": (["animate", tgt, "--arkit", str(c / "src.obj"), "-o", o, *nfr], "src.obj",
                                 "Live Link"),
        "retarget-model-garbage": (["retarget", str(c / "seq"), tgt, "-o", o, *model("garbage.pt")], "garbage.pt",
                                   "checkpoint"),
        "retarget-model-truncated": (["retarget", str(c / "seq"), tgt, "-o", o, *model("truncated.pt")],
                                     "truncated.pt", "checkpoint"),
        "encode-model-empty": (["encode", str(c / "seq"), "-o", o + ".csv", *model("empty.pt")], "empty.pt",
                               "checkpoint"),
        "rig-model-missing": (["rig", tgt, "--set", "jawOpen=1", "-o", o + ".obj", *model("none.pt")], "none.pt",
                              "no such file"),
        "blendshapes-model-truncated": (["blendshapes", tgt, "-o", o, *model("truncated.pt")], "truncated.pt",
                                        "checkpoint"),
        "animate-model-garbage": (["animate", tgt, "--arkit", str(c / "live.csv"), "-o", o, *model("garbage.pt")],
                                  "garbage.pt", "checkpoint"),
        "info-garbage": (["info", str(c / "garbage.pt"), "--json", o + ".json"], "garbage.pt", "checkpoint"),
        "info-empty": (["info", str(c / "empty.pt")], "empty.pt", "checkpoint"),
        "info-truncated": (["info", str(c / "truncated.pt"), "--json", o + ".json"], "truncated.pt", "checkpoint"),
        "info-mesh": (["info", str(c / "src.obj")], "src.obj", "checkpoint"),
        "eval-model-garbage": (["eval", "--model", str(c / "garbage.pt"), "--data", str(c / "emptydir"),
                                "--json", o + ".json"], "garbage.pt", "checkpoint"),
        "eval-data-empty": (["eval", "--model", str(c / "tiny.pt"), "--data", str(c / "emptydir"), "--json",
                             o + ".json"], "emptydir", "dataset"),
        "eval-data-broken": (["eval", "--model", str(c / "tiny.pt"), "--data", str(c / "broken_dataset"),
                              "--json", o + ".json"], "broken_dataset", "dataset"),
        "data-export-empty": (["data", "export", str(c / "emptydir"), "0", "-o", o + ".obj"], "emptydir", "dataset"),
        "data-export-broken": (["data", "export", str(c / "broken_dataset"), "0", "-o", o + ".obj"], "broken_dataset",
                               "dataset"),
        "data-ict-empty-facekit": (["data", "ict", "--facekit", str(c / "emptydir"), "-o", o], "emptydir",
                                   "ICT-FaceKit"),
        "data-ict-fake-facekit": (["data", "ict", "--facekit", str(c / "fake_facekit"), "--out", o], "fake_facekit",
                                  "ICT-FaceKit"),
        "ict-export-empty-facekit": (["ict", "export", "--facekit", str(c / "emptydir"), "-o", o + ".obj"], "emptydir",
                                     "ICT-FaceKit"),
        "ict-export-fake-facekit": (["ict", "export", "--facekit", str(c / "fake_facekit"), "-o", o + ".obj"],
                                    "fake_facekit", "ICT-FaceKit"),
        "ict-export-missing-facekit": (["ict", "export", "--facekit", str(c / "nodir"), "-o", o + ".obj"], "nodir",
                                       "no such folder"),
        "train-data-empty": (["train", "--data", str(c / "emptydir"), "--out", o, "--steps", "1"], "emptydir",
                             "dataset"),
        "train-data-broken": (["train", "--data", str(c / "broken_dataset"), "--out", o, "--steps", "1"],
                              "broken_dataset", "dataset"),
        "train-config-broken": (["train", "--config", str(c / "broken.toml"), "--data", str(c / "broken_dataset"),
                                 "--out", o, "--steps", "1"], "broken.toml", "config"),
        "train-facekit-fake": (["train", "--facekit", str(c / "fake_facekit"), "--out", o, "--steps", "1"],
                               "fake_facekit", "ICT-FaceKit"),
        "train-arkit-garbage": (["train", "--facekit", str(c / "fake_facekit"), "--arkit", str(c / "garbage.csv"),
                                 "--out", o, "--steps", "1"], "garbage.csv", "binary"),
        "transfer-correspondence-garbage": (["transfer", str(c / "src.obj"), str(c / "seq"), tgt, "-o", o,
                                             "--correspondence", str(c / "garbage.csv")], "garbage.csv",
                                            "correspondence"),
    }


CASE_NAMES = list(_cases(Path("c"), "o", "t"))


@pytest.mark.parametrize("case", CASE_NAMES)
def test_bad_input_files(case, corpus, work):
    args, name, problem = _cases(corpus, str(work / "out" / "result"), str(corpus / "tgt.obj"))[case]
    expect_clean_failure(args, work, name, problem, code=1)


@pytest.mark.parametrize("case", ["data-ict-arkit-garbage", "train-scans-garbage", "ict-export-identity-garbage"])
def test_bad_inputs_with_facekit(case, corpus, work, facekit_dir):
    c, o, fk = corpus, str(work / "out"), str(facekit_dir)
    args, name, problem = {
        "data-ict-arkit-garbage": (["data", "ict", "--facekit", fk, "--arkit", str(c / "garbage.csv"), "--out", o],
                                   "garbage.csv", "binary"),
        "train-scans-garbage": (["train", "--facekit", fk, "--scans", str(c / "bad_scans"), "--out", o,
                                 "--steps", "1"], "bad_scans", None),
        "ict-export-identity-garbage": (["ict", "export", "--facekit", fk, "--identity-weights",
                                         str(c / "garbage.csv"), "-o", o + ".obj"], "garbage.csv", None),
    }[case]
    expect_clean_failure(args, work, name, problem, code=1)


def test_unwritable_output_is_one_line(corpus, tmp_path):
    """An output folder that is really a file: an OSError naming the path, not a traceback."""
    (tmp_path / "blocker").write_text("a file")
    for args in (["retarget", str(corpus / "seq"), str(corpus / "tgt.obj"), "-o", str(tmp_path / "blocker" / "o"),
                  *_nfr(corpus)],
                 ["transfer", str(corpus / "src.obj"), str(corpus / "seq"), str(corpus / "src.obj"),
                  "-o", str(tmp_path / "blocker" / "o")]):
        expect_clean_failure(args, tmp_path, "blocker", code=1)


def test_verbose_still_shows_the_traceback(corpus, tmp_path):
    r = CliRunner().invoke(cli, ["--verbose", "rig", str(corpus / "nan.obj"), "--set", "jawOpen=1",
                                 "-o", str(tmp_path / "x.obj"),
                                 *_nfr(corpus)])
    assert r.exit_code == 1 and "Traceback" in r.output and "error: " in r.output


# --------------------------------------------------------------------------- garbage in every file-taking option


class _Pickled:
    """An object a checkpoint must never bring in (unpickling it would call ``print``)."""

    def __reduce__(self):
        return (print, ("unpickled!",))


@pytest.fixture(scope="module")
def garbage(corpus) -> Path:
    """Binary, empty and wrongly laid out files of every kind an option or argument takes."""
    g = corpus / "garbage"
    g.mkdir()
    blob = (corpus / "garbage.obj").read_bytes()
    for suffix in ("txt", "lst", "csv", "json", "pt", "toml", "npy", "obj", "ply", "glb"):
        (g / f"bin.{suffix}").write_bytes(blob)
        (g / f"empty.{suffix}").write_bytes(b"")
    (g / "columns.csv").write_text("foo,bar\n1,2\n3,4\n")  # no blendshape column
    (g / "layout.json").write_text('{"frames": [{"weights": 3}]}')  # JSON, but not weights
    (g / "list.json").write_text("[1, 2, 3]")
    (g / "words.txt").write_text("hello world\n")
    (g / "short.txt").write_text("0 1 2\n")  # a correspondence with 3 of 607 entries
    (g / "out_of_range.txt").write_text("99999\n" * 607)
    (g / "unknown_key.toml").write_text("stepz = 3\n")
    (g / "wrong_type.toml").write_text('steps = "many"\n[model]\nwidth = 32.5\n')
    torch.save({"kind": "nfrtool-nfr", "payload": _Pickled()}, g / "pickle.pt")
    np.save(g / "objects.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    return g


def _garbage_cases(c: Path, g: Path, o: str) -> dict[str, tuple[list[str], str, str]]:
    """name -> (args, file the error must name, problem word): garbage in each file-taking option (exit 1)."""
    nfr, tgt, src, seq = _nfr(c), str(c / "tgt.obj"), str(c / "src.obj"), str(c / "seq")
    model = lambda p: ["--model", str(g / p)]  # noqa: E731
    cases: dict[str, tuple[list[str], str, str]] = {}
    # sequence lists (.txt/.lst) wherever meshes are taken
    for kind, problem in (("bin", "binary"), ("empty", "empty")):
        lst = str(g / f"{kind}.txt")
        cases |= {
            f"retarget-list-{kind}": (["retarget", lst, tgt, "-o", o, *nfr], f"{kind}.txt", problem),
            f"encode-list-{kind}": (["encode", str(g / f"{kind}.lst"), "-o", o + ".csv", *nfr], f"{kind}.lst", problem),
            f"transfer-list-{kind}": (["transfer", src, lst, src, "-o", o], f"{kind}.txt", problem),
            f"render-list-{kind}": (["render", lst, "-o", o + ".png"], f"{kind}.txt", problem),
            f"check-list-{kind}": (["check", lst], f"{kind}.txt", problem),
        }
    cases["retarget-list-names-missing"] = (["retarget", str(g / "words.txt"), tgt, "-o", o, *nfr], "hello world",
                                            "no such file")
    # weights (--weights) and recordings (--arkit)
    for f, problem in (("bin.csv", "binary"), ("empty.csv", "empty"), ("columns.csv", "columns"),
                       ("bin.json", "weights"), ("empty.json", "weights"), ("layout.json", "weights"),
                       ("list.json", "weights")):
        cases[f"rig-weights-{f}"] = (["rig", tgt, "--weights", str(g / f), "-o", o, *nfr], f, problem)
    for f, problem in (("bin.csv", "binary"), ("empty.csv", "no frames"), ("columns.csv", "Live Link")):
        cases[f"animate-arkit-{f}"] = (["animate", tgt, "--arkit", str(g / f), "-o", o, *nfr], f, problem)
    cases["data-ict-arkit-bin"] = (["data", "ict", "--facekit", str(c / "fake_facekit"), "--arkit",
                                    str(g / "bin.csv"), "-o", o], "bin.csv", "binary")
    # checkpoints (--model, info MODEL)
    for f, problem in (("bin.pt", "checkpoint"), ("empty.pt", "checkpoint"), ("pickle.pt", "refuses to load")):
        cases |= {
            f"retarget-model-{f}": (["retarget", seq, tgt, "-o", o, *model(f), "--no-standardize"], f, problem),
            f"encode-model-{f}": (["encode", seq, "-o", o + ".csv", *model(f), "--no-standardize"], f, problem),
            f"rig-model-{f}": (["rig", tgt, "--set", "jawOpen=1", "-o", o + ".obj", *model(f), "--no-standardize"],
                               f, problem),
            f"blendshapes-model-{f}": (["blendshapes", tgt, "-o", o, *model(f), "--no-standardize"], f, problem),
            f"demo-model-{f}": (["demo", "-o", o, *model(f)], f, problem),
            f"eval-model-{f}": (["eval", *model(f), "--data", str(c / "emptydir")], f, problem),
            f"info-{f}": (["info", str(g / f)], f, problem),
            f"train-init-{f}": (["train", "--preset", "basis", "--init", str(g / f), "--data", str(c / "broken_dataset"),
                                 "-o", o, "--steps", "1"], f, problem),
        }
    # --correspondence
    for f, problem in (("bin.txt", "binary"), ("empty.txt", "empty"), ("words.txt", "correspondence"),
                       ("short.txt", "entries"), ("out_of_range.txt", "out of range"), ("bin.npy", "not a .npy"),
                       ("empty.npy", "empty"), ("objects.npy", "refuses to load")):
        cases[f"transfer-correspondence-{f}"] = (["transfer", src, seq, tgt, "-o", o, "--correspondence",
                                                  str(g / f)], f, problem)
    # single meshes given by option or argument
    for f, problem in (("bin.obj", "binary"), ("empty.obj", "empty"), ("bin.ply", "PLY"), ("empty.ply", "empty")):
        m = str(g / f)
        cases |= {
            f"retarget-target-{f}": (["retarget", seq, m, "-o", o, *nfr], f, problem),
            f"retarget-source-neutral-{f}": (["retarget", seq, tgt, "-o", o, "--source-neutral", m, *nfr], f,
                                             problem),
            f"encode-neutral-{f}": (["encode", seq, "-o", o + ".csv", "--neutral", m, *nfr], f, problem),
            f"render-compare-{f}": (["render", src, "--compare", m, "-o", o + ".png"], f, problem),
            f"demo-target-{f}": (["demo", "-o", o, "--target", m, "--no-model"], f, problem),
        }
    # stage-2 artist rigs (--rig NEUTRAL TARGETS)
    for f, problem in (("bin.obj", "binary"), ("empty.obj", "empty")):
        cases[f"train-rig-neutral-{f}"] = (["train", "--preset", "basis", "--rig", str(g / f), str(g),
                                            "--data", str(c / "broken_dataset"), "-o", o, "--steps", "1"], f, problem)
    cases["train-rig-targets-bin"] = (["train", "--preset", "basis", "--rig", tgt, str(g / "bin.obj"), "--data",
                                       str(c / "broken_dataset"), "-o", o, "--steps", "1"], "bin.obj",
                                      "not a folder or zip")
    # glTF for the viewer
    for f in ("bin.glb", "empty.glb"):
        cases[f"view-{f}"] = (["view", str(g / f), "-o", o + ".html"], f, "glTF")
    # training config (--config)
    for f, problem in (("bin.toml", "binary"), ("unknown_key.toml", "unknown key"), ("wrong_type.toml", "not int")):
        cases[f"train-config-{f}"] = (["train", "--config", str(g / f), "--data", str(c / "broken_dataset"),
                                       "-o", o, "--steps", "1"], f, problem)
    return cases


GARBAGE_CASES = list(_garbage_cases(Path("c"), Path("g"), "o"))


@pytest.mark.parametrize("case", GARBAGE_CASES)
def test_garbage_in_every_file_option(case, corpus, garbage, work):
    args, name, problem = _garbage_cases(corpus, garbage, str(work / "out" / "result"))[case]
    expect_clean_failure(args, work, name, problem, code=1)


def test_every_file_option_has_a_garbage_case():
    """Each option that takes an input file appears, with a bad file, in the corpus above (new options too)."""
    import click

    from nfrtool.cli.options import InputPath

    c, g = Path("/c"), Path("/c/garbage")
    all_cases = [a for a, _, _ in _cases(c, "/o", "/c/tgt.obj").values()]
    all_cases += [a for a, _, _ in _garbage_cases(c, g, "/o").values()]
    all_cases += [["ict", "export", "--identity-weights", "/c/garbage.csv"],  # test_bad_inputs_with_facekit
                  ["standardize", "--cut-mask", "/c/garbage/bin.txt"]]  # test_garbage_standardize
    covered = set()
    for args in all_cases:
        name = tuple(args[:2]) if args[0] in ("data", "ict") else (args[0],)
        for opt, value in zip(args, args[1:]):
            if opt.startswith("--") and value.startswith("/c/"):
                covered.add((name, opt))

    def walk(group, prefix=()):
        for n, cmd in group.commands.items():
            yield from walk(cmd, (*prefix, n)) if isinstance(cmd, click.Group) else [((*prefix, n), cmd)]

    wanted = {(name, p.opts[-1]) for name, cmd in walk(cli) for p in cmd.params
              if isinstance(p, click.Option) and isinstance(p.type, InputPath) and p.type.kind == "file"}
    assert wanted - covered == set()


def test_pickle_checkpoint_message_gives_no_unsafe_advice(corpus, garbage, tmp_path, capfd):
    line = expect_clean_failure(["info", str(garbage / "pickle.pt")], tmp_path, "pickle.pt", code=1)
    assert "nfrtool refuses to load arbitrary objects" in line
    assert "weights_only" not in line and "unpickled!" not in capfd.readouterr().out


@pytest.mark.parametrize("case", ["cut-mask-bin", "cut-mask-empty", "cut-mask-words", "cut-mask-json", "list-bin"])
def test_garbage_standardize(case, corpus, garbage, work, facekit_dir):
    o, fk, src = str(work / "out"), str(facekit_dir), str(corpus / "src.obj")
    f, problem = {"cut-mask-bin": ("bin.txt", "binary"), "cut-mask-empty": ("empty.txt", "empty"),
                  "cut-mask-words": ("words.txt", "vertex indices"),
                  "cut-mask-json": ("layout.json", "vertex indices"), "list-bin": ("bin.lst", "binary")}[case]
    if case == "list-bin":
        args = ["standardize", str(garbage / f), "-o", o, "--facekit", fk]
    else:
        args = ["standardize", src, "-o", o, "--facekit", fk, "--cut-mask", str(garbage / f), "--units", "cm"]
    expect_clean_failure(args, work, f, problem, code=1)


# --------------------------------------------------------------------------- unwritable outputs leave nothing behind


def _unwritable_cases(c: Path, w: Path) -> dict[str, list[str]]:
    """name -> args whose output (one of them) lies under ``w/blocker``, a plain file."""
    nfr, tgt, src, seq = _nfr(c), str(c / "tgt.obj"), str(c / "src.obj"), str(c / "seq")
    b, ok = str(w / "blocker"), str(w / "out")
    return {
        "retarget-codes": ["retarget", seq, tgt, "-o", ok, "--codes", b + "/w.csv", *nfr],
        "retarget-out": ["retarget", seq, tgt, "-o", b + "/o", *nfr],
        "retarget-json": ["retarget", seq, tgt, "-o", ok, "--json", b + "/r.json", *nfr],
        "encode-out": ["encode", seq, "-o", b + "/w.csv", *nfr],
        "rig-out": ["rig", tgt, "--set", "jawOpen=1", "-o", b + "/o.obj", *nfr],
        "rig-weights-out": ["rig", tgt, "--weights", str(c / "weights.csv"), "-o", b + "/frames", *nfr],
        "animate-out": ["animate", tgt, "--arkit", str(c / "live.csv"), "-o", b + "/frames", *nfr],
        "blendshapes-out": ["blendshapes", tgt, "-o", b + "/shapes", *nfr],
        "transfer-out": ["transfer", src, seq, src, "-o", b + "/o"],
        "transfer-json": ["transfer", src, seq, src, "-o", ok, "--json", b + "/r.json"],
        "render-out": ["render", src, "-o", b + "/o.png"],
        "check-json": ["check", src, "--json", b + "/r.json"],
        "augment-out": ["augment", src, "-o", b + "/aug", "-n", "2"],
        "augment-output-alias": ["augment", src, "--output", b + "/aug", "-n", "2"],
        "demo-out": ["demo", "-o", b + "/demo", "--no-model"],
        "info-json": ["info", str(c / "tiny.pt"), "--json", b + "/r.json"],
        "train-out": ["train", "--data", str(c / "broken_dataset"), "-o", b + "/run", "--steps", "1"],
        "data-ict-out": ["data", "ict", "--facekit", str(c / "fake_facekit"), "-o", b + "/data"],
        "ict-export-out": ["ict", "export", "--facekit", str(c / "fake_facekit"), "-o", b + "/x.obj"],
        "eval-heatmaps": ["eval", "--model", str(c / "tiny.pt"), "--data", str(c / "emptydir"),
                          "--heatmaps", b + "/h.png"],
    }


@pytest.mark.parametrize("case", list(_unwritable_cases(Path("c"), Path("w"))))
def test_unwritable_output_fails_before_any_work(case, corpus, work):
    """An output under a file (so no folder can be made there): one line naming it, exit 1, nothing written --
    in particular ``retarget --codes`` into such a place writes no mesh."""
    (work / "blocker").write_text("a file, not a folder")
    expect_clean_failure(_unwritable_cases(corpus, work)[case], work, "blocker", "cannot write", code=1)


@pytest.mark.parametrize("case", ["encode-out-is-folder", "json-is-folder", "out-folder-is-file"])
def test_output_of_the_wrong_kind(case, corpus, work):
    (work / "adir").mkdir()
    (work / "afile").write_text("v 0 0 0\n")
    seq, nfr = str(corpus / "seq"), _nfr(corpus)
    args, name, problem = {
        "encode-out-is-folder": (["encode", seq, "-o", str(work / "adir"), *nfr], "adir", "folder"),
        "json-is-folder": (["check", str(corpus / "src.obj"), "--json", str(work / "adir")], "adir", "folder"),
        "out-folder-is-file": (["animate", str(corpus / "tgt.obj"), "--arkit", str(corpus / "live.csv"),
                                "-o", str(work / "afile"), *nfr], "afile", "is a file"),
    }[case]
    expect_clean_failure(args, work, name, problem, code=1)


def test_retarget_library_checks_outputs_before_writing(corpus, tmp_path):
    """The job function itself (not only the CLI) plans every output first: --codes under a file writes no mesh."""
    from nfrtool.core.errors import NfrError
    from nfrtool.jobs.retarget import retarget

    (tmp_path / "blocker").write_text("a file")
    with pytest.raises(NfrError, match="blocker"):
        retarget([str(corpus / "seq")], corpus / "tgt.obj", tmp_path / "out", model=corpus / "tiny.pt",
                 standardize=False, codes=tmp_path / "blocker" / "w.csv")
    assert not (tmp_path / "out").exists()


def test_standardize_some_inputs_fail(corpus, wild_dir, facekit_dir, tmp_path):
    """Several inputs, two bad: the good one is written, exit 1, stderr and --json say exactly what was
    written and what failed."""
    good = wild_dir / "arkit_reference_neutral.obj"
    out, report = tmp_path / "out", tmp_path / "r.json"
    args = ["-q", "standardize", str(good), str(corpus / "nan.obj"), str(corpus / "garbage.obj"), "-o", str(out),
            "--facekit", str(facekit_dir), "--json", str(report)]
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 1, r.output
    assert "Traceback" not in r.output
    assert sorted(p.name for p in out.iterdir()) == ["arkit_reference_neutral.obj"]
    errors = [ln for ln in r.output.splitlines() if ln.startswith("error: ")]
    assert len(errors) == 2 and "nan.obj" in errors[0] and "garbage.obj" in errors[1], r.output
    summary = [ln for ln in r.output.splitlines() if ln.startswith("standardize: ")]
    assert len(summary) == 1 and "2 of 3 inputs failed" in summary[0] and str(out / good.name) in summary[0]
    rep = json.loads(report.read_text())
    assert rep["count"] == 3 and len(rep["inputs"]) == 3 and rep["command"] == "standardize"
    assert rep["outputs"] == [str(out / good.name)] and len(rep["standardization"]) == 1
    assert rep["written"] == [{"input": str(good), "output": str(out / good.name)}]
    assert [f["input"] for f in rep["failed"]] == [str(corpus / "nan.obj"), str(corpus / "garbage.obj")]
    assert "NaN" in rep["failed"][0]["error"] and "binary" in rep["failed"][1]["error"]
    assert rep["reports"][0]["output"] == str(out / good.name) and rep["reports"][0]["n_faces_out"] > 1000


# --------------------------------------------------------------------------- usage errors exit 2


def _usage_cases(c: Path, o: str) -> dict[str, tuple[list[str], str]]:
    """name -> (args, a word of the message): wrong arguments, whatever the files hold (exit 2)."""
    nfr, tgt = _nfr(c), str(c / "tgt.obj")
    return {
        "rig-set-and-weights": (["rig", tgt, "--set", "jawOpen=1", "--weights", str(c / "weights.csv"), "-o", o,
                                 *nfr], "not both"),
        "rig-nothing-to-set": (["rig", tgt, "-o", o, *nfr], "--set"),
        "rig-unknown-name": (["rig", tgt, "--set", "jawOpn=1", "-o", o + ".obj", *nfr], "jawOpn"),
        "render-suffix": (["render", str(c / "src.obj"), "-o", o + ".txt"], ".png"),
        "retarget-method": (["retarget", str(c / "seq"), tgt, "-o", o, "--method", "magic"], "magic"),
        "animate-every-zero": (["animate", tgt, "--arkit", str(c / "live.csv"), "-o", o, "--every", "0", *nfr],
                               "--every"),
        "animate-no-frames": (["animate", tgt, "--arkit", str(c / "live.csv"), "-o", o, "--start", "99", *nfr],
                              "select no frames"),
        "transfer-too-few": (["transfer", str(c / "src.obj"), str(c / "src.obj"), "-o", o], "at least 3"),
        "standardize-axis": (["standardize", str(c / "src.obj"), "-o", o, "--up", "+w"], "axis"),
        "retarget-missing-out": (["retarget", str(c / "seq"), tgt, *nfr], "--out"),
        "unknown-option": (["encode", str(c / "seq"), "-o", o + ".csv", "--bogus"], "--bogus"),
    }


@pytest.mark.parametrize("case", list(_usage_cases(Path("c"), "o")))
def test_usage_errors_exit_2(case, corpus, work):
    args, word = _usage_cases(corpus, str(work / "out" / "result"))[case]
    before = _snapshot(work)
    r = CliRunner().invoke(cli, ["-q", *args])
    assert r.exit_code == 2, (args, r.exit_code, r.output)
    assert isinstance(r.exception, SystemExit) and "Traceback" not in r.output
    assert word.lower() in r.output.lower(), r.output
    assert _snapshot(work) == before


# --------------------------------------------------------------------------- resume (--skip-existing)


@pytest.fixture(scope="module")
def six(tmp_path_factory, corpus):
    """A 6-frame source sequence and a weights file of 6 frames."""
    d = tmp_path_factory.mktemp("six")
    sv, sf = grid_face(IDENTITIES["ada"], n=20)
    w = keyframed_performance(6)
    for i in range(6):
        write_mesh(d / "seq" / f"f{i}.obj", vertices=sv + expression_offsets(sv, w[i]), faces=sf)
    write_weights(d / "w.csv", w, frames=[f"w{i}" for i in range(6)])
    write_livelink(d / "live.csv", w)
    return d


def _ok(args):
    r = CliRunner().invoke(cli, ["-q", *args])
    assert r.exit_code == 0, r.output
    return r


def _resume_check(make_args, full: Path, part: Path, report: Path):
    _ok(make_args(full))
    names = sorted(p.name for p in full.iterdir())
    assert len(names) == 6
    _ok(make_args(part))
    for n in names[::2]:  # a kill halfway: half of the frames are missing
        (part / n).unlink()
    old = 1_600_000_000
    for p in part.iterdir():
        os.utime(p, (old, old))
    kept = {p.name: p.stat().st_mtime_ns for p in part.iterdir()}
    _ok([*make_args(part), "--skip-existing", "--json", str(report)])
    rep = json.loads(report.read_text())
    assert rep["written"] == 3 and rep["skipped"] == 3
    assert sorted(p.name for p in part.iterdir()) == names
    for n, t in kept.items():
        assert (part / n).stat().st_mtime_ns == t, f"{n} was rewritten"
    for n in names:
        np.testing.assert_allclose(read_mesh(part / n).vertices, read_mesh(full / n).vertices, atol=1e-5)
    done = {p.name: p.stat().st_mtime_ns for p in part.iterdir()}
    _ok([*make_args(part), "--skip-existing", "--json", str(report)])  # complete: nothing to do
    assert json.loads(report.read_text())["written"] == 0
    assert {p.name: p.stat().st_mtime_ns for p in part.iterdir()} == done


def test_resume_retarget(six, corpus, tmp_path, monkeypatch):
    from nfrtool.jobs.retarget import NFRBackend

    encoded = []
    real = NFRBackend.encode
    monkeypatch.setattr(NFRBackend, "encode", lambda self, fr, *a, **k: encoded.append(len(fr)) or real(self, fr, *a, **k))
    _resume_check(lambda o: ["retarget", str(six / "seq"), str(corpus / "tgt.obj"), "-o", str(o), *_nfr(corpus)],
                  tmp_path / "full", tmp_path / "part", tmp_path / "r.json")
    assert encoded == [6, 6, 3, 1]  # the resume encodes the missing frames f0, f2, f4 only; a complete run f0


def test_resume_rig_weights(six, corpus, tmp_path):
    _resume_check(lambda o: ["rig", str(corpus / "tgt.obj"), "--weights", str(six / "w.csv"), "-o", str(o),
                             *_nfr(corpus)], tmp_path / "full", tmp_path / "part", tmp_path / "r.json")


def test_resume_animate(six, corpus, tmp_path):
    _resume_check(lambda o: ["animate", str(corpus / "tgt.obj"), "--arkit", str(six / "live.csv"), "-o", str(o),
                             *_nfr(corpus)], tmp_path / "full", tmp_path / "part", tmp_path / "r.json")


def test_commands_leave_torch_grad_mode_alone(six, corpus, tmp_path):
    """Running NFR commands in-process (library use, test suites) must not switch autograd off for good."""
    assert torch.is_grad_enabled()
    _ok(["retarget", str(six / "seq"), str(corpus / "tgt.obj"), "-o", str(tmp_path / "o"), *_nfr(corpus)])
    _ok(["encode", str(six / "seq"), "-o", str(tmp_path / "w.csv"), *_nfr(corpus)])
    assert torch.is_grad_enabled()


def test_killed_write_leaves_no_file_skip_existing_would_accept(six, corpus, tmp_path, monkeypatch):
    """A run killed inside a write leaves no half-written output under the output's name."""
    import nfrtool.exchange.mesh as nio

    out = tmp_path / "out"
    real = nio.MESH_WRITERS[".obj"]
    calls = {"n": 0}

    def dying_write(path, mesh):
        calls["n"] += 1
        if calls["n"] == 4:  # the 4th frame: half the text, then the process "dies"
            Path(path).write_text("v 0 0 0\nv 1 0")
            raise KeyboardInterrupt
        real(path, mesh)

    monkeypatch.setitem(nio.MESH_WRITERS, ".obj", dying_write)
    args = ["retarget", str(six / "seq"), str(corpus / "tgt.obj"), "-o", str(out), *_nfr(corpus)]
    r = CliRunner().invoke(cli, ["-q", *args])
    assert r.exit_code != 0
    assert sorted(p.name for p in out.iterdir()) == ["f0.obj", "f1.obj", "f2.obj"]  # no partial f3, no temp file
    # a SIGKILL (no clean-up at all) leaves at most a hidden temp file beside the outputs
    (out / ".f3.abcd1234.tmp.obj").write_text("v 0 0 0\nv 1 0")
    assert [p.name for p in resolve_inputs([str(out)])] == ["f0.obj", "f1.obj", "f2.obj"]
    monkeypatch.setitem(nio.MESH_WRITERS, ".obj", real)
    _ok([*args, "--skip-existing", "--json", str(tmp_path / "r.json")])
    assert json.loads((tmp_path / "r.json").read_text())["written"] == 3
    assert not (out / ".f3.abcd1234.tmp.obj").exists()  # the resume removed the stale temp file
    for i in range(6):
        assert np.all(np.isfinite(read_mesh(out / f"f{i}.obj").vertices))


@pytest.mark.slow  # > 10 s on 2 cores (quick tier: pytest -m 'not slow')
def test_sigkill_halfway_then_resume(corpus, tmp_path):
    """A real ``kill -9`` of ``nfrtool retarget`` mid-sequence: what is left is complete, the resume fills the rest."""
    import signal
    import subprocess
    import sys
    import time

    sv, sf = grid_face(IDENTITIES["ada"], n=20)
    w = keyframed_performance(40)
    for i in range(40):
        write_mesh(tmp_path / "seq" / f"f{i:02d}.obj", vertices=sv + expression_offsets(sv, w[i]), faces=sf)
    args = ["retarget", str(tmp_path / "seq"), str(corpus / "tgt.obj"), "--batch", "1", *_nfr(corpus)]
    out = tmp_path / "killed"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "nfrtool.cli", "-q", *args, "-o", str(out)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 50
    while proc.poll() is None and time.monotonic() < deadline:
        if out.is_dir() and len(list(out.glob("*.obj"))) >= 8:
            break
        time.sleep(0.002)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    left = [p.name for p in resolve_inputs([str(out)])]  # what a later step would read: no hidden temp file
    assert 0 < len(left) < 40, f"not killed halfway ({len(left)} of 40 written)"
    hidden = [p.name for p in out.iterdir() if p.name.startswith(".")]
    assert all(".tmp" in n for n in hidden), hidden  # at most the temp file being written at the kill
    for n in left:
        m = read_mesh(out / n)  # complete, parseable, right topology
        assert m.n_faces == read_mesh(corpus / "tgt.obj").n_faces
    _ok([*args, "-o", str(out), "--skip-existing", "--json", str(tmp_path / "r.json")])
    assert json.loads((tmp_path / "r.json").read_text())["written"] == 40 - len(left)
    assert sorted(p.name for p in out.iterdir()) == [f"f{i:02d}.obj" for i in range(40)]  # stale temp removed
    _ok([*args, "-o", str(tmp_path / "full")])
    for i in range(40):
        np.testing.assert_allclose(read_mesh(out / f"f{i:02d}.obj").vertices,
                                   read_mesh(tmp_path / "full" / f"f{i:02d}.obj").vertices, atol=1e-5)
