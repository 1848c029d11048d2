"""Per-file batches: ``--jobs N`` (a spawn process pool) and ``--scheduler`` (Dask distributed) give the
serial run's outputs, name a bad input as a serial run does (exit 1, the others written), keep a manifest
and resume with ``--skip-existing``."""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner

from nfrtool.cli import cli
from nfrtool.core.errors import MissingComponentError, UsageError
from nfrtool.jobs.batch import MANIFEST_NAME, BatchOptions, check_scheduler, run_batch

pytestmark = [pytest.mark.facekit]


@pytest.fixture(scope="module")
def heads(wild_dir, tmp_path_factory) -> list[Path]:
    """Two good heads (the ARKit face mesh under two names) and one bad file between them."""
    d = tmp_path_factory.mktemp("heads")
    shutil.copy(wild_dir / "arkit_reference_neutral.obj", d / "a.obj")
    (d / "b_bad.obj").write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n")
    shutil.copy(wild_dir / "arkit_reference_neutral.obj", d / "c.obj")
    return [d / "a.obj", d / "b_bad.obj", d / "c.obj"]


def _standardize(heads, out: Path, *extra) -> tuple[int, str]:
    r = CliRunner().invoke(cli, ["-q", "standardize", *map(str, heads), "-o", str(out), *extra])
    return r.exit_code, r.output


@pytest.fixture(scope="module")
def serial(heads, facekit_dir, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("serial") / "out"
    code, output = _standardize(heads, out, "--facekit", facekit_dir)
    assert code == 1 and "b_bad.obj" in output, output
    return out


def _same_outputs(a: Path, b: Path) -> None:
    names = sorted(p.name for p in a.glob("*.obj"))
    assert names == ["a.obj", "c.obj"] and names == sorted(p.name for p in b.glob("*.obj"))
    for n in names:
        assert (a / n).read_bytes() == (b / n).read_bytes(), n


@pytest.mark.slow
def test_jobs_2_same_outputs_and_errors(heads, serial, facekit_dir, tmp_path):
    out = tmp_path / "out"
    code, output = _standardize(heads, out, "--facekit", facekit_dir, "--jobs", "2", "--json", tmp_path / "r.json")
    assert code == 1, output
    errors = [ln for ln in output.splitlines() if ln.startswith("error: ")]
    assert len(errors) == 1 and "b_bad.obj" in errors[0] and "NaN" in errors[0], output
    _same_outputs(serial, out)
    man = json.loads((out / MANIFEST_NAME).read_text())
    assert [r["input"] for r in man["done"]] and sorted(Path(r["input"]).name for r in man["done"]) == ["a.obj", "c.obj"]
    assert [Path(r["input"]).name for r in man["failed"]] == ["b_bad.obj"] and man["skipped"] == []
    rep = json.loads((tmp_path / "r.json").read_text())
    assert [Path(w["output"]).name for w in rep["written"]] == ["a.obj", "c.obj"]
    # resume: both good outputs exist, nothing is redone; the bad input is tried (and named) again
    before = (out / "a.obj").stat().st_mtime_ns
    code, output = _standardize(heads, out, "--facekit", facekit_dir, "--jobs", "2", "--skip-existing")
    assert code == 1 and "b_bad.obj" in output
    assert (out / "a.obj").stat().st_mtime_ns == before
    man = json.loads((out / MANIFEST_NAME).read_text())
    assert sorted(Path(r["input"]).name for r in man["skipped"]) == ["a.obj", "c.obj"] and man["done"] == []


def _distributed():
    """``distributed``, or a skip when it is not installed and ``CI`` is unset (CI installs the test extra)."""
    try:
        import distributed
    except ImportError:
        if os.environ.get("CI"):
            raise
        pytest.skip("dask distributed not installed (pip install 'nfrtool[dask]')")
    return distributed


@pytest.mark.slow
def test_dask_local_cluster_same_outputs(heads, serial, facekit_dir, tmp_path):
    """A ``distributed.LocalCluster`` on loopback (threads, 2 workers) through ``--scheduler``: the serial run's outputs."""
    distributed = _distributed()
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False, protocol="tcp", host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        out = tmp_path / "out"
        code, output = _standardize(heads, out, "--facekit", facekit_dir, "--scheduler", cluster.scheduler_address)
        assert code == 1 and "b_bad.obj" in output, output
    _same_outputs(serial, out)
    man = json.loads((out / MANIFEST_NAME).read_text())
    assert len(man["done"]) == 2 and len(man["failed"]) == 1


def test_run_batch_order_skip_and_manifest(tmp_path):
    rows = run_batch(_square, [1, 2, 3, 4], BatchOptions(manifest=tmp_path / "m.json"), skip=[False, True, False, False])
    assert [r.get("value") for r in rows] == [1, None, 9, 16] and rows[1]["skipped"]
    man = json.loads((tmp_path / "m.json").read_text())
    assert len(man["done"]) == 3 and len(man["skipped"]) == 1 and man["inputs"] == 4


def test_options_checked():
    with pytest.raises(UsageError):
        BatchOptions(jobs=0)
    with pytest.raises(UsageError):
        BatchOptions(jobs=2, scheduler="tcp://127.0.0.1:1")


def test_scheduler_without_dask_is_a_missing_component(monkeypatch):
    import builtins

    real = builtins.__import__

    def no_distributed(name, *a, **kw):
        if name == "distributed" or name.startswith("distributed."):
            raise ImportError(name)
        return real(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", no_distributed)
    with pytest.raises(MissingComponentError, match="dask"):
        check_scheduler(BatchOptions(scheduler="tcp://127.0.0.1:8786"))
    r = CliRunner().invoke(cli, ["standardize", "x.obj", "-o", "out", "--scheduler", "tcp://127.0.0.1:8786"])
    assert r.exit_code == 3 and "pip install" in r.output, r.output


def _square(x: int) -> dict:
    return {"input": str(x), "ok": True, "value": x * x}


def test_augment_jobs_2_same_files(tmp_path):
    """``augment --jobs 2``: the serial run's files, byte for byte, and the same parameters file."""
    from nfrtool.exchange.mesh import write_mesh
    from nfrtool.faces.procedural import IDENTITIES, grid_face
    from nfrtool.jobs.files import augment_files

    v, f = grid_face(IDENTITIES["ada"], n=16)
    src = write_mesh(tmp_path / "n.obj", vertices=v, faces=f)
    augment_files([src], tmp_path / "one", count=4, seed=3)
    augment_files([src], tmp_path / "two", count=4, seed=3, batch=BatchOptions(jobs=2))
    names = sorted(p.name for p in (tmp_path / "one").iterdir())
    assert names == sorted(p.name for p in (tmp_path / "two").iterdir() if p.name != MANIFEST_NAME)
    for n in names:
        assert (tmp_path / "one" / n).read_bytes() == (tmp_path / "two" / n).read_bytes(), n
    man = json.loads((tmp_path / "two" / MANIFEST_NAME).read_text())
    assert len(man["done"]) == 4 and man["command"] == "augment"


@pytest.mark.gl
def test_render_jobs_2_same_sheet(tmp_path):
    """``render --jobs 2``: the serial run's contact sheet (each worker its own renderer)."""
    from nfrtool.exchange.mesh import write_mesh
    from nfrtool.faces.procedural import IDENTITIES, expression_offsets, grid_face, keyframed_performance
    from nfrtool.jobs.files import render_files

    v, f = grid_face(IDENTITIES["ada"], n=16)
    w = keyframed_performance(20)
    paths = [write_mesh(tmp_path / "seq" / f"f{i:02d}.obj", vertices=v + expression_offsets(v, w[i]), faces=f)
             for i in range(20)]
    try:
        render_files(paths, tmp_path / "one.png", view="front", size=64)
    except Exception as exc:  # no GL here: the serial render says so too
        pytest.skip(f"no renderer: {exc}")
    render_files(paths, tmp_path / "two.png", view="front", size=64, batch=BatchOptions(jobs=2))
    assert (tmp_path / "one.png").read_bytes() == (tmp_path / "two.png").read_bytes()


@pytest.mark.slow
def test_encode_unrelated_meshes_jobs_2_same_weights(wild_dir, facekit_dir, tmp_path):
    """``encode --jobs 2`` over meshes of different topologies (one subject each): the serial weights."""
    from nfrtool.exchange.mesh import read_mesh, write_mesh

    m = read_mesh(wild_dir / "arkit_reference_neutral.obj")
    a = write_mesh(tmp_path / "a.obj", m)
    b = write_mesh(tmp_path / "b.obj", vertices=m.vertices, faces=m.faces[:-40])  # another topology
    for jobs in ("1", "2"):
        r = CliRunner().invoke(cli, ["-q", "encode", str(a), str(b), "-o", str(tmp_path / f"w{jobs}.csv"),
                                     "--facekit", str(facekit_dir), "--jobs", jobs])
        assert r.exit_code == 0, r.output
    assert (tmp_path / "w1.csv").read_text() == (tmp_path / "w2.csv").read_text()


@pytest.mark.slow
def test_blendshapes_heads_jobs_2_same_files_and_errors(facekit_dir, tmp_path, monkeypatch):
    """``blendshapes`` over several heads (:func:`nfrtool.jobs.heads.blendshapes_heads`): a bad head is
    named and fails alone, the others are written, and ``--jobs 2`` writes the serial run's files."""
    from test_correspond import grid

    from nfrtool.exchange.mesh import Mesh, write_mesh
    from nfrtool.faces.facekit import FaceKit
    from nfrtool.jobs.heads import blendshapes_heads
    from nfrtool.jobs.options import JobOptions

    monkeypatch.setenv("NFRTOOL_CACHE", str(tmp_path / "cache"))
    sv, sf = grid(30)
    heads = [write_mesh(tmp_path / "in" / "a.obj", Mesh(sv, sf)), tmp_path / "in" / "b_bad.obj",
             write_mesh(tmp_path / "in" / "c.obj", Mesh(sv * 1.05, sf))]
    heads[1].write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n")
    opts = JobOptions(method="rig", facekit=FaceKit.resolve(facekit_dir), standardize=False, units="cm")
    res = {}
    for jobs in (1, 2):
        res[jobs] = blendshapes_heads(heads, tmp_path / f"out{jobs}", glb=False, options=opts,
                                      batch=BatchOptions(jobs=jobs))
        assert [Path(f["input"]).name for f in res[jobs]["failed"]] == ["b_bad.obj"]
        assert "b_bad.obj" in res[jobs]["failed"][0]["error"]
        assert [Path(w["output"]).name for w in res[jobs]["written"]] == ["a_blendshapes", "c_blendshapes"]
    for name in ("a_blendshapes", "c_blendshapes"):
        files = sorted(p.name for p in (tmp_path / "out1" / name).iterdir())
        assert "jawOpen.obj" in files and files == sorted(p.name for p in (tmp_path / "out2" / name).iterdir())
        for f in files:
            assert (tmp_path / "out1" / name / f).read_bytes() == (tmp_path / "out2" / name / f).read_bytes(), f
    man = json.loads((tmp_path / "out2" / MANIFEST_NAME).read_text())
    assert len(man["done"]) == 2 and len(man["failed"]) == 1
    again = blendshapes_heads(heads, tmp_path / "out2", glb=False, options=opts,
                              batch=BatchOptions(skip_existing=True))
    assert len(again["skipped"]) == 2 and [Path(f["input"]).name for f in again["failed"]] == ["b_bad.obj"]
